"""What the task knows in advance of its observations' distribution: the normalisation of the inputs whose law the
config fixes (``ppo.obs_norm_known``, docs/learner.md (r)).

The running normaliser divides by a std measured so far. An input that a curriculum holds constant (the yaw-rate
command until the turn mode joins, the randomised friction until DR ramps up) has a std of 0, so it is divided by
the floor (1e-2) and sits on the clip (±10) the moment it starts to vary; the first-layer weights it feeds never
saw a gradient before. These inputs have a known law at the curriculum's end: the command is a mode drawn
uniformly, then a point uniform in its box (``commands.sample_commands``), with a share ``zero_prob`` exactly 0;
each randomised parameter is uniform in its range (``randomisation.sample_field``). Their mean and variance under
that law are pinned in the normaliser from the first update on, the same scale the running statistics would reach
once every mode and every range is on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Config
from common.env import commands, observations


@dataclass(frozen=True)
class KnownStats:
    """Pinned statistics of some columns of one observation vector: index [P] int, mean [P], var [P] float64."""

    index: np.ndarray
    mean: np.ndarray
    var: np.ndarray


def uniform_moments(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E[x], E[x^2]) of x ~ U(lo, hi) elementwise: (lo + hi) / 2 and (lo^2 + lo hi + hi^2) / 3."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return (lo + hi) / 2.0, (lo * lo + lo * hi + hi * hi) / 3.0


def mirror_boxes(boxes: np.ndarray) -> np.ndarray:
    """The left-right mirror of command boxes [M, 3, 2]: v_y and omega_z ranges negated, (lo, hi) -> (-hi, -lo)."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    for k in (1, 2):
        out[:, k] = -boxes[:, k, ::-1]
    return out


def command_moments(boxes: np.ndarray, zero_prob: float) -> tuple[np.ndarray, np.ndarray]:
    """(mean [3], var [3]) of the command when every mode of ``boxes`` [M, 3, 2] is sampled: a mode with
    probability 1 / M, a point uniform in its box, and with probability ``zero_prob`` exactly zero.

    E[x] = (1 - z) / M sum_m (lo_m + hi_m) / 2,  E[x^2] = (1 - z) / M sum_m (lo_m^2 + lo_m hi_m + hi_m^2) / 3,
    var = E[x^2] - E[x]^2 (the deadband's snap to 0 of tiny values is left out: it moves these by < deadband^2).
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 3, 2)
    if not 0.0 <= zero_prob <= 1.0:
        raise ValueError(f"command_moments: zero_prob must be in [0, 1], got {zero_prob}")
    m1, m2 = uniform_moments(b[..., 0], b[..., 1])  # [M, 3] each
    mean = (1.0 - zero_prob) * m1.mean(axis=0)
    second = (1.0 - zero_prob) * m2.mean(axis=0)
    return mean, np.maximum(second - mean * mean, 0.0)


# privileged critic field -> the cfg.env half-widths of its components (common/env/randomisation.py) and whether
# the component is a scale around 1 (else an offset around 0)
DR_FIELDS: dict[str, tuple[tuple[str, bool], ...]] = {
    "friction": (("dr_friction", True),),
    "payload": (("dr_payload", False),),
    "gains": (("dr_kp", True), ("dr_kd", True), ("dr_motor_strength", True)),
}


def dr_moments(cfg: Config, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(mean, var) of a randomised-physics critic input at curriculum level 1: U(1 - x, 1 + x) for a scale
    (mean 1, var x^2 / 3), U(-x, x) for an offset (mean 0, var x^2 / 3); a term in ``env.events_off`` is constant."""
    means, vars_ = [], []
    for key, scale in DR_FIELDS[field]:
        half = 0.0 if key in cfg.env.events_off else float(getattr(cfg.env, key))
        means.append(1.0 if scale else 0.0)
        vars_.append(half * half / 3.0)
    return np.asarray(means), np.asarray(vars_)


def known_stats(cfg: Config, num_actions: int) -> tuple[KnownStats, KnownStats]:
    """(actor, critic) pinned statistics of the G1 task: the command in every one of the ``env.obs_history``
    actor frames and in the critic's actor terms, and the critic's friction, payload and gains.

    Under ``ppo.symmetry_augment`` the command law is that of the commands and their mirror images (the learner
    normalises both), so the means of v_y and omega_z are 0 and normalising commutes with the mirror.
    """
    boxes = commands.command_boxes(cfg.dataset)
    if cfg.ppo.symmetry_augment:
        boxes = np.concatenate([boxes, mirror_boxes(boxes)])
    c_mean, c_var = command_moments(boxes, cfg.env.command_zero_prob)
    if cfg.ppo.symmetry_augment:
        c_mean[1:] = 0.0  # exactly (the sum over a box and its mirror leaves rounding)
    frame = dict((n, (a, b)) for n, a, b in observations.actor_obs_layout(num_actions))
    ca, cb = frame["command"]
    d = observations.actor_obs_dim(num_actions)
    actor_idx = np.concatenate([np.arange(ca, cb) + k * d for k in range(cfg.env.obs_history)])
    actor = KnownStats(actor_idx, np.tile(c_mean, cfg.env.obs_history), np.tile(c_var, cfg.env.obs_history))
    idx, mean, var = [np.arange(ca, cb)], [c_mean], [c_var]
    start = d
    for name, n in observations.PRIVILEGED_FIELDS:
        if name in DR_FIELDS:
            m, v = dr_moments(cfg, name)
            idx.append(np.arange(start, start + n))
            mean.append(m)
            var.append(v)
        start += n
    critic = KnownStats(np.concatenate(idx), np.concatenate(mean), np.concatenate(var))
    return actor, critic
