"""Actor and critic observations of the asymmetric actor-critic (paper Sec. III-A), assembled over envs.

Actor o_t: IMU angular velocity, projected gravity, joint positions relative to the default pose, joint
velocities, previous action, command, gait clock (sin, cos of the gait phase; zeros without a clock; no base
linear velocity: not measurable on the robot). Critic s_t: the
noise-free actor terms plus base linear velocity, base height, foot forces and contacts, the randomised physics
and the push state (privileged).
"""

from __future__ import annotations

import numpy as np

# Uniform noise half-widths at obs_noise = 1 (legged_gym's levels).
NOISE_GYRO = 0.2  # rad/s
NOISE_GRAVITY = 0.05
NOISE_JOINT_POS = 0.01  # rad
NOISE_JOINT_VEL = 1.5  # rad/s

ACTOR_FIELDS_FIXED = (("gyro", 3), ("gravity", 3), ("joint_pos", 29), ("joint_vel", 29))
PRIVILEGED_FIELDS = (
    ("base_linvel_b", 3),
    ("base_height", 1),
    ("foot_force_h", 6),
    ("contact", 2),
    ("friction", 1),
    ("payload", 1),
    ("gains", 3),
    ("push_dv_h", 3),
    ("push_age_s", 1),
)


def actor_obs_dim(num_actions: int) -> int:
    """3 + 3 + 29 + 29 + A + 3 + 2 (e.g. 84 for the 15 legs + waist joints)."""
    return sum(n for _, n in ACTOR_FIELDS_FIXED) + num_actions + 3 + 2


def actor_obs_layout(num_actions: int) -> list[tuple[str, int, int]]:
    """(term, start, stop) of every actor-observation term in order; stop of the last = ``actor_obs_dim``."""
    out, start = [], 0
    for name, n in (*ACTOR_FIELDS_FIXED, ("prev_action", num_actions), ("command", 3), ("clock", 2)):
        out.append((name, start, start + n))
        start += n
    return out


def actor_products(enabled: bool, num_actions: int) -> tuple[tuple[int, int], ...]:
    """The policy's product inputs (``ppo.command_clock_inputs``, ``networks.GaussianActor``): the columns of
    (omega_cmd, clock sin) and (omega_cmd, clock cos) in the newest frame (columns 0..actor_obs_dim), or none.

    Under the left-right mirror both factors flip sign (symmetry.COMMAND, symmetry.CLOCK), so each product is
    mirror-invariant, as a hip-yaw swing d cos(2 pi phase), left +d and right -d, is under the mirror of a turn."""
    if not enabled:
        return ()
    at = {name: start for name, start, _ in actor_obs_layout(num_actions)}
    w = at["command"] + 2
    return ((w, at["clock"]), (w, at["clock"] + 1))


def policy_obs_dim(num_actions: int, history: int = 1) -> int:
    """Size of the policy input: ``history`` actor frames stacked, H x actor_obs_dim (84 x H)."""
    return history * actor_obs_dim(num_actions)


def stack_frame(hist: np.ndarray, frame: np.ndarray, fill: np.ndarray, shift: bool = True) -> np.ndarray:
    """History [H, E, D] after observing ``frame`` [E, D], newest first: h'_0 = o_t, h'_k = h_{k-1} (``shift``;
    without it only h_0 is replaced: a second look at the same step). Envs in ``fill`` [E] bool (just reset)
    hold o_t in every slot, so a new episode never sees the last one's frames."""
    out = np.concatenate([frame[None], hist[:-1]], axis=0) if shift else np.concatenate([frame[None], hist[1:]])
    out[:, fill] = frame[fill]
    return out


def flatten_history(hist: np.ndarray) -> np.ndarray:
    """[H, E, D] -> policy input [E, H * D]: frame k (k steps old) at columns k D .. (k + 1) D."""
    H, E, D = hist.shape
    return np.ascontiguousarray(hist.transpose(1, 0, 2)).reshape(E, H * D)


def critic_obs_dim(num_actions: int) -> int:
    return actor_obs_dim(num_actions) + sum(n for _, n in PRIVILEGED_FIELDS)


def actor_obs(
    *,
    gyro: np.ndarray,
    gravity_b: np.ndarray,
    joint_pos_rel: np.ndarray,
    joint_vel: np.ndarray,
    prev_action: np.ndarray,
    command: np.ndarray,
    clock: np.ndarray,
) -> np.ndarray:
    """Concatenation [E, Do] in the order of ``actor_obs_dim``."""
    return np.concatenate([gyro, gravity_b, joint_pos_rel, joint_vel, prev_action, command, clock], axis=1)


def noise_levels(num_actions: int, scale: float) -> np.ndarray:
    """Uniform noise half-width per actor-obs component [Do]: sensor terms only; action, command, clock exact."""
    return (
        np.concatenate(
            [
                np.full(3, NOISE_GYRO),
                np.full(3, NOISE_GRAVITY),
                np.full(29, NOISE_JOINT_POS),
                np.full(29, NOISE_JOINT_VEL),
                np.zeros(num_actions + 3 + 2),
            ]
        )
        * scale
    )


def add_noise(rng: np.random.Generator, obs: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """obs + U(-n, n) per component, ``levels`` [Do] from ``noise_levels`` (all zero: no noise, no draws)."""
    if not levels.any():
        return obs
    return obs + rng.uniform(-1.0, 1.0, obs.shape) * levels


def critic_obs(
    actor_clean: np.ndarray,
    *,
    base_linvel_b: np.ndarray,
    base_height: np.ndarray,
    foot_force_h: np.ndarray,
    contact: np.ndarray,
    friction: np.ndarray,
    payload: np.ndarray,
    gains: np.ndarray,
    push_dv_h: np.ndarray,
    push_age_s: np.ndarray,
) -> np.ndarray:
    """[E, Dc]: noise-free actor obs then the privileged terms of ``PRIVILEGED_FIELDS``."""
    E = actor_clean.shape[0]
    return np.concatenate(
        [
            actor_clean,
            base_linvel_b,
            base_height.reshape(E, 1),
            foot_force_h.reshape(E, 6),
            contact,
            friction.reshape(E, 1),
            payload.reshape(E, 1),
            gains.reshape(E, 3),
            push_dv_h,
            push_age_s.reshape(E, 1),
        ],
        axis=1,
    )
