"""Tests of the transition feasibility model (feasibility_workers/tfm.py).

Every request here is built from the robot's own geometry (box centres, box half-sizes), so the tests assert
behaviour (which stage rejects, what physics makes a move infeasible) rather than numbers copied from a run.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import TFMConfig
from common.robot import TRIPODS, Hexapod, euler_to_matrix
from common.transition import Reason, Stage, TransitionRequest
from feasibility_workers.tfm import TFM, endpoint_check, euler_rate_inverse, validate

from conftest import UNCAPPED

G = 9.81


# ----- fixtures and request builders -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def nlp_only() -> TFM:
    """The fast mode without the refutation and certificate stages (and without time caps, as `fast`): every
    kinematically valid request is solved."""
    return TFM(tfm_cfg=TFMConfig(certificate=False, refutation=False, hop_bound=False, **UNCAPPED), mode="fast")


@pytest.fixture(scope="module")
def robot() -> Hexapod:
    return Hexapod()


def make_request(robot, com0, com1, euler0=(0, 0, 0), euler1=(0, 0, 0), tripod=0, duration=0.5,
                 stance_feet=None, swing_feet=None) -> TransitionRequest:
    """A transition whose stance feet default to the box centres at the mid pose (so both ends are as far
    inside the boxes as the move allows) and whose swing targets default to the box centres at the target."""
    com0, com1 = np.asarray(com0, float), np.asarray(com1, float)
    euler0, euler1 = np.asarray(euler0, float), np.asarray(euler1, float)
    stance, swing = TRIPODS[tripod], TRIPODS[1 - tripod]
    if stance_feet is None:
        stance_feet = robot.box_center_world(stance, (com0 + com1) / 2, (euler0 + euler1) / 2)
    if swing_feet is None:
        swing_feet = robot.box_center_world(swing, com1, euler1)
    return TransitionRequest(com0, euler0, com1, euler1, np.asarray(stance_feet, float),
                             np.asarray(swing_feet, float), tripod, float(duration))


def feet_at_box_coords(robot, legs, coords, com, euler) -> np.ndarray:
    """World feet whose box-normalised coordinates (as Hexapod.box_coords returns them) are `coords`."""
    body = robot.box_center[legs] + np.einsum("kb,kba->ka", coords * robot.box_half, robot.leg_rot[legs])
    return np.asarray(com) + body @ euler_to_matrix(euler).T


def support_margin(feet, com) -> float:
    """Signed horizontal distance of the CoM from the stance triangle's nearest edge (> 0 inside)."""
    pts, c = feet[:, :2], np.asarray(com)[:2]
    margin = math.inf
    for i in range(3):
        a, b, o = pts[i], pts[(i + 1) % 3], pts[(i + 2) % 3]
        n = np.array([a[1] - b[1], b[0] - a[0]])
        n /= np.linalg.norm(n)
        if np.dot(o - a, n) < 0:
            n = -n
        margin = min(margin, float(np.dot(c - a, n)))
    return margin


COM = np.array([0.6, 0.6, 0.12])


def forward_move(robot, dx, duration, tripod=0):
    """A straight move of the CoM by dx along x, stance feet at the mid-pose box centres (flat ground)."""
    return make_request(robot, COM, COM + [dx, 0, 0], tripod=tripod, duration=duration)


def no_solver(tfm, monkeypatch):
    """Make any NLP solve fail the test: the stages before it must decide."""
    def boom(*args, **kwargs):
        raise AssertionError("the NLP was called")
    monkeypatch.setattr(tfm, "_solve", boom)


# ----- the model pieces --------------------------------------------------------------------------------------
def test_euler_rate_inverse_matches_rotation_derivative():
    """ω (body frame) from a finite difference of R(θ(t)), skew(ω) = Rᵀ Ṙ, must equal E(θ) θ̇, i.e.
    E⁻¹ ω must give back θ̇. Independent of the E matrix as written in the module."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        theta = rng.uniform(-0.6, 0.6, 3)
        rate = rng.uniform(-2, 2, 3)
        h = 1e-6
        r_dot = (euler_to_matrix(theta + h * rate) - euler_to_matrix(theta - h * rate)) / (2 * h)
        skew = euler_to_matrix(theta).T @ r_dot
        omega = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        np.testing.assert_allclose(euler_rate_inverse(theta) @ omega, rate, atol=1e-6)


def test_numpy_recheck_and_casadi_constraints_are_the_same_model(fast, robot):
    """The independent numpy re-evaluation must compute the NLP's own rows: at random points, the worst
    violation from CasADi's g (against its bounds) equals the numpy one."""
    rng = np.random.default_rng(2)
    req = make_request(robot, COM, COM + [0.01, -0.005, 0.004], euler1=(0.03, -0.02, 0.1), tripod=1)
    p = fast.parameters(req)
    lbg, ubg, lbz, _ = fast.bounds
    for _ in range(5):
        z = fast.initial_guess(req) + rng.normal(0, 0.02, fast.layout.nz)
        g = fast.g(z, p)
        viol_casadi = max(np.max(lbg - g), np.max(g - ubg), np.max(lbz - z))
        xs, us = fast.unpack(z, req)
        # numpy also re-checks the endpoint boxes, which are inside the boxes here by construction
        assert fast.constraint_violation(req, xs, us) == pytest.approx(viol_casadi, rel=1e-9, abs=1e-12)


# ----- feasible basics ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("tripod", [0, 1])
def test_standing_still_over_the_triangle_is_feasible(fast, nlp_only, robot, tripod):
    req = make_request(robot, COM, COM, tripod=tripod)
    assert support_margin(req.stance_feet, COM) > 0.05  # CoM well inside the stance triangle
    assert np.ptp(req.stance_feet[:, 2]) < 1e-12  # flat ground
    res = nlp_only.check(req)
    assert res.feasible and res.reason is Reason.OK and res.stage is Stage.NLP, res.message
    assert res.iterations > 0 and res.solve_time > 0
    res = fast.check(req)  # certificate first: no solve, a witness with room to spare
    assert res.feasible and res.stage is Stage.CERTIFICATE and res.iterations == 0, res.message
    assert res.margin > 0.01


def test_kinematic_check_is_the_endpoint_baseline(fast, robot):
    """kinematic_check accepts what the endpoint boxes accept, even when the NLP would reject (too fast)."""
    req = forward_move(robot, 0.02, duration=0.01)
    assert fast.kinematic_check(req).feasible
    assert fast.kinematic_check(req).iterations == 0
    assert not fast.check(req).feasible


# ----- endpoint rejections (solver never called) -------------------------------------------------------------
def test_target_leaving_a_stance_box_is_kinematic_end(fast, robot, monkeypatch):
    # stance feet fixed at the start's box centres; the target moves the body radially away from leg 0
    legs = TRIPODS[0]
    feet = robot.box_center_world(legs, COM, np.zeros(3))
    radial = np.array([np.cos(robot.hip_yaw[0]), np.sin(robot.hip_yaw[0]), 0.0])
    com1 = COM - 1.5 * robot.box_half[0] * radial
    req = make_request(robot, COM, com1, stance_feet=feet)
    assert endpoint_check(robot, req) is Reason.KINEMATIC_END
    no_solver(fast, monkeypatch)
    res = fast.check(req)
    assert (res.feasible, res.reason, res.iterations) == (False, Reason.KINEMATIC_END, 0)


def test_start_outside_a_stance_box_is_kinematic_start(fast, robot, monkeypatch):
    legs = TRIPODS[1]
    feet = robot.box_center_world(legs, COM, np.zeros(3))
    com0 = COM + [0, 0, 1.5 * robot.box_half[2]]  # body too high at the start: feet below their boxes
    req = make_request(robot, com0, COM, tripod=1, stance_feet=feet)
    no_solver(fast, monkeypatch)
    res = fast.check(req)
    assert (res.feasible, res.reason, res.iterations) == (False, Reason.KINEMATIC_START, 0)


def test_swing_target_outside_its_box_is_swing_unreachable(fast, robot, monkeypatch):
    req = make_request(robot, COM, COM)
    swing = req.swing_feet.copy()
    swing[1, 2] -= 1.5 * robot.box_half[2]  # a pile far below the middle swing leg's reach
    req = make_request(robot, COM, COM, swing_feet=swing)
    no_solver(fast, monkeypatch)
    res = fast.check(req)
    assert (res.feasible, res.reason, res.iterations) == (False, Reason.SWING_UNREACHABLE, 0)


# ----- dynamics rejections -----------------------------------------------------------------------------------
def test_same_move_much_faster_is_dynamics(fast, nlp_only, robot):
    """A 2 cm shift is easy in T = 0.5 s; in 20 ms it needs ~200 m/s², far beyond what friction can give. The
    NLP says so after iterating; the refutation stage says the same without a solve."""
    slow, quick = forward_move(robot, 0.02, 0.5), forward_move(robot, 0.02, 0.02)
    assert endpoint_check(robot, quick) is None
    assert fast.check(slow).feasible
    res = nlp_only.check(quick)
    assert (res.feasible, res.reason, res.stage) == (False, Reason.DYNAMICS, Stage.NLP)
    assert res.iterations > 0
    res = fast.check(quick)
    assert (res.feasible, res.reason, res.stage, res.iterations) == (False, Reason.DYNAMICS, Stage.REFUTATION, 0)


def test_no_friction_forbids_horizontal_moves_but_not_standing(fast, robot):
    """With μ = 0 the contact forces are vertical: the CoM cannot be accelerated sideways at all, while
    standing still needs no tangential force. μ is an NLP parameter, so no rebuild happens."""
    move = forward_move(robot, 0.01, 0.5)
    assert fast.check(move).feasible
    res = fast.check(move, mu=0.0)
    assert (res.feasible, res.reason) == (False, Reason.DYNAMICS)
    assert fast.check(make_request(robot, COM, COM), mu=0.0).feasible


def _leaning_pose(robot, roll_deg, scale=0.9):
    """A body rolled by `roll_deg` with the two right stance feet tucked toward its centre line (box corner
    maximising world y) and the left foot at its box centre, high up: the rolled boxes let the right edge of
    the stance triangle pass beside (or beyond) the CoM, so the CoM can sit outside the triangle with every
    foot inside its box."""
    legs = TRIPODS[0]
    euler = np.radians([roll_deg, 0.0, 0.0])
    coords = np.array([[-1, 1, -1], [-1, -1, -1], [0, 0, 0]]) * scale
    return legs, euler, feet_at_box_coords(robot, legs, coords, COM, euler)


def test_com_outside_the_support_triangle_at_rest_is_dynamics(fast, reference, robot):
    """Statically unstable end pose: the CoM sits ~16 mm outside the stance triangle, all boxes hold. Standing
    there, or arriving there at rest from a stable start, is infeasible for both modes; the same stance with
    the CoM a few cm further in is feasible (so it is the balance, not the posture, that fails)."""
    legs, euler, feet = _leaning_pose(robot, 35.0)
    assert support_margin(feet, COM) < -0.01
    stand = make_request(robot, COM, COM, euler, euler, stance_feet=feet)
    assert endpoint_check(robot, stand) is None
    for tfm in (fast, reference):
        res = tfm.check(stand)
        assert (res.feasible, res.reason) == (False, Reason.DYNAMICS), res.message

    com_in = COM + [0.0, 0.02, 0.0]
    assert support_margin(feet, com_in) > 0.0
    stable = make_request(robot, com_in, com_in, euler, euler, stance_feet=feet)
    assert endpoint_check(robot, stable) is None
    assert reference.check(stable).feasible
    arrive = make_request(robot, com_in, COM, euler, euler, stance_feet=feet)
    assert endpoint_check(robot, arrive) is None
    for tfm in (fast, reference):
        assert tfm.check(arrive).reason is Reason.DYNAMICS


@pytest.mark.parametrize("cap", [{"max_cpu_time": 1e-5}, {"max_wall_time": 1e-5}])
def test_time_limit_is_its_own_reason(robot, cap):
    tiny = TFM(tfm_cfg=TFMConfig(certificate=False, **cap))
    res = tiny.check(forward_move(robot, 0.01, 0.5))
    assert (res.feasible, res.reason) == (False, Reason.TIME_LIMIT)


# ----- monotonicity in T -------------------------------------------------------------------------------------
@pytest.mark.parametrize("dx, deuler", [(0.02, (0, 0, 0)), (0.012, (0.05, -0.04, 0.15))])
def test_shorter_duration_never_becomes_feasible_again(fast, robot, dx, deuler):
    """With statically stable ends (the robot could wait at the start), a move feasible in T is feasible in any
    longer T; so sweeping T down, once infeasible it stays infeasible. (Not true for unstable ends: a pose the
    CoM must not stay at can be held briefly but not for long; see the report on the leaning pose.)"""
    req0 = make_request(robot, COM, COM + [dx, dx / 2, 0.004], euler1=deuler)
    verdicts = []
    for duration in np.geomspace(0.6, 0.01, 18):
        req = make_request(robot, req0.com0, req0.com1, req0.euler0, req0.euler1, duration=duration)
        verdicts.append(fast.check(req).feasible)
    assert verdicts[0] and not verdicts[-1]  # the sweep crosses the boundary
    first_bad = verdicts.index(False)
    assert not any(verdicts[first_bad:]), verdicts


# ----- invalid inputs ----------------------------------------------------------------------------------------
def _replace(req: TransitionRequest, **changes) -> TransitionRequest:
    d = req.as_dict() | changes
    return TransitionRequest(**d)


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"com1": np.array([0.6, np.nan, 0.1])}, ["com1", "nan"]),
        ({"stance_feet": np.zeros((2, 3))}, ["stance_feet", "shape"]),
        ({"euler0": np.zeros(4)}, ["euler0", "shape"]),
        ({"stance_tripod": 2}, ["stance_tripod", "0 or 1"]),
        ({"duration": 0.0}, ["duration"]),
        ({"duration": -0.5}, ["duration"]),
        ({"swing_feet": np.array([[4.2, 0.6, 0.0], [0.6, 0.6, 0.0], [0.6, 0.6, 0.0]])},
         ["swing_feet", "outside the field"]),
        ({"com0": np.array([0.6, -3.0, 0.1])}, ["com0", "outside the field"]),
        ({"swing_feet": np.full((3, 3), np.inf)}, ["swing_feet", "inf"]),
    ],
)
def test_invalid_inputs_are_rejected_before_the_solver(fast, robot, monkeypatch, changes, words):
    req = _replace(make_request(robot, COM, COM), **changes)
    no_solver(fast, monkeypatch)
    res = fast.check(req)
    assert (res.feasible, res.reason, res.iterations) == (False, Reason.INVALID_INPUT, 0)
    for w in words:
        assert w in res.message.lower()
    assert fast.kinematic_check(req).reason is Reason.INVALID_INPUT


def test_field_margin_and_bounds_are_parameters(robot):
    req = make_request(robot, COM, COM)
    assert validate(req) is None
    assert validate(req, field_bounds=(1.5, 2.7, 1.5, 2.7), margin=0.5).reason is Reason.INVALID_INPUT
    assert validate(req, field_bounds=(1.5, 2.7, 1.5, 2.7), margin=1.2) is None


# ----- the returned trajectory -------------------------------------------------------------------------------
def _euler_rate_matrix(theta):
    """E(θ) with ω = E θ̇, written out here so the test does not reuse the module's inverse."""
    phi, th = theta[0], theta[1]
    return np.array([[1, 0, -np.sin(th)],
                     [0, np.cos(phi), np.sin(phi) * np.cos(th)],
                     [0, -np.sin(phi), np.cos(phi) * np.cos(th)]])


@pytest.mark.parametrize("stage", [Stage.CERTIFICATE, Stage.NLP])
def test_feasible_trajectory_satisfies_dynamics_and_friction(fast, nlp_only, robot, stage):
    """The attached trajectory, the witness's or the solver's, obeys the physics written out again here."""
    req = make_request(robot, COM, COM + [0.015, -0.01, 0.005], euler1=(0.04, 0.03, -0.1), tripod=1, duration=0.3)
    res = (fast if stage is Stage.CERTIFICATE else nlp_only).check(req, with_trajectory=True)
    assert res.feasible and res.stage is stage, res.message
    tr = res.trajectory
    t, x, f = tr["t"], tr["x"], tr["f"]
    n = fast.cfg.n_intervals
    assert x.shape == (n + 1, 12) and f.shape == (n, 3, 3) and t.shape == (n + 1,)
    cfg = robot.cfg
    inertia = np.diag(cfg.inertia)
    np.testing.assert_allclose(x[0, :3], req.com0)
    np.testing.assert_allclose(x[-1, :3], req.com1)
    np.testing.assert_allclose(x[[0, -1]][:, 3:6], 0.0)
    tol = 1e-5
    for k in range(n):
        dt = t[k + 1] - t[k]
        r, v, th, w = x[k, :3], x[k, 3:6], x[k, 6:9], x[k, 9:]
        # Newton: m Δv/dt = Σ f + m g
        np.testing.assert_allclose(cfg.mass * (x[k + 1, 3:6] - v) / dt, f[k].sum(0) + [0, 0, -cfg.mass * G],
                                   atol=tol * cfg.mass * G / dt)
        np.testing.assert_allclose(x[k + 1, :3] - r, dt * v, atol=tol)
        # Euler: I Δω/dt + ω × I ω = Rᵀ Σ f_i × (r − p_i)   (the paper's eq. 9 form)
        torque = euler_to_matrix(th).T @ np.cross(f[k], r - req.stance_feet).sum(0)
        lhs = inertia @ (x[k + 1, 9:] - w) / dt + np.cross(w, inertia @ w)
        np.testing.assert_allclose(lhs, torque, atol=tol * max(cfg.inertia) / dt)
        # attitude: E(θ) Δθ/dt = ω
        np.testing.assert_allclose(_euler_rate_matrix(th) @ (x[k + 1, 6:9] - th) / dt, w, atol=tol / dt)
    fz = f[..., 2]
    assert np.all(fz >= -tol * cfg.mass * G)
    slack = fast.mu * fz + tol * cfg.mass * G
    assert np.all(np.abs(f[..., 0]) <= slack) and np.all(np.abs(f[..., 1]) <= slack)
    legs = TRIPODS[1]
    for k in range(n + 1):
        assert np.all(np.abs(robot.box_coords(legs, req.stance_feet, x[k, :3], x[k, 6:9])) <= 1 + tol)


def test_classification_rejects_unconverged_and_unverified_points(nlp_only, robot, monkeypatch):
    """The rule reads return_status exactly and re-checks the point: an "acceptable" exit, or a success whose
    point fails the numpy re-check, is DYNAMICS."""
    req = forward_move(robot, 0.01, 0.5)
    real_stats = nlp_only._solver.stats

    class Wrapped:
        def __init__(self, status):
            self.status = status

        def __call__(self, **kw):
            return solver(**kw)

        def stats(self):
            return real_stats() | {"return_status": self.status}

    solver = nlp_only._solver
    try:
        nlp_only._solver = Wrapped("Solved_To_Acceptable_Level")
        assert nlp_only.check(req).reason is Reason.DYNAMICS
        nlp_only._solver = Wrapped("Solve_Succeeded")
        assert nlp_only.check(req).feasible
        monkeypatch.setattr(nlp_only, "constraint_violation", lambda *a, **k: 10 * nlp_only.cfg.check_tol)
        assert nlp_only.check(req).reason is Reason.DYNAMICS
    finally:
        nlp_only._solver = solver


# ----- fast vs reference near the boundary -------------------------------------------------------------------
def random_move(rng, robot) -> TransitionRequest:
    """A random kinematically valid transition with statically stable ends: random tripod, yaw, tilt (uneven
    stance heights) and a random displacement of CoM and attitude, halved until the endpoint boxes hold."""
    tripod = int(rng.integers(2))
    com0 = np.array([rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.08, 0.16)])
    euler0 = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), rng.uniform(-np.pi, np.pi)])
    dcom = rng.normal(0, 1, 3) * [0.025, 0.025, 0.008]
    deuler = rng.normal(0, 1, 3) * [0.06, 0.06, 0.15]
    for _ in range(8):
        req = make_request(robot, com0, com0 + dcom, euler0, euler0 + deuler, tripod=tripod)
        if endpoint_check(robot, req) is None:
            return req
        dcom, deuler = dcom / 2, deuler / 2
    return make_request(robot, com0, com0, euler0, euler0, tripod=tripod)


def with_duration(req: TransitionRequest, duration: float) -> TransitionRequest:
    return _replace(req, duration=float(duration))


def boundary_duration(reference: TFM, req, lo=0.01, hi=0.6, steps=4) -> float | None:
    """Bisect log T to where the reference flips from infeasible (short T) to feasible (long T).

    None when the bisection never saw both verdicts (no flip inside [lo, hi]). Four steps leave the flip
    within ±13 % of the returned T, inside the ±20 % band the samples are spread over.
    """
    seen = set()
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        ok = reference.check(with_duration(req, mid)).feasible
        seen.add(ok)
        lo, hi = (lo, mid) if ok else (mid, hi)
    return math.sqrt(lo * hi) if len(seen) == 2 else None


def near_boundary_set(reference, robot, n_cases, per_case, seed):
    """(request, reference verdict) pairs with durations spread ±20 % around each case's flip point."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n_cases * per_case:
        req = random_move(rng, robot)
        t_star = boundary_duration(reference, req)
        if t_star is None:
            continue
        for s in np.exp(rng.uniform(-0.2, 0.2, per_case)):
            r = with_duration(req, t_star * s)
            out.append((r, reference.check(r).feasible))
    return out


def test_fast_agrees_with_reference_near_the_boundary(fast, reference, robot):
    cases = near_boundary_set(reference, robot, n_cases=25, per_case=8, seed=7)
    straddling = sum(len({v for _, v in cases[i:i + 8]}) == 2 for i in range(0, len(cases), 8))
    assert straddling >= 12, f"only {straddling} of 25 moves have durations on both sides of their flip point"
    fast_verdicts = np.array([fast.check(r).feasible for r, _ in cases])
    ref_verdicts = np.array([v for _, v in cases])
    assert 0.2 < ref_verdicts.mean() < 0.8  # the set really straddles the boundary
    false_feasible = int(np.sum(fast_verdicts & ~ref_verdicts))
    agreement = float(np.mean(fast_verdicts == ref_verdicts))
    print(f"\nfast vs reference near the boundary: n={len(cases)} agreement={agreement:.3f} "
          f"false_feasible={false_feasible} false_infeasible={int(np.sum(~fast_verdicts & ref_verdicts))}")
    assert false_feasible == 0
    assert agreement >= 0.9
