"""common.plan: the lift rule, the independent check of TFM plans (default and dynamic regime), its refusal of
tampered plans (and which rows catch them), and load_plan's refusals."""

import copy
import json
import math

import numpy as np
import pytest

from actors.episode import greedy_policy, record_episode
from actors.env import make_checker
from actors.mdp import PileMDP
from common import plan as P
from common.config import EnvConfig, regime_robot
from common.robot import pyramid_friction
from deploy import export


def _plan(regime: str = "default", feasibility: str = "tfm", steps: int = 15):
    """(mdp, plan parsed back from strict JSON) of a greedy episode on E3 (reset seed 3)."""
    cfg = EnvConfig(kind="E3", n_piles=600, feasibility=feasibility, robot=regime_robot(regime))
    mdp, checker = PileMDP(cfg), make_checker(cfg)
    records = record_episode(mdp, mdp.reset(3), greedy_policy(mdp, checker, 3), checker, steps)
    plan = export.build_plan(mdp, records, tfm=checker.__self__)
    return mdp, P.load_plan(json.loads(json.dumps(plan, allow_nan=False)))


@pytest.fixture(scope="module")
def tfm_plan():
    return _plan()


@pytest.fixture(scope="module")
def dynamic_plan():
    return _plan("dynamic")


# ----- the lift rule ---------------------------------------------------------------------------------------------
def test_swing_path_ends_and_apex():
    p0, p1 = np.array([0.0, 0.0, 0.00]), np.array([0.10, 0.02, 0.025])
    for clearance in P.CLEARANCES:
        apex = P.swing_apex(p0, p1, None, clearance)
        assert apex == pytest.approx(max(p0[2], p1[2]) + clearance)
        tau = np.linspace(0.0, 1.0, 201)
        path = P.swing_point(p0, p1, apex, tau)
        assert path.shape == (201, 3)
        assert path[0] == pytest.approx(p0) and path[-1] == pytest.approx(p1)
        assert path[:, 2].max() == pytest.approx(apex)
        leave, land = tau <= P.MOVE_START, tau >= P.MOVE_END
        assert np.allclose(path[leave, :2], p0[:2]) and np.allclose(path[land, :2], p1[:2])  # vertical ends
        assert np.allclose(path[(tau >= P.LIFT_END) & (tau <= P.LOWER_START), 2], apex)  # the apex plateau
        rise, fall = path[tau <= P.LIFT_END, 2], path[tau >= P.LOWER_START, 2]
        assert np.all(np.diff(rise) >= -1e-12) and np.all(np.diff(fall) <= 1e-12)
    assert P.swing_point(p0, p1, 0.05, 0.5).shape == (3,)  # scalar τ → one point


def test_swing_clears_a_pile_in_between():
    p0, p1 = np.array([0.0, 0.0, 0.0]), np.array([0.12, 0.0, 0.0])
    piles = np.array([[0.06, 0.02, 0.04],    # within the 30 mm corridor, higher than both ends
                      [0.06, 0.05, 0.30],    # 50 mm off the segment: ignored
                      [0.20, 0.00, 0.30]])   # beyond p1 (distance to the segment 80 mm): ignored
    apex = P.swing_apex(p0, p1, piles, 0.015)
    assert apex == pytest.approx(0.04 + 0.015)
    path = P.swing_point(p0, p1, apex, np.linspace(0.0, 1.0, 401))
    near = np.linalg.norm(path[:, :2] - piles[0, :2], axis=1) <= P.CORRIDOR
    assert near.any() and path[near, 2].min() >= 0.04 + 0.01


# ----- the check on TFM plans ------------------------------------------------------------------------------------
def test_check_plan_ok_on_tfm_plan(tfm_plan):
    mdp, plan = tfm_plan
    report = P.check_plan(plan)
    assert report["ok"], report["failures"]
    assert report["checked_steps"] == len(plan["steps"]) >= 5 and report["unchecked_steps"] == 0
    assert report["max_residual"] <= 1e-4
    assert report["max_friction_ratio"] <= pyramid_friction(mdp.cfg.robot) + 1e-5
    assert report["max_box"] <= 1.0 + 1e-5 and report["max_fk_error_m"] < 1e-6
    assert report["min_normal_force_n"] >= 0.0
    assert report == plan["motion_check"]  # the export's report, reproduced from the JSON
    m = plan["steps"][0]["motion"]
    n = len(m["t"]) - 1
    assert len(m["swing_t"]) == 4 * n + 1 and np.asarray(m["stance_forces"]).shape == (n, 3, 3)
    assert all(s["motion"]["tfm_feasible"] is None for s in plan["steps"])


def test_dynamic_regime_plan_checks(dynamic_plan):
    """T = 0.12 s, μ = 0.15: the friction cones bind, the hop profile and the NLP give the witnesses."""
    mdp, plan = dynamic_plan
    mu = plan["robot"]["friction_pyramid"]
    assert plan["robot"]["friction"] == pytest.approx(0.15) and mu == pytest.approx(0.9 * 0.15 / math.sqrt(2))
    assert plan["robot"]["step_duration"] == pytest.approx(0.12)
    report = P.check_plan(plan)
    assert report["ok"], report["failures"]
    assert report["max_residual"] <= 1e-4
    profiles = {s["motion"]["profile"] for s in plan["steps"]}
    assert "hop" in profiles, profiles
    assert 0.9 * mu <= report["max_friction_ratio"] <= mu + 1e-5  # friction binds
    assert report["max_coulomb_ratio"] <= math.sqrt(2) * mu + 1e-5 <= 0.9 * 0.15 + 1e-5  # inside the margin's cone


def test_certifier_candidate_is_the_sine_witness(tfm_plan):
    """Certifier.candidate(profile="sine") is the point the certificate stage tests first."""
    from feasibility_workers.tfm import TFM

    mdp, plan = tfm_plan
    cfg = EnvConfig(kind="E3", n_piles=600)
    tfm = TFM(cfg.robot, cfg.tfm)
    state = mdp.reset(3)
    req = mdp.propose(state, np.array([0.5, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0])).request
    w = tfm.witness(req)
    assert w is not None and w.profile == "sine" and not w.lp
    assert np.allclose(tfm.certifier.candidate(req, tfm.mu), w.z, atol=1e-12)
    with pytest.raises(ValueError, match="profile must be one of"):
        tfm.certifier.candidate(req, tfm.mu, "square")


def _step_with_motion(plan):
    """A copy of the plan and its middle step's motion."""
    bad = copy.deepcopy(plan)
    step = bad["steps"][len(bad["steps"]) // 2]
    return bad, step, step["motion"]


def _scale_force(m):
    m["stance_forces"][4][1] = [1.3 * v for v in m["stance_forces"][4][1]]


def _flip_fx(m):
    k, j = np.unravel_index(np.abs(np.asarray(m["stance_forces"])[..., 0]).argmax(), (len(m["stance_forces"]), 3))
    m["stance_forces"][k][j][0] *= -1.0


def _move_swing_foot(m):
    m["swing_feet"][6][0][1] += 0.005


def _move_com(m):
    m["com"][3][0] += 0.002


def _bend_joint(m):
    m["joint_angles"][5][0][1] += 0.01


def _pull(m):
    m["stance_forces"][2][0][2] = -1.0


@pytest.mark.parametrize("tamper, rows", [
    (_scale_force, ["velocity residual", "angular velocity residual"]),  # Σ f and Σ (p − r) × f change
    (_flip_fx, ["velocity residual"]),
    (_move_swing_foot, ["off the lift rule"]),
    (_move_com, ["position residual"]),
    (_bend_joint, ["node FK error"]),
    (_pull, ["unilateral row"]),
])
def test_check_plan_refuses_tampering(tfm_plan, tamper, rows):
    mdp, plan = tfm_plan
    bad, step, m = _step_with_motion(plan)
    tamper(m)
    report = P.check_plan(bad)
    assert not report["ok"]
    for row in rows:
        assert any(f.startswith(f"step {step['index']}: ") and row in f for f in report["failures"]), \
            (row, report["failures"])


def test_unchecked_motion_fails_only_on_kinematics(tfm_plan):
    """The same tampered forces in a motion marked unchecked are reported, not failed; a bent joint still fails."""
    mdp, plan = tfm_plan
    bad, step, m = _step_with_motion(plan)
    m["checked"] = False
    _scale_force(m)
    report = P.check_plan(bad)
    assert report["ok"] and report["unchecked_max_residual"] > 1e-2 and report["unchecked_steps"] == 1
    _bend_joint(m)
    assert not P.check_plan(bad)["ok"]


def test_kinematic_plan_in_the_dynamic_regime():
    """Kinematic-only plans carry their unchecked motions; least-norm forces on wet piles slip, and the check
    says so without failing the plan."""
    mdp, plan = _plan("dynamic", "kinematic", 10)
    report = P.check_plan(plan)
    assert report["ok"] and report["unchecked_steps"] == len(plan["steps"]) and report["checked_steps"] == 0
    assert report["unchecked_max_friction_ratio"] > plan["robot"]["friction_pyramid"]
    assert all(isinstance(s["motion"]["tfm_feasible"], bool) for s in plan["steps"])
    assert any(not s["motion"]["tfm_feasible"] for s in plan["steps"])  # the full TFM rejects some of them


# ----- load_plan -------------------------------------------------------------------------------------------------
def _write(tmp_path, obj) -> str:
    path = tmp_path / "plan.json"
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return str(path)


def _del_step_key(p):
    del p["steps"][1]["feet"]


def _short_forces(p):
    p["steps"][0]["motion"]["stance_forces"].pop()


def _nan_com(p):
    p["steps"][0]["com"][0] = float("nan")


def _no_motion(p):
    del p["steps"][0]["motion"]


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.update(schema="quadruped-plan"), "schema is 'quadruped-plan', expected 'hexapod-plan'"),
    (lambda p: p.update(schema_version=3), "schema_version 3 is not readable"),
    (_del_step_key, "steps[1] has no key 'feet'"),
    (_no_motion, "steps[0] has no key 'motion'"),
    (_short_forces, "steps[0].motion.stance_forces has shape (9, 3, 3), expected (10, 3, 3)"),
])
def test_load_plan_rejects(tfm_plan, tmp_path, edit, message):
    bad = copy.deepcopy(tfm_plan[1])
    edit(bad)
    with pytest.raises(ValueError) as exc:
        P.load_plan(_write(tmp_path, bad))
    assert message in str(exc.value)


def test_load_plan_rejects_bad_files(tfm_plan, tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        P.load_plan(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="is not JSON"):
        P.load_plan(_write(tmp_path, '{"schema": "hexapod-plan",'))
    with pytest.raises(ValueError, match="is not JSON: non-standard JSON constant NaN"):
        P.load_plan(_write(tmp_path, '{"schema": NaN}'))
    bad = copy.deepcopy(tfm_plan[1])
    _nan_com(bad)
    with pytest.raises(ValueError, match=r"steps\[0\]\.com has non-finite entries"):
        P.load_plan(bad)  # a dict: NaN cannot come through JSON
    good = P.load_plan(_write(tmp_path, tfm_plan[1]))
    assert good["schema_version"] == 2 and len(good["steps"]) == len(tfm_plan[1]["steps"])
