"""PPO update throughput on the shipped recipe's batches (`python -m bench.learner`).

Synthetic but realistically laid out experience (learner/synthetic.py): `--envs` rows × `--steps` consecutive
steps (the defaults: the 32 segments of 64 frames that make a 2,048-frame batch of deploy.local), each row holding
`--episodes` episodes on their own random field of Np drawn from `--piles` (padded to 600), actions and log-probs
from a behaviour policy; PPO settings of the shipped recipe (5 epochs, row minibatches) unless overridden. Times
`PPOLearner.update` (GAE + epochs × minibatches) after a warm-up update. The last line is JSON: samples_s = frames
× epochs / update time (gradient samples per second), frames_s = frames / update time (collected frames the
learner can absorb per second), cpu_ms_per_frame (the process's CPU time per collected frame, the median
update's: what one env step costs the learner, whatever else shares the cores), the batch layout and the
update settings.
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

from common.config import PRESETS, PolicyConfig, PPOConfig, parse_overrides, piles_arg  # noqa: E402
from common.policy import make_actor  # noqa: E402
from learner.ppo import PPOLearner, count_fields  # noqa: E402
from learner.synthetic import synthetic_batch  # noqa: E402


SHIPPED_PPO = parse_overrides(PRESETS["shipped"]["overrides"])["ppo"]
"""The shipped recipe's PPO settings (common.config.PRESETS): the bench's defaults."""


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m bench.learner", description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=32, help="env rows of the synthetic batch (default %(default)s)")
    p.add_argument("--steps", type=int, default=64, help="steps per row: frames = envs × steps (default %(default)s)")
    p.add_argument("--episodes", type=int, default=1, help="episodes (distinct fields) per env row "
                   "(default %(default)s)")
    p.add_argument("--piles", type=piles_arg, default=(400, 500, 600),
                   help="Np, or several (each episode draws one; default 400,500,600, the shipped recipe's)")
    p.add_argument("--updates", type=int, default=3, help="timed updates (after one warm-up)")
    p.add_argument("--epochs", type=int, default=SHIPPED_PPO["ppo_epochs"],
                   help="PPOConfig.ppo_epochs (default %(default)s, the shipped recipe's)")
    p.add_argument("--mini-batch", type=int, default=None, help="override PPOConfig.mini_batch_size")
    p.add_argument("--minibatch-by", default=SHIPPED_PPO["minibatch_by"], choices=["frames", "rows"],
                   help="PPOConfig.minibatch_by (default %(default)s, the shipped recipe's; rows: minibatches of "
                   "whole env rows, fewer fields each)")
    p.add_argument("--shared-encoder", action="store_true", help="critic reads the actor's GAT (detached)")
    p.add_argument("--no-dedup", action="store_true",
                   help="encode every frame's field instead of each distinct field once (for comparison)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default %(default)s, as deploy.local's learner; 0: torch's default)")
    p.add_argument("--profile", action="store_true",
                   help="also profile one more update (cProfile) and report where its time goes (\"profile\")")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    ppo_kw = {"anneal_lr": False, "ppo_epochs": a.epochs, "minibatch_by": a.minibatch_by}
    if a.mini_batch is not None:
        ppo_kw["mini_batch_size"] = a.mini_batch
    pol = PolicyConfig(critic_shares_encoder=a.shared_encoder)
    ppo = PPOConfig(**ppo_kw)

    t0 = time.perf_counter()
    torch.manual_seed(1)
    max_piles = max(600, *a.piles)
    batch = synthetic_batch(a.envs, a.steps, a.episodes, n_piles=a.piles, max_piles=max_piles, seed=0,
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
    times, cpu, last = [], [], {}
    for _ in range(a.updates):
        t, c = time.perf_counter(), time.process_time()
        last = learner.update(batch)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        print(f"[bench] update {len(times)}: {times[-1]:.2f} s, {last['samples_s']:.0f} samples/s, "
              f"{last['frames_s']:.0f} frames/s", flush=True)
    total = sum(times)
    n = batch.numel()
    result = {
        "samples_s": round(n * ppo.ppo_epochs * a.updates / total, 1),
        "frames_s": round(n * a.updates / total, 1),
        "update_s": round(total / a.updates, 3),
        "update_s_min": round(min(times), 3),
        "cpu_ms_per_frame": round(sorted(cpu)[len(cpu) // 2] / n * 1e3, 3),
        "batch": {"envs": a.envs, "steps": a.steps, "frames": n, "episodes_per_env": a.episodes,
                  "distinct_fields": count_fields(batch), "piles": list(a.piles), "max_piles": max_piles},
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
        result["profile_minibatch"] = profile_minibatch(learner, batch)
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


def profile_minibatch(learner, batch, repeats: int = 10) -> dict:
    """CPU ms of one gradient step's parts on the batch's first minibatch, forward and forward + backward each
    (the backward that cProfile cannot split): the GAT over its distinct fields (one network's), the whole field
    encoder (GAT + readouts), one network (encoder + heads), both networks with the loss, the optimiser step.
    Differences between nested rows are what each layer adds (e.g. heads = network − encoder)."""
    from common.policy import OBS_KEYS, policy_net

    data = learner._prepare(batch)
    with torch.no_grad():
        learner._values(data)
        learner.advantage(data)
    mb = next(learner._minibatches(data, max(1, round(data.numel() / learner.cfg.mini_batch_size))))
    net = policy_net(learner.actor)
    enc, obs = net.encoder, [mb.get(k) for k in OBS_KEYS]
    fid = obs[3].reshape(-1)
    uniq, inv = torch.unique(fid, return_inverse=True)
    first = torch.full((len(uniq),), len(fid), dtype=torch.long).scatter_reduce_(0, inv, torch.arange(len(fid)),
                                                                                 reduce="amin")
    fields = (obs[0][first], obs[1][first].bool(), obs[2][first])

    def loss():
        out = learner.loss(mb)
        return out["loss_objective"] + out["loss_critic"]

    parts = {"gat": lambda: enc.nodes(*fields), "encoder": lambda: torch.cat([x.flatten(1) for x in enc(*obs[:6])], 1),
             "network": lambda: net(*obs), "loss": loss}

    def cpu_ms(f) -> float:
        f()
        t = time.process_time()
        for _ in range(repeats):
            f()
        return round((time.process_time() - t) / repeats * 1e3, 2)

    def with_backward(f):
        def g():
            out = f()
            out.backward(torch.ones_like(out) if out.ndim else None)
        return g

    out = {"frames": len(fid), "fields": len(uniq)}
    for name, f in parts.items():
        with torch.no_grad():
            out[f"{name}_fwd_ms"] = cpu_ms(f)
        out[f"{name}_fwd_bwd_ms"] = cpu_ms(with_backward(f))
    learner.optim.zero_grad(set_to_none=True)
    with_backward(loss)()
    out["optimizer_step_ms"] = cpu_ms(learner.optim.step)  # the bench is over: the steps it takes do not matter
    return out


if __name__ == "__main__":
    main()
