"""The plan file ("hexapod-plan"): its schema, the swing-foot lift rule, an independent check and a validating loader.

`deploy.export` writes a plan; an executor (a real robot, the MuJoCo executor) reads it with `load_plan`. Numpy
only: this module does not import the TFM (feasibility_workers) or CasADi, so `check_plan` re-derives what the
TFM's NLP asserts instead of asking the code that produced it.

SCHEMA. JSON, strict (no NaN/inf: an unreachable joint angle is null), SI units (m, rad, s, kg, N). Legs are
numbered 1..6 in lists of legs; every per-leg array has six rows in leg order. Euler angles are (roll, pitch,
yaw), body→world R = Rz(yaw) Ry(pitch) Rx(roll). Version 1 (unchanged in version 2):

    schema "hexapod-plan", schema_version, units, source (how it was made), robot (geometry, joint ranges, mass,
    step_duration; version 2 adds friction μ, inertia, gravity and "config", the whole RobotConfig), field
    {kind, piles (the count), bounds; version 2 adds pile_positions (n, 3), the pile tops, world},
    start {stance_legs, com (3), euler (3), feet (6, 3), joint_angles (6, 3)}, target, start_target_distance,
    success, mdp_steps, steps: one per accepted transition {index, mdp_step, stance_tripod, stance_legs (3),
    swing_legs (3), swing_piles (3), duration, com, euler, feet, joint_angles}: the pose at the END of the step.

Version 2 adds to every step a "motion" (the transition from the previous pose to this one, at N + 1 nodes of
time t_k; N intervals; M = 4 N + 1 swing samples) and a top-level "motion_check" (the `check_plan` report):

    stage          "certificate" | "nlp" (the TFM stage whose witness this is) | "unchecked" (kinematic-only plan)
    profile        certificate: "sine" | "triangle" | "hop" | "path" | "tilt" | "torque"; "nlp"; unchecked: "sine, least-norm forces"
    checked        true iff the TFM accepted the transition and this motion is its witness
    tfm_feasible   kinematic-only plans: the full TFM's verdict on the transition; null for TFM plans
    t              (N+1,) s from the start of the transition, t_0 = 0, t_N = duration
    com, com_velocity, euler, euler_rate, omega_body   (N+1, 3) each; omega_body is ω in the body frame,
                   euler_rate = E(θ)⁻¹ ω; at rest (zero velocities) at both ends
    stance_forces  (N, 3, 3) N, world frame, ground on foot, in stance_legs order, constant on [t_k, t_k+1)
    swing_t        (M,) uniform samples of [0, duration]; every 4th is a node time
    swing_feet     (M, 3, 3) world, in swing_legs order, by the lift rule below
    swing_apex_z   (3,) z_apex of each swing leg; swing_clearance (3,) the clearance used; swing_bulge (3, 2)
                   the sideways bend of each swing's ground track (xy, m; zeros: straight)
    swing_ok       true iff every swing sample is reachable by IK at the body pose of its time and passes over
                   every pile but its two ends (`swing_deficit`)
    joint_angles   (N+1, 6, 3) IK at the nodes (stance feet at their footholds, swing feet on their path),
                   null where unreachable

THE LIFT RULE. A swing foot goes from p0 (its previous foothold) to p1 (its new one) during [0, T]; with
τ = t / T: xy goes from p0 to p1 by the minimum-jerk smoothstep 10s³ − 15s⁴ + 6s⁵ over τ ∈ [0.1, 0.9]; z rises
from z0 to z_apex by the smoothstep 3s² − 2s³ over τ ∈ [0, a], stays at z_apex until τ = b and comes down to z1
by the smoothstep over [b, 1], with (a, b) the first of RISES ((0.4, 0.6), (0.25, 0.75), (0.12, 0.88)) that
clears the piles. So the foot leaves and meets its pile vertically, and the horizontal move spans 80 % of the
step: with it in the step's middle half, a shipped dynamic-regime plan (T = 0.12 s, 75 g legs, swings of up to
110 mm in 60 ms) turned the body about its vertical axis by 0.8° through the stance feet, which slid 5–7 mm on
μ = 0.15; spread out, the same plan transferred (docs/physics.md).

The ground track is the segment p0→p1, or where the leg cannot lift over a pile on it, the segment bent sideways
by 4 s (1 − s) · bulge (s the path parameter; DETOURS: a bend of 20, 35 or 50 mm at mid-swing, left or right).
z_apex = max(z0, z1, tops of the piles whose centre lies within `corridor` (0.025 m: a 7 mm foot passes a 12 mm
pile's rim with 6 mm to spare) of the ground track) + clearance. The first of RISES × (straight, then the bends)
× CLEARANCES (0.015, 0.010, 0.005 m) whose swing samples are all reachable by IK against the body pose at their
time (com and Euler angles interpolated linearly between the nodes), and whose foot passes over every pile but
its two ends with 2 mm to spare (`swing_deficit`), is used: the first within the joint ranges less JOINT_MARGIN
(3°), else the first within the full ranges (footholds near a joint limit leave no path within the inner ones).
If none is, swing_ok is false and the path used is, of those within the full joint ranges (clearance 0
included), the one that comes least deep into a pile: the foot cannot get from p0 to p1 over the piles between
within the leg's workspace. The TFM looks at the two ends of a swing only; the MDP (EnvConfig.swing_path) takes
no foothold without a clear path (`swing_clear`) along the step's sine body path.

THE CHECK (`check_plan`) re-derives, at the nodes k = 0..N−1 (dt = t_{k+1} − t_k), the single-rigid-body model
the TFM's NLP uses (explicit Euler; feasibility_workers/tfm.py): r_{k+1} = r_k + dt v_k;
m (v_{k+1} − v_k) = dt (Σ f − m g e_z); θ_{k+1} = θ_k + dt E⁻¹(θ_k) ω_k with E(θ) = [[1, 0, −sθ], [0, cφ, sφ cθ],
[0, −sφ, cφ cθ]]; I (ω_{k+1} − ω_k) = dt (R_kᵀ Σ (p_i − r_k) × f_i − ω_k × I ω_k). Residuals are in the NLP's
scaled units: the defects in the state's SI units (the velocity row divided by m, the rate row by I), force rows
divided by m g; a TFM-accepted motion has them ≤ the TFM's check_tol (1e-5). Then f_z ≥ 0, the linearised
friction pyramid max(|f_x|, |f_y|) ≤ c f_z inscribed in the Coulomb cone of the planning μ (c = (1 − m) μ / √2,
`common.robot.pyramid_friction`: the plan's forces lie in the cone of μ, with the margin m), the stance boxes
(the box each stance leg keeps, `common_box`, at every node), the boundary (the motion starts at the previous pose and ends at this one, at rest), FK at every
node and the swing samples on the lift rule.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os

import numpy as np

from common.config import RobotConfig, TerrainConfig
from common.leg_dynamics import WRENCH_COLUMNS, leg_wrench, nominal_motion
from common.robot import Hexapod, euler_to_matrix, pyramid_friction, rotation_rows

SCHEMA = "hexapod-plan"
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)

CLEARANCES = (0.015, 0.010, 0.005)
"""Swing clearances tried above z_apex's floor, largest first (m)."""
DETOURS = (0.0, 0.02, -0.02, 0.035, -0.035, 0.05, -0.05)
"""Sideways bends (m, positive to the left of p0→p1) of a swing's ground track, tried in order: straight first."""
PILE_RADIUS = TerrainConfig().pile_radius
"""Radius of a pile's top (m), as the physics executor builds it."""
FOOT_RADIUS = 0.007
"""Radius of the foot sphere (m) centred on the kinematic foot point (physics.model.PhysicsConfig.foot_radius)."""
CONTACT = PILE_RADIUS + FOOT_RADIUS + 0.002
"""A foot whose centre is closer than this (m, horizontally) to a pile's axis is over the pile."""
CORRIDOR = 0.025
"""Piles whose centre lies within this xy distance of a swing's segment raise its apex (m): pile radius (12 mm)
plus foot radius (7 mm) plus 6 mm for tracking."""
RISES = ((0.4, 0.6), (0.25, 0.75), (0.12, 0.88))
"""(τ where the foot reaches its apex height, τ where it starts down), tried in order: the first overlaps the
horizontal move most (the gentlest swing), the last nearly lifts before moving and lands after."""
LIFT_END, LOWER_START = RISES[0]
MOVE_START, MOVE_END = 0.1, 0.9
"""τ span of the horizontal move."""
SWING_SAMPLES = 4
"""Swing samples per interval: M = SWING_SAMPLES · N + 1."""
CHECK_TOL = 1e-5
"""Residual tolerance of `check_plan` (scaled units): the TFM's TFMConfig.check_tol."""
FK_TOL = 1e-6
"""Largest FK or swing-path error `check_plan` accepts (m)."""
LOADED = 1e-3
"""Friction ratios are taken over feet carrying more than this share of m g (an unloaded foot has no ratio)."""
MAX_FAILURES = 8
"""Failure strings kept in a report."""


# ----- the lift rule ---------------------------------------------------------------------------------------------
def _smoothstep(s):
    return s * s * (3.0 - 2.0 * s)


def _minimum_jerk(s):
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def swing_xy(p0, p1, s, bulge=(0.0, 0.0)) -> np.ndarray:
    """The swing's ground track (..., 2) at path parameter(s) s ∈ [0, 1]: the segment p0→p1 bent sideways by
    4 s (1 − s) · bulge (xy, m; zero: straight)."""
    p0, p1, s = np.asarray(p0, float), np.asarray(p1, float), np.asarray(s, float)
    return p0[:2] + s[..., None] * (p1[:2] - p0[:2]) + (4.0 * s * (1.0 - s))[..., None] * np.asarray(bulge, float)


def swing_apex(p0, p1, piles, clearance: float = CLEARANCES[0], corridor: float = CORRIDOR,
               bulge=(0.0, 0.0)) -> float:
    """z_apex of a swing from p0 to p1 (world, m): max(z0, z1, tops of the piles (n, 3) whose centre lies within
    `corridor` of its ground track (`swing_xy`)) + clearance. `piles` may be None or empty."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    top = max(p0[2], p1[2])
    piles = np.empty((0, 3)) if piles is None else np.asarray(piles, float).reshape(-1, 3)
    if len(piles):
        track = swing_xy(p0, p1, np.linspace(0.0, 1.0, 41), bulge)  # ≤ 3 mm apart for swings up to 0.12 m
        a, seg = track[:-1], track[1:] - track[:-1]
        rel = piles[:, None, :2] - a[None]
        s = np.clip(np.einsum("nkd,kd->nk", rel, seg) / np.maximum((seg * seg).sum(-1), 1e-18), 0.0, 1.0)
        dist = np.linalg.norm(rel - s[..., None] * seg[None], axis=-1).min(axis=1)
        near = dist <= corridor
        if near.any():
            top = max(top, float(piles[near, 2].max()))
    return float(top + clearance)


def swing_point(p0, p1, z_apex: float, tau, bulge=(0.0, 0.0), rise=RISES[0]) -> np.ndarray:
    """Foot position(s) (..., 3) at normalised time(s) τ (...,) on the lift rule's path from p0 to p1 (world),
    its ground track bent by `bulge` (`swing_xy`), at its apex from τ = rise[0] to τ = rise[1]."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    tau = np.clip(np.asarray(tau, float), 0.0, 1.0)
    up, down = float(rise[0]), float(rise[1])
    lift = _smoothstep(np.clip(tau / up, 0.0, 1.0))
    move = _minimum_jerk(np.clip((tau - MOVE_START) / (MOVE_END - MOVE_START), 0.0, 1.0))
    lower = _smoothstep(np.clip((tau - down) / (1.0 - down), 0.0, 1.0))
    xy = swing_xy(p0, p1, move, bulge)
    z = np.where(tau <= down, p0[2] + (z_apex - p0[2]) * lift, z_apex + (p1[2] - z_apex) * lower)
    return np.concatenate([xy, z[..., None]], axis=-1)


# ----- kinematics helpers ----------------------------------------------------------------------------------------
def rotations(euler) -> np.ndarray:
    """Body→world R (..., 3, 3) of Euler angles (..., 3)."""
    e = np.asarray(euler, float)
    rows = rotation_rows(e[..., 0], e[..., 1], e[..., 2], np)
    return np.stack([np.stack(np.broadcast_arrays(*r), -1) for r in rows], -2)


def euler_rate_matrix(euler) -> np.ndarray:
    """E(θ) (..., 3, 3) with ω_body = E θ̇ for ZYX Euler angles θ = (roll φ, pitch θ, yaw)."""
    e = np.asarray(euler, float)
    sp, cp, st, ct = np.sin(e[..., 0]), np.cos(e[..., 0]), np.sin(e[..., 1]), np.cos(e[..., 1])
    one, zero = np.ones_like(sp), np.zeros_like(sp)
    rows = [[one, zero, -st], [zero, cp, sp * ct], [zero, -sp, cp * ct]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_rates(euler, omega_body) -> np.ndarray:
    """θ̇ = E(θ)⁻¹ ω (..., 3), by a linear solve."""
    return np.linalg.solve(euler_rate_matrix(euler), np.asarray(omega_body, float)[..., None])[..., 0]


def body_pose_at(t_nodes, com, euler, t) -> tuple[np.ndarray, np.ndarray]:
    """(com (M, 3), euler (M, 3)) at times t (M,), linear between the nodes (t_nodes (N+1,), com/euler (N+1, 3))."""
    interp = lambda a: np.stack([np.interp(t, t_nodes, a[:, j]) for j in range(3)], axis=-1)  # noqa: E731
    return interp(np.asarray(com, float)), interp(np.asarray(euler, float))


def leg_ik(robot: Hexapod, leg: int, feet_world, com, euler) -> tuple[np.ndarray, np.ndarray]:
    """IK of leg `leg` (0-based) for world feet (M, 3) at body poses (M, 3) each: (q (M, 3) NaN where invalid,
    valid (M,))."""
    body = np.einsum("mba,mb->ma", rotations(euler), np.asarray(feet_world, float) - np.asarray(com, float))
    return robot.ik_leg((body - robot.hip_position[leg]) @ robot.leg_rot[leg].T)


def plan_swing(robot: Hexapod, swing_legs, p0, p1, piles, t_nodes, com, euler,
               samples: int = SWING_SAMPLES) -> dict:
    """The lift rule for the swing legs (0-based, (3,)) from p0 to p1 ((3, 3) world) along a body motion (nodes
    t_nodes (N+1,), com, euler (N+1, 3)): {"swing_t" (M,), "swing_feet" (M, 3, 3), "swing_apex_z" (3,),
    "swing_clearance" (3,), "swing_ok"}."""
    t_nodes = np.asarray(t_nodes, float)
    t = np.linspace(0.0, t_nodes[-1], samples * (len(t_nodes) - 1) + 1)
    com_s, euler_s = body_pose_at(t_nodes, com, euler, t)
    feet, apexes, used, bulges, rises, all_ok = [], [], [], [], [], True
    all_piles = None if piles is None else np.asarray(piles, float).reshape(-1, 3)
    for leg, a, b in zip(swing_legs, np.asarray(p0, float), np.asarray(p1, float)):
        tries = _tries(robot, int(leg), a, b, all_piles, t / t_nodes[-1], com_s, euler_s)
        k, ok = tries.chosen()
        if k is None:  # nothing reachable: the straight track, as low as the rule goes
            apex = swing_apex(a, b, tries.piles, 0.0)
            best = (swing_point(a, b, apex, t / t_nodes[-1], (0.0, 0.0), RISES[-1]), apex, 0.0, np.zeros(2),
                    RISES[-1])
        else:
            best = (tries.paths[k], tries.apex[k], tries.clearance[k], tries.bulge[k], tries.rise[k])
        path, apex, clearance, bulge, rise = best
        all_ok &= ok
        feet.append(path)
        apexes.append(float(apex))
        used.append(float(clearance))
        bulges.append(np.asarray(bulge, float))
        rises.append(tuple(rise))
    return {"swing_t": t, "swing_feet": np.stack(feet, axis=1), "swing_apex_z": np.array(apexes),
            "swing_clearance": np.array(used), "swing_bulge": np.array(bulges), "swing_rise": np.array(rises),
            "swing_ok": all_ok}


class SwingTries:
    """Every path the lift rule tries for one swing leg (RISES × DETOURS × (CLEARANCES, then 0), in that order),
    evaluated at once: `paths` (K, M, 3), their `apex`, `clearance`, `bulge`, `rise`, whether IK reaches every
    sample within the full joint ranges (`reachable`) and within the ranges less JOINT_MARGIN (`inner`), and
    how deep each comes into a pile (`deficit`, ≤ 0 clear). tau (M,): the samples' normalised times; com, euler
    (M, 3): the body pose at each."""

    GRID = tuple((r, o, c) for r in RISES for o in DETOURS for c in CLEARANCES + (0.0,))

    def __init__(self, robot: Hexapod, leg: int, p0, p1, piles, tau, com, euler, count: int | None = None):
        """count: evaluate only the first `count` tries (the first is clear for most swings: one try then costs
        a tenth of all)."""
        a, b = np.asarray(p0, float), np.asarray(p1, float)
        self.piles = piles_near(piles, a, b)
        d = b[:2] - a[:2]
        side = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-9)
        grid = self.GRID[:count]
        self.rise = [g[0] for g in grid]
        self.bulge = np.array([g[1] * side for g in grid])
        self.clearance = np.array([g[2] for g in grid])
        base = {o: swing_apex(a, b, self.piles, 0.0, bulge=o * side) for o in {g[1] for g in grid}}
        self.apex = np.array([base[o] + c for _, o, c in grid])
        self.paths = _swing_points(a, b, self.apex, np.asarray(tau, float), self.bulge, np.array(self.rise))
        k, m = self.paths.shape[:2]
        flat = self.paths.reshape(-1, 3)
        com_k, euler_k = np.tile(com, (k, 1)), np.tile(euler, (k, 1))
        self.reachable = leg_ik(robot, leg, flat, com_k, euler_k)[1].reshape(k, m).all(axis=1)
        self.inner = np.zeros(k, bool)
        if self.reachable.any():
            rows = np.repeat(self.reachable, m)
            inner = leg_ik(_inner_robot(robot.cfg), leg, flat[rows], com_k[rows], euler_k[rows])[1]
            self.inner[self.reachable] = inner.reshape(-1, m).all(axis=1)
        self.deficit = np.full(k, np.inf)
        if self.reachable.any():
            self.deficit[self.reachable] = _deficits(self.paths[self.reachable], a, b, self.piles)

    def clear(self) -> np.ndarray:
        """(K,) the clear tries: within the joint ranges at every sample, over every pile, with a clearance."""
        return self.reachable & (self.deficit <= 0) & (self.clearance > 0)

    def chosen(self) -> tuple[int | None, bool]:
        """(index of the path the lift rule uses, whether it is clear): the first clear try within the inner
        ranges, else the first clear try, else the reachable one least deep into a pile (the first of equals),
        else (None, False)."""
        clear = self.clear()
        for ok in (clear & self.inner, clear):
            if ok.any():
                return int(np.flatnonzero(ok)[0]), True
        if not self.reachable.any():
            return None, False
        return int(np.argmin(np.where(self.reachable, self.deficit, np.inf))), False


def _swing_points(p0, p1, z_apex, tau, bulge, rise) -> np.ndarray:
    """`swing_point` for K paths at once: apexes (K,), bulges (K, 2), rises (K, 2) at the same τ (M,) → (K, M, 3),
    the same arithmetic."""
    tau = np.clip(tau, 0.0, 1.0)[None]
    up, down = rise[:, :1], rise[:, 1:]
    lift = _smoothstep(np.clip(tau / up, 0.0, 1.0))
    s = _minimum_jerk(np.clip((tau - MOVE_START) / (MOVE_END - MOVE_START), 0.0, 1.0))[0]
    xy = p0[:2] + s[None, :, None] * (p1[:2] - p0[:2]) + (4.0 * s * (1.0 - s))[None, :, None] * bulge[:, None, :]
    apex = z_apex[:, None]
    lower = _smoothstep(np.clip((tau - down) / (1.0 - down), 0.0, 1.0))
    z = np.where(tau <= down, p0[2] + (apex - p0[2]) * lift, apex + (p1[2] - apex) * lower)
    return np.concatenate([xy, z[..., None]], axis=-1)


def _deficits(paths, p0, p1, piles, reach: float = CONTACT, margin: float = 0.002) -> np.ndarray:
    """`swing_deficit` of K paths (K, M, 3) at once → (K,)."""
    piles = np.asarray(p0 if piles is None else piles, float).reshape(-1, 3)
    lo, hi = paths[..., :2].min(axis=(0, 1)) - reach, paths[..., :2].max(axis=(0, 1)) + reach
    near = piles[np.all((piles[:, :2] >= lo) & (piles[:, :2] <= hi), axis=1)]
    if not len(near):
        return np.full(len(paths), -np.inf)
    dist = np.linalg.norm(paths[:, :, None, :2] - near[None, None, :, :2], axis=-1)  # (K, M, n)
    end = (np.linalg.norm(near[:, :2] - p0[:2], axis=1) < 1e-3) | (np.linalg.norm(near[:, :2] - p1[:2], axis=1) < 1e-3)
    need = np.where(end[None, None] & (dist < PILE_RADIUS), -1e-9, margin)
    short = near[None, None, :, 2] + need - paths[:, :, None, 2]
    return np.max(short, where=dist < reach, initial=-np.inf, axis=(1, 2))


def swing_clear(robot: Hexapod, leg: int, p0, p1, piles, t_nodes, com, euler, samples: int = SWING_SAMPLES) -> bool:
    """Whether the lift rule has a clear path for leg `leg` (0-based) from p0 to p1 along a body motion (nodes
    t_nodes, com, euler (N+1, 3)): what `plan_swing` reports as swing_ok for that leg."""
    return swing_choice(robot, leg, p0, p1, piles, t_nodes, com, euler, samples)[0]


def swing_choice(robot: Hexapod, leg: int, p0, p1, piles, t_nodes, com, euler,
                 samples: int = SWING_SAMPLES) -> tuple[bool, np.ndarray]:
    """(clear, the foot at the nodes (N+1, 3)) of the path `plan_swing` uses for one leg (module docstring)."""
    t_nodes = np.asarray(t_nodes, float)
    t = np.linspace(0.0, t_nodes[-1], samples * (len(t_nodes) - 1) + 1)
    com_s, euler_s = body_pose_at(t_nodes, com, euler, t)
    piles = None if piles is None else np.asarray(piles, float).reshape(-1, 3)
    tries = _tries(robot, leg, p0, p1, piles, t / t_nodes[-1], com_s, euler_s)
    k, ok = tries.chosen()
    if k is None:
        apex = swing_apex(p0, p1, tries.piles, 0.0)
        return False, swing_point(p0, p1, apex, t_nodes / t_nodes[-1], (0.0, 0.0), RISES[-1])
    return ok, tries.paths[k][::samples]


def _tries(robot: Hexapod, leg: int, p0, p1, piles, tau, com, euler) -> SwingTries:
    """The lift rule's tries for one leg: the first alone where it is clear (it is then the one used), else all."""
    first = SwingTries(robot, leg, p0, p1, piles, tau, com, euler, count=1)
    return first if (first.clear() & first.inner)[0] else SwingTries(robot, leg, p0, p1, piles, tau, com, euler)


def nominal_leg_wrench(robot: Hexapod, n: int, duration: float, com0, euler0, com1, euler1, stance_legs,
                       stance_feet, swing_legs, p0, p1, piles, swing_nodes=None) -> np.ndarray:
    """The legs' wrench on the trunk (common.leg_dynamics.leg_wrench, (N, 9)) along a step's nominal motion: the
    body on the sine profile (`leg_dynamics.nominal_motion`), the stance feet fixed, the swing feet on the lift
    rule's path along that body motion (`plan_swing`, over `piles`; or `swing_nodes`, (N+1, 3, 3), the swing
    feet at the nodes where the caller has them from `swing_choice`). What the MDP puts in a TransitionRequest
    and `check_plan` re-derives. Zeros without computing anything for massless legs."""
    if robot.cfg.leg_mass == 0.0:
        return np.zeros((n, WRENCH_COLUMNS))
    t, com, euler = nominal_motion(n, duration, com0, euler0, com1, euler1)
    if swing_nodes is None:
        swing = plan_swing(robot, swing_legs, p0, p1, piles, t, com, euler)
        feet = node_feet(stance_legs, stance_feet, swing_legs, p0, p1, swing["swing_apex_z"], t,
                         swing["swing_bulge"], swing["swing_rise"])
    else:
        feet = node_feet(stance_legs, stance_feet, swing_legs, p0, p1, np.zeros(3), t)
        feet[:, np.asarray(swing_legs)] = swing_nodes
    return leg_wrench(robot, duration, feet, com, euler)


def piles_near(piles, p0, p1):
    """The piles (n, 3) any track of the lift rule from p0 to p1 can pass within CORRIDOR or CONTACT of (the
    bounding box of the segment grown by the widest detour and those distances): the rest cannot change an
    apex or a deficit, and a field of thousands of piles would otherwise cost every sample of every swing."""
    if piles is None or not len(piles):
        return piles
    grow = max(abs(o) for o in DETOURS) + max(CORRIDOR, CONTACT) + 0.005
    lo, hi = np.minimum(p0[:2], p1[:2]) - grow, np.maximum(p0[:2], p1[:2]) + grow
    return piles[np.all((piles[:, :2] >= lo) & (piles[:, :2] <= hi), axis=1)]


JOINT_MARGIN = math.radians(3.0)
"""Swing paths are planned within the joint ranges shrunk by this much at both ends, so that a controller
tracking them from a body a few millimetres off its plan stays within the real ranges."""


@functools.lru_cache(maxsize=8)
def _inner_robot(cfg: RobotConfig) -> Hexapod:
    """The robot with every joint range shrunk by JOINT_MARGIN (for swing IK only)."""
    m = JOINT_MARGIN
    return Hexapod(dataclasses.replace(
        cfg, coxa_range=(cfg.coxa_range[0] + m, cfg.coxa_range[1] - m),
        knee_configs=tuple((a + m, b - m, c + m, d - m) for a, b, c, d in cfg.knee_configs)))


def swing_deficit(path, p0, p1, piles, reach: float = CONTACT, margin: float = 0.002) -> float:
    """How deep (m) the foot (its sphere's centre on `path` (M, 3)) comes into the piles it should pass over;
    ≤ 0: clear. At each sample within `reach` (horizontally) of a pile's axis the foot must be at least
    `margin` above the pile's top, except over the tops of its two end piles (within PILE_RADIUS of their axes),
    where it may stand on them."""
    piles = np.asarray(p0 if piles is None else piles, float).reshape(-1, 3)
    lo, hi = path[:, :2].min(axis=0) - reach, path[:, :2].max(axis=0) + reach
    near = piles[np.all((piles[:, :2] >= lo) & (piles[:, :2] <= hi), axis=1)]
    dist = np.linalg.norm(path[:, None, :2] - near[None, :, :2], axis=-1)  # (M, n)
    end = (np.linalg.norm(near[:, :2] - p0[:2], axis=1) < 1e-3) | (np.linalg.norm(near[:, :2] - p1[:2], axis=1) < 1e-3)
    need = np.where(end[None] & (dist < PILE_RADIUS), -1e-9, margin)  # on an end pile's top: not below it
    short = near[None, :, 2] + need - path[:, None, 2]
    return float(np.max(short, where=dist < reach, initial=-np.inf))


def swing_shape(motion: dict) -> tuple[np.ndarray, np.ndarray]:
    """(bulge (3, 2), rise (3, 2)) of a motion's swing legs (a straight track and the first of RISES for motions
    written before either existed)."""
    bulge = np.asarray(motion.get("swing_bulge", np.zeros((3, 2))), float).reshape(3, 2)
    rise = np.asarray(motion.get("swing_rise", np.tile(RISES[0], (3, 1))), float).reshape(3, 2)
    return bulge, rise


def node_feet(stance_legs, stance_feet, swing_legs, p0, p1, apex, t_nodes, bulge=None, rise=None) -> np.ndarray:
    """(N+1, 6, 3) world feet at the nodes: stance feet at their footholds, swing feet on the lift rule's path."""
    t_nodes = np.asarray(t_nodes, float)
    bulge = np.zeros((3, 2)) if bulge is None else np.asarray(bulge, float)
    rise = np.tile(RISES[0], (3, 1)) if rise is None else np.asarray(rise, float)
    feet = np.empty((len(t_nodes), 6, 3))
    feet[:, np.asarray(stance_legs)] = np.asarray(stance_feet, float)[None]
    for j, leg in enumerate(swing_legs):
        feet[:, int(leg)] = swing_point(np.asarray(p0)[j], np.asarray(p1)[j], apex[j], t_nodes / t_nodes[-1],
                                        bulge[j], rise[j])
    return feet


def build_motion(robot: Hexapod, t, x, forces, stance_legs, stance_feet, swing_legs, p0, p1, piles) -> dict:
    """The schema-2 motion arrays (module docstring; without stage, profile, checked, tfm_feasible) of a body
    trajectory: t (N+1,), x (N+1, 12) = (r, v, θ, ω_body), forces (N, 3, 3) N; legs 0-based; stance_feet,
    p0 (swing start), p1 (swing target) (3, 3) world; piles (n, 3) for the apexes."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    com, euler = x[:, 0:3], x[:, 6:9]
    swing = plan_swing(robot, swing_legs, p0, p1, piles, t, com, euler)
    feet = node_feet(stance_legs, stance_feet, swing_legs, p0, p1, swing["swing_apex_z"], t, swing["swing_bulge"],
                     swing["swing_rise"])
    q = np.stack([robot.joint_angles(feet[k], com[k], euler[k]) for k in range(len(t))])
    return {
        "t": t.tolist(), "com": com.tolist(), "com_velocity": x[:, 3:6].tolist(), "euler": euler.tolist(),
        "euler_rate": euler_rates(euler, x[:, 9:12]).tolist(), "omega_body": x[:, 9:12].tolist(),
        "stance_forces": np.asarray(forces, float).tolist(),
        "swing_t": swing["swing_t"].tolist(), "swing_feet": swing["swing_feet"].tolist(),
        "swing_apex_z": swing["swing_apex_z"].tolist(), "swing_clearance": swing["swing_clearance"].tolist(),
        "swing_bulge": swing["swing_bulge"].tolist(), "swing_rise": swing["swing_rise"].tolist(),
        "swing_ok": swing["swing_ok"],
        "joint_angles": [[[None if not math.isfinite(v) else float(v) for v in leg] for leg in node] for node in q],
    }  # fmt: skip


# ----- the robot of a plan ---------------------------------------------------------------------------------------
def _tuples(v):
    return tuple(_tuples(a) for a in v) if isinstance(v, list) else v


OLDER_MODEL = {"leg_mass": 0.0, "friction_margin": 0.0, "outer_pyramid": True}
"""The planner's model for plans whose robot predates these RobotConfig fields: massless legs, the paper's
friction pyramid around the cone, no margin (what they were planned and checked with)."""


def robot_config(plan: dict) -> RobotConfig:
    """The RobotConfig a plan was made with: plan["robot"]["config"] (schema 2), else the defaults with the
    summary's mass, step_duration and (if present) friction; fields the plan's robot does not name that the
    planner's model gained later are read as OLDER_MODEL."""
    summary = plan.get("robot", {})
    names = {f.name for f in dataclasses.fields(RobotConfig)}
    given = summary.get("config") or {k: summary[k] for k in ("mass", "step_duration", "friction") if k in summary}
    given = {**OLDER_MODEL, **given}
    return RobotConfig(**{k: _tuples(v) for k, v in given.items() if k in names})


def robot_from_plan(plan: dict) -> Hexapod:
    """`Hexapod(robot_config(plan))`."""
    return Hexapod(robot_config(plan))


# ----- the check -------------------------------------------------------------------------------------------------
def fk_error(plan: dict, robot: Hexapod | None = None) -> float:
    """Largest distance (m) between a foothold of the plan's end poses and the foot its joint angles put there by
    FK (schema 1's check). Null angles are skipped in the start pose and count as infinite error in a step."""
    robot = robot or robot_from_plan(plan)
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


def _angles(q) -> np.ndarray:
    """Joint angles with nulls (nested lists) → float array with NaN."""
    return np.array([[[np.nan if v is None else v for v in leg] for leg in node] for node in q], dtype=float)


def dynamics_rows(robot: Hexapod, motion: dict, stance_feet, legs=None) -> dict[str, float]:
    """Largest |defect| of each row family of the explicit-Euler SRBD at the nodes (scaled units; module
    docstring): "position" m, "velocity" m/s, "attitude" rad, "angular velocity" rad/s, and "euler_rate" (the
    stored θ̇ against E⁻¹ ω). legs: the legs' wrench (N, 9) (common.leg_dynamics), None for massless legs."""
    c = robot.cfg
    t = np.asarray(motion["t"], float)
    r, v = np.asarray(motion["com"], float), np.asarray(motion["com_velocity"], float)
    th, w = np.asarray(motion["euler"], float), np.asarray(motion["omega_body"], float)
    f = np.asarray(motion["stance_forces"], float)
    dt, inertia, feet = np.diff(t)[:, None], np.asarray(c.inertia, float), np.asarray(stance_feet, float)
    gravity = np.array([0.0, 0.0, c.mass * c.gravity])
    torque = np.cross(feet[None] - r[:-1, None], f).sum(axis=1)  # Σ (p_i − r_k) × f_i, world
    if legs is not None:  # M r̈ = Σ f − M g e_z + ΔF; the torque gains τ0 − S × (r̈ + g e_z)
        legs = np.asarray(legs, float)
        gravity = gravity - legs[:, 0:3]
        lift = (v[1:] - v[:-1]) / dt + [0.0, 0.0, c.gravity]
        torque = torque + legs[:, 3:6] - np.cross(legs[:, 6:9], lift)
    torque_body = np.einsum("kba,kb->ka", rotations(th[:-1]), torque)  # R_kᵀ τ
    rows = {
        "position": r[1:] - r[:-1] - dt * v[:-1],
        "velocity": (c.mass * (v[1:] - v[:-1]) - dt * (f.sum(axis=1) - gravity)) / c.mass,
        "attitude": th[1:] - th[:-1] - dt * euler_rates(th[:-1], w[:-1]),
        "angular velocity": (inertia * (w[1:] - w[:-1]) - dt * (torque_body - np.cross(w[:-1], inertia * w[:-1])))
        / inertia,
        "euler_rate": np.asarray(motion["euler_rate"], float) - euler_rates(th, w),
    }
    return {name: float(np.max(np.abs(a))) for name, a in rows.items()}


def boundary_error(motion: dict, prev: dict, step: dict) -> float:
    """Largest mismatch of the motion's ends with the plan: t from 0 to the step's duration (also swing_t), the
    previous pose's com/euler at t_0, this step's at t_N, zero velocities at both ends."""
    t, ts = np.asarray(motion["t"], float), np.asarray(motion["swing_t"], float)
    duration = float(step["duration"])
    parts = [abs(t[0]), abs(t[-1] - duration), abs(ts[0]), abs(ts[-1] - duration)]
    for key, k, pose in (("com", 0, prev), ("euler", 0, prev), ("com", -1, step), ("euler", -1, step)):
        parts.append(float(np.max(np.abs(np.asarray(motion[key][k]) - np.asarray(pose[key])))))
    for key in ("com_velocity", "omega_body", "euler_rate"):
        parts += [float(np.max(np.abs(motion[key][0]))), float(np.max(np.abs(motion[key][-1])))]
    return max(parts)


def step_rows(robot: Hexapod, prev: dict, step: dict, piles=None) -> dict:
    """Every row family `check_plan` evaluates on one step's motion (prev: the pose before the step; piles (n, 3)
    the field's, for the legs' wrench along the step's nominal motion: `nominal_leg_wrench`, re-derived here, not
    read from the plan; "leg_wrench" is its largest difference from the motion's recorded one, which a plan
    written for massless legs does not have)."""
    m, c = step["motion"], robot.cfg
    stance, swing = np.asarray(step["stance_legs"]) - 1, np.asarray(step["swing_legs"]) - 1
    stance_feet = np.asarray(prev["feet"], float)[stance]
    p0, p1 = np.asarray(prev["feet"], float)[swing], np.asarray(step["feet"], float)[swing]
    recorded = np.asarray(m["leg_wrench"], float) if "leg_wrench" in m else None
    if piles is None and recorded is not None:
        legs = recorded  # a field without pile positions: no swing path to re-derive it from
    else:
        legs = nominal_leg_wrench(robot, len(m["t"]) - 1, float(step["duration"]), prev["com"], prev["euler"],
                                  step["com"], step["euler"], stance, stance_feet, swing, p0, p1, piles)
    if recorded is None:
        recorded = np.zeros_like(legs)
    out = dynamics_rows(robot, m, stance_feet, legs)
    out["leg_wrench"] = float(np.max(np.abs(recorded - legs), initial=0.0)) if recorded.shape == legs.shape else math.inf
    out["boundary"] = boundary_error(m, prev, step)
    # forces: unilateral and the pyramid (in units of m g), ratios over loaded feet
    f = np.asarray(m["stance_forces"], float) / (c.mass * c.gravity)
    fx, fy, fz = np.abs(f[..., 0]), np.abs(f[..., 1]), f[..., 2]
    loaded = fz > LOADED
    out["min_fz"] = float(fz.min())
    out["friction_row"] = float(np.max(np.maximum(fx, fy) - pyramid_friction(c) * fz))
    out["friction_ratio"] = float(np.max(np.maximum(fx, fy)[loaded] / fz[loaded], initial=0.0))
    out["coulomb_ratio"] = float(np.max(np.hypot(fx, fy)[loaded] / fz[loaded], initial=0.0))
    # stance boxes: the box each leg keeps (common_box at the two end poses), at every node
    boxes = robot.common_box(stance, stance_feet, prev["com"], prev["euler"], step["com"], step["euler"])
    out["no_common_box"] = [int(leg) + 1 for leg in stance[boxes < 0]]
    com, euler = np.asarray(m["com"], float), np.asarray(m["euler"], float)
    out["box"] = max(float(np.abs(robot.box_coords(stance, stance_feet, com[k], euler[k], np.maximum(boxes, 0))).max())
                     for k in range(len(com)))
    # swing path on the lift rule, apex above both ends by the clearance
    tau = np.asarray(m["swing_t"], float) / float(step["duration"])
    apex, clearance = np.asarray(m["swing_apex_z"], float), np.asarray(m["swing_clearance"], float)
    bulge, rise = swing_shape(m)
    path = np.stack([swing_point(p0[j], p1[j], apex[j], tau, bulge[j], rise[j]) for j in range(3)], axis=1)
    out["swing_path"] = float(np.max(np.linalg.norm(np.asarray(m["swing_feet"], float) - path, axis=-1)))
    out["apex_short"] = float(np.max(np.maximum(p0[:, 2], p1[:, 2]) + clearance - apex))
    # FK at the nodes; null angles are counted: stance legs, and swing legs (not excused when their leg was
    # already unreachable in the previous pose, which only the start pose allows)
    feet = node_feet(stance, stance_feet, swing, p0, p1, apex, m["t"], bulge, rise)
    q = _angles(m["joint_angles"])
    excused = [any(v is None for v in prev["joint_angles"][leg]) for leg in range(6)]
    fk, unreachable = 0.0, {"stance": 0, "swing": 0}
    for k in range(len(com)):
        r_wb = euler_to_matrix(euler[k])
        for leg in range(6):
            if np.isnan(q[k, leg]).any():
                unreachable["stance" if leg in stance else "swing"] += not excused[leg]
                continue
            fk = max(fk, float(np.linalg.norm(com[k] + r_wb @ robot.fk(leg, q[k, leg]) - feet[k, leg])))
    out["fk"], out["unreachable_stance"], out["unreachable_swing"] = fk, unreachable["stance"], unreachable["swing"]
    out["swing_ok"] = bool(m["swing_ok"])
    return out


LEG_WRENCH_TOL = 1e-9
"""How far (N, N m, kg m) a motion's recorded leg_wrench may be from the one `check_plan` re-derives (the same
function of the same numbers: only round-off)."""
RESIDUAL_ROWS = ("position", "velocity", "attitude", "angular velocity", "euler_rate", "boundary")


def _step_failures(rows: dict, checked: bool, tol: float, fk_tol: float) -> list[str]:
    """The rows of one step that fail (dynamics, forces and boxes only for a checked motion)."""
    bad = []
    if checked:
        bad += [f"{name} residual {rows[name]:.2e}" for name in RESIDUAL_ROWS if rows[name] > tol]
        if rows["min_fz"] < -tol:
            bad.append(f"normal force {rows['min_fz']:.2e} m g < 0 (unilateral row)")
        if rows["friction_row"] > tol:
            bad.append(f"friction pyramid exceeded by {rows['friction_row']:.2e} m g")
        if rows["leg_wrench"] > LEG_WRENCH_TOL:
            bad.append(f"leg_wrench {rows['leg_wrench']:.2e} off the legs' motion re-derived (or missing)")
        if rows["no_common_box"]:
            bad.append(f"stance legs {rows['no_common_box']} keep no box")
        if rows["box"] > 1.0 + tol:
            bad.append(f"stance box coordinate {rows['box']:.4f} > 1")
        if rows["unreachable_stance"]:
            bad.append(f"{rows['unreachable_stance']} stance-leg nodes without joint angles")
    if rows["unreachable_swing"] and rows["swing_ok"]:
        bad.append(f"{rows['unreachable_swing']} swing-leg nodes without joint angles, yet swing_ok")
    if rows["fk"] > fk_tol:
        bad.append(f"node FK error {rows['fk']:.2e} m")
    if rows["swing_path"] > fk_tol:
        bad.append(f"swing_feet {rows['swing_path']:.2e} m off the lift rule")
    if rows["apex_short"] > fk_tol:
        bad.append(f"swing apex {rows['apex_short']:.2e} m below both ends + clearance")
    return bad


def _none_if_inf(v: float):
    return float(v) if math.isfinite(v) else None


def _summary(rows: list[dict], mg: float, prefix: str = "") -> dict:
    """The report's statistics over the step rows of checked (prefix "") or unchecked motions; null over none."""
    def worst(key, agg=max):
        return _none_if_inf(agg(r[key] for r in rows)) if rows else None

    residual, row = max(((r[n], n) for r in rows for n in RESIDUAL_ROWS), default=(None, None))
    out = {f"{prefix}max_residual": residual, **({} if prefix else {"max_residual_row": row})}
    out[f"{prefix}max_friction_ratio"] = worst("friction_ratio")
    out[f"{prefix}max_coulomb_ratio"] = worst("coulomb_ratio")
    out[f"{prefix}min_normal_force_n"] = None if not rows else worst("min_fz", min) * mg
    out[f"{prefix}max_box"] = worst("box")
    return out


def check_plan(plan: dict, robot: Hexapod | None = None, tol: float = CHECK_TOL, fk_tol: float = FK_TOL) -> dict:
    """Check a plan independently of the TFM (module docstring). robot: the plan's own (`robot_from_plan`) unless
    given. Returns {"ok", "checked_steps", "unchecked_steps", "motionless_steps" (schema 1), "max_residual"
    (scaled units), "max_residual_row", "max_friction_ratio" (pyramid, max(|f_x|, |f_y|) / f_z over loaded feet),
    "max_coulomb_ratio" (|f_xy| / f_z: the pyramid admits up to (1 − m) μ), "min_normal_force_n", "max_box",
    "max_fk_error_m" (end poses and nodes; null if a step has an unreachable leg), "max_swing_path_error_m",
    "swing_failed_steps" (indices of the steps whose swing_ok is false: no path of the lift rule is both within
    the leg's reach and over the piles between; reported, not failed, as are their null swing angles),
    "unreachable_swing_nodes",
    "unchecked_max_residual", "unchecked_max_friction_ratio", "unchecked_max_coulomb_ratio",
    "unchecked_min_normal_force_n", "unchecked_max_box", "failures" (the first MAX_FAILURES), "n_failures"}.
    Statistics over no step are null. Unchecked motions (kinematic-only plans) fail only on FK and the swing path.
    """
    robot = robot or robot_from_plan(plan)
    mg = robot.cfg.mass * robot.cfg.gravity
    failures = []
    end_fk = fk_error(plan, robot)
    if end_fk > fk_tol:
        failures.append(f"end poses: FK error {end_fk:.2e} m" if math.isfinite(end_fk) else
                        "end poses: a step has unreachable joint angles")
    stats, swing_failed = {True: [], False: []}, []
    fk, swing_path, motionless, prev = end_fk, 0.0, 0, plan["start"]
    field = plan.get("field")
    piles = field.get("pile_positions") if isinstance(field, dict) else None
    piles = None if piles is None else np.asarray(piles, float).reshape(-1, 3)
    for step in plan["steps"]:
        if step.get("motion") is None:
            motionless += 1
        else:
            checked = bool(step["motion"]["checked"])
            rows = step_rows(robot, prev, step, piles)
            stats[checked].append(rows)
            swing_failed += [] if rows["swing_ok"] else [step["index"]]
            fk, swing_path = max(fk, rows["fk"]), max(swing_path, rows["swing_path"])
            failures += [f"step {step['index']}: {why}" for why in _step_failures(rows, checked, tol, fk_tol)]
        prev = step

    return {
        "ok": not failures, "checked_steps": len(stats[True]), "unchecked_steps": len(stats[False]),
        "motionless_steps": motionless, **_summary(stats[True], mg), "max_fk_error_m": _none_if_inf(fk),
        "max_swing_path_error_m": swing_path, "swing_failed_steps": swing_failed,
        "unreachable_swing_nodes": sum(r["unreachable_swing"] for rows in stats.values() for r in rows),
        **_summary(stats[False], mg, "unchecked_"),
        "tol": tol, "failures": failures[:MAX_FAILURES], "n_failures": len(failures),
    }  # fmt: skip


# ----- loading ---------------------------------------------------------------------------------------------------
V1_KEYS = ("schema", "schema_version", "units", "source", "robot", "field", "start", "target",
           "start_target_distance", "success", "mdp_steps", "steps")
POSE_SHAPES = {"com": (3,), "euler": (3,), "feet": (6, 3), "joint_angles": (6, 3)}
STEP_KEYS = ("index", "mdp_step", "stance_tripod", "stance_legs", "swing_legs", "swing_piles", "duration",
             *POSE_SHAPES)
MOTION_KEYS = ("stage", "profile", "checked", "tfm_feasible", "swing_ok")


def motion_shapes(n: int) -> dict[str, tuple]:
    """Shape of every array of a motion with n intervals."""
    nodes, m = n + 1, SWING_SAMPLES * n + 1
    return {"t": (nodes,), **{k: (nodes, 3) for k in ("com", "com_velocity", "euler", "euler_rate", "omega_body")},
            "stance_forces": (n, 3, 3), "swing_t": (m,), "swing_feet": (m, 3, 3), "swing_apex_z": (3,),
            "swing_clearance": (3,), "joint_angles": (nodes, 6, 3)}


def _require(d, keys, where: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"plan: {where} is not an object")
    missing = [k for k in keys if k not in d]
    if missing:
        raise ValueError(f"plan: {where} has no key {missing[0]!r}")


def _array(value, shape: tuple, where: str, nullable: bool = False) -> np.ndarray:
    """value as a float array of `shape` with finite entries (nulls allowed where nullable), else ValueError."""
    if nullable and value is not None:
        value = np.vectorize(lambda v: np.nan if v is None else v, otypes=[object])(np.array(value, dtype=object))
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"plan: {where} is not a numeric array of shape {shape} ({exc})") from None
    if a.shape != shape:
        raise ValueError(f"plan: {where} has shape {a.shape}, expected {shape}")
    if not np.isfinite(a[~np.isnan(a)] if nullable else a).all():
        raise ValueError(f"plan: {where} has non-finite entries")
    return a


def _check_pose(pose: dict, where: str) -> None:
    for key, shape in POSE_SHAPES.items():
        _array(pose[key], shape, f"{where}.{key}", nullable=key == "joint_angles")


def _check_motion(m: dict, where: str) -> None:
    _require(m, (*MOTION_KEYS, *motion_shapes(1)), where)
    t = m["t"]
    if not isinstance(t, list) or len(t) < 2:
        raise ValueError(f"plan: {where}.t must list at least two node times")
    for key, shape in motion_shapes(len(t) - 1).items():
        _array(m[key], shape, f"{where}.{key}", nullable=key == "joint_angles")
    if not np.all(np.diff(np.asarray(t, float)) > 0):
        raise ValueError(f"plan: {where}.t is not increasing")
    if not isinstance(m["checked"], bool) or not isinstance(m["swing_ok"], bool):
        raise ValueError(f"plan: {where}.checked and .swing_ok must be true or false")
    if m["tfm_feasible"] is not None and not isinstance(m["tfm_feasible"], bool):
        raise ValueError(f"plan: {where}.tfm_feasible must be true, false or null")


def validate_plan(plan) -> dict:
    """`plan` if it is a well-formed hexapod plan of a readable version (module docstring), else ValueError."""
    _require(plan, ("schema", "schema_version"), "the top level")
    if plan["schema"] != SCHEMA:
        raise ValueError(f"plan: schema is {plan['schema']!r}, expected {SCHEMA!r}")
    version = plan["schema_version"]
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise ValueError(f"plan: schema_version {version!r} is not readable here (readable: {READABLE_VERSIONS})")
    _require(plan, V1_KEYS + (("motion_check",) if version >= 2 else ()), "the top level")
    _require(plan["robot"], ("hip_position_body", "hip_yaw", "link_lengths", "mass", "step_duration")
             + (("friction",) if version >= 2 else ()), "robot")
    _array(plan["robot"]["hip_position_body"], (6, 3), "robot.hip_position_body")
    if isinstance(plan["field"], dict) and "pile_positions" in plan["field"]:
        n = len(plan["field"]["pile_positions"]) if isinstance(plan["field"]["pile_positions"], list) else -1
        _array(plan["field"]["pile_positions"], (n, 3), "field.pile_positions")
    _require(plan["start"], ("stance_legs", *POSE_SHAPES), "start")
    _check_pose(plan["start"], "start")
    if not isinstance(plan["steps"], list):
        raise ValueError("plan: steps is not a list")
    for i, step in enumerate(plan["steps"]):
        where = f"steps[{i}]"
        _require(step, STEP_KEYS + (("motion",) if version >= 2 else ()), where)
        _check_pose(step, where)
        for key in ("stance_legs", "swing_legs", "swing_piles"):
            _array(step[key], (3,), f"{where}.{key}")
        duration = step["duration"]
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration < math.inf:
            raise ValueError(f"plan: {where}.duration must be a positive finite number, got {duration!r}")
        if version >= 2:
            _check_motion(step["motion"], f"{where}.motion")
    return plan


def load_plan(path_or_dict) -> dict:
    """A plan from a JSON file (path) or an already parsed dict, validated (`validate_plan`). Raises ValueError
    naming the problem: unreadable file, not JSON (NaN/Infinity included: plans are strict JSON), wrong schema or
    version, a missing key, an array of the wrong shape or with non-finite entries."""
    if isinstance(path_or_dict, dict):
        return validate_plan(path_or_dict)
    path = os.fspath(path_or_dict)

    def strict(c):
        raise ValueError(f"non-standard JSON constant {c}")

    try:
        with open(path) as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"plan: cannot read {path}: {exc}") from None
    try:
        plan = json.loads(text, parse_constant=strict)
    except ValueError as exc:
        raise ValueError(f"plan: {path} is not JSON: {exc}") from None
    return validate_plan(plan)
