"""Robot facts in one place: G1 body / joint / actuator / site / geom / sensor names and index lookups by name.

Every other module finds a qpos address, dof address, actuator id, body id or sensor slice through this module, so
no magic index lives anywhere else. Lookups raise ``RobotNameError`` naming the kind and the unknown name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco


class RobotNameError(KeyError):
    """A name is not in the model (or not in a known group); the message names the kind and the name."""

    def __str__(self) -> str:  # KeyError quotes its argument; show the sentence as written
        return str(self.args[0]) if self.args else ""


# ---------------------------------------------------------------------------------------------------------------
# Names. Joint order = the figures sheet's actuator_order (Unitree's motor order).

PELVIS = "pelvis"
TORSO = "torso_link"
FLOOR_GEOM = "floor"
STAND_KEYFRAME = "stand"  # MJCF keyframe: nominal standing pose, soles on the floor, ctrl = pose targets

# Kinematic chains by part; a joint is '<side>_<part>_joint' and moves the body '<side>_<part>_link'.
LEG_PARTS: tuple[str, ...] = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
ARM_PARTS: tuple[str, ...] = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_roll",
    "wrist_pitch",
    "wrist_yaw",
)
SIDES: tuple[str, str] = ("left", "right")

LEG_JOINTS: tuple[str, ...] = tuple(f"{side}_{j}_joint" for side in SIDES for j in LEG_PARTS)
WAIST_JOINTS: tuple[str, ...] = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
ARM_JOINTS: tuple[str, ...] = tuple(f"{side}_{j}_joint" for side in SIDES for j in ARM_PARTS)
JOINT_NAMES: tuple[str, ...] = LEG_JOINTS + WAIST_JOINTS + ARM_JOINTS  # 29 actuated hinges
# Actuators carry their joint's name (MuJoCo keeps separate namespaces), as Menagerie's G1 does, so lookups by
# joint name work on both models.
ACTUATOR_NAMES: tuple[str, ...] = JOINT_NAMES

JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "legs": LEG_JOINTS,
    "waist": WAIST_JOINTS,
    "arms": ARM_JOINTS,
    "legs_waist": LEG_JOINTS + WAIST_JOINTS,  # the 15 joints the policy drives by default
    "all": JOINT_NAMES,
}

BODY_NAMES: tuple[str, ...] = (
    PELVIS,
    *(f"{side}_{link}_link" for side in SIDES for link in LEG_PARTS),
    "waist_yaw_link",
    "waist_roll_link",
    TORSO,
    *(f"{side}_{link}_link" for side in SIDES for link in ARM_PARTS),
)

FOOT_BODIES: tuple[str, str] = ("left_ankle_roll_link", "right_ankle_roll_link")
FOOT_GEOMS: tuple[str, str] = ("left_foot", "right_foot")
FOOT_SITES: tuple[str, str] = ("left_foot_site", "right_foot_site")
# Bodies whose contact with the floor ends an episode (a fall); their collision geoms:
TERMINATION_BODIES: tuple[str, str] = (PELVIS, TORSO)
TERMINATION_GEOMS: tuple[str, str] = ("pelvis_collision", "torso_collision")

IMU_PELVIS_SITE = "imu_pelvis_site"
IMU_TORSO_SITE = "imu_torso_site"
SITE_NAMES: tuple[str, ...] = (IMU_PELVIS_SITE, IMU_TORSO_SITE, *FOOT_SITES)


class Sensor:
    """MJCF sensor names (see docs/robot.md for frames and units)."""

    PELVIS_POS = "pelvis_pos"  # framepos of the pelvis IMU site, world [3]
    PELVIS_QUAT = "pelvis_quat"  # framequat of the pelvis IMU site (= pelvis frame), world, w x y z [4]
    PELVIS_GYRO = "pelvis_gyro"  # angular velocity, pelvis IMU frame [3]
    PELVIS_VELOCIMETER = "pelvis_linvel_local"  # linear velocity, pelvis IMU frame [3]
    PELVIS_LINVEL = "pelvis_linvel"  # framelinvel of the pelvis IMU site, world [3]
    PELVIS_ANGVEL = "pelvis_angvel"  # frameangvel of the pelvis IMU site, world [3]
    TORSO_QUAT = "torso_quat"  # framequat of the torso IMU site, world [4]
    TORSO_GYRO = "torso_gyro"  # angular velocity, torso IMU frame [3]
    COM_POS = "com_pos"  # subtreecom of the pelvis = whole-robot CoM, world [3]
    COM_LINVEL = "com_linvel"  # subtreelinvel of the pelvis, world [3]; linear momentum = m * this
    COM_ANGMOM = "com_angmom"  # subtreeangmom of the pelvis about the CoM, world [3]
    LEFT_FOOT_POS = "left_foot_pos"  # framepos of the left sole site, world [3]
    RIGHT_FOOT_POS = "right_foot_pos"
    LEFT_FOOT_LINVEL = "left_foot_linvel"  # framelinvel of the left sole site, world [3]
    RIGHT_FOOT_LINVEL = "right_foot_linvel"
    LEFT_FOOT_FORCE = "left_foot_force"  # contact sensor: found, net force of floor on foot, world [1 + 3]
    RIGHT_FOOT_FORCE = "right_foot_force"
    PELVIS_CONTACT = "pelvis_floor_contact"  # contact sensor: found (number of contacts) [1]
    TORSO_CONTACT = "torso_floor_contact"


SENSOR_NAMES: tuple[str, ...] = tuple(v for k, v in vars(Sensor).items() if k.isupper())


# ---------------------------------------------------------------------------------------------------------------
# Lookups against a compiled model


def _id(model: mujoco.MjModel, objtype: int, kind: str, name: str) -> int:
    import mujoco

    i = int(mujoco.mj_name2id(model, objtype, name))
    if i < 0:
        raise RobotNameError(f"unknown {kind} name '{name}' in this model")
    return i


def joint_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    return _id(model, mujoco.mjtObj.mjOBJ_JOINT, "joint", name)


def body_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    return _id(model, mujoco.mjtObj.mjOBJ_BODY, "body", name)


def site_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    return _id(model, mujoco.mjtObj.mjOBJ_SITE, "site", name)


def geom_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    return _id(model, mujoco.mjtObj.mjOBJ_GEOM, "geom", name)


def actuator_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    return _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "actuator", name)


def qpos_adr(model: mujoco.MjModel, joint: str) -> int:
    """Address of a joint's first coordinate in qpos."""
    return int(model.jnt_qposadr[joint_id(model, joint)])


def dof_adr(model: mujoco.MjModel, joint: str) -> int:
    """Address of a joint's first degree of freedom in qvel / qfrc."""
    return int(model.jnt_dofadr[joint_id(model, joint)])


def sensor_slice(model: mujoco.MjModel, name: str) -> slice:
    """The sensor's slice of ``data.sensordata`` (also of the sensordata axis of ``mujoco.rollout``)."""
    import mujoco

    i = _id(model, mujoco.mjtObj.mjOBJ_SENSOR, "sensor", name)
    adr = int(model.sensor_adr[i])
    return slice(adr, adr + int(model.sensor_dim[i]))


def joint_group(group: str) -> tuple[str, ...]:
    """Joint names of a named group ('legs', 'waist', 'arms', 'legs_waist', 'all')."""
    if group not in JOINT_GROUPS:
        raise RobotNameError(f"unknown joint group '{group}' (known: {sorted(JOINT_GROUPS)})")
    return JOINT_GROUPS[group]


@dataclass(frozen=True)
class RobotIndex:
    """Index arrays of the 29 actuated joints (in ``JOINT_NAMES`` order) and the key bodies of a compiled model.

    Built once per model; batched code gathers with these, e.g. ``qpos[:, idx.qpos]`` -> ``[E, 29]``.
    """

    qpos: np.ndarray  # [29] int, qpos address per actuated joint
    dof: np.ndarray  # [29] int, qvel address per actuated joint
    actuator: np.ndarray  # [29] int, actuator id per actuated joint
    base_qpos: int  # address of the free joint's 7 coordinates (pos xyz, quat wxyz)
    base_dof: int  # address of the free joint's 6 velocities (lin xyz world, ang xyz local)
    pelvis: int  # body id
    torso: int  # body id
    feet: np.ndarray  # [2] body ids, left then right
    foot_geoms: np.ndarray  # [2] geom ids
    termination_geoms: np.ndarray  # [2] geom ids (pelvis, torso)
    floor_geom: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> RobotIndex:
        free = body_id(model, PELVIS)
        jnt = int(model.body_jntadr[free])
        return cls(
            qpos=np.array([qpos_adr(model, j) for j in JOINT_NAMES], dtype=np.int64),
            dof=np.array([dof_adr(model, j) for j in JOINT_NAMES], dtype=np.int64),
            actuator=np.array([actuator_id(model, a) for a in ACTUATOR_NAMES], dtype=np.int64),
            base_qpos=int(model.jnt_qposadr[jnt]),
            base_dof=int(model.jnt_dofadr[jnt]),
            pelvis=free,
            torso=body_id(model, TORSO),
            feet=np.array([body_id(model, b) for b in FOOT_BODIES], dtype=np.int64),
            foot_geoms=np.array([geom_id(model, g) for g in FOOT_GEOMS], dtype=np.int64),
            termination_geoms=np.array([geom_id(model, g) for g in TERMINATION_GEOMS], dtype=np.int64),
            floor_geom=geom_id(model, FLOOR_GEOM),
        )

    def group(self, group: str) -> np.ndarray:
        """Positions within the 29-joint arrays of a named group, e.g. 'legs_waist' -> [15] ints."""
        names = joint_group(group)
        return np.array([JOINT_NAMES.index(n) for n in names], dtype=np.int64)
