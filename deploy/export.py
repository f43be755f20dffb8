"""Export one deterministic episode as the plan a real robot would follow (`python -m deploy.export`).

    python -m deploy.export --checkpoint runs/E3_tfm_600_s0/checkpoint.pt --env E3 --piles 600 --seed 0 \\
        --out plan.json [--episode 0] [--png coxa.png] [--feasibility tfm] [--max-steps 300] [--regime dynamic]

The episode is episode --episode (default 0) of evaluation seed --seed in deploy.evaluate (same reset seed,
deterministic actions, same checker). The plan is schema "hexapod-plan" version 2 (common.plan documents every
field; SI units: m, rad, s, kg, N). It holds the robot (geometry, mass, friction μ, inertia, the whole
RobotConfig), the start pose, the target area, success, and one entry per *accepted* transition (rejected
proposals leave the robot where it is and are not part of the plan).

Version 1's fields are unchanged: per step the stance tripod that carries the body, the swing legs that move, and
at the end of the transition the CoM (world), the attitude (roll, pitch, yaw; body→world R = Rz(yaw) Ry(pitch)
Rx(roll)), all six footholds (world) and the joint angles of every leg (coxa, femur, tibia) from IK
(common.robot.Hexapod.joint_angles); swing legs are at their new footholds. Joint angles a leg cannot reach are
null (this can only happen in the start pose, for the legs that are not in stance).

Version 2 adds per step a "motion": the motion during the transition at the TFM's N + 1 nodes (CoM, velocity,
attitude, Euler rates, body angular velocity, the stance forces on each interval, joint angles) and the swing
feet at 4 N + 1 samples by common.plan's lift rule. With --feasibility tfm it is the witness the TFM accepted the
transition with (the transition decided again in process: a certificate's closed-form point or the NLP's
solution; "checked": true). With --feasibility kinematic no dynamics were asked: the motion is the certificate's
untested sine candidate ("checked": false, least-norm forces that may pull or slip) and "tfm_feasible" says
whether the full TFM accepts the transition. A top-level "motion_check" is common.plan.check_plan's report: an
independent numpy re-derivation of the dynamics, forces, stance boxes and FK. A plan that fails it is not
written (exit 1, the failures on stderr).

--png draws the paper's Fig. 6: the six coxa angles (deg) along the plan with the ±45° limits. The last stdout
line is a JSON summary, including the plan's largest forward-kinematics error and the motion check's summary.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import dataclasses
import json
import math
import os
import sys
from typing import Sequence

import numpy as np

from actors.episode import StepRecord
from actors.mdp import PileMDP, State
from common.config import REGIMES, env_switches
from common.plan import SCHEMA, SCHEMA_VERSION, build_motion, check_plan, load_plan
from common.robot import TRIPODS, Hexapod, pyramid_friction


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
        "friction": c.friction,
        "friction_margin": c.friction_margin,
        "friction_pyramid": pyramid_friction(c),
        "inertia": list(c.inertia),
        "gravity": c.gravity,
        "config": dataclasses.asdict(c),
    }


def _tfm_for(mdp: PileMDP, tfm=None):
    """`tfm` if given (its robot must be the MDP's), else a new TFM(mdp.cfg.robot, mdp.cfg.tfm)."""
    from feasibility_workers.tfm import TFM, field_bounds

    if tfm is None:
        return TFM(mdp.cfg.robot, mdp.cfg.tfm, field_bounds=field_bounds(mdp.cfg.terrain))
    if tfm.robot.cfg != mdp.cfg.robot:
        raise ValueError("the TFM given to build_plan has another robot than the MDP")
    return tfm


def step_motion(tfm, robot: Hexapod, record: StepRecord, piles: np.ndarray, kinematic: bool) -> dict:
    """The schema-2 motion of one accepted transition (module docstring of common.plan): the TFM's witness, decided
    again in process (`TFM.check(request, with_trajectory=True)`), or for a kinematic-only plan the certificate's
    untested sine candidate with the full TFM's verdict beside it."""
    from feasibility_workers.certificate import Certifier

    req, before, after = record.proposal.request, record.state, record.step.state
    if kinematic:
        certifier = tfm.certifier or Certifier(tfm)
        z = certifier.candidate(req, tfm.mu, "sine")
        if not np.all(np.isfinite(z)):
            raise ValueError(f"MDP step {after.step}: collinear stance feet, no least-norm forces for the motion")
        xs, us = tfm.unpack(z, req)
        c = robot.cfg
        trajectory = {"t": np.linspace(0.0, req.duration, len(xs)), "x": xs, "f": us * c.mass * c.gravity}
        head = {"stage": "unchecked", "profile": "sine, least-norm forces", "checked": False,
                "tfm_feasible": bool(tfm.check(req).feasible)}
    else:
        result = tfm.check(req, with_trajectory=True)
        if not result.feasible or result.trajectory is None:
            raise ValueError(f"MDP step {after.step}: the TFM that accepted this transition now rejects it "
                             f"({result.reason.value}: {result.message}); the plan would have no witness")
        stage = result.stage.value
        profile = tfm.witness(req).profile if stage == "certificate" else stage
        trajectory = result.trajectory
        head = {"stage": stage, "profile": profile, "checked": True, "tfm_feasible": None}
    swing = before.swing_legs
    legs = tfm.leg_wrench(req)
    return {**head, **build_motion(robot, trajectory["t"], trajectory["x"], trajectory["f"], before.stance_legs,
                                   before.feet[before.stance_legs], swing, before.feet[swing], after.feet[swing],
                                   piles), "leg_wrench": legs.tolist()}


def build_plan(mdp: PileMDP, records: Sequence[StepRecord], source: dict | None = None, tfm=None,
               first: State | None = None) -> dict:
    """The plan (schema 2, common.plan) of a recorded episode, with its `check_plan` report as "motion_check".
    tfm: a prebuilt TFM of the MDP's robot and TFM config (one is built otherwise, 0.1–0.6 s). first: the start
    state (default the first record's; needed when `records` is empty). Raises ValueError if a transition of a
    TFM plan is no longer accepted."""
    robot, first = mdp.robot, (first if first is not None else records[0].state)
    ep = first.episode
    tfm = _tfm_for(mdp, tfm)
    kinematic = mdp.cfg.feasibility == "kinematic"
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
            "motion": step_motion(tfm, robot, r, ep.terrain.piles, kinematic),
        })  # fmt: skip
    plan = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "units": {"length": "m", "angle": "rad", "time": "s", "mass": "kg", "force": "N"},
        "source": source or {},
        "robot": robot_summary(robot),
        "field": {"kind": ep.terrain.kind, "piles": int(ep.terrain.n), "bounds": list(map(float, ep.terrain.bounds)),
                  "pile_positions": ep.terrain.piles.tolist()},
        "start": {"stance_legs": _legs(first.stance_legs), **_pose(robot, first)},
        "target": {"xy": ep.target.tolist(), "radius": mdp.cfg.target_radius},
        "start_target_distance": ep.start_target_dist,
        "success": bool(records and records[-1].step.success),
        "mdp_steps": len(records),
        "steps": steps,
    }
    plan["motion_check"] = check_plan(plan, robot)
    return plan


def export_plan(checkpoint: str, env: str = "E3", piles: int = 600, seed: int = 0, feasibility: str = "tfm",
                episode: int = 0, max_steps: int = 300, regime: str = "default", switches: dict | None = None) -> dict:
    """Run episode `episode` of evaluation seed `seed` (deploy.evaluate, MDP `switches` over the checkpoint's)
    and return its plan."""
    import torch

    from deploy.evaluate import build_context, validate

    torch.set_num_threads(1)
    checkpoint, _ = validate(checkpoint, env, piles, 1, feasibility, 1, max_steps)
    ctx = build_context(checkpoint, env, piles, feasibility, max_steps, regime=regime, switches=switches)
    return plan_episode(ctx, seed, episode)


def plan_episode(ctx: dict, seed: int, episode: int) -> dict:
    """The plan of episode `episode` of evaluation seed `seed`, run in an evaluation context
    (`deploy.evaluate.build_context`): the same reset seed, policy and checker as `deploy.evaluate`."""
    from actors.episode import record_episode
    from deploy.evaluate import episode_seed

    reset_seed = episode_seed(seed, episode)
    mdp, cfg = ctx["mdp"], ctx["mdp"].cfg
    records = record_episode(mdp, mdp.reset(reset_seed), ctx["act"], ctx["checker"], ctx["max_steps"])
    source = {"checkpoint": os.path.abspath(ctx["checkpoint"]), "env": cfg.kind, "piles": cfg.n_piles,
              "seed": seed, "episode": episode, "reset_seed": reset_seed, "feasibility": cfg.feasibility,
              "max_steps": ctx["max_steps"], "regime": ctx["regime"], "deterministic": not ctx["sample"]}
    tfm = getattr(ctx["full_check"] or ctx["checker"], "__self__", None)  # the context's TFM, if it has one
    return build_plan(mdp, records, source, tfm)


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
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES; default %(default)s)")
    ap.add_argument("--out", default="plan.json", help="plan JSON: footholds, CoM, attitude, joint angles")
    ap.add_argument("--png", default=None, help="also draw the coxa angles (Fig. 6) to this PNG")
    ap.add_argument("--set", nargs="*", default=[], metavar="env.FIELD=VALUE",
                    help="MDP switches over the checkpoint's (as deploy.evaluate), e.g. env.terrain.stair_height=0.035")
    a = ap.parse_args(argv)
    if a.episode < 0:
        ap.error("--episode must be at least 0")
    try:
        switches = env_switches(a.set)
    except ValueError as exc:
        ap.error(str(exc))
    try:
        plan = export_plan(a.checkpoint, a.env, a.piles, a.seed, a.feasibility, a.episode, a.max_steps, a.regime,
                           switches)
    except (ValueError, FileNotFoundError) as exc:
        print(f"deploy.export: error: {exc}", file=sys.stderr)
        return 2
    # check what is written, as a reader will see it, and write that report
    try:
        report = check_plan(load_plan(json.loads(json.dumps(plan, allow_nan=False))))
    except ValueError as exc:  # not strict JSON or not a well-formed plan: a bug of the export, not written either
        print(f"deploy.export: error: the plan is malformed, not written: {exc}", file=sys.stderr)
        return 1
    plan["motion_check"] = report
    text = json.dumps(plan, indent=1, allow_nan=False)
    if not report["ok"]:
        print(f"deploy.export: error: the plan fails its check ({report['n_failures']} failures), not written:",
              file=sys.stderr)
        for why in report["failures"]:
            print(f"  {why}", file=sys.stderr)
        return 1
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        f.write(text)
    if a.png:
        plot_coxa(plan, a.png)
    coxa = [abs(q[0]) for s in plan["steps"] for q in s["joint_angles"] if q[0] is not None]
    keys = ("ok", "checked_steps", "unchecked_steps", "max_residual", "max_friction_ratio", "max_coulomb_ratio",
            "min_normal_force_n", "max_box", "unchecked_max_residual", "unchecked_max_friction_ratio")
    print(json.dumps({"out": a.out, "png": a.png, "success": plan["success"], "mdp_steps": plan["mdp_steps"],
                      "accepted_steps": len(plan["steps"]),
                      "max_fk_error_m": report["max_fk_error_m"],  # None: a step has unreachable legs
                      "max_abs_coxa_deg": math.degrees(max(coxa)) if coxa else None,
                      "motion_check": {k: report[k] for k in keys}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
