"""What a per-step duration would change in the dynamic regime (issue 29): the shortest T at which each accepted
transition of a policy is feasible, and the body speed that would give.

    python -m bench.duration --checkpoint checkpoints/dynamic/E1_tfm checkpoints/dynamic/E1_kinematic \
        --feasibility tfm kinematic --env E1 --episodes 10 --seed 2

Runs --episodes evaluation episodes of a checkpoint (deploy.evaluate's episodes and checker, --feasibility
tfm or kinematic, deterministic policy,
`--regime dynamic` by default: T = 0.12 s, μ = 0.15), keeps every accepted transition, and for each bisects the
shortest step duration T_min in [--t-min, --t-max] at which the full TFM (refutation, certificate, NLP) accepts
the same transition (poses and footholds unchanged). Friction bounds a rest-to-rest move by ~0.45 μ g T², so
where it binds the reachable speed Δ / T grows with T: the fixed T of the regime caps it, not the robot. Prints
per policy the median move (mm), steps per mm, the fixed-T body speed (mm/s of motion) and, at each
transition's own T_min, the speed and the share of transitions for which a shorter T would do; the last line is
JSON. A transition infeasible at every T up to --t-max counts at --t-max.
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def shortest_duration(check, request, lo: float, hi: float, iters: int) -> float:
    """The shortest T in [lo, hi] (bisection, `iters` halvings) at which check(request with duration T) is feasible,
    assuming feasibility is monotone in T; hi if it is infeasible at hi too."""
    ok = lambda t: check(dataclasses.replace(request, duration=t)).feasible  # noqa: E731
    if ok(lo):
        return lo
    if not ok(hi):
        return hi
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def measure(checkpoint: str, env: str, piles: int, episodes: int, seed: int, regime: str, feasibility: str, t_range,
            iters: int) -> dict:
    from actors.episode import record_episode
    from deploy.evaluate import build_context, episode_seed
    from feasibility_workers.tfm import TFM, field_bounds

    ctx = build_context(checkpoint, env, piles, feasibility, 300, regime=regime)
    mdp = ctx["mdp"]
    tfm = TFM(mdp.cfg.robot, mdp.cfg.tfm, field_bounds=field_bounds(mdp.cfg.terrain))
    moves, t_mins, steps, dist = [], [], 0, 0.0
    for i in range(episodes):
        state = mdp.reset(episode_seed(seed, i))
        records = record_episode(mdp, state, ctx["act"], ctx["checker"], ctx["max_steps"])
        steps += len(records)
        dist += 1e3 * state.episode.start_target_dist
        for r in records:
            if r.step.accepted:
                req = r.proposal.request
                moves.append(1e3 * float(np.linalg.norm(np.asarray(req.com1)[:2] - np.asarray(req.com0)[:2])))
                t_mins.append(shortest_duration(tfm.check, req, *t_range, iters))
        print(f"[duration] {env} episode {i + 1}/{episodes}: {len(moves)} transitions", file=sys.stderr, flush=True)
    moves, t_mins = np.array(moves), np.array(t_mins)
    t = mdp.cfg.robot.step_duration
    return {"checkpoint": checkpoint, "env": env, "piles": piles, "feasibility": feasibility, "transitions": len(moves),
            "steps_per_mm": steps / max(dist, 1e-9), "move_median_mm": float(np.median(moves)),
            "fixed_T_s": t, "speed_fixed_mm_s": float(np.sum(moves) / (len(moves) * t)),
            "T_min_median_s": float(np.median(t_mins)), "shorter_T_share": float(np.mean(t_mins < t - 1e-9)),
            "speed_own_T_mm_s": float(np.sum(moves) / np.sum(t_mins))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.duration", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", required=True, help="checkpoint file(s) or run directories")
    ap.add_argument("--env", default="E1", choices=["E1", "E2", "E3", "E4"])
    ap.add_argument("--piles", type=int, default=600)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=2, help="evaluation seed (deploy.evaluate's episodes)")
    ap.add_argument("--regime", default="dynamic", help="the robot's regime (common.config.REGIMES)")
    ap.add_argument("--feasibility", nargs="+", default=["tfm"], choices=["tfm", "kinematic"],
                    help="the checker each checkpoint's episodes run with (one, or one per checkpoint)")
    ap.add_argument("--t-min", type=float, default=0.06, help="shortest step duration tried (s)")
    ap.add_argument("--t-max", type=float, default=0.5, help="longest step duration tried (s)")
    ap.add_argument("--bisections", type=int, default=6)
    a = ap.parse_args(argv)
    t0, rows = time.perf_counter(), []
    if len(a.feasibility) not in (1, len(a.checkpoint)):
        ap.error("--feasibility: give one checker, or one per checkpoint")
    for ck, feas in zip(a.checkpoint, a.feasibility * len(a.checkpoint) if len(a.feasibility) == 1 else a.feasibility):
        row = measure(ck, a.env, a.piles, a.episodes, a.seed, a.regime, feas, (a.t_min, a.t_max), a.bisections)
        rows.append(row)
        print(f"{ck}: {row['transitions']} transitions, median move {row['move_median_mm']:.1f} mm, "
              f"{row['steps_per_mm']:.3f} steps/mm; at T = {row['fixed_T_s']} s {row['speed_fixed_mm_s']:.0f} mm/s; "
              f"own shortest T (median {row['T_min_median_s']:.3f} s): {row['speed_own_T_mm_s']:.0f} mm/s, "
              f"{100 * row['shorter_T_share']:.0f} % could be shorter")
    print(json.dumps({"rows": rows, "wall_s": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
