"""Single-process training: environments + in-process feasibility checker + PPO (`python -m deploy.serial`).

For debugging, and the baseline the distributed runtime must beat. A TorchRL `Collector` steps a batch of
`--num-envs` PileEnvs (a SerialEnv in this process, or `--parallel` for a ParallelEnv of worker processes) with
the learner's actor, each batch of `--frames-per-batch` frames ([num_envs, T] layout) goes to
`PPOLearner.update`, and the collector then takes the new weights.

Writes under <logdir>/<name>/: TensorBoard events, checkpoint.pt (every --checkpoint-every updates, at the end,
and on Ctrl-C: the first Ctrl-C stops after the running update and saves, a second one aborts). --resume
continues from checkpoint.pt (model, optimizer, RNG, counters; the environments restart on fresh episodes).
"""

from __future__ import annotations

import os

from common.threads import learner_threads  # noqa: E402

learner_threads()  # before numpy and torch load (see common/threads.py)

import argparse
import functools
import json
import signal
import sys
import time
from dataclasses import asdict

import torch

from common.config import (PolicyConfig, PPOConfig, TFMConfig, TrainConfig, env_piles, parse_overrides, piles_arg,
                           run_name)
from learner.metrics import RunningEpisodes, batch_stats, episode_records, write_scalars
from deploy.progress import fmt_eta
from learner.plan_view import PlanView, log_plan
from learner.ppo import PPOLearner, count_fields


def parse_args(argv=None) -> tuple[TrainConfig, argparse.Namespace]:
    d = TrainConfig()
    p = argparse.ArgumentParser(prog="python -m deploy.serial", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default=d.env, choices=["E1", "E2", "E3", "E4"], help="terrain (default %(default)s)")
    p.add_argument("--piles", type=piles_arg, default=str(d.n_piles), metavar="NP[,NP...]",
                   help="piles per field, Np; several (400,500,600): each episode draws one (default %(default)s)")
    p.add_argument("--total-steps", type=int, default=d.total_steps, help="env steps to train on (default %(default)s)")
    p.add_argument("--feasibility", default=d.feasibility, choices=["tfm", "kinematic"],
                   help="tfm: endpoint check + NLP in process; kinematic: endpoint check only (default %(default)s)")
    p.add_argument("--logdir", default=d.logdir, help="TensorBoard / checkpoint root (default %(default)s)")
    p.add_argument("--name", default=d.name,
                   help="run directory under --logdir (default <env>_<feasibility>_<piles>_s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from <logdir>/<name>/checkpoint.pt")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the envs and PPO (default %(default)s)")
    p.add_argument("--num-envs", type=int, default=d.num_envs, help="envs stepped in parallel (default %(default)s)")
    p.add_argument("--frames-per-batch", type=int, default=d.frames_per_batch,
                   help="env steps per PPO update, a multiple of --num-envs (default %(default)s)")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every,
                   help="PPO updates between checkpoints (default %(default)s)")
    p.add_argument("--plan-every", type=int, default=d.plan_every,
                   help="updates between TensorBoard plan pictures of the deterministic policy (0: none; "
                        "default %(default)s)")
    p.add_argument("--max-episode-steps", type=int, default=d.max_episode_steps,
                   help="episode cap (0: the environment's default, 300)")
    p.add_argument("--parallel", action="store_true", help="step the environments in worker processes")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--epochs", type=int, default=None, help="override PPOConfig.ppo_epochs")
    p.add_argument("--mini-batch", type=int, default=None, help="override PPOConfig.mini_batch_size")
    p.add_argument("--lr", type=float, default=None, help="override PPOConfig.lr")
    p.add_argument("--entropy-coeff", type=float, default=None, help="override PPOConfig.entropy_coeff")
    p.add_argument("--certificate", action=argparse.BooleanOptionalAction, default=d.certificate,
                   help="the TFM's certificate stage before the NLP (default on; off: a solve per valid step)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override PolicyConfig / PPOConfig fields, e.g. policy.init_log_std=-0.5 ppo.gamma=0.98")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    a = p.parse_args(argv)
    if a.frames_per_batch % a.num_envs:
        p.error("--frames-per-batch must be a multiple of --num-envs")
    cfg = TrainConfig(
        env=a.env,
        n_piles=max(a.piles),
        piles_draw=env_piles(a.piles)["piles_draw"],
        feasibility=a.feasibility,
        total_steps=a.total_steps,
        num_envs=a.num_envs,
        frames_per_batch=a.frames_per_batch,
        checkpoint_every=a.checkpoint_every,
        plan_every=a.plan_every,
        logdir=a.logdir,
        name=a.name or run_name(a.env, a.feasibility, a.piles, a.seed),
        seed=a.seed,
        resume=a.resume,
        max_episode_steps=a.max_episode_steps,
        certificate=a.certificate,
    )
    return cfg, a


def make_envs(cfg: TrainConfig, seed: int, parallel: bool = False):
    """`num_envs` PileEnvs (batch [num_envs]) with episode reward and step counters."""
    from torchrl.envs import ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv

    from actors.env import make_env

    over = {"max_steps": cfg.max_episode_steps} if cfg.max_episode_steps else {}
    over["tfm"] = TFMConfig(certificate=cfg.certificate)
    fns = [
        functools.partial(make_env, cfg.env, seed=seed * 7919 + i, feasibility=cfg.feasibility,
                          **env_piles(cfg.piles_draw or cfg.n_piles), **over)
        for i in range(cfg.num_envs)
    ]
    if parallel:
        base = ParallelEnv(cfg.num_envs, fns, mp_start_method="spawn")
    else:
        base = SerialEnv(cfg.num_envs, fns)
    env = TransformedEnv(base, RewardSum())
    env.append_transform(StepCounter())
    return env


class _Interrupt:
    """First SIGINT: stop after the running update (or at once while collecting). Second: abort."""

    def __init__(self):
        self.requested = False
        self.in_update = False
        self._old = None

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)

    def _handler(self, signum, frame):
        if self.requested or not self.in_update:
            self.requested = True
            raise KeyboardInterrupt
        self.requested = True
        print("\n[serial] Ctrl-C: stopping after this update (again to abort)", file=sys.stderr, flush=True)


def run(cfg: TrainConfig, args: argparse.Namespace | None = None) -> dict:
    """Train; returns the last logged scalars."""
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector

    args = args or argparse.Namespace(parallel=False, threads=0, epochs=None, mini_batch=None, lr=None,
                                      entropy_coeff=None, quiet=False, set=[])
    if args.threads:
        torch.set_num_threads(args.threads)
    run_dir = os.path.join(cfg.logdir, cfg.name)
    os.makedirs(run_dir, exist_ok=True)
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")

    over = parse_overrides(getattr(args, "set", []) or [])
    ppo_kw = {"seed": cfg.seed, "total_frames": cfg.total_steps, **over["ppo"]}
    for k, v in (("ppo_epochs", args.epochs), ("mini_batch_size", args.mini_batch), ("lr", args.lr),
                 ("entropy_coeff", args.entropy_coeff)):
        if v is not None:
            ppo_kw[k] = v
    learner = PPOLearner(PolicyConfig(**over["policy"]), PPOConfig(**ppo_kw))
    counters = {"env_steps": 0, "episodes": 0, "wall": 0.0, "run": 0}
    if cfg.resume and not os.path.exists(ckpt_path):
        print(f"[serial] --resume: no {ckpt_path}, starting a new run", flush=True)
    if cfg.resume and os.path.exists(ckpt_path):
        counters.update(learner.load(ckpt_path).get("counters", {}))
        counters["run"] = int(counters["run"]) + 1
        print(f"[serial] resumed {ckpt_path}: update {learner.updates}, {counters['env_steps']} env steps",
              flush=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"train": asdict(cfg), "policy": asdict(learner.policy_cfg), "ppo": asdict(learner.cfg)}, f,
                  indent=1)

    remaining = cfg.total_steps - int(counters["env_steps"])
    if remaining <= 0:
        print("[serial] nothing to do: total steps reached", flush=True)
        return {}
    remaining = -(-remaining // cfg.frames_per_batch) * cfg.frames_per_batch
    # fresh episodes on every (re)start: the run index enters the environments' seed
    env = make_envs(cfg, seed=cfg.seed + 1000 * int(counters["run"]), parallel=args.parallel)
    collector = Collector(
        env,
        learner.actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=remaining,
        auto_register_policy_transforms=False,
    )
    writer = SummaryWriter(run_dir)
    episodes = RunningEpisodes(100)
    plan = PlanView(cfg.env, cfg.n_piles, cfg.feasibility, cfg.max_episode_steps)

    def save():
        learner.save(ckpt_path, extra={"counters": dict(counters), "train": asdict(cfg)})

    last: dict = {}
    t_start = time.perf_counter()
    wall0 = float(counters["wall"])
    try:
        with _Interrupt() as intr:
            t_collect = time.perf_counter()
            for batch in collector:
                collect_time = time.perf_counter() - t_collect
                intr.in_update = True
                bstats = batch_stats(batch)
                episodes.add(episode_records(batch))
                ustats = learner.update(batch)
                collector.update_policy_weights_()
                intr.in_update = False
                counters["env_steps"] = int(counters["env_steps"]) + batch.numel()
                counters["episodes"] = int(counters["episodes"]) + int(bstats["episodes"])
                counters["wall"] = wall0 + time.perf_counter() - t_start
                step = int(counters["env_steps"])
                stats = {**bstats, **ustats, "env_steps_s": batch.numel() / collect_time,
                         "fields": float(count_fields(batch))}
                write_scalars(writer, step, stats)
                writer.add_scalar("perf/env_steps_s", stats["env_steps_s"], step)
                if episodes.buf:
                    writer.add_scalar("train/success_rate_100ep", episodes.success, step)
                writer.flush()
                last = stats
                if not args.quiet:
                    elapsed = time.perf_counter() - t_start
                    rate = (step - (cfg.total_steps - remaining)) / max(elapsed, 1e-9)
                    eta = (cfg.total_steps - step) / rate if rate > 0 else float("inf")
                    print(
                        f"[serial] upd {learner.updates:4d} | steps {step}/{cfg.total_steps} | "
                        f"env {stats['env_steps_s']:.0f}/s learner {ustats['samples_s']:.0f} smp/s | "
                        f"succ {episodes.success:.2f} rew {episodes.reward:.1f} len {episodes.length:.0f} "
                        f"(last {len(episodes.buf)} ep) | acc {stats.get('acceptance', float('nan')):.2f} | "
                        f"kl {ustats.get('kl_approx', 0):.4f} clip {ustats.get('clip_fraction', 0):.2f} | "
                        f"ETA {fmt_eta(eta)}",
                        flush=True,
                    )
                if cfg.checkpoint_every and learner.updates % cfg.checkpoint_every == 0:
                    save()
                if cfg.plan_every and learner.updates % cfg.plan_every == 0:
                    log_plan(plan, writer, int(counters["env_steps"]), learner.actor)
                if intr.requested:
                    break
                t_collect = time.perf_counter()
    except KeyboardInterrupt:
        print("[serial] interrupted", file=sys.stderr, flush=True)
    finally:
        save()
        print(f"[serial] checkpoint {ckpt_path} (update {learner.updates}, {counters['env_steps']} steps)",
              flush=True)
        writer.close()
        collector.shutdown()
        if not env.is_closed:
            env.close()
    return last


def main(argv=None) -> int:
    cfg, args = parse_args(argv)
    run(cfg, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
