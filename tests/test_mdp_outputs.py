"""The MDP core's outputs on recorded, seeded episodes: a regression lock for optimisations of its step.

tests/data/mdp_outputs.npz was recorded by `record()` below with the implementation before the vectorised
rewrite of actors/mdp.py, actors/reach.py and the box helpers of common/robot.py. Every scenario replays its
episodes from their seeds (`PileMDP.reset`) with the same actions and a deterministic checker, and each step's
outputs must match bit for bit:

- stored in full: the swing piles picked, Proposal.repaired / relanded, whether there is a request and the
  checker's verdict, the proposed CoM and attitude (float64), the observation's local_idx;
- stored as a per-step digest (BLAKE2b of the raw bytes, which would make the fixture too large in full): the
  action, the request arrays (TransitionRequest.as_dict), the observation's local_rel and proprio, the reward, and for every
  `FULL_EVERY`-th step local_rel and proprio in full too, so a failure shows where the floats went.

The scenarios cover E1–E3 at Np 400 and 600 with the benchmark's biased actions (bench.env._actions) and with
uniform actions in (−1, 1), which make the reach repair, the stall escape and best_landing fire; and the
"dynamic" regime (common.config.REGIMES) with feasibility "tfm" in the MDP, so that the repair's moves stay within
the friction bound (reach_within_friction), checked without the NLP: the endpoint check, then the TFM's friction
refutation (its DYNAMICS rejections drive EnvConfig.dynamics_backoff), else accepted.

Regenerate (only when the MDP's behaviour changes on purpose): python tests/test_mdp_outputs.py
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "data", "mdp_outputs.npz")
FULL_EVERY = 16
"""Steps whose local_rel and proprio are stored in full (besides the digest of every step)."""

SCENARIOS = (
    # (kind, Np, regime, actions, first seed, episodes, steps per episode[, EnvConfig overrides])
    ("E1", 400, "default", "biased", 100, 2, 40),
    ("E1", 600, "default", "biased", 110, 2, 40),
    ("E2", 400, "default", "biased", 120, 2, 40),
    ("E2", 600, "default", "biased", 130, 2, 40),
    ("E3", 400, "default", "biased", 140, 2, 40),
    ("E3", 600, "default", "biased", 150, 2, 40),
    ("E1", 400, "default", "uniform", 200, 2, 40),
    ("E1", 600, "default", "uniform", 210, 2, 40),
    ("E2", 400, "default", "uniform", 220, 2, 40),
    ("E2", 600, "default", "uniform", 230, 2, 40),
    ("E3", 400, "default", "uniform", 240, 2, 40),
    ("E3", 600, "default", "uniform", 250, 2, 40),
    ("E3", 600, "dynamic", "uniform", 300, 2, 40),
    ("E1", 600, "dynamic", "biased", 310, 2, 40),
    ("E2", 600, "default", "drift", 400, 2, 50),  # pushes against the field's edge: stalls, escapes, relandings
    ("E2", 400, "default", "uniform", 500, 1, 40,  # the paper's selectors: euclidean candidates, all mapped
     {"candidate_metric": "euclidean", "selector_mapping": "all", "selector_ranking": "reached"}),
    ("E3", 600, "default", "uniform", 510, 1, 40, {"stance_slide": False, "cramped_landing": 0.0}),
)


def _setup(kind: str, n_piles: int, regime: str, overrides: dict):
    """(PileMDP, checker) of a scenario: kinematic checks only (no NLP), three boxes per leg like bench.env."""
    from actors.env import make_checker
    from actors.mdp import PileMDP
    from common.config import EnvConfig, env_piles, regime_robot
    from common.transition import FeasibilityResult, Reason, Stage

    robot = dataclasses.replace(regime_robot(regime), box_count=3)
    if regime == "default":
        cfg = EnvConfig(kind=kind, feasibility="kinematic", robot=robot, **env_piles(n_piles), **overrides)
        return PileMDP(cfg), make_checker(cfg)
    from feasibility_workers.tfm import TFM, field_bounds

    cfg = EnvConfig(kind=kind, feasibility="tfm", robot=robot, **env_piles(n_piles), **overrides)
    tfm = TFM(cfg.robot, cfg.tfm, field_bounds=field_bounds(cfg.terrain))

    def checker(request):  # endpoint check, friction refutation, else accepted
        return tfm.pre_decide(request, certify=False) or FeasibilityResult(True, Reason.OK, stage=Stage.ENDPOINT)

    return PileMDP(cfg), checker


def _actions(kind: str, n: int, seed: int) -> np.ndarray:
    from bench.env import _actions as biased

    if kind == "biased":
        return biased(n, seed)
    a = np.random.default_rng(seed).uniform(-1, 1, (n, 8)).astype(np.float32)
    if kind == "drift":  # full speed along +x
        a[:, 0] = 1.0
    return a


def _digest(*arrays) -> np.ndarray:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), dtype=np.uint8)


def replay(scenarios=SCENARIOS) -> dict[str, np.ndarray]:
    """Run every scenario's episodes and collect the per-step outputs (the fixture's arrays)."""
    out: dict[str, list] = {k: [] for k in ("scenario", "seed", "step", "picks", "repaired", "relanded",
                                            "request", "feasible", "com", "euler", "local_idx", "digest")}
    full: dict[str, list] = {"full_local_rel": [], "full_proprio": []}
    for s, (kind, n_piles, regime, acts, seed0, episodes, steps, *overrides) in enumerate(scenarios):
        mdp, checker = _setup(kind, n_piles, regime, *(overrides or [{}]))
        for e in range(episodes):
            seed = seed0 + e
            state = mdp.reset(seed)
            for i, a in enumerate(_actions(acts, steps, seed + 7919)):
                prop = mdp.propose(state, a)
                res = None if prop.request is None else checker(prop.request)
                step = mdp.commit(state, prop, res)
                obs = mdp.observe(step.state)
                req = [] if prop.request is None else [v for v in prop.request.as_dict().values()]
                n = len(out["seed"])
                for k, v in (("scenario", s), ("seed", seed), ("step", i), ("picks", prop.swing_piles),
                             ("repaired", prop.repaired), ("relanded", prop.relanded),
                             ("request", prop.request is not None), ("feasible", res is not None and res.feasible),
                             ("com", prop.com), ("euler", prop.euler), ("local_idx", obs["local_idx"])):
                    out[k].append(v)
                out["digest"].append(_digest(a, *[np.asarray(v) for v in req], obs["local_rel"], obs["proprio"],
                                             np.float64(step.reward), np.bool_(step.accepted)))
                if n % FULL_EVERY == 0:
                    full["full_local_rel"].append(obs["local_rel"])
                    full["full_proprio"].append(obs["proprio"])
                if step.terminated or step.truncated:
                    break
                state = step.state
    arrays = {k: np.asarray(v) for k, v in {**out, **full}.items()}
    for k in ("scenario", "step", "picks", "local_idx"):
        arrays[k] = arrays[k].astype(np.int16)
    arrays["seed"] = arrays["seed"].astype(np.int32)
    arrays["com"], arrays["euler"] = arrays["com"].astype(np.float64), arrays["euler"].astype(np.float64)
    return arrays


def record(path: str = FIXTURE) -> dict[str, np.ndarray]:
    arrays = replay()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez_compressed(path, **arrays)
    return arrays


@pytest.fixture(scope="module")
def recorded():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def replayed():
    return replay()


def test_fixture_exercises_the_repairs(recorded):
    """The recorded set makes every substitution of the MDP fire often (else it would lock little)."""
    assert recorded["repaired"].sum() >= 30 and recorded["relanded"].sum() >= 30
    assert (~recorded["feasible"] & recorded["request"]).sum() >= 30  # rejections keep the state (and back off)


@pytest.mark.parametrize("key", ["scenario", "seed", "step", "picks", "repaired", "relanded", "request",
                                 "feasible", "local_idx", "com", "euler", "full_local_rel", "full_proprio",
                                 "digest"])
def test_outputs_unchanged(recorded, replayed, key):
    """Bit-identical: indices and verdicts, and the floats too (no tolerance)."""
    want, got = recorded[key], replayed[key]
    assert got.shape == want.shape, f"{key}: {got.shape} != {want.shape} (the episodes diverged)"
    bad = np.flatnonzero(~np.all((got == want).reshape(len(want), -1), axis=1))
    assert not len(bad), f"{key}: {len(bad)} of {len(want)} steps differ, first at row {bad[0]}"


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    a = record()
    print(f"{len(a['seed'])} steps; repaired {a['repaired'].sum()}, relanded {a['relanded'].sum()}, "
          f"no request {(~a['request']).sum()}, rejected {(a['request'] & ~a['feasible']).sum()}; "
          f"{os.path.getsize(FIXTURE) / 1e3:.0f} kB")
