"""Transition feasibility model (§3.3): is one tripod transition physically possible?

A request is decided in four stages, cheapest first:

1. `validate`: malformed or absurd inputs (NaN, wrong shapes, positions far off the field) are rejected as
   INVALID_INPUT and never reach the solver.
2. `endpoint_check` (numpy, ~0.1 ms): the kinematic boxes of eq. (7) at t = 0 and t = T. This is also the
   paper's "kinematic model" baseline (the policy trained without the TFM).
3. The refutation (`feasibility_workers.refutation`, ~10 µs): a closed-form bound on the CoM move the friction
   cones allow in one rest-to-rest step; a move beyond it satisfies no point of the NLP, so it is infeasible
   without a solve. Never fires at the default robot; decides most rejections where friction binds.
   The certificate (`feasibility_workers.certificate`, ~0.3 ms): a point of the NLP's own decision vector built in
   closed form (or, where friction binds, by a small LP over the path, a few ms, on the workers) and tested
   against the NLP's own constraint rows and bounds. If it passes, it is a witness and the
   transition is feasible without a solve; if not, it proves nothing and the next stage decides.
   The hop bound (`feasibility_workers.hop`, ~5 ms, on the workers, after the certificate): an LP proving that
   no CoM path under the stance boxes' ceiling meets the friction cones; "infeasible" without a solve, or
   nothing.
4. The NLP: direct multiple shooting of the single-rigid-body dynamics (eqs. 8–10) with explicit Euler over N
   intervals, stance boxes along the horizon (eq. 7), unilateral forces (eq. 11) and linearised friction cones
   (eq. 12), minimising Σ dt |f|² (eq. 6). It is built once per `TFM` and solved with new parameters per call.

Units inside the NLP ("scaled units", the units of `check_tol`): forces are u = f / (m g) (dimensionless); the
dynamics rows are the Euler defects x_{k+1} − x_k − dt F(x_k, u_k) in the state's SI units (m, m/s, rad, rad/s);
box rows are box-normalised coordinates (inside iff |·| ≤ 1); friction rows are in units of m g.

This module does not touch thread settings: worker processes set OMP/OPENBLAS/MKL threads before importing it.
"""

from __future__ import annotations

import copy
import math
import time

import casadi as ca
import numpy as np

from common.config import RobotConfig, TerrainConfig, TFMConfig
from common.leg_dynamics import WRENCH_COLUMNS
from common.robot import TRIPODS, Hexapod, pyramid_friction, rotation_rows
from common.transition import ARRAY_SHAPES, FeasibilityResult, Reason, Stage, TransitionRequest
from feasibility_workers.refutation import refute

CLOSED_FORM = ("sine", "triangle", "hop")
"""The certificate profiles built without an LP over the path (feasibility_workers.certificate.PROFILES): what
`TFM.pre_decide` tries, so that actors stay cheap and the path LPs run on the pool."""

NX = 12
"""State x = (r (3), v (3), θ = (roll, pitch, yaw) (3), ω body-frame angular velocity (3))."""
NU = 9
"""Controls per interval: the forces of the three stance legs, scaled by m g."""

DEFAULT_FIELD = (0.0, TerrainConfig().field_size, 0.0, TerrainConfig().field_size)


def field_bounds(terrain: TerrainConfig) -> tuple[float, float, float, float]:
    """The rectangle generated fields of `terrain` span ([0, field_size]²): what a TFM validates positions
    against (`TFM(..., field_bounds=)`; a field from a file passes its own bounds, `TFM.on_field`)."""
    return (0.0, terrain.field_size, 0.0, terrain.field_size)
"""(x_min, x_max, y_min, y_max) of the pile field used by `validate` unless told otherwise."""

_TIME_LIMIT_STATUSES = ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")
_SUCCESS_STATUS = "Solve_Succeeded"
_ACCEPTABLE_STATUS = "Solved_To_Acceptable_Level"


# ----- stage 1: input validation ---------------------------------------------------------------------------------
def validate(
    request: TransitionRequest, field_bounds=DEFAULT_FIELD, margin: float = TFMConfig().field_margin,
    n_intervals: int | None = None,
) -> FeasibilityResult | None:
    """INVALID_INPUT result describing the first problem found, or None if the request is well formed.

    Checked: array shapes (leg_wrench: (n_intervals, 9) or empty), finiteness, stance tripod in {0, 1},
    duration > 0, and every CoM / foot position within `margin` of the field rectangle `field_bounds` (x_min,
    x_max, y_min, y_max). Far-off positions are a caller bug (a frame or unit mix-up), not a transition the robot
    could attempt.
    """
    arrays = {}
    for name, shape in ARRAY_SHAPES.items():
        a = getattr(request, name)
        if not (isinstance(a, np.ndarray) and a.dtype == np.float64):
            try:
                a = np.asarray(a, dtype=float)
            except (TypeError, ValueError) as exc:
                return _invalid(f"{name} is not numeric: {exc}")
        if a.shape != shape:
            return _invalid(f"{name} has shape {a.shape}, expected {shape}")
        arrays[name] = a
    if not np.isfinite(np.concatenate([a.ravel() for a in arrays.values()])).all():
        name = next(n for n, a in arrays.items() if not np.all(np.isfinite(a)))
        return _invalid(f"{name} contains NaN or inf: {arrays[name].tolist()}")
    legs = getattr(request, "leg_wrench", None)
    if legs is not None:
        try:
            legs = np.asarray(legs, dtype=float)
        except (TypeError, ValueError) as exc:
            return _invalid(f"leg_wrench is not numeric: {exc}")
        rows_ok = legs.ndim == 2 and (not n_intervals or len(legs) == n_intervals)
        if legs.size and not (rows_ok and legs.shape[1] == WRENCH_COLUMNS):
            return _invalid(f"leg_wrench has shape {legs.shape}, expected ({n_intervals or 'N'}, {WRENCH_COLUMNS})")
        if not np.all(np.isfinite(legs)):
            return _invalid("leg_wrench contains NaN or inf")
    c = request.stance_tripod
    if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)) or int(c) not in (0, 1):
        return _invalid(f"stance_tripod must be 0 or 1, got {c!r}")
    try:
        duration = float(request.duration)
    except (TypeError, ValueError):
        return _invalid(f"duration is not a number: {request.duration!r}")
    if not math.isfinite(duration) or duration <= 0.0:
        return _invalid(f"duration must be finite and > 0 s, got {duration!r}")
    x0, x1, y0, y1 = field_bounds
    xy = np.concatenate([arrays[n].reshape(-1, 3)[:, :2] for n in _POSITIONS])  # (8, 2): com0, com1, 3 + 3 feet
    out = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), np.maximum(y0 - xy[:, 1], xy[:, 1] - y1))
    if out.max() > margin:  # report the first field outside (in _POSITIONS order), at its worst row
        name = _POSITION_ROWS[int(np.argmax(out > margin))][0]
        rows = [r for r, (n, _) in enumerate(_POSITION_ROWS) if n == name]
        k = rows[int(np.argmax(out[rows]))]
        i = _POSITION_ROWS[k][1]
        return _invalid(
            f"{name}{'' if name.startswith('com') else f'[{i}]'} at xy = {xy[k].round(3).tolist()} m is "
            f"{out[k]:.3f} m outside the field {tuple(field_bounds)} (allowed margin {margin} m)"
        )
    return None


_POSITIONS = ("com0", "com1", "stance_feet", "swing_feet")
_POSITION_ROWS = [("com0", 0), ("com1", 0)] + [(n, i) for n in ("stance_feet", "swing_feet") for i in range(3)]
"""(field, row) of each row of the stacked positions that `validate` checks against the field rectangle."""


def _invalid(message: str) -> FeasibilityResult:
    return FeasibilityResult(False, Reason.INVALID_INPUT, message=message, stage=Stage.INPUT)


# ----- stage 2: endpoint kinematics (numpy) ----------------------------------------------------------------------
def _outside(coords: np.ndarray) -> bool:
    return bool(np.any(np.abs(coords) > 1.0))


def endpoint_check(robot: Hexapod, request: TransitionRequest) -> Reason | None:
    """The kinematic rows that depend only on the request: eq. (7) for the stance feet at t = 0 and t = T (one box
    per stance leg holding its foot at both, `Hexapod.common_box`), and for the swing targets at t = T (any box
    of the leg). Returns the first failing reason, or None if all hold.

    These rows are constant for the NLP, so they are decided here and kept out of it (a constant infeasible row
    would only make Ipopt spend its iterations proving what numpy sees in microseconds).
    """
    c = int(request.stance_tripod)
    stance, swing = TRIPODS[c], TRIPODS[1 - c]
    if not robot.reachable(stance, request.stance_feet, request.com0, request.euler0).all():
        return Reason.KINEMATIC_START
    if np.any(robot.common_box(stance, request.stance_feet, request.com0, request.euler0,
                               request.com1, request.euler1) < 0):
        return Reason.KINEMATIC_END
    if not robot.reachable(swing, request.swing_feet, request.com1, request.euler1).all():
        return Reason.SWING_UNREACHABLE
    return None


def stance_boxes(robot: Hexapod, request: TransitionRequest) -> tuple[np.ndarray, np.ndarray]:
    """(centres (3, 3) body frame, half-sizes (3, 3)) of the box each stance leg keeps along the transition: the
    first holding its foot at both ends (box 0 where none does; the endpoint check rejects that request)."""
    legs = TRIPODS[int(request.stance_tripod)]
    boxes = robot.common_box(legs, request.stance_feet, request.com0, request.euler0, request.com1, request.euler1)
    return robot.box_rows(legs, np.maximum(boxes, 0))


# ----- the model, written once for CasADi SX and numpy ----------------------------------------------------------
class _Ops:
    """The few vector operations the model needs, for its two representations: CasADi SX (column vectors: a state
    (12, 1), forces (9, 1), feet (3, 3)) and numpy batches (a state (..., 12), forces (..., 3, 3), feet (3, 3))."""

    def __init__(self, lib):
        self.lib = lib
        self.sx = lib is ca

    def part(self, x, a: int, b: int):
        return x[a:b] if self.sx else x[..., a:b]

    def item(self, x, i: int):
        return x[i] if self.sx else x[..., i]

    def force(self, u, i: int):
        return u[3 * i:3 * i + 3] if self.sx else u[..., i, :]

    def foot(self, feet, i: int):
        return feet[i, :].T if self.sx else feet[i]

    def const(self, v):
        return ca.DM(v) if self.sx else np.asarray(v, dtype=float)

    def cross(self, a, b):
        return ca.cross(a, b) if self.sx else np.cross(a, b)

    def matrix(self, rows):
        if self.sx:
            return ca.vertcat(*[ca.horzcat(*r) for r in rows])
        return np.stack([np.stack(np.broadcast_arrays(*r), -1) for r in rows], -2).astype(float)

    def matvec(self, m, v, transpose: bool = False):
        if self.sx:
            return (m.T if transpose else m) @ v
        return np.einsum("...ba,...b->...a" if transpose else "...ab,...b->...a", m, v)

    def concat(self, parts):
        return ca.vertcat(*parts) if self.sx else np.concatenate(parts, axis=-1)


_NP, _SX = _Ops(np), _Ops(ca)


def _ops(lib) -> _Ops:
    return _SX if lib is ca else _NP


def rotation(theta, lib=np):
    """R(θ) body→world (`common.robot.rotation_rows`) of Euler angles θ: SX (3, 1) → SX (3, 3), numpy (..., 3) →
    (..., 3, 3)."""
    o = _ops(lib)
    return o.matrix(rotation_rows(o.item(theta, 0), o.item(theta, 1), o.item(theta, 2), lib))


def euler_rate_matrix(theta, lib=np):
    """E(θ), mapping ZYX Euler rates θ̇ (roll, pitch, yaw) to body angular velocity ω = E θ̇ (the matrix of the
    paper's eq. 10): [[1, 0, −sθ], [0, cφ, sφ cθ], [0, −sφ, cφ cθ]]."""
    o = _ops(lib)
    phi, th = o.item(theta, 0), o.item(theta, 1)
    sp, cp, st, ct = lib.sin(phi), lib.cos(phi), lib.sin(th), lib.cos(th)
    return o.matrix([[1, 0, -st], [0, cp, sp * ct], [0, -sp, cp * ct]])


def euler_rate_inverse(theta, lib=np):
    """E(θ)⁻¹, mapping body angular velocity ω to Euler rates θ̇, written out so the NLP has no symbolic solve.
    Singular at pitch = ±90°, far outside any pose the boxes admit."""
    o = _ops(lib)
    phi, th = o.item(theta, 0), o.item(theta, 1)
    sp, cp, tt, ct = lib.sin(phi), lib.cos(phi), lib.tan(th), lib.cos(th)
    return o.matrix([[1, sp * tt, cp * tt], [0, cp, -sp], [0, sp / ct, cp / ct]])


def srbd_rhs(robot: Hexapod, x, u, feet, lib=np, legs=None):
    """ẋ = F(x, u) of the single rigid body, eqs. (8)–(10) with body-frame ω, for scaled forces u at the stance
    feet (force = m g u): SX state (12, 1), forces (9, 1), feet (3, 3) → (12, 1); numpy states (..., 12),
    forces (..., 3, 3), feet (3, 3) → (..., 12). The torque is Σ (p_i − r) × f_i. legs: the legs' wrench
    (common.leg_dynamics: ΔF, τ0, S) of each state's interval, SX (9, 1) or numpy (..., 9); None: massless legs
    — M r̈ = Σ f − M g e_z + ΔF, and the torque gains τ0 − S × (r̈ + g e_z)."""
    o, cfg = _ops(lib), robot.cfg
    r, v, th, w = (o.part(x, 3 * k, 3 * k + 3) for k in range(4))
    inertia = o.const(cfg.inertia)
    forces = [cfg.mass * cfg.gravity * o.force(u, i) for i in range(3)]
    acc = (forces[0] + forces[1] + forces[2]) / cfg.mass + o.const([0.0, 0.0, -cfg.gravity])
    torque = sum(o.cross(o.foot(feet, i) - r, forces[i]) for i in range(3))
    if legs is not None:
        acc = acc + o.part(legs, 0, 3) / cfg.mass
        torque = torque + o.part(legs, 3, 6) - o.cross(o.part(legs, 6, 9), acc + o.const([0.0, 0.0, cfg.gravity]))
    torque_body = o.matvec(rotation(th, lib), torque, transpose=True)  # Rᵀ τ
    w_dot = (torque_body - o.cross(w, inertia * w)) / inertia
    return o.concat([v, acc, o.matvec(euler_rate_inverse(th, lib), w), w_dot])


def _rest_states(request: TransitionRequest) -> tuple[np.ndarray, np.ndarray]:
    """x_0 and x_N of a request: its start and target poses at rest (§3.2: zero linear and angular velocity)."""
    zero = np.zeros(3)
    x0 = np.concatenate([np.asarray(request.com0, float), zero, np.asarray(request.euler0, float), zero])
    xT = np.concatenate([np.asarray(request.com1, float), zero, np.asarray(request.euler1, float), zero])
    return x0, xT


class _Layout:
    """Index bookkeeping of the decision vector z = (x_1..x_{N−1}, u_0..u_{N−1}) and parameters p."""

    def __init__(self, n: int):
        self.n = n
        self.n_states = (n - 1) * NX
        self.nz = self.n_states + n * NU
        # p = (x0 (12), xT (12), stance feet (9), T, μ, box centres (9, body frame), leg rotations (27),
        #      box half-sizes (9)): the stance legs' boxes (`stance_boxes`); the legs' wrench (9 N, row-major
        #      (N, 9): common.leg_dynamics)
        self.p_x0, self.p_xT, self.p_feet = slice(0, 12), slice(12, 24), slice(24, 33)
        self.p_T, self.p_mu = 33, 34
        self.p_centers, self.p_rots, self.p_halves = slice(35, 44), slice(44, 71), slice(71, 80)
        self.p_legs = slice(80, 80 + WRENCH_COLUMNS * n)
        self.np = 80 + WRENCH_COLUMNS * n

    def legs(self, p, k: int):
        """Interval k's leg wrench (9,) in a parameter vector."""
        return p[self.p_legs][WRENCH_COLUMNS * k : WRENCH_COLUMNS * (k + 1)]

    def states(self, z):
        return z[: self.n_states]

    def forces(self, z):
        return z[self.n_states :]


# ----- stage 3: the NLP ------------------------------------------------------------------------------------------
class TFM:
    """The transition feasibility model. Build once per process (the build is `build_s` seconds); `check` then
    costs a numpy pre-check plus, for kinematically valid requests, one Ipopt solve.

    CLASSIFICATION RULE. A request is feasible iff
      (a) it is valid and the endpoint check passes (stance boxes at 0 and T, swing boxes at T), AND EITHER
      (w) the certificate stage (tfm_cfg.certificate, fast mode only) finds a point that satisfies every row of
          the NLP's g within check_tol of lbg/ubg and the bounds lbz/ubz within check_tol (the same rows and
          bounds Ipopt is given), OR
      (b) Ipopt's return_status is exactly "Solve_Succeeded" (not "Solved_To_Acceptable_Level": `stats["success"]`
          is also true for that exit, which were wrong in tests: docs/notes.md), AND
      (c) an independent numpy re-evaluation of every constraint at the returned point (`constraint_violation`:
          dynamics defects, stance boxes at every node, f_z ≥ 0, friction cones) shows a maximum violation
          ≤ tfm_cfg.check_tol in scaled units.
    Otherwise it is infeasible with reason INVALID_INPUT / KINEMATIC_* for (a), TIME_LIMIT if Ipopt hit its wall
    or CPU time cap, and DYNAMICS for everything else (including "Solve_Succeeded" with a violated re-check).
    A solve that fails to converge within max_iter is therefore "infeasible": the fast mode is allowed to be
    conservative, never optimistic.

    (w) can only add "feasible" verdicts that come with a witness in hand. Between (a) and (w) the refutation
    stage (tfm_cfg.refutation, fast mode only) may say "infeasible" (reason DYNAMICS) when a closed-form bound
    shows that no point satisfies the NLP's rows within check_tol, i.e. when (b)+(c) cannot hold, and so may the
    hop bound (tfm_cfg.hop_bound) between (w) and (b), by an LP whose dual bound is checked in numpy; neither adds
    a verdict the rule would not give. The result's `stage` says which stage decided and, for (w), `margin` the
    witness's smallest slack.

    mode "fast": the training settings (max_iter, tol, max_cpu_time, max_wall_time from TFMConfig), refutation and
    certificate first. mode "reference": no refutation, no certificate and a tight solve (reference_tol,
    reference_max_iter, no practical time cap), used only to validate the fast mode. Its rule differs in one
    point: "Solved_To_Acceptable_Level" also counts for (b). At reference_tol = 1e-10 MUMPS sometimes cannot reach the tolerance and Ipopt stops after 15 iterations at the
    acceptable level (KKT error ≤ 1e-6) on a point that (c) certifies as feasible; treating that as infeasible
    made the reference, not the fast mode, wrong (seen once in 200 boundary cases). Feasibility is what (c)
    certifies; optimality is not asked for.
    """

    def __init__(self, robot_cfg: RobotConfig | None = None, tfm_cfg: TFMConfig | None = None, mode: str = "fast",
                 field_bounds=DEFAULT_FIELD):
        if mode not in ("fast", "reference"):
            raise ValueError(f"mode must be 'fast' or 'reference', got {mode!r}")
        t0 = time.perf_counter()
        self.robot = Hexapod(robot_cfg)
        self.mu = pyramid_friction(self.robot.cfg)
        """The friction pyramid's coefficient every stage uses unless a call passes its own `mu`."""
        self.cfg = tfm_cfg or TFMConfig()
        self.mode = mode
        self.field_bounds = tuple(field_bounds)
        self.layout = _Layout(self.cfg.n_intervals)
        self._success = (_SUCCESS_STATUS,) if mode == "fast" else (_SUCCESS_STATUS, _ACCEPTABLE_STATUS)
        self._lbg, self._ubg, self._lbz, self._ubz = None, None, None, None
        self._solver, self._g_fun = self._build()
        self.certifier, self.hop = None, None
        if self.cfg.certificate and mode == "fast":
            from feasibility_workers.certificate import Certifier

            self.certifier = Certifier(self)
        if self.cfg.hop_bound and mode == "fast":
            from feasibility_workers.hop import HopBound

            self.hop = HopBound(self)
        self.build_s = time.perf_counter() - t0

    def on_field(self, bounds) -> "TFM":
        """This TFM (the same built solver) validating positions against another field's rectangle."""
        other = copy.copy(self)
        other.field_bounds = tuple(float(v) for v in bounds)
        return other

    # ----- construction -------------------------------------------------------------------------------------
    def _build(self):
        """The parametric NLP, as SX with expand=True (docs/notes.md: 2–3× faster than MX)."""
        L, n = self.layout, self.cfg.n_intervals
        z = ca.SX.sym("z", L.nz)
        p = ca.SX.sym("p", L.np)
        x0, xT, T, mu = p[L.p_x0], p[L.p_xT], p[L.p_T], p[L.p_mu]
        feet = ca.reshape(p[L.p_feet], 3, 3).T  # row i = foot i (reshape is column-major)
        centers = ca.reshape(p[L.p_centers], 3, 3).T
        rots = [ca.reshape(p[L.p_rots][9 * i : 9 * i + 9], 3, 3).T for i in range(3)]
        halves = ca.reshape(p[L.p_halves], 3, 3).T
        dt = T / n
        xs = [x0] + [L.states(z)[NX * k : NX * (k + 1)] for k in range(n - 1)] + [xT]
        us = [L.forces(z)[NU * k : NU * (k + 1)] for k in range(n)]

        g_dyn, g_box, g_fric = [], [], []
        for k in range(n):
            g_dyn.append(xs[k + 1] - xs[k] - dt * srbd_rhs(self.robot, xs[k], us[k], feet, ca, L.legs(p, k)))
            for i in range(3):
                ux, uy, uz = us[k][3 * i], us[k][3 * i + 1], us[k][3 * i + 2]
                g_fric += [ux - mu * uz, -ux - mu * uz, uy - mu * uz, -uy - mu * uz]
        for k in range(1, n):  # nodes 0 and N are parameters: checked by endpoint_check
            g_box.append(self._box_sx(xs[k], feet, centers, rots, halves))
        g = ca.vertcat(*g_dyn, *g_box, *g_fric)
        n_dyn, n_box, n_fric = NX * n, 9 * (n - 1), 12 * n
        self._lbg = np.concatenate([np.zeros(n_dyn), -np.ones(n_box), np.full(n_fric, -np.inf)])
        self._ubg = np.concatenate([np.zeros(n_dyn), np.ones(n_box), np.zeros(n_fric)])
        # f_z ≥ 0 (eq. 11; pile tops are horizontal, n = e_z) as simple bounds on the z components.
        self._lbz = np.full(L.nz, -np.inf)
        self._lbz[L.n_states + 2 :: 3] = 0.0
        self._ubz = np.full(L.nz, np.inf)

        objective = dt * ca.sumsqr(L.forces(z))  # eq. (6) divided by the constant (m g)²
        opts = {
            "expand": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": self._ipopt_options(),
        }
        solver = ca.nlpsol("tfm", "ipopt", {"x": z, "p": p, "f": objective, "g": g}, opts)
        g_fun = ca.Function("tfm_g", [z, p], [g])
        return solver, g_fun

    def _ipopt_options(self) -> dict:
        c = self.cfg
        base = {"print_level": 0, "sb": "yes", "linear_solver": "mumps", "mu_strategy": "monotone"}
        if self.mode == "fast":
            return base | {"max_iter": c.max_iter, "tol": c.tol, "max_cpu_time": c.max_cpu_time,
                           "max_wall_time": c.max_wall_time}
        return base | {"max_iter": c.reference_max_iter, "tol": c.reference_tol, "max_wall_time": 1e6,
                       "max_cpu_time": 1e6}

    def _box_sx(self, x, feet, centers, rots, halves):
        """Eq. (7) as `Hexapod.box_coords` computes it: leg_rot (R(θ)ᵀ (p − r) − box centre) / half-size."""
        r_t = rotation(x[6:9], ca).T
        rows = []
        for i in range(3):
            body = r_t @ (feet[i, :].T - x[0:3])
            rows.append(rots[i] @ (body - centers[i, :].T) / halves[i, :].T)
        return ca.vertcat(*rows)

    # ----- parameters and guesses -------------------------------------------------------------------------
    def parameters(self, request: TransitionRequest, mu: float | None = None) -> np.ndarray:
        """The NLP parameter vector p for a request (the pyramid's coefficient `self.mu` unless given)."""
        legs = TRIPODS[int(request.stance_tripod)]
        mu = self.mu if mu is None else mu
        centers, halves = stance_boxes(self.robot, request)
        return np.concatenate([
            *_rest_states(request), np.asarray(request.stance_feet, float).ravel(), [request.duration, mu],
            centers.ravel(), self.robot.leg_rot[legs].ravel(), halves.ravel(), self.leg_wrench(request).ravel(),
        ])

    def leg_wrench(self, request: TransitionRequest) -> np.ndarray:
        """(N, 9) the request's leg wrench (zeros for massless legs: None or empty)."""
        legs = getattr(request, "leg_wrench", None)
        if legs is None or not np.size(legs):
            return np.zeros((self.cfg.n_intervals, WRENCH_COLUMNS))
        return np.asarray(legs, float)

    def initial_guess(self, request: TransitionRequest) -> np.ndarray:
        """Linear interpolation of the states (velocities zero, as at both ends), each leg carrying m g / 3."""
        n = self.cfg.n_intervals
        s = np.arange(1, n)[:, None] / n
        x0, xT = _rest_states(request)
        states = (1 - s) * x0 + s * xT
        forces = np.tile([0.0, 0.0, 1.0 / 3.0], 3 * n)
        return np.concatenate([states.ravel(), forces])

    def unpack(self, z: np.ndarray, request: TransitionRequest) -> tuple[np.ndarray, np.ndarray]:
        """Decision vector → (states (N+1, 12) with the fixed endpoints, scaled forces (N, 3, 3))."""
        n, L = self.cfg.n_intervals, self.layout
        x0, xT = _rest_states(request)
        xs = np.vstack([x0, np.asarray(L.states(z)).reshape(n - 1, NX), xT])
        return xs, np.asarray(L.forces(z)).reshape(n, 3, 3)

    # ----- independent re-check ---------------------------------------------------------------------------
    def constraint_violation(self, request: TransitionRequest, xs: np.ndarray, us: np.ndarray,
                             mu: float | None = None) -> float:
        """Max violation (scaled units) of every NLP constraint at (xs, us), re-evaluated in numpy.

        Independent of Ipopt's own view (which measures violation after its internal scaling and accepts
        constr_viol_tol): this is what condition (c) of the classification rule reads. Includes the box rows
        at all nodes 0..N, so it would also catch an endpoint the pre-check wrongly passed.
        """
        robot = self.robot
        mu = self.mu if mu is None else mu
        dt = request.duration / self.cfg.n_intervals
        feet = np.asarray(request.stance_feet, float)
        legs = TRIPODS[int(request.stance_tripod)]
        defect = xs[1:] - xs[:-1] - dt * srbd_rhs(robot, xs[:-1], us, feet, legs=self.leg_wrench(request))
        body = np.einsum("kba,kjb->kja", rotation(xs[:, 6:9]), feet[None] - xs[:, None, 0:3])  # Rᵀ (p − r)
        centers, halves = stance_boxes(robot, request)
        box = np.einsum("jab,kjb->kja", robot.leg_rot[legs], body - centers) / halves
        ux, uy, uz = us[..., 0], us[..., 1], us[..., 2]
        return float(max(
            np.max(np.abs(defect)),
            np.max(np.abs(box)) - 1.0,
            np.max(-uz),
            np.max(np.abs(ux) - mu * uz),
            np.max(np.abs(uy) - mu * uz),
        ))

    def g(self, z: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The NLP's constraint rows at (z, p), as CasADi evaluates them (used by tests to cross-check numpy)."""
        return np.asarray(self._g_fun(z, p)).ravel()

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lbg, ubg, lbz, ubz) of the NLP."""
        return self._lbg, self._ubg, self._lbz, self._ubz

    # ----- public API -------------------------------------------------------------------------------------
    def kinematic_check(self, request: TransitionRequest) -> FeasibilityResult:
        """The paper's without-TFM baseline: validation and endpoint boxes only, no NLP."""
        t0 = time.perf_counter()
        pre = self._pre_check(request)
        if pre is None:
            pre = FeasibilityResult(True, Reason.OK, message="endpoint kinematics only", stage=Stage.ENDPOINT)
        pre.solve_time = time.perf_counter() - t0
        return pre

    def pre_decide(self, request: TransitionRequest, certify: bool = True, mu: float | None = None,
                   profiles: tuple[str, ...] | None = None) -> FeasibilityResult | None:
        """What the stages before the NLP decide: an invalid/endpoint rejection, a refutation, or (with `certify`
        and the stage on) a certified "feasible" from one of `profiles` (default: the closed-form ones,
        `CLOSED_FORM`); None when only the path LPs and the NLP can decide. Actors run this before
        dispatching, so only that rest travels to the pool, whose workers run every profile (`check`)."""
        t0 = time.perf_counter()
        result = self._pre_check(request) or self._refute(request, mu)
        if result is None and certify:
            result = self._certify(request, mu, False, profiles or CLOSED_FORM)
        if result is not None:
            result.solve_time = time.perf_counter() - t0
        return result

    def check(self, request: TransitionRequest, with_trajectory: bool = False, mu: float | None = None,
              profiles: tuple[str, ...] | None = None) -> FeasibilityResult:
        """Decide one transition by the classification rule of the class docstring.

        `mu` overrides the friction pyramid's coefficient (`self.mu`) for this call only (a parameter of the built NLP, no rebuild).
        with_trajectory: attach {"t", "x" (N+1, 12), "f" (N, 3, 3) newtons} whenever the NLP ran. profiles: the
        certificate profiles to try (default all; a worker given a request its sender's `pre_decide` left open
        tries only the path profiles: the closed-form ones are deterministic and found nothing there).
        """
        t0 = time.perf_counter()
        result = self._pre_check(request) or self._refute(request, mu)
        if result is None:
            result = self._certify(request, mu, with_trajectory, profiles)
        if result is None:
            result = self._hop(request, mu)
        if result is None:
            result = self._solve(request, with_trajectory, mu)
        result.solve_time = time.perf_counter() - t0
        return result

    def _pre_check(self, request: TransitionRequest) -> FeasibilityResult | None:
        bad = validate(request, self.field_bounds, self.cfg.field_margin, self.cfg.n_intervals)
        if bad is not None:
            return bad
        reason = endpoint_check(self.robot, request)
        if reason is not None:
            return FeasibilityResult(False, reason, message=f"endpoint check: {reason.value}", stage=Stage.ENDPOINT)
        return None

    def _refute(self, request: TransitionRequest, mu: float | None) -> FeasibilityResult | None:
        """The refutation stage's rejection of a request that passed the pre-check, or None (also when off)."""
        if not (self.cfg.refutation and self.mode == "fast"):
            return None
        cfg = self.robot.cfg
        why = refute(request, self.mu if mu is None else mu, self.cfg.n_intervals, cfg.gravity,
                     self.cfg.check_tol, cfg.mass)
        return None if why is None else FeasibilityResult(False, Reason.DYNAMICS, message=why,
                                                          stage=Stage.REFUTATION)

    def _hop(self, request: TransitionRequest, mu: float | None) -> FeasibilityResult | None:
        """The hop bound's rejection (stage REFUTATION) of a request no witness was found for, or None."""
        if self.hop is None:
            return None
        why = self.hop.refute(request, self.mu if mu is None else mu)
        return None if why is None else FeasibilityResult(False, Reason.DYNAMICS, message=why,
                                                          stage=Stage.REFUTATION)

    def witness(self, request: TransitionRequest, mu: float | None = None, profiles: tuple[str, ...] | None = None):
        """The certificate stage's `Witness` for a request that passed the pre-check (the first of `profiles`,
        default all, that gives one), or None (also when the stage is off). The caller must have run the
        pre-check: the witness covers the NLP rows only."""
        if self.certifier is None:
            return None
        return self.certifier.witness(request, self.mu if mu is None else mu, profiles)

    def _certify(self, request: TransitionRequest, mu: float | None, with_trajectory: bool,
                 profiles: tuple[str, ...] | None = None) -> FeasibilityResult | None:
        w = self.witness(request, mu, profiles)
        if w is None:
            return None
        message = f"certificate ({w.profile}{' + LP' if w.lp else ''}); max violation {w.violation:.2e}"
        result = FeasibilityResult(True, Reason.OK, message=message, stage=Stage.CERTIFICATE, margin=w.margin)
        if with_trajectory:
            result.trajectory = self._trajectory(request, *self.unpack(w.z, request))
        return result

    def _trajectory(self, request: TransitionRequest, xs: np.ndarray, us: np.ndarray) -> dict:
        n = self.cfg.n_intervals
        f = us * self.robot.cfg.mass * self.robot.cfg.gravity
        return {"t": np.linspace(0.0, request.duration, n + 1), "x": xs, "f": f}

    def _solve(self, request: TransitionRequest, with_trajectory: bool, mu: float | None) -> FeasibilityResult:
        p = self.parameters(request, mu)
        try:
            sol = self._solver(x0=self.initial_guess(request), p=p, lbx=self._lbz, ubx=self._ubz,
                               lbg=self._lbg, ubg=self._ubg)
        except RuntimeError as exc:  # CasADi still raises on some internal errors with error_on_fail off
            return FeasibilityResult(False, Reason.DYNAMICS, message=f"solver error: {exc}", stage=Stage.NLP)
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", 0))
        z = np.asarray(sol["x"]).ravel()
        xs, us = self.unpack(z, request)
        violation = self.constraint_violation(request, xs, us, mu) if np.all(np.isfinite(z)) else math.inf
        if status in _TIME_LIMIT_STATUSES:
            reason = Reason.TIME_LIMIT
        elif status in self._success and violation <= self.cfg.check_tol:
            reason = Reason.OK
        else:
            reason = Reason.DYNAMICS
        message = f"{status}; max violation {violation:.2e}"
        result = FeasibilityResult(reason is Reason.OK, reason, iterations=iterations, message=message,
                                   stage=Stage.NLP)
        if with_trajectory:
            result.trajectory = self._trajectory(request, xs, us)
        return result
