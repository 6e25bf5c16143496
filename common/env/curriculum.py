"""Curricula of the actor environments, each driven by a measured quantity (issue: training that works).

Perturbations (``SurvivalCurriculum``) follow the survival time; the command modes sampled
(``CommandCurriculum``) follow how well the policy tracks the commands it is already given; with
``env.push_curriculum = "success"`` the push magnitude has its own level (``PushCurriculum``), which follows the
fraction of pushes the policy survives.

One level l in [0, 1] scales every perturbation of the actor environments: domain-randomisation half-widths,
observation noise, the largest action delay and the largest push. The level follows the policy's *survival time*:
the expected time to a fall, estimated from an exponentially weighted count of falls over env steps (an unbiased
rate estimate, unlike the mean length of finished episodes, which short episodes dominate). It rises by ``step``
per chunk while the survival time is above ``up_s``, falls by ``step`` while it is below ``down_s``.

Each curriculum's state (level and running counts) is a flat map of floats, ``state()`` / ``load()``, keyed as in
``STATE_BOUNDS``: the actor sends it with every chunk, the learner checkpoints the newest and publishes it with the
weights, and a fresh actor starts from it, so a resumed or restarted run goes on at the difficulty it reached
instead of starting again from level 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import numpy as np


def survival_time_s(falls: float, env_steps: float, dt: float, cap_s: float) -> float:
    """Expected time to a fall: dt * steps / falls (a fall rate per step of falls / steps), capped at cap_s."""
    if falls <= 0.0:
        return float(cap_s)
    return float(min(cap_s, dt * env_steps / falls))


def next_level(level: float, measure: float, *, up: float, down: float, step: float) -> float:
    """l + step if measure >= up, l - step if measure < down, else l; clipped to [0, 1] (the dead-band rule of
    both curricula: the survival time in s, the fraction of pushes survived)."""
    if measure >= up:
        level += step
    elif measure < down:
        level -= step
    return float(min(1.0, max(0.0, level)))


# The running counts are exponentially weighted sums (decay 0.9 per chunk, about 10 chunks' worth; the command
# curriculum's spans env.command_curriculum_window_s, at most 600 s: a steady count of num_envs x 600 s / dt, 3.8e6 at
# 128 envs and 20 ms), so a real one stays far below MAX_COUNT for any actor size up to 30k envs; the cap bounds how
# long a forged state can hold a fresh actor's level (1e9 over a real 3e4 decays away in about 100 chunks at 0.9)
MAX_COUNT = 1e9
# every key of a curriculum state -> its (lo, hi) bounds; one source for the curricula, the wire check and the tests
STATE_BOUNDS: dict[str, tuple[float, float]] = {
    "survival/level": (0.0, 1.0),
    "survival/falls": (0.0, MAX_COUNT),
    "survival/steps": (0.0, MAX_COUNT),
    "push/level": (0.0, 1.0),
    "push/survived": (0.0, MAX_COUNT),
    "push/decided": (0.0, MAX_COUNT),
    "push/falls": (0.0, MAX_COUNT),
    "push/exposure_s": (0.0, MAX_COUNT),
    "command/active": (1.0, 1024.0),
    "command/q_sum": (0.0, MAX_COUNT),
    "command/q_count": (0.0, MAX_COUNT),
    "command/since": (0.0, MAX_COUNT),
}
INTEGER_KEYS = frozenset({"command/active", "command/since"})  # counts of modes and chunks
# (part, whole): a count of events can not exceed the count it is a share of (a fall per step at most; q <= 1)
CONSISTENT = (
    ("push/survived", "push/decided"),
    ("survival/falls", "survival/steps"),
    ("command/q_sum", "command/q_count"),
)


def check_state(state: Mapping[str, float]) -> str | None:
    """None if every key of ``state`` is a key of ``STATE_BOUNDS`` with a finite value in its bounds, integer
    where it counts modes or chunks, and no part exceeds its whole (``CONSISTENT``); else the reason."""
    for k, v in state.items():
        if k not in STATE_BOUNDS:
            return f"'{str(k)[:60]}' is not a curriculum state key (expected one of {sorted(STATE_BOUNDS)})"
        lo, hi = STATE_BOUNDS[k]
        if not (math.isfinite(v) and lo <= v <= hi):
            return f"'{k}' = {v}: must be finite and in [{lo:g}, {hi:g}]"
        if k in INTEGER_KEYS and v != int(v):
            return f"'{k}' = {v}: must be an integer"
    for part, whole in CONSISTENT:
        if part in state and state[part] > state.get(whole, math.inf):
            return f"'{part}' ({state[part]:g}) exceeds '{whole}' ({state[whole]:g})"
    return None


# the actor's episode_stats that report a curriculum's level -> its state key
LEVEL_STATS = {"curriculum_level": "survival/level", "push_level": "push/level", "command_modes": "command/active"}


def state_from_stats(stats: Mapping[str, float]) -> dict[str, float]:
    """The levels in a metrics row's episode stats (``curriculum_level`` etc., with or without the ``episode/``
    prefix), without running counts: how a run from before curriculum states were checkpointed resumes at the
    difficulty it had reached. Values out of bounds are clipped; a mode count, a mean over the update's chunks,
    is rounded up (modes never leave, so the newest chunk had the most)."""
    out: dict[str, float] = {}
    for name, key in LEVEL_STATS.items():
        v = stats.get(name, stats.get(f"episode/{name}"))
        if v is None or not math.isfinite(float(v)):
            continue
        lo, hi = STATE_BOUNDS[key]
        v = float(math.ceil(v - 1e-9)) if key in INTEGER_KEYS else float(v)  # modes never leave: the newest
        out[key] = min(hi, max(lo, v))
    return out


class _Stateful:
    """``state()`` / ``load()`` over the fields in ``STATE`` under ``PREFIX`` (keys of ``STATE_BOUNDS``)."""

    PREFIX: ClassVar[str]
    STATE: ClassVar[tuple[str, ...]]

    def state(self) -> dict[str, float]:
        return {f"{self.PREFIX}/{name}": float(getattr(self, name)) for name in self.STATE}

    def load(self, state: Mapping[str, float]) -> bool:
        """Take this curriculum's keys of ``state`` (checked with ``check_state``; ValueError otherwise); True if
        it had any."""
        if (why := check_state(state)) is not None:
            raise ValueError(f"curriculum state: {why}")
        mine = {name: float(state[f"{self.PREFIX}/{name}"]) for name in self.STATE if f"{self.PREFIX}/{name}" in state}
        for name, v in mine.items():
            setattr(self, name, int(v) if f"{self.PREFIX}/{name}" in INTEGER_KEYS else float(v))
        return bool(mine)


@dataclass
class SurvivalCurriculum(_Stateful):
    """The level and its exponentially weighted fall / step counts (decay per chunk)."""

    PREFIX: ClassVar[str] = "survival"
    STATE: ClassVar[tuple[str, ...]] = ("level", "falls", "steps")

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
        self.level = next_level(self.level, self.survival_s, up=self.up_s, down=self.down_s, step=self.step)
        return self.level

    @property
    def survival_s(self) -> float:
        return survival_time_s(self.falls, self.steps, self.dt, self.cap_s)


# ---------------------------------------------------------------------------------------------------------------
# Push recovery


def push_outcome_masks(
    age_steps: np.ndarray,
    fell: np.ndarray,
    dv: np.ndarray,
    *,
    window_steps: int,
    min_dv: float,
    timeout: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(survived [E], failed [E]) bool: the envs whose push was decided at this control step. ``age_steps`` [E]:
    control steps since each env's last push, counted at this step (1 on the first step after it); ``fell`` [E]:
    this step ended in a fall; ``dv`` [E]: that push's planar |dv| (m/s). A push of at least ``min_dv`` fails
    when a fall comes within ``window_steps`` of it and is survived when its age reaches ``window_steps`` without
    one; each push is decided once (a fall resets the env, which forgets its push). An episode that times out
    (``timeout`` [E]) inside a window ends the trial early: survived if at least half the window had passed (most
    push falls come within the first second), else not counted, so neither censoring nor a guess biases the
    rate much."""
    age, fell, dv = np.asarray(age_steps), np.asarray(fell, bool), np.asarray(dv)
    counted = dv >= min_dv
    failed = counted & fell & (age <= window_steps)
    reached = age == window_steps
    if timeout is not None:
        reached = reached | (np.asarray(timeout, bool) & (age < window_steps) & (2 * age >= window_steps))
    survived = counted & ~fell & reached
    return survived, failed


def push_outcomes(
    age_steps: np.ndarray,
    fell: np.ndarray,
    dv: np.ndarray,
    *,
    window_steps: int,
    min_dv: float,
    timeout: np.ndarray | None = None,
) -> tuple[int, int]:
    """(survived, failed) pushes decided at this control step: the counts of ``push_outcome_masks``."""
    survived, failed = push_outcome_masks(
        age_steps, fell, dv, window_steps=window_steps, min_dv=min_dv, timeout=timeout
    )
    return int(survived.sum()), int(failed.sum())


def window_survival(falls: float, exposure_s: float, window_s: float) -> float:
    """B = exp(-h W), h = falls / exposure_s: the chance of getting through a window of W s at the fall rate of
    the time outside push trials (1 with no exposure yet or W = 0)."""
    if exposure_s <= 0.0 or window_s <= 0.0:
        return 1.0
    return float(math.exp(-window_s * falls / exposure_s))


MIN_BASELINE = 0.75  # the correction at most divides by this: ×4/3


def baseline_corrected_success(success: float, baseline: float) -> float:
    """min(1, S / max(B, MIN_BASELINE)): S the fraction of push trials survived, B the chance of surviving the
    window anyway (``window_survival``). With independent causes S = S_push B, so S / B is the fraction of
    pushes survived, net of the falls that would have come without the push (at a 15 s survival time B = 0.88
    for a 2 s window: an 80 % threshold on S alone asks for 91 % of the pushes). The floor: a young policy that
    falls every second has B = 0.14, and pushes reach only envs that have lived 5 s since the last (a selected,
    sturdier set), so S / B would read 1 at 30 % survived and climb p blindly; with the floor the level needs
    at least 60 % survived (0.8 x 0.75) to rise."""
    return float(min(1.0, success / max(baseline, MIN_BASELINE)))


@dataclass
class PushCurriculum(_Stateful):
    """The push level p in [0, 1] (largest push push_dv_start + (push_dv_end - push_dv_start) p) and the
    exponentially weighted counts of survived and decided pushes (decay per chunk). p rises by ``step`` per
    chunk while the success rate is at least ``up``, falls while it is below ``down``: the policy trains on the
    pushes at the edge of what it recovers from, whatever else makes it fall. With ``window_s`` > 0 the rate is
    ``baseline_corrected_success``, from weighted counts of the falls outside push trials and of the time they
    were counted over (``falls``, ``exposure_s``); with 0 it is the raw fraction."""

    PREFIX: ClassVar[str] = "push"
    STATE: ClassVar[tuple[str, ...]] = ("level", "survived", "decided", "falls", "exposure_s")

    up: float
    down: float
    step: float
    decay: float = 0.9
    window_s: float = 0.0
    level: float = 0.0
    survived: float = 0.0
    decided: float = 0.0
    falls: float = 0.0
    exposure_s: float = 0.0

    def observe(
        self,
        survived: int,
        failed: int,
        *,
        counting: bool = True,
        other_falls: float = 0.0,
        other_s: float = 0.0,
    ) -> float:
        """Fold one chunk's push outcomes in; returns the new level. Only a chunk that decided trials moves p by
        the success rate; one that decided none holds p, unless ``counting`` is False (the pushes are too small
        for trials to be common, e.g. at p = 0; the actor uses largest < 2 min_dv): then p rises, or it could
        never produce the trials that move it. Without this rule p would climb blindly while a young policy
        falls before any push comes, and freeze at 0 once it got there. ``other_falls`` / ``other_s``: the falls
        outside trial windows and the env time outside them (s) in this chunk, the baseline's measure."""
        self.survived = self.decay * self.survived + float(survived)
        self.decided = self.decay * self.decided + float(survived + failed)
        self.falls = self.decay * self.falls + float(other_falls)
        self.exposure_s = self.decay * self.exposure_s + float(other_s)
        if survived + failed:
            self.level = next_level(self.level, self.rate, up=self.up, down=self.down, step=self.step)
        elif not counting:
            self.level = float(min(1.0, self.level + self.step))
        return self.level

    @property
    def success(self) -> float:
        """Weighted fraction of decided pushes survived (1 before any was decided)."""
        return self.survived / self.decided if self.decided > 0.0 else 1.0

    @property
    def baseline(self) -> float:
        """The chance of getting through a trial window without the push (1 without the correction)."""
        return window_survival(self.falls, self.exposure_s, self.window_s)

    @property
    def rate(self) -> float:
        """What the level follows: the success rate, baseline-corrected when ``window_s`` > 0."""
        return baseline_corrected_success(self.success, self.baseline) if self.window_s > 0.0 else self.success


# ---------------------------------------------------------------------------------------------------------------
# Command modes


def tracking_quality(
    v_xy: np.ndarray, yaw_rate: np.ndarray, command: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """(q [E], moving [E] bool): q = exp(-(|v_xy - v^cmd_xy|^2 + (omega_z - omega^cmd_z)^2) / sigma), the product of
    the two tracking kernels of r^G (1: perfect, exp(-1) at a 0.5 m/s error with sigma 0.25); ``moving`` marks
    the envs with a non-zero command, the only ones whose q says anything about tracking a motion."""
    err = np.sum(np.square(v_xy - command[:, :2]), axis=1) + np.square(yaw_rate - command[:, 2])  # [E]
    return np.exp(-err / sigma), np.any(command != 0.0, axis=1)


def quality_by_mode(
    q: np.ndarray, mode: np.ndarray, counted: np.ndarray, n_modes: int
) -> tuple[np.ndarray, np.ndarray]:
    """(sums [M], counts [M]) of the tracking quality ``q`` [E] over the ``counted`` [E] envs, grouped by the mode
    index ``mode`` [E] their command was drawn from (-1, a command set from outside, is in no group):
    sums_m = sum_{e counted, mode_e = m} q_e. Which command a curriculum's mean quality is held back by."""
    keep = np.asarray(counted, bool) & (np.asarray(mode) >= 0)
    idx = np.asarray(mode)[keep]
    return (
        np.bincount(idx, weights=np.asarray(q, np.float64)[keep], minlength=n_modes)[:n_modes],
        np.bincount(idx, minlength=n_modes)[:n_modes].astype(np.int64),
    )


def ema_alpha(dt: float, tau: float) -> float:
    """Weight of a new sample in an exponential moving average of time constant ``tau`` sampled every ``dt``:
    alpha = 1 - exp(-dt / tau) (1 for tau = 0: no smoothing)."""
    return 1.0 - math.exp(-dt / tau) if tau > 0.0 else 1.0


def chunk_decay(chunk_s: float, window_s: float, legacy: float = 0.9) -> float:
    """Per-chunk decay of an exponentially weighted sum whose time constant is ``window_s`` of simulated time, a
    chunk spanning ``chunk_s``: d = exp(-chunk_s / window_s); ``legacy`` (0.9 per chunk) for window_s = 0."""
    return 1.0 - ema_alpha(chunk_s, window_s) if window_s > 0.0 else legacy  # d = 1 - alpha = exp(-dt_chunk / tau)


@dataclass
class SmoothedVelocity:
    """Per env, the exponential moving average of (v_x, v_y, omega_z) in the heading frame, which the command
    curriculum's ``tracking_quality`` compares with the command: x_s <- x_s + alpha (x - x_s). A walking gait sways
    the pelvis in yaw and sideways once per stride (about +-0.5 rad/s of yaw rate at the TO's 0.8 s period), which is
    not a tracking error; averaged over a time constant of about half a stride, that sway shrinks about 4x while a
    steady error stays. An env that was reset, or whose command changed, starts again from its current velocity."""

    alpha: float
    value: np.ndarray | None = None  # [E, 3]
    command: np.ndarray | None = None  # [E, 3], the command the average belongs to

    def update(self, v_xy: np.ndarray, yaw_rate: np.ndarray, command: np.ndarray, restart: np.ndarray) -> np.ndarray:
        """Fold one control step in; ``restart`` [E] bool marks envs whose history ends (a reset before this step).
        Returns the averages [E, 3] (v_x, v_y, omega_z)."""
        x = np.concatenate([np.asarray(v_xy, np.float64), np.asarray(yaw_rate, np.float64)[:, None]], axis=1)
        cmd = np.asarray(command, np.float64)
        if self.value is None or self.command is None or self.value.shape != x.shape:
            self.value, self.command = x.copy(), cmd.copy()
            return self.value.copy()
        fresh = np.asarray(restart, bool) | np.any(cmd != self.command, axis=1) | ~np.all(np.isfinite(self.value), 1)
        self.value += self.alpha * (x - self.value)  # x_s <- x_s + alpha (x - x_s)
        self.value[fresh] = x[fresh]
        self.command = cmd.copy()
        return self.value.copy()


@dataclass
class CommandCurriculum(_Stateful):
    """How many command modes are sampled: the first ``active`` of an unlock order (e.g. stand, walk first; run
    last). One more mode joins each time the exponentially weighted mean tracking quality of the commanded
    motions (``tracking_quality`` over moving envs and steps, decay per chunk) reaches ``up``, at least ``hold``
    chunks after the last change; the average restarts after each change, so the new mode is measured too.
    Modes never leave: a policy that tracks worse on a harder mode keeps training on it. ``start`` modes are
    sampled at least, also after ``load`` (a run resumed with a larger ``env.command_modes_start`` takes the
    new modes at once; its average then restarts as when a mode joins)."""

    PREFIX: ClassVar[str] = "command"
    STATE: ClassVar[tuple[str, ...]] = ("active", "q_sum", "q_count", "since")

    n_modes: int
    active: int
    up: float
    hold: int
    start: int = 0
    decay: float = 0.9
    q_sum: float = 0.0
    q_count: float = 0.0
    since: int = 0

    def observe(self, q_sum: float, q_count: int) -> int:
        """Fold one chunk's summed quality and its count of moving env steps in; returns the active mode count."""
        self.q_sum = self.decay * self.q_sum + float(q_sum)
        self.q_count = self.decay * self.q_count + float(q_count)
        self.since += 1
        if self.active < self.n_modes and self.since >= self.hold and self.quality >= self.up:
            self.active += 1
            self.q_sum = self.q_count = 0.0
            self.since = 0
        return self.active

    def load(self, state: Mapping[str, float]) -> bool:
        """As ``_Stateful.load``; at most this run's ``n_modes`` modes (the dataset may have fewer now), at least
        ``start``."""
        had = super().load(state)
        floor = min(self.start, self.n_modes)
        if self.active < floor:
            self.active, self.q_sum, self.q_count, self.since = floor, 0.0, 0.0, 0
        self.active = min(self.active, self.n_modes)
        return had

    @property
    def quality(self) -> float:
        """The weighted mean quality (0 before any moving step)."""
        return self.q_sum / self.q_count if self.q_count > 0.0 else 0.0
