"""The hop bound (feasibility_workers/hop.py): it refutes only what the reference NLP rejects, most of what reaches
the NLP in the dynamic regime and would be rejected there, its ceiling bounds every attitude's CoM height, and its
proof does not trust the LP solver."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import UNCAPPED

from bench.requests import nlp_requests
from common.config import TFMConfig, regime_robot
from common.robot import pyramid_friction
from common.transition import Stage
from feasibility_workers.hop import REFUTE_MIN, HopBound, excursion, support_height
from feasibility_workers.lp import LPSolution
from feasibility_workers.tfm import TFM, stance_boxes

DYNAMIC = dataclasses.replace(regime_robot("dynamic"), leg_mass=0.0)
"""The regime with massless legs: the bound is derived for those (with a leg wrench it refutes nothing)."""


@pytest.fixture(scope="module")
def fast() -> TFM:
    return TFM(DYNAMIC, TFMConfig(**UNCAPPED))


@pytest.fixture(scope="module")
def left_to_nlp(fast) -> list:
    """Regime requests the pile MDP proposes that neither the refutation nor any certificate profile decides:
    what reached the NLP before this stage."""
    return [r for r in nlp_requests(200, seed=31, robot=DYNAMIC) if fast.witness(r) is None]


def z_rows(fast: TFM, req):
    """(lo, hi) of the stance boxes' z rows within check_tol, as the stage reads them."""
    centres, halves = stance_boxes(fast.robot, req)
    tol = fast.cfg.check_tol
    return centres[:, 2] - halves[:, 2] * (1 + tol), centres[:, 2] + halves[:, 2] * (1 + tol)


def test_it_refutes_only_what_the_reference_rejects_and_most_of_it(fast, left_to_nlp):
    """On the requests the NLP used to decide, the reference NLP rejects every one the hop bound refutes, and
    the bound refutes at least 60 % of the reference's rejections (27 of 39 here); `check` then answers them at
    stage REFUTATION without a solve."""
    reference = TFM(DYNAMIC, mode="reference")
    mu = pyramid_friction(DYNAMIC)
    refuted = rejected = 0
    for req in left_to_nlp:
        why = fast.hop.refute(req, mu)
        feasible = reference.check(req).feasible
        assert not (why and feasible), why
        rejected += not feasible
        refuted += why is not None
        if why:
            res = fast.check(req)
            assert (res.feasible, res.stage, res.iterations) == (False, Stage.REFUTATION, 0)
            assert res.message.startswith("box-limited hop")
    assert len(left_to_nlp) >= 30 and rejected >= 15, (len(left_to_nlp), rejected)  # 44 and 39
    assert refuted >= 0.6 * rejected, (refuted, rejected)


def test_the_ceiling_bounds_every_attitude_and_is_nearly_reached(fast, left_to_nlp):
    """Sampled body attitudes e near the feet plane's normal and CoM positions in the rectangle that fit all
    three z rows never rise above `support_height`; the highest sample comes within 1.5 mm of it."""
    rng = np.random.default_rng(0)
    gaps = []
    for req in left_to_nlp[:10]:
        lo, hi = z_rows(fast, req)
        r0, r1 = np.asarray(req.com0), np.asarray(req.com1)
        centre = (r0[:2] + r1[:2]) / 2
        half = np.abs(r1[:2] - r0[:2]) / 2 + excursion(req.duration, pyramid_friction(DYNAMIC), 10, DYNAMIC.gravity, 0.0)
        ceiling = support_height(req.stance_feet, lo, hi, centre, half)
        feet = np.asarray(req.stance_feet)
        normal = np.cross(feet[1] - feet[0], feet[2] - feet[0])
        normal *= np.sign(normal[2]) / np.linalg.norm(normal)
        e = normal + rng.normal(scale=0.05, size=(20000, 3))
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        rel = rng.uniform(-1, 1, (20000, 2)) * half  # r_xy − centre
        p = feet - np.array([*centre, 0.0])
        upper, lower = np.min(e @ p.T - lo, axis=1), np.max(e @ p.T - hi, axis=1)
        fits = upper >= lower  # some σ = e·r fits all three rows
        z = (upper - np.sum(e[:, :2] * rel, axis=1)) / e[:, 2]  # the highest r_z at that e and r_xy
        assert fits.sum() > 100
        assert z[fits].max() <= ceiling
        gaps.append(ceiling - z[fits].max())
    assert max(gaps) < 1.5e-3, gaps


def test_wrong_multipliers_cannot_refute(fast, left_to_nlp):
    """The refutation rests on the weak-duality bound computed in numpy, not on HiGHS: with random multipliers
    in place of the solver's, no request is refuted (the bound stays ≤ 0 on every one), while the real
    multipliers refute some."""
    hop = HopBound(fast)
    mu = pyramid_friction(DYNAMIC)
    real = sum(hop.refute(r, mu) is not None for r in left_to_nlp[:20])
    rng = np.random.default_rng(1)
    n_rows = hop._matrix(float(left_to_nlp[0].duration), mu).shape[0]
    hop._solver = lambda a, **kw: LPSolution(np.zeros(hop.nx), 0.0,
                                             rng.normal(scale=rng.choice([1e-3, 1.0, 1e3]), size=n_rows))
    assert real >= 3
    assert all(hop.refute(r, mu) is None for r in left_to_nlp[:20] for _ in range(5))
    hop._solver = lambda a, **kw: LPSolution(np.zeros(hop.nx), 0.0, np.zeros(n_rows))
    assert hop.refute(left_to_nlp[0], mu) is None
    assert REFUTE_MIN > 0


def test_the_sparse_lp_solves_the_dense_problem():
    """`SparseLP` hands HiGHS only the nonzeros, in CasADi's column-major order: on random LPs with structural
    zeros it finds the dense solver's optimum and multipliers and a point that satisfies the rows, and a result
    stays the caller's when the same solver (its buffers) solves the next LP."""
    import casadi as ca

    from feasibility_workers.lp import SparseLP

    rng = np.random.default_rng(2)
    lp = SparseLP("test")
    dense = ca.conic("dense", "highs", {"a": ca.Sparsity.dense(30, 12)}, {"highs": {"output_flag": False}})
    solved = []
    for trial in range(8):  # a new pattern every other trial: pairs share a solver
        if trial % 2 == 0:
            mask = rng.random((30, 12)) < 0.3
        a = rng.normal(size=(30, 12)) * mask
        args = dict(g=rng.normal(size=12), lba=-rng.random(30), uba=rng.random(30), lbx=-np.ones(12), ubx=np.ones(12))
        ours, theirs = lp(a, **args), dense(a=a, **args)
        assert lp.succeeded()
        assert abs(ours.cost - float(theirs["cost"])) < 1e-8
        assert np.allclose(ours.lam_a, np.asarray(theirs["lam_a"]).ravel(), atol=1e-8)
        solved.append((a, args, ours, ours.x.copy()))
    for a, args, ours, x in solved:  # each result is the caller's: later solves (the same buffers) leave it alone
        assert np.array_equal(ours.x, x)
        assert np.all(a @ x >= args["lba"] - 1e-7) and np.all(a @ x <= args["uba"] + 1e-7)


def test_off_or_default_robot_it_leaves_requests_alone(left_to_nlp):
    """`hop_bound=False` sends the requests to the NLP as before; at the default robot (T = 0.5 s) the friction
    reach is half a metre and the same requests, taken at that duration, are never refuted."""
    import dataclasses

    off = TFM(DYNAMIC, TFMConfig(**UNCAPPED, hop_bound=False))
    assert off.hop is None
    assert all(off.check(r).stage is Stage.NLP for r in left_to_nlp[:5])
    default = TFM(tfm_cfg=TFMConfig(**UNCAPPED))
    slow = [dataclasses.replace(r, duration=0.5) for r in left_to_nlp[:15]]
    assert all(default.hop.refute(r, default.mu) is None for r in slow)


def test_the_stage_bench_accounts_for_every_step():
    """`python -m bench.stages` counts every env step once, under the stage that decided it, and its pool CPU is
    the sum over the pool's rows."""
    from bench.stages import main

    out = main(["--steps", "48", "--envs", "4"])
    rows = out["stages"]
    assert out["steps"] >= 48 and abs(sum(r["share_of_steps"] for r in rows.values()) - 1.0) < 1e-9
    pool = {k: r for k, r in rows.items() if not k.startswith("actor")}
    assert abs(sum(r["share_of_steps"] for r in pool.values()) - out["pool_share"]) < 1e-9
    assert 0.0 <= out["nlp_share"] <= out["pool_share"] and out["pool_cpu_ms_per_step"] >= 0.0
    assert not pool or abs(sum(r["share_of_pool_cpu"] for r in pool.values()) - 1.0) < 1e-6
