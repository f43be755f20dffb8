"""The certificate stage of the TFM (feasibility_workers/certificate.py): witnesses are real feasible points of
the NLP, the stage never says "infeasible", and the fast mode's verdicts (refutation and certificate first) equal
the reference NLP's.

The big agreement test solves every request with the reference mode (~2,300 solves, about two minutes on
2 cores); the request sets are recorded from the pile MDP (bench.requests)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import UNCAPPED

from bench.requests import hard_requests, record_requests
from common.config import TFMConfig, regime_robot
from common.robot import TRIPODS, Hexapod
from common.transition import Reason, Stage, TransitionRequest
from feasibility_workers.certificate import PATH_PROFILES
from feasibility_workers.tfm import TFM, endpoint_check

MUS = (None, 0.2, 0.1)
"""Friction of the hard set, cycled: the configured μ, wet piles, ice."""


@pytest.fixture(scope="module")
def recorded() -> list[TransitionRequest]:
    return record_requests(2000, seed=11)


@pytest.fixture(scope="module")
def hard() -> list[tuple[TransitionRequest, float | None]]:
    return [(r, MUS[i % len(MUS)]) for i, r in enumerate(hard_requests(240, seed=4))]


def assert_is_witness(tfm: TFM, req: TransitionRequest, w, mu=None) -> None:
    """Independent of the certificate's own test: the numpy re-check of the classification rule (dynamics
    defects, boxes at every node 0..N, f_z ≥ 0, friction), and the NLP's g against its bounds."""
    xs, us = tfm.unpack(w.z, req)
    assert tfm.constraint_violation(req, xs, us, mu) <= tfm.cfg.check_tol
    g = tfm.g(w.z, tfm.parameters(req, mu))
    lbg, ubg, lbz, ubz = tfm.bounds
    tol = tfm.cfg.check_tol
    assert np.all(g >= lbg - tol) and np.all(g <= ubg + tol) and np.all(w.z >= lbz - tol)
    assert w.margin >= -tol and w.violation <= tol


def test_witnesses_are_feasible_points_of_the_nlp(fast, recorded, hard):
    n_cert = n_lp = 0
    for req, mu in [(r, None) for r in recorded[:300]] + hard:
        w = fast.witness(req, mu)
        if w is not None:
            assert_is_witness(fast, req, w, mu)
            n_cert += 1
            n_lp += w.lp
    assert n_cert > 300  # nearly every recorded request and most hard ones
    assert n_lp > 0  # the null-space LP mended some least-norm forces (low friction) into witnesses


def test_certified_requests_never_reach_the_solver(fast, recorded, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("the NLP ran on a certified request")

    certified = [r for r in recorded[:50] if fast.witness(r) is not None]
    assert len(certified) >= 45
    monkeypatch.setattr(fast, "_solver", boom)
    for r in certified:
        res = fast.check(r, with_trajectory=True)
        assert (res.feasible, res.reason, res.stage, res.iterations) == (True, Reason.OK, Stage.CERTIFICATE, 0)
        assert res.margin >= 0 and res.trajectory["x"].shape == (fast.cfg.n_intervals + 1, 12)


def test_the_certificate_never_says_infeasible(fast):
    """Where no witness exists (a move far too fast for the friction available) the NLP decides, as before."""
    robot = fast.robot
    com = np.array([0.6, 0.6, 0.12])
    req = _request(robot, com, com + [0.03, 0.0, 0.0], duration=0.05)
    assert endpoint_check(robot, req) is None and fast.witness(req) is None
    res = TFM(tfm_cfg=TFMConfig(refutation=False, hop_bound=False)).check(req)  # (either would decide it first)
    assert res.stage is Stage.NLP and res.reason is Reason.DYNAMICS and res.margin is None
    assert TFM(tfm_cfg=TFMConfig(certificate=False)).witness(req) is None  # the stage can be switched off


def test_collinear_stance_feet_give_no_witness_and_no_error(fast):
    robot = fast.robot
    com = np.array([0.6, 0.6, 0.12])
    req = _request(robot, com, com)
    feet = req.stance_feet.copy()
    feet[1] = (feet[0] + feet[2]) / 2  # three feet on one line: no torque about it
    line = TransitionRequest(req.com0, req.euler0, req.com1, req.euler1, feet, req.swing_feet, 0, 0.5)
    assert fast.witness(line) is None


def test_certificate_first_agrees_with_the_reference_on_every_request(fast, reference, recorded, hard):
    """≥ 2,000 MDP-recorded requests (E1–E3), the hard set (short T, CoM pushed to the box limits, large
    attitude changes, μ down to 0.1) and a boundary set (durations bisected to each move's flip point): the
    certificate-first fast mode and the reference NLP give the same verdict on every one. A request where the
    reference says infeasible although a witness exists would be a reference solver failure; such requests
    are listed, checked as witnesses, and are the only disagreements allowed."""
    cases = [(r, None) for r in recorded] + hard + _boundary_set(reference, fast.robot)
    assert len(recorded) >= 2000
    solver_failures, disagreements, stages = [], [], {}
    for i, (req, mu) in enumerate(cases):
        res, ref = fast.check(req, mu=mu), reference.check(req, mu=mu)
        stages[res.stage] = stages.get(res.stage, 0) + 1
        if res.feasible == ref.feasible:
            continue
        if res.stage is Stage.CERTIFICATE:
            assert_is_witness(fast, req, fast.witness(req, mu), mu)
            solver_failures.append((i, ref.message))
        else:
            disagreements.append((i, res.stage.value, res.message, ref.message))
    print(f"\ncertificate-first vs reference on {len(cases)} requests: stages "
          f"{ {s.value: n for s, n in stages.items()} }; reference solver failures (witness, reference "
          f"infeasible): {solver_failures}")
    assert not disagreements
    assert stages.get(Stage.NLP, 0) >= 10  # the sets exercise the NLP behind the certificate and the hop bound (13)
    assert stages.get(Stage.REFUTATION, 0) >= 50  # and the refutation stage (short steps, low friction)
    assert stages.get(Stage.CERTIFICATE, 0) >= 2000


def test_the_regime_certificate_agrees_with_the_reference_on_every_request():
    """≥ 2,000 requests the pile MDP proposes in the dynamic regime (T = 0.12 s, μ = 0.15), where friction binds:
    the fast mode (refutation, the five certificate profiles, then the NLP) and the reference NLP give the same
    verdict on every one, and the path LPs' witnesses ("path", "tilt", "torque") are real feasible points of the NLP, which
    the actors' stages (`TFM.pre_decide`, the closed-form profiles) leave to the pool. These
    are the profiles that took the regime's NLP share from ~20 % to ~5 % of the endpoint-passing steps. As in
    test_refutation, the fast NLP may stop at its iteration cap on a feasible request (conservative, never
    optimistic: TFM's classification rule); those are listed, and must stay rare."""
    robot = regime_robot("dynamic")
    fast, ref = TFM(robot, TFMConfig(**UNCAPPED)), TFM(robot, mode="reference")
    requests = record_requests(2000, seed=21, robot=robot)
    disagreements, capped, profiles, stages = [], [], {}, {}
    for i, req in enumerate(requests):
        res = fast.check(req)
        stages[res.stage] = stages.get(res.stage, 0) + 1
        if res.stage is Stage.CERTIFICATE:
            w = fast.witness(req)
            profiles[w.profile] = profiles.get(w.profile, 0) + 1
            if w.profile in PATH_PROFILES:  # a real witness, found on the pool: actors leave it to a worker
                assert_is_witness(fast, req, w)
                assert fast.pre_decide(req) is None
        if res.feasible == ref.check(req).feasible:
            continue
        if res.stage is Stage.NLP and not res.feasible and "Maximum_Iterations" in res.message:
            capped.append(i)
        else:
            disagreements.append((i, res.stage.value, res.message))
    print(f"\ndynamic regime, {len(requests)} requests: stages { {s.value: n for s, n in stages.items()} }, "
          f"certificate profiles {profiles}, fast NLP at its cap on feasible requests: {capped}")
    assert not disagreements
    assert len(capped) <= 5
    assert profiles.get("path", 0) >= 50 and profiles.get("tilt", 0) >= 30  # the path LPs really decide here
    assert profiles.get("torque", 0) >= 20  # and the torque rows find what the NLP used to solve
    assert stages.get(Stage.NLP, 0) <= 0.1 * len(requests)  # what is left for the NLP
    assert stages.get(Stage.REFUTATION, 0) >= 100


def _request(robot: Hexapod, com0, com1, duration: float = 0.5) -> TransitionRequest:
    """Tripod 0 in stance with its feet at the box centres at the mid pose; swing targets at the target's."""
    e = np.zeros(3)
    mid = (np.asarray(com0) + np.asarray(com1)) / 2
    stance = robot.box_center_world(TRIPODS[0], mid, e)
    swing = robot.box_center_world(TRIPODS[1], np.asarray(com1), e)
    return TransitionRequest(np.asarray(com0, float), e, np.asarray(com1, float), e.copy(), stance, swing, 0,
                             duration)


def _boundary_set(reference: TFM, robot: Hexapod) -> list[tuple[TransitionRequest, None]]:
    from tests.test_tfm import near_boundary_set

    return [(r, None) for r, _ in near_boundary_set(reference, robot, n_cases=10, per_case=6, seed=3)]


def test_the_regime_closed_form_witnesses_rarely_need_the_force_lp():
    """Where friction binds, the least-norm forces of a closed-form path often leave a foot's pyramid although
    the net force is inside its own; the aligned internal forces (`_friction_forces`) mend that in closed form,
    so the null-space LP (~1 ms, on the actor's thread) is left only a few of the actors' witnesses (before
    them: 103 of these 287). Every witness is a real feasible point of the NLP. Under the inscribed pyramid with
    its margin and the legs' mass there are 80 witnesses, 34 of them mended by the LP: the aligned forces leave it
    more than they did (a cost on the actors, not a verdict), so this only bounds it at half."""
    from feasibility_workers.tfm import CLOSED_FORM

    robot = regime_robot("dynamic")
    tfm = TFM(robot)
    requests = [r for r in record_requests(400, seed=5, robot=robot)
                if tfm._pre_check(r) is None and tfm._refute(r, None) is None]
    found = [(r, w) for r, w in ((r, tfm.witness(r, profiles=CLOSED_FORM)) for r in requests) if w is not None]
    assert len(found) >= 60
    assert sum(w.lp for _, w in found) <= 0.5 * len(found)
    for r, w in found:
        assert_is_witness(tfm, r, w)


def test_a_matrix_outside_its_named_pattern_is_refused():
    from feasibility_workers.lp import SparseLP

    lp = SparseLP("pattern_check")
    a = np.array([[1.0, 2.0], [0.0, 1.0]])
    kwargs = dict(g=np.array([1.0, 1.0]), lba=np.array([1.0, 0.5]), uba=np.array([10.0, 10.0]),
                  lbx=np.zeros(2), ubx=np.full(2, 10.0))
    assert lp(a, a != 0, **kwargs).cost == pytest.approx(lp(a, **kwargs).cost)
    with pytest.raises(ValueError, match="outside the pattern"):
        lp(a, np.eye(2, dtype=bool), **kwargs)
