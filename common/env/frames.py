"""Batched rotations of the floating base: quaternion (w, x, y, z) -> matrix, yaw, projected gravity, frame changes.

All functions take arrays over envs [E, ...] and avoid per-env Python loops (the actor's hot path). World ->
heading frame is ``common.prior.features.heading_rotate``, the one rotation shared with the dynamics features.
"""

from __future__ import annotations

import numpy as np


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [E, 3, 3] (body -> world) of unit quaternions q [E, 4] (w, x, y, z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Heading yaw [E] of the base: the angle of its x axis projected on the floor, atan2(R_10, R_00)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def world_to_body(rot: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """v_b = R^T v_w: rot [E, 3, 3], v_w [E, 3] -> [E, 3]."""
    return np.einsum("eji,ej->ei", rot, v_w)


def body_to_world(rot: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """v_w = R v_b: rot [E, 3, 3], v_b [E, 3] -> [E, 3]."""
    return np.einsum("eij,ej->ei", rot, v_b)


def projected_gravity(rot: np.ndarray) -> np.ndarray:
    """Unit gravity direction in the base frame, R^T (0, 0, -1) = -(third row of R): [E, 3]; (0, 0, -1) level."""
    return -rot[:, 2, :]


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternions [E, 4] of pure rotations by ``yaw`` [E] about world z."""
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions [E, 4] (w, x, y, z)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )
