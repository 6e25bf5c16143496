"""Episode terminations exactly as the paper's (Experiments, Success Rate): falls told apart from time-outs.

A fall is any of: a contact at the termination body (the torso), base height below 0.30 m, or a projected-gravity
component along the body x or y axis above 0.8 in magnitude (|pitch| or |roll| of about 53 deg). A time-out is
the episode reaching its length without a fall; the learner bootstraps V at time-outs and not at falls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_BASE_HEIGHT = 0.30  # m, paper
MAX_TILT_GRAVITY = 0.8  # |g_x| or |g_y| of the unit projected gravity, paper


@dataclass(frozen=True)
class Terminations:
    """Per-env flags [E] bool; ``done = fell | timeout`` and ``fell & timeout`` never both hold."""

    torso_contact: np.ndarray
    base_low: np.ndarray
    tilted: np.ndarray
    fell: np.ndarray
    timeout: np.ndarray

    @property
    def done(self) -> np.ndarray:
        return self.fell | self.timeout


def torso_contact(contact_count: np.ndarray) -> np.ndarray:
    """Torso touches anything: the contact sensor's number of contacts [E] > 0."""
    return np.asarray(contact_count) > 0.5


def base_too_low(base_height: np.ndarray, min_height: float = MIN_BASE_HEIGHT) -> np.ndarray:
    """Base (pelvis) height [E] below ``min_height`` m."""
    return np.asarray(base_height) < min_height


def tilted(gravity_b: np.ndarray, limit: float = MAX_TILT_GRAVITY) -> np.ndarray:
    """|g_x| > limit or |g_y| > limit of the unit projected gravity [E, 3] in the base frame."""
    g = np.asarray(gravity_b)
    return (np.abs(g[:, 0]) > limit) | (np.abs(g[:, 1]) > limit)


def terminations(
    *,
    torso_contact_count: np.ndarray,
    base_height: np.ndarray,
    gravity_b: np.ndarray,
    episode_step: np.ndarray,
    max_episode_steps: int,
) -> Terminations:
    """All conditions for one control step; ``episode_step`` [E] counts steps taken in the episode (1 after the
    first step), so a time-out fires on the step that completes ``max_episode_steps``."""
    c = torso_contact(torso_contact_count)
    low = base_too_low(base_height)
    tilt = tilted(gravity_b)
    fell = c | low | tilt
    timeout = (np.asarray(episode_step) >= max_episode_steps) & ~fell
    return Terminations(torso_contact=c, base_low=low, tilted=tilt, fell=fell, timeout=timeout)
