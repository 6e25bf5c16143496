"""Curriculum of the training perturbations, driven by a measured quantity (issue: training that works).

One level l in [0, 1] scales every perturbation of the actor environments: domain-randomisation half-widths,
observation noise, the largest action delay and the largest push. The level follows the policy's *survival time*:
the expected time to a fall, estimated from an exponentially weighted count of falls over env steps (an unbiased
rate estimate, unlike the mean length of finished episodes, which short episodes dominate). It rises by ``step``
per chunk while the survival time is above ``up_s``, falls by ``step`` while it is below ``down_s``.
"""

from __future__ import annotations

from dataclasses import dataclass


def survival_time_s(falls: float, env_steps: float, dt: float, cap_s: float) -> float:
    """Expected time to a fall: dt * steps / falls (a fall rate per step of falls / steps), capped at cap_s."""
    if falls <= 0.0:
        return float(cap_s)
    return float(min(cap_s, dt * env_steps / falls))


def next_level(level: float, survival_s: float, *, up_s: float, down_s: float, step: float) -> float:
    """l + step if survival >= up_s, l - step if survival < down_s, else l; clipped to [0, 1]."""
    if survival_s >= up_s:
        level += step
    elif survival_s < down_s:
        level -= step
    return float(min(1.0, max(0.0, level)))


@dataclass
class SurvivalCurriculum:
    """The level and its exponentially weighted fall / step counts (decay per chunk)."""

    dt: float
    cap_s: float
    up_s: float
    down_s: float
    step: float
    decay: float = 0.9
    level: float = 0.0
    falls: float = 0.0
    steps: float = 0.0

    def observe(self, falls: int, env_steps: int) -> float:
        """Fold one chunk's falls and env steps in; returns the new level."""
        self.falls = self.decay * self.falls + float(falls)
        self.steps = self.decay * self.steps + float(env_steps)
        self.level = next_level(self.level, self.survival_s, up_s=self.up_s, down_s=self.down_s, step=self.step)
        return self.level

    @property
    def survival_s(self) -> float:
        return survival_time_s(self.falls, self.steps, self.dt, self.cap_s)
