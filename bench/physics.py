"""Speed of the MuJoCo executor (physics/): real-time factor per process, and episodes/s through deploy.simulate.

    python -m bench.physics --episodes 8 --regimes default dynamic --throughput-episodes 12

(a) rtf. Plans `--episodes` episodes of evaluation seed `--seed` on `--env`/`--piles` with the shipped TFM policy
of each regime (default: checkpoints/<env>_tfm; dynamic: checkpoints/dynamic/<env>_tfm, T = 0.12 s, μ = 0.15),
exactly as deploy.simulate does (deploy.export.plan_episode; not timed), then executes each plan in this process
on one core (physics.executor.Simulation) and reports the median, p10 and p90 of rtf = simulated s / wall s of
`Simulation.execute` (the executor's own figure: settling and every step, the judging included; building the
MJCF model is timed apart, `build_ms`), the same with process CPU time (`cpu_rtf_median`), and where the
execution's time goes: `mj_step` (the physics), the controller (`TrackingController.control` and `.hold`) and
the rest (the executor's bookkeeping of the truth: slip, lift-off, contacts). The issue's target is rtf ≥ 10 per
process (an executed episode of ~15 steps × 0.5 s in under a second); `meets_target` checks the median over
every executed plan.

(b) episodes/s. `deploy.simulate.simulate(...)` of `--throughput-episodes` episodes (E1 default regime, the same
policy and seed) with workers=1 (in process) and workers=2 (a spawn pool), one after the other in this run:
planning plus execution per episode, the context and pool start-up included (what a user of the command gets),
and `speedup_w2` = their ratio. The workers=1 run reuses this process, whose imports are done; a pool pays its
workers' start-up (spawn, imports, the context: 5-12 s on 2 cores), so `busy_episodes_per_s` and
`busy_speedup_w2` also give the rate without it: episodes per worker-second of planning plus execution
(Σ (plan_s + wall_s) of the episodes / workers, as if evenly spread), and `startup_s` what the wall time spent
besides. `other_load_cores` says how busy the machine was with other programs meanwhile (a 2-core machine
shared with other work gives w2 less than 2 cores). `--throughput-episodes 0` skips (b).

Progress goes to stderr; a human summary, then ONE JSON object on the last stdout line.
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread()  # before numpy: one core per process

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from common.config import REGIMES  # noqa: E402
from common.lifecycle import machine_busy_seconds  # noqa: E402

TARGET_RTF = 10.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def log(msg: str) -> None:
    print(f"[bench.physics] {msg}", file=sys.stderr, flush=True)


def checkpoint_for(regime: str, env: str) -> str:
    """The shipped TFM policy of a regime."""
    sub = () if regime == "default" else (regime,)
    return os.path.join(ROOT, "checkpoints", *sub, f"{env}_tfm")


# ----- (a) rtf per process -----------------------------------------------------------------------------------------
def make_plans(checkpoint: str, env: str, piles: int, regime: str, seed: int, episodes: int) -> list[dict]:
    """The plans of episodes 0..episodes−1 of evaluation seed `seed`, as deploy.simulate plans them."""
    import torch

    from deploy.evaluate import build_context, validate
    from deploy.export import plan_episode

    torch.set_num_threads(1)
    checkpoint, _ = validate(checkpoint, env, piles, episodes, "tfm", 1, 300)
    ctx = build_context(checkpoint, env, piles, "tfm", 300, regime=regime)
    plans = []
    for i in range(episodes):
        plans.append(plan_episode(ctx, seed, i))
        log(f"planned {regime} {i + 1}/{episodes}: {len(plans[-1]['steps'])} steps")
    return plans


class _Clock:
    """Accumulated wall time of the calls of one function."""

    def __init__(self, fn):
        self.fn, self.s, self.calls = fn, 0.0, 0

    def __call__(self, *a, **kw):
        t = time.perf_counter()
        try:
            return self.fn(*a, **kw)
        finally:
            self.s += time.perf_counter() - t
            self.calls += 1


class _TimedMujoco:
    """The mujoco module as physics.executor sees it, with mj_step timed (every other name forwarded)."""

    def __init__(self, module):
        self._module = module
        self.mj_step = _Clock(module.mj_step)

    def __getattr__(self, name):
        return getattr(self._module, name)


def execute_timed(plan: dict) -> dict:
    """Execute one plan in this process; its times: build, execution wall and CPU, mj_step, controller."""
    from deploy.simulate import plan_piles
    from physics import executor
    from physics.executor import Simulation

    real = executor.mujoco
    timed = _TimedMujoco(real)
    executor.mujoco = timed  # only this module's calls (Simulation.execute, place_start) are timed
    try:
        t0 = time.perf_counter()
        sim = Simulation(plan, plan_piles(plan))
        build_s = time.perf_counter() - t0
        control, hold = _Clock(sim.ctrl.control), _Clock(sim.ctrl.hold)
        sim.ctrl.control, sim.ctrl.hold = control, hold
        cpu0 = time.process_time()
        ex = sim.execute()
        cpu_s = time.process_time() - cpu0
    finally:
        executor.mujoco = real
    return {"steps": len(plan["steps"]), "outcome": ex.outcome, "sim_s": ex.sim_s, "wall_s": ex.wall_s,
            "cpu_s": cpu_s, "build_s": build_s, "rtf": ex.rtf, "cpu_rtf": ex.sim_s / max(cpu_s, 1e-9),
            "physics_s": timed.mj_step.s, "control_s": control.s + hold.s, "ticks": timed.mj_step.calls,
            "ngeom": int(sim.model.ngeom)}


def rtf_summary(rows: list[dict]) -> dict:
    rtf = np.array([r["rtf"] for r in rows])
    wall = sum(r["wall_s"] for r in rows)
    return {
        "plans": len(rows), "steps_mean": float(np.mean([r["steps"] for r in rows])),
        "transferred": sum(r["outcome"] == "transferred" for r in rows) / len(rows),
        "rtf_median": float(np.median(rtf)), "rtf_p10": float(np.percentile(rtf, 10)),
        "rtf_p90": float(np.percentile(rtf, 90)),
        "cpu_rtf_median": float(np.median([r["cpu_rtf"] for r in rows])),
        "exec_wall_median_s": float(np.median([r["wall_s"] for r in rows])),
        "sim_s_median": float(np.median([r["sim_s"] for r in rows])),
        "build_ms": 1e3 * float(np.median([r["build_s"] for r in rows])),
        "physics_share": sum(r["physics_s"] for r in rows) / wall,
        "control_share": sum(r["control_s"] for r in rows) / wall,
        "other_share": 1.0 - sum(r["physics_s"] + r["control_s"] for r in rows) / wall,
        "us_per_tick": 1e6 * wall / max(sum(r["ticks"] for r in rows), 1),
    }


# ----- (b) episodes/s through deploy.simulate ------------------------------------------------------------------------
def throughput(checkpoint: str, env: str, piles: int, seed: int, episodes: int, workers: int) -> dict:
    from deploy.simulate import simulate

    t0, busy0, own0 = time.perf_counter(), machine_busy_seconds(), _own_cpu()
    result = simulate(checkpoint, env, piles, episodes, seed, "tfm", workers, "default", {}, progress=True)
    wall = time.perf_counter() - t0
    own = _own_cpu() - own0  # this process and its reaped pool workers
    others = max(0.0, machine_busy_seconds() - busy0 - own)
    agg, n_w = result["aggregate"], result["config"]["workers"]
    busy = sum(r["plan_s"] + r["wall_s"] for r in result["episodes"]) / n_w  # per worker, if evenly spread
    return {"workers": n_w, "episodes": episodes, "wall_s": wall, "episodes_per_s": episodes / wall,
            "busy_episodes_per_s": episodes / max(busy, 1e-9), "startup_s": max(0.0, wall - busy),
            "PTR": agg["PTR"], "ASR": agg["ASR"], "rtf": agg["rtf"], "mean_plan_s": agg["mean_plan_s"],
            "cpu_s": own, "other_load_cores": others / wall}


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


# ----- the command -------------------------------------------------------------------------------------------------
def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.physics", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="E1", choices=("E1", "E2", "E3"), help="terrain (default %(default)s)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--seed", type=int, default=2, help="evaluation seed S (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=8, help="plans executed per regime for rtf (default %(default)s)")
    ap.add_argument("--regimes", nargs="+", default=["default", "dynamic"], choices=sorted(REGIMES),
                    help="regimes whose shipped TFM policy plans the rtf episodes (default: both)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="execute each plan R times and keep its fastest (less noise on a shared machine)")
    ap.add_argument("--throughput-episodes", type=int, default=12,
                    help="episodes of the workers=1 and workers=2 simulate runs (0: skip; default %(default)s)")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.repeat < 1 or a.throughput_episodes < 0:
        ap.error("--episodes and --repeat must be at least 1, --throughput-episodes at least 0")
    t_start = time.perf_counter()

    out: dict = {"env": a.env, "piles": a.piles, "seed": a.seed, "cores": os.cpu_count(), "regimes": {}}
    rows_all: list[dict] = []
    busy0, cpu0, t0 = machine_busy_seconds(), _own_cpu(), time.perf_counter()
    for regime in a.regimes:
        plans = make_plans(checkpoint_for(regime, a.env), a.env, a.piles, regime, a.seed, a.episodes)
        rows = []
        for i, plan in enumerate(plans):
            runs = [execute_timed(plan) for _ in range(a.repeat)]
            rows.append(max(runs, key=lambda r: r["rtf"]))
            r = rows[-1]
            log(f"executed {regime} {i + 1}/{len(plans)}: {r['steps']} steps, {r['outcome']}, "
                f"rtf {r['rtf']:.1f} (sim {r['sim_s']:.2f} s in {r['wall_s']:.2f} s)")
        out["regimes"][regime] = rtf_summary(rows)
        rows_all += rows
    out.update({f"all_{k}": v for k, v in rtf_summary(rows_all).items() if k in ("physics_share", "control_share")})
    rtf = np.array([r["rtf"] for r in rows_all])
    out.update(rtf_median=float(np.median(rtf)), rtf_p10=float(np.percentile(rtf, 10)),
               rtf_p90=float(np.percentile(rtf, 90)),
               cpu_rtf_median=float(np.median([r["cpu_rtf"] for r in rows_all])),
               rtf_other_load_cores=max(0.0, machine_busy_seconds() - busy0 - (_own_cpu() - cpu0))
               / (time.perf_counter() - t0))

    if a.throughput_episodes:
        ck = checkpoint_for("default", a.env)
        tp = {}
        for w in (1, 2):
            log(f"simulate {a.throughput_episodes} episodes with workers={w}")
            tp[w] = throughput(ck, a.env, a.piles, a.seed, a.throughput_episodes, w)
        out["throughput"] = {f"w{w}": r for w, r in tp.items()}
        out.update(episodes_per_s_w1=tp[1]["episodes_per_s"], episodes_per_s_w2=tp[2]["episodes_per_s"],
                   speedup_w2=tp[2]["episodes_per_s"] / tp[1]["episodes_per_s"],
                   busy_speedup_w2=tp[2]["busy_episodes_per_s"] / tp[1]["busy_episodes_per_s"])
    else:
        out.update(episodes_per_s_w1=None, episodes_per_s_w2=None, speedup_w2=None, busy_speedup_w2=None)
    out.update(target_rtf=TARGET_RTF, meets_target=bool(out["rtf_median"] >= TARGET_RTF),
               bench_wall_s=time.perf_counter() - t_start)

    print(f"MuJoCo executor on {a.env}/{a.piles}, seed {a.seed}, one core per process ({os.cpu_count()} cores here)")
    for regime, s in out["regimes"].items():
        print(f"  {regime:8s} {s['plans']} plans, {s['steps_mean']:.1f} steps, transferred {s['transferred']:.2f}: "
              f"rtf median {s['rtf_median']:.1f} (p10 {s['rtf_p10']:.1f}, p90 {s['rtf_p90']:.1f}; CPU "
              f"{s['cpu_rtf_median']:.1f}), {s['sim_s_median']:.2f} sim s in {s['exec_wall_median_s']:.2f} s, "
              f"build {s['build_ms']:.0f} ms; time in mj_step {100 * s['physics_share']:.0f} %, controller "
              f"{100 * s['control_share']:.0f} %, judging/rest {100 * s['other_share']:.0f} %; "
              f"{s['us_per_tick']:.0f} us per control tick")
    print(f"  all: rtf median {out['rtf_median']:.1f} (p10 {out['rtf_p10']:.1f}, p90 {out['rtf_p90']:.1f}), "
          f"target {TARGET_RTF:.0f}: {'met' if out['meets_target'] else 'NOT met'} "
          f"(other load {out['rtf_other_load_cores']:.2f} cores)")
    if a.throughput_episodes:
        for w, r in out["throughput"].items():
            print(f"  simulate {w}: {r['episodes']} episodes in {r['wall_s']:.1f} s = {r['episodes_per_s']:.2f} ep/s "
                  f"(PTR {r['PTR']:.2f}, plan {r['mean_plan_s']:.2f} s/ep; start-up ~{r['startup_s']:.1f} s "
                  f"included; without it {r['busy_episodes_per_s']:.2f} ep/s; other load "
                  f"{r['other_load_cores']:.2f} cores)")
        print(f"  speedup w2/w1 {out['speedup_w2']:.2f} (without start-up {out['busy_speedup_w2']:.2f})")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
