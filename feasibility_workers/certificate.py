"""The certificate stage of the TFM: a feasible point of the NLP built in closed form, so that most transitions
need no solve.

The NLP (`feasibility_workers.tfm`) asks for states x_1..x_{N−1} and stance forces u_0..u_{N−1} that satisfy its
constraint rows g (explicit-Euler SRBD defects, stance boxes at the interior nodes, friction pyramids) and the
bounds f_z ≥ 0. Any point that satisfies them is, by the classification rule, a proof of feasibility; the
objective plays no part in the verdict. This module builds one candidate point per profile:

- **CoM and attitude.** A path through nodes r_1..r_{N−1}, θ_1..θ_{N−1} between the request's start and target
  poses; the velocities are the Euler rows' own, v_k = (r_{k+1} − r_k) / dt and ω_k = E(θ_k) (θ_{k+1} − θ_k) / dt,
  so the rows r_{k+1} = r_k + dt v_k and θ_{k+1} = θ_k + dt E⁻¹(θ_k) ω_k hold exactly; r_1 = r_0 and θ_1 = θ_0
  because the start is at rest, and v_N = ω_N = 0 because the target is.
- **Net wrench per interval.** The velocity rows then fix the force sum m (v_{k+1} − v_k)/dt + m g and the
  angular-velocity rows the body torque I (ω_{k+1} − ω_k)/dt + ω_k × I ω_k; rotated to the world frame, that is
  the torque Σ (p_i − r_k) × f_i the three stance feet must produce.
- **Forces.** 6 equations in 9 unknowns per interval: the least-norm solution (the minimiser of the NLP's own
  Σ |f|² for this path); where it leaves a friction pyramid, the least-norm forces plus the internal forces
  between the feet (the 3-dimensional null space) that align each foot's force with the net force in the
  least-squares sense (`_friction_forces`, in closed form), if that has the larger worst pyramid margin; and
  where the pyramids still fail, a small LP over the null space that maximises the worst pyramid margin (HiGHS
  through CasADi's `conic`, `feasibility_workers.lp`). Every way the equality rows hold to round-off.

The candidate is then tested against the NLP's own rows (`TFM.g`, the same CasADi function, the same
lbg/ubg/lbz/ubz and `check_tol`). A point that passes is a witness and the transition is feasible; one that fails
proves nothing and the NLP decides as before. So the certificate can turn a solve into a fast "feasible", never
into "infeasible".

Profiles (`PROFILES`), tried in order. The first three move both along the straight line with one normalised
profile of increments (r_{k+1} = r_k + d_k Δr, θ likewise; Σ d = 1, d_0 = 0) and need no iteration: a sine
velocity profile (smooth, zero at both ends), a triangular one (the lowest peak acceleration for a given
displacement among the profiles that start and end at rest, 4 Δr / T² against the sine's π²/2 Δr / T²), which
matters when friction is what binds, and a hop: one push in the first interval, a coast at constant horizontal
velocity while the body rises and falls on reduced support, one brake in the last interval. Pushing harder on
the ground buys friction, so the hop reaches moves up to 0.45 μ g T² (N = 10) where the triangle stops at
0.25 μ g T²: nearly the refutation stage's bound (feasibility_workers/refutation.py). Its depth (how much of the
weight the coast leaves unsupported) is the least the move needs (`hop_depth`).

Where friction binds, the hop's rise is what the stance boxes stop (their vertical half-size is ~19 mm): in the
dynamic regime the NLP decided 15–27 % of the training steps, ~85 % of them feasible, with moves at 0.45–0.98 of
the friction bound. The last three profiles (`PATH_PROFILES`) find such paths with a small LP
(`Certifier._path_iterates`, HiGHS): "path" chooses the CoM nodes (each axis its own timing, any lift) that
maximise the net force's friction margin under the stance boxes, with the attitude on the sine profile (so the
boxes are linear in the nodes); "tilt" chooses the attitude nodes as well, with the boxes linearised in the
attitude about the previous iterate (up to two iterations, each iterate tested) and the attitude's acceleration
limited by the support, as the NLP's solutions tilt the body to keep the feet in their boxes during the rise;
"torque" (issue 29, second stop) adds the three feet's forces as variables, each in its own pyramid, summing to
the net force and producing the torque the rotational rows demand of the attitude path (linearised about the
iterate, up to two iterations): what "tilt"'s candidates failed on (their forces could not be spread over the
feet within the pyramids). Either way the forces are then distributed over the feet as above and every row is
tested exactly, so a linearisation error can cost a witness, never a verdict. On the regime's requests that
"path" and "tilt" leave, "torque" certifies 105 of the
110 the reference finds feasible (tests/test_certificate.py: the regime's recorded proposals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from feasibility_workers.lp import SparseLP
from feasibility_workers.tfm import CLOSED_FORM, euler_rate_matrix, rotation

N_ROWS = 15
"""Pyramid rows per interval: 4 friction rows and u_z ≥ 0 for each of the three stance feet."""


def profiles(n: int) -> dict[str, np.ndarray]:
    """Normalised increments (N,) of each profile: d_0 = 0 (start at rest), Σ d = 1."""
    k = np.arange(1, n, dtype=float)
    sine = np.sin(np.pi * k / n)
    tri = np.minimum(k, n - k)
    coast = np.ones(n - 1)
    return {name: np.concatenate([[0.0], w / w.sum()]) for name, w in
            (("sine", sine), ("triangle", tri), ("hop", coast))}


PATH_PROFILES = ("path", "tilt", "torque")
"""The profiles whose path comes from an LP (`Certifier._path_iterates`): what the workers try after `CLOSED_FORM`."""

PROFILES = CLOSED_FORM + PATH_PROFILES
"""The witness candidates, in the order they are tried (module docstring)."""

REACH = {"sine": 2 / np.pi ** 2, "triangle": 0.25}
"""The largest move along x or y (in units of μ g T²) the straight-line profiles can make within the net force's
friction pyramid on flat ground: the sine's peak acceleration is π²/2 Δ/T², the triangle's 4 Δ/T². A profile is
not tried for a move beyond REACH_MARGIN × its reach (`Certifier.witness`): where to try, not a verdict. On 522
recorded dynamic-regime requests no sine witness exists beyond 0.45 of the friction bound and no triangle one
beyond 0.55 (the bound is 0.45 μ g T², so these are the reaches), and the pool's requests are mostly beyond both
(median 0.77)."""

REACH_MARGIN = 1.05
"""Room beyond `REACH` for the discretisation (explicit Euler, N intervals) and a vertical move's extra support."""

TORQUE_ONLY_FROM = 0.8
"""Moves (along x or y) beyond this fraction of the friction bound ((N − 1) / (2 N) μ g T², the refutation's
without its tolerance terms) skip "path" and "tilt" and go straight to "torque": where to try, not a verdict.
On recorded dynamic-regime pool requests (E1, 543; chosen there) the same 468 were certified at 4.4 ms per
request against 5.8 ms trying all three; checked on E2 (570): 487 both ways, 4.3 against 5.3 ms. Below, "path"
(one small LP) and "tilt" certify most requests cheaper than "torque"."""

HOP_MARGIN = 1.1
"""The hop pushes this much harder than the move's horizontal push strictly needs (room for the torques)."""


def hop_depth(request, mu: float, n: int, gravity: float) -> float:
    """Share s ∈ [0, 1] of the weight the hop's coast leaves unsupported (s = 0: no hop). The push of the first
    interval accelerates the CoM to the coast velocity, Δ / ((N − 1) dt) per axis; friction gives at most
    μ g S_0 with S_0 = 1 + s (N − 2) / 2 the push's vertical force in units of m g (the vertical velocity it
    starts must be undone by the coast's missing support)."""
    dt = float(request.duration) / n
    move = np.abs(np.asarray(request.com1, float)[:2] - np.asarray(request.com0, float)[:2]).max()
    need = HOP_MARGIN * move / ((n - 1) * dt * dt * max(mu, 1e-9) * gravity)  # S_0 needed
    return float(np.clip((need - 1.0) * 2.0 / (n - 2), 0.0, 1.0))


def hop_heights(depth: float, n: int, dt: float, gravity: float) -> np.ndarray:
    """Height offsets (N − 1,) of the hop at the interior nodes: the vertical velocity the push starts,
    depth · (N − 2) g dt / 2, which the coast's missing support (depth · m g) undoes at depth · g per second;
    it sums to zero, so the offset is zero at both ends."""
    up = np.zeros(n)
    up[1:] = depth * gravity * dt * ((n - 2) / 2 - np.arange(n - 1))
    return dt * np.cumsum(up)[:-1]


NET_ROUND_OFF = 1e-9
"""Slack (units of m g) of the net-force pyramid test before the force LP, so that round-off never skips an LP."""
PATH_SUPPORT = 0.02
"""Least net vertical force (units of m g) the path LP leaves in every interval, so that the stance feet can
always produce the attitude path's torques (a body in free fall has none)."""
PATH_TURN = 120.0
"""Largest angular acceleration (rad/s², per axis of the Euler angles) the path LP gives the body per unit of net
vertical force (m g): the torque the stance feet can produce grows with their load."""
PATH_BOX_MARGIN = 1e-3
"""Room the path LP leaves to the stance boxes (box-normalised units) for the error of their linearisation in
the attitude."""
PATH_TILT_COST = 1e-4
"""Cost of the attitude's second differences against the friction margin in the tilted path's objective."""
PATH_ITERATIONS = 2
"""Most LP solves per request and profile, each with the boxes linearised about the previous solution (the
first: the sine path); each solution is tested, and the first witness ends the search."""
PATH_ROOM = 0.05
"""How far (m, rad) a path node may leave the box spanned by the start and the target, beyond the move itself."""
_DTH = 1e-6
"""Step (rad) of the central differences of R(θ)ᵀ."""


@dataclass
class Witness:
    """A point of the NLP's decision vector that satisfies every constraint row."""

    z: np.ndarray
    """Decision vector (x_1..x_{N−1}, u_0..u_{N−1}) in the NLP's layout."""
    margin: float
    """Smallest slack of the inequality rows at z (scaled units: box coordinates, forces / m g); ≥ −check_tol."""
    violation: float
    """Largest violation of any row or bound at z, as the NLP's g computes it (≤ check_tol)."""
    profile: str
    """Which path profile gave it ("sine", "triangle", "hop")."""
    lp: bool
    """True if the forces needed the null-space LP (least-norm forces left a friction pyramid)."""


class Certifier:
    """Builds and tests witnesses for one TFM (its robot, layout, constraint function and bounds).

    The candidate point, its largest violation and its smallest slack come from one CasADi SX function of
    (p, d), built here once: the construction above written symbolically and composed with the TFM's own g and
    bounds. It is evaluated through CasADi's buffer interface (no per-call conversion): tens of microseconds,
    where the same arithmetic on small numpy arrays costs about a millisecond. Not thread-safe (one per TFM,
    one TFM per thread)."""

    def __init__(self, tfm):
        self.tfm = tfm
        self.n = tfm.cfg.n_intervals
        self.profiles = profiles(self.n)
        self._fric = slice(len(tfm.bounds[0]) - 12 * self.n, len(tfm.bounds[0]))  # the friction rows come last in g
        self._fn = self._build()
        self._p, self._q, self._a = np.zeros(tfm.layout.np), np.zeros(3 * (self.n - 1)), np.zeros(3 * (self.n - 1))
        self._z, self._z_ln = np.zeros(tfm.layout.nz), np.zeros(tfm.layout.nz)
        self._viol, self._slack, self._other = np.zeros(1), np.zeros(1), np.zeros(1)
        self._buf, self._eval = self._fn.buffer()
        for i, a in enumerate((self._p, self._q, self._a)):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate((self._z, self._viol, self._slack, self._other, self._z_ln)):
            self._buf.set_res(i, memoryview(a))
        self._path, self._forces_lp = SparseLP("certificate_path"), SparseLP("certificate_forces")
        self._structures: dict[tuple, _PathLP] = {}  # the path LPs' parts per (mode, μ, dt)

    def _build(self) -> ca.Function:
        """(p, q, a) → (z, violation, slack, other, z_ln): the candidate whose CoM passes through r_0 + q_k and whose
        attitude passes through θ_0 + a_k at the interior nodes k = 1..N−1 (q, a: (N − 1) × 3, row-major), for
        parameters p; the largest violation of any NLP row or bound there, the smallest slack of the inequality
        rows and bounds, and the largest violation of the rows other than the friction rows (where it is within
        check_tol, only the forces need mending), and the same candidate with the least-norm forces throughout.
        The velocities are the Euler rows' (v_k = (r_{k+1} − r_k) / dt, ω_k = E(θ_k) (θ_{k+1} − θ_k) / dt,
        v_N = ω_N = 0), so the state rows hold exactly and q_1 = a_1 = 0 (the start is at rest)."""
        tfm, n = self.tfm, self.n
        cfg, L = tfm.robot.cfg, tfm.layout
        p = ca.SX.sym("p", L.np)
        q, a = ca.SX.sym("q", 3 * (n - 1)), ca.SX.sym("a", 3 * (n - 1))
        x0, xT, T = p[L.p_x0], p[L.p_xT], p[L.p_T]
        feet = [p[L.p_feet][3 * i : 3 * i + 3] for i in range(3)]
        dt = T / n
        mg, inertia = cfg.mass * cfg.gravity, ca.DM(cfg.inertia)
        r = [x0[0:3]] + [x0[0:3] + q[3 * k : 3 * k + 3] for k in range(n - 1)] + [xT[0:3]]
        th = [x0[6:9]] + [x0[6:9] + a[3 * k : 3 * k + 3] for k in range(n - 1)] + [xT[6:9]]
        v = [(r[k + 1] - r[k]) / dt for k in range(n)] + [ca.DM.zeros(3)]
        w = [euler_rate_matrix(th[k], ca) @ (th[k + 1] - th[k]) / dt for k in range(n)] + [ca.DM.zeros(3)]
        states = [ca.vertcat(r[k], v[k], th[k], w[k]) for k in range(1, n)]
        forces, least_norm = [], []
        for k in range(n):
            legs, acc = L.legs(p, k), (v[k + 1] - v[k]) / dt  # the legs' wrench (common.leg_dynamics)
            force = (cfg.mass * acc + ca.DM([0.0, 0.0, mg]) - legs[0:3]) / mg  # Σ u_i
            tau_body = inertia * (w[k + 1] - w[k]) / dt + ca.cross(w[k], inertia * w[k])
            lift = acc + ca.DM([0.0, 0.0, cfg.gravity])
            tau = (rotation(th[k], ca) @ tau_body - legs[3:6] + ca.cross(legs[6:9], lift)) / mg  # Σ (p_i − r_k) × u_i
            levers = [f - r[k] for f in feet]
            least_norm.append(_least_norm_forces(levers, force, tau))
            forces.append(_friction_forces(levers, least_norm[-1], force, p[L.p_mu]))
        z = ca.vertcat(*states, *forces)
        g = tfm._g_fun(z, p)
        lbg, ubg, lbz, ubz = tfm.bounds
        other = np.ones(len(lbg), bool)  # every row but the friction rows
        other[self._fric] = False
        rows = [g[_idx(np.isfinite(ubg) & other)] - ubg[np.isfinite(ubg) & other],
                lbg[np.isfinite(lbg) & other] - g[_idx(np.isfinite(lbg) & other)]]
        over = [g[_idx(np.isfinite(ubg) & ~other)] - ubg[np.isfinite(ubg) & ~other],
                lbg[np.isfinite(lbg) & ~other] - g[_idx(np.isfinite(lbg) & ~other)],
                lbz[np.isfinite(lbz)] - z[_idx(np.isfinite(lbz))], z[_idx(np.isfinite(ubz))] - ubz[np.isfinite(ubz)]]
        ineq = lbg < ubg
        hi, lo = np.isfinite(ubg) & ineq, np.isfinite(lbg) & ineq
        slack = [ubg[hi] - g[_idx(hi)], g[_idx(lo)] - lbg[lo], z[_idx(np.isfinite(lbz))] - lbz[np.isfinite(lbz)]]
        other_max = ca.mmax(ca.vertcat(*rows))
        return ca.Function("certificate", [p, q, a], [z, ca.fmax(other_max, ca.mmax(ca.vertcat(*over))),
                                                      ca.mmin(ca.vertcat(*slack)), other_max,
                                                      ca.vertcat(*states, *least_norm)])

    def _paths(self, request, mu: float, profile: str):
        """The paths of one profile as (q, a) interior nodes (each (N − 1, 3), relative to the start pose; p must
        be loaded): one for a closed-form profile (none for a hop of a move that needs none), one per LP solve
        for a path profile (`_path_iterates`: each re-linearisation gives a new candidate)."""
        if profile in PATH_PROFILES:
            yield from self._path_iterates(request, mu, profile)
            return
        sigma = np.cumsum(self.profiles[profile])[:-1, None]  # progress at the interior nodes 1..N−1
        q = sigma * (np.asarray(request.com1, float) - np.asarray(request.com0, float))
        a = sigma * (np.asarray(request.euler1, float) - np.asarray(request.euler0, float))
        if profile == "hop":
            cfg = self.tfm.robot.cfg
            depth = hop_depth(request, mu, self.n, cfg.gravity)
            if depth == 0.0:
                return  # a move this short needs no hop: the triangle was the better try
            q[:, 2] += hop_heights(depth, self.n, float(request.duration) / self.n, cfg.gravity)
        yield q, a

    def candidate(self, request, mu: float, profile: str = "sine") -> np.ndarray:
        """The candidate point of one profile (`PROFILES`) for a request, untested: the profile's path (a path
        profile's last iterate) and the least-norm forces (neither aligned nor mended), as a decision vector in the
        NLP's layout (`TFM.unpack` splits it). It may leave the friction pyramids, pull on the ground or, for a
        request that only passed the kinematic check, violate any inequality row; the dynamics rows hold to
        round-off (not finite for collinear stance feet). For plans that need a motion without a verdict
        (deploy.export). A profile without a path here falls back to the sine."""
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {list(PROFILES)}, got {profile!r}")
        self._p[:] = self.tfm.parameters(request, mu)
        paths = list(self._paths(request, mu, profile)) or list(self._paths(request, mu, "sine"))
        self._q[:], self._a[:] = paths[-1][0].ravel(), paths[-1][1].ravel()
        self._eval()
        return self._z_ln.copy()

    # ----- the test -----------------------------------------------------------------------------------------
    def witness(self, request, mu: float, profiles: tuple[str, ...] | None = None) -> Witness | None:
        """The first candidate of `profiles` (default `PROFILES`, in that order; a path profile's iterates in
        turn) that satisfies every NLP row within check_tol, or None. Profiles are not tried where they cannot
        or need not help (`REACH`, `TORQUE_ONLY_FROM`)."""
        tol = self.tfm.cfg.check_tol
        self._p[:] = self.tfm.parameters(request, mu)
        move = np.abs(np.asarray(request.com1, float)[:2] - np.asarray(request.com0, float)[:2]).max()
        scale = max(mu, 1e-12) * self.tfm.robot.cfg.gravity * float(request.duration) ** 2
        torque_only = move > TORQUE_ONLY_FROM * (self.n - 1) / (2 * self.n) * scale
        for name in profiles or PROFILES:
            if move > REACH_MARGIN * REACH.get(name, math.inf) * scale or (torque_only and name in ("path", "tilt")):
                continue
            for q, a in self._paths(request, mu, name):
                self._q[:], self._a[:] = q.ravel(), a.ravel()
                w = self._test(request, mu, name, tol)
                if w is not None:
                    return w
        return None

    def _test(self, request, mu: float, name: str, tol: float) -> Witness | None:
        """The loaded path's candidate as a `Witness` (its forces mended by the null-space LP where only the
        friction rows fail), or None."""
        self._eval()
        violation, slack = float(self._viol[0]), float(self._slack[0])
        z, used_lp = self._z.copy(), False
        if not (np.isfinite(violation) and np.all(np.isfinite(z))):
            return None  # collinear stance feet: no torque about their line
        if violation > tol and float(self._other[0]) <= tol:  # only the friction rows (and f_z ≥ 0) fail
            z = self._fix_forces(request, z, mu)
            if z is None:
                return None
            used_lp = True
            violation, slack = self._check(z)
        return Witness(z, slack, max(violation, 0.0), name, used_lp) if violation <= tol else None

    def _check(self, z: np.ndarray) -> tuple[float, float]:
        """(largest violation, smallest inequality slack) of the NLP's rows and bounds at z (the TFM's g)."""
        g = self.tfm.g(z, self._p)
        lbg, ubg, lbz, ubz = self.tfm.bounds
        with np.errstate(invalid="ignore"):
            viol = max(np.max(g - ubg), np.max(lbg - g), np.max(lbz - z), np.max(z - ubz))
            ineq = lbg < ubg
            slack = min(np.min((ubg - g)[ineq]), np.min((g - lbg)[ineq]), np.min((z - lbz)[np.isfinite(lbz)]))
        return float(viol), float(slack)

    def _path_iterates(self, request, mu: float, mode: str):
        """The path profiles (`mode`: "path", "tilt" or "torque"): interior CoM and attitude nodes (each (N − 1, 3),
        relative to the start pose) chosen by a small LP, one pair per LP solve; none once an LP finds no path
        with a non-negative friction margin.

        The LP keeps the net force's rows exact and linearises only the stance boxes in the attitude: its free
        variables are the nodes 2..N−1 (node 1 is the start, at rest) of the CoM r and attitude θ, and t. The net
        force follows from the Euler rows, U_k = (r_{k+2} − 2 r_{k+1} + r_k) / (g dt²) + e_z (r_{N+1} = r_N: the
        target is at rest); it maximises t ≤ μ U_z,k − |U_x,k|, μ U_z,k − |U_y,k| (the friction pyramid of the
        net force: necessary for the feet's; "torque" has the feet's own, which imply it for t ≥ 0), keeps
        U_z,k ≥ PATH_SUPPORT, limits the attitude's second differences to PATH_TURN · U_z,k dt² (the feet can only
        turn a supported body) and keeps the stance boxes,
        linearised about the previous iterate, PATH_BOX_MARGIN inside; up to PATH_ITERATIONS re-linearisations
        (the caller stops at the first iterate that gives a witness). The witness test then checks every row
        exactly (the feet's forces by the null-space LP), so the linearisation can cost a witness, never a
        verdict. "path" keeps the attitude on the sine profile (one LP); "tilt" frees it; "torque" also has the
        feet's forces u_{k,i} as variables, each in its pyramid with margin t, summing to U_k and producing the
        rotational rows' torque (`_torque_rows`), in place of PATH_TURN. What depends only on (mode, μ, dt) is
        built once (`_PathLP`); per request only the bounds, the box rows and the torque rows are."""
        n, p, L = self.n, self._p, self.tfm.layout
        m, tilt = n - 2, mode != "path"
        dt = float(request.duration) / n
        s = self._path_structure(mode, mu, dt)
        x0, xT = p[L.p_x0], p[L.p_xT]
        move = np.concatenate([xT[0:3] - x0[0:3], xT[6:9] - x0[6:9]])  # (6,) CoM, then attitude
        off0 = np.zeros((n + 1, 6))  # node offsets from the start at x = 0: the target's at node N
        off0[n] = move
        legs = p[L.p_legs].reshape(n, 9)
        mg = self.tfm.robot.cfg.mass * self.tfm.robot.cfg.gravity
        shift = -(legs[:, 0:3] / mg).ravel()  # the legs' force in U_k: −ΔF_k / (m g)
        lo_f = np.where(np.isfinite(s.lo0), s.lo0 + s.lo_move @ move + s.lo_legs @ shift, s.lo0)
        hi_f = np.where(np.isfinite(s.hi0), s.hi0 + s.hi_move @ move + s.hi_legs @ shift, s.hi0)
        feet = p[L.p_feet].reshape(3, 3)
        centers, halves = p[L.p_centers].reshape(3, 3), p[L.p_halves].reshape(3, 3)
        scale = p[L.p_rots].reshape(3, 3, 3) / halves[:, :, None]  # box rows over their half-sizes, per foot
        sigma = np.concatenate([[0.0], np.cumsum(self.profiles["sine"])])[:, None]
        nodes = sigma * move  # (N + 1, 6): the first linearisation point, the sine profile
        lbx = np.concatenate([np.repeat(np.minimum(move, 0.0) - np.abs(move) - PATH_ROOM, m), s.lbx_rest])
        ubx = np.concatenate([np.repeat(np.maximum(move, 0.0) + np.abs(move) + PATH_ROOM, m), s.ubx_rest])
        if not tilt:  # the attitude follows the sine profile: the boxes are linear in the CoM nodes, no iteration
            lbx[3 * m : 6 * m] = ubx[3 * m : 6 * m] = nodes[2:n, 3:6].T.ravel()
        steps = np.concatenate([np.zeros((1, 3)), _DTH * np.eye(3), -_DTH * np.eye(3)])  # (7, 3)
        rows, ks = np.zeros((m, 9, s.nx)), np.arange(m)
        for _ in range(PATH_ITERATIONS if tilt else 1):
            # box rows b(r, θ) ≈ b̄ − M̄ (r − r̄) + Σ_c ∂M/∂θ_c (p − r̄) (θ_c − θ̄_c), within ±(1 − margin), at the
            # variable nodes 2..N−1 (k below), feet i, box axes a
            th_bar = x0[6:9] + nodes[2:n, 3:6]  # (N − 2, 3), the linearisation point's attitudes
            r_ts = rotation(th_bar[None] + steps[:, None]).transpose(0, 1, 3, 2)  # (7, N − 2, 3, 3): R(θ̄ ± h)ᵀ
            d_rts = (r_ts[1:4] - r_ts[4:7]) / (2 * _DTH)  # (3, N − 2, 3, 3): ∂Rᵀ/∂θ_c
            rel = feet[None] - (x0[0:3] + nodes[2:n, 0:3])[:, None]  # (N − 2, 3, 3): p_i − r̄_k
            b_bar = np.einsum("iab,kib->kia", scale, np.einsum("kbc,kic->kib", r_ts[0], rel) - centers)
            jac = np.concatenate([-np.einsum("iab,kbc->kiac", scale, r_ts[0]),  # ∂b/∂r
                                  np.einsum("iab,ckbd,kid->kiac", scale, d_rts, rel)], axis=-1)  # ∂b/∂θ
            const = b_bar - np.einsum("kiac,kc->kia", jac, nodes[2:n])
            jac = jac.reshape(m, 9, 6)
            for c in range(6):
                rows[ks, :, c * m + ks] = jac[:, :, c]
            blocks = [s.matrix, rows.reshape(9 * m, s.nx)]
            lo = [lo_f, (-1.0 + PATH_BOX_MARGIN - const).ravel()]
            hi = [hi_f, (1.0 - PATH_BOX_MARGIN - const).ravel()]
            if mode == "torque":
                a, b = self._torque_rows(nodes, s, off0, dt)
                blocks.append(a)
                lo.append(b)
                hi.append(b)
            sol = self._path(np.vstack(blocks), s.pattern, g=s.cost, lba=np.concatenate(lo), uba=np.concatenate(hi),
                             lbx=lbx, ubx=ubx)
            x = sol.x
            if not (self._path.succeeded() and np.all(np.isfinite(x)) and x[s.ti] >= 0.0):
                return
            nodes = off0 + (s.sel @ x).T
            yield nodes[1:n, 0:3], nodes[1:n, 3:6]

    def _path_structure(self, mode: str, mu: float, dt: float) -> "_PathLP":
        """The cached `_PathLP` of (mode, μ, dt)."""
        key = (mode, float(mu), float(dt))
        s = self._structures.get(key)
        if s is None:
            if len(self._structures) >= 16:
                self._structures.pop(next(iter(self._structures)))
            s = self._structures[key] = _PathLP(self.n, mode, mu, dt, self.tfm.robot.cfg.gravity)
        return s

    def _torque_rows(self, nodes, s: "_PathLP", off0, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The "torque" profile's rotational rows (3N, nx) and their values (3N,), linearised about the iterate
        `nodes`: per interval k, Σ_i (p_i − r̄_k) × u_{k,i} = R(θ̄_k) (I α_k + ω̄_k × I ω̄_k) / (m g), with
        ω_k = E(θ̄_k) (θ_{k+1} − θ_k) / dt (ω_N = 0: the target is at rest) and α_k = (ω_{k+1} − ω_k) / dt linear
        in the attitude nodes."""
        n, p, L, cfg = self.n, self._p, self.tfm.layout, self.tfm.robot.cfg
        x0, feet = p[L.p_x0], p[L.p_feet].reshape(3, 3)
        inertia, mg = np.asarray(cfg.inertia, float), cfg.mass * cfg.gravity
        th = x0[6:9] + nodes[:, 3:6]  # (N + 1, 3)
        rate = euler_rate_matrix(th[:n])  # (N, 3, 3)
        att = s.sel[3:6].transpose(1, 0, 2)  # (N + 1, 3, nx): θ_j − θ_0 = off0 + att @ x

        def omega(change):  # ω_0..ω_N (the last 0) for attitude increments (N, 3, ...) between the nodes
            w = np.einsum("kab,kb...->ka...", rate, change) / dt
            return np.concatenate([w, np.zeros((1, *w.shape[1:]))])

        w_lin, w_off = omega(att[1:] - att[:-1]), omega(off0[1:, 3:6] - off0[:-1, 3:6])
        w_bar = omega(nodes[1:, 3:6] - nodes[:-1, 3:6])[:n]
        levers = _skew(feet[None] - (x0[0:3] + nodes[:n, 0:3])[:, None])  # (N, 3, 3, 3): [k, i] S(p_i − r̄_k)
        arm = np.zeros((n, 3, n, 9))  # Σ_i (p_i − r̄_k) × u_{k,i}, over the force columns
        arm[np.arange(n), :, np.arange(n), :] = levers.transpose(0, 2, 1, 3).reshape(n, 3, 9)
        acc_lin = inertia[:, None] * (w_lin[1:] - w_lin[:-1]) / dt  # (N, 3, nx)
        acc_off = inertia * (w_off[1:] - w_off[:-1]) / dt + np.cross(w_bar, inertia * w_bar)
        a = -np.einsum("kab,kbx->kax", rotation(th[:n]), acc_lin) / mg
        a[:, :, s.fi :] += arm.reshape(n, 3, 9 * n)
        # the legs' torque τ0 − S × (r̈ + g e_z) (common.leg_dynamics), r̈ the iterate's
        legs = p[L.p_legs].reshape(n, 9)
        v = np.concatenate([np.diff(nodes[:, 0:3], axis=0) / dt, np.zeros((1, 3))])
        lift = np.diff(v, axis=0) / dt + [0.0, 0.0, cfg.gravity]
        b = np.einsum("kab,kb->ka", rotation(th[:n]), acc_off) - legs[:, 3:6] + np.cross(legs[:, 6:9], lift)
        return a.reshape(3 * n, s.nx), (b / mg).ravel()

    def _fix_forces(self, request, z: np.ndarray, mu: float) -> np.ndarray | None:
        """z with the forces of every interval that leaves a pyramid replaced by the null-space LP's, or None. An
        interval whose net force leaves the pyramid (μ U_z < |U_x| or |U_y|, or U_z < 0) has no such forces
        (the feet's pyramids sum to the net force's), so none is then tried."""
        L, n = self.tfm.layout, self.n
        xs, us = self.tfm.unpack(z, request)
        u = us.reshape(n, 9).copy()
        net = u.reshape(n, 3, 3).sum(axis=1)
        net_margin = np.minimum(mu * net[:, 2] - np.abs(net[:, :2]).max(axis=1), net[:, 2])
        bad = np.flatnonzero(_pyramid_margin(u, mu).min(axis=1) < 0.0)
        if net_margin.min() < -NET_ROUND_OFF or not len(bad):
            return None
        fixed = self._lp_fix(_wrench_matrix(np.asarray(request.stance_feet, float), xs[bad, 0:3]), u[bad], mu)
        if fixed is None:
            return None
        u[bad] = fixed
        return np.concatenate([L.states(z), u.ravel()])

    def _lp_fix(self, a: np.ndarray, u0: np.ndarray, mu: float) -> np.ndarray | None:
        """u0 + N y per interval (a: (K, 6, 9) wrench matrices, u0: (K, 9) forces, N: each null-space basis)
        maximising the worst pyramid margin t over all K (one LP in y ∈ R^{3K}, t), or None if it is still < 0."""
        k = len(u0)
        null = np.linalg.svd(a)[2][:, 6:].transpose(0, 2, 1)  # (K, 9, 3) orthonormal bases of the null spaces
        m = _pyramid_rows(mu)  # margins = m @ u
        # maximise t  s.t.  m (u0 + null y) − t ≥ 0, |y| ≤ 10 (scaled forces never need more than a few m g)
        lhs = np.zeros((N_ROWS * k, 3 * k + 1))
        for j in range(k):
            lhs[N_ROWS * j : N_ROWS * (j + 1), 3 * j : 3 * j + 3] = m @ null[j]
        lhs[:, -1] = -1.0
        pattern = np.zeros(lhs.shape, bool)  # structural: block-diagonal and the t column
        for j in range(k):
            pattern[N_ROWS * j : N_ROWS * (j + 1), 3 * j : 3 * j + 3] = True
        pattern[:, -1] = True
        cost = np.zeros(3 * k + 1)
        cost[-1] = -1.0
        sol = self._forces_lp(lhs, pattern, g=cost, lba=-(u0 @ m.T).ravel(), uba=np.inf,
                              lbx=np.r_[np.full(3 * k, -10.0), -np.inf], ubx=np.r_[np.full(3 * k, 10.0), 1.0])
        y = sol.x
        if not np.all(np.isfinite(y)):
            return None
        u = u0 + np.einsum("kab,kb->ka", null, y[:-1].reshape(k, 3))
        return u if _pyramid_margin(u, mu).min() >= 0.0 else None


class _PathLP:
    """What a path LP (`Certifier._path_iterates`) of one mode needs that depends only on (mode, μ, dt): the
    variable layout, the node selectors, the rows that do not depend on the request (the net force's friction
    and support rows, the attitude's turn and cost rows, and for "torque" the feet's force sums and pyramids)
    and their bounds as affine functions of the move (start → target, CoM and attitude)."""

    def __init__(self, n: int, mode: str, mu: float, dt: float, gravity: float):
        m, torque = n - 2, mode == "torque"
        self.gravity = gravity
        self.ti = 6 * m  # t; the nodes (per coordinate, nodes 2..N−1) come first
        self.fi = self.ti + 1 + 3 * n  # then |θ''| per interval and axis (the tilt's cost), then the feet's forces
        self.nx = nx = self.fi + (9 * n if torque else 0)
        self.sel = np.zeros((6, n + 1, nx))  # node offsets from the start, per coordinate: off0 + sel @ x
        for c in range(6):
            self.sel[c, 2:n, c * m : (c + 1) * m] = np.eye(m)
        D = np.zeros((n, n + 1))  # second differences of the nodes over g dt²: the net force minus e_z
        for k in range(n - 1):
            D[k, k : k + 3] = (1.0, -2.0, 1.0)
        D[n - 1, n - 1 : n + 1] = (1.0, -1.0)
        D /= gravity * dt * dt
        acc = [D @ self.sel[c] for c in range(6)]
        # the rows' bounds are affine in the move (the node offsets at x = 0 are the target's, at node N)
        self.matrix, self.lo0, self.hi0 = self._rows(acc, np.zeros((n, 6)), mu, torque)
        self.lo_move, self.hi_move = np.zeros((len(self.lo0), 6)), np.zeros((len(self.lo0), 6))
        for c in range(6):
            _, lo, hi = self._rows(acc, np.outer(D[:, n], np.eye(6)[c]), mu, torque)
            with np.errstate(invalid="ignore"):
                self.lo_move[:, c] = np.where(np.isfinite(self.lo0), lo - self.lo0, 0.0)
                self.hi_move[:, c] = np.where(np.isfinite(self.hi0), hi - self.hi0, 0.0)
        # and in the legs' force ΔF_k / (m g), which shifts the net force U_k as a constant would
        self.lo_legs, self.hi_legs = np.zeros((len(self.lo0), 3 * n)), np.zeros((len(self.lo0), 3 * n))
        for j in range(3 * n):
            unit = np.zeros((n, 6))
            unit[j // 3, j % 3] = 1.0
            _, lo, hi = self._rows(acc, unit, mu, torque)
            with np.errstate(invalid="ignore"):
                self.lo_legs[:, j] = np.where(np.isfinite(self.lo0), lo - self.lo0, 0.0)
                self.hi_legs[:, j] = np.where(np.isfinite(self.hi0), hi - self.hi0, 0.0)
        self.cost = np.zeros(nx)
        self.cost[self.ti] = -1.0
        self.cost[self.ti + 1 :] = PATH_TILT_COST
        self.lbx_rest = np.concatenate([[-np.inf], np.zeros(3 * n),  # the variables' bounds after the nodes'
                                        np.tile([-np.inf, -np.inf, 0.0], 3 * n if torque else 0)])
        self.ubx_rest = np.concatenate([[1.0], np.full(3 * n, np.inf), np.full(9 * n if torque else 0, np.inf)])
        # the structural pattern of the whole matrix (`SparseLP`): the rows above, then the box rows (node k's
        # six coordinates), then for "torque" the rotational rows (the attitudes of nodes k..k+2, interval k's
        # forces)
        box = np.zeros((m, 9, nx), bool)
        for c in range(6):
            box[np.arange(m), :, c * m + np.arange(m)] = True
        blocks = [self.matrix != 0, box.reshape(9 * m, nx)]
        if torque:
            node_att = self.sel[3:6].any(axis=0)  # (N + 1, nx): node j's attitude columns
            rot = np.zeros((n, 3, nx), bool)
            for k in range(n):
                rot[k] = node_att[k : k + 3].any(axis=0)
                rot[k, :, self.fi + 9 * k : self.fi + 9 * (k + 1)] = True
            blocks.append(rot.reshape(3 * n, nx))
        self.pattern = np.vstack(blocks)

    def _rows(self, acc, acc0, mu: float, torque: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(matrix, lower, upper) of the request-independent rows, for the node offsets' second differences acc0
        (N, 6) at x = 0."""
        n, nx, ti, fi = acc0.shape[0], self.nx, self.ti, self.fi
        tcol = np.zeros(nx)
        tcol[ti] = 1.0
        rows, lo, hi = [], [], []
        uz, uz0 = acc[2], 1.0 + acc0[:, 2]  # U_z = uz0 + uz @ x
        for c in (0, 1) if not torque else ():  # ± U_c − μ U_z + t ≤ 0 (the feet's pyramids imply it for t ≥ 0)
            for sign in (1.0, -1.0):
                rows.append(sign * acc[c] - mu * uz + tcol)
                lo.append(np.full(n, -np.inf))
                hi.append(mu * uz0 - sign * acc0[:, c])
        rows.append(uz)  # U_z ≥ PATH_SUPPORT
        lo.append(PATH_SUPPORT - uz0)
        hi.append(np.full(n, np.inf))
        turn = PATH_TURN / self.gravity
        for j, c in enumerate((3, 4, 5)):  # ± θ''_c − PATH_TURN U_z ≤ 0 and ± θ''_c ≤ s_c
            epi = np.zeros((n, nx))
            epi[:, ti + 1 + j * n : ti + 1 + (j + 1) * n] = np.eye(n)
            for sign in (1.0, -1.0):
                if not torque:  # (with the feet's forces, the torque rows limit the turn)
                    rows.append(sign * acc[c] - turn * uz)
                    lo.append(np.full(n, -np.inf))
                    hi.append(turn * uz0 - sign * acc0[:, c])
                rows.append(sign * acc[c] - epi)
                lo.append(np.full(n, -np.inf))
                hi.append(-sign * acc0[:, c])
        if torque:  # Σ_i u_{k,i} = U_k, and each foot's pyramid with margin t
            force = np.zeros((n, 3, 3, nx))  # [k, i, c]: selects u_{k,i,c}
            for k in range(n):
                for i in range(3):
                    force[k, i, :, fi + 9 * k + 3 * i : fi + 9 * k + 3 * i + 3] = np.eye(3)
            for c in range(3):
                rows.append(force[:, :, c].sum(axis=1) - acc[c])
                lo.append(acc0[:, c] + (c == 2))
                hi.append(acc0[:, c] + (c == 2))
            for c in (0, 1):
                for sign in (1.0, -1.0):
                    rows.append((sign * force[:, :, c] - mu * force[:, :, 2] + tcol).reshape(3 * n, nx))
                    lo.append(np.full(3 * n, -np.inf))
                    hi.append(np.zeros(3 * n))
        return np.vstack(rows), np.concatenate(lo), np.concatenate(hi)


def _pyramid_rows(mu: float) -> np.ndarray:
    """(15, 9): for each foot μ u_z ∓ u_x, μ u_z ∓ u_y and u_z; all ≥ 0 inside the pyramid (u_z ≥ 0 is implied
    by the others only for μ > 0)."""
    m = np.zeros((N_ROWS, 9))
    for i in range(3):
        x, y, z = 3 * i, 3 * i + 1, 3 * i + 2
        for j, (col, sign) in enumerate(((x, -1), (x, 1), (y, -1), (y, 1))):
            m[4 * i + j, col], m[4 * i + j, z] = sign, mu
        m[12 + i, z] = 1.0
    return m


def _pyramid_margin(u: np.ndarray, mu: float) -> np.ndarray:
    """(..., 15) margins of the friction pyramids and of u_z ≥ 0 for scaled forces (..., 9)."""
    return u @ _pyramid_rows(mu).T


def _idx(mask: np.ndarray) -> list[int]:
    return np.flatnonzero(mask).tolist()


def _least_norm_forces(q: list, force, tau):
    """The least-norm scaled forces (u_1, u_2, u_3) with Σ u_i = force and Σ q_i × u_i = tau (q_i: foot i
    relative to the CoM). With q_i = q̄ + e_i (Σ e_i = 0) the torque about the feet's centroid is
    tau' = tau − q̄ × force, and u_i = force / 3 − e_i × λ with M λ = tau', M = Σ (|e_i|² I − e_i e_iᵀ), lies
    in the range of the wrench matrix's transpose, so it is the least-norm solution of those 6 equations. M is
    singular only for collinear feet (no torque about their line): then the result is not finite."""
    qbar = (q[0] + q[1] + q[2]) / 3
    e = [qi - qbar for qi in q]
    m = sum(ca.dot(ei, ei) * ca.DM.eye(3) - ei @ ei.T for ei in e)
    lam = _solve3(m, tau - ca.cross(qbar, force))
    return ca.vertcat(*[force / 3 - ca.cross(ei, lam) for ei in e])


def _friction_forces(q: list, u, force, mu):
    """The scaled forces of one interval in the candidate: the least-norm ones u (`_least_norm_forces`, for the
    net force `force`), unless they leave a friction pyramid and the aligned ones have a larger worst pyramid
    margin. Aligned: u plus the internal forces (along the lines between the feet: no net force, no torque) that
    bring each foot's force closest, in the least-squares sense, to the net force's direction (u_i,xy ≈ c u_i,z,
    c = U_xy / U_z); a foot force parallel to the net force is inside its pyramid whenever the net force is
    inside the net pyramid. Of 2,782 closed-form candidates of recorded dynamic-regime requests whose least-norm
    forces failed only the pyramids, the null-space LP mended 818; the aligned forces fit 782 of those, and none
    of the others. Both satisfy the same wrench rows, so the choice changes no row but the pyramids'."""
    c = ca.vertcat(force[0], force[1]) / force[2]
    basis = [(0, 1), (1, 2), (2, 0)]  # internal force y_j (q_a − q_b) on foot a, its opposite on foot b
    cols = []
    for a, b in basis:
        col = [ca.DM.zeros(3)] * 3
        col[a], col[b] = q[a] - q[b], q[b] - q[a]
        cols.append(ca.vertcat(*col))
    null = ca.horzcat(*cols)  # (9, 3)
    proj = ca.SX.zeros(6, 9)  # u_i,xy − c u_i,z per foot
    for i in range(3):
        proj[2 * i, 3 * i], proj[2 * i, 3 * i + 2] = 1.0, -c[0]
        proj[2 * i + 1, 3 * i + 1], proj[2 * i + 1, 3 * i + 2] = 1.0, -c[1]
    a_mat = proj @ null
    y = _solve3(a_mat.T @ a_mat, -(a_mat.T @ (proj @ u)))
    aligned = u + null @ y
    worst = [ca.mmin(_pyramid_margins(v, mu)) for v in (u, aligned)]
    finite = [ca.logic_and(y[j] == y[j], ca.fabs(y[j]) < 1e30) for j in range(3)]  # fmin drops NaNs: test y
    better = ca.logic_and(ca.logic_and(worst[0] < 0, worst[1] > worst[0]),
                          ca.logic_and(force[2] > 0, ca.logic_and(finite[0], ca.logic_and(finite[1], finite[2]))))
    return ca.if_else(better, aligned, u)


def _pyramid_margins(u, mu):
    """The 15 pyramid margins (μ u_z ∓ u_x, μ u_z ∓ u_y, u_z per foot) of scaled forces u (9,), symbolic."""
    rows = []
    for i in range(3):
        x, y, z = u[3 * i], u[3 * i + 1], u[3 * i + 2]
        rows += [mu * z - x, mu * z + x, mu * z - y, mu * z + y, z]
    return ca.vertcat(*rows)


def _solve3(m, rhs):
    """m⁻¹ rhs for a symmetric 3 × 3 m by its adjugate (not finite where m is singular)."""
    rows = [m[0, :].T, m[1, :].T, m[2, :].T]
    cols = [ca.cross(rows[1], rows[2]), ca.cross(rows[2], rows[0]), ca.cross(rows[0], rows[1])]  # adj(m) (m = mᵀ)
    return (cols[0] * rhs[0] + cols[1] * rhs[1] + cols[2] * rhs[2]) / ca.dot(rows[0], cols[0])


def _skew(a: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3, 3) with S(a) b = a × b."""
    z = np.zeros(a.shape[:-1])
    return np.stack([
        np.stack([z, -a[..., 2], a[..., 1]], -1),
        np.stack([a[..., 2], z, -a[..., 0]], -1),
        np.stack([-a[..., 1], a[..., 0], z], -1),
    ], -2)


def _wrench_matrix(feet: np.ndarray, r: np.ndarray) -> np.ndarray:
    """A (K, 6, 9) with A u = (Σ u_i, Σ (p_i − r_k) × u_i) for scaled forces u = (u_1, u_2, u_3)."""
    top = np.broadcast_to(np.tile(np.eye(3), (1, 3)), (r.shape[0], 3, 9))
    bottom = np.concatenate([_skew(feet[i] - r) for i in range(3)], axis=-1)
    return np.concatenate([top, bottom], axis=1)
