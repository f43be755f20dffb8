"""Export one deterministic episode as the plan a real robot would follow (`python -m deploy.export`).

    python -m deploy.export --checkpoint runs/E3_tfm_600_s0/checkpoint.pt --env E3 --piles 600 --seed 0 \\
        --out plan.json [--episode 0] [--png coxa.png] [--feasibility tfm] [--max-steps 300]

The episode is episode --episode (default 0) of evaluation seed --seed in deploy.evaluate (same reset seed,
deterministic actions, same checker). The plan (schema "hexapod-plan", version 1; SI units: m, rad, s) holds the
robot geometry, the start pose, the target area, success, and one entry per *accepted* transition (rejected
proposals leave the robot where it is and are not part of the plan): the stance tripod that carries the body,
the swing legs that move, and at the end of the transition the CoM (world), the attitude (roll, pitch, yaw;
body→world R = Rz(yaw) Ry(pitch) Rx(roll)), all six footholds (world) and the joint angles of every leg
(coxa, femur, tibia) from IK (common.robot.Hexapod.joint_angles); swing legs are at their new footholds. Joint
angles a leg cannot reach are null (this can only happen in the start pose, for the legs that are not in stance).

--png draws the paper's Fig. 6: the six coxa angles (deg) along the plan with the ±45° limits. The last stdout
line is a JSON summary, including the plan's largest forward-kinematics error (`check_plan`).
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import json
import math
import os
import sys
from typing import Sequence

import numpy as np

from actors.episode import StepRecord
from actors.mdp import PileMDP, State
from common.robot import TRIPODS, Hexapod, euler_to_matrix

SCHEMA = "hexapod-plan"
SCHEMA_VERSION = 1


def _nan_to_none(a: np.ndarray) -> list:
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(a, dtype=float)]


def _legs(legs) -> list[int]:
    return [int(i) + 1 for i in legs]  # 1-based, as in the paper


def _pose(robot: Hexapod, state: State) -> dict:
    return {
        "com": state.com.tolist(),
        "euler": state.euler.tolist(),
        "feet": state.feet.tolist(),
        "joint_angles": _nan_to_none(robot.joint_angles(state.feet, state.com, state.euler)),
    }


def robot_summary(robot: Hexapod) -> dict:
    c = robot.cfg
    return {
        "legs": "1..6: 1 front-right, 2 middle-right, 3 rear-right, 4 rear-left, 5 middle-left, 6 front-left",
        "tripods": [_legs(t) for t in TRIPODS],
        "frames": "world: z up; body: origin at the CoM, x forward, y left, z up; leg i: origin at hip i, x along "
                  "the mounting yaw",
        "joints": "coxa yaw from the mounting direction; femur pitch from the horizontal, up positive; tibia "
                  "relative to the femur, folding down negative",
        "hip_position_body": robot.hip_position.tolist(),
        "hip_yaw": robot.hip_yaw.tolist(),
        "link_lengths": {"coxa": c.coxa, "femur": c.femur, "tibia": c.tibia},
        "coxa_range": list(c.coxa_range),
        "knee_configs": [list(k) for k in c.knee_configs],
        "mass": c.mass,
        "step_duration": c.step_duration,
    }


def build_plan(mdp: PileMDP, records: Sequence[StepRecord], source: dict | None = None) -> dict:
    """The plan of a recorded episode (module docstring)."""
    robot, first = mdp.robot, records[0].state
    ep = first.episode
    steps = []
    for r in records:
        if not r.step.accepted:
            continue
        s = r.step.state
        steps.append({
            "index": len(steps) + 1,
            "mdp_step": s.step,
            "stance_tripod": int(r.state.tripod),
            "stance_legs": _legs(r.state.stance_legs),
            "swing_legs": _legs(r.state.swing_legs),
            "swing_piles": [int(k) for k in r.proposal.swing_piles],
            "duration": float(r.proposal.request.duration),
            **_pose(robot, s),
        })  # fmt: skip
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "units": {"length": "m", "angle": "rad", "time": "s"},
        "source": source or {},
        "robot": robot_summary(robot),
        "field": {"kind": ep.terrain.kind, "piles": int(ep.terrain.n), "bounds": list(map(float, ep.terrain.bounds))},
        "start": {"stance_legs": _legs(first.stance_legs), **_pose(robot, first)},
        "target": {"xy": ep.target.tolist(), "radius": mdp.cfg.target_radius},
        "start_target_distance": ep.start_target_dist,
        "success": bool(records[-1].step.success),
        "mdp_steps": len(records),
        "steps": steps,
    }


def check_plan(plan: dict, robot: Hexapod | None = None) -> float:
    """Largest distance (m) between a foothold of the plan and the foot its joint angles put there by FK.
    Null angles are skipped in the start pose and count as infinite error in a step."""
    robot = robot or Hexapod()
    worst = 0.0
    for pose, strict in [(plan["start"], False)] + [(s, True) for s in plan["steps"]]:
        r_wb = euler_to_matrix(pose["euler"])
        for leg, (q, foot) in enumerate(zip(pose["joint_angles"], pose["feet"])):
            if any(v is None for v in q):
                worst = math.inf if strict else worst
                continue
            world = np.asarray(pose["com"]) + r_wb @ robot.fk(leg, q)
            worst = max(worst, float(np.linalg.norm(world - np.asarray(foot))))
    return worst


def export_plan(checkpoint: str, env: str = "E3", piles: int = 600, seed: int = 0, feasibility: str = "tfm",
                episode: int = 0, max_steps: int = 300) -> dict:
    """Run episode `episode` of evaluation seed `seed` (deploy.evaluate) and return its plan."""
    import torch

    from actors.episode import record_episode
    from deploy.evaluate import build_context, episode_seed, validate

    torch.set_num_threads(1)
    checkpoint, _ = validate(checkpoint, env, piles, 1, feasibility, 1, max_steps)
    ctx = build_context(checkpoint, env, piles, feasibility, max_steps)
    reset_seed = episode_seed(seed, episode)
    mdp = ctx["mdp"]
    records = record_episode(mdp, mdp.reset(reset_seed), ctx["act"], ctx["checker"], max_steps)
    source = {"checkpoint": os.path.abspath(checkpoint), "env": env, "piles": piles, "seed": seed,
              "episode": episode, "reset_seed": reset_seed, "feasibility": feasibility, "max_steps": max_steps,
              "deterministic": True}
    return build_plan(mdp, records, source)


def plot_coxa(plan: dict, out: str) -> None:
    """Fig. 6: coxa angle of every leg (deg) at the start and after each accepted transition, ±45° limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from actors.render import LEG_COLOURS

    poses = [plan["start"]] + plan["steps"]
    q = np.array([[np.nan if a[0] is None else a[0] for a in p["joint_angles"]] for p in poses], dtype=float)
    lo, hi = (np.degrees(v) for v in plan["robot"]["coxa_range"])
    fig, ax = plt.subplots(figsize=(8, 4))
    for leg in range(6):
        ax.plot(np.arange(len(poses)), np.degrees(q[:, leg]), "-o", ms=2.5, lw=1, color=LEG_COLOURS[leg],
                label=f"leg {leg + 1}")
    for v in (lo, hi):
        ax.axhline(v, color="black", ls="--", lw=1, label="coxa limits" if v == hi else None)
    ax.set_ylim(lo - 10, hi + 22)
    ax.set_xlabel("plan step (accepted transitions)")
    ax.set_ylabel("coxa angle (deg)")
    src = plan["source"]
    ax.set_title(f"Coxa angles, {src.get('env', '')} ({'reached' if plan['success'] else 'not reached'})")
    ax.legend(loc="upper center", fontsize=7, ncol=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from common.terrain import KINDS

    ap = argparse.ArgumentParser(prog="python -m deploy.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a learner.ppo checkpoint (checkpoint.pt)")
    ap.add_argument("--env", default="E3", choices=KINDS, help="terrain (default %(default)s)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed S, as in deploy.evaluate")
    ap.add_argument("--episode", type=int, default=0, help="episode index i under that seed")
    ap.add_argument("--feasibility", default="tfm", choices=("tfm", "kinematic"),
                    help="how the plan's transitions are decided (default %(default)s)")
    ap.add_argument("--max-steps", type=int, default=300, help="episode cap (the paper's 300)")
    ap.add_argument("--out", default="plan.json", help="plan JSON: footholds, CoM, attitude, joint angles")
    ap.add_argument("--png", default=None, help="also draw the coxa angles (Fig. 6) to this PNG")
    a = ap.parse_args(argv)
    if a.episode < 0:
        ap.error("--episode must be at least 0")
    try:
        plan = export_plan(a.checkpoint, a.env, a.piles, a.seed, a.feasibility, a.episode, a.max_steps)
    except (ValueError, FileNotFoundError) as exc:
        print(f"deploy.export: error: {exc}", file=sys.stderr)
        return 2
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(plan, f, indent=1, allow_nan=False)
    if a.png:
        plot_coxa(plan, a.png)
    coxa = [abs(q[0]) for s in plan["steps"] for q in s["joint_angles"] if q[0] is not None]
    err = check_plan(plan)
    print(json.dumps({"out": a.out, "png": a.png, "success": plan["success"], "mdp_steps": plan["mdp_steps"],
                      "accepted_steps": len(plan["steps"]),
                      "max_fk_error_m": err if math.isfinite(err) else None,  # None: a step has unreachable legs
                      "max_abs_coxa_deg": math.degrees(max(coxa)) if coxa else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
