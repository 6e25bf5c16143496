"""External perturbations: instantaneous floating-base velocity impulses Delta v (paper, Experiments).

A push adds Delta v to the base's linear velocity (the free joint's world-frame qvel[0:3]), i.e. an impulse
J = m Delta v on the whole robot at its base. Training pushes (the ``push`` event term, common/env/events.py) come at
random intervals with a random planar direction and a magnitude whose maximum follows the curriculum level;
evaluation calls ``G1Env.push(env_ids, dv)``.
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


# heading-frame direction of a push, named as the evaluation names them (eval.directions) and as the stats do
PUSH_DIRECTIONS: tuple[tuple[str, str], ...] = (("+x", "front"), ("-x", "back"), ("+y", "left"), ("-y", "right"))


def push_direction(dv_w: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """[n] int8: index into ``PUSH_DIRECTIONS`` of each push ``dv_w`` [n, 3] (world frame) seen from a robot of
    heading ``yaw`` [n]: its dominant heading-frame axis, 0 +x (from behind, forward), 1 -x, 2 +y (to the left),
    3 -y; a tie of |x| and |y| counts as x."""
    dv_w, yaw = np.asarray(dv_w, np.float64).reshape(-1, 3), np.asarray(yaw, np.float64).reshape(-1)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c * dv_w[:, 0] + s * dv_w[:, 1], -s * dv_w[:, 0] + c * dv_w[:, 1]  # R_z(-yaw) dv
    along = np.abs(x) >= np.abs(y)
    return np.where(along, np.where(x >= 0, 0, 1), np.where(y >= 0, 2, 3)).astype(np.int8)


class PushState:
    """The last push of each env and its age in control steps: the critic's privileged push input.

    Training pushes (when they come) are the ``push`` event term of common/env/events.py, on its own interval
    clock; evaluation pushes come through ``G1Env.push``. Both are recorded here."""

    def __init__(self, num_envs: int) -> None:
        self.last_dv = np.zeros((num_envs, 3))  # [E, 3] last applied dv, world frame
        self.steps_since = np.full(num_envs, 10_000, dtype=np.int64)  # [E]
        self.direction = np.full(num_envs, -1, dtype=np.int8)  # [E] PUSH_DIRECTIONS index at push time, -1 none

    def forget(self, env_ids: np.ndarray) -> None:
        ids = np.asarray(env_ids, dtype=np.int64)
        self.last_dv[ids] = 0.0
        self.steps_since[ids] = 10_000
        self.direction[ids] = -1

    def record(self, env_ids: np.ndarray, dv: np.ndarray, yaw: np.ndarray | None = None) -> None:
        """The pushes ``dv`` [n, 3] of ``env_ids`` now; ``yaw`` [n], the robots' headings, sets their direction."""
        ids = np.asarray(env_ids, dtype=np.int64)
        self.last_dv[ids] = np.asarray(dv, dtype=np.float64).reshape(ids.size, 3)
        self.steps_since[ids] = 0
        self.direction[ids] = -1 if yaw is None else push_direction(self.last_dv[ids], yaw)

    def advance(self) -> None:
        """One control step has passed (before this step's pushes are recorded)."""
        self.steps_since += 1
