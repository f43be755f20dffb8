"""The robot and its pile field as one MuJoCo model (MJCF built from `RobotConfig` and a pile array).

Robot. A free-floating trunk (a flat hexagonal box's worth of inertia) carries six legs at the hips of
`common.robot.Hexapod` (a circle of diameter `body_length`, mounting yaws `hip_yaw`). Each leg is three hinges,
exactly the kinematic chain of `Hexapod.fk_leg`: coxa yaw about the leg frame's z, femur pitch about −y (up
positive) at the coxa's end, tibia about −y (folding down negative) at the femur's end; the foot is a sphere of
`PhysicsConfig.foot_radius` centred on the tibia's tip, which is the model's foot point. Joint ranges are the
hull of Table 1's ranges (the knee rectangles of `RobotConfig.knee_configs` are the planner's business).

Masses. The single-rigid-body model the planner uses has massless legs; a real leg is not. Each leg here has
`PhysicsConfig.link_mass` (coxa, femur, tibia; default 30 + 30 + 15 g, 0.45 kg for the six legs, 15 % of the
robot), and the trunk gets the rest of `RobotConfig.mass`, so the total weight matches the plan's. The trunk's
inertia is `RobotConfig.inertia` (the legs add to it, as they would). Joints carry `armature` (reflected rotor
inertia of a geared servo) and a little damping: without armature the light links made the stiff servos
numerically unstable at millisecond steps.

Actuators. Three per joint, together one servo computed inside every physics step: a position term kp (q* − q),
a rate term kv (q̇* − q̇) and a torque input for the controller's feed-forward (Jᵀ f and leg gravity); the joint
clamps their sum to ±`torque_limit` (`actuatorfrcrange`).

Field. Each pile is a vertical cylinder of `TerrainConfig.pile_radius` from the ground to its top; pile tops are
placed `foot_radius` lower than the field's pile heights, so that a foot sphere whose centre is at a planned
foothold touches its pile's top. Only piles within `PhysicsConfig.field_radius` of the plan's CoM path are built
(the legs reach ~0.3 m from the CoM; the others cannot be touched and only cost collision time). The ground
plane lies `ground_depth` below the lowest pile.

Contacts (documented in `PhysicsConfig`): friction = the regime's μ on every geom (MuJoCo uses the larger of
the pair), condim 3 (sliding friction only), elliptic friction cones (the Coulomb cone itself, not the NLP's
linearised pyramid), `impratio` raised so friction is hard, `solref` / `solimp` stiffer than the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import RobotConfig, TerrainConfig
from common.robot import Hexapod

LEG_JOINTS = ("coxa", "femur", "tibia")


@dataclass(frozen=True)
class PhysicsConfig:
    """The simulated robot, its contacts and its servos. SI units."""

    timestep: float = 0.002
    """Physics step (s). With the armature below the stiff servos are stable at 2 ms; 1 ms gives the same
    outcomes on the plans we tried at twice the cost."""
    integrator: str = "implicitfast"
    """MuJoCo integrator; implicitfast treats the servos' damping implicitly."""
    foot_radius: float = 0.007
    """Foot sphere radius (m), centred on the kinematic foot point (common.plan.FOOT_RADIUS plans swings for
    it)."""
    trunk_half_height: float = 0.012
    """Half the thickness (m) of the trunk's collision shape, a disc just wider than the hip circle (two 3 mm
    plates 18 mm apart around the servos): the planner does not look at the body's clearance over piles."""
    link_mass: tuple[float, float, float] = (0.03, 0.03, 0.015)
    """Coxa, femur and tibia masses (kg) of each leg: a femur servo at the coxa, a tibia servo at the femur's
    end, and a light tibia. Six legs: 0.45 kg of the robot's mass; the trunk carries the rest."""
    armature: float = 0.005
    """Reflected rotor inertia per joint (kg m²)."""
    joint_damping: float = 0.05
    """Passive viscous damping per joint (N m s/rad), a servo's gear friction."""
    kp: float = 100.0
    """Position servo stiffness (N m/rad)."""
    kv: float = 3.0
    """Servo rate gain (N m s/rad), on the rate error q̇* − q̇."""
    torque_limit: float = 6.0
    """Largest torque (N m) a joint's servo applies, ± (a strong hobby servo; a 3 kg robot on three legs
    needs ~2 N m at the femur)."""
    friction_scale: float = 1.0
    """MuJoCo's friction coefficient over the plan's μ. 1 is the experiment; other values are for A/Bs of the
    friction model (√2 ≈ 1.414 gives the Coulomb cone that contains the NLP's linearised pyramid)."""
    friction_torsion: float = 0.002
    """Torsional friction coefficient (m) (condim 3 ignores it; kept for condim 4 experiments)."""
    condim: int = 3
    """Contact dimensionality: 3 = normal + two sliding directions."""
    cone: str = "elliptic"
    """Friction cone: "elliptic" (Coulomb) or "pyramidal" (MuJoCo's inscribed pyramid)."""
    impratio: float = 10.0
    """Ratio of frictional to normal constraint impedance; > 1 makes friction harder (less creep)."""
    solref: tuple[float, float] = (0.004, 1.0)
    """Contact (time constant s, damping ratio): stiffer than MuJoCo's 0.02 s, ≥ 2 timesteps."""
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    """Contact impedance (dmin, dmax, width m)."""
    pile_height_noise: float = 0.0
    """Each pile top is built this much (m) off its mapped height at most, uniformly at random (seed
    `pile_noise_seed`): a map error the planner does not know (the robustness table, deploy.transfer --perturb)."""
    pile_noise_seed: int = 0
    """Seed of those offsets (drawn over the piles in field order)."""
    field_radius: float = 0.45
    """Piles farther than this (m) from every planned CoM are left out of the model."""
    ground_depth: float = 0.1
    """The ground plane lies this far (m) below the lowest pile top."""


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def robot_xml(robot: RobotConfig, phys: PhysicsConfig, mu: float) -> str:
    """The trunk and six legs as an MJCF <body> (free joint), and the actuators, as (body_xml, actuator_xml)."""
    h = Hexapod(robot)
    leg_mass = sum(phys.link_mass)
    trunk_mass = robot.mass - 6 * leg_mass
    if trunk_mass <= 0:
        raise ValueError(f"legs of {leg_mass} kg each leave no mass for a {robot.mass} kg robot")
    r = robot.body_length / 2
    fr = f'friction="{mu:.6g} {phys.friction_torsion:.6g} 0.0001"'
    legs, servos, rates, motors = [], [], [], []  # actuators grouped by kind: ctrl[0:18], [18:36], [36:54]
    lim = f'actuatorfrcrange="{-phys.torque_limit:.6g} {phys.torque_limit:.6g}"'
    m_c, m_f, m_t = phys.link_mass
    (lo2, hi2) = (min(k[0] for k in robot.knee_configs), max(k[1] for k in robot.knee_configs))
    (lo3, hi3) = (min(k[2] for k in robot.knee_configs), max(k[3] for k in robot.knee_configs))
    for i, yaw in enumerate(h.hip_yaw):
        n = i + 1
        hip = h.hip_position[i]
        legs.append(f"""
    <body name="leg{n}_coxa" pos="{_f(hip)}" euler="0 0 {yaw:.9g}">
      <joint name="leg{n}_coxa" axis="0 0 1" range="{_f(robot.coxa_range)}" {lim}/>
      <geom name="leg{n}_coxa" type="capsule" fromto="0 0 0 {robot.coxa:.9g} 0 0" size="0.008" mass="{m_c:.6g}"
            contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/>
      <body name="leg{n}_femur" pos="{robot.coxa:.9g} 0 0">
        <joint name="leg{n}_femur" axis="0 -1 0" range="{lo2:.9g} {hi2:.9g}" {lim}/>
        <geom name="leg{n}_femur" type="capsule" fromto="0 0 0 {robot.femur:.9g} 0 0" size="0.007"
              mass="{m_f:.6g}" contype="2" conaffinity="1" rgba="0.25 0.45 0.75 1"/>
        <body name="leg{n}_tibia" pos="{robot.femur:.9g} 0 0">
          <joint name="leg{n}_tibia" axis="0 -1 0" range="{lo3:.9g} {hi3:.9g}" {lim}/>
          <geom name="leg{n}_tibia" type="capsule" fromto="0 0 0 {robot.tibia - phys.foot_radius:.9g} 0 0"
                size="0.005" mass="{m_t * 0.8:.6g}" contype="2" conaffinity="1" rgba="0.85 0.55 0.2 1"/>
          <geom name="leg{n}_foot" type="sphere" pos="{robot.tibia:.9g} 0 0" size="{phys.foot_radius:.9g}"
                mass="{m_t * 0.2:.6g}" {fr} condim="{phys.condim}" contype="4" conaffinity="1" rgba="0.1 0.1 0.1 1"/>
          <site name="leg{n}_foot" pos="{robot.tibia:.9g} 0 0" size="0.002"/>
        </body>
      </body>
    </body>""")
        for j in LEG_JOINTS:
            servos.append(f'<position name="leg{n}_{j}_servo" joint="leg{n}_{j}" kp="{phys.kp:.6g}"/>')
            rates.append(f'<velocity name="leg{n}_{j}_rate" joint="leg{n}_{j}" kv="{phys.kv:.6g}"/>')
            motors.append(f'<motor name="leg{n}_{j}_ff" joint="leg{n}_{j}"/>')
    ix, iy, iz = robot.inertia
    body = f"""
  <body name="trunk" pos="0 0 0.5">
    <freejoint name="trunk"/>
    <inertial pos="0 0 0" mass="{trunk_mass:.9g}" diaginertia="{ix:.9g} {iy:.9g} {iz:.9g}"/>
    <geom name="trunk" type="cylinder" size="{r + 0.005:.9g} {phys.trunk_half_height:.9g}" contype="2" conaffinity="1" mass="0"
          rgba="0.55 0.6 0.65 1"/>
    <site name="imu" pos="0 0 0" size="0.005"/>
    {''.join(legs)}
  </body>"""
    return body, "\n    ".join(servos + rates + motors)


def field_xml(piles: np.ndarray, radius: float, phys: PhysicsConfig, mu: float) -> tuple[str, float]:
    """Pile cylinders (tops `foot_radius` below the pile heights) and the ground, as (xml, ground z)."""
    piles = np.asarray(piles, dtype=float).reshape(-1, 3)
    top = piles[:, 2] - phys.foot_radius
    if phys.pile_height_noise:
        noise = np.random.default_rng(phys.pile_noise_seed).uniform(-1.0, 1.0, len(piles))
        top = top + phys.pile_height_noise * noise
    ground = (top.min() if len(top) else 0.0) - phys.ground_depth
    fr = f'friction="{mu:.6g} {phys.friction_torsion:.6g} 0.0001"'
    geoms = [f'<geom name="ground" type="plane" size="5 5 0.1" pos="0 0 {ground:.9g}" {fr} contype="1" '
             f'conaffinity="6" rgba="0.35 0.4 0.35 1"/>']
    for k, (p, zt) in enumerate(zip(piles, top)):
        half = (zt - ground) / 2
        geoms.append(f'<geom name="pile{k}" type="cylinder" size="{radius:.9g} {half:.9g}" '
                     f'pos="{p[0]:.9g} {p[1]:.9g} {ground + half:.9g}" {fr} condim="{phys.condim}" contype="1" '
                     f'conaffinity="6" rgba="0.65 0.5 0.35 1"/>')
    return "\n    ".join(geoms), ground


def build_xml(robot: RobotConfig, piles: np.ndarray, terrain: TerrainConfig | None = None,
              phys: PhysicsConfig | None = None, mu: float | None = None) -> str:
    """The whole MJCF: options, the field (`piles` (n, 3), world, the pile tops) and the robot."""
    phys = phys or PhysicsConfig()
    terrain = terrain or TerrainConfig()
    mu = (robot.friction if mu is None else mu) * phys.friction_scale
    body, acts = robot_xml(robot, phys, mu)
    field, _ = field_xml(piles, terrain.pile_radius, phys, mu)
    return f"""<mujoco model="hexapod on piles">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{phys.timestep:.9g}" integrator="{phys.integrator}" cone="{phys.cone}"
          impratio="{phys.impratio:.6g}" gravity="0 0 {-robot.gravity:.9g}"/>
  <default>
    <joint armature="{phys.armature:.9g}" damping="{phys.joint_damping:.9g}"/>
    <geom solref="{_f(phys.solref)}" solimp="{_f(phys.solimp)}"/>
  </default>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/></visual>
  <worldbody>
    <light pos="0.6 0.6 2.5" dir="0 0 -1" directional="true"/>
    {field}
    {body}
  </worldbody>
  <actuator>
    {acts}
  </actuator>
</mujoco>"""


def nearby_piles(piles: np.ndarray, path_xy: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the piles within `radius` (horizontal) of any point of `path_xy` (m, 2)."""
    piles, path_xy = np.asarray(piles, float), np.asarray(path_xy, float).reshape(-1, 2)
    d2 = ((piles[None, :, :2] - path_xy[:, None, :]) ** 2).sum(-1).min(0)
    return np.flatnonzero(d2 <= radius * radius)
