"""Velocity commands v^cmd = (v_x, v_y, omega_z) in the heading frame (paper Sec. III-C), resampled at random
intervals from the box spanned by the dataset's command grid, so the policy sees the commands D_dyn covers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Fallback ranges [3, 2] (v_x, v_y, omega_z) x (lo, hi) if the dataset section names no command grid.
DEFAULT_RANGES = np.array([[-0.5, 1.5], [-0.5, 0.5], [-1.0, 1.0]])


def command_ranges(dataset_cfg: Any) -> np.ndarray:
    """[3, 2] (lo, hi) per command dim, the bounding box of the dataset's command grid.

    Reads ``dataset_cfg.commands`` (a sequence of (v_x, v_y, omega_z) modes) when the dataset section has it,
    otherwise ``DEFAULT_RANGES``; zero is always inside the box (the standing mode).
    """
    grid = getattr(dataset_cfg, "commands", None)
    if grid is None or len(grid) == 0:
        return DEFAULT_RANGES.copy()
    g = np.asarray(grid, dtype=np.float64).reshape(-1, 3)  # [M, 3]
    lo = np.minimum(g.min(axis=0), 0.0)
    hi = np.maximum(g.max(axis=0), 0.0)
    return np.stack([lo, hi], axis=1)


def sample_commands(
    rng: np.random.Generator, n: int, ranges: np.ndarray, *, zero_prob: float, deadband: float
) -> np.ndarray:
    """``n`` commands [n, 3], uniform in ``ranges`` [3, 2]; a fraction ``zero_prob`` is exactly zero and planar
    speed / yaw rate below ``deadband`` snap to zero (the policy must also learn to stand)."""
    lo, hi = ranges[:, 0], ranges[:, 1]
    cmd = lo + (hi - lo) * rng.random((n, 3))  # [n, 3]
    planar = np.linalg.norm(cmd[:, :2], axis=1) < deadband
    cmd[planar, :2] = 0.0
    cmd[np.abs(cmd[:, 2]) < deadband, 2] = 0.0
    cmd[rng.random(n) < zero_prob] = 0.0
    return cmd


def sample_intervals(rng: np.random.Generator, n: int, interval_s: tuple[float, float], dt: float) -> np.ndarray:
    """Steps until the next resample [n] int >= 1, from U(lo, hi) seconds at control period ``dt``."""
    lo, hi = interval_s
    if not 0.0 < lo <= hi:
        raise ValueError(f"env.command_resample_s: need 0 < lo <= hi, got {interval_s}")
    return np.maximum(1, np.round((lo + (hi - lo) * rng.random(n)) / dt)).astype(np.int64)


class CommandState:
    """Current command and resample countdown of every env [E]; ``fixed`` envs keep their command (evaluation)."""

    def __init__(self, num_envs: int, ranges: np.ndarray, *, interval_s: tuple[float, float], dt: float,
                 zero_prob: float, deadband: float) -> None:
        self.ranges = np.asarray(ranges, dtype=np.float64).reshape(3, 2)
        self.interval_s, self.dt = interval_s, dt
        self.zero_prob, self.deadband = zero_prob, deadband
        self.command = np.zeros((num_envs, 3))  # [E, 3]
        self.countdown = np.ones(num_envs, dtype=np.int64)  # [E]
        self.fixed = np.zeros(num_envs, dtype=bool)  # [E]

    def resample(self, rng: np.random.Generator, env_ids: np.ndarray) -> None:
        """New random commands and intervals for ``env_ids`` (the fixed flag is cleared)."""
        ids = np.asarray(env_ids, dtype=np.int64)
        if ids.size == 0:
            return
        self.command[ids] = sample_commands(rng, ids.size, self.ranges, zero_prob=self.zero_prob,
                                            deadband=self.deadband)
        self.countdown[ids] = sample_intervals(rng, ids.size, self.interval_s, self.dt)
        self.fixed[ids] = False

    def set(self, env_ids: np.ndarray, commands: np.ndarray) -> None:
        """Fix the commands of ``env_ids`` [n] to ``commands`` [n, 3] until their next reset (no resampling)."""
        ids = np.asarray(env_ids, dtype=np.int64)
        self.command[ids] = np.asarray(commands, dtype=np.float64).reshape(ids.size, 3)
        self.fixed[ids] = True

    def tick(self, rng: np.random.Generator) -> np.ndarray:
        """Advance one control step; resample the envs whose interval ran out. Returns their ids."""
        self.countdown -= 1
        due = np.flatnonzero((self.countdown <= 0) & ~self.fixed)
        self.resample(rng, due)
        return due
