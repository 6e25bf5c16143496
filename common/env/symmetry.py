"""Left-right (sagittal-plane) mirror of the G1's observations, actions and feature windows.

The mirror is the reflection R = diag(1, -1, 1) of the world about the robot's x-z plane. Every quantity the
policy, the critic or D sees maps to its mirror image by a *signed permutation*: x' = sign * x[perm].

- a polar vector (velocity, force, gravity, position): v' = R v = (v_x, -v_y, v_z)
- an axial vector (angular velocity, angular momentum, torque): w' = det(R) R w = (-w_x, w_y, -w_z)
- a command [v_x, v_y, omega_z]: (v_x, -v_y, -omega_z)
- a hinge joint: it trades places with its partner on the other side (``left_`` <-> ``right_``), and its angle
  keeps its sign when its axis is a pitch axis (y: R maps a rotation about y to the same rotation) and flips it
  for a roll (x) or yaw (z) axis. The rule is by name; ``tests/test_symmetry.py`` checks it against the joint
  axes of the compiled model and by simulating a state and its mirror side by side.
- left and right feet (forces, contacts, positions) trade places, each mirrored as above.
- the gait clock (sin, cos of 2 pi phase): the right foot runs half a period behind the left
  (``srbd.Gait.offset = 0.5``), so the mirrored gait is the same gait half a period on: (sin, cos) -> -(sin, cos).

Used for symmetry augmentation (``ppo.symmetry_augment``, ``discriminator.symmetry_augment``: each batch trains on
its samples and their mirrors; docs/learner.md). Pure numpy, no model needed at run time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.env import observations
from common.prior import features
from common.robot import names


@dataclass(frozen=True)
class SignedPermutation:
    """x -> sign * x[..., perm] on the last axis; a mirror is its own inverse (``is_involution``)."""

    perm: np.ndarray  # [D] int
    sign: np.ndarray  # [D] float32 in {-1, 1}

    def __post_init__(self) -> None:
        if self.perm.shape != self.sign.shape or sorted(self.perm.tolist()) != list(range(self.perm.size)):
            raise ValueError("a signed permutation needs a permutation of 0..D-1 and one sign per entry")

    @property
    def dim(self) -> int:
        return int(self.perm.size)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if x.shape[-1] != self.dim:
            raise ValueError(f"mirror of dim {self.dim} applied to an array of last dim {x.shape[-1]}")
        return (x[..., self.perm] * self.sign).astype(x.dtype, copy=False)

    def is_involution(self) -> bool:
        """Mirroring twice is the identity."""
        return bool(np.array_equal(self.perm[self.perm], np.arange(self.dim))) and bool(
            np.all(self.sign * self.sign[self.perm] == 1.0)
        )

    def tile(self, k: int) -> SignedPermutation:
        """The same map on each of ``k`` consecutive blocks (a window of k steps, step-major)."""
        d = self.dim
        return SignedPermutation(
            np.concatenate([self.perm + i * d for i in range(k)]), np.tile(self.sign, k).astype(np.float32)
        )


def concat(*parts: SignedPermutation) -> SignedPermutation:
    """Block-diagonal: each part acts on its own consecutive slice."""
    perms, signs, off = [], [], 0
    for p in parts:
        perms.append(p.perm + off)
        signs.append(p.sign)
        off += p.dim
    return SignedPermutation(np.concatenate(perms).astype(np.int64), np.concatenate(signs).astype(np.float32))


def _sp(perm: Sequence[int], sign: Sequence[float]) -> SignedPermutation:
    return SignedPermutation(np.asarray(perm, dtype=np.int64), np.asarray(sign, dtype=np.float32))


POLAR = _sp([0, 1, 2], [1, -1, 1])  # (x, y, z) -> (x, -y, z)
AXIAL = _sp([0, 1, 2], [-1, 1, -1])  # (x, y, z) -> (-x, y, -z)
AXIAL_XY = _sp([0, 1], [-1, 1])  # planar part of an axial vector
COMMAND = _sp([0, 1, 2], [1, -1, -1])  # (v_x, v_y, omega_z) -> (v_x, -v_y, -omega_z)
CLOCK = _sp([0, 1], [-1, -1])  # half a gait period on
SWAP_LR = _sp([1, 0], [1, 1])  # (left, right) scalars trade places
POLAR_LR = _sp([3, 4, 5, 0, 1, 2], [1, -1, 1] * 2)  # (left xyz, right xyz) -> mirrored, swapped


def identity(d: int) -> SignedPermutation:
    return _sp(list(range(d)), [1.0] * d)


def partner(joint: str) -> str:
    """The joint's mirror partner: ``left_x`` <-> ``right_x``; a waist joint is its own."""
    if joint.startswith("left_"):
        return "right_" + joint.removeprefix("left_")
    if joint.startswith("right_"):
        return "left_" + joint.removeprefix("right_")
    return joint


def joint_sign(joint: str) -> float:
    """+1 for a pitch axis (hip/ankle/waist/shoulder/wrist pitch, knee, elbow), -1 for a roll or yaw axis."""
    return -1.0 if ("_roll_" in joint or "_yaw_" in joint) else 1.0


def joints(joint_names: Sequence[str]) -> SignedPermutation:
    """Mirror of a vector over ``joint_names`` (each joint's partner must be in the list too)."""
    order = list(joint_names)
    missing = [partner(j) for j in order if partner(j) not in order]
    if missing:
        raise ValueError(f"mirror: the joint list lacks the partners {missing}")
    return _sp([order.index(partner(j)) for j in order], [joint_sign(j) for j in order])


ALL_JOINTS = joints(names.JOINT_NAMES)


def actor_obs(active_joints: Sequence[str]) -> SignedPermutation:
    """Mirror of the actor observation (common/env/observations.py order): gyro, gravity, joint positions and
    velocities (29), previous action (active joints), command, clock."""
    parts = {
        "gyro": AXIAL,
        "gravity": POLAR,
        "joint_pos": ALL_JOINTS,
        "joint_vel": ALL_JOINTS,
        "prev_action": joints(active_joints),
        "command": COMMAND,
        "clock": CLOCK,
    }
    layout = observations.actor_obs_layout(len(active_joints))
    if [name for name, _, _ in layout] != list(parts):
        raise ValueError(f"mirror: the actor observation layout changed ({[n for n, _, _ in layout]})")
    return concat(*parts.values())


PRIVILEGED: dict[str, SignedPermutation] = {
    "base_linvel_b": POLAR,
    "base_height": identity(1),
    "foot_force_h": POLAR_LR,
    "contact": SWAP_LR,
    "friction": identity(1),
    "payload": identity(1),
    "gains": identity(3),  # kp, kd, strength scales: one each for the whole robot
    "push_dv_h": POLAR,
    "push_age_s": identity(1),
}


def critic_obs(active_joints: Sequence[str]) -> SignedPermutation:
    """Mirror of the critic observation: the actor terms, then the privileged ones."""
    if [n for n, _ in observations.PRIVILEGED_FIELDS] != list(PRIVILEGED):
        raise ValueError("mirror: the privileged observation layout changed")
    return concat(actor_obs(active_joints), *PRIVILEGED.values())


DYNAMICS: dict[str, SignedPermutation] = {
    "v_com_h": POLAR,
    "L_com_h": AXIAL,
    "Ldot_xy_h": AXIAL_XY,
    "f_L_h": POLAR,  # with f_R_h: swapped below
    "f_R_h": POLAR,
    "c_L": identity(1),
    "c_R": identity(1),
    "v_cmd": COMMAND,
    "e": COMMAND,  # the tracking error is (v - v_cmd) per command component
}


def dynamics_step(layout: dict[str, slice]) -> SignedPermutation:
    """Mirror of one step of the dynamics feature (``features.Z_LAYOUT`` or ``XI_LAYOUT``): each field mirrored,
    then the left and right foot fields trade places."""
    order = sorted(layout, key=lambda k: layout[k].start)
    if any(k not in DYNAMICS for k in order):
        raise ValueError(f"mirror: unknown dynamics feature fields {[k for k in order if k not in DYNAMICS]}")
    within = concat(*(DYNAMICS[k] for k in order))
    swap = np.arange(within.dim)
    for a, b in (("f_L_h", "f_R_h"), ("c_L", "c_R")):
        if a in layout and b in layout:
            sa, sb = layout[a], layout[b]
            swap[sa], swap[sb] = np.arange(sb.start, sb.stop), np.arange(sa.start, sa.stop)
    return SignedPermutation(within.perm[swap], within.sign[swap])


def kinematic_step() -> SignedPermutation:
    """Mirror of one step of the AMP kinematic feature (``features.KIN_LAYOUT``): joints, end effectors
    (L foot, R foot, L hand, R hand in the base frame: pairs swap), base twist."""
    ee = _sp([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8], [1, -1, 1] * 4)
    parts = {"qpos_j": ALL_JOINTS, "qvel_j": ALL_JOINTS, "ee_pos_b": ee, "base_linvel_b": POLAR, "base_angvel_b": AXIAL}
    if list(features.KIN_LAYOUT) != list(parts):
        raise ValueError("mirror: the kinematic feature layout changed")
    return concat(*parts.values())


def window(dim: int, kinematic: bool = False) -> SignedPermutation:
    """Mirror of a flattened window [K * F] (step-major) of dynamics (F = 22, XI) or kinematic (F = 76)
    features."""
    step = kinematic_step() if kinematic else dynamics_step(features.XI_LAYOUT)
    if dim % step.dim:
        raise ValueError(f"mirror: window dim {dim} is not a whole number of {step.dim}-dim steps")
    return step.tile(dim // step.dim)


@dataclass(frozen=True)
class PolicyMirror:
    """The three maps the learner needs for one set of active joints."""

    obs: SignedPermutation
    critic_obs: SignedPermutation
    actions: SignedPermutation

    @classmethod
    def for_joints(cls, active_joints: Sequence[str], history: int = 1) -> PolicyMirror:
        """``history`` stacked actor frames (env.obs_history) mirror frame by frame."""
        return cls(actor_obs(active_joints).tile(history), critic_obs(active_joints), joints(active_joints))
