"""deploy.export: the plan's joint angles reproduce its footholds through FK, the JSON is strict, coxae stay in
±45°, and swing/stance bookkeeping matches the MDP."""

import json
import math

import numpy as np
import pytest

from actors.episode import greedy_policy, record_episode
from actors.env import make_checker
from actors.mdp import PileMDP
from common.config import EnvConfig
from common.robot import Hexapod, euler_to_matrix
from deploy import export


def _strict(text: str) -> dict:
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(plan parsed back from the CLI's JSON, png path) for a fresh checkpoint on E3."""
    from learner.ppo import PPOLearner

    d = tmp_path_factory.mktemp("export")
    PPOLearner().save(d / "checkpoint.pt")
    out, png = d / "plan.json", d / "coxa.png"
    argv = ["--checkpoint", str(d / "checkpoint.pt"), "--env", "E3", "--piles", "600", "--seed", "0",
            "--max-steps", "30", "--out", str(out), "--png", str(png)]
    assert export.main(argv) == 0
    return _strict(out.read_text()), png


@pytest.fixture(scope="module")
def walked():
    """A plan that actually walks: the greedy sampling baseline on E3 with the kinematic checker."""
    cfg = EnvConfig(kind="E3", n_piles=600, feasibility="kinematic")
    mdp, checker = PileMDP(cfg), make_checker(cfg)
    records = record_episode(mdp, mdp.reset(3), greedy_policy(mdp, checker, 3), checker, 25)
    return mdp, records, _strict(json.dumps(export.build_plan(mdp, records), allow_nan=False))


def _fk_error(plan: dict, robot: Hexapod) -> float:
    """Independent of check_plan: world foot = com + R(euler) · fk(leg, q) (fk is in the body frame)."""
    worst = 0.0
    for s in plan["steps"]:
        r = euler_to_matrix(s["euler"])
        for leg in range(6):
            foot = np.asarray(s["com"]) + r @ robot.fk(leg, s["joint_angles"][leg])
            worst = max(worst, float(np.linalg.norm(foot - np.asarray(s["feet"][leg]))))
    return worst


def test_cli_plan_round_trip(exported):
    plan, png = exported
    assert plan["schema"] == export.SCHEMA and plan["schema_version"] == export.SCHEMA_VERSION
    assert plan["units"]["length"] == "m" and plan["source"]["reset_seed"] == 10_000_000
    assert plan["steps"], "the episode has no accepted transition"
    assert all(v is not None for s in plan["steps"] for q in s["joint_angles"] for v in q)
    assert _fk_error(plan, Hexapod()) < 1e-6
    assert export.check_plan(plan) < 1e-6
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_walking_plan_round_trip(walked):
    mdp, records, plan = walked
    assert len(plan["steps"]) >= 5
    assert _fk_error(plan, mdp.robot) < 1e-6 and export.check_plan(plan, mdp.robot) < 1e-6
    # the CoM really moved, so the check is not on a standing robot
    assert np.linalg.norm(np.subtract(plan["steps"][-1]["com"], plan["start"]["com"])) > 0.05


@pytest.mark.parametrize("which", ["exported", "walked"])
def test_coxa_within_limits(which, request):
    plan = request.getfixturevalue(which)[0 if which == "exported" else 2]
    lo, hi = plan["robot"]["coxa_range"]
    assert (lo, hi) == pytest.approx((-math.pi / 4, math.pi / 4))
    coxa = [q[0] for p in [plan["start"], *plan["steps"]] for q in p["joint_angles"] if q[0] is not None]
    assert coxa and all(lo - 1e-9 <= c <= hi + 1e-9 for c in coxa)


def test_swing_and_stance_bookkeeping(walked):
    mdp, records, plan = walked
    piles = records[0].state.episode.terrain.piles
    prev = plan["start"]
    for s in plan["steps"]:
        assert sorted(s["stance_legs"] + s["swing_legs"]) == [1, 2, 3, 4, 5, 6]
        for leg, pile in zip(s["swing_legs"], s["swing_piles"]):
            assert s["feet"][leg - 1] == pytest.approx(piles[pile].tolist())
        for leg in s["stance_legs"]:
            assert s["feet"][leg - 1] == pytest.approx(prev["feet"][leg - 1])
        prev = s
    tripods = [s["stance_tripod"] for s in plan["steps"]]
    assert tripods == [i % 2 for i in range(len(tripods))]  # the tripods alternate from c = 0
