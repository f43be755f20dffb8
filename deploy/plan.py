"""Plan on your own pile field (`python -m deploy.plan`).

    python -m deploy.plan --field docs/fields/lab_course.csv --start 0.25,0.45 --target 1.05,0.45 \\
        [--checkpoint DIR] [--regime default] [--budget-s 10] [--out plan.json] [--png plan.png] [--simulate] \\
        [--endpoint tcp/HOST:7447 --run RUN]

--field: a `hexapod-field` JSON file or a CSV of pile tops `x,y,z` in metres (common.field documents both and
what is refused). --start X,Y is where the CoM starts; --target X,Y[,R] the centre of the target area and its
radius (default 0.1 m). Without --checkpoint the shipped policy that fits the field is chosen by its pile
heights (flat / uneven / stairs: deploy.planning.choose_policy; the summary says which and why).

Planning (deploy.planning): the deterministic rollout first, then, if it does not reach the target, search
(rollouts sampled from the policy) within --budget-s seconds; the TFM checks every transition. The output
(--out) is the plan of schema 2 (common.plan: in-step motion, forces, joint angles, swing paths; the motion
check's report) plus "status" (ok, partial, no_solution, timeout), "status_reason" and "planning". Invalid
input (invalid_field, invalid_start, invalid_target) writes no plan. --png draws the plan over the field;
--simulate executes it in MuJoCo (physics/, as deploy.simulate) and adds the outcome to the summary.

With --endpoint the plan comes from the planner service (deploy.planner) on that router instead of this
process; the plan it returns is checked here again (common.plan.check_plan) before it is written.

The last stdout line is one JSON summary: status, reason, steps (accepted transitions), mdp_steps,
planning_s (search and plan building; wall_s adds loading the policy), final_dist_mm, start_target_mm, the policy and why, and with --simulate "simulation". Exit code
0 for ok / partial / no_solution / timeout, 2 for invalid input, 1 if planning failed (a bug, or no planner
answered).
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from common.config import REGIMES  # noqa: E402
from common.field import FieldError, read_field  # noqa: E402

DEFAULT_BUDGET_S = 10.0


def _xy(text: str, n: tuple[int, ...]) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"expected {' or '.join(str(k) for k in n)} comma-separated numbers, got {text!r}") from None
    if len(v) not in n or not all(math.isfinite(x) for x in v):
        raise ValueError(f"expected {' or '.join(str(k) for k in n)} finite comma-separated numbers, got {text!r}")
    return v


def plot_plan(plan: dict, out: str) -> None:
    """Top view: piles by height, start, target area, CoM path, body outline and stance feet per step, swing
    paths (red where the lift rule found no clear path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from actors.render import LEG_COLOURS, field_axes
    from common.robot import euler_to_matrix

    piles = np.asarray(plan["field"]["pile_positions"], dtype=float)
    x0, x1, y0, y1 = plan["field"]["bounds"]
    fig, ax = plt.subplots(figsize=(8, max(3.0, 8 * (y1 - y0) / (x1 - x0)) + 0.6))
    sc = ax.scatter(piles[:, 0], piles[:, 1], c=piles[:, 2] * 1e3, s=9, cmap="YlOrBr", zorder=1)
    fig.colorbar(sc, ax=ax, fraction=0.035, label="pile height (mm)")
    ax.add_patch(Circle(plan["target"]["xy"], plan["target"]["radius"], fill=False, color="red", lw=2, zorder=3,
                        label="target area"))
    poses = [plan["start"]] + plan["steps"]
    com = np.array([p["com"] for p in poses])
    ax.plot(*com[0, :2], "s", color="green", ms=9, zorder=7, label="start")
    ax.plot(com[:, 0], com[:, 1], "-o", color="red", ms=3, lw=1, zorder=5, label="CoM")
    hips = np.asarray(plan["robot"]["hip_position_body"], dtype=float)
    for p in poses:
        outline = np.asarray(p["com"]) + hips @ euler_to_matrix(np.asarray(p["euler"])).T
        ax.add_patch(Polygon(outline[:, :2], closed=True, fill=False, ec="tab:blue", lw=0.5, zorder=4))
    blocked = False
    for s in plan["steps"]:
        feet = np.asarray(s["feet"])
        for leg in s["stance_legs"]:
            ax.plot(*feet[leg - 1, :2], "o", ms=4, color=LEG_COLOURS[leg - 1], zorder=6)
        ok = s["motion"]["swing_ok"]
        blocked |= not ok
        for path in np.asarray(s["motion"]["swing_feet"], dtype=float).transpose(1, 0, 2):
            ax.plot(path[:, 0], path[:, 1], "-", lw=0.6, color="grey" if ok else "red", alpha=0.7, zorder=2)
    for leg in range(6):
        ax.plot([], [], "o", color=LEG_COLOURS[leg], label=f"leg {leg + 1} foothold")
    ax.plot([], [], "-", color="grey", label="swing paths")
    if blocked:
        ax.plot([], [], "-", color="red", label="swing without a clear path")
    field_axes(ax, (x0, x1, y0, y1))
    ax.set_title(f"{plan['status']}: {len(plan['steps'])} steps ({plan['status_reason']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _remote(a, terrain, start, target) -> tuple[str, str, dict, dict | None]:
    """(status, reason, summary, plan) from the planner service at a.endpoint."""
    from common import protocol as P
    from common.bus import open_session
    from common.plan import check_plan, load_plan
    from deploy.planner_client import PlannerClient

    request = P.PlanRequest(f"plan-{os.getpid()}-{time.time_ns()}", terrain.piles, list(terrain.bounds), start,
                            target, a.budget_s, not a.no_search, a.seed)
    with open_session(a.endpoint) as bus, PlannerClient(bus, a.run) as client:
        if not client.wait_for_planners(1, timeout=a.wait_s):
            raise RuntimeError(f"no planner alive on {a.endpoint} (run {a.run!r}) after {a.wait_s:g} s")
        reply = client.plan(request)
    plan = json.loads(reply.plan) if reply.plan is not None else None
    if plan is not None:
        report = check_plan(load_plan(plan))  # the service is another process: check what it sent
        if not report["ok"]:
            raise RuntimeError("the planner's plan fails its check here: " + "; ".join(report["failures"][:3]))
        plan["motion_check"] = report
    return reply.status, reply.reason, {**reply.summary, "planner": reply.planner_id}, plan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.plan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--field", required=True, help="hexapod-field JSON or CSV (x,y,z per line, metres)")
    ap.add_argument("--start", required=True, metavar="X,Y", help="start of the CoM (m)")
    ap.add_argument("--target", required=True, metavar="X,Y[,R]", help="target area centre and radius (m; R 0.1)")
    ap.add_argument("--checkpoint", default=None, help="policy to plan with (default: the shipped one that fits)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES), help="the robot's regime")
    ap.add_argument("--budget-s", type=float, default=DEFAULT_BUDGET_S,
                    help="planning time budget in seconds (default %(default)s)")
    ap.add_argument("--no-search", action="store_true", help="the deterministic rollout only")
    ap.add_argument("--seed", type=int, default=0, help="seed of the search's samples")
    ap.add_argument("--max-steps", type=int, default=300, help="MDP steps per rollout (the paper's 300)")
    ap.add_argument("--out", default="plan.json", help="plan JSON (default %(default)s)")
    ap.add_argument("--png", default=None, help="draw the plan over the field to this PNG")
    ap.add_argument("--simulate", action="store_true", help="execute the plan in MuJoCo and report the outcome")
    ap.add_argument("--endpoint", default=None, help="ask the planner service on this Zenoh router instead")
    ap.add_argument("--run", default="default", help="run name of the planner service (with --endpoint)")
    ap.add_argument("--wait-s", type=float, default=10.0, help="how long to wait for a planner (with --endpoint)")
    a = ap.parse_args(argv)
    t0 = time.monotonic()

    def finish(code: int, summary: dict) -> int:
        summary.setdefault("planning_s", round(time.monotonic() - t0, 4))
        summary["wall_s"] = round(time.monotonic() - t0, 3)  # with loading the policy (or asking the service)
        print(json.dumps(summary))
        return code

    def invalid(status: str, why: str) -> int:
        print(f"deploy.plan: {status}: {why}", file=sys.stderr)
        return finish(2, {"status": status, "reason": why, "steps": 0, "final_dist_mm": None})

    if not (0 < a.budget_s <= 600):
        ap.error("--budget-s must be in (0, 600]")
    try:
        terrain = read_field(a.field)
    except FieldError as exc:
        return invalid("invalid_field", str(exc))
    try:
        start = _xy(a.start, (2,))
    except ValueError as exc:
        return invalid("invalid_start", f"--start: {exc}")
    try:
        target = _xy(a.target, (2, 3))
    except ValueError as exc:
        return invalid("invalid_target", f"--target: {exc}")
    source = {"field": os.path.abspath(a.field), "start": start, "target": target}
    try:
        if a.endpoint:
            status, reason, summary, plan = _remote(a, terrain, start, target)
        else:
            import torch

            from deploy.planning import Planner, summary_line

            torch.set_num_threads(1)
            result = Planner(a.regime, a.checkpoint, a.max_steps).plan(
                terrain, start, target[:2], target[2] if len(target) == 3 else None, a.budget_s,
                not a.no_search, a.seed, source)
            status, reason, plan = result.status, result.reason, result.plan
            summary = summary_line(result, result.summary.get("search_s", 0.0) + result.summary.get("build_s", 0.0))
    except (ValueError, FileNotFoundError) as exc:  # a bad --checkpoint
        print(f"deploy.plan: error: {exc}", file=sys.stderr)
        return finish(2, {"status": "error", "reason": str(exc), "steps": 0, "final_dist_mm": None})
    except Exception as exc:  # noqa: BLE001 - planning failed: say so, exit 1
        print(f"deploy.plan: planning failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return finish(1, {"status": "error", "reason": f"{type(exc).__name__}: {exc}", "steps": 0,
                          "final_dist_mm": None})
    if plan is None:
        return invalid(status, reason)
    summary["out"] = a.out
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(plan, f, indent=1, allow_nan=False)
    if a.png:
        plot_plan(plan, a.png)
        summary["png"] = a.png
    if a.simulate:
        from deploy.simulate import execute

        sim_t0 = time.monotonic()
        _, ex = execute(plan, {})
        summary["simulation"] = {**{k: v for k, v in ex.as_dict().items() if k != "events"},
                                 "wall_s": round(time.monotonic() - sim_t0, 2)}
    print(f"deploy.plan: {status}: {reason}; wrote {a.out}", file=sys.stderr)
    return finish(0, summary)


if __name__ == "__main__":
    sys.exit(main())
