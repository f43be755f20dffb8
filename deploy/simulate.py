"""Execute plans in MuJoCo and measure physical transfer (`python -m deploy.simulate`).

    python -m deploy.simulate --plan plan.json [--png film.png] [--video run.gif] [--out result.json]
    python -m deploy.simulate --checkpoint CK --env E1 --piles 600 --episodes N --seed S [--regime dynamic] \\
        [--feasibility tfm|kinematic] [--workers K] [--out F.json] [--png film.png]

With --plan, one plan file (schema 2 of common.plan, as deploy.export writes it) is checked again
(common.plan.check_plan; a plan that fails is refused, exit 2) and executed. With --checkpoint,
each episode is planned exactly as deploy.evaluate does (episode i of seed S is reset seed
10_000_000 + 1000 S + i, the deterministic policy, the in-process checker of --feasibility, the checkpoint's MDP
switches), turned into a schema-2 plan (deploy.export.plan_episode: the TFM's witness per step, or for
kinematic-only policies the straight-line sine motion with least-norm forces) and executed.

Execution (physics/): the robot built from the plan's RobotConfig with small leg masses, the field's piles as
cylinders, friction = the regime's μ, and a tracking controller that reads only what the robot could know
(physics.controller). An episode *transfers* if every step executes within the tolerances and the executed CoM
ends in the target area. Outcomes (physics.executor): transferred, slip, lift_off, missed_pile, fall, drift,
missed_target (a clean execution that ended outside the target area, as a plan that did not reach it does).

The last stdout line is one JSON object: PTR (share of episodes that transfer), ASR (the planner's own success
on the same episodes), PTR_planned (PTR among the episodes the planner solved), outcomes (shares), slip_max_mm,
com_rms_mm (mean over episodes), rtf (simulated seconds per wall second of execution, per process), and more.
--out gets {"config", "episodes", "aggregate"}. --png draws a filmstrip of the first executed episode (or the
plan), --video an animated GIF; both need OpenGL (physics.render: EGL or OSMesa), and without it the command says
so and the physics result stands. --set physics.FIELD=V / controller.FIELD=V / tolerance.FIELD=V change the
simulated robot, the controller or the judged tolerances (physics.model.PhysicsConfig,
physics.controller.ControllerConfig, physics.executor.Tolerances). Bad input exits with code 2.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import time

import numpy as np

from common.config import REGIMES, env_switches, typed_like
from deploy.progress import fmt_eta

FEASIBILITY = ("tfm", "kinematic")


# ----- options ---------------------------------------------------------------------------------------------------
def parse_settings(items) -> dict[str, dict]:
    """{"physics": {...}, "controller": {...}, "tolerance": {...}, "env": {...}} from SECTION.FIELD=VALUE strings,
    typed like the field's default ("env": MDP switches, common.config.env_switches); ValueError names a bad
    item."""
    from physics.controller import ControllerConfig
    from physics.executor import Tolerances
    from physics.model import PhysicsConfig

    classes = {"physics": PhysicsConfig, "controller": ControllerConfig, "tolerance": Tolerances}
    out: dict[str, dict] = {k: {} for k in classes}
    env = [item for item in items or () if item.startswith("env.")]
    out["env"] = env_switches(env)  # MDP switches of the planning (with --checkpoint), as deploy.evaluate's
    for item in items or ():
        if item in env:
            continue
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        if section not in classes or not value:
            raise ValueError(f"--set {item!r}: expected physics.FIELD=V, controller.FIELD=V, tolerance.FIELD=V or "
                             "env.FIELD=V")
        fields = {f.name for f in dataclasses.fields(classes[section])}
        if name not in fields:
            raise ValueError(f"--set {item!r}: {classes[section].__name__} has no field {name!r}")
        default = getattr(classes[section](), name)
        try:
            typed = typed_like(default, value)
            if isinstance(default, tuple) and len(typed) != len(default):
                raise ValueError
        except ValueError:
            raise ValueError(f"--set {item!r}: {value!r} is not a {type(default).__name__}") from None
        out[section][name] = typed
    return out


def sim_options(settings: dict) -> dict:
    """Keyword arguments of physics.executor.execute_plan from parsed --set settings."""
    from physics.controller import ControllerConfig
    from physics.executor import Tolerances
    from physics.model import PhysicsConfig

    return {"phys": PhysicsConfig(**settings.get("physics", {})), "ctrl": ControllerConfig(**settings.get("controller", {})),
            "tol": Tolerances(**settings.get("tolerance", {}))}


# ----- one episode -----------------------------------------------------------------------------------------------
def plan_piles(plan: dict) -> np.ndarray:
    """The plan's pile field (n, 3); ValueError if the plan does not carry it."""
    piles = (plan.get("field") or {}).get("pile_positions")
    if piles is None:
        raise ValueError("the plan has no field.pile_positions (a plan before schema 2's field positions; export it "
                         "again with deploy.export)")
    return np.asarray(piles, dtype=float).reshape(-1, 3)


def execute(plan: dict, settings: dict, trace: bool = False):
    """(Simulation, Execution) of one plan."""
    from common.plan import robot_from_plan
    from physics.executor import Simulation

    opts = sim_options(settings)
    sim = Simulation(plan, plan_piles(plan), phys=opts["phys"], ctrl=opts["ctrl"], robot=robot_from_plan(plan))
    return sim, sim.execute(opts["tol"], trace=trace)


def episode_row(plan: dict, execution, plan_s: float) -> dict:
    """One episode's row: the planner's result and the execution's."""
    motion = [s["motion"] for s in plan["steps"]]
    verdicts = [m["tfm_feasible"] for m in motion if m.get("tfm_feasible") is not None]
    return {
        "planned": bool(plan["success"]), "plan_steps": len(plan["steps"]), "mdp_steps": plan["mdp_steps"],
        "stages": {k: sum(m["stage"] == k for m in motion) for k in sorted({m["stage"] for m in motion})},
        "swing_failed_steps": [s["index"] for s in plan["steps"] if not s["motion"]["swing_ok"]],
        "tfm_feasible": (sum(verdicts) / len(verdicts)) if verdicts else None,
        "plan_s": plan_s, **execution.as_dict(),
    }


_WORKER: dict = {}


def _init_worker(checkpoint, env, piles, feasibility, max_steps, regime, settings) -> None:
    import torch

    from deploy.evaluate import build_context

    torch.set_num_threads(1)
    try:
        _WORKER.update(ctx=build_context(checkpoint, env, piles, feasibility, max_steps, regime=regime,
                                         switches=settings.get("env")), settings=settings)
    except Exception as exc:  # noqa: BLE001 - reported by the first task
        _WORKER["error"] = f"{type(exc).__name__}: {exc}"


def run_episode(task: tuple[int, int]) -> dict:
    """Plan episode i of seed S in this worker's context, execute it; the row."""
    from deploy.export import plan_episode

    if "error" in _WORKER:
        raise RuntimeError(f"simulation worker failed to start: {_WORKER['error']}")
    seed, i = task
    t0 = time.perf_counter()
    plan = plan_episode(_WORKER["ctx"], seed, i)
    plan_s = time.perf_counter() - t0
    if not plan["motion_check"]["ok"]:
        raise RuntimeError(f"episode {i} of seed {seed}: the plan fails its check: {plan['motion_check']['failures']}")
    _, ex = execute(plan, _WORKER["settings"])
    return {"episode": i, "reset_seed": plan["source"]["reset_seed"], **episode_row(plan, ex, plan_s)}


# ----- many episodes ---------------------------------------------------------------------------------------------
def aggregate(rows: list[dict]) -> dict:
    """PTR, ASR and the execution statistics over episode rows."""
    from physics.executor import OUTCOMES

    n = len(rows)
    planned = [r for r in rows if r["planned"]]
    sim_s, wall_s = sum(r["sim_s"] for r in rows), sum(r["wall_s"] for r in rows)
    atr = [r["tfm_feasible"] for r in rows if r["tfm_feasible"] is not None]
    return {
        "episodes": n,
        "PTR": sum(r["transferred"] for r in rows) / n,
        "ASR": len(planned) / n,
        "PTR_planned": (sum(r["transferred"] for r in planned) / len(planned)) if planned else None,
        "outcomes": {k: sum(r["outcome"] == k for r in rows) / n for k in OUTCOMES},
        "slip_max_mm": max(r["slip_max_mm"] for r in rows),
        "slip_median_mm": float(np.median([r["slip_max_mm"] for r in rows])),
        "lift_max_mm": max(r["lift_max_mm"] for r in rows),
        "landing_max_mm": max(r["landing_max_mm"] for r in rows),
        "com_rms_mm": float(np.mean([r["com_rms_mm"] for r in rows])),
        "attitude_max_deg": max(r["attitude_max_deg"] for r in rows),
        "torque_max": max(r["torque_max"] for r in rows),
        "ATR": float(np.mean(atr)) if atr else None,
        "swing_failed_share": sum(len(r["swing_failed_steps"]) for r in rows) / max(sum(r["plan_steps"] for r in rows), 1),
        "failed_after_blocked_swing": sum(not r["transferred"] and any(
            i <= (r["events"][0]["step"] if r["events"] else r["plan_steps"]) for i in r["swing_failed_steps"])
            for r in rows) / n,
        "rtf": sim_s / max(wall_s, 1e-9),
        "sim_s": sim_s,
        "mean_plan_s": float(np.mean([r["plan_s"] for r in rows])),
    }


def simulate(checkpoint: str, env: str, piles: int, episodes: int, seed: int, feasibility: str = "tfm",
             workers: int | None = None, regime: str = "default", settings: dict | None = None,
             max_steps: int = 300, progress: bool = True) -> dict:
    """Plan and execute `episodes` episodes of evaluation seed `seed`; {"config", "episodes", "aggregate"}."""
    from deploy.evaluate import validate

    settings = settings or {}
    workers = min(workers or os.cpu_count() or 1, max(episodes, 1))
    checkpoint, counters = validate(checkpoint, env, piles, episodes, feasibility, workers, max_steps)
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; expected one of {', '.join(sorted(REGIMES))}")
    args = (checkpoint, env, piles, feasibility, max_steps, regime, settings)
    tasks = [(seed, i) for i in range(episodes)]
    rows: list[dict] = []
    t0 = time.perf_counter()

    def report(row: dict) -> None:
        rows.append(row)
        if progress:
            done, el = len(rows), time.perf_counter() - t0
            rate = done / max(el, 1e-9)
            ptr = sum(r["transferred"] for r in rows) / done
            asr = sum(r["planned"] for r in rows) / done
            print(f"[simulate] {env}/{piles} {feasibility} {regime} {done}/{episodes} | PTR {ptr:.2f} ASR {asr:.2f} "
                  f"| {rate:.2f} ep/s | ETA {fmt_eta((episodes - done) / rate)}", file=sys.stderr, flush=True)

    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=args) as p:
            for row in p.imap_unordered(run_episode, tasks, chunksize=1):
                report(row)
    else:
        _init_worker(*args)
        try:
            for task in tasks:
                report(run_episode(task))
        finally:
            _WORKER.clear()
    rows.sort(key=lambda r: r["episode"])
    config = {"checkpoint": os.path.abspath(checkpoint), "checkpoint_counters": counters, "env": env, "piles": piles,
              "episodes": episodes, "seed": seed, "feasibility": feasibility, "regime": regime, "workers": workers,
              "max_steps": max_steps, "settings": settings, "wall_s": time.perf_counter() - t0}
    return {"config": config, "episodes": rows, "aggregate": aggregate(rows)}


# ----- the command -----------------------------------------------------------------------------------------------
def _pictures(sim, execution, png: str | None, video: str | None) -> str | None:
    """Draw what was asked; the reason if rendering is not possible here (None when it worked)."""
    from physics import render

    try:
        if png:
            render.filmstrip(sim, execution, png)
        if video:
            render.gif(sim, execution, video)
    except render.RenderUnavailable as exc:
        return str(exc)
    return None


def main(argv: list[str] | None = None) -> int:
    from common.terrain import KINDS

    ap = argparse.ArgumentParser(prog="python -m deploy.simulate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--plan", help="execute this plan file (schema 2, deploy.export)")
    src.add_argument("--checkpoint", help="plan each episode with this policy, as deploy.evaluate does, then execute")
    ap.add_argument("--env", choices=KINDS, help="terrain (with --checkpoint)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=10, help="episodes (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed S, as in deploy.evaluate")
    ap.add_argument("--feasibility", default="tfm", choices=FEASIBILITY,
                    help="how the plans' transitions are decided (default %(default)s)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES), help="the robot's regime")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores; 1: in process)")
    ap.add_argument("--max-steps", type=int, default=300, help="episode cap (the paper's 300)")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=V",
                    help="physics.FIELD, controller.FIELD or tolerance.FIELD overrides (e.g. physics.kp=150), and "
                         "with --checkpoint env.FIELD MDP switches (e.g. env.terrain.height_range=0.045)")
    ap.add_argument("--out", default=None, help="JSON with the config, every episode and the aggregate")
    ap.add_argument("--png", default=None, help="filmstrip of the (first) executed episode")
    ap.add_argument("--video", default=None, help="animated GIF of the (first) executed episode")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    a = ap.parse_args(argv)
    if a.png or a.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
    if a.video and not a.video.lower().endswith(".gif"):
        ap.error("--video writes an animated GIF: give a .gif path")
    try:
        settings = parse_settings(a.set)
        if a.plan:
            result = _simulate_plan(a.plan, settings, a.png, a.video)
        else:
            if a.env is None:
                raise ValueError("--checkpoint needs --env")
            result = simulate(a.checkpoint, a.env, a.piles, a.episodes, a.seed, a.feasibility, a.workers, a.regime,
                              settings, a.max_steps, progress=not a.quiet)
            if a.png or a.video:
                result["render_error"] = _first_pictures(result, settings, a.png, a.video)
    except (ValueError, FileNotFoundError) as exc:
        print(f"deploy.simulate: error: {exc}", file=sys.stderr)
        return 2
    if result.get("render_error"):
        print(f"deploy.simulate: no pictures: {result['render_error']}", file=sys.stderr)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result["aggregate"]))
    return 0


def _simulate_plan(path: str, settings: dict, png: str | None, video: str | None) -> dict:
    from common.plan import check_plan, load_plan

    plan = load_plan(path)
    if plan["schema_version"] < 2:
        raise ValueError(f"{path}: schema version {plan['schema_version']} has no in-step motion; export it again")
    report = check_plan(plan)  # the file's own motion_check is not evidence: re-derive it
    if not report["ok"]:
        raise ValueError(f"{path}: the plan fails its check (common.plan.check_plan): "
                         + "; ".join(report["failures"][:3]))
    sim, ex = execute(plan, settings, trace=bool(png or video))
    row = {"episode": 0, **episode_row(plan, ex, 0.0)}
    result = {"config": {"plan": os.path.abspath(path), "settings": settings}, "episodes": [row],
              "aggregate": aggregate([row])}
    if png or video:
        result["render_error"] = _pictures(sim, ex, png, video)
    return result


def _first_pictures(result: dict, settings: dict, png: str | None, video: str | None) -> str | None:
    """Re-plan and re-execute the first episode with a trace (deterministic: the same run) and draw it."""
    from deploy.evaluate import build_context
    from deploy.export import plan_episode

    c = result["config"]
    ctx = build_context(c["checkpoint"], c["env"], c["piles"], c["feasibility"], c["max_steps"], regime=c["regime"],
                        switches=settings.get("env"))
    sim, ex = execute(plan_episode(ctx, c["seed"], 0), settings, trace=True)
    return _pictures(sim, ex, png, video)


if __name__ == "__main__":
    sys.exit(main())
