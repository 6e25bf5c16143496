"""Domain randomisation of the actor environments, one MjModel per env (``mujoco.rollout`` takes a model list).

Sampled per env at every reset: floor/foot friction, link masses (and inertias), torso payload, torso CoM offset,
PD stiffness and damping scales, motor strength (torque and torque limit), action delay. Each range is a
half-width in ``cfg.env`` where 0 disables that randomisation; observation noise lives in observations.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.config import EnvConfig


@dataclass
class DRParams:
    """Per-env randomised parameters, arrays over envs E."""

    friction: np.ndarray  # [E] friction scale
    link_mass: np.ndarray  # [E, nbody] mass scale per body (world body's entry unused)
    payload: np.ndarray  # [E] kg added to the torso
    com_offset: np.ndarray  # [E, 3] m added to the torso CoM (body frame)
    kp: np.ndarray  # [E] stiffness scale
    kd: np.ndarray  # [E] damping scale
    strength: np.ndarray  # [E] motor strength scale
    delay: np.ndarray  # [E] int, action delay in control steps

    @staticmethod
    def nominal(num_envs: int, nbody: int) -> DRParams:
        ones = np.ones(num_envs)
        return DRParams(
            friction=ones.copy(),
            link_mass=np.ones((num_envs, nbody)),
            payload=np.zeros(num_envs),
            com_offset=np.zeros((num_envs, 3)),
            kp=ones.copy(),
            kd=ones.copy(),
            strength=ones.copy(),
            delay=np.zeros(num_envs, dtype=np.int64),
        )


def _scale(rng: np.random.Generator, half: float, shape: tuple[int, ...]) -> np.ndarray:
    return 1.0 + rng.uniform(-half, half, shape) if half > 0.0 else np.ones(shape)


def _offset(rng: np.random.Generator, half: float, shape: tuple[int, ...]) -> np.ndarray:
    return rng.uniform(-half, half, shape) if half > 0.0 else np.zeros(shape)


# DRParams field -> the cfg.env key of its range, in the order ``sample_dr`` draws them (the random stream of a
# reset depends on it; common/env/events.py runs its randomisation terms in this order too)
FIELD_KEYS: dict[str, str] = {
    "delay": "action_delay_steps",
    "friction": "dr_friction",
    "link_mass": "dr_link_mass",
    "payload": "dr_payload",
    "com_offset": "dr_com_offset",
    "kp": "dr_kp",
    "kd": "dr_kd",
    "strength": "dr_motor_strength",
}
SCALE_KEYS = ("dr_friction", "dr_link_mass", "dr_kp", "dr_kd", "dr_motor_strength")  # half-widths of a factor


def _check_scale(cfg: EnvConfig, key: str) -> None:
    if not 0.0 <= getattr(cfg, key) < 1.0:
        raise ValueError(f"env.{key}: a scale half-width must be in [0, 1), got {getattr(cfg, key)}")


def sample_field(
    rng: np.random.Generator, field: str, n: int, nbody: int, cfg: EnvConfig, level: float = 1.0
) -> np.ndarray:
    """``n`` draws of one ``DRParams`` field, its half-width (or largest delay) times the curriculum ``level``; a
    range of 0 gives the nominal value and consumes no random numbers."""
    key = FIELD_KEYS[field]
    lv = min(1.0, max(0.0, float(level)))
    if field == "delay":
        max_delay = int(np.floor(lv * cfg.action_delay_steps + 1e-9))
        delay = rng.integers(0, max_delay + 1, n) if max_delay > 0 else np.zeros(n, dtype=np.int64)
        return delay.astype(np.int64)
    if key in SCALE_KEYS:
        _check_scale(cfg, key)
    shape = {"link_mass": (n, nbody), "com_offset": (n, 3)}.get(field, (n,))
    draw = _offset if field in ("payload", "com_offset") else _scale
    return draw(rng, lv * getattr(cfg, key), shape)


def sample_dr(rng: np.random.Generator, n: int, nbody: int, cfg: EnvConfig, level: float = 1.0) -> DRParams:
    """``n`` independent draws of every field (``sample_field`` in ``FIELD_KEYS`` order)."""
    for key in SCALE_KEYS:
        _check_scale(cfg, key)
    return DRParams(**{f: sample_field(rng, f, n, nbody, cfg, level) for f in FIELD_KEYS})


def assign(dst: DRParams, env_ids: np.ndarray, src: DRParams) -> None:
    """dst[env_ids] = src (src holds len(env_ids) draws)."""
    for f in ("friction", "link_mass", "payload", "com_offset", "kp", "kd", "strength", "delay"):
        getattr(dst, f)[env_ids] = getattr(src, f)


def apply_to_model(
    model: mujoco.MjModel,
    nominal: mujoco.MjModel,
    p: DRParams,
    i: int,
    *,
    torso: int,
    actuators: np.ndarray,
    scratch: mujoco.MjData,
) -> None:
    """Write env ``i``'s parameters into its own ``model`` from the ``nominal`` one, then recompute the derived
    constants (``mj_setConst``: subtree masses feed the CoM sensors)."""
    model.geom_friction[:, 0] = nominal.geom_friction[:, 0] * p.friction[i]
    model.body_mass[:] = nominal.body_mass * p.link_mass[i]
    model.body_inertia[:] = nominal.body_inertia * p.link_mass[i][:, None]  # same density: inertia ~ mass
    # the payload is a point mass at the torso CoM: adds mass, keeps the inertia about the CoM
    model.body_mass[torso] = max(0.1 * nominal.body_mass[torso], model.body_mass[torso] + p.payload[i])
    model.body_ipos[torso] = nominal.body_ipos[torso] + p.com_offset[i]
    # position servo: tau = s (kp_s kp (q* - q) - kd_s kv qdot), |tau| <= s tau_max
    s = p.strength[i]
    kp = nominal.actuator_gainprm[actuators, 0] * p.kp[i] * s
    kv = -nominal.actuator_biasprm[actuators, 2] * p.kd[i] * s
    model.actuator_gainprm[actuators, 0] = kp
    model.actuator_biasprm[actuators, 1] = -kp
    model.actuator_biasprm[actuators, 2] = -kv
    model.actuator_forcerange[actuators] = nominal.actuator_forcerange[actuators] * s
    mujoco.mj_setConst(model, scratch)
