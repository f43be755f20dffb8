"""Issue 16: a policy can no longer stall an episode by repeating an unreachable foothold; densities drawn per
episode; fields beyond 600 piles; the reach search agrees with the box model it vectorises."""

import numpy as np
import pytest

from actors.env import make_checker
from actors.episode import record_episode
from actors.mdp import STALL_MOVE, PileMDP, State
from common.config import EnvConfig, env_piles
from deploy import evaluate as ev


def farthest_candidate(obs, state):
    """Straight at the target, full speed, and always the last of the n_p candidates (k = +1): outside the
    swing box whenever fewer than n_p piles are inside, which on E1 is nearly always."""
    to = state.episode.target - state.com[:2]
    return np.concatenate([to / np.linalg.norm(to), [0.0, 0.0, 0.0], np.ones(3)])


@pytest.mark.parametrize("mdp_kind", ["literal", "reached", "default"])
def test_a_policy_repeating_an_unreachable_foothold_no_longer_stalls(mdp_kind):
    """Literal reading (reach_projection off, selector over all n_p): the endpoint check rejects the same
    proposal until the cap and the taxonomy says "stuck". Otherwise the selector lands inside the box and a move
    that leaves a leg without a pile is repaired, so the episodes walk; with candidates ranked at the reached
    pose (selector_ranking "reached") this policy also reaches targets. The default ranks them by the pose asked
    for when the move was changed, which makes k = +1 the pile farthest from the way it wants to go: it walks
    but need not arrive."""
    over = {"literal": dict(reach_projection=False, selector_mapping="all"),
            "reached": dict(selector_ranking="reached"), "default": {}}[mdp_kind]
    cfg = EnvConfig(kind="E1", n_piles=600, feasibility="kinematic", max_steps=60, **over)
    mdp, check = PileMDP(cfg), make_checker(cfg)
    rows = [ev.episode_metrics(record_episode(mdp, mdp.reset(ev.episode_seed(9, i)), farthest_candidate, check))
            for i in range(4)]
    if mdp_kind == "literal":
        assert [r["outcome"] for r in rows] == ["stuck"] * 4
        assert sum(r["repaired"] for r in rows) == 0
        assert {r["stuck_reason"] for r in rows} == {"swing_unreachable"}
        return
    assert all(r["outcome"] in ("success", "wandering") for r in rows), rows
    assert all(r["accepted"] >= 0.9 * r["steps"] for r in rows), [(r["accepted"], r["steps"]) for r in rows]
    if mdp_kind == "reached":
        assert any(r["success"] for r in rows)


def test_repair_replaces_a_move_that_strands_a_swing_leg():
    """From a start where the proposed move leaves some swing leg without a pile, the repaired move is the
    nearest candidate of the search after which every swing leg has one (checked with the scalar box model)."""
    mdp = PileMDP(EnvConfig(kind="E2", n_piles=400))
    found = 0
    for seed in range(40):
        s = mdp.reset(seed)
        terrain = s.episode.terrain
        for d in mdp.reach.candidate_moves(np.zeros(5))[1][::40]:  # a spread of grid moves
            if mdp.reach.feasible(terrain, s, d[None])[0]:
                continue
            fixed = mdp.reach.repair(terrain, s, d)
            if fixed is None:
                continue
            found += 1
            com, euler = s.com + fixed[:3], s.euler + np.array([fixed[3], fixed[4], 0.0])
            assert np.all(np.abs(mdp.robot.box_coords(s.stance_legs, s.feet[s.stance_legs], com, euler)) <= 1)
            for leg in s.swing_legs:
                u = mdp.robot.box_coords(np.full(terrain.n, leg), terrain.piles, com, euler)
                assert np.any(np.all(np.abs(u) <= 1, axis=1)), (seed, leg)
    assert found >= 10


def test_reach_search_agrees_with_the_box_model():
    mdp = PileMDP(EnvConfig(kind="E3"))
    rng = np.random.default_rng(1)
    for seed in range(5):
        s = mdp.reset(seed)
        terrain = s.episode.terrain
        moves = rng.uniform(-1, 1, (60, 5)) * mdp.scale
        moves[:, 3:] = moves[0, 3:]  # one attitude group and a second below
        moves[30:, 3:] = 0.0
        got = mdp.reach.feasible(terrain, s, moves)
        pools = mdp.reach.pools(terrain, s.swing_legs, s.com, s.euler)
        for m, ok in zip(moves, got):
            com, euler = s.com + m[:3], s.euler + np.array([m[3], m[4], 0.0])
            stance = np.all(np.abs(mdp.robot.box_coords(s.stance_legs, s.feet[s.stance_legs], com, euler)) <= 1)
            swing = all(np.any(np.all(np.abs(mdp.robot.box_coords(np.full(pools.shape[1], leg),
                                                                  terrain.piles[pool], com, euler)) <= 1, axis=1))
                        for leg, pool in zip(s.swing_legs, pools))
            assert ok == (stance and swing and terrain.contains(com))
        assert 0 < got.sum() < len(got)


def test_density_draw_covers_every_np_and_is_seeded():
    mdp = PileMDP(EnvConfig(kind="E2", **env_piles((400, 500, 600))))
    counts = [mdp.reset(seed).episode.terrain.n for seed in range(30)]
    assert set(counts) == {400, 500, 600}
    assert [mdp.reset(seed).episode.terrain.n for seed in range(5)] == counts[:5]
    obs = mdp.observe(mdp.reset(0))
    assert obs["piles"].shape == (600, 3) and obs["pile_mask"].sum() == counts[0]
    assert env_piles(500) == {"n_piles": 500, "piles_draw": (), "max_piles": 600}


def test_fields_beyond_600_piles_pad_to_their_size_and_run_through_the_policy():
    """900 piles pad to 900 and run; 1200 do not fit 30 mm apart in the 1.2 m field and say so."""
    import torch
    from tensordict import TensorDict

    from common.config import PolicyConfig, PPOConfig
    from learner.ppo import PPOLearner

    mdp = PileMDP(EnvConfig(kind="E1", **env_piles(900)))
    obs = mdp.observe(mdp.reset(3))
    assert obs["piles"].shape == (900, 3) and obs["pile_mask"].all()
    with pytest.raises(ValueError, match="cannot place 1200 piles 30 mm apart"):  # refused, clearly
        PileMDP(EnvConfig(kind="E1", **env_piles(1200))).reset(0)
    actor = PPOLearner(PolicyConfig(), PPOConfig()).actor
    td = TensorDict({k: torch.from_numpy(v).unsqueeze(0) for k, v in obs.items()}, batch_size=[1])
    with torch.no_grad():
        action = actor(td)["action"]
    assert action.shape == (1, 8) and torch.isfinite(action).all()


def test_plan_picture_reaches_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    from common.config import PolicyConfig, PPOConfig
    from learner.plan_view import PlanView
    from learner.ppo import PPOLearner

    actor = PPOLearner(PolicyConfig(), PPOConfig()).actor
    writer = SummaryWriter(str(tmp_path))
    info = PlanView(EnvConfig(kind="E1", feasibility="kinematic", max_steps=5, **env_piles(400))).log(writer, 7, actor)
    writer.close()
    acc = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    acc.Reload()
    (img,) = acc.Images("plan/deterministic")
    assert img.step == 7 and img.width > 300 and img.height > 300
    assert acc.Scalars("plan/steps")[0].value == info["steps"] <= 5


def test_every_start_can_take_a_first_step():
    """With reach_projection, reset resamples a start where no searched move gives every swing leg a pile (on
    E2 at 400 piles 4.5 % of the starts the stance check alone accepts, bench.reach)."""
    mdp = PileMDP(EnvConfig(kind="E2", n_piles=400))
    for seed in range(15):
        s = mdp.reset(seed)
        assert mdp.reach.repair(s.episode.terrain, s, np.zeros(5)) is not None


def walk_stalls(mdp, check, seeds, steps, action):
    """Stall steps (body moved < STALL_MOVE) of a walker that repeats `action`, and every proposal it made."""
    stalls, proposals = 0, []
    for seed in seeds:
        s = mdp.reset(seed)
        for _ in range(steps):
            p = mdp.propose(s, action)
            if p.request is None:
                break
            proposals.append((s, p))
            stalls += np.linalg.norm(p.com - s.com) < STALL_MOVE
            s = mdp.commit(s, p, check(p.request)).state
    return stalls, proposals


def test_a_body_boxed_in_by_its_stance_feet_escapes_instead_of_stepping_in_place():
    """A walker that always asks for the same full-speed move on sparse E2 soon has the move cut to nothing by
    the stance boxes; then, with stall_escape, the body takes the nearest searched move of at least 1 mm (every
    foot reachable, so the endpoint check accepts it), or, where none exists, the swing feet land on other piles
    inside their boxes, where the next step can move. Without it the walker steps in place on the same piles."""
    action = np.array([1.0, 0.3, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0])
    kw = dict(kind="E2", n_piles=400, feasibility="kinematic")
    runs = {}
    for escape in (False, True):
        cfg = EnvConfig(stall_escape=escape, **kw)
        mdp = PileMDP(cfg)
        runs[escape] = walk_stalls(mdp, make_checker(cfg), range(4), 30, action)
    (off, _), (on, proposals) = runs[False], runs[True]
    assert off >= 20
    assert on <= off - 10, (on, off)  # what remains are states no searched move or landing frees
    check = make_checker(EnvConfig(**kw))
    escaped = [p for s, p in proposals if p.repaired and np.linalg.norm(p.com - s.com) >= STALL_MOVE]
    assert escaped and all(check(p.request).feasible for p in escaped)


def test_a_landing_for_a_boxed_in_body_frees_the_next_step():
    """ReachSearch.best_landing, at the boxed-in states of the walker above (stall_escape off): the landing it
    returns is inside the swing boxes, and after it the next step (the other tripod swinging) has a move along
    the asked direction (or, where no landing allows one, some move) that keeps every foot reachable."""
    action = np.array([1.0, 0.3, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0])
    cfg = EnvConfig(kind="E2", n_piles=400, feasibility="kinematic", stall_escape=False)
    mdp = PileMDP(cfg)
    _, proposals = walk_stalls(mdp, make_checker(cfg), range(4), 30, action)
    freed = forward = 0
    for s, p in proposals:
        if np.linalg.norm(p.com - s.com) >= STALL_MOVE:
            continue
        terrain = s.episode.terrain
        cands, inside, _ = mdp._candidates_ranked(terrain, s.swing_legs, p.com, p.euler)
        options = [c[i] for c, i in zip(cands, inside)]
        landing = mdp.reach.best_landing(terrain, s, p.com, p.euler, options, action[:2])
        if landing is None:
            continue
        freed += 1
        u = mdp.robot.box_coords(s.swing_legs, terrain.piles[landing], p.com, p.euler)
        assert np.abs(u).max() <= 1.0
        feet = s.feet.copy()
        feet[s.swing_legs] = terrain.piles[landing]
        nxt = State(s.episode, p.com, p.euler, feet, tripod=1 - s.tripod)
        moves = np.hstack([mdp.reach.grid, np.zeros((len(mdp.reach.grid), 2))]) * mdp.scale
        ok = mdp.reach.feasible(terrain, nxt, moves)
        assert ok[np.linalg.norm(moves[:, :2], axis=1) > 1e-3].any()
        forward += bool(ok[moves[:, :2] @ action[:2] > 1e-3].any())
    assert freed >= 20 and forward >= 5, (freed, forward)


def next_step_gain(mdp, s, p, landing, direction):
    """The furthest the next step (other tripod swinging, no attitude change) can move along `direction` after
    the swing legs of proposal `p` land on `landing`, by the scalar search `ReachSearch.feasible`; -inf if it
    cannot move along it."""
    terrain = s.episode.terrain
    feet = s.feet.copy()
    feet[s.swing_legs] = terrain.piles[landing]
    nxt = State(s.episode, p.com, p.euler, feet, tripod=1 - s.tripod)
    moves = np.hstack([mdp.reach.grid, np.zeros((len(mdp.reach.grid), 2))]) * mdp.scale
    gain = moves[:, :2] @ (direction / np.linalg.norm(direction))
    ok = mdp.reach.feasible(terrain, nxt, moves)
    return float(gain[ok].max()) if ok.any() else -np.inf


def test_best_landing_is_the_best_of_every_landing_tried_one_by_one():
    """The vectorised best_landing returns the landing a one-by-one search over every combination of the swing
    legs' options finds best (the next step's furthest move along the asked direction, the first of equals)."""
    import itertools

    from actors.reach import LANDING_OPTIONS

    action = np.array([1.0, 0.3, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0])
    cfg = EnvConfig(kind="E2", n_piles=400, feasibility="kinematic", stall_escape=False, cramped_landing=0.0)
    mdp = PileMDP(cfg)
    _, proposals = walk_stalls(mdp, make_checker(cfg), range(3), 30, action)
    checked = 0
    for s, p in proposals[::4]:
        terrain = s.episode.terrain
        cands, inside, _ = mdp._candidates_ranked(terrain, s.swing_legs, p.com, p.euler)
        options = [c[i] if i.any() else c[:1] for c, i in zip(cands, inside)]
        got = mdp.reach.best_landing(terrain, s, p.com, p.euler, options, action[:2])
        landings = [np.array(x) for x in itertools.product(*[o[:LANDING_OPTIONS] for o in options])]
        gains = [next_step_gain(mdp, s, p, x, action[:2]) for x in landings]
        floor = 0.1 * 0.25 * cfg.max_dcom_xy  # a tenth of the grid spacing
        if max(gains) > floor:
            assert got is not None and np.array_equal(got, landings[int(np.argmax(gains))])
            checked += 1
    assert checked >= 5, checked


def test_a_cramped_step_lands_where_the_next_step_gets_further():
    """cramped_landing: where the stance boxes cut a move to less than half of what was asked, the swing feet
    land (best_landing) where the next step can move at least as far along the asked direction as from the
    selectors' piles, and further at some steps; every other proposal is the one the selectors make. Over a
    few seeds the walker gets further along its direction."""
    action = np.array([0.5, -1.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0])
    u = action[:2] / np.linalg.norm(action[:2])
    kw = dict(kind="E2", n_piles=400, feasibility="kinematic")
    on, off = PileMDP(EnvConfig(cramped_landing=0.5, **kw)), PileMDP(EnvConfig(cramped_landing=0.0, **kw))
    check = make_checker(EnvConfig(**kw))
    asked = np.linalg.norm(action[:2]) * on.cfg.max_dcom_xy
    progress, better = {}, 0
    for mdp in (on, off):
        _, proposals = walk_stalls(mdp, check, range(8), 30, action)
        progress[mdp is on] = sum((p.com - s.com)[:2] @ u for s, p in proposals if check(p.request).feasible)
        for s, p in proposals if mdp is on else []:
            q = off.propose(s, action)
            if np.linalg.norm((p.com - s.com)[:2]) >= 0.5 * asked:
                assert np.array_equal(p.swing_piles, q.swing_piles) and not p.relanded
                continue
            g_on = next_step_gain(on, s, p, p.swing_piles, action[:2])
            g_off = next_step_gain(on, s, q, q.swing_piles, action[:2])
            assert g_on >= g_off
            better += g_on > g_off
    assert better >= 10, better
    assert progress[True] > progress[False], progress


def test_repairs_stay_within_the_friction_bound_where_the_tfm_decides():
    """EnvConfig.reach_within_friction, dynamic regime: every move the MDP substitutes for a short move of the
    policy stays within the massless friction bound of one step, so the TFM's refutation rejects few repairs (with
    the search grid at the action scale, its nearest non-zero move is 10 mm, beyond the bound of ~6.2 mm, and most
    are refuted). Episodes start alike whatever decides them, and the default regime is unchanged by the switch."""
    from common.config import regime_robot
    from common.robot import pyramid_friction
    from common.transition import Stage
    from feasibility_workers.refutation import friction_reach
    from feasibility_workers.tfm import TFM

    robot = regime_robot("dynamic")
    bound = friction_reach(robot.step_duration, pyramid_friction(robot), 10, robot.gravity, 1e-5)
    variants = {"capped": {}, "grid": dict(reach_within_friction=False), "kinematic": dict(feasibility="kinematic")}
    mdps = {k: PileMDP(EnvConfig(kind="E2", n_piles=400, robot=robot, **kw)) for k, kw in variants.items()}
    assert mdps["capped"].reach.scale[0] < bound < mdps["grid"].reach.scale[0] == mdps["kinematic"].reach.scale[0]
    tfm, rng = TFM(robot), np.random.default_rng(5)
    repaired = {"capped": 0, "grid": 0}
    refuted = {"capped": 0, "grid": 0}
    for seed in range(30):
        starts = [m.reset(seed) for m in mdps.values()]
        assert all(np.array_equal(s.com, starts[0].com) and np.array_equal(s.feet, starts[0].feet) for s in starts)
        action = np.concatenate([rng.uniform(-0.15, 0.15, 2), np.zeros(3), rng.uniform(-1, 1, 3)])  # ≤ 6 mm
        for k in repaired:
            prop = mdps[k].propose(starts[0], action)
            if prop.repaired and prop.request is not None:  # (None: a swing with no clear path, refused)
                repaired[k] += 1
                move = np.abs(prop.com[:2] - starts[0].com[:2])
                verdict = tfm.pre_decide(prop.request, certify=False)
                refuted[k] += verdict is not None and verdict.stage == Stage.REFUTATION
                if k == "capped":
                    assert move.max() <= 0.9 * bound + 1e-12, move
    # the legs' reaction (common.leg_dynamics) moves the TFM's bound by what the swings picked after the repair
    # do, which the cap cannot know: a few capped repairs are refuted (2 of 14 here; none with massless legs)
    assert repaired["capped"] >= 3 and refuted["capped"] <= 0.25 * repaired["capped"], (repaired, refuted)
    assert refuted["grid"] >= 3 * max(refuted["capped"], 1), (repaired, refuted)
    default = [PileMDP(EnvConfig(kind="E2", n_piles=400, reach_within_friction=v)) for v in (True, False)]
    for seed in range(10):
        s = default[0].reset(seed)
        a = np.concatenate([rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 3)])
        p, q = (m.propose(s, a) for m in default)
        assert np.array_equal(p.com, q.com) and np.array_equal(p.swing_piles, q.swing_piles)


def test_dynamic_regime_starts_allow_a_first_step_within_the_friction_reach():
    """The reset resamples a start from which no move within the friction bound of one step gives every swing leg
    a pile (no first step can pass the TFM: stuck from step 0 whatever the policy). Evaluation episode 12 of seed
    3 at E2/400 (the shipped dynamic policies' three boxes per leg) was such a start under the old rule (the search
    at the action scale); both checkers now draw a steppable start there, the same one, and the default regime's
    episodes are unchanged."""
    import dataclasses

    from actors.reach import ReachSearch
    from common.config import regime_robot

    zero = np.zeros(5)
    robot = dataclasses.replace(regime_robot("dynamic"), box_count=3)
    mdps = [PileMDP(EnvConfig(kind="E2", n_piles=400, robot=robot, feasibility=f))
            for f in ("tfm", "kinematic")]
    m = mdps[0]
    within = ReachSearch(m.robot, m.scale, m._friction_reach())
    trap_seed = ev.episode_seed(3, 12)
    for seed in (trap_seed, *range(15)):
        a, b = (x.reset(seed) for x in mdps)
        assert np.array_equal(a.com, b.com) and np.array_equal(a.feet, b.feet)
        assert within.repair(a.episode.terrain, a, zero) is not None, seed
    old = PileMDP(m.cfg)
    old.start_reach = ReachSearch(old.robot, old.scale)  # the old rule: the first step at the action scale
    trapped = old.reset(trap_seed)
    assert within.repair(trapped.episode.terrain, trapped, zero) is None
    assert not np.array_equal(trapped.com, m.reset(trap_seed).com)
    default = PileMDP(EnvConfig(kind="E2", n_piles=400))
    assert default._friction_reach() > default.scale[0]
    old = PileMDP(default.cfg)
    old.start_reach = ReachSearch(old.robot, old.scale)
    for seed in range(10):
        assert np.array_equal(default.reset(seed).com, old.reset(seed).com)
