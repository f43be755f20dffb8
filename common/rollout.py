"""The rollout schema: what an actor puts on `keys.rollouts` and the learner trains on, written once. An actor sends
one `RolloutBatch` per env per segment of consecutive frames (`pack_segment`):

- fields (once per distinct episode of the segment): "piles" (F, P, 3) float32, "pile_mask" (F, P) bool,
  "knn" (F, P, 5) int16, "field_id" (F, 1) int64; `field_index` (T,) maps each frame to its field.
- frames (T, ...): "local_idx" (3, L) int16, "local_rel" (3, L, 3) float32, "proprio" float32, "action" (8,)
  float32, "action_log_prob" () float32, and the *next* observation and outcome sent explicitly (simplest and
  safe: no reconstruction across episode or segment boundaries): "next.local_idx", "next.local_rel",
  "next.proprio", "next.reward" (1,) float32, "next.done" / "next.terminated" / "next.truncated" (1,) bool,
  "next.accepted" (1,) bool, "next.reason" (1,) int8 (index into REASON_CODES), "next.success" (1,) bool,
  "next.start_dist" (1,) float32 (m), "next.episode_reward" (1,) float32 (running return, as TorchRL's
  RewardSum), "next.step_count" (1,) int16 (steps so far, as StepCounter), "next.stage" (1,) int8 (the TFM
  stage that decided, index into common.transition.STAGE_CODES), "next.check_s" (1,) float32 (its check time,
  s). The field of ("next", ...) is the frame's own field (a done step's next observation is the final one of
  its episode).
- policy_version (T,): learner version of the weights each frame was acted with. info: "incarnation" (random per
  actor process: the learner deduplicates by (actor, incarnation, seq)), "learner" (the incarnation of the
  learner whose weights acted every frame of it: weights from a new learner discard unfinished segments),
  "env", "kind", "feasibility". `check_segment` is what the learner checks before training on one.

`unpack_segments` turns a list of same-length segments into the learner's [B, T] TensorDict. `step_outcome` is the
per-step outcome both the actor's frames and `actors.env.PileEnv` write.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from common import protocol as P
from common.observation import ACTION_DIM, KNN, PROPRIO_DIM
from common.transition import STAGE_CODES, Reason, stage_and_time

BOUNDARY = "boundary"
"""The step outcome of a proposal whose CoM leaves the field (no TFM request)."""
REASON_CODES: tuple[str, ...] = ("ok", BOUNDARY) + tuple(r.value for r in Reason if r is not Reason.OK)
"""Integer code of every step outcome, as written in the rollouts' and the env's "reason" entry."""

FIELD_KEYS = ("piles", "pile_mask", "knn", "field_id")
"""Per-episode observation entries: sent once per segment and episode in `RolloutBatch.fields`."""
STEP_OBS = ("local_idx", "local_rel", "proprio")
"""Per-step observation entries: sent per frame, at t and (as "next.<key>") at t+1."""
OUTCOME = {  # name → (dtype on the wire, dtype on the learner)
    "reward": (np.float32, torch.float32), "done": (np.bool_, torch.bool), "terminated": (np.bool_, torch.bool),
    "truncated": (np.bool_, torch.bool), "accepted": (np.bool_, torch.bool), "reason": (np.int8, torch.int64),
    "success": (np.bool_, torch.bool), "start_dist": (np.float32, torch.float32),
    "episode_reward": (np.float32, torch.float32), "step_count": (np.int16, torch.int64),
    "stage": (np.int8, torch.int64), "check_s": (np.float32, torch.float32),
}
"""("next", name) entries of every frame, each of shape (1,)."""


def step_outcome(step, result, start_dist: float) -> dict:
    """The outcome entries of one step (`actors.mdp.StepResult` and its verdict) as Python scalars: reward,
    done, terminated, truncated, accepted, reason (REASON_CODES index), success, start_dist, stage, check_s."""
    stage, check_s = stage_and_time(result)
    return {"reward": float(step.reward), "done": bool(step.terminated or step.truncated),
            "terminated": bool(step.terminated), "truncated": bool(step.truncated), "accepted": bool(step.accepted),
            "reason": REASON_CODES.index(step.reason), "success": bool(step.success), "start_dist": float(start_dist),
            "stage": stage, "check_s": check_s}


def pack_segment(actor_id: str, seq: int, frames: list[dict], info: dict) -> P.RolloutBatch:
    """One `RolloutBatch` from an env's consecutive frames: dicts of "episode" (an `actors.mdp.Episode`), "obs"
    and "next" (observations), "action", "log_prob", "version" and the OUTCOME entries (`step_outcome`, plus
    "episode_reward" and "step_count")."""
    episodes, index = {}, []
    for f in frames:
        index.append(episodes.setdefault(f["episode"].field_id, (len(episodes), f["episode"]))[0])
    eps = [ep for _, ep in episodes.values()]
    fields = {
        "piles": np.stack([ep.piles_obs for ep in eps]).astype(np.float32),
        "pile_mask": np.stack([ep.pile_mask for ep in eps]).astype(bool),
        "knn": np.stack([ep.knn for ep in eps]).astype(np.int16),
        "field_id": np.array([[ep.field_id] for ep in eps], dtype=np.int64),
    }
    out = {}
    for k in STEP_OBS:
        dt = np.int16 if k == "local_idx" else np.float32
        out[k] = np.stack([f["obs"][k] for f in frames]).astype(dt)
        out[f"next.{k}"] = np.stack([f["next"][k] for f in frames]).astype(dt)
    out["action"] = np.stack([f["action"] for f in frames]).astype(np.float32)
    out["action_log_prob"] = np.array([f["log_prob"] for f in frames], dtype=np.float32)
    for k, (dt, _) in OUTCOME.items():
        out[f"next.{k}"] = np.array([[f[k]] for f in frames], dtype=dt)
    return P.RolloutBatch(actor_id, seq, np.array([f["version"] for f in frames], dtype=np.int64), out, fields,
                          np.array(index, dtype=np.int32), info)


def unpack_segments(msgs: list[P.RolloutBatch]):
    """[B, T] TensorDict in TorchRL collector layout (see learner.ppo) from B segments of equal length T.

    Field entries are gathered once from the concatenated fields and shared by the root and ("next", ...).
    "knn" is int32 (the learner's own working dtype); "policy_version" (B, T) is kept at the root for lag stats."""
    from tensordict import TensorDict

    T = len(msgs[0].policy_version)
    if any(len(m.policy_version) != T for m in msgs):
        raise ValueError("segments of one batch must have the same length")
    offsets = np.cumsum([0] + [len(m.fields["field_id"]) for m in msgs[:-1]])
    idx = torch.from_numpy(np.stack([m.field_index.astype(np.int64) + o for m, o in zip(msgs, offsets)]))
    shared = {}
    for k in FIELD_KEYS:
        cat = torch.from_numpy(np.concatenate([m.fields[k] for m in msgs]))
        shared[k] = (cat.to(torch.int32) if k == "knn" else cat)[idx]

    def frames(name, dtype=None):
        t = torch.from_numpy(np.stack([m.frames[name] for m in msgs]))
        return t if dtype is None else t.to(dtype)

    root = {**shared, "action": frames("action"), "action_log_prob": frames("action_log_prob"),
            "policy_version": torch.from_numpy(np.stack([m.policy_version for m in msgs]).astype(np.int64))}
    nxt = dict(shared)
    for k in STEP_OBS:
        dt = torch.int64 if k == "local_idx" else None
        root[k], nxt[k] = frames(k, dt), frames(f"next.{k}", dt)
    for k, (_, dt) in OUTCOME.items():
        nxt[k] = frames(f"next.{k}", dt)
    B = len(msgs)
    return TensorDict({**root, "next": TensorDict(nxt, batch_size=[B, T])}, batch_size=[B, T])


def segment_layout(env_cfg) -> dict:
    """{"frames" | "fields": {name: (shape after the leading dim, dtype)}} of the segments of an
    `EnvConfig`, taken from a one-frame segment packed by `pack_segment` (so the two can never disagree), and
    "max_piles". The frame's observation has the shapes of common/observation.py."""
    n, lo = env_cfg.max_piles, env_cfg.n_local
    episode = SimpleNamespace(field_id=0, piles_obs=np.zeros((n, 3)), pile_mask=np.zeros(n), knn=np.zeros((n, KNN)))
    obs = {"local_idx": np.zeros((3, lo)), "local_rel": np.zeros((3, lo, 3)), "proprio": np.zeros(PROPRIO_DIM)}
    outcome = {k: 0 for k in OUTCOME}
    frame = {"episode": episode, "obs": obs, "next": obs, "action": np.zeros(ACTION_DIM), "log_prob": 0.0,
             "version": 0, **outcome}
    seg = pack_segment("layout", 0, [frame], {})
    sig = lambda d: {k: (v.shape[1:], v.dtype) for k, v in d.items()}  # noqa: E731
    return {"frames": sig(seg.frames), "fields": sig(seg.fields), "max_piles": n}


_INDEX_RANGES = {"local_idx": "piles", "next.local_idx": "piles", "knn": "piles",
                 "next.reason": len(REASON_CODES), "next.stage": len(STAGE_CODES)}


def check_segment(msg: P.RolloutBatch, layout: dict) -> None:
    """Raise ProtocolError unless a decoded `RolloutBatch` can be trained on: exactly the layout's entries with
    its shapes and dtypes, finite floats, actions inside [-1, 1] (the tanh's image), indices in range. The schema
    check of `common.protocol` knows only the message's outer shape; this is what keeps a hostile or corrupted
    segment out of a PPO update."""
    for part in ("frames", "fields"):
        got, want = getattr(msg, part), layout[part]
        if set(got) != set(want):
            raise P.ProtocolError(f"{part}: entries {sorted(got)}, expected {sorted(want)}")
        for k, (shape, dtype) in want.items():
            v = got[k]
            if v.shape[1:] != shape or v.dtype != dtype:
                raise P.ProtocolError(f"{part}.{k}: {v.dtype}{v.shape[1:]} per row, expected {dtype}{shape}")
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise P.ProtocolError(f"{part}.{k}: not finite")
            hi = _INDEX_RANGES.get(k)
            if hi is not None:
                hi = layout["max_piles"] if hi == "piles" else hi
                if v.size and (v.min() < 0 or v.max() >= hi):
                    raise P.ProtocolError(f"{part}.{k}: indices outside [0, {hi})")
    if msg.frames["action"].size and np.abs(msg.frames["action"]).max() > 1.0:
        raise P.ProtocolError("frames.action: outside [-1, 1]")
