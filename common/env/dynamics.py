"""Centroidal quantities of the articulated G1 (paper Sec. III-C): the inputs of the shared feature code.

v_com of the whole robot, centroidal angular momentum (eq. 5)
    L_com = sum_i ( I_i,w omega_i + (p_i - p_com) x m_i (v_i - v_com) ),
its planar rate by finite difference over the control step, each foot's total contact force (floor on foot,
world frame) and binary contacts from a force threshold. The batched path reads MJCF sensors (subtreelinvel,
subtreeangmom, contact netforce) returned by ``mujoco.rollout``; the explicit per-link sums below are the
independent computation the tests compare the sensors against (and what single-env code may call).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.prior import features
from common.robot import names


def centroidal_momentum(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p_com [3], v_com [3], L_com [3]) by the explicit sum over links of eq. (5), world frame.

    Needs the kinematics and velocities of ``data`` computed (``mj_forward``). Link CoM velocities and angular
    velocities come from ``mj_objectVelocity`` at each link's inertial frame; inertias are rotated to the world,
    I_i,w = R_i diag(I_i) R_i^T.
    """
    nb = model.nbody
    m = np.array(model.body_mass[1:])  # [B], the world body (0) carries no mass
    p = np.array(data.xipos[1:])  # [B, 3]
    vel = np.zeros(6)
    omega = np.empty((nb - 1, 3))
    v = np.empty((nb - 1, 3))
    for i in range(1, nb):
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, i, vel, 0)  # [omega; v], world axes
        omega[i - 1], v[i - 1] = vel[:3], vel[3:]
    M = float(m.sum())
    p_com = (m[:, None] * p).sum(0) / M
    v_com = (m[:, None] * v).sum(0) / M
    R = np.array(data.ximat[1:]).reshape(-1, 3, 3)  # [B, 3, 3] principal axes -> world
    I_w = np.einsum("bij,bj,bkj->bik", R, model.body_inertia[1:], R)  # R diag(I) R^T
    spin = np.einsum("bij,bj->bi", I_w, omega)  # I_i,w omega_i
    orbit = np.cross(p - p_com, m[:, None] * (v - v_com))  # (p_i - p_com) x m_i (v_i - v_com)
    return p_com, v_com, (spin + orbit).sum(0)


def foot_contact_forces(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Total contact force [2, 3] (left, right) ON each foot FROM whatever touches it, world frame.

    ``mj_contactForce`` gives the force of geom1 on geom2 in the contact frame (normal from geom1 to geom2), so a
    contact counts +R^T f when the foot is geom2 and -R^T f when it is geom1.
    """
    feet = [names.geom_id(model, g) for g in names.FOOT_GEOMS]
    out = np.zeros((2, 3))
    f6 = np.zeros(6)
    for k in range(data.ncon):
        c = data.contact[k]
        for side, g in enumerate(feet):
            if g not in (c.geom1, c.geom2):
                continue
            mujoco.mj_contactForce(model, data, k, f6)
            f_w = c.frame.reshape(3, 3).T @ f6[:3]  # contact frame rows are the axes in world coordinates
            out[side] += f_w if c.geom2 == g else -f_w
    return out


def contact_indicator(f_feet_w: np.ndarray, threshold: float) -> np.ndarray:
    """c_i = 1 when foot i's normal (world z) force exceeds ``threshold`` N: f [E, 2, 3] -> [E, 2] float."""
    return (f_feet_w[..., 2] > threshold).astype(np.float64)


def force_window(f_sub: np.ndarray, f_last_prev: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    """Mean foot force [E, 2, 3] over the physics steps between two sensor readings: the previous control step's
    last substep ``f_last_prev`` [E, 2, 3] and this step's substeps 0..S-2 of ``f_sub`` [E, S, 2, 3]; where
    ``fresh`` [E] (no step since a reset) the first substep stands in for the missing previous one."""
    prev = np.where(fresh[:, None, None], f_sub[:, 0], f_last_prev)
    return (prev + f_sub[:, :-1].sum(axis=1)) / f_sub.shape[1]


def momentum_rate(L_now: np.ndarray, L_prev: np.ndarray, dt: float) -> np.ndarray:
    """dL/dt ~ (L_t - L_{t-1}) / dt over one control step, [E, 3]."""
    return (L_now - L_prev) / dt


@dataclass(frozen=True)
class SensorReadout:
    """Slices of the robot's MJCF sensors in ``sensordata`` (names from common/robot/names.py)."""

    com_pos: slice
    com_linvel: slice
    com_angmom: slice
    foot_force: tuple[slice, slice]  # [found, fx, fy, fz] each
    foot_linvel: tuple[slice, slice]
    foot_pos: tuple[slice, slice]
    torso_contact: slice

    @staticmethod
    def from_model(model: mujoco.MjModel) -> SensorReadout:
        s, sl = names.Sensor, names.sensor_slice
        return SensorReadout(
            com_pos=sl(model, s.COM_POS),
            com_linvel=sl(model, s.COM_LINVEL),
            com_angmom=sl(model, s.COM_ANGMOM),
            foot_force=(sl(model, s.LEFT_FOOT_FORCE), sl(model, s.RIGHT_FOOT_FORCE)),
            foot_linvel=(sl(model, s.LEFT_FOOT_LINVEL), sl(model, s.RIGHT_FOOT_LINVEL)),
            foot_pos=(sl(model, s.LEFT_FOOT_POS), sl(model, s.RIGHT_FOOT_POS)),
            torso_contact=sl(model, s.TORSO_CONTACT),
        )

    def foot_forces(self, sens: np.ndarray) -> np.ndarray:
        """Floor-on-foot forces [..., 2, 3] from sensordata [..., nsensordata] (drops the 'found' count)."""
        return np.stack([sens[..., sl][..., 1:4] for sl in self.foot_force], axis=-2)


def dynamics_frame(
    *,
    v_com_w: np.ndarray,
    L_com_w: np.ndarray,
    Ldot_w: np.ndarray,
    f_feet_w: np.ndarray,
    contact: np.ndarray,
    yaw: np.ndarray,
    yaw_rate: np.ndarray,
    command: np.ndarray,
    mass: float,
    gravity: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(z_t [E, 16], xi_t [E, 22]) of eqs. (4) and (6) through the shared feature code (common/prior/features.py)."""
    z = features.dynamics_features(
        v_com_w=v_com_w,
        L_com_w=L_com_w,
        Ldot_com_w=Ldot_w,
        f_L_w=f_feet_w[:, 0],
        f_R_w=f_feet_w[:, 1],
        contact=contact,
        yaw=yaw,
        mass=mass,
        gravity=gravity,
    )
    return z, features.conditioned_features(z, command, yaw_rate)
