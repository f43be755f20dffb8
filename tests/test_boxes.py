"""Several kinematic boxes per leg (RobotConfig.box_count, issue 16): each box is reachable by IK, the union
reaches more, and the robot, the TFM's endpoint check and NLP rows, and the MDP's reach search agree on which box
a stance foot keeps."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import EnvConfig, RobotConfig, TFMConfig, parse_overrides, with_switches
from common.robot import TRIPODS, Hexapod, euler_to_matrix
from common.transition import Reason, TransitionRequest
from feasibility_workers.tfm import TFM, endpoint_check, stance_boxes

from conftest import UNCAPPED

COM = np.array([0.6, 0.6, 0.12])


@pytest.fixture(scope="module")
def three() -> Hexapod:
    return Hexapod(RobotConfig(box_count=3))


def world_feet(robot, legs, box, coords, com, euler=np.zeros(3)) -> np.ndarray:
    """World feet at box-normalised coordinates `coords` (k, 3) of box `box` of each leg."""
    centres, halves = robot.box_rows(legs, np.full(len(legs), box))
    body = centres + np.einsum("kb,kba->ka", coords * halves, robot.leg_rot[legs])
    return np.asarray(com) + body @ euler_to_matrix(euler).T


def test_every_box_is_reachable_and_the_first_is_the_single_box(three):
    one = Hexapod()
    np.testing.assert_allclose(three.boxes_center_leg[0], one.box_center_leg)
    np.testing.assert_allclose(three.boxes_half[0], one.box_half)
    rng = np.random.default_rng(0)
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
    for b in range(3):
        u = np.vstack([rng.uniform(-1, 1, (5000, 3)), corners])
        q, ok = three.ik_leg(three.boxes_center_leg[b] + u * three.boxes_half[b])
        assert ok.all(), f"box {b}: {(~ok).sum()} points unreachable"
        assert 2 * three.boxes_half[b, 2] >= three.cfg.box_min_height - 2 * three.cfg.box_margin - 1e-9
        lo0, hi0 = three.boxes_center_leg[0, 2] + np.array([-1, 1]) * three.boxes_half[0, 2]
        lo, hi = three.boxes_center_leg[b, 2] + np.array([-1, 1]) * three.boxes_half[b, 2]
        assert lo < hi0 and hi > lo0, "a further box overlaps the first's height interval"
    # the union reaches points the first box does not: a fifth or more of each further box lies outside box 0
    one = Hexapod()
    for b in (1, 2):
        feet = world_feet(three, np.zeros(500, dtype=int), b, rng.uniform(-1, 1, (500, 3)), COM)
        legs = np.zeros(500, dtype=int)
        assert three.reachable(legs, feet, COM, np.zeros(3)).all()
        assert (~one.reachable(legs, feet, COM, np.zeros(3))).mean() > 0.2
        assert np.all(three.box_metric(legs, feet, COM, np.zeros(3)) <= 1.0)


def test_a_stance_foot_keeps_one_box_for_the_whole_transition(three):
    """Inside box 1 at both ends: kinematically valid, and the NLP's stance rows use box 1. In box 1 only at the
    start and box 0 only at the end (no box holds it at both): KINEMATIC_END, though each end is reachable."""
    legs, swing = TRIPODS[0], TRIPODS[1]
    feet = world_feet(three, legs, 1, np.zeros((3, 3)), COM)
    req = TransitionRequest(COM, np.zeros(3), COM, np.zeros(3), feet, three.box_center_world(swing, COM, np.zeros(3)),
                            0, 0.5)
    assert endpoint_check(three, req) is None
    assert endpoint_check(Hexapod(), req) is Reason.KINEMATIC_START
    centres, halves = stance_boxes(three, req)
    np.testing.assert_allclose(halves, three.box_rows(legs, [1, 1, 1])[1])
    tfm = TFM(RobotConfig(box_count=3), TFMConfig(certificate=False, refutation=False, hop_bound=False, **UNCAPPED))
    result = tfm.check(req, with_trajectory=True)
    assert result.feasible, result
    xs, us = result.trajectory["x"], result.trajectory["f"] / (tfm.robot.cfg.mass * tfm.robot.cfg.gravity)
    assert tfm.constraint_violation(req, xs, us) <= tfm.cfg.check_tol
    # a foot 150 mm out and 60 mm below the hip lies in box 1 only; the body raised by 30 mm puts it 90 mm below,
    # outside box 1 but inside box 0: reachable at both ends, in no one box at both
    feet = three.hip_position[legs] + np.einsum("kb,kba->ka", np.tile([0.150, 0.0, -0.060], (3, 1)),
                                                three.leg_rot[legs])
    com1 = COM + [0.0, 0.0, 0.030]
    feet = COM + feet
    assert three.reachable(legs, feet, COM, np.zeros(3)).all() and three.reachable(legs, feet, com1, np.zeros(3)).all()
    assert np.all(three.common_box(legs, feet, COM, np.zeros(3), com1, np.zeros(3)) < 0)
    moved = TransitionRequest(COM, np.zeros(3), com1, np.zeros(3), feet,
                              three.box_center_world(swing, com1, np.zeros(3)), 0, 0.5)
    assert endpoint_check(three, moved) is Reason.KINEMATIC_END
    assert endpoint_check(Hexapod(), moved) is Reason.KINEMATIC_START


def test_the_reach_search_and_the_endpoint_check_agree():
    """For random states of an E2 walk and random body moves, ReachSearch.feasible's stance condition is the
    endpoint check's: a move it accepts passes the stance rows (one box at both ends) with a swing pile found."""
    from actors.mdp import PileMDP

    mdp = PileMDP(EnvConfig(kind="E2", n_piles=400, robot=RobotConfig(box_count=3)))
    rng = np.random.default_rng(3)
    agreed = tried = 0
    for ep in range(4):
        s = mdp.reset(ep)
        for _ in range(15):
            moves = np.hstack([rng.uniform(-1, 1, (40, 3)) * mdp.scale[:3], np.zeros((40, 2))])
            ok = mdp.reach.feasible(s.episode.terrain, s, moves)
            for m, good in zip(moves, ok):
                stance_ok = np.all(mdp.robot.common_box(s.stance_legs, s.feet[s.stance_legs], s.com, s.euler,
                                                        s.com + m[:3], s.euler) >= 0)
                if good:
                    assert stance_ok
                    agreed += 1
                tried += 1
            result = mdp.step(s, rng.uniform(-1, 1, 8), lambda r: TFM(mdp.cfg.robot).kinematic_check(r))[0]
            s = result.state
    assert agreed > 0.05 * tried  # the search accepts moves at all


def test_robot_switches_are_parsed_and_applied():
    over = parse_overrides(["env.robot.box_count=3", "env.cramped_landing=0.25"])["env"]
    assert over == {"robot.box_count": 3, "cramped_landing": 0.25}
    cfg = with_switches(EnvConfig(kind="E2"), over)
    assert cfg.robot.box_count == 3 and cfg.cramped_landing == 0.25 and cfg.kind == "E2"
    for bad, why in (("env.robot.knee_configs=1", "not a scalar"), ("env.robot.nope=1", "no such field"),
                     ("env.robot.box_count=x", "not a int")):
        with pytest.raises(SystemExit, match=why):
            parse_overrides([bad])
