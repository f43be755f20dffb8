"""The legs' mass in the planner (common.leg_dynamics, RobotConfig.leg_mass): the point masses sit where MuJoCo's
links put them, the wrench follows the legs' motion, the TFM's verdicts change where the legs' reaction uses the
friction the body needed, and check_plan re-derives the wrench a plan records."""

from __future__ import annotations

import copy
import dataclasses
import json

import mujoco
import numpy as np
import pytest
from conftest import UNCAPPED

from common import leg_dynamics as L
from common import plan as P
from common.config import RobotConfig, TFMConfig, regime_robot
from common.robot import TRIPODS, Hexapod
from feasibility_workers.refutation import friction_reach
from feasibility_workers.tfm import TFM
from physics.model import PhysicsConfig, build_xml
from tests.test_tfm import COM, make_request

DYNAMIC = regime_robot("dynamic")


def test_the_point_masses_are_mujocos_links():
    """Each leg's masses (LINK_SHARES × leg_mass) equal the MuJoCo model's link masses and sit at its geoms' centres
    for any joint angles."""
    phys, robot = PhysicsConfig(), Hexapod()
    m_c, m_f, m_t = phys.link_mass
    np.testing.assert_allclose(L.link_masses(robot.cfg), [m_c, m_f, 0.8 * m_t, 0.2 * m_t])
    model = mujoco.MjModel.from_xml_string(build_xml(robot.cfg, np.array([[0.5, 0.5, 0.0]]), phys=phys))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-0.7, 0.7, 6), rng.uniform(-0.7, 0.7, 6), rng.uniform(-2.2, -0.8, 6)])
    for leg in range(6):
        for j, name in enumerate(("coxa", "femur", "tibia")):
            data.joint(f"leg{leg + 1}_{name}").qpos = q[leg, j]
    mujoco.mj_kinematics(model, data)
    trunk, rot = data.body("trunk").xpos, data.body("trunk").xmat.reshape(3, 3)
    for leg in range(6):
        points = L.link_points(robot, leg, q[leg])
        geoms = ("coxa", "femur", "tibia", "foot")
        for point, geom in zip(points, geoms):
            geom = data.geom(f"leg{leg + 1}_{geom}").xpos
            np.testing.assert_allclose(trunk + rot @ point, geom, atol=1e-9)


def standing(robot: Hexapod, n: int = 10):
    """(feet (N+1, 6, 3), com, euler) of a body at rest over its box centres."""
    com, euler = np.tile(COM, (n + 1, 1)), np.zeros((n + 1, 3))
    feet = robot.box_center_world(np.arange(6), COM, np.zeros(3))
    return np.repeat(feet[None], n + 1, axis=0), com, euler


def test_standing_legs_only_weigh_and_massless_legs_nothing():
    robot = Hexapod()
    feet, com, euler = standing(robot)
    w = L.leg_wrench(robot, 0.5, feet, com, euler)
    np.testing.assert_allclose(w[:, 0:6], 0.0, atol=1e-12)  # no motion: no force, no inertial torque
    y = L.relative_positions(robot, feet[:1], com[:1], euler[:1])[0]
    first = np.einsum("p,lpc->c", L.link_masses(robot.cfg), y)
    np.testing.assert_allclose(w[:, 6:9], np.broadcast_to(first, w[:, 6:9].shape), atol=1e-12)
    massless = Hexapod(dataclasses.replace(robot.cfg, leg_mass=0.0))
    assert not L.leg_wrench(massless, 0.5, feet, com, euler).any()


def test_a_swing_pushes_the_trunk_back_then_forward_and_nets_nothing():
    """Body at rest, one tripod's feet swing 60 mm forward on the lift rule: the legs' reaction on the trunk is
    backward while they accelerate, forward while they brake, and sums to zero (rest to rest)."""
    robot = Hexapod(DYNAMIC)
    n, duration = 10, DYNAMIC.step_duration
    feet, com, euler = standing(robot, n)
    swing = TRIPODS[1]
    p0 = feet[0, swing]
    p1 = p0 + [0.06, 0.0, 0.0]
    t = np.linspace(0.0, duration, n + 1)
    feet[:, swing] = P.node_feet(TRIPODS[0], feet[0, TRIPODS[0]], swing, p0, p1, np.full(3, 0.015), t)[:, swing]
    w = L.leg_wrench(robot, duration, feet, com, euler)
    fx = w[:, 0]
    assert fx[: n // 2].min() < -0.2 and fx[n // 2 :].max() > 0.2  # newtons: ~1 % of the weight
    np.testing.assert_allclose(w[:, 0:3].sum(axis=0), 0.0, atol=1e-9)


@pytest.fixture(scope="module")
def tfms():
    massless = dataclasses.replace(DYNAMIC, leg_mass=0.0)
    return {"legs": TFM(DYNAMIC, TFMConfig(**UNCAPPED)), "massless": TFM(massless, TFMConfig(**UNCAPPED)),
            "reference": TFM(DYNAMIC, mode="reference")}


def test_the_legs_reaction_can_make_a_step_infeasible(tfms):
    """A body move at 0.8 of the friction reach while the swing legs swing 80 mm along it: feasible with massless
    legs; with the legs' reaction (against the body's push and brake) no stage and not the reference accept it."""
    robot = Hexapod(DYNAMIC)
    n, mu = TFMConfig().n_intervals, tfms["legs"].mu
    d = 0.8 * friction_reach(DYNAMIC.step_duration, mu, n, DYNAMIC.gravity, TFMConfig().check_tol)
    req = make_request(robot, COM, COM + [d, 0.0, 0.0], duration=DYNAMIC.step_duration)
    stance, swing = TRIPODS[0], TRIPODS[1]
    p1 = req.swing_feet  # the box centres at the target pose
    p0 = p1 - [0.08, 0.0, 0.0]
    legs = P.nominal_leg_wrench(robot, n, req.duration, req.com0, req.euler0, req.com1, req.euler1, stance,
                                req.stance_feet, swing, p0, p1, None)
    assert np.abs(legs[:, 0]).max() > 0.3
    massless = tfms["massless"].check(req)
    assert massless.feasible, massless.message
    with_legs = dataclasses.replace(req, leg_wrench=legs)
    for name in ("legs", "reference"):
        res = tfms[name].check(with_legs)
        assert not res.feasible, (name, res.message)


def test_check_plan_rederives_the_recorded_leg_wrench():
    """A dynamic-regime TFM plan records each step's leg wrench and check_plan passes it; a tampered wrench, or one
    removed, fails the step."""
    from tests.test_plan import _plan

    mdp, plan = _plan("dynamic", steps=6)
    assert mdp.cfg.robot.leg_mass > 0
    assert P.check_plan(plan)["ok"]
    step = next(s for s in plan["steps"] if s["motion"]["checked"])
    assert np.abs(np.asarray(step["motion"]["leg_wrench"])).max() > 0
    for change in ("tamper", "drop"):
        bad = copy.deepcopy(plan)
        motion = next(s for s in bad["steps"] if s["motion"]["checked"])["motion"]
        if change == "tamper":
            motion["leg_wrench"][3][0] += 0.5
        else:
            del motion["leg_wrench"]
        report = P.check_plan(json.loads(json.dumps(bad)))
        assert not report["ok"] and any("leg_wrench" in f for f in report["failures"]), (change, report["failures"])


def test_plans_of_the_older_model_are_read_with_it():
    """A plan whose robot config predates leg_mass / friction_margin / outer_pyramid is checked with massless legs
    and the paper's pyramid (common.plan.OLDER_MODEL), as it was planned."""
    plan = {"robot": {"config": {"friction": 0.15, "step_duration": 0.12}}}
    cfg = P.robot_config(plan)
    assert (cfg.leg_mass, cfg.friction_margin, cfg.outer_pyramid) == (0.0, 0.0, True)
    now = {"robot": {"config": dataclasses.asdict(RobotConfig())}}
    assert P.robot_config(json.loads(json.dumps(now))) == RobotConfig()
