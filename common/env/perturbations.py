"""External perturbations: instantaneous floating-base velocity impulses Delta v (paper, Experiments).

A push adds Delta v to the base's linear velocity (the free joint's world-frame qvel[0:3]), i.e. an impulse
J = m Delta v on the whole robot at its base. Training pushes come at random intervals with a random planar
direction and a magnitude whose maximum follows the curriculum level; evaluation calls ``push(env_ids, dv)``.
"""

from __future__ import annotations

import numpy as np


def curriculum_max_dv(level: float, *, dv_start: float, dv_end: float) -> float:
    """Max planar |Delta v| at curriculum ``level`` in [0, 1]: dv_start + (dv_end - dv_start) * level."""
    frac = min(1.0, max(0.0, float(level)))
    return float(dv_start + (dv_end - dv_start) * frac)


def sample_push(rng: np.random.Generator, n: int, max_dv: float, max_dv_z: float = 0.0) -> np.ndarray:
    """``n`` impulses [n, 3] (world frame): uniform direction in the plane, |dv_xy| ~ U(0, max_dv),
    dv_z ~ U(-max_dv_z, max_dv_z)."""
    theta = rng.uniform(-np.pi, np.pi, n)
    mag = rng.uniform(0.0, max_dv, n)
    dz = rng.uniform(-max_dv_z, max_dv_z, n) if max_dv_z > 0.0 else np.zeros(n)
    return np.stack([mag * np.cos(theta), mag * np.sin(theta), dz], axis=1)


def apply_push(base_linvel_w: np.ndarray, env_ids: np.ndarray, dv: np.ndarray) -> None:
    """In place: v_base[env_ids] += dv. ``base_linvel_w`` [E, 3] is a view of the state's free-joint qvel."""
    ids = np.asarray(env_ids, dtype=np.int64)
    base_linvel_w[ids] += np.asarray(dv, dtype=np.float64).reshape(ids.size, 3)


class PushState:
    """Countdown to the next training push, and the last push of each env (critic's privileged input)."""

    def __init__(self, num_envs: int, interval_s: tuple[float, float], dt: float) -> None:
        lo, hi = interval_s
        if not 0.0 < lo <= hi:
            raise ValueError(f"env.push_interval_s: need 0 < lo <= hi, got {interval_s}")
        self.interval_s, self.dt = interval_s, dt
        self.countdown = np.zeros(num_envs, dtype=np.int64)  # [E] steps to the next push
        self.last_dv = np.zeros((num_envs, 3))  # [E, 3] last applied dv, world frame
        self.steps_since = np.full(num_envs, 10_000, dtype=np.int64)  # [E]

    def rearm(self, rng: np.random.Generator, env_ids: np.ndarray) -> None:
        """New countdown for ``env_ids`` (at reset and after each push); forget the last push."""
        ids = np.asarray(env_ids, dtype=np.int64)
        lo, hi = self.interval_s
        self.countdown[ids] = np.maximum(1, np.round(rng.uniform(lo, hi, ids.size) / self.dt)).astype(np.int64)

    def forget(self, env_ids: np.ndarray) -> None:
        ids = np.asarray(env_ids, dtype=np.int64)
        self.last_dv[ids] = 0.0
        self.steps_since[ids] = 10_000

    def record(self, env_ids: np.ndarray, dv: np.ndarray) -> None:
        ids = np.asarray(env_ids, dtype=np.int64)
        self.last_dv[ids] = np.asarray(dv, dtype=np.float64).reshape(ids.size, 3)
        self.steps_since[ids] = 0

    def tick(self) -> np.ndarray:
        """Advance one step; ids whose push is due (the caller samples, applies, records and rearms them)."""
        self.countdown -= 1
        self.steps_since += 1
        return np.flatnonzero(self.countdown <= 0)
