"""The refutation stage of the TFM: a closed-form proof that no point of the NLP can pass, so that a transition
the friction cones forbid needs no solve.

The certificate stage (`feasibility_workers.certificate`) turns solves into a fast "feasible"; this stage does the
same for "infeasible", and like it cannot change a verdict: it says "infeasible" only when no decision vector
satisfies the NLP's rows within `check_tol`, and such a request is infeasible by the classification rule
whatever Ipopt returns (condition (c) of `feasibility_workers.tfm.TFM`).

The bound. Keep only the translational rows of the NLP (explicit Euler, N intervals of dt = T/N, scaled forces u
so that the acceleration is a_k = g Σ_i u_{k,i} − g e_z) and its force rows, each within ε = check_tol:

    |r_{k+1} − r_k − dt v_k| ≤ ε,   |v_{k+1} − v_k − dt a_k| ≤ ε,   v_0 = v_N = 0 (rest to rest),
    |u^x_{k,i}| ≤ μ u^z_{k,i} + ε,  |u^y_{k,i}| ≤ μ u^z_{k,i} + ε.

Summing the rows, with c = (N − 1)/2 and w_j = N − 1 − j − c ∈ [−c, c] (the v_N = 0 row removes the mean):

    Δx = dt² Σ_j w_j a^x_j + dt Σ_j w_j e^v_j + Σ_k e^r_k,
    |a^x_j| ≤ g (μ S_j + 3ε) with S_j = Σ_i u^z_{j,i}, and the vertical v_N = 0 row gives Σ_j S_j ≤ N + N ε / (g dt),

so |Δx| ≤ μ g T² (N − 1) / (2N) + ε N (c dt (μ + 3 g dt + 1) + 1), and the same for Δy (the pyramid's rows are
per axis). Dropping rows (the rotational dynamics, the stance boxes along the horizon) only enlarges the set, so a
CoM move beyond the bound along x or y is infeasible. The bound is what the discretised model allows, reached by
two impulsive pushes in the first and last interval (the body in free fall between them); the NLP finds moves
within ~1 % of it (bench.tfm --regime dynamic). It is larger than the continuous rest-to-rest bound μ g T² / 4.

μ here is the coefficient of the pyramid the NLP uses, `common.robot.pyramid_friction` (the pyramid inscribed in
the Coulomb cone, with the planning margin). At the default robot (T = 0.5 s, μ = 0.5, pyramid 0.32) the bound
is ~0.35 m, far beyond any box: the stage never fires there. In the dynamic regime (T = 0.12 s, μ = 0.15,
pyramid 0.095) it is 6.2 mm, and it decides most of the NLP's rejections.
"""

from __future__ import annotations

import numpy as np

ROUND_OFF = 1e-12
"""Absolute slack (m) added to the bound, so that floating-point round-off can never refute a feasible move."""


def friction_reach(duration: float, mu: float, n_intervals: int, gravity: float, tol: float,
                   legs_up: float = 0.0) -> float:
    """The largest CoM move along x or y (m) that any point satisfying the NLP's translational and friction rows
    within `tol` allows in one rest-to-rest transition of `duration` s (module docstring). legs_up: Σ_k ΔF^z_k /
    (m g) of the legs' wrench (common.leg_dynamics), the support the legs' motion takes off the feet (N − legs_up
    replaces N in Σ S_k)."""
    n, dt = n_intervals, duration / n_intervals
    c = (n - 1) / 2
    slack = tol * n * (c * dt * (mu + 3 * gravity * dt + 1) + 1)
    return mu * gravity * dt * dt * c * max(n - legs_up, 0.0) + slack + ROUND_OFF


def refute(request, mu: float, n_intervals: int, gravity: float, tol: float, mass: float = 1.0) -> str | None:
    """Why no point of the NLP can pass for this request (a message), or None when this stage cannot tell. With a
    leg wrench (ΔF_k: the legs' force on the trunk, per interval; `mass` the robot's), the rows' accelerations
    gain ΔF_k / m: the move less dt² Σ_j w_j ΔF_j / m is what the feet's forces must make, and the vertical
    rest-to-rest row gives Σ S_k = N − Σ ΔF^z_k / (m g) (module docstring's sums, with that term)."""
    n, duration = n_intervals, float(request.duration)
    legs = getattr(request, "leg_wrench", None)
    shift, legs_up = np.zeros(2), 0.0
    if legs is not None and np.size(legs):
        force = np.asarray(legs, float)[:, 0:3] / mass  # (N, 3) accelerations
        w = n - 1 - np.arange(n) - (n - 1) / 2
        shift = (duration / n) ** 2 * (w @ force[:, :2])
        legs_up = float(force[:, 2].sum()) / gravity
    reach = friction_reach(duration, mu, n, gravity, tol, legs_up)
    move = np.abs(np.asarray(request.com1, float)[:2] - np.asarray(request.com0, float)[:2] - shift)
    axis = int(np.argmax(move))
    if move[axis] <= reach:
        return None
    return (f"friction bound: |Δ{'xy'[axis]}| {move[axis] * 1e3:.2f} mm > {reach * 1e3:.2f} mm "
            f"(μ {mu:g}, T {float(request.duration):g} s)")
