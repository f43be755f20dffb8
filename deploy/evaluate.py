"""Evaluate a PPO checkpoint by the protocol of the paper's §4.3 / Table 2 (`python -m deploy.evaluate`).

    python -m deploy.evaluate --checkpoint runs/E1_tfm_600_s0/checkpoint.pt --env E1 --piles 600 \\
        --episodes 100 --seed 1 --feasibility tfm --out results.json [--workers K] [--max-steps 300]

Protocol. Episode i (0-based) of evaluation seed S is `PileMDP.reset(10_000_000 + 1000 S + i)`: its own field,
random start and random target area (`--sample`: actions sampled, torch seeded with the reset seed per
episode). Training draws every reset seed uniformly from [0, 2^63) (actors.env.PileEnv,
actors.actor), so a training episode repeats an evaluation one with probability ~1e-12; for i < 1000 the
episodes of two evaluation seeds are disjoint. The policy acts deterministically (tanh(μ),
`checkpoint_policy(path, deterministic=True)`), the feasibility checker is the in-process one of
actors.env.make_checker (--feasibility tfm: endpoint check + NLP; kinematic: endpoint check only), and an
episode ends at the target area or after --max-steps steps (the paper's 300; this is EnvConfig.max_steps, the
cap deploy.serial's --max-episode-steps sets, so the observation's step fraction is relative to it).

Metrics (per episode, then over episodes; `episode_metrics` and `aggregate`):
  AER          mean episode reward (sum of the step rewards, eq. 4-5, goal bonus included)
  AES          mean over episodes of steps / start-target distance in mm (AES_success: successful ones only)
  ASR          share of episodes that reach the target area
  ATR          --feasibility kinematic only: share of the policy's accepted transitions (pooled over episodes)
               that the full TFM (endpoint check + NLP) also accepts; null with tfm (1 by construction).
               ATR_episode: share of successful episodes all of whose accepted transitions pass the TFM.
  mean_steps, acceptance (accepted / all steps, pooled), reasons (share of all steps by outcome).
  repaired     share of all steps whose body move the reach search replaced (EnvConfig.reach_projection and
               stall_escape): how much of the walking the MDP's repair did rather than the policy.
  relanded     share of all steps whose swing footholds ReachSearch.best_landing chose instead of the selectors
               (EnvConfig.stall_escape and cramped_landing).
  policy_alone (--policy-alone) ASR, AES, outcomes, ... of the same episodes with those repairs off
               (REPAIRS_OFF): what the policy does on its own.
  outcomes     failure taxonomy, share of episodes (`outcome`): success; stuck (a run of >= STUCK_RUN consecutive
               rejections with the same reason, the deterministic policy repeating itself, or no step accepted
               at all); boundary (the same,
               the reason being that the CoM would leave the field); stalled (the cap reached stepping in place:
               the body unmoved, every step accepted, for the last STUCK_RUN steps); wandering (the cap reached
               otherwise: the robot kept moving but not to the target). stuck_reasons: what the stuck ones
               repeated.

Episodes run on --workers spawned processes (default: all cores; 1 runs in this process), one thread each.
Progress goes to stderr; --out gets {"config", "episodes" (one row per episode), "aggregate"}; the aggregate is
the last stdout line. Bad input (missing or unreadable checkpoint, unknown env, ...) exits with code 2.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()  # before numpy loads, here and in every spawned worker (they import this module first)

import argparse
import json
import multiprocessing
import os
import sys
import time
from collections import Counter
from typing import Callable, Sequence

import numpy as np

from actors.episode import StepRecord
from actors.mdp import STALL_MOVE
from common.config import (REGIMES, EnvConfig, checkpoint_env, env_piles, env_switches, regime_robot,
                           with_switches)
from common.terrain import KINDS
from common.transition import FeasibilityResult, TransitionRequest
from deploy.progress import fmt_eta

FEASIBILITY = ("tfm", "kinematic")
OUTCOMES = ("success", "stuck", "stalled", "boundary", "wandering")
STUCK_RUN = 20
"""Consecutive rejections with one reason that make a failed episode "stuck" (issue 16); as many final steps in
place make it "stalled"."""
SEED_BASE = 10_000_000
SEED_STRIDE = 1000
Checker = Callable[[TransitionRequest], FeasibilityResult]


def episode_seed(seed: int, i: int) -> int:
    """The `PileMDP.reset` seed of evaluation episode `i` under evaluation seed `seed` (module docstring)."""
    return SEED_BASE + SEED_STRIDE * seed + i


# ----- metrics (pure) ------------------------------------------------------------------------------------------
def outcome(records: Sequence[StepRecord]) -> tuple[str, str | None, int | None]:
    """(outcome of OUTCOMES, the repeated reason, the step its longest run began) of one episode."""
    best, best_reason, best_start, run, start = 0, None, None, 0, 0
    prev = None
    for i, r in enumerate(records):
        reason = None if r.step.accepted else r.step.reason
        if reason is not None and reason == prev:
            run += 1
        elif reason is not None:
            run, start = 1, i
        else:
            run = 0
        prev = reason
        if run > best:
            best, best_reason, best_start = run, reason, start
    if records[-1].step.success:
        return "success", None, None
    if best >= STUCK_RUN or not any(r.step.accepted for r in records):
        return ("boundary" if best_reason == "boundary" else "stuck"), best_reason, best_start
    tail = records[-STUCK_RUN:]
    if len(tail) == STUCK_RUN and all(np.linalg.norm(r.step.state.com - r.state.com) < STALL_MOVE for r in tail):
        return "stalled", None, len(records) - STUCK_RUN
    return "wandering", None, None


def episode_metrics(records: Sequence[StepRecord], full_check: Checker | None = None) -> dict:
    """One episode's row. `full_check` (the full TFM, for kinematic-trained policies) is asked about every
    accepted transition; without it the TFM fields are None."""
    if not records:
        raise ValueError("an episode has at least one step")
    ep = records[0].state.episode
    last = records[-1].step
    steps = len(records)
    accepted = [r for r in records if r.step.accepted]
    dist_mm = ep.start_target_dist * 1e3
    kind, stuck_reason, stuck_from = outcome(records)
    row = {
        "outcome": kind,
        "stuck_reason": stuck_reason,
        "stuck_from": stuck_from,
        "steps": steps,
        "accepted": len(accepted),
        "repaired": sum(bool(r.proposal.repaired) for r in records),
        "relanded": sum(bool(r.proposal.relanded) for r in records),
        "success": bool(last.success),
        "reward": float(sum(r.step.reward for r in records)),
        "start_target_mm": dist_mm,
        "final_dist_mm": float(np.linalg.norm(last.state.com[:2] - ep.target)) * 1e3,
        "aes": steps / dist_mm,
        "reasons": dict(Counter(r.step.reason for r in records)),
        "tfm_checked": None,
        "tfm_feasible": None,
        "tfm_reasons": None,
    }
    if full_check is not None:
        verdicts = [full_check(r.proposal.request) for r in accepted]
        row["tfm_checked"] = len(verdicts)
        row["tfm_feasible"] = sum(bool(v.feasible) for v in verdicts)
        row["tfm_reasons"] = dict(Counter(v.reason.value for v in verdicts if not v.feasible))
    return row


def _mean(xs: Sequence[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def aggregate(rows: Sequence[dict]) -> dict:
    """The Table 2 metrics over episode rows of `episode_metrics` (None where undefined)."""
    if not rows:
        raise ValueError("no episodes to aggregate")
    success = [r for r in rows if r["success"]]
    steps = sum(r["steps"] for r in rows)
    reasons: Counter = Counter()
    for r in rows:
        reasons.update(r["reasons"])
    checked = [r for r in rows if r["tfm_checked"] is not None]
    n_checked = sum(r["tfm_checked"] for r in checked)
    atr = sum(r["tfm_feasible"] for r in checked) / n_checked if checked and n_checked else None
    atr_ep = None
    if checked and success:
        atr_ep = sum(r["tfm_feasible"] == r["tfm_checked"] for r in success) / len(success)
    rewards = [r["reward"] for r in rows]
    return {
        "episodes": len(rows),
        "AER": _mean(rewards),
        "AER_std": float(np.std(rewards)),
        "AES": _mean([r["aes"] for r in rows]),
        "AES_success": _mean([r["aes"] for r in success]),
        "ASR": len(success) / len(rows),
        "ATR": atr,
        "ATR_episode": atr_ep,
        "mean_steps": steps / len(rows),
        "acceptance": sum(r["accepted"] for r in rows) / steps,
        "repaired": sum(r.get("repaired", 0) for r in rows) / steps,
        "relanded": sum(r.get("relanded", 0) for r in rows) / steps,
        "reasons": {k: v / steps for k, v in sorted(reasons.items())},
        "outcomes": {k: sum(r["outcome"] == k for r in rows) / len(rows) for k in OUTCOMES},
        "stuck_reasons": dict(Counter(r["stuck_reason"] for r in rows if r["stuck_reason"])),
        "mean_final_dist_mm": _mean([r["final_dist_mm"] for r in rows]),
    }


# ----- running episodes ----------------------------------------------------------------------------------------
def mdp_switches(checkpoint: str, overrides: dict | None = None) -> dict:
    """The MDP switches an evaluation of `checkpoint` runs with: those its run trained under
    (common.config.checkpoint_env), then `overrides` (`--set env.FIELD=VALUE`) on top."""
    from common import checkpoint as ckpt

    return {**checkpoint_env(ckpt.load(checkpoint)), **(overrides or {})}


def build_context(checkpoint: str, env: str, piles: int, feasibility: str, max_steps: int,
                  sample: bool = False, regime: str = "default", switches: dict | None = None) -> dict:
    """MDP (with the checkpoint's switches, then `switches`), checker, policy (deterministic unless `sample`) and
    (kinematic only) the full TFM of one evaluating process."""
    from actors.env import make_checker
    from actors.episode import checkpoint_policy
    from actors.mdp import PileMDP
    from feasibility_workers.tfm import TFM, field_bounds

    cfg = with_switches(EnvConfig(kind=env, feasibility=feasibility, max_steps=max_steps, robot=regime_robot(regime),
                                  **env_piles(piles)), mdp_switches(checkpoint, switches))
    full_check = TFM(cfg.robot, cfg.tfm, field_bounds=field_bounds(cfg.terrain)).check if feasibility == "kinematic" else None
    return {"mdp": PileMDP(cfg), "checker": make_checker(cfg), "full_check": full_check,
            "act": checkpoint_policy(checkpoint, deterministic=not sample), "max_steps": max_steps,
            "sample": sample, "checkpoint": checkpoint, "regime": regime}


def run_episode(ctx: dict, seed: int, i: int) -> dict:
    """Episode `i` of evaluation seed `seed` as a row (index, reset seed, metrics, wall time)."""
    from actors.episode import record_episode

    t0 = time.perf_counter()
    mdp, reset_seed = ctx["mdp"], episode_seed(seed, i)
    if ctx["sample"]:
        import torch

        torch.manual_seed(reset_seed)  # the sampled actions of an episode do not depend on the process running it
    records = record_episode(mdp, mdp.reset(reset_seed), ctx["act"], ctx["checker"], ctx["max_steps"])
    row = episode_metrics(records, ctx["full_check"])
    return {"episode": i, "reset_seed": reset_seed, **row, "wall_s": time.perf_counter() - t0}


_WORKER: dict = {}


def _init_worker(*args) -> None:
    """Pool initializer: one torch thread, the context built once. A failure is kept and raised by the first
    task (an initializer that raises makes multiprocessing.Pool respawn workers forever)."""
    import torch

    torch.set_num_threads(1)
    try:
        _WORKER.update(build_context(*args))
    except Exception as exc:  # noqa: BLE001 - reported through the task
        _WORKER["error"] = f"{type(exc).__name__}: {exc}"


def _worker_task(task: tuple[int, int]) -> dict:
    if "error" in _WORKER:
        raise RuntimeError(f"evaluation worker failed to start: {_WORKER['error']}")
    return run_episode(_WORKER, *task)


def validate(checkpoint: str, env: str, piles: int, episodes: int, feasibility: str, workers: int,
             max_steps: int) -> dict:
    """Raise ValueError / FileNotFoundError on bad input; returns (the checkpoint file, its counters)."""
    if env not in KINDS:
        raise ValueError(f"unknown env {env!r}; expected one of {', '.join(KINDS)}")
    if feasibility not in FEASIBILITY:
        raise ValueError(f"unknown feasibility {feasibility!r}; expected one of {', '.join(FEASIBILITY)}")
    for name, v, lo in (("episodes", episodes, 1), ("workers", workers, 1), ("max_steps", max_steps, 1),
                        ("piles", piles, 10)):
        if v < lo:
            raise ValueError(f"{name} must be at least {lo}, got {v}")
    from common import checkpoint as ckpt

    checkpoint = ckpt.resolve(checkpoint)
    try:
        state = ckpt.load(checkpoint)
        missing = {"actor", "config", "counters"} - set(state)
        if missing:
            raise KeyError(f"no {', '.join(sorted(missing))}")
        counters = state["counters"]
    except Exception as exc:  # noqa: BLE001 - any failure here means the file is not a PPO checkpoint
        raise ValueError(f"not a readable PPO checkpoint: {checkpoint} ({type(exc).__name__}: {exc})") from exc
    return checkpoint, {k: int(v) for k, v in counters.items()}


REPAIRS_OFF = {"reach_projection": False, "stall_escape": False, "cramped_landing": 0.0, "dynamics_backoff": 0.0}
"""The MDP switches that turn its repairs off (the reach repair, the stall escape, cramped landing, the dynamics
backoff): what the `policy_alone` figure runs under."""
ALONE_KEYS = ("ASR", "AES", "AER", "mean_steps", "acceptance", "repaired", "relanded", "outcomes", "stuck_reasons",
              "mean_final_dist_mm")


def evaluate(checkpoint: str, env: str, piles: int = 600, episodes: int = 100, seed: int = 0,
             feasibility: str = "tfm", workers: int | None = None, max_steps: int = 300, *,
             sample: bool = False, progress: bool = True, pool: bool | None = None, regime: str = "default",
             switches: dict | None = None, policy_alone: bool = False) -> dict:
    """Run the protocol; returns {"config", "episodes", "aggregate"}. `pool` None: a process pool iff
    workers > 1 (True forces one, for tests). `switches`: MDP switches over the checkpoint's own.
    `policy_alone`: also run the same episodes with the MDP's repairs off (REPAIRS_OFF) and put their ALONE_KEYS
    in aggregate["policy_alone"]: the policy's own skill, beside the repaired share."""
    if policy_alone:
        out = evaluate(checkpoint, env, piles, episodes, seed, feasibility, workers, max_steps, sample=sample,
                       progress=progress, pool=pool, regime=regime, switches=switches)
        alone = evaluate(checkpoint, env, piles, episodes, seed, feasibility, workers, max_steps, sample=sample,
                         progress=progress, pool=pool, regime=regime, switches={**(switches or {}), **REPAIRS_OFF})
        out["aggregate"]["policy_alone"] = {k: alone["aggregate"][k] for k in ALONE_KEYS}
        return out
    workers = min(workers or os.cpu_count() or 1, max(episodes, 1))
    checkpoint, counters = validate(checkpoint, env, piles, episodes, feasibility, workers, max_steps)
    regime_robot(regime)  # an unknown regime is refused before any process starts
    if episodes > SEED_STRIDE:
        print(f"[evaluate] warning: {episodes} episodes > {SEED_STRIDE}: reset seeds overlap with those of "
              f"seed {seed + 1}", file=sys.stderr)
    switches = mdp_switches(checkpoint, switches)
    args = (checkpoint, env, piles, feasibility, max_steps, sample, regime, switches)
    tasks = [(seed, i) for i in range(episodes)]
    rows: list[dict] = []
    t0 = time.perf_counter()

    def report(row: dict) -> None:
        rows.append(row)
        if progress:
            done, el = len(rows), time.perf_counter() - t0
            rate = done / max(el, 1e-9)
            asr = sum(r["success"] for r in rows) / done
            print(f"[evaluate] {env}/{feasibility} {done}/{episodes} episodes | ASR {asr:.2f} | "
                  f"{rate:.2f} ep/s | ETA {fmt_eta((episodes - done) / rate)}", file=sys.stderr, flush=True)

    if pool if pool is not None else workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=args) as p:
            for row in p.imap_unordered(_worker_task, tasks, chunksize=1):
                report(row)
    else:
        import torch

        torch.set_num_threads(1)
        context = build_context(*args)
        for task in tasks:
            report(run_episode(context, *task))
    rows.sort(key=lambda r: r["episode"])
    config = {
        "checkpoint": os.path.abspath(checkpoint), "checkpoint_counters": counters, "env": env, "piles": piles,
        "episodes": episodes, "seed": seed, "feasibility": feasibility, "workers": workers,
        "max_steps": max_steps, "deterministic": not sample, "regime": regime, "mdp_switches": switches,
        "reset_seeds": f"{SEED_BASE} + {SEED_STRIDE} * seed + i",
        "wall_s": time.perf_counter() - t0,
    }
    return {"config": config, "episodes": rows, "aggregate": aggregate(rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a learner.ppo checkpoint: checkpoint.pt, or the run / checkpoints/<name> directory holding it")
    ap.add_argument("--env", required=True, choices=KINDS, help="terrain to evaluate on")
    ap.add_argument("--piles", type=int, default=600, help="Np (E4 ignores it: one fixed course)")
    ap.add_argument("--episodes", type=int, default=100, help="random start/target pairs (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed S (reset seeds 10_000_000 + 1000 S + i)")
    ap.add_argument("--feasibility", default="tfm", choices=FEASIBILITY,
                    help="how transitions are decided during evaluation (default %(default)s)")
    ap.add_argument("--out", default="results.json",
                    help="JSON with the config, every episode and the metrics (default %(default)s)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: os.cpu_count(); 1: in process)")
    ap.add_argument("--max-steps", type=int, default=300, help="episode cap (the paper's 300)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES; default %(default)s)")
    ap.add_argument("--sample", action="store_true",
                    help="sample actions from the policy instead of the paper's deterministic mean (a supplement: "
                         "a deterministic policy repeats a rejected action while the state stays)")
    ap.add_argument("--set", nargs="*", default=[], metavar="env.FIELD=VALUE",
                    help="MDP switches (EnvConfig fields, env.robot.FIELD, env.terrain.FIELD) over those the "
                         "checkpoint trained under, e.g. env.cramped_landing=0 env.terrain.height_range=0.045")
    ap.add_argument("--policy-alone", action="store_true",
                    help="also run the episodes with the MDP's repairs off (reach repair, stall escape, cramped "
                         "landing): aggregate.policy_alone, the policy's own skill")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    a = ap.parse_args(argv)
    try:
        switches = env_switches(a.set)
    except ValueError as exc:
        ap.error(str(exc))
    try:
        result = evaluate(a.checkpoint, a.env, a.piles, a.episodes, a.seed, a.feasibility, a.workers, a.max_steps,
                          sample=a.sample, progress=not a.quiet, regime=a.regime, switches=switches,
                          policy_alone=a.policy_alone)
    except (ValueError, FileNotFoundError) as exc:
        print(f"deploy.evaluate: error: {exc}", file=sys.stderr)
        return 2
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"[evaluate] wrote {a.out} ({result['config']['wall_s']:.1f} s)", file=sys.stderr)
    print(json.dumps(result["aggregate"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
