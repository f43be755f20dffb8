"""The hop bound: a refutation that includes the stance boxes, for moves the friction bound alone cannot refute.

Where friction binds (the dynamic regime), a move near the friction bound (`feasibility_workers.refutation`)
needs the body to hop: pushing harder on the ground buys friction, and a rest-to-rest step that pushes harder than
its weight at the ends must coast on less in between, so the CoM rises and falls (~18 mm at T = 0.12 s for the
largest moves). The stance boxes stop that rise: each stance foot must stay within its box's ~40 mm height in
the body frame. The NLP proves the resulting infeasibility only by running to its iteration cap (~60 ms); this
stage proves it with a small LP, and like the other stages cannot change a verdict: it says "infeasible" only when
no point satisfies the NLP's rows within `check_tol`.

**The relaxation.** Keep the NLP's translational rows (explicit Euler of r and v, rest to rest), the friction
pyramids and f_z ≥ 0, each within ε = check_tol, summed per interval to the net force U_k = Σ_i u_{k,i}
(|U^x| ≤ μ U^z + 3ε, |U^y| ≤ μ U^z + 3ε, U^z ≥ −3ε: implied by the feet's rows), and of the stance boxes only
what holds for every attitude: the box's z row, leg_rot's z row being e_z, reads e·(p_i − r_k) ∈ [lo_i, hi_i]
for the body's z axis e = R(θ_k) e_z, the same unit vector for all three feet (lo, hi: the box's height
interval, widened by ε). Drop the rotational rows, and let e be any unit vector at every node. Every point of the
NLP maps into this set, so if it is empty the request is infeasible.

**The ceiling.** `support_height` bounds r_z over all (e, r) with the three z rows and r_xy in a rectangle
q ± w, by branch and bound over e: interval arithmetic on cells of (e_x, e_y), each hemisphere; a cell whose e
no σ = e·r can fit is dropped (σ ∈ [max_i(e·p_i − hi_i), min_i(e·p_i − lo_i)], and e_z r_z = σ − e_xy·r_xy).
Every e more than asin(max(hi_i − lo_j) / W) from the feet plane's normal is inconsistent (W: the feet
triangle's smallest altitude), so the search starts within that cap. The rectangle is where the CoM can be at
all: `excursion` bounds how far the translational and friction rows let any node stray from the segment between
the end positions (μ g T² / 4, 5.3 mm in the dynamic regime). The ceiling bounds every interior node's height.

**The LP and its proof.** Minimise t ≥ 0 subject to the rows above, the friction and support rows widened by t
(the Euler rows, the ceiling and the a-priori variable bounds exact). The request is refuted iff t* > 0, and
"t* > 0" is not taken from HiGHS: the LP's multipliers λ give, for every x in the variable box,
t ≥ min_box (c + Aᵀλ)·x − λ⁺·uba + λ⁻·lba (weak duality, valid for any λ), evaluated in numpy. So a solver
error can cost a refutation, never a verdict.

In the dynamic regime this refutes ~70 % of the requests the NLP would reject after running to its cap
(tests/test_hop.py). The relaxation is derived for massless legs: a request with a leg wrench
(common.leg_dynamics) is never refuted here and goes to the NLP. It runs only on moves beyond half the friction
bound (`FROM_REACH`), so never at the default
robot.
"""

from __future__ import annotations

import math

import numpy as np

from feasibility_workers.lp import SparseLP
from feasibility_workers.refutation import friction_reach
from feasibility_workers.tfm import stance_boxes

HEIGHT_LEVELS = 5
"""Bisections of the attitude cells in `support_height` after the first 8 × 8 grid per hemisphere: cells end
~1e-3 wide in e, a ceiling at most ~0.1 mm above the true one (0.06 mm median on recorded requests; 7 levels:
0.01 mm, the same refutations, 30 % more time)."""

FROM_REACH = 0.5
"""The stage runs only on moves (along x or y) beyond this fraction of the friction bound
(`feasibility_workers.refutation.friction_reach`); shorter ones need no hop (the certificate's triangle profile
moves 0.55 of the bound with no vertical motion). Where to run, not a verdict: in the dynamic regime every
request it refuted moved ≥ 0.67 of the bound (112 of 900 pool requests), and at the default robot (bound
~0.35 m) it never runs."""

PREFIX = "box-limited hop"
"""How the stage's messages start: its rejections share Stage.REFUTATION with the friction bound's
(`bench.tfm` and `bench.stages` count them apart by it)."""

REFUTE_MIN = 1e-9
"""The proven lower bound on t* that refutes (in the rows' units: m, m/s, m g); far above numpy's round-off on
this LP, far below the bounds that refute (1e-4 to 0.24, median 2e-3, on 112 refuted requests; the others prove
≤ 0)."""


def excursion(duration: float, mu: float, n: int, gravity: float, tol: float) -> float:
    """How far (m) any point of the NLP's translational, friction and f_z rows (within `tol`) lets a CoM node stray
    along x or y from the nearer end position: |v_k| ≤ dt g (μ S / 2 + 3 N tol) + N tol, S = Σ U^z ≤ N + N tol /
    (g dt) being fixed by the rest-to-rest vertical rows, and node k is min(k, N − k) Euler steps from an end."""
    dt = duration / n
    s_total = n + n * tol / (gravity * dt)
    speed = dt * gravity * (mu * s_total / 2 + 3 * n * tol) + n * tol
    return (n / 2) * (dt * speed + tol) * (1 + 1e-9) + 1e-12


def _dot(a, b, c, d):
    """Interval of a·d_x + b·d_y + c·d_z over cells (a, b, c: (lo, hi) arrays of shape (M,)) for vectors d (K, 3):
    (lo, hi), each (M, K)."""
    lo = hi = 0.0
    for (xl, xh), dj in zip((a, b, c), d.T):
        p, q = xl[:, None] * dj[None], xh[:, None] * dj[None]
        lo, hi = lo + np.minimum(p, q), hi + np.maximum(p, q)
    return lo, hi


def support_height(feet, lo, hi, centre, half, levels: int = HEIGHT_LEVELS) -> float | None:
    """An upper bound on the CoM height r_z over every unit vector e (the body's z axis) and every r with
    e·(p_i − r) ∈ [lo_i, hi_i] for the three feet p_i (rows of `feet`) and |r_xy − centre| ≤ half per axis; None
    when no bound can be proven (a degenerate feet triangle, an attitude near the horizontal; the caller then
    refutes nothing)."""
    feet, lo, hi, w = (np.asarray(a, float) for a in (feet, lo, hi, half))
    p = feet - np.array([centre[0], centre[1], 0.0])
    pairs = [(i, j) for i in range(3) for j in range(3) if i != j]
    diff = np.array([p[i] - p[j] for i, j in pairs])
    room = np.array([hi[i] - lo[j] for i, j in pairs])  # consistency: e·(p_i − p_j) ≤ hi_i − lo_j
    normal = np.cross(p[1] - p[0], p[2] - p[0])
    width = np.linalg.norm(normal) / max(np.linalg.norm(diff, axis=1).max(), 1e-12)  # smallest altitude
    if not width > room.max() > 0:
        return None
    normal /= np.linalg.norm(normal) * np.sign(normal[2] or 1.0)
    reach = 2 * math.sin(math.asin(room.max() / width) / 2) + 1e-9  # |e ∓ n| for every consistent e
    if normal[2] - reach <= 0.1:
        return None  # the cap could touch the horizontal: no height bound there
    g = 8
    grid = (np.arange(g) + 0.5) / g * 2 - 1
    ga, gb = (m.ravel() * reach for m in np.meshgrid(grid, grid))
    ca_ = np.concatenate([normal[0] + ga, -normal[0] + ga])
    cb = np.concatenate([normal[1] + gb, -normal[1] + gb])
    s = np.repeat([1.0, -1.0], g * g)
    h = reach / g
    best = -math.inf  # the highest r_z reached at a consistent cell centre: cells bounded below it cannot matter
    for level in range(levels + 1):
        ub, value = _cells(ca_, cb, s, h, p, diff, room, lo, hi, w)
        best = max(best, value)
        keep = ub >= best
        if not keep.any():
            return None
        if level == levels:
            return float(ub[keep].max())
        ca_, cb, s, h = ca_[keep], cb[keep], s[keep], h / 2
        ca_ = np.concatenate([ca_ - h, ca_ + h, ca_ - h, ca_ + h])
        cb = np.concatenate([cb - h, cb - h, cb + h, cb + h])
        s = np.tile(s, 4)


def _cells(ca_, cb, s, h, p, diff, room, lo, hi, w):
    """For attitude cells (centres (ca_, cb) of (e_x, e_y), half-width h, hemisphere s = sign e_z): an upper
    bound of r_z on each (−inf where no e of the cell is consistent, +inf where it cannot be bounded), and the
    highest r_z reached at a consistent cell centre (−inf if none). With σ = e·r and r' = r_xy − centre,
    e_z r_z = σ − e_xy·r', and σ ∈ [max_i(e·p_i − hi_i), min_i(e·p_i − lo_i)]."""
    a, b = (ca_ - h, ca_ + h), (cb - h, cb + h)
    sq = [np.where(x[0] * x[1] <= 0, 0.0, np.minimum(x[0] ** 2, x[1] ** 2)) for x in (a, b)]
    sq_hi = [np.maximum(x[0] ** 2, x[1] ** 2) for x in (a, b)]
    c2_hi, c2_lo = 1 - sq[0] - sq[1], np.maximum(1 - sq_hi[0] - sq_hi[1], 0.0)
    real = c2_hi >= 0
    c_small, c_big = np.sqrt(c2_lo), np.sqrt(np.maximum(c2_hi, 0.0))
    c = (np.where(s > 0, c_small, -c_big), np.where(s > 0, c_big, -c_small))
    dlo, _ = _dot(a, b, c, diff)
    real &= ~np.any(dlo > room[None], axis=1)
    plo, phi = _dot(a, b, c, p)
    spread = np.maximum(-a[0], a[1]) * w[0] + np.maximum(-b[0], b[1]) * w[1]  # ≥ |e_xy·r'| on the cell
    top = np.min(phi - lo[None], axis=1) + spread  # ≥ σ − e_xy·r'
    bottom = np.max(plo - hi[None], axis=1) - spread  # ≤ σ − e_xy·r'
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(top >= 0, top / c[0], top / c[1])  # e_z > 0: r_z ≤ top / e_z
        down = np.where(bottom >= 0, bottom / c[0], bottom / c[1])  # e_z < 0: r_z ≤ bottom / e_z
    ub = np.where(s > 0, np.where(c[0] > 0, up, np.inf), np.where(c[1] < 0, down, np.inf))
    ub = np.where(real, ub, -np.inf)
    # a lower estimate: the objective reached at each cell centre whose e is consistent
    c2 = 1 - ca_ ** 2 - cb ** 2
    cc = s * np.sqrt(np.maximum(c2, 0.0))
    e = np.stack([ca_, cb, cc], 1)
    ep = e @ p.T
    upper, lower = np.min(ep - lo[None], axis=1), np.max(ep - hi[None], axis=1)
    pt = np.abs(e[:, :2]) @ w  # r' at the corner that lifts r_z most
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(cc > 0, (upper + pt) / cc, (lower - pt) / cc)
    ok = (c2 > 0) & (np.abs(cc) > 1e-9) & (upper >= lower)
    return ub, float(np.max(np.where(ok, value, -np.inf)))


class HopBound:
    """The stage for one TFM (its robot, check_tol and N). `refute(request, mu)` → a message, or None where it
    cannot tell. The LP's matrix is cached per (duration, μ). Not thread-safe."""

    def __init__(self, tfm):
        self.robot, self.n = tfm.robot, tfm.cfg.n_intervals
        self.tol, self.gravity = tfm.cfg.check_tol, tfm.robot.cfg.gravity
        m = self.n - 1
        self._v, self._u, self._t = 3 * m, 6 * m, 6 * m + 3 * self.n  # offsets of v_1.., U_0.., t (r_1.. at 0)
        self.nx = self._t + 1
        self._matrices, self._solver = {}, SparseLP("hop_bound")

    def refute(self, request, mu: float) -> str | None:
        legs = getattr(request, "leg_wrench", None)
        if legs is not None and np.any(legs):
            return None  # the relaxation's rows and boxes are derived for massless legs (module docstring)
        tol, duration = self.tol, float(request.duration)
        r0, r1 = np.asarray(request.com0, float), np.asarray(request.com1, float)
        reach = friction_reach(duration, mu, self.n, self.gravity, tol)
        if np.abs(r1[:2] - r0[:2]).max() < FROM_REACH * reach:
            return None
        centres, halves = stance_boxes(self.robot, request)
        lo = centres[:, 2] - halves[:, 2] * (1 + tol) - 1e-12  # the z rows within check_tol
        hi = centres[:, 2] + halves[:, 2] * (1 + tol) + 1e-12
        centre = (r0[:2] + r1[:2]) / 2
        half = np.abs(r1[:2] - r0[:2]) / 2 + excursion(duration, mu, self.n, self.gravity, tol)
        ceiling = support_height(request.stance_feet, lo, hi, centre, half)
        if ceiling is None:
            return None
        bound = self._lp(request, mu, centre, half, ceiling)
        if not bound > REFUTE_MIN:
            return None
        return (f"{PREFIX}: no CoM path under the stance boxes' ceiling "
                f"({(ceiling - max(r0[2], r1[2])) * 1e3:.1f} mm above the higher end) meets the friction cones "
                f"(proven excess ≥ {bound:.1e} m g)")

    def _matrix(self, duration: float, mu: float) -> np.ndarray:
        """The LP's rows for one (duration, μ), cached: the N × 6 Euler rows of r and v (two-sided, within
        check_tol), then per interval the four pyramid rows of the net force and its support row, each widened by
        t."""
        key = (duration, mu)
        if key not in self._matrices:
            n, m, dt, g, t = self.n, self.n - 1, duration / self.n, self.gravity, self._t
            rows = []
            for k in range(n):
                for c in range(3):
                    a = np.zeros(self.nx)  # r_{k+1} − r_k − dt v_k (r_0, r_N: constants; v_0 = v_N = 0)
                    if k < m:
                        a[3 * k + c] = 1.0
                    if k > 0:
                        a[3 * (k - 1) + c] = -1.0
                        a[self._v + 3 * (k - 1) + c] = -dt
                    b = np.zeros(self.nx)  # v_{k+1} − v_k − dt g U_k (+ dt g along z: a constant)
                    if k < m:
                        b[self._v + 3 * k + c] = 1.0
                    if k > 0:
                        b[self._v + 3 * (k - 1) + c] = -1.0
                    b[self._u + 3 * k + c] = -dt * g
                    rows += [a, b]
            for k in range(n):
                u = self._u + 3 * k
                for c in (0, 1):
                    for sign in (1.0, -1.0):  # ±U_c − μ U_z − t ≤ 3 tol
                        a = np.zeros(self.nx)
                        a[u + c], a[u + 2], a[t] = sign, -mu, -1.0
                        rows.append(a)
                a = np.zeros(self.nx)  # −U_z − t ≤ 3 tol
                a[u + 2], a[t] = -1.0, -1.0
                rows.append(a)
            self._matrices[key] = np.array(rows)
        return self._matrices[key]

    def _lp(self, request, mu: float, centre, half, ceiling: float) -> float:
        """A proven lower bound on the LP's t* (module docstring): > 0 refutes."""
        n, tol, duration = self.n, self.tol, float(request.duration)
        A = self._matrix(duration, mu)
        r0, r1 = np.asarray(request.com0, float), np.asarray(request.com1, float)
        const = np.zeros((n, 3, 2))  # what the fixed ends and gravity add to each Euler row
        const[0, :, 0] -= r0
        const[n - 1, :, 0] += r1
        const[:, 2, 1] += duration / n * self.gravity
        const = const.ravel()
        lba = np.concatenate([-tol - const, np.full(5 * n, -np.inf)])
        uba = np.concatenate([tol - const, np.full(5 * n, 3 * tol)])
        lbx, ubx = self._box(request, mu, centre, half, ceiling)
        cost = np.zeros(self.nx)
        cost[self._t] = 1.0
        try:
            lam = self._solver(A, g=cost, lba=lba, uba=uba, lbx=lbx, ubx=ubx).lam_a
        except RuntimeError:  # CasADi raises on some inputs it finds ill-posed; the NLP decides those
            return -math.inf
        if not np.all(np.isfinite(lam)):
            return -math.inf
        best, upper, lower = -math.inf, np.isfinite(uba), np.isfinite(lba)
        for sign in (1.0, -1.0):  # weak duality holds for any λ: the better of both sign conventions
            plus = np.where(upper, np.maximum(sign * lam, 0.0), 0.0)  # on A x ≤ uba
            minus = np.where(lower, np.maximum(-sign * lam, 0.0), 0.0)  # on A x ≥ lba
            reduced = cost + A.T @ (plus - minus)
            bound = (np.minimum(reduced * lbx, reduced * ubx).sum() - plus @ np.where(upper, uba, 0.0)
                     + minus @ np.where(lower, lba, 0.0))
            best = max(best, float(bound))
        return best

    def _box(self, request, mu: float, centre, half, ceiling: float) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds every point of the relaxation satisfies (the weak-duality bound needs a finite box):
        r_xy within `excursion` of the segment, r_z between a free fall from the lower end and the ceiling, the
        speeds and forces the rest-to-rest rows allow (Σ U^z ≤ N + N tol / (g dt), each U^z ≥ −3 tol); t in
        [0, 1]."""
        n, tol, g, duration = self.n, self.tol, self.gravity, float(request.duration)
        dt = duration / n
        s_total = n + n * tol / (g * dt)
        u_top = s_total + 3 * (n - 1) * tol
        speed_xy = dt * g * (mu * s_total / 2 + 3 * n * tol) + n * tol
        speed_z = dt * g * (s_total + 3 * n * tol) + g * duration * (1 + 3 * tol) + n * tol
        z_low = (min(request.com0[2], request.com1[2]) - g * duration ** 2 * (1 + 3 * tol) / 2
                 - n * duration * tol / 2 - n * tol - 1e-9)
        side = mu * u_top + 3 * tol
        m = n - 1
        lbx = np.concatenate([np.tile([centre[0] - half[0], centre[1] - half[1], z_low], m),
                              -np.tile([speed_xy, speed_xy, speed_z], m), np.tile([-side, -side, -3 * tol], n), [0.0]])
        ubx = np.concatenate([np.tile([centre[0] + half[0], centre[1] + half[1], ceiling], m),
                              np.tile([speed_xy, speed_xy, speed_z], m), np.tile([side, side, u_top], n), [1.0]])
        return lbx, ubx
