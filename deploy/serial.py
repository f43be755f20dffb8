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
import signal
import sys
import time
from dataclasses import asdict

import torch

from common.cli import add_run_arguments, parser, run_config
from common.config import RunConfig
from deploy.progress import fmt_eta
from learner.metrics import RunningEpisodes, batch_stats, episode_records, write_scalars
from learner.plan_view import PlanView, log_plan
from learner.ppo import count_fields, open_run


def parse_args(argv=None) -> tuple[RunConfig, argparse.Namespace]:
    p = parser("python -m deploy.serial", __doc__)
    add_run_arguments(p, train=("env", "total_steps", "feasibility", "regime", "logdir", "name", "resume", "seed", "num_envs",
                                "frames_per_batch", "checkpoint_every", "plan_every", "max_episode_steps",
                                "certificate"), run_file=False, preset=True)
    p.add_argument("--lr", type=float, default=None, help="override PPOConfig.lr")
    p.add_argument("--entropy-coeff", type=float, default=None, help="override PPOConfig.entropy_coeff")
    p.add_argument("--parallel", action="store_true", help="step the environments in worker processes")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    a = p.parse_args(argv)
    a.set = a.set + [f"ppo.{k}={v}" for k, v in (("lr", a.lr), ("entropy_coeff", a.entropy_coeff)) if v is not None]
    rc = run_config(a).named()
    if rc.train.frames_per_batch % rc.train.num_envs:
        p.error("--frames-per-batch must be a multiple of --num-envs")
    return rc, a


def make_envs(rc: RunConfig, seed: int, parallel: bool = False):
    """`num_envs` PileEnvs (batch [num_envs]) with episode reward and step counters."""
    from torchrl.envs import ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv

    from actors.env import PileEnv

    cfg = rc.train
    fns = [functools.partial(PileEnv, rc.env(), seed=seed * 7919 + i) for i in range(cfg.num_envs)]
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


def run(rc: RunConfig, args: argparse.Namespace | None = None) -> dict:
    """Train; returns the last logged scalars."""
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector

    args = args or argparse.Namespace(parallel=False, threads=0, quiet=False)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = rc.train
    run_dir = os.path.join(cfg.logdir, cfg.name)
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    learner, counters = open_run(rc, run_dir, "serial")

    remaining = cfg.total_steps - int(counters["env_steps"])
    if remaining <= 0:
        print("[serial] nothing to do: total steps reached", flush=True)
        return {}
    remaining = -(-remaining // cfg.frames_per_batch) * cfg.frames_per_batch
    # fresh episodes on every (re)start: the run index enters the environments' seed
    env = make_envs(rc, seed=cfg.seed + 1000 * int(counters["run"]), parallel=args.parallel)
    collector = Collector(
        env,
        learner.actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=remaining,
        auto_register_policy_transforms=False,
    )
    writer = SummaryWriter(run_dir)
    episodes = RunningEpisodes(100)
    plan = PlanView(rc.env())

    def save():
        learner.save(ckpt_path, extra={"counters": dict(counters), "train": asdict(cfg), "env": rc.env_switches()})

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
    rc, args = parse_args(argv)
    run(rc, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
