"""The MDP core's outputs on recorded, seeded episodes: a regression lock for optimisations of its step.

tests/data/mdp_outputs.npz holds seeded episodes, every step's input state and outputs (`rollout()` below;
re-recorded when the MDP began to check swing paths (EnvConfig.swing_path) and to plan friction inside the cone
(common.robot.pyramid_friction): both change picks and the dynamic regime's refutations on purpose; the fixture
before them had replayed its predecessor bit for bit). The test replays each step from its recorded input state (episode from its
seed, the same action, a deterministic checker), so the comparison does not depend on how earlier steps
rounded, and checks:

- identical: the swing piles picked, Proposal.repaired / relanded, whether there is a request, the checker's
  verdict, whether the step was accepted, the observation's local_idx;
- within FLOAT_TOL: the proposed CoM and attitude, the reward; within OBS_TOL: the observation's local_rel and
  proprio at every FULL_EVERY-th step;
- that the recorded states chain (each the state the step before committed, the first the reset's).

Steps whose outputs change when their input moves by a few units in the last place (`fragile_rows`, ~3 %:
inputs on a decision boundary) are recorded as such and not compared: bit-for-bit replays of whole episodes
diverged between machines (1e-17 differences in the CoM, then another pick hundreds of steps later).

The scenarios cover E1–E3 at Np 400 and 600 with the benchmark's biased actions (bench.env._actions) and with
uniform actions in (−1, 1), which make the reach repair, the stall escape and best_landing fire; and the
"dynamic" regime (common.config.REGIMES) with feasibility "tfm" in the MDP, so that the repair's moves stay within
the friction bound (reach_within_friction), checked without the NLP: the endpoint check, then the TFM's friction
refutation (its DYNAMICS rejections drive EnvConfig.dynamics_backoff), else accepted.

Regenerate (only when the MDP's behaviour changes on purpose): python tests/test_mdp_outputs.py
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "data", "mdp_outputs.npz")
FULL_EVERY = 16
"""Steps whose observation local_rel and proprio are stored (their local_idx is stored for every step)."""
FLOAT_TOL = 1e-12
"""Largest difference allowed in a float64 output (m, rad, reward): far below any effect, far above round-off."""
OBS_TOL = 1e-6
"""The same for the float32 observation arrays."""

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
    ("E2", 400, "default", "uniform", 520, 1, 40, {"swing_path": False}),  # swings unchecked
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


def _outputs(mdp, checker, state, action) -> tuple[dict, object]:
    """One step's outputs (the fixture's per-step arrays) and the StepResult."""
    prop = mdp.propose(state, action)
    res = None if prop.request is None else checker(prop.request)
    step = mdp.commit(state, prop, res)
    obs = mdp.observe(step.state)
    return {"picks": prop.swing_piles, "repaired": prop.repaired, "relanded": prop.relanded,
            "request": prop.request is not None, "feasible": res is not None and res.feasible,
            "com": prop.com, "euler": prop.euler, "local_idx": obs["local_idx"], "reward": step.reward,
            "accepted": step.accepted, "local_rel": obs["local_rel"], "proprio": obs["proprio"]}, step


def _state_arrays(state) -> dict:
    return {"state_com": state.com, "state_euler": state.euler, "state_feet": state.feet,
            "state_counts": np.array([state.tripod, state.step, state.rejections, state.refused])}


def _pack(rows: list[dict]) -> dict[str, np.ndarray]:
    """Per-step dicts → the fixture's arrays; local_rel and proprio only every FULL_EVERY-th step."""
    arrays = {k: np.asarray([r[k] for r in rows]) for k in rows[0] if k not in ("local_rel", "proprio")}
    full = [r for n, r in enumerate(rows) if n % FULL_EVERY == 0]
    arrays["full_local_rel"] = np.asarray([r["local_rel"] for r in full], dtype=np.float32)
    arrays["full_proprio"] = np.asarray([r["proprio"] for r in full], dtype=np.float32)
    for k in ("scenario", "step", "picks", "local_idx"):
        arrays[k] = arrays[k].astype(np.int16)
    arrays["seed"] = arrays["seed"].astype(np.int32)
    for k in arrays:
        if k.endswith("counts"):
            arrays[k] = arrays[k].astype(np.int32)
        elif k.split("_", 1)[-1] in ("com", "euler", "feet", "reward"):
            arrays[k] = arrays[k].astype(np.float64)
    return arrays


def rollout(scenarios=SCENARIOS) -> dict[str, np.ndarray]:
    """Run every scenario's episodes from their seeds and collect each step's input state and outputs."""
    rows = []
    for s, (kind, n_piles, regime, acts, seed0, episodes, steps, *overrides) in enumerate(scenarios):
        mdp, checker = _setup(kind, n_piles, regime, *(overrides or [{}]))
        for e in range(episodes):
            seed = seed0 + e
            state = mdp.reset(seed)
            for i, a in enumerate(_actions(acts, steps, seed + 7919)):
                out, step = _outputs(mdp, checker, state, a)
                rows.append({"scenario": s, "seed": seed, "step": i, **_state_arrays(state), **out})
                if step.terminated or step.truncated:
                    break
                state = step.state
    return _pack(rows)


def replay(recorded: dict[str, np.ndarray], scenarios=SCENARIOS) -> dict[str, np.ndarray]:
    """Every recorded step again, from its recorded input state (episode from its seed, the same action), so a
    difference stays in the step that makes it instead of changing the rest of the episode."""
    from actors.mdp import State

    rows, setups, episodes = [], {}, {}
    for n in range(len(recorded["seed"])):
        s, seed, i = int(recorded["scenario"][n]), int(recorded["seed"][n]), int(recorded["step"][n])
        kind, n_piles, regime, acts, _, _, steps, *overrides = scenarios[s]
        if s not in setups:
            setups[s] = _setup(kind, n_piles, regime, *(overrides or [{}]))
        mdp, checker = setups[s]
        if (s, seed) not in episodes:
            start = mdp.reset(seed)
            episodes[s, seed] = (start.episode, _actions(acts, steps, seed + 7919), start)
        episode, actions, start = episodes[s, seed]
        tripod, step, rejections, refused = (int(x) for x in recorded["state_counts"][n])
        state = State(episode, recorded["state_com"][n].copy(), recorded["state_euler"][n].copy(),
                      recorded["state_feet"][n].copy(), tripod, step, rejections, refused)
        out, committed = _outputs(mdp, checker, state, actions[i])
        chain = {f"next_{k[6:]}": v for k, v in _state_arrays(committed.state).items()}
        chain.update({f"reset_{k[6:]}": v for k, v in _state_arrays(start).items()})
        rows.append({"scenario": s, "seed": seed, "step": i, **_state_arrays(state), **out, **chain})
    return _pack(rows)


KEYS = ("picks", "repaired", "relanded", "request", "feasible", "accepted", "local_idx", "com", "euler", "reward")
"""The per-step outputs compared at every step (the float32 observation arrays only at every FULL_EVERY-th)."""


def differing(want: np.ndarray, got: np.ndarray) -> np.ndarray:
    """(rows,) bool: the rows of one output array that differ (floats beyond FLOAT_TOL / OBS_TOL)."""
    if want.dtype.kind == "f":
        tol = OBS_TOL if want.dtype == np.float32 else FLOAT_TOL
        same = np.isclose(got, want, rtol=0, atol=tol) | (np.isnan(got) & np.isnan(want))
    else:
        same = got == want
    return ~np.all(same.reshape(len(want), -1), axis=1)


def fragile_rows(arrays: dict[str, np.ndarray], tries: int = 12, ulps: int = 16) -> np.ndarray:
    """(rows,) bool: the steps whose outputs change when their input state moves by a few units in the last
    place (`tries` random relative perturbations of its floats, each up to ±`ulps` eps). A step whose input
    sits on a decision boundary (the stance slide leaves a foot on its box's edge) decides by the last bit,
    which another machine or numpy build may compute differently; the lock compares every other step."""
    rng, fragile = np.random.default_rng(0), np.zeros(len(arrays["seed"]), bool)
    for _ in range(tries):
        moved = dict(arrays)
        for k in ("state_com", "state_euler", "state_feet"):
            moved[k] = arrays[k] * (1 + rng.integers(-ulps, ulps + 1, arrays[k].shape) * np.finfo(float).eps)
        got = replay(moved)
        for k in KEYS:
            fragile |= differing(arrays[k], got[k])
    return fragile


def record(path: str = FIXTURE) -> dict[str, np.ndarray]:
    arrays = rollout()
    arrays["fragile"] = fragile_rows(arrays)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez_compressed(path, **arrays)
    return arrays


@pytest.fixture(scope="module")
def recorded():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def replayed(recorded):
    return replay(recorded)


def test_fixture_exercises_the_repairs(recorded):
    """The recorded set makes every substitution of the MDP fire often (else it would lock little)."""
    assert recorded["repaired"].sum() >= 30 and recorded["relanded"].sum() >= 30
    assert (~recorded["feasible"] & recorded["request"]).sum() >= 30  # rejections keep the state (and back off)


def test_each_recorded_state_is_the_one_before_it_committed(recorded, replayed):
    """The fixture's input states chain: an episode's first is the reset's, every later one is the state the
    step before it committed (so replaying from them is replaying the episodes)."""
    rows = len(recorded["seed"])
    same = (recorded["scenario"][1:] == recorded["scenario"][:-1]) & (recorded["seed"][1:] == recorded["seed"][:-1])
    assert np.all(recorded["step"][1:][same] == recorded["step"][:-1][same] + 1)
    first = np.flatnonzero(recorded["step"] == 0)
    assert len(first) == rows - same.sum()
    for key in ("com", "euler", "feet", "counts"):
        want = recorded[f"state_{key}"]
        assert np.allclose(replayed[f"next_{key}"][:-1][same], want[1:][same], rtol=0, atol=FLOAT_TOL), key
        assert np.allclose(replayed[f"reset_{key}"][first], want[first], rtol=0, atol=FLOAT_TOL), key


def test_few_steps_are_fragile(recorded):
    """The steps the lock skips (`fragile_rows`) are a small share, so it still covers the repairs' decisions."""
    fragile = recorded["fragile"]
    assert fragile.sum() <= 0.05 * len(fragile)
    assert (recorded["repaired"] & ~fragile).sum() >= 30 and (recorded["relanded"] & ~fragile).sum() >= 30


@pytest.mark.parametrize("key", [*KEYS, "full_local_rel", "full_proprio"])
def test_outputs_unchanged(recorded, replayed, key):
    """Indices and verdicts identical, floats within FLOAT_TOL (float64; OBS_TOL for the float32 observation),
    at every step but the fragile ones: the same arithmetic may differ in its last bits between machines and
    numpy builds."""
    want, got = recorded[key], replayed[key]
    assert got.shape == want.shape, f"{key}: {got.shape} != {want.shape}"
    skip = recorded["fragile"] if len(want) == len(recorded["fragile"]) else recorded["fragile"][::FULL_EVERY]
    bad = np.flatnonzero(differing(want, got) & ~skip)
    assert not len(bad), f"{key}: {len(bad)} of {len(want)} steps differ, first at row {bad[0]}"


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    a = record()
    print(f"{len(a['seed'])} steps ({a['fragile'].sum()} fragile); repaired {a['repaired'].sum()}, "
          f"relanded {a['relanded'].sum()}, no request {(~a['request']).sum()}, "
          f"rejected {(a['request'] & ~a['feasible']).sum()}; "
          f"{os.path.getsize(FIXTURE) / 1e3:.0f} kB")
