"""The legs' mass in the planner's dynamics: the wrench six moving legs put on the trunk during one step.

The single rigid body of the TFM (feasibility_workers/tfm.py) is the trunk at r with the whole robot's mass M
and the trunk's inertia I. The legs are point masses m_l at the link centres the MuJoCo model uses
(physics/model.py: coxa and femur at their middles, the tibia's 80 % at the middle of its capsule, which stops at
the foot sphere, and 20 % at the foot), each
RobotConfig.leg_mass × LINK_SHARES. With y_l = x_l − r a mass's position relative to the trunk's CoM, the whole
robot's Newton–Euler equations for point-mass legs are, exactly,

    M r̈ = Σ f − M g e_z + ΔF,                                   ΔF = −Σ_l m_l ÿ_l
    I ω̇ + ω × I ω = Σ (p_i − r) × f_i + τ0 − S × (r̈ + g e_z),    τ0 = −Σ_l m_l y_l × ÿ_l,  S = Σ_l m_l y_l

(world frame; the trunk's rotational row as the TFM writes it in the body frame). What is not exact is y_l: it
is taken along the step's nominal motion, the body on the certificate's sine profile (as the MDP's swing check
sees it) with the swing feet on the lift rule's path (common.plan.plan_swing) and the stance feet fixed, each
leg's links placed by IK; the TFM's witnesses move the body a few millimetres differently. ΔF, τ0 and S are then
known per interval (`leg_wrench`, (N, 9)), parameters of the NLP next to the stance feet; r̈ in the S term is the
row's own acceleration, so the lever of the legs' weight and inertia moves with the body's.

Discretisation, as the TFM's explicit Euler: y_l at the nodes t_k; the relative velocity of interval k is
u_k = (y_{k+1} − y_k) / dt, at rest before and after the step (u_{−1} = u_N = 0), so the legs' momentum changes
by m_l (u_k − u_{k−1}) at node k; that impulse goes to the Euler row of the interval that starts there (the last
node's to the last interval), ÿ_{l,k} = impulse / (m_l dt). The impulses sum to zero: a rest-to-rest step's legs
take no net momentum. With leg_mass 0 every entry is zero and the model is the paper's massless-leg SRBD.
"""

from __future__ import annotations

import numpy as np

from common.config import RobotConfig
from common.robot import Hexapod, euler_to_matrix

LINK_SHARES = (0.4, 0.4, 0.16, 0.04)
"""Share of a leg's mass at the coxa's middle, the femur's middle, the tibia's middle and the foot: the masses of
physics.model.PhysicsConfig.link_mass (0.03, 0.03, 0.015 kg, the tibia's split 80 / 20 % between its capsule and
the foot sphere) over their 0.075 kg sum."""
WRENCH_COLUMNS = 9
"""Columns of `leg_wrench`: ΔF (3, N), τ0 (3, N m), S (3, kg m), world frame."""


def link_masses(cfg: RobotConfig) -> np.ndarray:
    """(4,) kg: the point masses of one leg (LINK_SHARES × RobotConfig.leg_mass)."""
    return cfg.leg_mass * np.asarray(LINK_SHARES)


def link_points(robot: Hexapod, leg: int, q: np.ndarray) -> np.ndarray:
    """(..., 4, 3) body-frame positions of leg `leg`'s point masses for joint angles q (..., 3)."""
    from common.plan import FOOT_RADIUS  # the tibia's capsule ends at the foot sphere (physics/model.py)

    cfg = robot.cfg
    q = np.asarray(q, float)
    yaw, femur, knee = q[..., 0], q[..., 1], q[..., 1] + q[..., 2]
    tibia_mid = (cfg.tibia - FOOT_RADIUS) / 2
    rho = np.stack([np.full_like(yaw, cfg.coxa / 2), cfg.coxa + cfg.femur / 2 * np.cos(femur),
                    cfg.coxa + cfg.femur * np.cos(femur) + tibia_mid * np.cos(knee),
                    cfg.coxa + cfg.femur * np.cos(femur) + cfg.tibia * np.cos(knee)], axis=-1)
    z = np.stack([np.zeros_like(yaw), cfg.femur / 2 * np.sin(femur),
                  cfg.femur * np.sin(femur) + tibia_mid * np.sin(knee),
                  cfg.femur * np.sin(femur) + cfg.tibia * np.sin(knee)], axis=-1)
    leg_frame = np.stack([rho * np.cos(yaw)[..., None], rho * np.sin(yaw)[..., None], z], axis=-1)
    return robot.hip_position[leg] + leg_frame @ robot.leg_rot[leg]


def relative_positions(robot: Hexapod, feet: np.ndarray, com: np.ndarray, euler: np.ndarray) -> np.ndarray:
    """(K, 6, 4, 3): y = x − r (world) of every point mass at K poses, feet (K, 6, 3) world, com and euler (K, 3).
    A leg whose foot IK cannot reach keeps the links of its nearest reachable pose (none: the hip's)."""
    k = len(com)
    rot = np.stack([euler_to_matrix(e) for e in euler])  # (K, 3, 3) body → world
    body = np.einsum("kba,kjb->kja", rot, np.asarray(feet, float) - np.asarray(com, float)[:, None])
    out = np.empty((k, 6, 4, 3))
    for leg in range(6):
        q, ok = robot.ik_leg((body[:, leg] - robot.hip_position[leg]) @ robot.leg_rot[leg].T)
        if not ok.all():
            good = np.flatnonzero(ok)
            q = q[good[np.abs(np.arange(k)[:, None] - good[None]).argmin(axis=1)]] if len(good) else np.zeros((k, 3))
        out[:, leg] = np.einsum("kab,kpb->kpa", rot, link_points(robot, leg, q))
    return out


def leg_wrench(robot: Hexapod, duration: float, feet: np.ndarray, com: np.ndarray, euler: np.ndarray) -> np.ndarray:
    """(N, 9) = (ΔF, τ0, S) per interval (module docstring) for the legs' feet (N+1, 6, 3) world and the body pose
    (N+1, 3 each) at the N + 1 nodes of a step of `duration` s. Zeros for massless legs."""
    n = len(com) - 1
    masses = link_masses(robot.cfg)
    if not masses.any():
        return np.zeros((n, WRENCH_COLUMNS))
    dt = duration / n
    y = relative_positions(robot, feet, com, euler)  # (N+1, 6, 4, 3)
    u = np.concatenate([np.zeros((1, 6, 4, 3)), (y[1:] - y[:-1]) / dt, np.zeros((1, 6, 4, 3))])  # u_{−1}..u_N
    impulse = u[1:] - u[:-1]  # (N+1, ...): the momentum change per unit mass at nodes 0..N
    impulse[n - 1] += impulse[n]
    acc = impulse[:n] / dt  # (N, 6, 4, 3): ÿ per interval
    weighted = masses[None, None, :, None]
    d_force = -(weighted * acc).sum(axis=(1, 2))
    tau0 = -(weighted * np.cross(y[:n], acc)).sum(axis=(1, 2))
    first = (weighted * y[:n]).sum(axis=(1, 2))
    return np.concatenate([d_force, tau0, first], axis=1)


def nominal_motion(n: int, duration: float, com0, euler0, com1, euler1) -> tuple[np.ndarray, ...]:
    """(t (N+1,), com (N+1, 3), euler (N+1, 3)): the step's body on the certificate's sine profile
    (feasibility_workers.certificate.profiles: increments ∝ sin(π k / N), none in the first interval)."""
    d = np.sin(np.pi * np.arange(n) / n)
    s = np.concatenate([[0.0], np.cumsum(d / d.sum())])[:, None]
    com0, euler0 = np.asarray(com0, float), np.asarray(euler0, float)
    return (np.linspace(0.0, duration, n + 1), com0 + s * (np.asarray(com1, float) - com0),
            euler0 + s * (np.asarray(euler1, float) - euler0))
