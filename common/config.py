"""Typed configuration shared by every role.

All values are SI (metres, radians, seconds, kilograms, newtons). The paper gives its dimensions in millimetres
and degrees; they are converted here, once, at the edge. Parameters the paper does not give are chosen for a
robot of this size and each carries a line on why.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    """Coulomb μ between a rubber foot and a wooden pile top: the cone |f_t| ≤ μ f_n the simulated robot
    (physics/) slides at. Not in the paper; 0.5 is a cautious value for that pair (rubber on dry wood is
    0.6–0.9). The planner does not use μ itself but the pyramid inside the cone of (1 − friction_margin) μ
    (`common.robot.pyramid_friction`)."""
    friction_margin: float = 0.1
    """Planning margin m on friction: every TFM stage and `check_plan` plan with μ_plan = (1 − m) μ, and with the
    square pyramid |f_x|, |f_y| ≤ μ_plan / √2 f_z inscribed in the Coulomb cone of μ_plan (the paper's
    linearised cone |f_x|, |f_y| ≤ μ f_z is the circumscribed one: at its corners |f_t| = √2 μ f_n, and the
    dynamic-regime plans sat there and slid in MuJoCo). A provisional value: to be chosen on a validation seed by
    MuJoCo PTR once policies trained under this model exist (docs/physics.md)."""
    outer_pyramid: bool = False
    """False: the pyramid above, inside the cone. True: the paper's |f_x|, |f_y| ≤ (1 − m) μ f_z around the cone, the model the dynamic-regime policies under checkpoints/dynamic were trained with (their
    checkpoints keep it with m = 0, so they are evaluated in the model they learned: planned under the inscribed
    one without retraining, their moves need hops, and on validation seed 2 their E1/600 plans transferred 0 of
    30 against 21 of 30)."""
    leg_mass: float = 0.075
    """Mass (kg) of each leg, part of `mass` (six legs: 0.45 kg, 15 %), as point masses along its links
    (common.leg_dynamics.LINK_SHARES; physics.model.PhysicsConfig.link_mass simulates the same legs). The TFM's
    dynamics carry the wrench the legs' motion along the step puts on the trunk (common.leg_dynamics); 0: massless
    legs, the paper's single rigid body (the model the shipped policies were trained with, which their
    checkpoints keep)."""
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
    box_min_height: float = 40 * MM
    """The box is the one with the largest horizontal footprint among those at least this tall. The volume-optimal
    box (54 mm tall) is 40 mm deep radially; 40 mm of height still covers an E3 stair rise (25 mm) plus body tilt,
    and the rest goes to the footprint, which sets the step length and how many piles a foot can choose from."""
    box_count: int = 1
    """Kinematic boxes per leg (issue 16), every point of each reachable by IK. 1: eq. (7)'s one box (above).
    More: the first box, then each further one the box at least box_min_height tall, overlapping the first's
    height interval, that adds the most volume to the union of those before (common.robot._kinematic_boxes). A
    foot is reachable if it lies in any box; a stance foot keeps, for the whole transition, the first box that
    holds it at both ends (eq. 7 with a box chosen per leg; the TFM's stance rows along the horizon use it). The
    one box holds ~20 % of the piles a leg reaches by IK. Piles inside a swing leg's box(es) at 150 reset poses,
    with 1, 2, 3 boxes: E2/400 1.41, 1.99, 2.48 (every swing leg has one at 53, 71, 87 % of the poses), E1/400
    2.43, 2.43, 3.08; by exact IK 7.3 and 7.8 (100 poses). Set per run with `--set env.robot.box_count=3`
    (kept in the checkpoint, like the MDP switches). In the dynamic regime, where a step moves the body at most
    ~9.6 mm, more boxes let a stance foot stay held: the three-box E2 TFM policy evaluated with 3 / 4 / 5 / 6
    boxes and no retraining (E2/400, validation seeds 3 and 2, 150 and 100 episodes) reached 92 / 97 / 97 / 96 %
    and 95 / 100 / 99 / 100 %; checkpoints/dynamic/E2_tfm was then trained on with five (docs/dynamic.md)."""


REGIMES: dict[str, dict] = {
    "default": {},
    "dynamic": {"step_duration": 0.12, "friction": 0.15},
}
"""Named RobotConfig settings (issue 13), chosen with --regime. "default": the robot above; at T = 0.5 s the NLP
never rejects a move the kinematic boxes accept. "dynamic": a fast gait (T = 0.12 s, about four tripod steps per
second) on wet piles (μ = 0.15, rubber on wet wood or steel): the friction cones decide. Measured on the
one-box kinematic-only policies shipped before RobotConfig.box_count (validation seed 2, Np 600, 20 episodes):
the share of their accepted transitions that the full TFM of the regime accepts is 0.61 on E3 (0.87 at
T = 0.15 s, μ = 0.15; 0.81 at T = 0.12 s, μ = 0.2), against 1.0 in the default regime. The shipped
kinematic-only policies: 0.02 on E1, 0.43 on E3 (evaluation seed 1, Np 600, 100 episodes), while the TFM
policies trained in it (checkpoints/dynamic) reach every target there (docs/dynamic.md)."""


def regime_robot(regime: str) -> "RobotConfig":
    """The RobotConfig of a named regime (REGIMES); an unknown name raises ValueError listing them."""
    if regime not in REGIMES:
        raise ValueError(f"regime must be one of {sorted(REGIMES)}, got {regime!r}")
    return RobotConfig(**REGIMES[regime])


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
    pile_radius: float = 12 * MM
    """Radius of a pile's top, for executing plans in physics (`physics/`; the planner treats piles as points).
    Neighbouring piles at the minimum spacing (30 mm) keep 6 mm between their rims; a 7 mm foot sphere stands
    on the top while its centre is within this radius of the pile's axis."""

    def __post_init__(self):
        """Refuse values no field can be made of (every field is settable: `--set env.terrain.FIELD=V`)."""
        checks = (
            ("field_size", 0.3 <= self.field_size <= 20.0, "a side in [0.3, 20] m"),
            ("min_spacing", 0.0 < self.min_spacing <= 0.5, "in (0, 0.5] m"),
            ("height_range", 0.0 <= self.height_range <= 0.5, "in [0, 0.5] m"),
            ("stair_width", 0.02 <= self.stair_width <= self.field_size, "in [0.02 m, field_size]"),
            ("stair_height", -0.2 <= self.stair_height <= 0.2, "in [-0.2, 0.2] m (negative: stairs down)"),
            ("pile_radius", 0.0 < self.pile_radius <= self.min_spacing / 2, "in (0, min_spacing / 2]: tops may not "
             "overlap"),
        )
        for name, ok, want in checks:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
                raise ValueError(f"TerrainConfig.{name} = {value!r}: must be {want}")


@dataclass(frozen=True)
class TFMConfig:
    """The transition feasibility NLP (§3.3)."""

    n_intervals: int = 10
    """Direct-multiple-shooting intervals N (explicit Euler). docs/notes.md: N = 10 Euler classified 120/120 test
    instances as RK4 did, at a quarter of the cost."""
    max_iter: int = 30
    """Ipopt iteration cap in fast mode; a solve that needs more is classified infeasible."""
    tol: float = 1e-6
    """Ipopt tolerance in fast mode."""
    max_cpu_time: float = 0.25
    """CPU-time cap of one fast solve (s, Ipopt's max_cpu_time: CPU seconds of the solving process); hitting it
    gives reason "time_limit" (infeasible). CPU time, so that a verdict does not depend on how loaded the
    machine is; a typical fast solve takes ~10 ms."""
    max_wall_time: float = 2.0
    """Wall-clock cap of one fast solve (s), a guard against a solve that stalls without using CPU; below the
    feasibility get's timeout (BusConfig.request_timeout)."""
    check_tol: float = 1e-5
    """Independent check: the returned point must violate no constraint by more than this (scaled units)."""
    certificate: bool = True
    """Run the certificate stage between the endpoint check and the NLP (fast mode): a closed-form point of the
    NLP's decision vector tested against the NLP's own rows; if it passes, the transition is feasible without a
    solve (feasibility_workers/certificate.py). It never says "infeasible", so verdicts do not change; False
    sends every kinematically valid request to the NLP, as before."""
    refutation: bool = True
    """Run the refutation stage after the endpoint check (fast mode): a closed-form bound on how far the friction
    cones let the CoM move in one rest-to-rest step; a move beyond it is infeasible without a solve
    (feasibility_workers/refutation.py). It says "infeasible" only where no point can pass the NLP's rows, so
    verdicts do not change; it never fires at the default robot (its bound there is ~0.35 m)."""
    hop_bound: bool = True
    """Run the hop bound before the NLP (fast mode, on the workers: after the certificate's path LPs): a small LP
    with a numpy-checked dual bound proving that no CoM path under the stance boxes' ceiling meets the friction
    cones (feasibility_workers/hop.py). Like the refutation it says "infeasible" only where no point can pass the
    NLP's rows; in the dynamic regime it decides ~70 % of the requests the NLP would reject at its iteration cap,
    for ~5 ms each."""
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
    piles_draw: tuple[int, ...] = ()
    """When not empty, every reset draws Np uniformly from these values (from the reset seed) instead of using
    n_piles: one policy trained across densities (issue 16; `--piles 400,500,600` on the command lines)."""
    max_piles: int = 600
    """Observations are padded to this many piles with a mask, so fields of 400–600 piles batch together.
    Command lines raise it to their largest Np (`env_piles`); every process of one run must use the same."""
    n_candidates: int = 5
    """n_p of eq. (3): the selector k picks among this many piles nearest to a swing leg's box centre. Not in the
    paper. The box holds ~3 piles of a 600-pile field; beyond the 5th nearest a pile is rarely inside it."""
    candidate_metric: str = "box"
    """How "nearest to the box centre" of eq. (3) ranks piles. "box": by the largest |box coordinate| (the
    ∞-norm of the pile's position in the leg's box, divided by the half-sizes), so every pile inside the box
    ranks before every pile outside it; "euclidean": horizontal distance (the literal reading). The box is
    48 × 182 × 38 mm while piles are ~50 mm apart, so the Euclidean-nearest pile often lies outside it across the
    narrow side: on E1 a zero move with rank-0 footholds passes the kinematic check 43 % of the time with
    "euclidean", 83 % with "box" (60 starts)."""
    stance_projection: bool = True
    """Not in the paper. The body move (ΔCoM, Δroll, Δpitch) of an action is shortened along its direction to the
    largest fraction that keeps the stance feet inside their boxes (eq. 7 at the end pose), as eq. (3) maps the
    selectors onto real piles: a move the stance legs cannot make becomes the longest one they can. Without it
    PPO learns means that are infeasible but whose noisy samples sometimes pass (a rejection only costs one step),
    and the deterministic (mean-action) policy of the evaluation protocol then repeats a rejected action forever:
    E1/kinematic after 80k steps, 70 % success sampled vs 3 % deterministic (30 episodes). The TFM still checks
    everything, including the stance boxes along the motion."""
    stance_slide: bool = True
    """Not in the paper (issue 16). With stance_projection, the part of the move cut off at the stance boxes' edge
    slides along the faces it met (the move less its components along their normals, at most twice), so one
    blocked component no longer stops the whole move: a deterministic policy asking for (−13, −3) mm with a
    stance foot at its box's radial face moved 0 mm and stepped in place until the cap (E2, 28 of 30 failed
    episodes "wandering" with every step accepted). False: the shortening alone."""
    reach_projection: bool = True
    """Not in the paper (issue 16). After `stance_projection`, a body move after which some swing leg has no pile
    inside its box is replaced by the nearest move (in action units: the proposed move shortened, then a
    9 × 9 × 5 grid of ΔCoM with the proposed attitude change and with none) after which every swing leg has one,
    the stance feet stay in their boxes and the CoM in the field (actors.reach). A rejected step leaves the state
    unchanged, so without it a deterministic policy that walks into such a pose proposes the same unreachable
    foothold until the cap: every failure of the first shipped policies (E1/600 81 %, E2/600 4 % ASR). Where no
    candidate works the move is kept and the TFM rejects it ("stuck" in deploy.evaluate's taxonomy). False: the
    literal reading."""
    selector_mapping: str = "reachable"
    """How a selector k of eq. (3) maps onto the n_p candidates. "reachable": onto those of them inside the swing
    leg's box at the proposed pose when there are any (else onto all n_p), so no value of k picks a pile the leg
    cannot reach while one it can is among the candidates; "all": the literal ⌊n_p (k+1)/2⌋-th of all n_p."""
    selector_ranking: str = "intended"
    """Not in the paper (issue 16). Which pose ranks the candidates of eq. (3) when the projections above changed
    the body move. "intended": those inside the swing leg's box at the pose reached first, then nearest to the
    box centre at the pose the action asked for, so the swing feet land towards where the body could not go and
    the next stance lets it; "reached": all by the pose reached (eqs. 3 and 7 read literally). The shipped E2
    policy at Np 400 stood still in 16 of 17 failed episodes (validation seed 2, 40 episodes): both tripods'
    stance boxes blocked the move it asked for, and the rank-0 piles at the unmoved pose were the ones the feet
    already stood on. The two rankings agree whenever the move is not changed."""
    count_stalls: bool = True
    """Not in the paper (issue 16). An accepted step that moves the CoM less than 1 mm (actors.mdp.STALL_MOVE)
    counts like a rejection in the observation's "rejections" entry, so a deterministic policy stepping in place
    sees a changing input and can try something else. False: only rejections count. With "intended" ranking it
    took the shipped E2 policy at Np 400 from 57.5 % to 80 % success (validation seed 2, 40 episodes; 62.5 %
    with the ranking alone, 65 % with this alone)."""
    stall_escape: bool = True
    """Not in the paper (issue 16). When the action asks the body to move (at least 1 mm, actors.mdp.STALL_MOVE)
    but the projections above leave it under 1 mm (the stance boxes cut the move, or the reach repair found
    only the zero move): the move is replaced by the nearest move of the reach search (actors.reach, nearest to
    the move asked for) that shifts the CoM at least 1 mm with the stance feet in their boxes and a pile in every
    swing box. If there is none, the swing feet land, among the piles inside their boxes, where the next step
    can move the body furthest along the move asked for (else furthest at all; ReachSearch.best_landing),
    in place of the selectors' picks. Without it the shipped E2 policy stepped in place on the same piles until
    the cap in its failed Np 400 validation episodes: with the body boxed in, the rank-0 piles were the ones the
    feet stood on. It took that policy from 73 % to 88 % success there (validation seed 2, 100 episodes, no
    retraining). False: a boxed-in step stays in place and lands where the selectors say."""
    reach_within_friction: bool = True
    """Not in the paper (issue 13). With the TFM deciding, the moves the MDP substitutes for the policy's
    (reach_projection, stall_escape) and those best_landing weighs stay within 0.9 of the friction bound of one
    step along x and y (feasibility_workers.refutation.friction_reach: ~0.5 m at the default robot, so nothing
    changes there; 9.5 mm in the dynamic regime, where the search grid's 10 mm spacing made every substituted
    move one the TFM refutes, and a deterministic policy then repeated it until the cap: 14 of 20 E1/600
    episodes of a default-regime policy). False: the grid spans the action scale, as with the kinematic checker."""
    dynamics_backoff: float = 0.7
    """Not in the paper (issue 29). After k consecutive rejections for the dynamics (the TFM's refutation or NLP),
    the body move an action asks for (ΔCoM) is shortened by this factor k times; in [0, 1), 0: off. A rejected
    step leaves the state unchanged, so a deterministic policy repeats an infeasible move until the cap (the
    "stuck on dynamics" failures of the dynamic-regime policies at Np 400); shorter moves need less friction.
    Never fires at the default robot or with the kinematic checker (neither rejects for the dynamics).
    Validation seed 2, 50 episodes, Np 400, dynamic regime, no retraining, 0 → 0.7: E1 98 → 100 %, E2 84 → 94 %,
    E3 88 → 90 %, every "stuck on dynamics" episode gone (the rest "wandering": the cap reached while moving)."""
    cramped_landing: float = 0.5
    """Not in the paper (issue 16). When the body covers less than this fraction of the horizontal move the
    action asked for (the stance boxes or the reach repair cut it), the swing feet land as in stall_escape's
    last resort: among the piles inside their boxes, where the next step can move the body furthest along the
    move asked for (ReachSearch.best_landing), in place of the selectors' picks. A cramped body is one whose
    stance feet stand where the policy cannot go: with rank-0 footholds it lands on piles that cramp the next
    step too, and walks a few millimetres back and forth until the cap (the "wandering" failures of the shipped
    policies at Np 400). Validation seeds 2 (100 episodes) and 3 (150), the policies shipped before it, 0 → 0.5:
    E1/400 97 → 99 % and 95.3 → 97.3 %, E2/400 89 → 93 % and 82.7 → 84.7 %, E3/400 95 → 96 % and 98.7 → 98 %;
    E1/600, E2/500, E2/600, E3/500, E3/600 unchanged (seed 2). 0: only at stalls (stall_escape)."""
    swing_path: bool = True
    """Not in the paper. A swing foothold the lift rule cannot reach over the piles between (common.plan's
    `swing_clear`: no path within the leg's joint ranges passes over them, along the sine body path of the step)
    is not taken: the leg takes the nearest of its other in-box candidates (in rank, from the selector's pick)
    that has a clear path, and if none has, the transition is refused with reason "swing_path" (reward_kinematic)
    and the state stays. The TFM and the kinematic boxes look at a swing's two ends only; executed in MuJoCo,
    38 of the 41 default-regime E2/E3 failures of the policies trained without it were such swings
    (docs/physics.md). False: swings are not checked (exported plans report them as swing_ok false)."""
    n_local: int = 16
    """Piles around each swing leg's current box centre given to the policy's foothold head, ranked like the
    candidates (`candidate_metric`)."""
    max_dcom_xy: float = 40 * MM
    """Action scale: |ΔCoM_x|, |ΔCoM_y| at most this per step (the stance boxes allow ~50 mm of travel)."""
    max_dcom_z: float = 15 * MM
    """Action scale: |ΔCoM_z| at most this per step."""
    max_datt: float = 5 * DEG
    """Action scale: |Δroll|, |Δpitch| at most this per step."""
    max_steps: int = 300
    """Episode cap (§4.2); reaching it truncates."""
    target_radius: float = 100 * MM
    """Radius of the target area (§4.2)."""
    min_start_target: float = 200 * MM
    """Start and target are resampled until they are at least this far apart (not in the paper; a target inside
    the start area would end the episode at step 0)."""
    start_margin: float = 300 * MM
    """Start and target CoM are sampled at least this far inside the field edge, so that all six boxes lie over
    the field: at zero attitude the boxes reach 301 mm from the CoM in x and 296 mm in y (the middle legs' box
    centres sit 272 mm to the side). The first value, 150 mm, put a middle leg's box off the field at 14 % of
    E1/600 starts, where no body move gives that leg a pile (bench.reach: 86 % of starts could step; 100 % at
    300 mm), and made targets near the edge unreachable."""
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


@dataclass(frozen=True)
class PolicyConfig:
    """Policy and value networks of §3.4 / Fig. 2 (`common.policy`). The paper gives the structure (GAT over the
    piles, FC1–FC3, O1 → FC4 → O2, diagonal Gaussian with a standalone σ) but no sizes; the sizes here are chosen
    for a 2-core CPU learner (docs/notes.md, "GAT on CPU")."""

    n_local: int = 16
    """Piles per swing leg in the observation's "local_idx"; must equal EnvConfig.n_local (the foothold head
    concatenates them in nearest-first order)."""
    gat_layers: int = 2
    """Graph-attention layers over the pile graph (eq. 13–15)."""
    gat_heads: int = 4
    """K of eq. (13): independent attention heads, averaged."""
    gat_dim: int = 32
    """Width of every GAT layer's output node feature h'."""
    gat_negative_slope: float = 0.2
    """Slope of the LeakyReLU in eq. (15) (Veličković et al. use 0.2)."""
    local_dim: int = 16
    """Per-pile feature of the foothold head: an MLP of [node embedding, local_rel] shared by all legs and ranks."""
    leg_dim: int = 32
    """Per-swing-leg local feature: a linear map of that leg's L per-pile features concatenated nearest first."""
    trunk_cells: tuple[int, ...] = (256, 256, 128)
    """FC1, FC2, FC3 widths; FC1 takes [mean-pool, max-pool of the node embeddings, proprio, leg features]."""
    fc4_cells: int = 128
    """FC4 width; FC4 takes [FC3 output, O1 output, leg features] and feeds O2 (the 3 foothold selectors)."""
    init_log_std: tuple[float, ...] = (-0.9, -0.9, -2.3, -2.3, -2.3, -1.6, -1.6, -1.6)
    """Initial log σ of the standalone scale, per action entry (ΔCoM x, y, z, Δroll, Δpitch, 3 selectors), or one
    value for all. PPO moves the mean by about a clip's worth of σ per update, so the ΔCoM_xy mean (which must grow
    to ~0.5 to walk) needs a wide σ (0.4, i.e. 16 mm), while noise in ΔCoM_z and the attitude pushes the stance
    feet out of their 38 mm-tall boxes and only costs rejections (σ 0.1). Measured on E1/kinematic: one σ = 0.2
    for all → acceptance 45–70 % but success ≤ 2 % after 200k steps (tiny safe steps); one σ = 0.6 → 3–6 %
    acceptance and no learning; TorchRL's default σ = 1 → <1 % accepted."""
    scale_lb: float = 1e-4
    """Lower bound of σ (tensordict's default; ppo_mujoco uses 1e-8)."""
    init_selector_loc: float = -1.2
    """Initial pre-tanh mean of the 3 foothold selectors (bias of O2): tanh(-1.2) ≈ -0.83, i.e. rank 0 of the
    n_p = 5 candidates of eq. (3) (the pile deepest inside the swing box, EnvConfig.candidate_metric). 0 would
    start at the middle rank, which is inside the box less often."""
    critic_shares_encoder: bool = False
    """False: the value network has its own encoder of the same design (separate weights). True: it runs the
    actor's GAT without gradient (saves the critic's GAT backward and parameters; the value loss then cannot
    shape the pile features). Measured (issue 30, docs/runtime.md): ~20 % less learner CPU per frame, and on E2
    with the shipped recipe (100k steps, one seed) learning curves and validation ASR within noise of False.
    Not the default: every shipped policy and run was trained with False, and a run resumes only its own
    policy config."""


@dataclass(frozen=True)
class PPOConfig:
    """Clipped PPO with a GAE critic (§3.4). Defaults follow TorchRL's `sota-implementations/ppo` MuJoCo config
    (`config_mujoco.yaml`) except where a line says otherwise."""

    gamma: float = 0.99
    """Discount (reference 0.99)."""
    gae_lambda: float = 0.95
    """GAE λ (reference 0.95)."""
    clip_epsilon: float = 0.2
    """PPO ratio clip ε of eq. (17) (reference 0.2)."""
    ppo_epochs: int = 10
    """Passes over each collected batch (reference 10)."""
    mini_batch_size: int = 512
    """Frames per gradient step. Reference 64; raised because the cost of a minibatch is dominated by encoding its
    distinct pile fields (~20 in a 2048-frame batch), which 64 frames would barely amortise."""
    lr: float = 3e-4
    """Adam learning rate (reference 3e-4). 1e-3 kept the approximate KL at 0.05–0.1 per update and the clip
    fraction near 0.5, and reached no higher success (E1/kinematic, 100k steps: 50 % vs 56 % sampled)."""
    adam_eps: float = 1e-5
    """Adam ε (reference 1e-5)."""
    anneal_lr: bool = True
    """Decrease the learning rate linearly to 0 over `total_frames` (reference True)."""
    total_frames: int = 1_000_000
    """Frames over which the learning rate is annealed (reference 1M; the paper trains 1M time steps)."""
    critic_coeff: float = 0.25
    """Weight of the value loss (reference 0.25). Actor and critic have separate parameters and separate
    gradient clipping, and Adam is invariant to a gradient's scale, so this changes little; kept for parity."""
    entropy_coeff: float = 0.0
    """Entropy bonus weight (reference 0.0)."""
    loss_critic_type: str = "l2"
    """Value loss, eq. (20) (reference "l2")."""
    normalize_advantage: bool = True
    """Standardise advantages per minibatch (the reference does)."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip applied to the actor's and the critic's gradients separately (TorchRL PPO tutorial: 1.0;
    the MuJoCo reference has none)."""
    value_norm: bool = True
    """Not in the reference: the critic predicts value targets normalised by running statistics (PopArt-style,
    outputs preserved when the statistics move; see common.policy.ValueNet). Our returns are O(10–100)."""
    value_norm_beta: float = 0.9
    """EMA decay of those statistics per update (debiased)."""
    recompute_advantage: bool = True
    """Recompute GAE with the current critic at the start of every epoch, as the reference does; False computes
    it once per batch."""
    minibatch_by: str = "frames"
    """How an epoch is cut into minibatches. "frames" (the reference): a random permutation of all frames.
    "rows": a random permutation of the batch's rows (an env's consecutive frames, as recurrent PPO does), so a
    minibatch holds few episodes and so few distinct pile fields; the learner's cost is the GAT over those fields,
    so this makes an update several times cheaper once episodes get short (bench.learner --minibatch-by frames
    for the comparison). "rows" is the shipped recipe's (PRESETS["shipped"], every shipped policy was trained with
    it); "frames" stays the dataclass default, the reference's."""
    seed: int = 0
    """Seeds the learner's minibatch generator and, at construction, torch's global RNG (network init)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run of `deploy.serial` (and the run-level settings the distributed learner shares)."""

    env: str = "E1"
    """Terrain kind E1..E4."""
    n_piles: int = 600
    """Np of the fields (the largest, when piles_draw is set)."""
    piles_draw: tuple[int, ...] = ()
    """EnvConfig.piles_draw of the run's environments: each episode draws Np from these (empty: n_piles)."""
    feasibility: str = "tfm"
    """"tfm" or "kinematic" (the paper's without-TFM baseline)."""
    total_steps: int = 1_000_000
    """Environment steps to collect (the paper: 1M)."""
    num_envs: int = 4
    """Environments stepped together (one batch of actions per step)."""
    frames_per_batch: int = 2048
    """Frames per PPO update (reference 2048); split evenly over the environments."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many updates (and always at exit)."""
    logdir: str = "runs"
    """TensorBoard and checkpoint root; a run writes to <logdir>/<name>/."""
    name: str = ""
    """Run name; empty: <env>_<feasibility>_<piles>_s<seed>."""
    preset: str = ""
    """The named recipe (PRESETS) the run's command started from; its settings are already in n_piles,
    piles_draw and RunConfig.overrides (a record, not applied again)."""
    seed: int = 0
    """Seeds the networks, the learner and the environments."""
    resume: bool = False
    """Continue from <logdir>/<name>/checkpoint.pt if it exists."""
    max_episode_steps: int = 0
    """Episode cap override for the environments (0: EnvConfig.max_steps, the paper's 300); for short debugging
    and smoke runs."""
    plan_every: int = 10
    """Updates between two TensorBoard pictures of the current deterministic policy's plan on a fixed validation
    field (learner.plan_view: "plan/deterministic" and plan/success, plan/steps; ~1–3 s each); 0: none."""
    certificate: bool = True
    """TFMConfig.certificate of the run's TFMs: the certificate stage before the NLP (False: every kinematically
    valid step costs a solve, as before; the verdicts are the same)."""
    max_policy_lag: int = 2
    """The distributed learner drops frames acted with weights older than this many versions."""
    regime: str = "default"
    """The robot's regime (REGIMES): "default", or "dynamic" (a fast gait on wet piles, where the NLP decides)."""

    @property
    def piles(self) -> tuple[int, ...]:
        """The Np values episodes draw from (one: every field has n_piles)."""
        return self.piles_draw or (self.n_piles,)


@dataclass(frozen=True)
class BusConfig:
    """The Zenoh bus of a run and the feasibility pool on it (common.bus, feasibility_workers, actors.dispatcher)."""

    run: str = "default"
    """Run name: every key lives under hexapod/<run>/, so two runs can share one router without mixing."""
    endpoint: str = "tcp/127.0.0.1:7447"
    """The router's endpoint: routers listen on it, every other process connects to it as a client."""
    request_timeout: float = 5.0
    """Timeout of one feasibility `get` (s). A solve is capped at TFMConfig.max_cpu_time (0.25 s) and a worker
    queues at most max_in_flight_per_worker requests per dispatcher, so 5 s means a hung worker, not a slow one;
    the request is then re-sent to another worker."""
    max_in_flight_per_worker: int = 2
    """Requests one dispatcher keeps outstanding per worker: one being solved plus one waiting in the worker's
    queue, so the worker never idles for a round trip, while a dying worker takes few requests with it."""
    dispatch_batch: int = 1
    """Most requests a dispatcher sends to one worker in one get (a `FeasibilityBatch`), from those waiting.
    1 (training's default): a request never waits for others. Larger values cut the bus's per-query CPU when
    many requests wait (bench.control_plane measures it), at the price of a batch's requests being solved one
    after another on one worker. Workers answer "busy" past `worker_queue` requests held, so keep
    max_in_flight_per_worker × dispatch_batch within it (the worker's `--queue`)."""
    max_attempts: int = 6
    """Failed dispatches of one request (vanished worker, timeout, internal error; "busy" answers do not count)
    before the dispatcher gives up and reports it infeasible (reason time_limit)."""
    suspect_time: float = 1.0
    """A worker whose `get` ended with no reply (it died or is leaving) gets no new request for this long (s),
    unless its liveliness token is seen again; this bridges the few ms before its token's deletion arrives."""
    worker_queue: int = 16
    """Requests a worker holds (being solved + waiting) before it answers "busy"; above every dispatcher's
    in-flight bound times the expected number of actors."""
    metrics_period: float = 1.0
    """Seconds between two Metrics puts of a worker or dispatcher owner."""
    actor_certificate: bool = True
    """Actors run the TFM's stages before the NLP themselves (validation, endpoint check, certificate) and send
    only the requests the certificate could not decide to the pool. False: actors run the endpoint check only
    and every kinematically valid request travels to a worker, which runs the certificate there. Measured with
    bench.pipeline: see docs/runtime.md."""


@dataclass(frozen=True)
class ActorConfig:
    """One actor process of a distributed run (actors.actor)."""

    envs: int = 8
    """Environments stepped by the actor; inference is batched over those waiting for an action."""
    segment: int = 64
    """Frames per env per rollout message (RolloutBatch)."""
    frames_ahead: int = 0
    """Stop acting after this many steps with one weights version until newer weights arrive (0: never); the
    launcher sets it so that no actor collects frames the learner would drop as too old."""


@dataclass(frozen=True)
class RunConfig:
    """Everything the processes of one distributed run must agree on. The launcher (deploy.local) writes it once
    to <logdir>/<name>/run.json and starts every child with `--run-config` that file (and its `--id`); a process
    started by hand builds the same from its flags (common.cli), which also override a file's values."""

    train: TrainConfig = field(default_factory=TrainConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    overrides: tuple[str, ...] = ()
    """SECTION.FIELD=VALUE overrides of PolicyConfig, PPOConfig and the MDP's EnvConfig switches
    (`parse_overrides`), for learner and actors."""

    def named(self) -> "RunConfig":
        """This config with train.name filled in (`run_name` of env, feasibility, piles and seed) when empty."""
        t = self.train
        return self if t.name else dataclasses.replace(
            self, train=dataclasses.replace(t, name=run_name(t.env, t.feasibility, t.piles, t.seed)))

    def env(self) -> "EnvConfig":
        """The environment of the run's actors, and the TFM its actors and workers build from it (so both decide
        with one robot and one TFM configuration)."""
        t = self.train
        over = {"max_steps": t.max_episode_steps} if t.max_episode_steps else {}
        return with_switches(EnvConfig(kind=t.env, feasibility=t.feasibility, tfm=TFMConfig(certificate=t.certificate),
                                       robot=regime_robot(t.regime), **env_piles(t.piles), **over),
                             self.env_switches())

    def env_switches(self) -> dict:
        """The `--set env.FIELD=VALUE` MDP switches of the run (saved with its checkpoints)."""
        return parse_overrides(self.overrides)["env"]

    def policy(self) -> "PolicyConfig":
        return PolicyConfig(**parse_overrides(self.overrides)["policy"])

    def ppo(self) -> "PPOConfig":
        t = self.train
        return PPOConfig(**{"seed": t.seed, "total_frames": t.total_steps, **parse_overrides(self.overrides)["ppo"]})

    def save(self, path: str) -> None:
        import json

        with open(path, "w") as f:
            json.dump(dataclasses.asdict(self), f, indent=1)

    @classmethod
    def load(cls, path: str) -> "RunConfig":
        """From a `save`d file; a missing or unreadable file, or unknown fields, raise ValueError naming it."""
        import json

        try:
            with open(path) as f:
                d = json.load(f)
            return cls(train=config_from_dict(TrainConfig, d.get("train", {})),
                       bus=config_from_dict(BusConfig, d.get("bus", {})),
                       actor=config_from_dict(ActorConfig, d.get("actor", {})),
                       overrides=tuple(d.get("overrides", ())))
        except (OSError, ValueError, TypeError, AttributeError) as e:
            raise ValueError(f"run config {path}: {e}") from None


def config_from_dict(cls, d: dict):
    """A config dataclass from its `asdict` form (as stored in checkpoints and config.json): lists become tuples."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PAPER_MDP = ("env.candidate_metric=euclidean", "env.stance_projection=false", "env.stance_slide=false",
             "env.reach_projection=false", "env.selector_mapping=all", "env.selector_ranking=reached",
             "env.count_stalls=false", "env.stall_escape=false", "env.reach_within_friction=false",
             "env.dynamics_backoff=0",
             "env.cramped_landing=0", "env.swing_path=false")
"""The MDP read literally (EnvConfig: every switch marked "not in the paper" off, eq. (3) over all n_p
Euclidean-nearest piles)."""
PRESETS: dict[str, dict] = {
    "shipped": {"piles": (400, 500, 600),
                "overrides": ("env.robot.box_count=3", "ppo.ppo_epochs=5", "ppo.minibatch_by=rows")},
    "paper": {"piles": (600,), "overrides": PAPER_MDP},
}
"""Named training recipes (`--preset` of deploy.local and deploy.serial), applied before the command's own
--piles / --set / --epochs (which win). "shipped" (the default): the recipe of every shipped policy — three
kinematic boxes per leg, Np drawn from 400/500/600 per episode, 5 PPO epochs, minibatches of whole rows — with the
MDP's switches at their defaults. "paper": the literal reading of the paper — one box (eq. 7), Np 600, the PPO
defaults (10 epochs, random frames) and PAPER_MDP."""


def preset_settings(name: str) -> dict:
    """A PRESETS entry; ValueError listing the names for an unknown one."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]


def piles_arg(text: str) -> tuple[int, ...]:
    """The --piles option: one Np ("600") or several ("400,500,600": each episode draws one)."""
    try:
        piles = tuple(int(x) for x in str(text).split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NP or NP,NP,... (integers), got {text!r}") from None
    if not piles or min(piles) < 10:
        raise argparse.ArgumentTypeError(f"every Np must be at least 10, got {text!r}")
    return piles


def piles_text(piles: tuple[int, ...]) -> str:
    """How --piles is passed on to child processes ("400,500,600")."""
    return ",".join(str(p) for p in piles)


def run_name(env: str, feasibility: str, piles: tuple[int, ...], seed: int) -> str:
    """The default run name, <env>_<feasibility>_<piles>_s<seed> ("E2_tfm_400-500-600_s0" for a draw)."""
    return f"{env}_{feasibility}_{'-'.join(str(p) for p in piles)}_s{seed}"


def env_piles(piles: tuple[int, ...] | int) -> dict:
    """EnvConfig fields for one Np or a per-episode draw; max_piles grows to the largest Np (a field larger than
    the paper's 600 piles pads to its own size)."""
    piles = (piles,) if isinstance(piles, int) else tuple(piles)
    top = max(piles)
    return {"n_piles": top, "piles_draw": piles if len(set(piles)) > 1 else (),
            "max_piles": max(EnvConfig.max_piles, top)}


ENV_OWNED = ("kind", "n_piles", "piles_draw", "max_piles", "feasibility", "max_steps", "robot", "terrain", "tfm")
"""EnvConfig fields a run sets through TrainConfig (--env, --piles, --feasibility, --regime, ...), not `--set env.`."""


def parse_overrides(items) -> dict[str, dict]:
    """{"policy": {...}, "ppo": {...}, "env": {...}} from SECTION.FIELD=VALUE strings, values typed like the
    field default. "env" sets the MDP's switches (EnvConfig fields other than ENV_OWNED, the robot model's
    scalar fields as "robot.FIELD", on top of --regime's robot, and the fields' as "terrain.FIELD"; a TerrainConfig
    they make that no field can be made of is refused here with the reason): a run trains under them and its checkpoints keep
    them (`checkpoint_env`), so evaluation uses the MDP the policy learned in (`with_switches`)."""
    classes = {"policy": PolicyConfig, "ppo": PPOConfig, "env": EnvConfig}
    out: dict[str, dict] = {name: {} for name in classes}
    for item in items:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        if section not in classes or not value:
            raise SystemExit(f"--set {item!r}: expected policy.FIELD=VALUE, ppo.FIELD=VALUE or env.FIELD=VALUE")
        cls, attr = classes[section], name
        nested = {"robot.": RobotConfig, "terrain.": TerrainConfig}
        for prefix, sub in nested.items():
            if section == "env" and name.startswith(prefix):
                cls, attr = sub, name[len(prefix):]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        default = getattr(cls(), attr, None)
        if attr not in fields or (cls is EnvConfig and attr in ENV_OWNED) or (
                cls in nested.values() and not isinstance(default, (int, float))):
            why = ("is set by the run's own options" if cls is EnvConfig and attr in ENV_OWNED else
                   "has no such field" if attr not in fields else "is not a scalar")
            raise SystemExit(f"--set {item!r}: {cls.__name__}.{attr} {why}")
        try:
            out[section][name] = typed_like(default, value)
        except ValueError:
            raise SystemExit(f"--set {item!r}: {value!r} is not a {type(default).__name__}") from None
    terrain = {k[len("terrain."):]: v for k, v in out["env"].items() if k.startswith("terrain.")}
    try:
        TerrainConfig(**terrain)
    except ValueError as exc:
        raise SystemExit(f"--set: {exc}") from None
    return out


def env_switches(items) -> dict:
    """The MDP switches of `--set env.FIELD=VALUE ...` items (`parse_overrides`'s "env" section) for entry points
    that run a checkpoint's policy: policy. and ppo. items are refused (the policy is the checkpoint's).
    ValueError names the bad item."""
    try:
        over = parse_overrides(items or ())
    except SystemExit as exc:  # its message names the bad item
        raise ValueError(str(exc)) from None
    if over["policy"] or over["ppo"]:
        raise ValueError("--set takes env.FIELD=VALUE only here (the policy is the checkpoint's)")
    return over["env"]


def typed_like(default, value: str):
    """A --set VALUE string typed like a field's default: bools from 1/true/yes, tuples from comma-separated
    items of the default's element type; ValueError if it does not parse."""
    if isinstance(default, bool):
        return value.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        return tuple(type(default[0])(x) for x in value.split(","))
    return type(default)(value)


def with_switches(cfg: "EnvConfig", switches: dict) -> "EnvConfig":
    """`cfg` under MDP switches ({field: value}; "robot.FIELD" and "terrain.FIELD" keys for the robot model and
    the fields; `parse_overrides`)."""
    sub = {p: {k[len(p) + 1:]: v for k, v in switches.items() if k.startswith(p + ".")} for p in ("robot", "terrain")}
    plain = {k: v for k, v in switches.items() if not k.startswith(("robot.", "terrain."))}
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, **sub["robot"]),
                               terrain=dataclasses.replace(cfg.terrain, **sub["terrain"]), **plain)


def checkpoint_env(state: dict) -> dict:
    """The MDP switches (`--set env.`) a checkpoint's run trained under, from its saved `extra` ({} before they
    were saved: the defaults of the time, which is what every shipped policy before them trained with)."""
    env = (state.get("extra") or {}).get("env") or {}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in env.items()}
