"""Swing paths in the MDP (EnvConfig.swing_path): a foothold the lift rule cannot reach over the piles between is
never taken; where a leg has no clear candidate the transition is refused with reason "swing_path"."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from actors.mdp import PileMDP
from common import plan as P
from common.config import EnvConfig
from common.transition import FeasibilityResult, Reason


def sine_path(mdp: PileMDP, req):
    """(t, com, euler) at the N + 1 nodes of the certificate's sine profile from the request's start to its end."""
    n = mdp.cfg.tfm.n_intervals
    d = np.sin(np.pi * np.arange(n) / n)
    s = np.concatenate([[0.0], np.cumsum(d / d.sum())])
    return (np.linspace(0.0, req.duration, n + 1), req.com0 + s[:, None] * (req.com1 - req.com0),
            req.euler0 + s[:, None] * (req.euler1 - req.euler0))


def walk(swing_path: bool, episodes: int = 16, steps: int = 15):
    """Random actions on E2/400 (every proposal accepted, as if the TFM said yes): (reasons, rewards of the
    swing_path refusals, accepted proposals whose swing plan_swing reports blocked)."""
    cfg = EnvConfig(kind="E2", n_piles=400, swing_path=swing_path)
    mdp, rng = PileMDP(cfg), np.random.default_rng(4)
    reasons, refusal_rewards, blocked = {}, [], 0
    for ep in range(episodes):
        state = mdp.reset(ep)
        for _ in range(steps):
            prop = mdp.propose(state, rng.uniform(-1, 1, 8))
            if prop.request is not None:
                req = prop.request
                swing = P.plan_swing(mdp.robot, state.swing_legs, state.feet[state.swing_legs], req.swing_feet,
                                     state.episode.terrain.piles, *sine_path(mdp, req))
                blocked += not swing["swing_ok"]
            result = FeasibilityResult(True, Reason.OK) if prop.request is not None else None
            step = mdp.commit(state, prop, result)
            reasons[step.reason] = reasons.get(step.reason, 0) + 1
            if step.reason == Reason.SWING_PATH.value:
                assert not step.accepted and step.state.com is state.com
                refusal_rewards.append(step.reward - mdp.distance_reward(step.state))
            state = step.state
            if step.terminated or step.truncated:
                break
    return reasons, refusal_rewards, blocked


def test_no_blocked_swing_is_proposed_and_the_rest_are_refused_with_their_reason():
    off_reasons, _, off_blocked = walk(False)
    assert off_blocked > 0 and Reason.SWING_PATH.value not in off_reasons  # the check has something to catch
    reasons, rewards, blocked = walk(True)
    assert blocked == 0, reasons
    assert reasons.get("ok", 0) > 100
    cfg = EnvConfig()
    assert all(r == pytest.approx(cfg.reward_kinematic) for r in rewards)


def test_swing_clear_is_plan_swings_verdict_per_leg():
    """`swing_clear` (what the MDP asks) agrees with the swing_ok `plan_swing` reports, leg by leg."""
    mdp, rng = PileMDP(EnvConfig(kind="E2", n_piles=400, swing_path=False)), np.random.default_rng(7)
    seen = {True: 0, False: 0}
    for ep in range(10):
        state = mdp.reset(ep)
        for _ in range(10):
            prop = mdp.propose(state, rng.uniform(-1, 1, 8))
            if prop.request is None:
                break
            req, piles = prop.request, state.episode.terrain.piles
            path = sine_path(mdp, req)
            for j, leg in enumerate(state.swing_legs):
                one = P.plan_swing(mdp.robot, [leg], state.feet[leg][None], req.swing_feet[j][None], piles, *path)
                clear = P.swing_clear(mdp.robot, int(leg), state.feet[leg], req.swing_feet[j], piles, *path)
                assert clear is one["swing_ok"]
                seen[clear] += 1
            state = mdp.commit(state, prop, FeasibilityResult(True, Reason.OK)).state
    assert seen[True] > 100 and seen[False] > 0, seen


def test_swing_path_switch_is_a_config_field():
    assert EnvConfig().swing_path is True
    assert dataclasses.replace(EnvConfig(), swing_path=False).swing_path is False
