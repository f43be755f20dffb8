"""deploy.export: the plan's joint angles reproduce its footholds through FK, the JSON is strict, coxae stay in
±45°, swing/stance bookkeeping matches the MDP, schema 2 keeps every schema-1 field, kinematic-only plans carry
an unchecked motion, and a plan that fails its check is not written."""

import contextlib
import copy
import io
import json
import math

import numpy as np
import pytest

from actors.episode import greedy_policy, record_episode
from actors.env import make_checker
from actors.mdp import PileMDP
from common.config import EnvConfig
from common.plan import check_plan, fk_error
from common.robot import Hexapod, euler_to_matrix
from deploy import export

V1_KEYS = {"schema", "schema_version", "units", "source", "robot", "field", "start", "target",
           "start_target_distance", "success", "mdp_steps", "steps"}
V1_ROBOT_KEYS = {"legs", "tripods", "frames", "joints", "hip_position_body", "hip_yaw", "link_lengths", "coxa_range",
                 "knee_configs", "mass", "step_duration"}
V1_STEP_KEYS = {"index", "mdp_step", "stance_tripod", "stance_legs", "swing_legs", "swing_piles", "duration", "com",
                "euler", "feet", "joint_angles"}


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
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert export.main(argv) == 0
    return _strict(out.read_text()), png, json.loads(stdout.getvalue().strip().splitlines()[-1])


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
    plan, png, summary = exported
    assert plan["schema"] == export.SCHEMA == "hexapod-plan" and plan["schema_version"] == export.SCHEMA_VERSION == 2
    assert plan["units"]["length"] == "m" and plan["source"]["reset_seed"] == 10_000_000
    assert plan["steps"], "the episode has no accepted transition"
    assert all(v is not None for s in plan["steps"] for q in s["joint_angles"] for v in q)
    assert _fk_error(plan, Hexapod()) < 1e-6
    assert fk_error(plan) < 1e-6
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # schema 2 keeps every schema-1 field and adds the motions and their check
    assert V1_KEYS <= set(plan) and V1_ROBOT_KEYS <= set(plan["robot"])
    assert all(V1_STEP_KEYS <= set(s) for s in plan["steps"])
    assert plan["robot"]["friction"] == 0.5 and plan["robot"]["config"]["friction"] == 0.5
    assert all(s["motion"]["checked"] and s["motion"]["stage"] in ("certificate", "nlp") for s in plan["steps"])
    assert plan["motion_check"]["ok"] and plan["motion_check"]["checked_steps"] == len(plan["steps"])
    assert summary["motion_check"]["ok"] and summary["motion_check"]["max_residual"] <= 1e-5
    assert summary["max_fk_error_m"] < 1e-6


def test_walking_plan_round_trip(walked):
    mdp, records, plan = walked
    assert len(plan["steps"]) >= 5
    assert _fk_error(plan, mdp.robot) < 1e-6 and fk_error(plan, mdp.robot) < 1e-6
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


def test_kinematic_plan_has_unchecked_motion(walked):
    """A kinematic-only plan: every step has a motion (the certificate's untested sine candidate), marked
    unchecked, with the full TFM's verdict beside it; its check is ok (only FK and the swing path can fail it)."""
    mdp, records, plan = walked
    motions = [s["motion"] for s in plan["steps"]]
    assert all(m["stage"] == "unchecked" and m["checked"] is False and isinstance(m["tfm_feasible"], bool)
               for m in motions)
    report = plan["motion_check"]
    assert report["ok"] and report["checked_steps"] == 0 and report["unchecked_steps"] == len(motions)
    assert report["max_residual"] is None and report["unchecked_max_residual"] < 1e-9  # least-norm forces
    assert check_plan(plan) == report  # the JSON round trip changes nothing


def test_v1_reader_view(walked):
    """A schema-1 plan (no motions) is still checked, on FK only."""
    mdp, records, plan = walked
    v1 = copy.deepcopy(plan)
    v1["schema_version"] = 1
    del v1["motion_check"]
    for s in v1["steps"]:
        del s["motion"]
    report = check_plan(v1)
    assert report["ok"] and report["motionless_steps"] == len(v1["steps"]) and report["checked_steps"] == 0


def test_failing_plan_is_not_written(walked, tmp_path, monkeypatch, capsys):
    """main refuses a plan whose check fails: exit 1, the failures on stderr, no file."""
    mdp, records, plan = walked
    bad = copy.deepcopy(plan)
    bad["steps"][1]["motion"]["swing_feet"][3][0][2] += 0.01  # a swing sample off the lift rule
    monkeypatch.setattr(export, "export_plan", lambda *a, **k: bad)
    out = tmp_path / "plan.json"
    assert export.main(["--checkpoint", "unused.pt", "--out", str(out)]) == 1
    assert not out.exists()
    err = capsys.readouterr().err
    assert "fails its check" in err and "step 2: swing_feet" in err and "off the lift rule" in err
