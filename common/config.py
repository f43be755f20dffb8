"""Typed configuration shared by every role.

All values are SI (metres, radians, seconds, kilograms, newtons). The paper gives its dimensions in millimetres
and degrees; they are converted here, once, at the edge. Parameters the paper does not give are chosen for a
robot of this size and each carries a line on why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

MM = 1e-3
DEG = math.pi / 180.0


@dataclass(frozen=True)
class RobotConfig:
    """The hexapod of Table 1 / Fig. 3 and the physical constants of its single-rigid-body model."""

    body_length: float = 238 * MM
    """Body size from Table 1. The hips sit on a circle of this diameter around the CoM (a hexagonal body)."""
    hip_yaw: tuple[float, ...] = tuple(a * DEG for a in (-30.0, -90.0, -150.0, 150.0, 90.0, 30.0))
    """Mounting yaw α_i of legs 1..6 in the body frame (x forward, y left, z up). Legs are numbered around the
    body: 1 front-right, 2 middle-right, 3 rear-right, 4 rear-left, 5 middle-left, 6 front-left, so that the
    tripods {1, 3, 5} and {2, 4, 6} each hold a triangle around the CoM (Fig. 3 does not give angles)."""
    coxa: float = 60 * MM
    femur: float = 120 * MM
    tibia: float = 130 * MM
    coxa_range: tuple[float, float] = (-45 * DEG, 45 * DEG)
    """Coxa yaw, measured from the leg's mounting direction."""
    knee_configs: tuple[tuple[float, float, float, float], ...] = (
        (0 * DEG, 45 * DEG, -135 * DEG, -90 * DEG),
        (-45 * DEG, 0 * DEG, -90 * DEG, -45 * DEG),
    )
    """(femur lo, femur hi, tibia lo, tibia hi) of Table 1's "Range 1" and "Range 2". We read the two rows as the
    two admissible knee configurations: a joint vector is valid if it lies in either rectangle. Femur pitch is
    from the horizontal, up positive; tibia is relative to the femur, folding down negative (femur 0, tibia -90°
    puts the tibia vertical)."""
    mass: float = 3.0
    """Not in the paper. 18 hobby servos (~60 g each) on an aluminium frame with battery and controller: ~3 kg."""
    inertia: tuple[float, float, float] = (0.015, 0.020, 0.030)
    """Principal inertia (kg m²) about the CoM, body axes. Not in the paper: a 3 kg plate of 0.24 x 0.21 x 0.06 m
    gives (0.012, 0.015, 0.025); the legs' mass at ~0.2 m from the centre adds about a fifth."""
    friction: float = 0.5
    """Coulomb μ between a rubber foot and a wooden pile top. Not in the paper; 0.5 is a cautious value for that
    pair (rubber on dry wood is 0.6–0.9), so plans keep a margin on real piles."""
    gravity: float = 9.81
    step_duration: float = 0.5
    """Duration T of one tripod transition. Not in the paper. Small servo hexapods walk a tripod stride at about
    1 Hz, i.e. 0.5 s per half cycle; at this T a 50 mm CoM shift needs ~0.8 m/s², enough for the dynamics
    (zero-moment point, friction) to matter but not to dominate."""
    box_margin: float = 1 * MM
    """Safety margin by which the kinematic box is shrunk after the search, so that the box stays conservative
    between the grid points the search used."""
    box_grid: float = 2 * MM
    """Resolution of the workspace grid the kinematic box is searched on."""


@dataclass(frozen=True)
class TerrainConfig:
    """Pile fields of §4.1."""

    field_size: float = 1200 * MM
    """Side of the square field; the field spans [0, field_size]² in x and y."""
    min_spacing: float = 30 * MM
    """Minimum centre distance between two piles. The paper's "more than 300 mm" cannot hold for 400–600 piles in
    a 1.2 m field (at most ~20 fit). Random sequential placement jams near 41 mm for 600 piles; 30 mm fills every
    Np of the paper quickly and still keeps two feet from landing on one pile."""
    height_range: float = 30 * MM
    """E2: pile heights uniform in ±height_range."""
    stair_width: float = 140 * MM
    """E3: width of a stair step along the walking axis (x)."""
    stair_height: float = 25 * MM
    """E3: rise of each stair step."""


@dataclass(frozen=True)
class TFMConfig:
    """The transition feasibility NLP (§3.3)."""

    n_intervals: int = 10
    """Direct-multiple-shooting intervals N (explicit Euler). STACK.md: N = 10 Euler classified 120/120 test
    instances as RK4 did, at a quarter of the cost."""
    max_iter: int = 30
    """Ipopt iteration cap in fast mode; a solve that needs more is classified infeasible."""
    tol: float = 1e-6
    """Ipopt tolerance in fast mode."""
    max_wall_time: float = 0.25
    """Wall-clock cap of one fast solve (s); hitting it gives reason "time_limit" (infeasible)."""
    check_tol: float = 1e-5
    """Independent check: the returned point must violate no constraint by more than this (scaled units)."""
    reference_max_iter: int = 3000
    """Iteration cap of the reference mode used to validate the fast mode."""
    reference_tol: float = 1e-10
    """Tolerance of the reference mode."""
    field_margin: float = 0.5
    """Inputs with a foot or the CoM further than this outside the field are rejected as invalid (m)."""


@dataclass(frozen=True)
class EnvConfig:
    """The pile MDP of §3.2 / §4.2."""

    kind: str = "E1"
    """Terrain kind E1..E4."""
    n_piles: int = 600
    """Np, the number of piles of the field (E4 has its own fixed count)."""
    max_piles: int = 600
    """Observations are padded to this many piles with a mask, so fields of 400–600 piles batch together."""
    n_candidates: int = 8
    """n_p of eq. (3): the selector k picks among this many piles nearest to a swing leg's box centre."""
    n_local: int = 16
    """Piles around each swing leg's current box centre given to the policy's foothold head."""
    max_dcom_xy: float = 50 * MM
    """Action scale: |ΔCoM_x|, |ΔCoM_y| at most this per step."""
    max_dcom_z: float = 20 * MM
    """Action scale: |ΔCoM_z| at most this per step."""
    max_datt: float = 10 * DEG
    """Action scale: |Δroll|, |Δpitch| at most this per step."""
    max_steps: int = 300
    """Episode cap (§4.2); reaching it truncates."""
    target_radius: float = 100 * MM
    """Radius of the target area (§4.2)."""
    min_start_target: float = 200 * MM
    """Start and target are resampled until they are at least this far apart (not in the paper; a target inside
    the start area would end the episode at step 0)."""
    start_margin: float = 150 * MM
    """Start and target CoM are sampled at least this far inside the field edge, so all six boxes fit."""
    reward_boundary: float = -1.0
    """r_b: the proposed CoM leaves the field (the state stays)."""
    reward_kinematic: float = -1.0
    """r_k: the endpoint kinematic check fails (the state stays)."""
    reward_feasibility: float = -1.0
    """r_f: kinematics pass but the NLP rejects the transition (the state stays)."""
    reward_goal: float = 10.0
    """r_g: the CoM reaches the target area (episode terminates)."""
    feasibility: str = "tfm"
    """"tfm" (endpoint check then NLP) or "kinematic" (the paper's without-TFM baseline)."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    tfm: TFMConfig = field(default_factory=TFMConfig)
