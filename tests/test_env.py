"""The pile MDP and its TorchRL wrapper: rewards, foothold selection, transitions, resets, replay, specs."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from actors.env import make_env
from actors.mdp import BOUNDARY, STALL_MOVE, STANCE_BISECTIONS, PileMDP, State
from common.rollout import REASON_CODES
from common.config import EnvConfig
from common.robot import TRIPODS
from common.terrain import Terrain
from common.transition import FeasibilityResult, Reason

CFG = EnvConfig()


@pytest.fixture(scope="module")
def mdp():
    return PileMDP(CFG)


def hand_state(mdp, target=(1.0, 0.6), start=(0.3, 0.6), com=(0.6, 0.6, 0.088), extra_piles=()):
    """A flat field with one pile under every box centre at the level pose over `com`, plus `extra_piles`."""
    com = np.array(com)
    feet = mdp.robot.box_center_world(np.arange(6), com, np.zeros(3))
    feet[:, 2] = 0.0
    piles = np.vstack([feet, np.asarray(extra_piles, float).reshape(-1, 3)])
    terrain = Terrain("E1", 0, piles, (0.0, 1.2, 0.0, 1.2))
    ep = mdp._episode(terrain, 1, np.array(target), np.array(start))
    return State(ep, com, np.zeros(3), feet, tripod=0)


def ok():
    return FeasibilityResult(True, Reason.OK)


def test_distance_reward_is_eq5(mdp):
    s = hand_state(mdp, target=(1.0, 0.6), start=(0.3, 0.6), com=(0.6, 0.7, 0.088))
    expected = -((0.6 - 1.0) ** 2 + (0.7 - 0.6) ** 2) / ((0.3 - 1.0) ** 2 + 0.0)
    assert mdp.distance_reward(s) == pytest.approx(expected, rel=1e-12)


def test_penalties_by_reason(mdp):
    s = hand_state(mdp)
    p = mdp.propose(s, np.zeros(8))
    r_d = mdp.distance_reward(s)
    kin = mdp.commit(s, p, FeasibilityResult(False, Reason.KINEMATIC_END))
    dyn = mdp.commit(s, p, FeasibilityResult(False, Reason.DYNAMICS))
    assert kin.reward == pytest.approx(CFG.reward_kinematic + r_d)
    assert dyn.reward == pytest.approx(CFG.reward_feasibility + r_d)
    assert (kin.reason, dyn.reason) == ("kinematic_end", "dynamics")
    assert not kin.accepted and not dyn.accepted


def test_boundary_penalty_keeps_state(mdp):
    s = hand_state(mdp, com=(1.19, 0.6, 0.088), start=(0.3, 0.6), target=(0.6, 0.3))
    p = mdp.propose(s, np.array([1.0, 0, 0, 0, 0, 0, 0, 0]))
    assert p.request is None
    st = mdp.commit(s, p, None)
    assert st.reason == BOUNDARY and not st.accepted
    assert st.reward == pytest.approx(CFG.reward_boundary + mdp.distance_reward(s))
    np.testing.assert_array_equal(st.state.com, s.com)


def test_goal_terminates_with_goal_reward(mdp):
    s = hand_state(mdp, target=(0.62, 0.6), start=(0.3, 0.6), com=(0.5, 0.6, 0.088))
    p = mdp.propose(s, np.array([1.0, 0, 0, 0, 0, -1, -1, -1]))  # +40 mm: inside the 100 mm target area
    st = mdp.commit(s, p, ok())
    assert st.terminated and st.success and not st.truncated
    assert st.reward == pytest.approx(CFG.reward_goal + mdp.distance_reward(st.state))


def test_truncation_at_max_steps(mdp):
    s = hand_state(mdp)
    s = State(s.episode, s.com, s.euler, s.feet, 0, step=CFG.max_steps - 1)
    st = mdp.commit(s, mdp.propose(s, np.zeros(8)), FeasibilityResult(False, Reason.DYNAMICS))
    assert st.truncated and not st.terminated


def _row_of_piles(mdp):
    """Around swing leg 2's box centre, piles at known distances 10, 20, ..., 60 mm along y (its radial axis:
    the box is 2 × 23.8 mm deep there, so the foot pile and the 10 and 20 mm ones are inside, the rest not)."""
    com = np.array([0.6, 0.6, 0.088])
    leg = TRIPODS[1][0]
    centre = mdp.robot.box_center_world([leg], com, np.zeros(3))[0]
    extra = [[centre[0], centre[1] + 0.01 * (i + 1), 0.0] for i in range(6)]
    return leg, hand_state(mdp, extra_piles=extra)


def test_foothold_selection_picks_kth_nearest():
    """The literal eq. (3) (selector_mapping "all"): k picks the ⌊n_p (k+1)/2⌋-th nearest (swings unchecked: the
    hand-made row's piles overlap, so no swing could land by the lift rule's clearance)."""
    mdp = PileMDP(EnvConfig(selector_mapping="all", swing_path=False))
    leg, s = _row_of_piles(mdp)
    n_p = CFG.n_candidates
    for k in (-1.0, -0.61, -0.2, 0.0, 0.39, 0.999, 1.0):
        a = np.zeros(8)
        a[5] = k
        p = mdp.propose(s, a)
        rank = min(int(np.floor(n_p * (k + 1) / 2)), n_p - 1)
        expected = [leg] + list(range(6, 12))  # pile index of rank 0 (the foot pile), 1, 2, ...
        assert p.swing_piles[0] == expected[rank], (k, rank)


def test_reachable_mapping_never_picks_a_pile_outside_the_box():
    """selector_mapping "reachable" (the default): k ranges over the candidates inside the box, here the foot pile
    and the 10 and 20 mm ones, so every k gives a foothold the endpoint check accepts (swings unchecked, as
    above)."""
    mdp = PileMDP(EnvConfig(swing_path=False))
    leg, s = _row_of_piles(mdp)
    for k, rank in ((-1.0, 0), (-0.4, 0), (-0.3, 1), (0.3, 1), (0.34, 2), (1.0, 2)):
        a = np.zeros(8)
        a[5] = k
        p = mdp.propose(s, a)
        assert p.swing_piles[0] == [leg, 6, 7][rank], (k, rank)
        assert mdp.robot.in_box(leg, p.request.swing_feet[0], p.com, p.euler)


def test_feasible_step_swaps_tripods_and_moves_feet(mdp):
    s = hand_state(mdp)
    p = mdp.propose(s, np.array([0.5, 0, 0, 0, 0, -1, -1, -1]))
    st = mdp.commit(s, p, ok())
    n = st.state
    assert st.accepted and n.tripod == 1 and n.step == 1
    np.testing.assert_allclose(n.com, s.com + [0.5 * CFG.max_dcom_xy, 0, 0])
    np.testing.assert_array_equal(n.feet[TRIPODS[1]], p.request.swing_feet)
    np.testing.assert_array_equal(n.feet[TRIPODS[0]], s.feet[TRIPODS[0]])
    # The next proposal asks the other tripod to swing.
    assert mdp.propose(n, np.zeros(8)).request.stance_tripod == 1


def test_infeasible_step_leaves_state_unchanged(mdp):
    s = hand_state(mdp)
    st = mdp.commit(s, mdp.propose(s, np.full(8, 0.7)), FeasibilityResult(False, Reason.DYNAMICS))
    n = st.state
    for f in ("com", "euler", "feet"):
        np.testing.assert_array_equal(getattr(n, f), getattr(s, f))
    assert n.tripod == s.tripod and n.episode is s.episode and n.step == s.step + 1


def test_dynamics_backoff_shortens_a_repeated_move_until_a_step_is_accepted():
    """EnvConfig.dynamics_backoff: after k consecutive rejections for the dynamics the same action asks for a
    move 0.7^k as long; a kinematic rejection does not count, an accepted step starts over; 0 turns it off."""
    mdp = PileMDP(EnvConfig(stance_projection=False, reach_projection=False, stall_escape=False, cramped_landing=0))
    s = hand_state(mdp)
    a = np.array([0.2, 0.1, 0.0, 0.0, 0.0, -1, -1, -1])
    move = lambda m, st: np.linalg.norm(m.propose(st, a).com - st.com)  # noqa: E731
    full = move(mdp, s)
    dyn, kin = FeasibilityResult(False, Reason.DYNAMICS), FeasibilityResult(False, Reason.KINEMATIC_END)
    s1 = mdp.commit(s, mdp.propose(s, a), dyn).state
    s2 = mdp.commit(s1, mdp.propose(s1, a), dyn).state
    assert (s1.refused, s2.refused) == (1, 2)
    np.testing.assert_allclose([move(mdp, s1), move(mdp, s2)], [0.7 * full, 0.49 * full], rtol=1e-9)
    assert mdp.commit(s2, mdp.propose(s2, a), kin).state.refused == 0
    assert mdp.commit(s2, mdp.propose(s2, a), ok()).state.refused == 0
    off = PileMDP(EnvConfig(stance_projection=False, reach_projection=False, stall_escape=False, cramped_landing=0,
                            dynamics_backoff=0.0))
    np.testing.assert_allclose(move(off, s2), full, rtol=1e-9)
    with pytest.raises(ValueError, match="dynamics_backoff"):
        PileMDP(EnvConfig(dynamics_backoff=1.0))


@pytest.mark.parametrize("kind", ["E1", "E2", "E3", "E4"])
def test_resets_valid(kind):
    """1,000 seeded resets: every initial stance foot inside its box, start and target inside the field."""
    m = PileMDP(EnvConfig(kind=kind, n_piles=400 if kind == "E2" else 600))
    for seed in range(1000):
        s = m.reset(seed)
        legs = s.stance_legs
        assert np.all(np.abs(m.robot.box_coords(legs, s.feet[legs], s.com, s.euler)) <= 1.0)
        t = s.episode.terrain
        assert t.contains(s.episode.target) and t.contains(s.com)
        assert np.linalg.norm(s.episode.target - s.com[:2]) >= CFG.min_start_target - 1e-3
        # Feet stand on piles.
        assert np.all(np.min(np.abs(s.feet[legs][:, None] - t.piles[None]).sum(-1), axis=1) == 0)


def test_observation_layout(mdp):
    s = mdp.reset(5)
    o = mdp.observe(s)
    n = s.episode.terrain.n
    assert o["pile_mask"].sum() == n and not o["piles"][n:].any()
    assert np.all(o["knn"][:n] < n)
    # local piles are ranked like the foothold candidates: by the ∞-norm of their box coordinates
    np.testing.assert_array_equal(o["local_idx"][:, : CFG.n_candidates],
                                  [mdp.candidates(s.episode.terrain, leg, s.com, s.euler, CFG.n_candidates)
                                   for leg in s.swing_legs])
    assert np.all(np.diff(np.abs(o["local_rel"]).max(-1), axis=1) >= 0)


def test_same_seed_same_actions_same_trajectory():
    actions = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (40, 8)), dtype=torch.float32)

    def run(seed):
        env = make_env("E2", 500, seed=seed, feasibility="tfm")
        td = env.reset()
        out = []
        for a in actions:
            td["action"] = a
            td = env.step(td)
            out.append((td["next", "proprio"].clone(), td["next", "reward"].item(), td["next", "reason"].item()))
            td = env.step_mdp(td) if not td["next", "done"].item() else env.reset()
        return out

    a, b, c = run(3), run(3), run(4)
    assert all(torch.equal(x[0], y[0]) and x[1:] == y[1:] for x, y in zip(a, b))
    assert not all(torch.equal(x[0], y[0]) for x, y in zip(a, c))


def test_propose_commit_replay_matches_step():
    """A stored verdict replayed through propose/commit gives the same next state as the env's own _step."""
    env = make_env("E1", 600, seed=1, feasibility="tfm")
    env.reset()
    rng = np.random.default_rng(2)
    accepted = 0
    for _ in range(30):
        s0 = env.state
        a = rng.uniform(-1, 1, 8)
        a[5:] = -1  # nearest piles: some steps are accepted
        a[:5] *= 0.3
        a = a.astype(np.float32)  # what the env receives through its float32 action spec
        prop = env.mdp.propose(s0, a)
        stored = None if prop.request is None else env.checker(prop.request)
        td = env.step(_action_td(env, a))
        replay = env.mdp.commit(s0, env.mdp.propose(s0, a), stored)
        for f in ("com", "euler", "feet"):
            np.testing.assert_array_equal(getattr(replay.state, f), getattr(env.state, f))
        assert td["next", "reward"].item() == pytest.approx(replay.reward, abs=1e-6)
        accepted += replay.accepted
        if replay.terminated or replay.truncated:
            env.reset()
    assert accepted > 0


def _action_td(env, a):
    td = env.observation_spec.zero()
    td["action"] = torch.as_tensor(a, dtype=torch.float32)
    return td


@pytest.mark.parametrize("kind", ["E1", "E2", "E3", "E4"])
def test_check_env_specs(kind):
    check_env_specs(make_env(kind, 600, seed=0, feasibility="tfm"))


def test_reason_codes_cover_all_reasons():
    assert set(REASON_CODES) == {r.value for r in Reason} | {BOUNDARY}


def test_bad_action_is_rejected(mdp):
    with pytest.raises(ValueError, match="8 finite"):
        mdp.propose(hand_state(mdp), np.full(8, np.nan))
    with pytest.raises(ValueError, match="feasibility"):
        make_env("E1", feasibility="magic")


def test_box_metric_ranks_piles_inside_the_box_first(mdp):
    """A pile 28 mm off the box centre across the box's narrow side (half 23.8 mm: outside) is nearer than one
    60 mm off along its long side (half 91 mm: inside); the box metric ranks the inside one first."""
    com = np.array([0.6, 0.6, 0.088])
    leg = TRIPODS[1][0]
    centre = mdp.robot.box_center_world([leg], com, np.zeros(3))[0]
    radial = mdp.robot.leg_rot[leg][0]  # leg-frame x (the box's narrow side) in the level body = world frame
    along = mdp.robot.leg_rot[leg][1]
    outside = centre + 0.028 * radial
    inside = centre + 0.060 * along
    s = hand_state(mdp, extra_piles=[[*outside[:2], 0.0], [*inside[:2], 0.0]])
    terrain = s.episode.terrain
    n = len(terrain.piles)
    box = mdp.candidates(terrain, leg, com, np.zeros(3), 3)
    euclid = PileMDP(EnvConfig(candidate_metric="euclidean")).candidates(terrain, leg, com, np.zeros(3), 3)
    assert list(box[:3]) == [leg, n - 1, n - 2]
    assert list(euclid[:3]) == [leg, n - 2, n - 1]
    assert mdp.robot.in_box(leg, terrain.piles[n - 1], com, np.zeros(3))
    assert not mdp.robot.in_box(leg, terrain.piles[n - 2], com, np.zeros(3))


def test_stance_projection_shortens_the_move_to_the_box_edge():
    """A full diagonal move would take a stance foot out of its box: with the projection the body moves along
    the same direction to the box edge (within 1/2^STANCE_BISECTIONS of the move), without it the whole way."""
    mdp = PileMDP(EnvConfig(stance_slide=False))
    s = hand_state(mdp)
    a = np.array([1.0, 1.0, 0.5, 0.0, 0.0, -1, -1, -1])
    full = a[:3] * [CFG.max_dcom_xy, CFG.max_dcom_xy, CFG.max_dcom_z]
    p = mdp.propose(s, a)
    d = p.com - s.com
    t = np.linalg.norm(d) / np.linalg.norm(full)
    assert 0.2 < t < 1.0
    np.testing.assert_allclose(d / np.linalg.norm(d), full / np.linalg.norm(full), atol=1e-12)
    legs = s.stance_legs
    u = np.abs(mdp.robot.box_coords(legs, s.feet[legs], p.com, p.euler)).max()
    t_more = t + 2.0**-STANCE_BISECTIONS * 1.01
    u_more = np.abs(mdp.robot.box_coords(legs, s.feet[legs], s.com + full * t_more, p.euler)).max()
    assert u <= 1.0 < u_more
    raw = PileMDP(EnvConfig(stance_projection=False, reach_projection=False)).propose(s, a)
    np.testing.assert_allclose(raw.com - s.com, full)


def test_stance_slide_keeps_the_unblocked_part_of_the_move(mdp):
    """The same diagonal move with stance_slide (the default): after the shortening the rest slides along the
    face it met, so the body gets further, in a different direction, with the stance feet still inside."""
    s = hand_state(mdp)
    a = np.array([1.0, 1.0, 0.5, 0.0, 0.0, -1, -1, -1])
    short = PileMDP(EnvConfig(stance_slide=False, reach_projection=False)).propose(s, a).com - s.com
    slid = PileMDP(EnvConfig(reach_projection=False, stall_escape=False)).propose(s, a).com - s.com
    legs = s.stance_legs
    assert np.abs(mdp.robot.box_coords(legs, s.feet[legs], s.com + slid, np.zeros(3))).max() <= 1.0
    assert np.linalg.norm(slid) > np.linalg.norm(short) + 1e-3
    assert np.dot(slid, short) / (np.linalg.norm(slid) * np.linalg.norm(short)) < 1 - 1e-6
    full = a[:3] * [CFG.max_dcom_xy, CFG.max_dcom_xy, CFG.max_dcom_z]
    assert np.dot(slid, full) > np.dot(short, full)  # further along what was asked for


def test_a_blocked_component_no_longer_stops_the_whole_move(mdp):
    """A stance foot at its box's face: a move with a small component into the face and a large one along it.
    The shortening alone keeps the body where it is; the slide moves it along the face."""
    s = hand_state(mdp)
    legs = s.stance_legs
    # push the body until a stance foot meets a face, then ask for more of that plus a sideways move
    push = np.array([0.0, 1.0, 0.0, 0.0, 0.0, -1, -1, -1])
    s = mdp.commit(s, mdp.propose(s, push), ok()).state  # tripods swap: the new stance was the swing tripod
    s = State(s.episode, s.com, s.euler, s.feet, tripod=1 - s.tripod)  # same stance feet again, now at a face
    assert np.abs(mdp.robot.box_coords(legs, s.feet[legs], s.com, s.euler)).max() > 0.97
    a = np.array([1.0, 0.3, 0.0, 0.0, 0.0, -1, -1, -1])
    shortened = PileMDP(EnvConfig(stance_slide=False, reach_projection=False, stall_escape=False)).propose(s, a).com - s.com
    slid = PileMDP(EnvConfig(reach_projection=False, stall_escape=False)).propose(s, a).com - s.com
    assert np.linalg.norm(shortened) < 2e-3 < 0.02 < slid[0]


def test_rejections_enter_the_observation_and_reset_on_acceptance(mdp):
    from common.observation import PROPRIO_LAYOUT

    names = [n for n, k in PROPRIO_LAYOUT for _ in range(k)]
    i = names.index("rejections")
    s = mdp.reset(3)
    assert mdp.observe(s)["proprio"][i] == 0.0
    no = FeasibilityResult(False, Reason.DYNAMICS)
    for _ in range(2):
        s = mdp.commit(s, mdp.propose(s, np.zeros(8)), no).state
    assert s.rejections == 2 and mdp.observe(s)["proprio"][i] == pytest.approx(0.2)
    s = mdp.commit(s, mdp.propose(s, np.array([0.2, 0, 0, 0, 0, -1, -1, -1])), ok()).state
    assert s.rejections == 0 and mdp.observe(s)["proprio"][i] == 0.0


def stalled_state(mdp):
    """A stance foot pushed to its box's face (as above), on a field with one more pile per swing leg, as far
    ahead of its box centre as the leg's foot is behind it (a little farther), and a row of piles far away (so
    that the observation has its n_local); and a further push (a = +y, rank 0)."""
    push = np.array([0.0, 1.0, 0.0, 0.0, 0.0, -1, -1, -1])
    s = hand_state(mdp)
    s = mdp.commit(s, mdp.propose(s, push), ok()).state
    swing = TRIPODS[s.tripod]  # after the swap back below, these legs swing
    intended = s.com + push[:3] * [CFG.max_dcom_xy, CFG.max_dcom_xy, CFG.max_dcom_z]
    here = mdp.robot.box_center_world(swing, s.com, s.euler)
    extra = here + 1.05 * (here - s.feet[swing])  # a little farther from the centre than the foot, ahead of it
    extra[:, 2] = 0.0
    far = np.stack([np.linspace(0.05, 1.15, 16), np.full(16, 0.05), np.zeros(16)], axis=1)  # n_local piles
    terrain = Terrain("E1", 0, np.vstack([s.episode.terrain.piles, far, extra]), (0.0, 1.2, 0.0, 1.2))
    ep = mdp._episode(terrain, 1, s.episode.target, s.episode.start)
    return State(ep, s.com, s.euler, s.feet, tripod=1 - s.tripod), push, intended


@pytest.mark.parametrize("ranking", ["intended", "reached"])
def test_a_move_the_stance_boxes_block_lands_the_swing_feet_towards_it(ranking):
    """The body cannot move as asked (the stance boxes cut the move to nothing). "intended" ranks the piles
    inside each swing box by the box at the pose asked for, so rank 0 is the new pile towards the move;
    "reached" keeps the pile the foot already stands on (the step in place a deterministic policy repeats)."""
    mdp = PileMDP(EnvConfig(reach_projection=False, stall_escape=False, cramped_landing=0.0,
                            selector_ranking=ranking))
    s, push, intended = stalled_state(mdp)
    p = mdp.propose(s, push)
    assert np.linalg.norm(p.com - s.com) < 1e-3
    terrain, swing = s.episode.terrain, s.swing_legs
    picked = terrain.piles[p.swing_piles]
    assert np.abs(mdp.robot.box_coords(swing, picked, p.com, p.euler)).max() <= 1.0  # reachable where it is
    new = np.arange(terrain.n - 3, terrain.n)  # the added piles, in the order of `swing`
    inside_new = np.all(np.abs(mdp.robot.box_coords(swing, terrain.piles[new], p.com, p.euler)) <= 1.0, axis=1)
    assert inside_new.any()
    if ranking == "intended":
        np.testing.assert_array_equal(p.swing_piles[inside_new], new[inside_new])
    else:
        np.testing.assert_allclose(picked, s.feet[swing])


@pytest.mark.parametrize("count_stalls", [True, False])
def test_a_step_in_place_counts_like_a_rejection(count_stalls):
    """An accepted step that leaves the CoM where it was raises the observation's "rejections" entry (with
    count_stalls), so the next observation differs; a step that moves resets it."""
    from common.observation import PROPRIO_LAYOUT

    i = [n for n, k in PROPRIO_LAYOUT for _ in range(k)].index("rejections")
    mdp = PileMDP(EnvConfig(reach_projection=False, stall_escape=False, count_stalls=count_stalls))
    s, push, _ = stalled_state(mdp)
    step = mdp.commit(s, mdp.propose(s, push), ok())
    assert step.accepted
    assert step.state.rejections == int(count_stalls)
    assert mdp.observe(step.state)["proprio"][i] == pytest.approx(0.1 * count_stalls)
    back = np.array([0.0, -1.0, 0.0, 0.0, 0.0, -1, -1, -1])
    moved = mdp.commit(step.state, mdp.propose(step.state, back), ok())
    assert np.linalg.norm(moved.state.com - step.state.com) > STALL_MOVE and moved.state.rejections == 0
