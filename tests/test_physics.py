"""Physical transfer in MuJoCo (physics/, deploy.simulate): the behaviour a user relies on (issue 26).

Real MuJoCo, real TFM, shipped checkpoints, no mocks:

1. the robot stands on six piles under the controller without drifting;
2. a greedy straight walk on E1 decided by the TFM executes and transfers;
3. a fast kinematic-only plan on μ = 0.1, whose transitions the TFM rejects for the dynamics, slips;
4. an episode of the shipped E1 policy transfers through `deploy.simulate --checkpoint`, and a plan whose
   forces were tampered with is not executed as if it were valid;
5. bad input exits 2 with the reason on stderr;
6. a plan file written by `deploy.export` runs through `deploy.simulate --plan`;
7. `--png` writes a PNG where an offscreen OpenGL context can be made (skipped, saying why, where not).

The plans are built once per module (fixtures); the whole file runs in well under a minute on two cores.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from actors.episode import greedy_policy, record_episode
from actors.env import make_checker
from actors.mdp import PileMDP
from common.config import EnvConfig, RobotConfig
from common.plan import check_plan, load_plan
from common.transition import Reason
from deploy import export, simulate
from physics.executor import OUTCOMES, Simulation, execute_plan

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
E1_TFM = os.path.join(ROOT, "checkpoints", "E1_tfm")
AGGREGATE_KEYS = ("PTR", "ASR", "outcomes", "slip_max_mm", "com_rms_mm", "rtf")
SHIPPED = ["--checkpoint", E1_TFM, "--env", "E1", "--piles", "600", "--seed", "2"]
"""Episode 0 of evaluation seed 2 on E1/600: the shipped E1 TFM policy reaches the target in 17 steps and the
plan transfers (slip < 1 mm, CoM RMS ~1 mm)."""


def _greedy_plan(cfg: EnvConfig, seed: int, max_steps: int) -> tuple[dict, np.ndarray, list]:
    """(plan parsed back from strict JSON, its pile field, the records) of a greedy episode on reset seed `seed`."""
    mdp, checker = PileMDP(cfg), make_checker(cfg)
    records = record_episode(mdp, mdp.reset(seed), greedy_policy(mdp, checker, seed), checker, max_steps)
    plan = load_plan(json.loads(json.dumps(export.build_plan(mdp, records, tfm=checker.__self__), allow_nan=False)))
    return plan, np.asarray(plan["field"]["pile_positions"], float), records


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def walk():
    """A TFM-decided greedy walk on E1/600 (reset seed 4): 9 accepted tripod steps, about 0.3 m, to the target."""
    return _greedy_plan(EnvConfig(kind="E1", n_piles=600), seed=4, max_steps=40)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """`deploy.export --out plan.json` of the shipped episode (SHIPPED, episode 0): the file's path."""
    path = str(tmp_path_factory.mktemp("export") / "plan.json")
    assert export.main([*SHIPPED, "--episode", "0", "--out", path]) == 0
    return path


# ----- 1. standing ---------------------------------------------------------------------------------------------
def test_stands_on_six_piles(walk):
    """Placed at the plan's start pose and held there by the controller for 5 s, the trunk moves < 2 mm, stays
    at the planned height within a millimetre, and stands on its six feet only."""
    plan, piles, _ = walk
    sim = Simulation(plan, piles)
    sim.place_start()  # 0.5 s of settling under the same hold
    start = plan["start"]
    com, euler, feet = (np.asarray(start[k], float) for k in ("com", "euler", "feet"))
    d = sim.data
    settled, t0 = d.qpos[0:3].copy(), d.time
    for _ in range(int(round(5.0 / (sim.n_sub * sim.phys.timestep)))):
        sim.ctrl.hold(d, com, euler, feet)
        mujoco.mj_step(sim.model, d, nstep=sim.n_sub)
    assert d.time - t0 == pytest.approx(5.0, abs=0.01)
    assert np.linalg.norm(d.qpos[0:3] - settled) < 0.002
    assert np.linalg.norm(d.qpos[0:3] - com) < 0.001
    assert not sim.body_hits()
    feet_now = sim.feet()
    assert np.linalg.norm(feet_now[:, :2] - feet[:, :2], axis=1).max() < 0.002
    touching = {int(g) for pair in d.contact.geom[: d.ncon] for g in pair} & set(sim.foot_geom.tolist())
    assert len(touching) == 6  # every foot is in contact (with its pile: nothing else is near)


# ----- 2. a straight walk ----------------------------------------------------------------------------------------
def test_greedy_walk_transfers(walk):
    plan, piles, _ = walk
    assert plan["success"] and plan["motion_check"]["ok"] and len(plan["steps"]) >= 6
    assert all(s["motion"]["checked"] for s in plan["steps"])
    start, end = np.asarray(plan["start"]["com"]), np.asarray(plan["steps"][-1]["com"])
    assert np.linalg.norm(end[:2] - start[:2]) > 0.05  # it really walks
    ex = execute_plan(plan, piles)
    assert ex.outcome == "transferred" and ex.transferred and not ex.events, ex.events
    assert ex.steps_executed == len(plan["steps"])
    assert ex.slip_max_mm < 5.0 and ex.final_com_error_mm < 20.0 and ex.lift_max_mm < 5.0
    assert ex.sim_s == pytest.approx(sum(s["duration"] for s in plan["steps"]) + 0.5, rel=0.01)
    again = execute_plan(plan, piles)  # deterministic: the same plan executes the same way
    assert again.slip_max_mm == ex.slip_max_mm and again.com_rms_mm == ex.com_rms_mm


# ----- 3. what the TFM rejects slips -----------------------------------------------------------------------------
def test_friction_rejected_plan_slips():
    """A fast gait (T = 0.12 s) on μ = 0.1 planned with the kinematic check only: its least-norm forces leave the
    friction pyramid, the full TFM rejects its transitions for the dynamics, and executed it slips (or falls).
    With high friction the same motions slide much less: the slip is the friction's."""
    cfg = EnvConfig(kind="E1", n_piles=600, feasibility="kinematic",
                    robot=RobotConfig(friction=0.1, step_duration=0.12))
    plan, piles, records = _greedy_plan(cfg, seed=2, max_steps=6)
    report = plan["motion_check"]
    assert report["ok"] and report["checked_steps"] == 0 and report["unchecked_steps"] == len(plan["steps"]) >= 3
    assert report["unchecked_max_friction_ratio"] > 0.1
    assert all(s["motion"]["stage"] == "unchecked" and not s["motion"]["checked"] for s in plan["steps"])
    assert any(s["motion"]["tfm_feasible"] is False for s in plan["steps"])
    from feasibility_workers.tfm import TFM

    tfm = TFM(cfg.robot, cfg.tfm)
    verdicts = [tfm.check(r.proposal.request) for r in records if r.step.accepted]
    assert any(not v.feasible and v.reason == Reason.DYNAMICS for v in verdicts)

    ex = execute_plan(plan, piles)
    assert ex.outcome in ("slip", "fall") and not ex.transferred, ex.events[:3]
    assert ex.slip_max_mm > 5.0
    grippy = execute_plan(plan, piles, mu=1.0)
    assert grippy.slip_max_mm < ex.slip_max_mm / 2


# ----- 4. a shipped policy ---------------------------------------------------------------------------------------
def test_shipped_policy_episode_transfers(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert simulate.main([*SHIPPED, "--episodes", "1", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    agg = _last_json(capsys.readouterr().out)
    assert agg["PTR"] == 1.0 and agg["ASR"] == 1.0 and agg["outcomes"]["transferred"] == 1.0
    result = json.loads(out.read_text())
    (row,) = result["episodes"]
    assert row["planned"] and row["transferred"] and row["outcome"] == "transferred" and row["events"] == []
    assert row["steps_executed"] == row["plan_steps"] >= 5
    assert row["slip_max_mm"] < 5.0 and row["com_rms_mm"] < 5.0
    assert result["config"]["seed"] == 2 and result["aggregate"] == agg


def _tamper_forces(plan: dict) -> dict:
    """The plan with step 1's planned stance forces 1.5 times what the dynamics need."""
    bad = copy.deepcopy(plan)
    m = bad["steps"][0]["motion"]
    m["stance_forces"] = (1.5 * np.asarray(m["stance_forces"])).tolist()
    return bad


def test_tampered_forces_fail_the_check(exported):
    plan = load_plan(exported)
    assert check_plan(plan)["ok"]
    report = check_plan(_tamper_forces(plan))
    assert not report["ok"] and any(f.startswith("step 1: ") and "residual" in f for f in report["failures"])


def test_simulate_refuses_tampered_plan(exported, tmp_path, capsys):
    path = tmp_path / "tampered.json"
    path.write_text(json.dumps(_tamper_forces(load_plan(exported))))
    rc = simulate.main(["--plan", str(path), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "check" in err, (rc, err)


# ----- 5. bad input ----------------------------------------------------------------------------------------------
def _v1(plan: dict) -> dict:
    old = copy.deepcopy(plan)
    old["schema_version"] = 1
    old.pop("motion_check")
    for s in old["steps"]:
        s.pop("motion")
    return old


@pytest.mark.parametrize("content, message", [
    (None, "cannot read"),
    ("{\"schema\": \"hexapod-plan\",", "is not JSON"),
    (lambda p: {**p, "schema": "quadruped-plan"}, "schema is 'quadruped-plan'"),
    (_v1, "schema version 1 has no in-step motion"),
], ids=["unreadable", "not-json", "wrong-schema", "schema-v1"])
def test_bad_plan_file_exits_2(exported, tmp_path, capsys, content, message):
    path = tmp_path / "plan.json"
    if content is None:
        path = tmp_path / "missing.json"
    elif isinstance(content, str):
        path.write_text(content)
    else:
        path.write_text(json.dumps(content(load_plan(exported))))
    assert simulate.main(["--plan", str(path), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert "deploy.simulate: error:" in captured.err and message in captured.err, captured.err
    assert captured.out == ""


@pytest.mark.parametrize("argv, message", [
    (["--checkpoint", "no/such/checkpoint", "--env", "E1"], "checkpoint not found: no/such/checkpoint"),
    (["--checkpoint", E1_TFM], "--checkpoint needs --env"),
    (["--checkpoint", E1_TFM, "--env", "E1", "--set", "body.kp=1"], "expected physics.FIELD=V"),
    (["--checkpoint", E1_TFM, "--env", "E1", "--set", "physics.nope=1"], "PhysicsConfig has no field 'nope'"),
    (["--checkpoint", E1_TFM, "--env", "E1", "--set", "physics.kp=stiff"], "'stiff' is not a float"),
    (["--checkpoint", E1_TFM, "--env", "E1", "--set", "controller.min_ticks="], "expected physics.FIELD=V"),
    (["--checkpoint", E1_TFM, "--env", "E1", "--set", "physics.link_mass=0.1,0.1"], "is not a tuple"),
], ids=["missing-checkpoint", "no-env", "unknown-section", "unknown-field", "bad-value", "empty-value",
        "short-tuple"])
def test_bad_arguments_exit_2(argv, message, capsys):
    assert simulate.main([*argv, "--episodes", "1", "--workers", "1", "--quiet"]) == 2
    captured = capsys.readouterr()
    assert message in captured.err, captured.err
    assert captured.out == ""


def test_video_must_be_a_gif(exported, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)  # main sets it for --video; restored after the test
    with pytest.raises(SystemExit) as exc:
        simulate.main(["--plan", exported, "--video", str(tmp_path / "out.mp4")])
    assert exc.value.code == 2
    assert "--video writes an animated GIF" in capsys.readouterr().err
    assert not (tmp_path / "out.mp4").exists()


# ----- 6. plan file round trip -----------------------------------------------------------------------------------
def test_export_then_simulate_plan(exported, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert simulate.main(["--plan", exported, "--out", str(out)]) == 0
    agg = _last_json(capsys.readouterr().out)
    result = json.loads(out.read_text())
    assert result["aggregate"] == agg
    assert set(AGGREGATE_KEYS) <= set(agg) and set(agg["outcomes"]) == set(OUTCOMES)
    assert agg["PTR"] == 1.0 and agg["ASR"] == 1.0 and agg["rtf"] > 0
    (row,) = result["episodes"]
    assert row["outcome"] == "transferred" and row["plan_steps"] == len(load_plan(exported)["steps"])
    assert result["config"]["plan"] == os.path.abspath(exported)


# ----- 7. pictures -----------------------------------------------------------------------------------------------
def _gl_reason() -> str | None:
    """None if mujoco.Renderer gets an EGL context in a fresh process, else why not."""
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/>"
             "</worldbody></mujoco>'); r = mujoco.Renderer(m, 32, 32); r.update_scene(mujoco.MjData(m)); "
             "r.render(); r.close()")
    try:
        p = subprocess.run([sys.executable, "-c", probe], env={**os.environ, "MUJOCO_GL": "egl"},
                           capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "creating an EGL context timed out"
    if p.returncode:
        return f"no EGL context for offscreen rendering: {(p.stderr.strip().splitlines() or ['?'])[-1]}"
    return None


def test_png_filmstrip(exported, tmp_path):
    reason = _gl_reason()
    if reason:
        pytest.skip(reason)
    png, out = tmp_path / "film.png", tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "deploy.simulate", "--plan", exported, "--png", str(png),
                        "--out", str(out)], cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl"},
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "no pictures" not in p.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert _last_json(p.stdout)["PTR"] == 1.0
