"""The certificate stage of the TFM: a feasible point of the NLP built in closed form, so that most transitions
need no solve.

The NLP (`feasibility_workers.tfm`) asks for states x_1..x_{N−1} and stance forces u_0..u_{N−1} that satisfy its
constraint rows g (explicit-Euler SRBD defects, stance boxes at the interior nodes, friction pyramids) and the
bounds f_z ≥ 0. Any point that satisfies them is, by the classification rule, a proof of feasibility; the
objective plays no part in the verdict. This module builds one candidate point per profile without iterating:

- **CoM and attitude.** Both move along the straight line from start to target with one normalised profile of
  increments d_1..d_{N−1} (Σ d = 1): r_{k+1} = r_k + d_k Δr, θ_{k+1} = θ_k + d_k Δθ. With v_k = d_k Δr / dt and
  ω_k = E(θ_k) d_k Δθ / dt the Euler rows r_{k+1} = r_k + dt v_k and θ_{k+1} = θ_k + dt E⁻¹(θ_k) ω_k hold
  exactly; d_0 = 0 because the start is at rest (r_1 = r_0, θ_1 = θ_0) and v_N = ω_N = 0 because the target is.
- **Net wrench per interval.** The velocity rows then fix the force sum m (v_{k+1} − v_k)/dt + m g and the
  angular-velocity rows the body torque I (ω_{k+1} − ω_k)/dt + ω_k × I ω_k; rotated to the world frame, that is
  the torque Σ (p_i − r_k) × f_i the three stance feet must produce.
- **Forces.** 6 equations in 9 unknowns per interval: the least-norm solution (the minimiser of the NLP's own
  Σ |f|² for this path), and where it leaves a friction pyramid, a small LP over the 3-dimensional null space
  that maximises the worst pyramid margin (HiGHS through CasADi's `conic`, no new dependency). Either way the
  equality rows hold to round-off.

The candidate is then tested against the NLP's own rows (`TFM.g`, the same CasADi function, the same
lbg/ubg/lbz/ubz and `check_tol`). A point that passes is a witness and the transition is feasible; one that fails
proves nothing and the NLP decides as before. So the certificate can turn a solve into a fast "feasible", never
into "infeasible".

Profiles, tried in order: a sine velocity profile (smooth, zero at both ends), a
triangular one (the lowest peak acceleration for a given displacement among the profiles that start and end at
rest, 4 Δr / T² against the sine's π²/2 Δr / T²), which matters when friction is what binds, and a hop: one push
in the first interval, a coast at constant horizontal velocity while the body rises and falls on reduced support,
one brake in the last interval. Pushing harder on the ground buys friction, so the hop reaches moves up to 0.45
μ g T² (N = 10) where the triangle stops at 0.25 μ g T²: nearly the refutation stage's bound
(feasibility_workers/refutation.py), so with friction binding few requests are left between the two stages. Its
depth (how much of the weight the coast leaves unsupported) is the least the move needs (`hop_depth`), and the
stance boxes along the hop are tested like every other row.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from feasibility_workers.tfm import euler_rate_matrix, rotation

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
        lbg, ubg, lbz, _ = tfm.bounds
        self._fric = slice(len(lbg) - 12 * self.n, len(lbg))  # the friction rows come last in g
        self._fn = self._build()
        self._p = np.zeros(tfm.layout.np)
        self._d = np.zeros(self.n)
        self._s = np.zeros(1)
        self._z = np.zeros(tfm.layout.nz)
        self._viol, self._slack = np.zeros(1), np.zeros(1)
        self._buf, self._eval = self._fn.buffer()
        for i, a in enumerate((self._p, self._d, self._s)):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate((self._z, self._viol, self._slack)):
            self._buf.set_res(i, memoryview(a))
        self._lp = None  # built on first use

    def _build(self) -> ca.Function:
        """(p, d, s) → (z, violation, slack): the candidate of profile d (N,) with hop depth s (0: none) for
        parameters p, the largest violation of any NLP row or bound there, and the smallest slack of the
        inequality rows and bounds."""
        tfm, n = self.tfm, self.n
        cfg, L = tfm.robot.cfg, tfm.layout
        p = ca.SX.sym("p", L.np)
        d = ca.SX.sym("d", n)
        s = ca.SX.sym("s")
        x0, xT, T = p[L.p_x0], p[L.p_xT], p[L.p_T]
        feet = [p[L.p_feet][3 * i : 3 * i + 3] for i in range(3)]
        dt = T / n
        mg, inertia = cfg.mass * cfg.gravity, ca.DM(cfg.inertia)
        dr, dth = xT[0:3] - x0[0:3], xT[6:9] - x0[6:9]
        # nodes k = 0..N along the straight line; increment d_k leaves node k (d_N = 0: the target is at rest)
        c, r, th = 0, [], []
        for k in range(n + 1):
            r.append(x0[0:3] + c * dr if k < n else xT[0:3])
            th.append(x0[6:9] + c * dth if k < n else xT[6:9])
            if k < n:
                c = c + d[k]
        dk = [d[k] for k in range(n)] + [0]
        # the hop: a vertical velocity offset that the push starts, the coast's missing support s m g undoes at
        # g s per second, and the brake stops; it sums to zero, so the height offset h is zero at both ends
        up = [0.0, s * (n - 2) * cfg.gravity * dt / 2] + [0.0] * (n - 1)
        for k in range(2, n):
            up[k] = up[k - 1] - s * cfg.gravity * dt
        h = [0.0]
        for k in range(n):
            h.append(h[k] + dt * up[k])
        r = [r[k] + ca.vertcat(0, 0, h[k]) if 0 < k < n else r[k] for k in range(n + 1)]
        v = [dk[k] * dr / dt + ca.vertcat(0, 0, up[k]) for k in range(n + 1)]
        w = [euler_rate_matrix(th[k], ca) @ (dk[k] * dth) / dt for k in range(n + 1)]
        states = [ca.vertcat(r[k], v[k], th[k], w[k]) for k in range(1, n)]
        forces = []
        for k in range(n):
            force = (cfg.mass * (v[k + 1] - v[k]) / dt + ca.DM([0.0, 0.0, mg])) / mg  # Σ u_i
            tau_body = inertia * (w[k + 1] - w[k]) / dt + ca.cross(w[k], inertia * w[k])
            tau = rotation(th[k], ca) @ tau_body / mg  # Σ (p_i − r_k) × u_i, world frame
            forces.append(_least_norm_forces([f - r[k] for f in feet], force, tau))
        z = ca.vertcat(*states, *forces)
        g = tfm._g_fun(z, p)
        lbg, ubg, lbz, ubz = tfm.bounds
        over = [g[_idx(np.isfinite(ubg))] - ubg[np.isfinite(ubg)], lbg[np.isfinite(lbg)] - g[_idx(np.isfinite(lbg))],
                lbz[np.isfinite(lbz)] - z[_idx(np.isfinite(lbz))], z[_idx(np.isfinite(ubz))] - ubz[np.isfinite(ubz)]]
        ineq = lbg < ubg
        hi, lo = np.isfinite(ubg) & ineq, np.isfinite(lbg) & ineq
        slack = [ubg[hi] - g[_idx(hi)], g[_idx(lo)] - lbg[lo], z[_idx(np.isfinite(lbz))] - lbz[np.isfinite(lbz)]]
        return ca.Function("certificate", [p, d, s], [z, ca.mmax(ca.vertcat(*over)), ca.mmin(ca.vertcat(*slack))])

    def candidate(self, request, mu: float, profile: str = "sine") -> np.ndarray:
        """The candidate point of one profile (`profiles`) for a request, untested and without the LP: the straight
        line with that profile and the least-norm forces, as a decision vector in the NLP's layout
        (`TFM.unpack` splits it). It may leave the friction pyramids, pull on the ground or, for a request that
        only passed the kinematic check, violate any inequality row; the dynamics rows hold to round-off (not
        finite for collinear stance feet). For plans that need a motion without a verdict (deploy.export)."""
        if profile not in self.profiles:
            raise ValueError(f"profile must be one of {sorted(self.profiles)}, got {profile!r}")
        self._p[:] = self.tfm.parameters(request, mu)
        self._d[:] = self.profiles[profile]
        self._s[0] = hop_depth(request, mu, self.n, self.tfm.robot.cfg.gravity) if profile == "hop" else 0.0
        self._eval()
        return self._z.copy()

    # ----- the test -----------------------------------------------------------------------------------------
    def witness(self, request, mu: float) -> Witness | None:
        """The first candidate that satisfies every NLP row within check_tol, or None."""
        tfm = self.tfm
        tol = tfm.cfg.check_tol
        self._p[:] = tfm.parameters(request, mu)
        for name, d in self.profiles.items():
            self._d[:] = d
            self._s[0] = hop_depth(request, mu, self.n, tfm.robot.cfg.gravity) if name == "hop" else 0.0
            if name == "hop" and self._s[0] == 0.0:
                continue  # a move this short needs no hop: the triangle was the better try
            self._eval()
            violation, slack = float(self._viol[0]), float(self._slack[0])
            z, used_lp = self._z.copy(), False
            if not (np.isfinite(violation) and np.all(np.isfinite(z))):
                continue  # collinear stance feet: no torque about their line
            if violation > tol and self._only_friction(z, tol):
                z = self._fix_forces(request, z, mu)
                if z is None:
                    continue
                used_lp = True
                violation, slack = self._check(z)
            if violation <= tol:
                return Witness(z, slack, max(violation, 0.0), name, used_lp)
        return None

    def _check(self, z: np.ndarray) -> tuple[float, float]:
        """(largest violation, smallest inequality slack) of the NLP's rows and bounds at z (the TFM's g)."""
        g = self.tfm.g(z, self._p)
        lbg, ubg, lbz, ubz = self.tfm.bounds
        with np.errstate(invalid="ignore"):
            viol = max(np.max(g - ubg), np.max(lbg - g), np.max(lbz - z), np.max(z - ubz))
            ineq = lbg < ubg
            slack = min(np.min((ubg - g)[ineq]), np.min((g - lbg)[ineq]), np.min((z - lbz)[np.isfinite(lbz)]))
        return float(viol), float(slack)

    def _only_friction(self, z: np.ndarray, tol: float) -> bool:
        """True if every row but the friction rows and f_z ≥ 0 holds (so only the forces need mending)."""
        g = self.tfm.g(z, self._p)
        lbg, ubg, _, _ = self.tfm.bounds
        other = np.ones(len(g), bool)
        other[self._fric] = False
        return bool(np.all(np.isfinite(z)) and np.all(g[other] <= ubg[other] + tol)
                    and np.all(g[other] >= lbg[other] - tol))

    def _fix_forces(self, request, z: np.ndarray, mu: float) -> np.ndarray | None:
        """z with the forces of every interval that leaves a pyramid replaced by the null-space LP's."""
        L, n = self.tfm.layout, self.n
        xs, us = self.tfm.unpack(z, request)
        u = us.reshape(n, 9).copy()
        a = _wrench_matrix(np.asarray(request.stance_feet, float), xs[:-1, 0:3])
        for k in np.flatnonzero(_pyramid_margin(u, mu).min(axis=1) < 0.0):
            fixed = self._lp_fix(a[k], u[k], mu)
            if fixed is None:
                return None
            u[k] = fixed
        return np.concatenate([L.states(z), u.ravel()])

    def _lp_fix(self, a: np.ndarray, u0: np.ndarray, mu: float) -> np.ndarray | None:
        """u0 + N y maximising the worst pyramid margin t (LP in y ∈ R³, t), or None if that is still < 0."""
        _, _, vt = np.linalg.svd(a)
        null = vt[6:].T  # (9, 3) orthonormal basis of A's null space
        m = _pyramid_rows(mu)  # margins = m @ u
        # maximise t  s.t.  m (u0 + null y) − t ≥ 0, |y| ≤ 10 (scaled forces never need more than a few m g)
        lhs = np.hstack([m @ null, -np.ones((N_ROWS, 1))])
        if self._lp is None:
            self._lp = ca.conic("certificate_lp", "highs", {"a": ca.Sparsity.dense(N_ROWS, 4)},
                                {"highs": {"output_flag": False}, "error_on_fail": False})
        sol = self._lp(g=np.array([0, 0, 0, -1.0]), a=lhs, lba=-m @ u0, uba=np.inf,
                       lbx=[-10, -10, -10, -np.inf], ubx=[10, 10, 10, 1.0])
        y = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(y)):
            return None
        u = u0 + null @ y[:3]
        return u if _pyramid_margin(u, mu).min() >= 0.0 else None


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
    rhs = tau - ca.cross(qbar, force)
    rows = [m[0, :].T, m[1, :].T, m[2, :].T]
    cols = [ca.cross(rows[1], rows[2]), ca.cross(rows[2], rows[0]), ca.cross(rows[0], rows[1])]  # adj(M) (M = Mᵀ)
    lam = (cols[0] * rhs[0] + cols[1] * rhs[1] + cols[2] * rhs[2]) / ca.dot(rows[0], cols[0])
    return ca.vertcat(*[force / 3 - ca.cross(ei, lam) for ei in e])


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
