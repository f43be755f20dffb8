"""`PileEnv`: the pile MDP (actors/mdp.py) as a TorchRL environment, with an in-process feasibility checker.

The observation follows common/observation.py. Besides it every step writes, for metrics:
the outcome entries of `common.rollout.step_outcome`: "accepted" (bool), "reason" (int, index into
common.rollout.REASON_CODES), "success" (bool), "start_dist" (start–target distance, m; AES = steps / start_dist
in mm), "stage" (int, the TFM stage that decided, index into common.transition.STAGE_CODES) and "check_s" (the
check's time, s), besides reward, done, terminated and truncated.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from actors.mdp import PileMDP, State
from common.config import EnvConfig
from common.observation import ACTION_DIM, KNN, PROPRIO_DIM
from common.rollout import REASON_CODES, step_outcome
from common.transition import STAGE_CODES

FEASIBILITY = ("tfm", "kinematic")


def make_checker(cfg: EnvConfig):
    """The in-process feasibility decision: endpoint check then NLP ("tfm"), or the endpoint check only."""
    from feasibility_workers.tfm import TFM, field_bounds

    tfm = TFM(cfg.robot, cfg.tfm, field_bounds=field_bounds(cfg.terrain))
    return tfm.check if cfg.feasibility == "tfm" else tfm.kinematic_check


class PileEnv(EnvBase):
    """One pile environment (batch size []). Use torchrl's SerialEnv/ParallelEnv for several."""

    def __init__(self, cfg: EnvConfig | None = None, seed: int = 0, checker=None):
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.cfg = cfg or EnvConfig()
        self.mdp = PileMDP(self.cfg)
        self.checker = checker if checker is not None else make_checker(self.cfg)
        self.state: State | None = None
        self._make_specs()
        self._set_seed(seed)

    def _make_specs(self) -> None:
        c = self.cfg
        p, n_local = c.max_piles, c.n_local
        self.observation_spec = Composite(
            piles=Unbounded(shape=(p, 3), dtype=torch.float32),
            pile_mask=Binary(n=p, shape=(p,), dtype=torch.bool),
            knn=Bounded(0, p - 1, shape=(p, KNN), dtype=torch.int64),
            field_id=Unbounded(shape=(1,), dtype=torch.int64),
            local_idx=Bounded(0, p - 1, shape=(3, n_local), dtype=torch.int64),
            local_rel=Unbounded(shape=(3, n_local, 3), dtype=torch.float32),
            proprio=Unbounded(shape=(PROPRIO_DIM,), dtype=torch.float32),
            accepted=Binary(n=1, shape=(1,), dtype=torch.bool),
            reason=Categorical(len(REASON_CODES), shape=(1,), dtype=torch.int64),
            success=Binary(n=1, shape=(1,), dtype=torch.bool),
            start_dist=Unbounded(shape=(1,), dtype=torch.float32),
            stage=Categorical(len(STAGE_CODES), shape=(1,), dtype=torch.int64),
            check_s=Unbounded(shape=(1,), dtype=torch.float32),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _td(self, outcome: dict) -> TensorDict:
        """The observation of the current state and a step's outcome entries (each of shape (1,))."""
        obs = {k: torch.from_numpy(v) for k, v in self.mdp.observe(self.state).items()}
        types = {"reward": torch.float32, "start_dist": torch.float32, "check_s": torch.float32}
        out = {k: torch.tensor([v], dtype=types.get(k)) for k, v in outcome.items()}
        return TensorDict({**obs, **out}, batch_size=[])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.state = self.mdp.reset(int(self._rng.integers(2**63 - 1)))
        start = {"accepted": False, "reason": 0, "success": False, "start_dist": self.state.episode.start_target_dist,
                 "stage": 0, "check_s": 0.0, "done": False, "terminated": False, "truncated": False}
        return self._td(start)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].detach().cpu().numpy()
        step, _, result = self.mdp.step(self.state, action, self.checker)
        self.state = step.state
        return self._td(step_outcome(step, result, self.state.episode.start_target_dist))


def make_env(kind: str = "E1", n_piles: int = 600, seed: int = 0, feasibility: str = "tfm", **overrides) -> PileEnv:
    """A PileEnv on terrain `kind` with `n_piles` piles; `feasibility` "tfm" or "kinematic" (paper's baseline)."""
    if feasibility not in FEASIBILITY:
        raise ValueError(f"feasibility must be one of {FEASIBILITY}, got {feasibility!r}")
    cfg = EnvConfig(kind=kind, n_piles=n_piles, feasibility=feasibility, **overrides)
    return PileEnv(cfg, seed=seed)
