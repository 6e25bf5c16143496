"""The G1's default standing pose: named joint targets with slightly bent knees, and the base height at which the
soles touch the floor.

The leg chain has a built-in -10 deg pitch at the hip-roll link and +10 deg at the knee link (figures sheet body
quats), so with a level pelvis the soles are flat when ankle_pitch = -(hip_pitch + knee).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.robot import names

if TYPE_CHECKING:
    import mujoco

HIP_PITCH = -0.30  # rad; hips flexed (chosen so the settled pelvis is level, see docs/robot.md)
KNEE = 0.46  # rad; knees slightly bent (absorbs impacts, keeps the knee off its limit)
ANKLE_PITCH = -(HIP_PITCH + KNEE)  # = -0.16 rad: soles flat under a level pelvis

STANDING_POSE: dict[str, float] = {
    "left_hip_pitch_joint": HIP_PITCH,
    "left_knee_joint": KNEE,
    "left_ankle_pitch_joint": ANKLE_PITCH,
    "right_hip_pitch_joint": HIP_PITCH,
    "right_knee_joint": KNEE,
    "right_ankle_pitch_joint": ANKLE_PITCH,
    # Arms hang a little back and out, elbows bent: the forearms point forward at elbow = 0 on the G1.
    "left_shoulder_pitch_joint": 0.30,
    "left_shoulder_roll_joint": 0.15,
    "left_elbow_joint": 1.0,
    "right_shoulder_pitch_joint": 0.30,
    "right_shoulder_roll_joint": -0.15,
    "right_elbow_joint": 1.0,
}  # every joint not listed stands at 0

# Base (pelvis origin) height in m at which the sole boxes touch z = 0 in STANDING_POSE with a level pelvis.
# Derived by forward kinematics (``standing_base_height``); tests/test_robot.py checks the two agree.
STANDING_BASE_HEIGHT = 0.7750


def standing_joint_targets() -> np.ndarray:
    """The standing pose as a [29] array in ``names.JOINT_NAMES`` order (also the PD targets at rest)."""
    unknown = set(STANDING_POSE) - set(names.JOINT_NAMES)
    if unknown:
        raise names.RobotNameError(f"standing pose names unknown joints {sorted(unknown)}")
    return np.array([STANDING_POSE.get(j, 0.0) for j in names.JOINT_NAMES], dtype=np.float64)


def standing_qpos(model: mujoco.MjModel, base_height: float = STANDING_BASE_HEIGHT) -> np.ndarray:
    """A full qpos [nq]: base at (0, 0, base_height), level, joints at the standing pose."""
    qpos = np.array(model.qpos0, dtype=np.float64)
    idx = names.RobotIndex.from_model(model)
    qpos[idx.base_qpos : idx.base_qpos + 7] = (0.0, 0.0, base_height, 1.0, 0.0, 0.0, 0.0)
    qpos[idx.qpos] = standing_joint_targets()
    return qpos


def standing_base_height(model: mujoco.MjModel) -> float:
    """Forward kinematics: the base height that puts the lowest sole-box corner exactly on z = 0."""
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = standing_qpos(model, base_height=1.0)
    mujoco.mj_kinematics(model, data)
    lowest = np.inf
    for g in names.FOOT_GEOMS:
        gid = names.geom_id(model, g)
        half = model.geom_size[gid]  # [3] box half sizes
        rot = data.geom_xmat[gid].reshape(3, 3)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half  # [8, 3]
        z = data.geom_xpos[gid][2] + corners @ rot[2]  # world z of each corner
        lowest = min(lowest, float(z.min()))
    return 1.0 - lowest
