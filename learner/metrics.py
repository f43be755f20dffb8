"""Episode and feasibility statistics of a collected batch, shared by deploy.serial and the distributed learner."""

from __future__ import annotations

import math

from collections import deque

import torch
from tensordict import TensorDictBase

from common.rollout import REASON_CODES
from common.transition import STAGE_CODES



def batch_stats(batch: TensorDictBase) -> dict[str, float]:
    """Per-step feasibility shares, and per finished episode reward, length, success and AES.

    Reads ("next", "accepted" / "reason") for every step, and at done steps ("next", "episode_reward"),
    ("next", "step_count") (TorchRL's RewardSum / StepCounter), ("next", "success") and ("next", "start_dist")
    (m). AES = episode steps / start–target distance in mm (the paper's Fig. 5b, Table 2). Keys that the batch
    lacks are skipped."""
    nxt = batch.get("next")
    out: dict[str, float] = {"steps": float(batch.numel())}
    if "accepted" in nxt.keys():
        out["acceptance"] = nxt.get("accepted").float().mean().item()
    if "reason" in nxt.keys():
        counts = torch.bincount(nxt.get("reason").reshape(-1).long(), minlength=len(REASON_CODES)).float()
        share = counts / counts.sum().clamp_min(1)
        for name, v in zip(REASON_CODES, share.tolist()):
            out[f"reason/{name}"] = v
    if "stage" in nxt.keys():
        out.update(stage_stats(nxt.get("stage").reshape(-1).long(),
                               nxt.get("check_s").reshape(-1).float() if "check_s" in nxt.keys() else None))
    done = nxt.get("done").reshape(-1)
    n_ep = int(done.sum())
    out["episodes"] = float(n_ep)
    if n_ep:
        def at_done(key):
            return nxt.get(key).reshape(-1)[done].float() if key in nxt.keys() else None

        rew, length, succ, dist = (at_done(k) for k in ("episode_reward", "step_count", "success", "start_dist"))
        if rew is not None:
            out["episode_reward"] = rew.mean().item()
        if succ is not None:
            out["success_rate"] = succ.mean().item()
        if length is not None:
            out["episode_length"] = length.mean().item()
            if dist is not None:
                aes = length / (dist * 1000.0).clamp_min(1e-6)
                out["aes"] = aes.mean().item()
                if succ is not None and succ.any():
                    out["aes_success"] = aes[succ.bool()].mean().item()
    return out


def stage_stats(stage: torch.Tensor, check_s: torch.Tensor | None) -> dict[str, float]:
    """Which TFM stage decided the batch's steps, and what a check cost per stage.

    "certified_share": of the steps the certificate or the NLP decided (those that passed the endpoint check and
    the refutation), the share the certificate decided; "stage/<s>": share of all steps per stage;
    "check_ms/<s>": mean check time (ms) of the steps each stage decided."""
    out: dict[str, float] = {}
    counts = torch.bincount(stage, minlength=len(STAGE_CODES)).float()
    for name, c in zip(STAGE_CODES, counts.tolist()):
        out[f"stage/{name}"] = c / max(stage.numel(), 1)
    cert, nlp = counts[STAGE_CODES.index("certificate")].item(), counts[STAGE_CODES.index("nlp")].item()
    if cert + nlp:
        out["certified_share"] = cert / (cert + nlp)
    if check_s is not None:
        for i, name in enumerate(STAGE_CODES):
            sel = stage == i
            if name != "none" and sel.any():
                out[f"check_ms/{name}"] = 1e3 * check_s[sel].mean().item()
    return out


def episode_records(batch: TensorDictBase) -> list[tuple[float, float, float]]:
    """(reward, length, success) of every episode that ended in the batch."""
    nxt = batch.get("next")
    done = nxt.get("done").reshape(-1)
    if not done.any():
        return []
    cols = []
    for key in ("episode_reward", "step_count", "success"):
        cols.append(nxt.get(key).reshape(-1)[done].float().tolist() if key in nxt.keys() else [float("nan")] * int(done.sum()))
    return list(zip(*cols))


class RunningEpisodes:
    """The last `window` finished episodes, for progress lines (batch means are noisy with few episodes)."""

    def __init__(self, window: int = 100):
        self.buf: deque[tuple[float, float, float]] = deque(maxlen=window)
        self.total = 0

    def add(self, records) -> None:
        self.buf.extend(records)
        self.total += len(records)

    def mean(self, i: int) -> float:
        return sum(r[i] for r in self.buf) / len(self.buf) if self.buf else float("nan")

    @property
    def reward(self) -> float:
        return self.mean(0)

    @property
    def length(self) -> float:
        return self.mean(1)

    @property
    def success(self) -> float:
        return self.mean(2)


SCALARS = {
    # TensorBoard tag: key of batch_stats / PPOLearner.update
    "train/episode_reward": "episode_reward",
    "train/success_rate": "success_rate",
    "train/episode_length": "episode_length",
    "train/aes": "aes",
    "train/aes_success": "aes_success",
    "train/acceptance": "acceptance",
    "loss/policy": "loss_objective",
    "loss/value": "loss_critic",
    "loss/entropy": "loss_entropy",
    "ppo/entropy": "entropy",
    "ppo/kl_approx": "kl_approx",
    "ppo/clip_fraction": "clip_fraction",
    "ppo/grad_norm_actor": "grad_norm_actor",
    "ppo/grad_norm_critic": "grad_norm_critic",
    "ppo/explained_variance": "explained_variance",
    "ppo/lr": "lr",
    "ppo/log_std_mean": "log_std_mean",
    "ppo/value_target_mean": "value_target_mean",
    "perf/learner_samples_s": "samples_s",
    "perf/learner_frames_s": "frames_s",
    "tfm/certified_share": "certified_share",
}
"""TensorBoard tag → key of `batch_stats` / `PPOLearner.update`; shared by deploy.serial and the learner process
so serial and distributed runs compare tag for tag."""


def write_scalars(writer, step: int, stats: dict) -> None:
    """The SCALARS present in `stats`, each "reason/<r>" share as "feasibility/<r>", and the stage shares and
    check times as "tfm/stage/<s>" and "tfm/check_ms/<s>"."""
    for tag, key in SCALARS.items():
        if key in stats and math.isfinite(stats[key]):
            writer.add_scalar(tag, stats[key], step)
    for key, v in stats.items():
        if key.startswith("reason/"):
            writer.add_scalar(f"feasibility/{key[7:]}", v, step)
        elif key.startswith(("stage/", "check_ms/")):
            writer.add_scalar(f"tfm/{key}", v, step)


def read_scalars(run_dir) -> dict:
    """{tag: [ScalarEvent, ...]} of every TensorBoard event file in `run_dir` (for tests and plots)."""
    import os

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags: dict = {}
    for f in sorted(os.listdir(run_dir)):
        if f.startswith("events.out.tfevents"):
            ea = EventAccumulator(os.path.join(run_dir, f), size_guidance={"scalars": 0})
            ea.Reload()
            for t in ea.Tags()["scalars"]:
                tags.setdefault(t, []).extend(ea.Scalars(t))
    return tags
