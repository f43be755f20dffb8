"""PPO learner (§3.4, Algorithm 1 lines 15–18): clipped surrogate, GAE critic, Adam, per-network grad clipping.

`PPOLearner.update(batch)` takes a batch of collected frames from anywhere (a local collector, remote actors) in
TorchRL's collector layout:

- batch shape **[B, T]**: B independent rows, each row T *consecutive* steps of one environment (it may hold
  several episodes, separated by ("next", "done")). A 1-D batch [T] is taken as a single row. Rows from different
  actors can be stacked as long as they have the same T; a row need not start or end at an episode boundary
  (GAE bootstraps from V(("next", obs)) at the row's last step unless it terminated).
- root: the observation keys of `common.observation` (see `common.policy.OBS_KEYS`), "action", "action_log_prob"
  (the behaviour policy's log-probability, as `ProbabilisticActor(return_log_prob=True)` writes it);
- ("next", ...): the next observation (same keys), "reward" (…, 1), "done", "terminated" (…, 1) bool
  ("truncated" optional). A truncated step bootstraps from the value of its next observation.

The field of an episode is encoded once per minibatch per distinct "field_id" (see `common.policy`), so field ids
must identify fields globally (the environment draws them at random from 2^62).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from common.config import PolicyConfig, PPOConfig, checkpoint_env, config_from_dict
from common.policy import (OBS_KEYS, enable_field_cache, export_actor_weights, load_actor_weights, make_actor,
                           make_critic)
from common import checkpoint as ckpt

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = (
    *OBS_KEYS,
    "action",
    "action_log_prob",
    *(("next", k) for k in OBS_KEYS),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)


class PPOLearner:
    """Actor, critic, ClipPPOLoss, GAE and Adam, with exact save/resume.

    Construction seeds torch's global RNG with `ppo_cfg.seed` (network initialisation) and the learner's own
    minibatch generator. The only other randomness of an update is the one-sample entropy estimate of the
    TanhNormal, drawn from torch's global RNG; both are checkpointed."""

    def __init__(self, policy_cfg: PolicyConfig | None = None, ppo_cfg: PPOConfig | None = None):
        self.policy_cfg = policy_cfg or PolicyConfig()
        self.cfg = ppo_cfg or PPOConfig()
        c = self.cfg
        torch.manual_seed(c.seed)
        self.generator = torch.Generator().manual_seed(c.seed)
        self.actor = make_actor(self.policy_cfg)
        self.critic = make_critic(self.policy_cfg, self.actor)
        # GAE gets the values precomputed (value_network=None): `_values` calls the critic on the root and on
        # ("next", ...) separately. GAE's own call would stack both halves of the batch (a copy of every pile
        # field twice per epoch) and vmap over them, which torch.unique (the once-per-field encoding) cannot do.
        self.advantage = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=None, average_gae=False)
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=c.clip_epsilon,
            entropy_coeff=c.entropy_coeff,
            critic_coeff=c.critic_coeff,
            loss_critic_type=c.loss_critic_type,
            normalize_advantage=c.normalize_advantage,
        )
        self.actor_params = [p for p in self.actor.parameters() if p.requires_grad]
        self.critic_params = [p for p in self.critic.parameters() if p.requires_grad]
        # fused: one kernel for all 45 parameter tensors (0.5 ms per step on a CPU core, 1.9 ms unfused)
        self.optim = torch.optim.Adam(
            [{"params": self.actor_params}, {"params": self.critic_params}], lr=c.lr, eps=c.adam_eps, fused=True
        )
        self.updates = 0
        """PPO updates (batches) done; also the policy version exported to actors."""
        self.frames = 0
        """Frames consumed by updates."""
        self.grad_steps = 0

    # ----- update ----------------------------------------------------------------------------------------------
    def _lr_alpha(self) -> float:
        if not self.cfg.anneal_lr:
            return 1.0
        return max(0.0, 1.0 - self.frames / max(1, self.cfg.total_frames))

    def _prepare(self, batch: TensorDictBase) -> TensorDictBase:
        missing = [k for k in REQUIRED_KEYS if k not in batch.keys(include_nested=True)]
        if missing:
            raise KeyError(f"PPO batch lacks {missing}")
        keep = list(REQUIRED_KEYS) + [("next", "truncated")] * (("next", "truncated") in batch.keys(True))
        data = batch.select(*keep).clone(False)
        for key in ("knn", ("next", "knn")):
            # int32 halves the largest per-frame entry (P × 5 indices), which every minibatch copies; the GAT
            # casts the few distinct fields it gathers back to int64.
            data.set(key, data.get(key).to(torch.int32))
        if data.ndim == 1:
            data = data.unsqueeze(0)
        if data.ndim != 2:
            raise ValueError(f"PPO batch must be [B, T] or [T], got batch_size {tuple(batch.batch_size)}")
        return data

    def _values(self, data: TensorDictBase) -> None:
        """V(s_t) → "state_value" and V(s_{t+1}) → ("next", "state_value"), without grad.

        Within a row, s_{t+1} is the next frame's s_t unless an episode ended at t (or the row is not
        consecutive there): V(s_{t+1}) is then the next frame's V(s_t), and the critic runs on the root frames and
        only on the ("next", ...) observations that no frame of the row holds (`_next_at_root`), about half
        the frames of a naive pass. The field encoder caches each field's embeddings across the two calls (the
        weights do not change between them): the GAT runs once per field."""
        critic = self.critic.module
        enable_field_cache(critic, 1 << 30)
        try:
            v = critic(*(data.get(k) for k in OBS_KEYS))
            nxt = data.get("next")
            v_next = torch.empty_like(v)
            v_next[:, :-1] = v[:, 1:]
            own = ~self._next_at_root(data)
            if own.any():
                rest = nxt[own]
                v_next[own] = critic(*(rest.get(k) for k in OBS_KEYS))
        finally:
            enable_field_cache(critic, 0)  # gradient steps follow: never serve stale embeddings
        data.set("state_value", v)
        nxt.set("state_value", v_next)

    @staticmethod
    def _next_at_root(data: TensorDictBase) -> torch.Tensor:
        """[B, T] bool: ("next", obs) at t is the root obs at t + 1 of the same row, entry for entry (the pile
        arrays are the field's, and a field id names one field: see `common.policy`); the last column is
        False."""
        B, T = data.shape
        same = torch.zeros(B, T, dtype=torch.bool)
        if T > 1:
            nxt, eq = data.get("next"), torch.ones(B, T - 1, dtype=torch.bool)
            for k in ("field_id", "local_idx", "local_rel", "proprio"):
                eq &= (nxt.get(k)[:, :-1] == data.get(k)[:, 1:]).reshape(B, T - 1, -1).all(-1)
            same[:, :-1] = eq
        return same

    def _minibatches(self, data: TensorDictBase, n_mb: int):
        """The epoch's minibatches (flat, without "next": the loss does not read it), by PPOConfig.minibatch_by."""
        rows = self.cfg.minibatch_by == "rows" and data.shape[0] >= n_mb
        if self.cfg.minibatch_by not in ("frames", "rows"):
            raise ValueError(f"minibatch_by must be 'frames' or 'rows', got {self.cfg.minibatch_by!r}")
        root = data.exclude("next")
        if rows:
            perm = torch.randperm(data.shape[0], generator=self.generator)
            for idx in perm.tensor_split(n_mb):
                yield root[idx].reshape(-1)
        else:
            flat = root.reshape(-1)
            for idx in torch.randperm(flat.numel(), generator=self.generator).tensor_split(n_mb):
                yield flat[idx]

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One PPO update: GAE, then `ppo_epochs` passes of minibatches drawn without replacement. Returns means
        over the gradient steps of the losses and diagnostics, plus timing."""
        c = self.cfg
        t0 = time.perf_counter()
        data = self._prepare(batch)
        n = data.numel()
        n_mb = max(1, round(n / c.mini_batch_size))
        alpha = self._lr_alpha()
        for g in self.optim.param_groups:
            g["lr"] = c.lr * alpha
        sums: dict[str, float] = {}
        steps = 0
        adv_stats = None
        for epoch in range(c.ppo_epochs):
            if epoch == 0 or c.recompute_advantage:
                with torch.no_grad():
                    self._values(data)
                    self.advantage(data)
                if adv_stats is None:
                    adv, vt = data["advantage"], data["value_target"]
                    if c.value_norm:
                        self.critic.module.update_target_stats(vt, c.value_norm_beta)
                    adv_stats = {
                        "advantage_mean": adv.mean().item(),
                        "advantage_std": adv.std().item(),
                        "value_target_mean": vt.mean().item(),
                        "value_mean": data["state_value"].mean().item(),
                        "value_norm_mean": float(self.critic.module.target_mean),
                        "value_norm_std": float(self.critic.module.target_std),
                    }
            for mb in self._minibatches(data, n_mb):
                out = self.loss(mb)
                total = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    total = total + out["loss_entropy"]
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                gn_a = torch.nn.utils.clip_grad_norm_(self.actor_params, c.max_grad_norm)
                gn_c = torch.nn.utils.clip_grad_norm_(self.critic_params, c.max_grad_norm)
                self.optim.step()
                steps += 1
                vals = {k: v.detach() for k, v in out.items() if v.numel() == 1}
                vals["grad_norm_actor"] = gn_a
                vals["grad_norm_critic"] = gn_c
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
        self.updates += 1
        self.frames += n
        self.grad_steps += steps
        dt = time.perf_counter() - t0
        stats = {k: v / steps for k, v in sums.items()}
        stats.update(adv_stats or {})
        log_std = self.actor.module[0].module.scale.state_independent_scale.detach()
        stats.update(
            {
                "lr": c.lr * alpha,
                "log_std_mean": float(log_std.mean()),
                "update_time": dt,
                "frames": float(n),
                "grad_steps": float(steps),
                "samples_s": n * c.ppo_epochs / dt,
                "frames_s": n / dt,
                "updates": float(self.updates),
            }
        )
        return stats

    # ----- weights for actors ----------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return self.updates

    def export_weights(self) -> dict:
        """Flat {name: numpy array} of the actor with the current version (see common.policy)."""
        return export_actor_weights(self.actor, self.version)

    def load_weights(self, weights: dict) -> int:
        return load_actor_weights(self.actor, weights)

    # ----- checkpoints -----------------------------------------------------------------------------------------
    def state_dict(self, extra: dict | None = None) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optim": self.optim.state_dict(),
            "counters": {"updates": self.updates, "frames": self.frames, "grad_steps": self.grad_steps},
            "rng": ckpt.rng_state({"minibatch": self.generator}),
            "config": {"policy": asdict(self.policy_cfg), "ppo": asdict(self.cfg)},
            "extra": extra or {},
        }

    def save(self, path, extra: dict | None = None) -> None:
        """Atomically write model, optimizer, counters, RNG states (torch, numpy, python, minibatch generator),
        configs and `extra` (e.g. the runner's counters; plain data only) to `path`."""
        ckpt.save_atomic(self.state_dict(extra), path)

    def load_state_dict(self, state: dict[str, Any]) -> dict:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"unknown checkpoint format {state.get('format')!r}")
        # critic first: with a shared encoder its state holds no actor entries, so order does not matter
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if state["optim"] is not None:  # None in a shipped checkpoint (deploy.ship): Adam restarts
            self.optim.load_state_dict(state["optim"])
        cnt = state["counters"]
        self.updates, self.frames, self.grad_steps = int(cnt["updates"]), int(cnt["frames"]), int(cnt["grad_steps"])
        ckpt.set_rng_state(state["rng"], {"minibatch": self.generator})
        return state.get("extra", {})

    def load(self, path) -> dict:
        """Resume this learner from `path` (its configs must match the file's); returns the saved `extra`."""
        state = ckpt.load(path)
        saved = state["config"]
        if saved["policy"] != asdict(self.policy_cfg):
            raise ValueError(f"checkpoint policy config {saved['policy']} != {asdict(self.policy_cfg)}")
        return self.load_state_dict(state)

    @classmethod
    def from_checkpoint(cls, path, ppo_overrides: dict | None = None) -> tuple["PPOLearner", dict]:
        """A learner rebuilt from the configs stored in `path` and resumed; returns (learner, extra)."""
        state = ckpt.load(path)
        pol = config_from_dict(PolicyConfig, state["config"]["policy"])
        ppo = config_from_dict(PPOConfig, {**state["config"]["ppo"], **(ppo_overrides or {})})
        learner = cls(pol, ppo)
        return learner, learner.load_state_dict(state)


def resume_conflict(rc, path) -> str | None:
    """Why the run `rc` cannot continue the checkpoint at `path` (its policy config or the MDP switches it was
    trained under differ from the run's), or None. deploy.local asks before it starts any process."""
    state = ckpt.load(path)
    if state["config"]["policy"] != asdict(rc.policy()):
        return f"--resume: {path} has policy config {state['config']['policy']}, this run {asdict(rc.policy())}"
    saved = checkpoint_env(state)
    if saved != rc.env_switches():
        return (f"--resume: {path} was trained under the MDP switches {saved}, this run sets {rc.env_switches()}; "
                f"a run keeps its MDP (--set env. as before, or a new --name)")
    return None


def open_run(rc, run_dir: str, who: str) -> tuple["PPOLearner", dict]:
    """The learner of a training run directory (deploy.serial and learner.learner alike): built from the
    RunConfig's policy and PPO settings, resumed from <run_dir>/checkpoint.pt when train.resume is set and the
    file exists, and <run_dir>/config.json written. Returns (learner, counters): env_steps, episodes, wall and
    the run index (restarts so far) of the checkpoint, or zeros."""
    import json
    import os

    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, "checkpoint.pt")
    learner = PPOLearner(rc.policy(), rc.ppo())
    counters = {"env_steps": 0, "episodes": 0, "wall": 0.0, "run": 0}
    if rc.train.resume and not os.path.exists(path):
        print(f"[{who}] --resume: no {path}, starting a new run", flush=True)
    elif rc.train.resume:
        why = resume_conflict(rc, path)
        if why:
            raise ValueError(why)
        counters.update(learner.load(path).get("counters", {}))
        counters["run"] = int(counters["run"]) + 1
        print(f"[{who}] resumed {path}: update {learner.updates}, {counters['env_steps']} env steps", flush=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"train": asdict(rc.train), "policy": asdict(learner.policy_cfg), "ppo": asdict(learner.cfg),
                   "env": rc.env_switches(),
                   "distributed": {"run": rc.bus.run, "max_policy_lag": rc.train.max_policy_lag}}, f, indent=1)
    return learner, counters


def count_fields(batch: TensorDictBase) -> int:
    """Distinct pile fields in a batch."""
    return int(torch.unique(batch["field_id"].reshape(-1)).numel())


__all__ = ["PPOLearner", "REQUIRED_KEYS", "count_fields"]
