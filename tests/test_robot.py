"""The hexapod model: kinematics round trips and the conservativeness of the kinematic boxes (eq. 7)."""

import numpy as np
import pytest

from common.config import RobotConfig
from common.robot import TRIPODS, Hexapod, euler_to_matrix, plane_attitude


@pytest.fixture(scope="module")
def robot():
    return Hexapod()


def test_joint_convention(robot):
    # femur 0, tibia -90°: tibia vertical, foot straight below the knee, coxa + femur out.
    p = robot.fk_leg([0.0, 0.0, -np.pi / 2])
    np.testing.assert_allclose(p, [0.06 + 0.12, 0.0, -0.13], atol=1e-12)


def test_fk_ik_round_trip_on_random_joint_samples(robot):
    rng = np.random.default_rng(1)
    cfg = robot.cfg
    for lo2, hi2, lo3, hi3 in cfg.knee_configs:
        q = np.column_stack([rng.uniform(*cfg.coxa_range, 2000), rng.uniform(lo2, hi2, 2000), rng.uniform(lo3, hi3, 2000)])
        p = robot.fk_leg(q)
        q_ik, ok = robot.ik_leg(p)
        assert ok.all()
        np.testing.assert_allclose(robot.fk_leg(q_ik), p, atol=1e-9)


def test_ik_rejects_out_of_range(robot):
    assert robot.ik(0, robot.hip_position[0] + [0.0, 0.0, -0.5]) is None  # too far
    # A foot straight sideways from the mounting direction needs a 90° coxa angle.
    side = robot.hip_position[0] + robot.leg_rot[0].T @ np.array([0.0, 0.18, -0.08])
    assert robot.ik(0, side) is None


@pytest.mark.parametrize("leg", range(6))
def test_box_is_conservative(robot, leg):
    """≥ 10,000 random points inside each box (plus its corners) are reachable, and IK reproduces them by FK."""
    rng = np.random.default_rng(leg)
    u = np.vstack([rng.uniform(-1, 1, (10_000, 3)), np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T])
    body = robot.box_center[leg] + (u * robot.box_half) @ robot.leg_rot[leg]  # leg frame → body frame
    for p in body[::997]:
        q = robot.ik(leg, p)
        assert q is not None
        np.testing.assert_allclose(robot.fk(leg, q), p, atol=1e-9)
    p_leg = (body - robot.hip_position[leg]) @ robot.leg_rot[leg].T
    q, ok = robot.ik_leg(p_leg)
    assert ok.all(), f"{(~ok).sum()} box points unreachable"
    np.testing.assert_allclose(robot.fk_leg(q), p_leg, atol=1e-9)
    cfg = robot.cfg
    assert np.all(np.abs(q[:, 0]) <= cfg.coxa_range[1] + 1e-9)


def test_box_is_not_trivially_small(robot):
    """Conservative but useful: the box keeps the requested height and a footprint of several cm."""
    assert 2 * robot.box_half[2] >= robot.cfg.box_min_height - 2 * robot.cfg.box_margin - 1e-9
    assert 2 * robot.box_half[0] > 0.03 and 2 * robot.box_half[1] > 0.10


def test_in_box_at_pose(robot):
    com, euler = np.array([0.6, 0.6, 0.1]), np.array([0.05, -0.08, 0.3])
    centres = robot.box_center_world(np.arange(6), com, euler)
    for leg in range(6):
        assert robot.in_box(leg, centres[leg], com, euler)
        # Step out along the leg's radial direction by more than the half size.
        radial = euler_to_matrix(euler) @ (robot.leg_rot[leg].T @ np.array([1.0, 0.0, 0.0]))
        assert not robot.in_box(leg, centres[leg] + 1.05 * robot.box_half[0] * radial, com, euler)


def test_tripods_and_geometry(robot):
    assert sorted(np.concatenate(TRIPODS).tolist()) == list(range(6))
    np.testing.assert_allclose(np.linalg.norm(robot.hip_position, axis=1), RobotConfig().body_length / 2)
    for legs in TRIPODS:  # each tripod's box centres surround the CoM
        xy = robot.box_center[legs, :2]
        assert np.linalg.norm(xy.mean(axis=0)) < 1e-9


def test_plane_attitude_matches_plane():
    pts = np.array([[0.3, 0.0, 0.02], [-0.1, 0.25, -0.01], [-0.1, -0.25, 0.03]])
    euler = plane_attitude(pts)
    n = euler_to_matrix(euler)[:, 2]
    assert abs(np.dot(n, pts[1] - pts[0])) < 1e-12 and abs(np.dot(n, pts[2] - pts[0])) < 1e-12
    assert euler[2] == 0.0
