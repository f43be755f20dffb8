"""The hexapod: leg kinematics, kinematic boxes (eq. 7), tripods and rotations.

Frames: world (x along the field's walking axis, z up); body (origin at the CoM, x forward, y left, z up),
rotated from world by ZYX Euler angles (roll, pitch, yaw); leg i (origin at hip i, x along the mounting
direction α_i, z up). Leg joint angles q = (coxa yaw, femur pitch, tibia) follow RobotConfig's convention.

The kinematic box of eq. (7) is searched once per process on the exact planar workspace (an IK membership grid,
the dense limit of the paper's sampled point cloud), then shrunk by a margin, so that every point inside it is
reachable within the joint ranges. The paper writes R_Z(α_i) for the body→leg rotation; rotating a body vector
into leg i's frame is R_Z(-α_i), which is what we use.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from common.config import RobotConfig

TRIPODS = (np.array([0, 2, 4]), np.array([1, 3, 5]))
"""Leg indices (0-based) of the tripods: c = 0 → legs 1, 3, 5 in contact; c = 1 → legs 2, 4, 6 (§3.2)."""


def pyramid_friction(cfg: RobotConfig) -> float:
    """The friction coefficient of the planner's linearised cone: the half-width c of the square pyramid
    |f_x| ≤ c f_z, |f_y| ≤ c f_z inscribed in the Coulomb cone of the planning μ, c = (1 − friction_margin) μ / √2
    (RobotConfig.friction_margin). Every "feasible" a TFM stage or `check_plan` gives holds with forces inside
    that cone; the stages' `mu` arguments are this coefficient. RobotConfig.outer_pyramid: the paper's
    pyramid around the cone, c = (1 − m) μ (the model older checkpoints were trained with)."""
    if not 0.0 <= cfg.friction_margin < 1.0:
        raise ValueError(f"friction_margin must be in [0, 1), got {cfg.friction_margin!r}")
    return (1.0 - cfg.friction_margin) * cfg.friction / (1.0 if cfg.outer_pyramid else math.sqrt(2.0))


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_rows(roll, pitch, yaw, lib=math) -> list[list]:
    """The entries of the body→world rotation R = R_z(yaw) R_y(pitch) R_x(roll), as three rows of three, in any
    library with cos and sin (math for one pose, numpy for a batch, CasADi for the NLP): the one place the matrix
    is written."""
    cr, sr, cp, sp, cy, sy = lib.cos(roll), lib.sin(roll), lib.cos(pitch), lib.sin(pitch), lib.cos(yaw), lib.sin(yaw)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def euler_to_matrix(euler) -> np.ndarray:
    """Body→world rotation R = R_z(yaw) R_y(pitch) R_x(roll) for euler = (roll, pitch, yaw)."""
    return rotation_view(euler).copy()


def rotation_view(euler) -> np.ndarray:
    """`euler_to_matrix` as a shared read-only array, memoised on the angles' bytes (a step evaluates the same few
    attitudes many times; bytes, not values, so that -0.0 and 0.0 stay apart and the result is bit-identical)."""
    return _rotation_of(np.asarray(euler, dtype=float).tobytes())


@functools.lru_cache(maxsize=256)
def _rotation_of(key: bytes) -> np.ndarray:
    r, p, y = (float(v) for v in np.frombuffer(key))  # scalar math: several times faster than numpy on 3 numbers
    m = np.array(rotation_rows(r, p, y))
    m.flags.writeable = False
    return m


def abs_max3(u: np.ndarray) -> np.ndarray:
    """The largest |entry| along the last axis, of length 3 (the ∞-norm of box coordinates): two elementwise
    maxima, several times cheaper than a reduction over so short an axis; exact, NaN propagating like max."""
    a = np.abs(u)
    return np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])


def plane_attitude(points: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """(roll, pitch, yaw) whose body z axis is the upward normal of the plane through three points."""
    n = np.cross(points[1] - points[0], points[2] - points[0])
    n = n / np.linalg.norm(n)
    if n[2] < 0:
        n = -n
    # Body z = R e_z; with yaw fixed, solve roll/pitch from n expressed in the yaw-rotated frame.
    nl = rot_z(-yaw) @ n
    pitch = np.arctan2(nl[0], nl[2])
    roll = np.arctan2(-nl[1], np.hypot(nl[0], nl[2]))
    return np.array([roll, pitch, yaw])


class Hexapod:
    """Geometry, kinematics and kinematic boxes of the robot. All lengths in metres, body frame unless named."""

    def __init__(self, cfg: RobotConfig | None = None):
        self.cfg = cfg or RobotConfig()
        c = self.cfg
        self.hip_yaw = np.asarray(c.hip_yaw, dtype=float)
        r = c.body_length / 2
        self.hip_position = np.stack([r * np.cos(self.hip_yaw), r * np.sin(self.hip_yaw), np.zeros(6)], axis=1)
        self.link_lengths = np.array([c.coxa, c.femur, c.tibia])
        # Body→leg rotations R_z(-α_i) (6, 3, 3) and their inverses.
        self.leg_rot = np.stack([rot_z(-a) for a in self.hip_yaw])
        centers_leg, halves = _kinematic_boxes(c)  # (B, 3) each: RobotConfig.box_count boxes, the first principal
        self.n_boxes = len(halves)
        self.boxes_center_leg, self.boxes_half = centers_leg, halves
        # every box array is indexed [box, leg], so a test of all boxes is one pass
        self._centers_b = self.hip_position[None] + np.einsum("iba,kb->kia", self.leg_rot, centers_leg)  # (B, 6, 3)
        self._halves_b = np.broadcast_to(halves[:, None], (self.n_boxes, 6, 3))
        self._lin_b = self.leg_rot[None] / halves[:, None, :, None]  # (B, 6, 3, 3): leg_rot rows over half-sizes
        self._off_b = np.einsum("zkab,zkb->zka", self._lin_b, self._centers_b)  # (B, 6, 3)
        self._box_rows_memo: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # see _box_rows_all
        # the principal box (box 0), which the observation, the reset pose and the candidate pools are relative to
        self.box_center_leg, self.box_half = centers_leg[0], halves[0]
        self.box_center = self._centers_b[0]
        self._box_lin, self._box_off = self._lin_b[0], self._off_b[0]

    # ----- single-leg kinematics -------------------------------------------------------------------------------
    def fk_leg(self, q) -> np.ndarray:
        """Foot position in the leg frame for joint angles q (..., 3)."""
        q = np.asarray(q, dtype=float)
        l1, l2, l3 = self.link_lengths
        rho = l1 + l2 * np.cos(q[..., 1]) + l3 * np.cos(q[..., 1] + q[..., 2])
        z = l2 * np.sin(q[..., 1]) + l3 * np.sin(q[..., 1] + q[..., 2])
        return np.stack([rho * np.cos(q[..., 0]), rho * np.sin(q[..., 0]), z], axis=-1)

    def fk(self, leg: int, q) -> np.ndarray:
        """Foot position of leg `leg` (0-based) in the body frame."""
        return self.hip_position[leg] + self.fk_leg(q) @ self.leg_rot[leg]

    def ik_leg(self, p) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised IK in the leg frame: (q (..., 3), valid (...)). Invalid rows hold NaN angles."""
        return _ik_leg(self.cfg, np.asarray(p, dtype=float))

    def ik(self, leg: int, foot_body) -> np.ndarray | None:
        """Joint angles within the ranges that put leg `leg`'s foot at `foot_body` (body frame), or None."""
        p_leg = self.leg_rot[leg] @ (np.asarray(foot_body, dtype=float) - self.hip_position[leg])
        q, ok = self.ik_leg(p_leg)
        return q if bool(ok) else None

    # ----- kinematic boxes (eq. 7) -----------------------------------------------------------------------------
    def box_coords(self, legs, feet_world, com, euler, box=0) -> np.ndarray:
        """Position of each foot relative to the centre of box `box` (an index, or one per foot) of its leg, in
        the leg frame, divided by the half-size.

        legs (k,), feet_world (k, 3) → (k, 3); the foot is inside that box iff every |entry| ≤ 1.
        """
        legs = np.asarray(legs)
        lin, off = (self._lin_b[box][legs], self._off_b[box][legs]) if np.ndim(box) == 0 else (
            self._lin_b[box, legs], self._off_b[box, legs])
        return np.einsum("kab,kb->ka", lin, self._body(feet_world, com, euler)) - off

    def box_coords_all(self, legs, feet_world, com, euler) -> np.ndarray:
        """`box_coords` in every box: (n_boxes, k, 3)."""
        lin, off = self._box_rows_all(legs)
        return np.einsum("zkab,kb->zka", lin, self._body(feet_world, com, euler)) - off

    def _box_rows_all(self, legs) -> tuple[np.ndarray, np.ndarray]:
        """(_lin_b[:, legs], _off_b[:, legs]), memoised on the leg list: a step asks for the same few (the
        tripods, repeated per candidate), and gathering them costs more than the product."""
        legs = np.asarray(legs)
        key = (legs.dtype.str, legs.shape, legs.tobytes())
        memo = self._box_rows_memo
        rows = memo.get(key)
        if rows is None:
            if len(memo) >= 256:
                memo.clear()
            rows = memo[key] = (self._lin_b[:, legs], self._off_b[:, legs])
            for a in rows:
                a.flags.writeable = False
        return rows

    @staticmethod
    def _body(feet_world, com, euler) -> np.ndarray:
        """World feet (k, 3) in the body frame at pose (com, euler): R^T (p - r)."""
        return (np.asarray(feet_world, dtype=float) - np.asarray(com, dtype=float)) @ rotation_view(euler)

    def box_metric(self, legs, feet_world, com, euler) -> np.ndarray:
        """(k,) the smallest over the leg's boxes of the largest |box coordinate|: ≤ 1 iff the foot is reachable
        (inside some box); with one box, the ∞-norm of `box_coords`."""
        return abs_max3(self.box_coords_all(legs, feet_world, com, euler)).min(axis=0)

    def in_boxes(self, legs, feet_world, com, euler) -> np.ndarray:
        """(n_boxes, k) bool: each foot inside each box of its leg."""
        return abs_max3(self.box_coords_all(legs, feet_world, com, euler)) <= 1.0

    def reachable(self, legs, feet_world, com, euler) -> np.ndarray:
        """(k,) bool: eq. (7) for each foot, inside some box of its leg."""
        return self.box_metric(legs, feet_world, com, euler) <= 1.0

    def common_box(self, legs, feet_world, com0, euler0, com1, euler1) -> np.ndarray:
        """(k,) for each (stance) foot the first box of its leg that holds it at both poses, −1 where none does.
        A stance leg keeps that one box for the whole transition (the TFM's rows along the horizon): with
        RobotConfig.box_count > 1 the kinematic model of a transition is eq. (7) with a box chosen per leg."""
        both = self.in_boxes(legs, feet_world, com0, euler0) & self.in_boxes(legs, feet_world, com1, euler1)
        return np.where(both.any(axis=0), np.argmax(both, axis=0), -1)

    def box_rows(self, legs, boxes) -> tuple[np.ndarray, np.ndarray]:
        """(centres (k, 3) body frame, half-sizes (k, 3)) of box `boxes[i]` of leg `legs[i]`."""
        boxes, legs = np.asarray(boxes), np.asarray(legs)
        return self._centers_b[boxes, legs], self._halves_b[boxes, legs]

    def in_box(self, leg: int, foot_world, com, euler) -> bool:
        """Eq. (7) for one leg: the foot inside some box of the leg."""
        return bool(self.reachable([leg], [foot_world], com, euler)[0])

    def box_center_world(self, legs, com, euler) -> np.ndarray:
        """World positions of the box centres of `legs` at body pose (com, euler)."""
        return np.asarray(com, dtype=float) + self.box_center[np.asarray(legs)] @ rotation_view(euler).T

    def joint_angles(self, feet_world, com, euler) -> np.ndarray:
        """IK of all six legs for world feet (6, 3) at a body pose; NaN rows where out of range."""
        body = (np.asarray(feet_world, dtype=float) - com) @ euler_to_matrix(euler)
        p_leg = np.einsum("kab,kb->ka", self.leg_rot, body - self.hip_position)
        q, _ = self.ik_leg(p_leg)
        return q


def _in_ranges(cfg: RobotConfig, q2: np.ndarray, q3: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    ok = np.zeros(np.broadcast(q2, q3).shape, dtype=bool)
    for lo2, hi2, lo3, hi3 in cfg.knee_configs:
        ok |= (q2 >= lo2 - eps) & (q2 <= hi2 + eps) & (q3 >= lo3 - eps) & (q3 <= hi3 + eps)
    return ok


def _ik_planar(cfg: RobotConfig, rho: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Femur/tibia angles reaching (rho, z) in the leg plane; tries both elbow solutions."""
    l2, l3 = cfg.femur, cfg.tibia
    u = rho - cfg.coxa
    c3 = (u * u + z * z - l2 * l2 - l3 * l3) / (2 * l2 * l3)
    reach = np.abs(c3) <= 1.0 + 1e-12
    c3 = np.clip(c3, -1.0, 1.0)
    q2_out = np.full(np.broadcast(rho, z).shape, np.nan)
    q3_out = np.full_like(q2_out, np.nan)
    ok = np.zeros(q2_out.shape, dtype=bool)
    for sign in (-1.0, 1.0):  # knee folding down first: it is the robot's normal posture
        q3 = sign * np.arccos(c3)
        q2 = np.arctan2(z, u) - np.arctan2(l3 * np.sin(q3), l2 + l3 * np.cos(q3))
        q2 = (q2 + np.pi) % (2 * np.pi) - np.pi
        good = reach & _in_ranges(cfg, q2, q3) & ~ok
        q2_out = np.where(good, q2, q2_out)
        q3_out = np.where(good, q3, q3_out)
        ok |= good
    return q2_out, q3_out, ok


def _ik_leg(cfg: RobotConfig, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    q1 = np.arctan2(y, x)
    rho = np.hypot(x, y)
    q2, q3, ok = _ik_planar(cfg, rho, z)
    ok &= (q1 >= cfg.coxa_range[0] - 1e-9) & (q1 <= cfg.coxa_range[1] + 1e-9) & (rho > 0)
    q = np.stack([q1, q2, q3], axis=-1)
    q[~ok] = np.nan
    return q, ok


def _interval(a0, a1, b0, b1):
    return np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0.0, None)


def _overlap_volume(cand, boxes) -> np.ndarray:
    """Volume of box `cand` (x0, x1, b_y, z0, z1; arrays broadcast) inside the union of `boxes` (same form, y
    symmetric), by inclusion–exclusion over the few boxes before it."""
    total = 0.0
    for r in range(1, len(boxes) + 1):
        for sub in itertools.combinations(boxes, r):
            x0, x1 = max(b[0] for b in sub), min(b[1] for b in sub)
            by, z0, z1 = min(b[2] for b in sub), max(b[3] for b in sub), min(b[4] for b in sub)
            if x1 <= x0 or z1 <= z0 or by <= 0:
                continue
            v = _interval(cand[0], cand[1], x0, x1) * 2 * np.minimum(cand[2], by) * _interval(cand[3], cand[4], z0, z1)
            total = total + (-1) ** (r + 1) * v
    return total


@functools.lru_cache(maxsize=8)
def _kinematic_boxes(cfg: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """cfg.box_count leg-frame boxes [x0, x1] × [-b_y, b_y] × [z0, z1], every point of each reachable, as
    (centres (B, 3), half-sizes (B, 3)). The first: of the boxes at least cfg.box_min_height tall, the one with
    the largest horizontal footprint (ties: the taller). Each further one: of the boxes at least that tall whose
    height interval overlaps the first's (so that a foot can pass between them at some body height), the one
    that adds the most volume to the union of those before it.

    A point (x, y, z) of the leg frame is reachable iff its coxa angle atan2(y, x) is in range and
    (rho, z) = (hypot(x, y), z) lies in the planar workspace W. For a box with x0 > 0 the coxa condition is
    b_y ≤ x0 tan(45°), and the box's rho spans [x0, hypot(x1, b_y)], so the box is reachable iff that
    rho-interval times [z0, z1] lies in W. W is rasterised by IK membership; the search enumerates z-intervals,
    the rho-runs fully inside W for them, and the best (x0, x1, b_y) in each run.
    """
    if cfg.box_count < 1:
        raise ValueError(f"box_count must be at least 1, got {cfg.box_count}")
    h = cfg.box_grid
    reach = cfg.coxa + cfg.femur + cfg.tibia
    rho = np.arange(0.0, reach + h, h)
    zs = np.arange(-reach, reach + h, h)
    grid = _ik_planar(cfg, rho[:, None], zs[None, :])[2]
    rows = np.flatnonzero(grid.any(axis=0))
    tan_c = np.tan(min(-cfg.coxa_range[0], cfg.coxa_range[1]))
    boxes: list[tuple] = []
    for _ in range(cfg.box_count):
        best = (0.0, None)
        for j0 in rows:
            col = np.ones(len(rho), dtype=bool)
            for j1 in range(j0, len(zs)):
                col &= grid[:, j1]
                if not col.any():
                    break
                hz = zs[j1] - zs[j0]
                if hz < cfg.box_min_height or (boxes and (zs[j1] <= boxes[0][3] or zs[j0] >= boxes[0][4])):
                    continue
                idx = np.flatnonzero(col)
                for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
                    ra, rb = rho[run[0]], rho[run[-1]]
                    x0 = np.arange(max(ra, h), rb, h)[:, None]
                    by = np.minimum(np.linspace(0.0, rb, 64)[None, :], x0 * tan_c)
                    x1 = np.sqrt(np.maximum(rb**2 - by**2, 0.0))
                    depth = np.clip(x1 - x0, 0.0, None)
                    if boxes:
                        score = depth * 2 * by * hz - _overlap_volume((x0, x1, by, zs[j0], zs[j1]), boxes)
                    else:
                        score = depth * by * (1.0 + 1e-3 * hz)
                    if score.size and score.max() > best[0]:
                        i, k = np.unravel_index(score.argmax(), score.shape)
                        best = (score[i, k], (x0[i, 0], x1[i, k], by[i, k], zs[j0], zs[j1]))
        if best[1] is None:
            if not boxes:
                raise ValueError("the joint ranges leave no reachable box")
            raise ValueError(f"the joint ranges leave no box {len(boxes) + 1} that adds to the {len(boxes)} before")
        boxes.append(best[1])
    m = cfg.box_margin
    b = np.array(boxes)
    centers = np.stack([(b[:, 0] + b[:, 1]) / 2, np.zeros(len(b)), (b[:, 3] + b[:, 4]) / 2], axis=1)
    halves = np.stack([(b[:, 1] - b[:, 0]) / 2 - m, b[:, 2] - m, (b[:, 4] - b[:, 3]) / 2 - m], axis=1)
    if np.any(halves <= 0):
        raise ValueError("box margin exceeds the reachable box")
    return centers, halves
