"""Run one episode of the pile MDP in process and keep every step, for pictures, evaluation and export."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.mdp import PileMDP, Proposal, State, StepResult
from common.transition import FeasibilityResult


@dataclass
class StepRecord:
    state: State  # s_t
    action: np.ndarray
    proposal: Proposal
    result: FeasibilityResult | None
    step: StepResult  # carries s_{t+1}


def record_episode(mdp: PileMDP, state: State, act, checker, max_steps: int | None = None) -> list[StepRecord]:
    """Step from `state` with `act(observation, state) -> action (8,)` until the episode ends."""
    out: list[StepRecord] = []
    for _ in range(max_steps or mdp.cfg.max_steps):
        action = np.asarray(act(mdp.observe(state), state), dtype=np.float32)
        step, proposal, result = mdp.step(state, action, checker)
        out.append(StepRecord(state, action, proposal, result, step))
        state = step.state
        if step.terminated or step.truncated:
            break
    return out


def random_policy(seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda obs, state: rng.uniform(-1.0, 1.0, 8)


def greedy_policy(mdp: PileMDP, checker, seed: int = 0, tries: int = 32):
    """A sampling baseline: among `tries` random actions that head for the target, take the first the checker
    accepts (nearest-first foothold selectors), else a random one. Used as a sanity check of the MDP."""
    rng = np.random.default_rng(seed)

    def act(obs, state: State) -> np.ndarray:
        to_target = state.episode.target - state.com[:2]
        heading = to_target / max(np.linalg.norm(to_target), 1e-9)
        for i in range(tries):
            a = np.zeros(8)
            scale = 1.0 - i / tries
            a[:2] = np.clip(heading * scale + rng.normal(0, 0.3, 2), -1, 1)
            a[2:5] = rng.normal(0, 0.2, 3)
            a[5:] = rng.uniform(-1, -0.2, 3) if i else -1.0
            prop = mdp.propose(state, a)
            if prop.request is not None and checker(prop.request).feasible:
                return a
        return rng.uniform(-1, 1, 8)

    return act


def checkpoint_policy(path: str, deterministic: bool = False):
    """The actor of a PPO checkpoint (learner.ppo) as an `act` function: sampled actions by default, tanh(μ) with
    `deterministic` (a deterministic policy repeats a rejected action: the state does not change)."""
    from common.policy import load_checkpoint_actor

    return module_policy(load_checkpoint_actor(path), deterministic)


def module_policy(actor, deterministic: bool = False):
    """A policy module (common.policy's actor) as an `act` function. Turns on the module's field cache: pass a
    copy of a module that is still being trained."""
    import torch
    from tensordict import TensorDict

    from common.policy import deterministic as deterministic_mode
    from common.policy import enable_field_cache

    enable_field_cache(actor, 2)

    def act(obs, state: State) -> np.ndarray:
        td = TensorDict({k: torch.from_numpy(v).unsqueeze(0) for k, v in obs.items()}, batch_size=[1])
        with torch.no_grad():
            if deterministic:
                with deterministic_mode():
                    return actor(td)["action"][0].numpy()
            return actor(td)["action"][0].numpy()

    return act
