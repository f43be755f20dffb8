"""The tracking controller that executes a plan on the simulated robot.

What it reads is what the robot could know: its own joint angles and rates (encoders), its trunk's pose and
twist (a state estimator: IMU plus localisation), and the plan. It never reads contact forces, pile geometry or
the simulator's contact list, and it never moves the robot except through its 18 joint actuators.

Per control tick (`control_period`: 8 ms, or less so that a step has at least 30 ticks; the servos run inside
every physics step):

- **Where the plan is.** The planned CoM and attitude at time t of step j, linearly interpolated between the
  motion's nodes (the NLP's explicit-Euler path is piecewise linear in position), and the planned stance force
  of the current interval (piecewise constant, as in the NLP).
- **Stance legs** hold the body on the feet where they actually are: at the start of each step every stance
  foot's position is latched from forward kinematics at the measured pose (its "anchor"), and its joint target
  is IK of the anchor seen from the *planned* body pose, R_planᵀ (anchor − r_plan). If the feet stay put, the
  servos carry the trunk along the planned path.
- **Swing legs** follow the plan's lift rule (`common.plan.swing_point`) from where the foot lifted off to its
  planned foothold, aimed from the *measured* body pose, R_measᵀ (p(t) − r_meas), so that a body that lags or
  leads the plan still puts the foot on its pile.
- **Servos**: kp (q* − q) + kv (q̇* − q̇) on those IK targets (`PhysicsConfig.kp`, `kv`; q̇* the difference of
  successive targets within a step), plus a feed-forward torque per joint: −Jᵢᵀ fᵢ for stance leg i (J the
  foot's world-frame Jacobian over its three joints at the measured configuration, f the plan's force of the
  ground on that foot), so the servos need no error to carry the planned load, and the legs' own gravity and
  velocity terms (the model's bias forces at the measured state).

A swing target IK cannot reach from the measured pose is aimed from the planned pose instead (the plan's swing
path is reachable from there at its samples); a target still out of reach keeps the leg's previous one.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from common.plan import rotations, swing_point, swing_shape
from common.robot import Hexapod, euler_to_matrix


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and rates of the tracking controller (the servo gains are `PhysicsConfig.kp` / `kv`)."""

    period: float = 0.008
    """Longest control period (s): targets and feed-forward are recomputed at least this often (125 Hz)."""
    min_ticks: int = 30
    """Fewest control ticks per plan step: a fast gait gets a shorter period (T = 0.12 s: 4 ms)."""
    feedforward: bool = True
    """Add −Jᵀ f of the planned stance forces to the servos."""
    rate_reference: bool = True
    """Give the servos' rate term the targets' rate q̇* (difference of successive targets within a step);
    without it the rate term damps q̇ itself and a moving target lags by kv q̇* / kp (30 ms at the defaults)."""
    gravity_compensation: bool = True
    """Add the legs' own bias forces (gravity, velocity terms) at the measured state."""
    settle_s: float = 0.5
    """Time (s) the robot holds its start pose before the first step (the plan starts at rest)."""
    inertia_feedforward: bool = True
    """Add the legs' inertial torques M_legs q̈* for the targets' acceleration (second difference of successive
    targets within a step; the joint block of MuJoCo's mass matrix at the measured state), so the swing legs
    follow the lift rule's path in time and their reaction on the trunk is the one the planner modelled. On
    validation seed 2 (dynamic E1/600, 30 episodes): a policy trained under the legs' mass 16 → 22 transferred,
    the shipped one 21 → 21, the shipped default-regime E2/600 28 → 28 (docs/physics.md)."""
    latency_ticks: int = 0
    """Control ticks between a command's computation and its reaching the servos (the robustness table's
    latency, deploy.transfer --perturb): each tick applies the command computed that many ticks before."""


def _span(ids) -> slice:
    """The 18 joint (or actuator) addresses of the legs as one slice (physics.model lays them out so)."""
    ids = list(ids)
    if ids != list(range(ids[0], ids[0] + len(ids))):
        raise ValueError("the legs' joints or actuators are not contiguous in the model")
    return slice(ids[0], ids[0] + len(ids))


def control_period(cfg: ControllerConfig, timestep: float, durations) -> int:
    """Physics steps per control tick: the period is at most cfg.period and gives every step at least
    cfg.min_ticks ticks, in whole physics steps."""
    shortest = min(durations) if len(durations) else cfg.period
    return max(1, int(min(cfg.period, shortest / cfg.min_ticks) / timestep + 1e-9))


def quat_to_euler(q) -> np.ndarray:
    """(roll, pitch, yaw) of a MuJoCo quaternion (w, x, y, z), for R = Rz(yaw) Ry(pitch) Rx(roll)."""
    w, x, y, z = (float(v) for v in q)  # scalar math: numpy's per-call cost dominates on four numbers
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def euler_to_quat(e) -> np.ndarray:
    r, p, y = (float(v) / 2 for v in e)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


class PlanTrack:
    """The plan on the controller's tick grid: per step, the planned pose, its rotation and the stance forces."""

    def __init__(self, plan: dict, timestep: float, n_sub: int):
        self.steps = plan["steps"]
        self.timestep, self.n_sub = timestep, n_sub
        self.durations = np.array([s["motion"]["t"][-1] for s in self.steps], dtype=float)
        self.starts = np.concatenate([[0.0], np.cumsum(self.durations)])
        self.total = float(self.starts[-1])

    def ticks(self, j: int) -> dict:
        """Step j on its control ticks: "sub" (n,) the physics steps of each (n_sub, the last one what is left of
        the step's round(T / timestep)), "dt" (n,) their durations, "tau" the normalised time at each tick's end
        (what the servos aim at), "com" / "euler" (n, 3) and "rot" (n, 3, 3) the planned pose there (linear
        between the nodes, as the NLP's explicit Euler path), "forces" (n, 3, 3) the planned stance forces of the
        interval holding the tick's middle."""
        m, dur = self.steps[j]["motion"], self.durations[j]
        total = max(1, int(round(dur / self.timestep)))
        sub = np.full(-(-total // self.n_sub), self.n_sub)
        sub[-1] = total - self.n_sub * (len(sub) - 1)
        n, dt = len(sub), sub * self.timestep
        t_end = np.minimum(np.cumsum(sub) * (dur / total), dur)
        ts = np.asarray(m["t"], float)
        com, eul = np.asarray(m["com"], float), np.asarray(m["euler"], float)
        com_t = np.stack([np.interp(t_end, ts, com[:, a]) for a in range(3)], axis=1)
        eul_t = np.stack([np.interp(t_end, ts, eul[:, a]) for a in range(3)], axis=1)
        f = np.asarray(m["stance_forces"], float)
        k = np.clip(np.searchsorted(ts, t_end - dt / 2, side="right") - 1, 0, len(f) - 1)
        return {"n": n, "sub": sub, "dt": dt, "tau": t_end / dur, "com": com_t, "euler": eul_t,
                "rot": rotations(eul_t), "forces": f[k]}


class TrackingController:
    """Joint targets and feed-forward torques from a plan (module docstring). One per executed episode."""

    def __init__(self, model: mujoco.MjModel, robot: Hexapod, plan: dict, timestep: float, n_sub: int,
                 cfg: ControllerConfig | None = None):
        self.m, self.robot, self.cfg = model, robot, cfg or ControllerConfig()
        self.period = timestep * n_sub
        self.track = PlanTrack(plan, timestep, n_sub)
        names = [f"leg{i + 1}_{j}" for i in range(6) for j in ("coxa", "femur", "tibia")]
        self.qadr = _span([model.jnt_qposadr[model.joint(n).id] for n in names])
        self.dadr = _span([model.jnt_dofadr[model.joint(n).id] for n in names])
        self.servo = _span([model.actuator(f"{n}_servo").id for n in names])
        self.rate = _span([model.actuator(f"{n}_rate").id for n in names])
        self.ff = _span([model.actuator(f"{n}_ff").id for n in names])
        self._d0 = self.dadr.start
        self.sites = np.array([model.site(f"leg{i + 1}_foot").id for i in range(6)])
        self.anchor = np.zeros((6, 3))
        self.q_target = np.zeros((6, 3))
        self.step = -1
        self._jac = np.zeros((3, model.nv))
        self._swing_end = np.zeros((6, 3))
        self._apex = np.zeros(6)
        self._q_prev, self._rate_prev = None, None
        self._mass = np.zeros((model.nv, model.nv))
        self._sent = collections.deque(maxlen=self.cfg.latency_ticks + 1)  # commands on their way to the servos

    # ----- what the robot knows -------------------------------------------------------------------------------
    @staticmethod
    def body_pose(d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return d.qpos[0:3].copy(), quat_to_euler(d.qpos[3:7])

    def feet_estimate(self, d: mujoco.MjData) -> np.ndarray:
        """World feet from forward kinematics of the measured joints at the measured trunk pose."""
        com, eul = self.body_pose(d)
        q = d.qpos[self.qadr].reshape(6, 3)
        return com + np.stack([self.robot.fk(i, q[i]) for i in range(6)]) @ euler_to_matrix(eul).T

    # ----- control ----------------------------------------------------------------------------------------------
    def _ik(self, feet_body: np.ndarray, legs=range(6)) -> list[int]:
        """Joint targets for body-frame feet (6, 3) of `legs`; the legs whose target is out of range keep their
        last one and are returned."""
        p_leg = np.einsum("kab,kb->ka", self.robot.leg_rot, feet_body - self.robot.hip_position)
        missed = []
        for leg in legs:
            q = self._ik_one(*p_leg[leg].tolist())
            if q is None:
                missed.append(leg)
            else:
                self.q_target[leg] = q
        return missed

    def _ik_one(self, x: float, y: float, z: float):
        """`Hexapod.ik_leg` for one foot in scalar math (the same solutions, knee down first): this runs 6
        times per control tick, where numpy's per-call cost would dominate."""
        c = self.robot.cfg
        q1 = math.atan2(y, x)
        if not c.coxa_range[0] - 1e-9 <= q1 <= c.coxa_range[1] + 1e-9:
            return None
        u = math.hypot(x, y) - c.coxa
        c3 = (u * u + z * z - c.femur ** 2 - c.tibia ** 2) / (2 * c.femur * c.tibia)
        if abs(c3) > 1.0 + 1e-12:
            return None
        a3 = math.acos(max(-1.0, min(1.0, c3)))
        for q3 in (-a3, a3):
            q2 = math.atan2(z, u) - math.atan2(c.tibia * math.sin(q3), c.femur + c.tibia * math.cos(q3))
            q2 = (q2 + math.pi) % (2 * math.pi) - math.pi
            for lo2, hi2, lo3, hi3 in c.knee_configs:
                if lo2 - 1e-9 <= q2 <= hi2 + 1e-9 and lo3 - 1e-9 <= q3 <= hi3 + 1e-9:
                    return q1, q2, q3
        return None

    def hold(self, d: mujoco.MjData, com, euler, feet) -> None:
        """Targets that hold the trunk at (com, euler) over world feet (6, 3), no feed-forward but gravity."""
        self._ik((np.asarray(feet, float) - com) @ euler_to_matrix(euler))
        self._apply(d, None, None, self.period)

    def begin_step(self, d: mujoco.MjData, j: int) -> int:
        """Latch step j: every foot's anchor is where it is now (stance: held; swing: its lift-off point), and
        the step's targets on the tick grid. Returns the step's number of ticks."""
        s = self.track.steps[j]
        self.step = j
        self._q_prev = self._rate_prev = None  # targets jump where the feet's roles change: no rate across steps
        self.anchor = self.feet_estimate(d)
        self.stance, self.swing = np.asarray(s["stance_legs"]) - 1, np.asarray(s["swing_legs"]) - 1
        self.plan_ticks = tk = self.track.ticks(j)
        end, apex = np.asarray(s["feet"], float), s["motion"]["swing_apex_z"]
        bulge, rise = swing_shape(s["motion"])
        self.swing_world = np.stack([swing_point(self.anchor[leg], end[leg], apex[i], tk["tau"], bulge[i], rise[i])
                                     for i, leg in enumerate(self.swing)], axis=1)  # (n, 3, 3)
        return tk["n"]

    def control(self, d: mujoco.MjData, k: int) -> None:
        """Servo targets and feed-forward for tick k of the current step."""
        tk = self.plan_ticks
        com_m, eul_m = self.body_pose(d)
        body = np.empty((6, 3))
        body[self.stance] = (self.anchor[self.stance] - tk["com"][k]) @ tk["rot"][k]
        r_m = euler_to_matrix(eul_m)
        body[self.swing] = (self.swing_world[k] - com_m) @ r_m
        missed = [leg for leg in self._ik(body) if leg in self.swing]
        if missed:  # out of reach from the measured pose (the path runs along the workspace's edge): the plan's
            rows = [list(self.swing).index(leg) for leg in missed]
            body[missed] = (self.swing_world[k, rows] - tk["com"][k]) @ tk["rot"][k]
            self._ik(body, missed)
        self._apply(d, self.stance, tk["forces"][k], tk["dt"][k])

    def _apply(self, d: mujoco.MjData, stance, forces, dt: float) -> None:
        q = self.q_target.ravel().copy()
        rate = (q - self._q_prev) / dt if self._q_prev is not None else 0.0
        accel = (rate - self._rate_prev) / dt if self._rate_prev is not None else None
        self._q_prev, self._rate_prev = q.copy(), (rate if self._q_prev is not None else None)
        tau = np.zeros(18)
        if self.cfg.gravity_compensation:
            tau += d.qfrc_bias[self.dadr]
        if self.cfg.feedforward and stance is not None:
            for leg, f in zip(stance, forces):
                mujoco.mj_jacSite(self.m, d, self._jac, None, self.sites[leg])
                c = self._d0 + 3 * leg
                tau[3 * leg:3 * leg + 3] -= f @ self._jac[:, c:c + 3]
        if self.cfg.inertia_feedforward and accel is not None:
            mujoco.mj_fullM(self.m, d, self._mass)
            block = self._mass[self.dadr, self.dadr]
            tau += block @ accel
        self._sent.append((q, rate if self.cfg.rate_reference else 0.0, tau))
        d.ctrl[self.servo], d.ctrl[self.rate], d.ctrl[self.ff] = self._sent[0]  # the oldest still on its way

