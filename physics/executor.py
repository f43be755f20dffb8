"""Execute one plan (schema 2) in MuJoCo and judge whether it transferred.

The executor builds the model (`physics.model`), puts the robot at the plan's start pose a few millimetres above
its footholds, lets it settle under the controller, then runs the controller (`physics.controller`) through every
step and watches the simulated truth, which the controller never reads:

- slip: a stance foot's contact point moves more than `Tolerances.slip` horizontally during a step;
- lift-off: a stance foot rises more than `Tolerances.lift` during a step;
- missed pile: at the end of a step a swing foot is not on its planned pile (not touching that pile's cylinder,
  or its centre farther than the pile radius from the pile's axis);
- fall: roll or pitch more than `Tolerances.attitude` from the plan, or the trunk or a leg link (anything but a
  foot) touches a pile or the ground — the run stops there;
- drift: the final CoM more than `Tolerances.drift` from the plan's final CoM.

An episode *transfers* if none of these happened and the executed CoM ends in the target area. Its outcome is
the first failure in time ("transferred" if none; "missed_target" if the execution was clean but the executed
CoM ended outside the target area, which is where a plan that did not reach the target ends).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from common.config import TerrainConfig
from common.plan import robot_from_plan
from common.robot import Hexapod, euler_to_matrix
from physics.controller import ControllerConfig, TrackingController, control_period, euler_to_quat, quat_to_euler
from physics.model import PhysicsConfig, build_xml, nearby_piles

OUTCOMES = ("transferred", "slip", "lift_off", "missed_pile", "fall", "drift", "missed_target")


@dataclass(frozen=True)
class Tolerances:
    """What 'executes within tolerances' means (issue 26's taxonomy)."""

    slip: float = 0.005
    """Largest horizontal slide (m) of a stance foot within one step."""
    lift: float = 0.005
    """Largest rise (m) of a stance foot within one step."""
    attitude: float = math.radians(10.0)
    """Largest roll or pitch error (rad) against the plan."""
    drift: float = 0.020
    """Largest distance (m) between the executed and planned final CoM."""
    contact: float = 0.001
    """A landed foot is on its pile if the sphere is within this distance (m) of the pile's cylinder."""


@dataclass
class Execution:
    """The result of executing one plan."""

    outcome: str
    transferred: bool
    events: list[dict] = field(default_factory=list)
    """Every tolerance violation seen: {"kind", "step" (1-based), "t", "leg" (1-based or None), "value"}."""
    steps_executed: int = 0
    slip_max_mm: float = 0.0
    lift_max_mm: float = 0.0
    landing_max_mm: float = 0.0
    """Largest horizontal distance of a landed swing foot from its pile's axis."""
    com_rms_mm: float = 0.0
    """RMS of the executed CoM's distance from the planned one over the run."""
    attitude_max_deg: float = 0.0
    final_com_error_mm: float = 0.0
    final_target_dist_mm: float = 0.0
    sim_s: float = 0.0
    """Simulated time (s), the settling before the first step included."""
    wall_s: float = 0.0
    torque_max: float = 0.0
    """Largest servo + feed-forward torque (N m) any joint applied."""
    trace: dict | None = None
    """With `trace=True`: {"t", "com", "com_plan", "euler", "euler_plan", "qpos"} per control tick (plan time,
    executed and planned CoM and attitude, MuJoCo's qpos), for pictures."""

    @property
    def rtf(self) -> float:
        return self.sim_s / max(self.wall_s, 1e-9)

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "trace"}
        out["rtf"] = self.rtf
        return out


class Simulation:
    """One plan's MuJoCo model and data, the controller and the bookkeeping of `execute`."""

    def __init__(self, plan: dict, piles: np.ndarray, phys: PhysicsConfig | None = None,
                 ctrl: ControllerConfig | None = None, terrain: TerrainConfig | None = None,
                 robot: Hexapod | None = None, mu: float | None = None):
        self.plan, self.phys, self.ctrl_cfg = plan, phys or PhysicsConfig(), ctrl or ControllerConfig()
        self.terrain = terrain or TerrainConfig()
        self.robot = robot or robot_from_plan(plan)
        cfg = self.robot.cfg
        self.mu = cfg.friction if mu is None else mu
        path = [plan["start"]["com"][:2]] + [c[:2] for s in plan["steps"] for c in s["motion"]["com"]]
        piles = np.asarray(piles, float).reshape(-1, 3)
        self.pile_index = nearby_piles(piles, np.asarray(path), self.phys.field_radius)
        self.piles = piles
        xml = build_xml(cfg, piles[self.pile_index], self.terrain, self.phys, self.mu)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        durations = [st["motion"]["t"][-1] for st in plan["steps"]]
        self.n_sub = control_period(self.ctrl_cfg, self.phys.timestep, durations)
        self.ctrl = TrackingController(self.model, self.robot, plan, self.phys.timestep, self.n_sub, self.ctrl_cfg)
        m = self.model
        self.pile_geom = {int(k): m.geom(f"pile{i}").id for i, k in enumerate(self.pile_index)}
        self.foot_geom = np.array([m.geom(f"leg{i + 1}_foot").id for i in range(6)])
        self._env = np.zeros(m.ngeom, bool)
        self._env[list(self.pile_geom.values()) + [m.geom("ground").id]] = True
        self._body = np.zeros(m.ngeom, bool)
        self._body[[m.geom(n).id for n in ["trunk"] + [f"leg{i + 1}_{p}" for i in range(6)
                                                      for p in ("femur", "tibia")]]] = True
        self._vel = np.zeros(6)

    # ----- truth (never given to the controller) -------------------------------------------------------------
    def feet(self) -> np.ndarray:
        """World positions of the foot spheres' centres (the kinematic foot points)."""
        return self.data.site_xpos[self.ctrl.sites].copy()

    def sliding_velocity(self, legs) -> np.ndarray:
        """(k, 2) horizontal velocity (m/s) of each foot's material point at the bottom of its sphere (where it
        touches a flat pile top): the sliding velocity of a foot in contact. A foot that rolls on its pile (the
        tibia turning over a fixed contact) has none, although its sphere's centre moves."""
        out = np.empty((len(legs), 2))
        r = self.phys.foot_radius
        for i, leg in enumerate(legs):
            mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_GEOM, int(self.foot_geom[leg]),
                                     self._vel, 0)
            w, v = self._vel[:3], self._vel[3:]
            out[i] = v[0] - w[1] * r, v[1] + w[0] * r  # v + ω × (−r e_z)
        return out

    def body_hits(self) -> bool:
        """A non-foot part of the robot touches a pile or the ground."""
        g = self.data.contact.geom
        return bool(np.any((self._body[g[:, 0]] & self._env[g[:, 1]]) | (self._body[g[:, 1]] & self._env[g[:, 0]])))

    def on_pile(self, leg: int, pile: int) -> bool:
        """The foot sphere touches (within `Tolerances.contact`) the cylinder of its planned pile."""
        target = self.pile_geom.get(int(pile))
        if target is None:
            return False
        return mujoco.mj_geomDistance(self.model, self.data, int(self.foot_geom[leg]), target, 0.01, None) <= \
            self.tol.contact
    # ----- running -------------------------------------------------------------------------------------------
    def place_start(self) -> None:
        """The trunk at the plan's start pose, 3 mm high, joints by IK of the start feet (legs the start pose
        cannot reach: folded under the box centre), then `settle_s` of holding that pose."""
        start = self.plan["start"]
        com, eul = np.asarray(start["com"], float), np.asarray(start["euler"], float)
        feet = np.asarray(start["feet"], float).copy()
        q = self.robot.joint_angles(feet, com, eul)
        bad = ~np.isfinite(q).all(axis=1)
        if bad.any():  # lift an unreachable leg over the centre of its box
            centre = com + self.robot.box_center[bad] @ euler_to_matrix(eul).T
            feet[bad] = centre + np.array([0.0, 0.0, 0.02])
        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[0:3] = com + np.array([0.0, 0.0, 0.003])
        d.qpos[3:7] = euler_to_quat(eul)
        q = self.robot.joint_angles(feet, com, eul)
        d.qpos[self.ctrl.qadr] = np.nan_to_num(q.ravel())
        mujoco.mj_forward(self.model, d)
        for _ in range(int(round(self.ctrl_cfg.settle_s / (self.n_sub * self.phys.timestep)))):
            self.ctrl.hold(d, com, eul, feet)
            mujoco.mj_step(self.model, d, nstep=self.n_sub)

    def execute(self, tol: Tolerances | None = None, trace: bool = False) -> Execution:
        """Settle at the start pose, run every step of the plan under the controller, judge (module docstring)."""
        self.tol = tol = tol or Tolerances()
        plan, d, track = self.plan, self.data, self.ctrl.track
        t_wall = time.perf_counter()
        self.place_start()
        w = _Watch(trace)
        for j, s in enumerate(plan["steps"]):
            if not self._run_step(j, s, w):
                break
        com_final = d.qpos[0:3].copy()
        plan_final = np.asarray(plan["steps"][-1]["com"] if plan["steps"] else plan["start"]["com"], float)
        final_err = float(np.linalg.norm(com_final - plan_final))
        target_dist = float(np.linalg.norm(com_final[:2] - np.asarray(plan["target"]["xy"], float)))
        if not w.fell and final_err > tol.drift:
            w.events.append(_event("drift", len(plan["steps"]) - 1, track.total, None, final_err))
        transferred = not w.events and target_dist <= float(plan["target"]["radius"])
        outcome = w.events[0]["kind"] if w.events else "transferred" if transferred else "missed_target"
        return Execution(
            outcome=outcome, transferred=transferred, events=w.events, steps_executed=w.done,
            slip_max_mm=1e3 * w.slip_max, lift_max_mm=1e3 * w.lift_max, landing_max_mm=1e3 * w.land_max,
            com_rms_mm=1e3 * math.sqrt(w.err2 / max(w.n, 1)), attitude_max_deg=math.degrees(w.att_max),
            final_com_error_mm=1e3 * final_err, final_target_dist_mm=1e3 * target_dist,
            sim_s=float(d.time), wall_s=time.perf_counter() - t_wall, torque_max=w.torque, trace=w.rec)

    def _run_step(self, j: int, s: dict, w: "_Watch") -> bool:
        """Execute step j under the controller, watching it; False if the robot fell (the run stops)."""
        d, tol, track = self.data, self.tol, self.ctrl.track
        stance, swing = np.asarray(s["stance_legs"]) - 1, np.asarray(s["swing_legs"]) - 1
        t0 = float(track.starts[j])
        self.ctrl.begin_step(d, j)
        tk = self.ctrl.plan_ticks
        start_z = self.feet()[stance, 2]
        slide = np.zeros((3, 2))
        for k in range(tk["n"]):
            self.ctrl.control(d, k)
            mujoco.mj_step(self.model, d, nstep=int(tk["sub"][k]))
            t = t0 + tk["tau"][k] * track.durations[j]
            w.torque = max(w.torque, float(np.abs(d.qfrc_actuator[self.ctrl.dadr]).max()))
            com_m, eul_m = d.qpos[0:3], quat_to_euler(d.qpos[3:7])
            w.err2 += float(np.sum((com_m - tk["com"][k]) ** 2))
            w.n += 1
            att = float(np.abs(_wrap(eul_m[:2] - tk["euler"][k, :2])).max())
            w.att_max = max(w.att_max, att)
            slide += self.sliding_velocity(stance) * tk["dt"][k]  # net slide: contact jitter cancels out
            slid = np.sqrt((slide * slide).sum(axis=1))
            rise = d.site_xpos[self.ctrl.sites[stance], 2] - start_z
            w.slip_max, w.lift_max = max(w.slip_max, float(slid.max())), max(w.lift_max, float(rise.max()))
            for kind, values, limit in (("slip", slid, tol.slip), ("lift_off", rise, tol.lift)):
                for leg, v in zip(stance, values):
                    if v > limit and not _seen(w.events, kind, j, leg):
                        w.events.append(_event(kind, j, t, leg, v))
            if w.rec is not None:
                for key, v in zip(w.rec, (t, com_m.tolist(), tk["com"][k].tolist(), eul_m.tolist(),
                                          tk["euler"][k].tolist(), d.qpos.tolist())):
                    w.rec[key].append(v)
            if att > tol.attitude or self.body_hits():
                w.events.append(_event("fall", j, t, None, att))
                w.fell = True
                return False
        w.done = j + 1
        feet = self.feet()
        for leg, pile in zip(swing, s["swing_piles"]):
            dist = float(np.linalg.norm(feet[leg, :2] - self.piles[int(pile), :2]))
            w.land_max = max(w.land_max, dist)
            if dist > self.terrain.pile_radius or not self.on_pile(leg, pile):
                w.events.append(_event("missed_pile", j, t0 + track.durations[j], leg, dist))
        return True


@dataclass
class _Watch:
    """What `Simulation.execute` accumulates over the ticks of a run."""

    trace: bool
    events: list = field(default_factory=list)
    err2: float = 0.0
    n: int = 0
    att_max: float = 0.0
    slip_max: float = 0.0
    lift_max: float = 0.0
    land_max: float = 0.0
    torque: float = 0.0
    fell: bool = False
    done: int = 0
    rec: dict | None = None

    def __post_init__(self):
        if self.trace:
            self.rec = {k: [] for k in ("t", "com", "com_plan", "euler", "euler_plan", "qpos")}


def execute_plan(plan: dict, piles: np.ndarray, **kw) -> Execution:
    """Build the simulation of `plan` on the field `piles` (n, 3) and execute it (`Simulation` keywords:
    phys, ctrl, terrain, robot, mu; `tol`, `trace` go to `execute`)."""
    tol, trace = kw.pop("tol", None), kw.pop("trace", False)
    return Simulation(plan, piles, **kw).execute(tol, trace)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _event(kind: str, j: int, t: float, leg, value: float) -> dict:
    return {"kind": kind, "step": j + 1, "t": round(float(t), 4), "leg": None if leg is None else int(leg) + 1,
            "value": float(value)}


def _seen(events: list[dict], kind: str, j: int, leg: int) -> bool:
    return any(e["kind"] == kind and e["step"] == j + 1 and e["leg"] == leg + 1 for e in events)
