"""Named reward terms of the actor environments: task reward r^G and regularisation r^R of paper eq. (1).

Each term is a small pure function of batched arrays returning [E]. The env scales each by the ``cfg.env`` weight
of the same name, sends it as ``task/<name>`` or ``reg/<name>`` (see common/rl/reward.py) and logs it per term.
The prior reward r^D is not here: the actor adds it (ADP / AMP from the discriminator replicas, eq. 10; the
Dynamics Reward baseline's eq. 11 computed in the actor).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FloatArray = np.ndarray


@dataclass(frozen=True)
class RewardInputs:
    """Everything the terms read, batched over envs E (J = 29 joints, A = active joints)."""

    base_linvel_h: FloatArray  # [E, 3] base linear velocity in the heading frame, m/s
    base_angvel_b: FloatArray  # [E, 3] base angular velocity in the base frame, rad/s
    yaw_rate: FloatArray  # [E] world-z angular velocity of the base, rad/s
    gravity_b: FloatArray  # [E, 3] projected gravity (unit) in the base frame
    base_height: FloatArray  # [E] pelvis height above the floor, m
    command: FloatArray  # [E, 3] (v_x, v_y, omega_z), heading frame
    torques: FloatArray  # [E, J] actuator torques, N m
    joint_vel: FloatArray  # [E, J] rad/s
    joint_pos: FloatArray  # [E, J] rad
    action: FloatArray  # [E, A] raw policy action a_t
    prev_action: FloatArray  # [E, A] a_{t-1}
    soft_lower: FloatArray  # [J] soft joint limits (cfg.env.soft_limit of the range)
    soft_upper: FloatArray  # [J]
    pose_error: FloatArray  # [E, P] q - q_default of the joints the pose_deviation term holds near default
    first_contact: FloatArray  # [E, 2] bool, foot touched down in this step
    air_time: FloatArray  # [E, 2] s in the air before this touch-down (valid where first_contact)
    swing_time: FloatArray  # [E, 2] s the foot has been in the air so far (0 while in contact)
    stance_time: FloatArray  # [E, 2] s the foot has been in contact so far (0 while in the air)
    contact: FloatArray  # [E, 2] bool, foot in contact now
    foot_vel_xy: FloatArray  # [E, 2, 2] planar foot velocity (world), m/s
    fell: FloatArray  # [E] bool, terminated by a fall (not a time-out)
    stance_expected: FloatArray  # [E, 2] bool, the gait clock's stance foot (all False without a clock)
    foot_load: FloatArray  # [E, 2] normal force of each foot over the robot's weight, f_z / (m g)
    clock_on: FloatArray  # [E] bool, the env runs a gait clock
    # what the tracking kernels compare with the command, when not the instantaneous base_linvel_h[:, :2] and
    # yaw_rate: their per-env average over env.tracking_smooth_s (the env's SmoothedVelocity)
    track_vel_xy: FloatArray | None = None  # [E, 2] m/s, heading frame
    track_yaw_rate: FloatArray | None = None  # [E] rad/s


@dataclass(frozen=True)
class RewardParams:
    """Shape parameters of the terms (from cfg.env)."""

    tracking_sigma: float
    base_height_target: float
    feet_air_time_target: float
    gait_speed_gate: float = 0.0  # m/s; > 0: gait_contact also scores while the base moves this fast (0: off)
    gait_at_rest: bool = False  # gait_contact scores at a zero command too: stepping in place (dataset.stand_steps)


@dataclass(frozen=True)
class FeetTimers:
    """Per-foot contact-mode timers [E, 2] after one control step (what the foot terms read)."""

    first_contact: FloatArray  # bool, touched down in this step
    air_before: FloatArray  # s in the air up to this step's touch-down (valid where first_contact)
    air_time: FloatArray  # s in the air so far (0 in contact): RewardInputs.swing_time
    stance_time: FloatArray  # s in contact so far (0 in the air)


def advance_feet_timers(
    air_time: FloatArray, stance_time: FloatArray, last_contact: FloatArray, contact: FloatArray, dt: float
) -> FeetTimers:
    """Timers [E, 2] of the previous step and this step's ``contact`` (bool) -> this step's: the air time counts
    up by dt and restarts at 0 on contact, the stance time counts up by dt in contact and is 0 in the air."""
    air = air_time + dt
    return FeetTimers(
        first_contact=contact & ~last_contact,
        air_before=air,
        air_time=np.where(contact, 0.0, air),
        stance_time=np.where(contact, stance_time + dt, 0.0),
    )


# ---------------------------------------------------------------------------------------------------------------
# Task reward r^G


def tracking_lin_vel(x: RewardInputs, p: RewardParams) -> FloatArray:
    """exp(-|v_xy,h - v^cmd_xy|^2 / sigma): planar velocity tracking in the heading frame (v: ``track_vel_xy``
    where given, else the instantaneous velocity)."""
    v = x.base_linvel_h[:, :2] if x.track_vel_xy is None else x.track_vel_xy
    err = np.sum(np.square(v - x.command[:, :2]), axis=1)  # [E]
    return np.exp(-err / p.tracking_sigma)


def tracking_ang_vel(x: RewardInputs, p: RewardParams) -> FloatArray:
    """exp(-(omega_z - omega^cmd_z)^2 / sigma): yaw-rate tracking (omega_z: ``track_yaw_rate`` where given)."""
    w = x.yaw_rate if x.track_yaw_rate is None else x.track_yaw_rate
    return np.exp(-np.square(w - x.command[:, 2]) / p.tracking_sigma)


# ---------------------------------------------------------------------------------------------------------------
# Regularisation r^R (weights are negative for penalties)


def lin_vel_z(x: RewardInputs, p: RewardParams) -> FloatArray:
    """v_z^2: bouncing of the base."""
    return np.square(x.base_linvel_h[:, 2])


def ang_vel_xy(x: RewardInputs, p: RewardParams) -> FloatArray:
    """omega_x^2 + omega_y^2 in the base frame: roll/pitch rates."""
    return np.sum(np.square(x.base_angvel_b[:, :2]), axis=1)


def orientation(x: RewardInputs, p: RewardParams) -> FloatArray:
    """g_x^2 + g_y^2 of the projected gravity: 0 when the pelvis is level."""
    return np.sum(np.square(x.gravity_b[:, :2]), axis=1)


def base_height(x: RewardInputs, p: RewardParams) -> FloatArray:
    """(h - h_target)^2."""
    return np.square(x.base_height - p.base_height_target)


def torques(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum_j tau_j^2."""
    return np.sum(np.square(x.torques), axis=1)


def joint_vel(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum_j qdot_j^2."""
    return np.sum(np.square(x.joint_vel), axis=1)


def action_rate(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum (a_t - a_{t-1})^2: smooth targets."""
    return np.sum(np.square(x.action - x.prev_action), axis=1)


def joint_limits(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum_j of the distance beyond the soft limits (0 inside them)."""
    below = np.clip(x.soft_lower - x.joint_pos, 0.0, None)  # [E, J]
    above = np.clip(x.joint_pos - x.soft_upper, 0.0, None)
    return np.sum(below + above, axis=1)


def feet_air_time(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum_feet (t_air - t_target) at touch-down, only while a motion is commanded (legged_gym's term)."""
    moving = np.linalg.norm(x.command, axis=1) > 0.1  # [E]
    r = np.sum((x.air_time - p.feet_air_time_target) * x.first_contact, axis=1)  # [E]
    return r * moving


def feet_single_stance(x: RewardInputs, p: RewardParams) -> FloatArray:
    """min(t_mode, t_target) while exactly one foot is down and a motion is commanded, else 0.

    t_mode = min over the feet of the time each has spent in its current mode (the stance foot's stance time, the
    swing foot's swing time), i.e. the time since the last change of contact. Dense and never negative: a step
    pays as it is taken, standing on both feet pays nothing, and the cap stops one long hop from paying more.
    """
    single = np.sum(x.contact, axis=1) == 1  # [E]
    t_mode = np.min(np.where(x.contact, x.stance_time, x.swing_time), axis=1)  # [E]
    moving = np.linalg.norm(x.command, axis=1) > 0.1  # [E]
    return np.minimum(t_mode, p.feet_air_time_target) * single * moving


def gait_contact(x: RewardInputs, p: RewardParams) -> FloatArray:
    """mean_feet s_i while a motion is commanded and a clock runs (else 0), s_i in [-1, 1]:

    a foot the clock wants in stance scores 2 c_i - 1 (+1 down, -1 up); a foot it wants in swing scores
    clip(1 - 4 l_i, -1, 1) with l_i = f_z,i / (m g) its share of the weight: +1 unloaded, 0 at a quarter, -1 from
    half the weight on. The swing score is graded so that shifting the weight onto the stance leg, the first part
    of a step, pays before the foot leaves the floor. The schedule is the TO's (``srbd.Gait.contact``). Standing
    evenly on both feet scores 0.2 on average at duty 0.6 (1 in double support, 0 in single), stepping in time 1.
    With ``p.gait_speed_gate`` > 0 the clock is also scored while the base's planar speed exceeds it, whatever the
    command: a robot pushed at a standing command is paid for stepping (docs/learner.md (n)). With
    ``p.gait_at_rest`` it scores at every command, a zero one too: the stand mode steps in place
    (``dataset.stand_steps``, docs/learner.md (o)).
    """
    swing = np.clip(1.0 - 4.0 * x.foot_load, -1.0, 1.0)  # [E, 2]
    stance = 2.0 * x.contact - 1.0  # [E, 2]
    score = np.where(x.stance_expected, stance, swing)  # [E, 2]
    moving = np.linalg.norm(x.command, axis=1) > 0.1  # [E]
    if p.gait_speed_gate > 0.0:  # |v_xy| > gate: the body moves, so the feet should step
        moving = moving | (np.linalg.norm(x.base_linvel_h[:, :2], axis=1) > p.gait_speed_gate)
    if p.gait_at_rest:
        moving = np.ones_like(moving)
    return np.mean(score, axis=1) * moving * x.clock_on


def feet_slip(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum_feet c_i |v_i,xy|^2: a foot in contact should not slide."""
    return np.sum(np.sum(np.square(x.foot_vel_xy), axis=2) * x.contact, axis=1)


def pose_deviation(x: RewardInputs, p: RewardParams) -> FloatArray:
    """sum |q - q_default|^2 over hip roll/yaw, waist and arm joints (keeps the upper body tidy)."""
    return np.sum(np.square(x.pose_error), axis=1)


def termination(x: RewardInputs, p: RewardParams) -> FloatArray:
    """1 on a fall, 0 otherwise (a time-out is not penalised)."""
    return x.fell.astype(np.float64)


def alive(x: RewardInputs, p: RewardParams) -> FloatArray:
    """1 at every step that did not end in a fall."""
    return 1.0 - x.fell.astype(np.float64)


RewardFn = Callable[[RewardInputs, RewardParams], FloatArray]

TASK_TERMS: dict[str, RewardFn] = {
    "tracking_lin_vel": tracking_lin_vel,
    "tracking_ang_vel": tracking_ang_vel,
}
REG_TERMS: dict[str, RewardFn] = {
    "lin_vel_z": lin_vel_z,
    "ang_vel_xy": ang_vel_xy,
    "orientation": orientation,
    "base_height": base_height,
    "torques": torques,
    "joint_vel": joint_vel,
    "action_rate": action_rate,
    "joint_limits": joint_limits,
    "feet_air_time": feet_air_time,
    "feet_single_stance": feet_single_stance,
    "gait_contact": gait_contact,
    "feet_slip": feet_slip,
    "pose_deviation": pose_deviation,
    "termination": termination,
    "alive": alive,
}


def weighted_terms(x: RewardInputs, p: RewardParams, weights: dict[str, float]) -> dict[str, FloatArray]:
    """Every term times its weight, keyed 'task/<name>' (sum = r^G) or 'reg/<name>' (sum = r^R); [E] each.

    Terms of weight 0 are skipped (not computed, not sent). ``weights`` must hold every term name.
    """
    out: dict[str, FloatArray] = {}
    for prefix, table in (("task/", TASK_TERMS), ("reg/", REG_TERMS)):
        for name, fn in table.items():
            if name not in weights:
                raise KeyError(f"reward weight 'env.{name}' is missing")
            w = float(weights[name])
            if w != 0.0:
                out[prefix + name] = w * fn(x, p)
    return out
