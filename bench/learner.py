"""PPO update throughput on 600-pile batches (`python -m bench.learner`).

Synthetic but realistically laid out experience (learner/synthetic.py): `--envs` rows × `--steps` consecutive
steps, each row holding `--episodes` episodes on their own random 600-pile field, actions and log-probs from a
behaviour policy. Times `PPOLearner.update` (GAE + epochs × minibatches) after a warm-up update. The last line is
JSON: samples_s = frames × epochs / update time (gradient samples per second), frames_s = frames / update time
(collected frames the learner can absorb per second), the batch layout and the update settings.
"""

from __future__ import annotations

import os

# Before torch loads: OpenMP's default active waiting makes 2 torch threads 15-20x slower whenever other processes
# share the cores (see deploy/serial.py); passive waiting costs little when the cores are free.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict  # noqa: E402

import torch  # noqa: E402

from common.config import PolicyConfig, PPOConfig  # noqa: E402
from common.policy import make_actor  # noqa: E402
from learner.ppo import PPOLearner, count_fields  # noqa: E402
from learner.synthetic import synthetic_batch  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m bench.learner", description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=8, help="env rows of the synthetic batch (default %(default)s)")
    p.add_argument("--steps", type=int, default=256, help="steps per row: frames = envs × steps (default %(default)s)")
    p.add_argument("--episodes", type=int, default=3, help="episodes (distinct fields) per env row")
    p.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    p.add_argument("--updates", type=int, default=3, help="timed updates (after one warm-up)")
    p.add_argument("--epochs", type=int, default=None, help="override PPOConfig.ppo_epochs")
    p.add_argument("--mini-batch", type=int, default=None, help="override PPOConfig.mini_batch_size")
    p.add_argument("--minibatch-by", default=None, choices=["frames", "rows"],
                   help="override PPOConfig.minibatch_by (rows: minibatches of whole env rows, fewer fields each)")
    p.add_argument("--shared-encoder", action="store_true", help="critic reads the actor's GAT (detached)")
    p.add_argument("--no-dedup", action="store_true",
                   help="encode every frame's field instead of each distinct field once (for comparison)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--profile", action="store_true",
                   help="also profile one more update (cProfile) and report where its time goes (\"profile\")")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    ppo_kw = {"anneal_lr": False}
    if a.epochs is not None:
        ppo_kw["ppo_epochs"] = a.epochs
    if a.mini_batch is not None:
        ppo_kw["mini_batch_size"] = a.mini_batch
    if a.minibatch_by is not None:
        ppo_kw["minibatch_by"] = a.minibatch_by
    pol = PolicyConfig(critic_shares_encoder=a.shared_encoder)
    ppo = PPOConfig(**ppo_kw)

    t0 = time.perf_counter()
    torch.manual_seed(1)
    batch = synthetic_batch(a.envs, a.steps, a.episodes, n_piles=a.piles, max_piles=max(600, a.piles), seed=0,
                            actor=make_actor(pol))
    gen_s = time.perf_counter() - t0
    learner = PPOLearner(pol, ppo)
    if a.no_dedup:
        for m in learner.actor.modules():
            if hasattr(m, "dedup_fields"):
                m.dedup_fields = False
        for m in learner.critic.modules():
            if hasattr(m, "dedup_fields"):
                m.dedup_fields = False
    learner.update(batch)  # warm-up
    times, last = [], {}
    for _ in range(a.updates):
        t = time.perf_counter()
        last = learner.update(batch)
        times.append(time.perf_counter() - t)
        print(f"[bench] update {len(times)}: {times[-1]:.2f} s, {last['samples_s']:.0f} samples/s, "
              f"{last['frames_s']:.0f} frames/s", flush=True)
    total = sum(times)
    n = batch.numel()
    result = {
        "samples_s": round(n * ppo.ppo_epochs * a.updates / total, 1),
        "frames_s": round(n * a.updates / total, 1),
        "update_s": round(total / a.updates, 3),
        "update_s_min": round(min(times), 3),
        "batch": {"envs": a.envs, "steps": a.steps, "frames": n, "episodes_per_env": a.episodes,
                  "distinct_fields": count_fields(batch), "piles": a.piles, "max_piles": max(600, a.piles)},
        "settings": {"ppo_epochs": ppo.ppo_epochs, "mini_batch_size": ppo.mini_batch_size,
                     "grad_steps_per_update": int(last.get("grad_steps", 0)),
                     "recompute_advantage": ppo.recompute_advantage},
        "policy": {k: v for k, v in asdict(pol).items()},
        "dedup_fields": not a.no_dedup,
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "batch_gen_s": round(gen_s, 1),
    }
    if a.profile:
        result["profile"] = profile_update(learner, batch)
    print(json.dumps(result), flush=True)
    return result


PARTS = {  # share of an update → (file suffix, function) whose cumulative time it is
    "prepare": ("learner/ppo.py", "_prepare"),
    "values_and_gae": ("learner/ppo.py", "_values"),
    "minibatch_gather": ("learner/ppo.py", "_minibatches"),
    "loss_forward": ("objectives/ppo.py", "forward"),
    "gat_encoder_forward": ("common/policy.py", "_encode"),
    "backward": ("torch/_tensor.py", "backward"),
    "grad_clip": ("torch/nn/utils/clip_grad.py", "clip_grad_norm_"),
    "optimizer_step": ("torch/optim/optimizer.py", "wrapper"),
}
"""Where one PPO update spends its time (cumulative, so gat_encoder_forward is inside values_and_gae and
loss_forward; backward covers every module's backward pass, which cProfile cannot split)."""


def profile_update(learner, batch) -> dict:
    """Seconds of one update in each of PARTS, from cProfile (its overhead makes the total ~10–30 % longer)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    learner.update(batch)
    prof.disable()
    total = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats  # (file, line, function) → (calls, primitive, tottime, cumtime, callers)
    out = {"update_s": round(total, 3)}
    for part, (suffix, func) in PARTS.items():
        out[part] = round(max((v[3] for (f, _, fn), v in stats.items() if fn == func and f.endswith(suffix)),
                              default=0.0), 3)
    return out


if __name__ == "__main__":
    main()
