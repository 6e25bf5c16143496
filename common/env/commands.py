"""Velocity commands v^cmd = (v_x, v_y, omega_z) in the heading frame (paper Sec. III-C), resampled at random
intervals from the dataset's command grid (per mode, the box its commands span), so the policy is asked for the
commands D_dyn covers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Fallback: one box [3, 2] (v_x, v_y, omega_z) x (lo, hi) if the dataset section names no command grid.
DEFAULT_BOXES = np.array([[[-0.5, 1.5], [-0.5, 0.5], [-1.0, 1.0]]])


def command_modes(dataset_cfg: Any) -> tuple[tuple[str, ...], np.ndarray]:
    """(mode names, boxes [M, 3, 2]): per locomotion mode of the dataset (fields ``<mode>_commands``, in name
    order), the (lo, hi) box of its grid; ``(("any",), DEFAULT_BOXES)`` if the section names no grid.

    Sampling a mode and then a command inside its box keeps the policy's commands where D_dyn has reference
    windows (the discriminator is command-conditioned), e.g. no 2.4 m/s run with a 1 rad/s turn.
    """
    names, boxes = [], []
    for field in sorted(vars(dataset_cfg)):
        if not field.endswith("_commands"):
            continue
        grid = np.asarray(getattr(dataset_cfg, field), dtype=np.float64).reshape(-1, 3)  # [n, 3]
        if grid.size:
            names.append(field.removesuffix("_commands"))
            boxes.append(np.stack([grid.min(axis=0), grid.max(axis=0)], axis=1))
    if not boxes:
        return ("any",), DEFAULT_BOXES.copy()
    return tuple(names), np.stack(boxes)


def command_boxes(dataset_cfg: Any) -> np.ndarray:
    """[M, 3, 2]: the boxes of ``command_modes``."""
    return command_modes(dataset_cfg)[1]


def draw_modes(rng: np.random.Generator, n: int, n_modes: int, active: np.ndarray | None = None) -> np.ndarray:
    """[n] int: a mode index uniformly among the ``active`` ones ([n_modes] bool; None: all)."""
    modes = np.flatnonzero(active) if active is not None else np.arange(n_modes)
    if modes.size == 0:
        raise ValueError("command modes: no active command mode")
    return modes[rng.integers(0, modes.size, n)]


def commands_in_modes(
    rng: np.random.Generator, modes: np.ndarray, boxes: np.ndarray, *, zero_prob: float, deadband: float
) -> np.ndarray:
    """Commands [n, 3], each uniform in the box of ``boxes`` [M, 3, 2] its mode of ``modes`` [n] names; a fraction
    ``zero_prob`` is exactly zero and planar speed / yaw rate below ``deadband`` snap to zero."""
    b = boxes[modes]  # [n, 3, 2]
    lo, hi = b[..., 0], b[..., 1]
    cmd = lo + (hi - lo) * rng.random((len(modes), 3))  # [n, 3]
    planar = np.linalg.norm(cmd[:, :2], axis=1) < deadband
    cmd[planar, :2] = 0.0
    cmd[np.abs(cmd[:, 2]) < deadband, 2] = 0.0
    cmd[rng.random(len(modes)) < zero_prob] = 0.0
    return cmd


def sample_commands(
    rng: np.random.Generator,
    n: int,
    boxes: np.ndarray,
    *,
    zero_prob: float,
    deadband: float,
    active: np.ndarray | None = None,
) -> np.ndarray:
    """``n`` commands [n, 3]: a mode uniformly among the ``active`` ones ([M] bool; None: all), then uniform in
    its box of ``boxes`` [M, 3, 2] (``draw_modes``, then ``commands_in_modes``)."""
    modes = draw_modes(rng, n, boxes.shape[0], active)
    return commands_in_modes(rng, modes, boxes, zero_prob=zero_prob, deadband=deadband)


def sample_intervals(rng: np.random.Generator, n: int, interval_s: tuple[float, float], dt: float) -> np.ndarray:
    """Steps until the next resample [n] int >= 1, from U(lo, hi) seconds at control period ``dt``."""
    lo, hi = interval_s
    if not 0.0 < lo <= hi:
        raise ValueError(f"env.command_resample_s: need 0 < lo <= hi, got {interval_s}")
    return np.maximum(1, np.round((lo + (hi - lo) * rng.random(n)) / dt)).astype(np.int64)


class CommandState:
    """Current command and resample countdown of every env [E]; ``fixed`` envs keep their command (evaluation).
    ``mode`` [E] is the index (into the boxes) of the mode each env's command was drawn from, -1 for a command
    set from outside (``set``) or none yet: what per-mode tracking statistics group by."""

    def __init__(
        self,
        num_envs: int,
        boxes: np.ndarray,
        *,
        interval_s: tuple[float, float],
        dt: float,
        zero_prob: float,
        deadband: float,
    ) -> None:
        self.boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 3, 2)
        self.interval_s, self.dt = interval_s, dt
        self.zero_prob, self.deadband = zero_prob, deadband
        self.command = np.zeros((num_envs, 3))  # [E, 3]
        self.countdown = np.ones(num_envs, dtype=np.int64)  # [E]
        self.fixed = np.zeros(num_envs, dtype=bool)  # [E]
        self.mode = np.full(num_envs, -1, dtype=np.int64)  # [E]
        self.active = np.ones(self.boxes.shape[0], dtype=bool)  # [M] modes sampled (the command curriculum's)

    def resample(self, rng: np.random.Generator, env_ids: np.ndarray) -> None:
        """New random commands and intervals for ``env_ids`` (the fixed flag is cleared)."""
        ids = np.asarray(env_ids, dtype=np.int64)
        if ids.size == 0:
            return
        modes = draw_modes(rng, ids.size, self.boxes.shape[0], self.active)
        self.command[ids] = commands_in_modes(rng, modes, self.boxes, zero_prob=self.zero_prob, deadband=self.deadband)
        self.mode[ids] = modes
        self.countdown[ids] = sample_intervals(rng, ids.size, self.interval_s, self.dt)
        self.fixed[ids] = False

    def set(self, env_ids: np.ndarray, commands: np.ndarray) -> None:
        """Fix the commands of ``env_ids`` [n] to ``commands`` [n, 3] until their next reset (no resampling)."""
        ids = np.asarray(env_ids, dtype=np.int64)
        self.command[ids] = np.asarray(commands, dtype=np.float64).reshape(ids.size, 3)
        self.fixed[ids] = True
        self.mode[ids] = -1

    def tick(self, rng: np.random.Generator) -> np.ndarray:
        """Advance one control step; resample the envs whose interval ran out. Returns their ids."""
        self.countdown -= 1
        due = np.flatnonzero((self.countdown <= 0) & ~self.fixed)
        self.resample(rng, due)
        return due
