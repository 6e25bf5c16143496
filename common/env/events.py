"""Event terms of the actor environments: domain randomisation, reset noise and pushes as named, switchable terms.

An event term is a function ``fn(env, env_ids)`` that edits the envs' state, their randomised parameters or their
models, with a mode saying when it runs:

- ``startup``: once, for all envs, when the env is built (before its first reset);
- ``reset``: for the envs being reset, after their state is set to the settled standing pose and before the
  randomised parameters are written into their models (``G1Env.reset_envs``);
- ``interval``: per env on its own clock, redrawn from U(lo, hi) seconds (the term's ``interval_key`` of
  ``cfg.env``) at every reset and after every firing (``G1Env.step``, after the step's physics, rewards and
  terminations and before its observation, so the critic sees a push at once).

``EVENTS`` lists the terms in the order they run; within a mode that order is also the order of their random
draws, so it is kept as the env drew them before the terms existed (and a recorded rollout, tests/data, checks it).
``cfg.env.events_off`` switches terms off by name; ``G1Env(randomise=False)`` (evaluation) switches off every
domain-randomisation term. A term switched off does nothing and draws nothing: its parameter stays nominal. A zero
range (``dr_* = 0``, ``reset_joint_noise = 0``, ``reset_yaw = false``, ``push_dv_start = push_dv_end = 0``) keeps
a term's effect nominal as before -- with the draws it always made (a push term with dv = 0 still runs its clock).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from common.config import Config, EnvConfig, pushes_off
from common.env import frames, perturbations, randomisation

MODES = ("startup", "reset", "interval")


class EventTarget(Protocol):
    """What an event term may read and change of the env (``G1Env`` is one): the batched state array and its
    column slices, the randomisation parameters, the random stream, the curriculum level and the push entry point.
    A protocol rather than the class, so that this module does not import the env that imports it."""

    E: int
    cfg: Config
    state: np.ndarray  # [E, nstate]
    base_pos: slice
    base_quat: slice
    joint_qpos: np.ndarray  # [29] state columns
    dr: randomisation.DRParams
    model0: mujoco.MjModel
    rng: np.random.Generator
    level: float
    push_level: float | None  # the push curriculum's own level (None: pushes follow ``level``)

    def push(self, env_ids: np.ndarray, dv: np.ndarray) -> None: ...


EventFn = Callable[[EventTarget, np.ndarray], None]


@dataclass(frozen=True)
class EventTerm:
    """One named event: ``fn(env, env_ids)`` run in ``mode``."""

    name: str
    mode: str
    fn: EventFn
    doc: str
    randomisation: bool = False  # domain randomisation: off under G1Env(randomise=False)
    model: bool = False  # writes a parameter of the env's MjModel (the models are rewritten after reset terms)
    interval_key: str = ""  # interval mode: the cfg.env field of its (lo, hi) interval in seconds


class IntervalClock:
    """Per-env countdown (control steps) to an interval term's next firing."""

    def __init__(self, num_envs: int, interval_s: tuple[float, float], dt: float, key: str) -> None:
        lo, hi = interval_s
        if not 0.0 < lo <= hi:
            raise ValueError(f"env.{key}: need 0 < lo <= hi, got {interval_s}")
        self.interval_s, self.dt = interval_s, dt
        self.countdown = np.zeros(num_envs, dtype=np.int64)  # [E]

    def rearm(self, rng: np.random.Generator, env_ids: np.ndarray) -> None:
        """New countdowns for ``env_ids``: round(U(lo, hi) / dt) steps, at least 1."""
        ids = np.asarray(env_ids, dtype=np.int64)
        lo, hi = self.interval_s
        self.countdown[ids] = np.maximum(1, np.round(rng.uniform(lo, hi, ids.size) / self.dt)).astype(np.int64)

    def tick(self) -> np.ndarray:
        """Advance one step; the ids whose term is due now."""
        self.countdown -= 1
        return np.flatnonzero(self.countdown <= 0)


# ---------------------------------------------------------------------------------------------------------------
# The terms


def _randomise(field: str) -> EventFn:
    """Redraw one ``DRParams`` field of ``env_ids`` (range times the curriculum level, randomisation.py)."""

    def fn(env: EventTarget, ids: np.ndarray) -> None:
        getattr(env.dr, field)[ids] = randomisation.sample_field(
            env.rng, field, ids.size, env.model0.nbody, env.cfg.env, env.level
        )

    return fn


def reset_joint_noise(env: EventTarget, ids: np.ndarray) -> None:
    """Joint angles += U(-x, x) rad, x = ``env.reset_joint_noise`` (0: exact pose, no draws)."""
    x = env.cfg.env.reset_joint_noise
    if x > 0.0:
        env.state[ids[:, None], env.joint_qpos] += env.rng.uniform(-x, x, (ids.size, env.joint_qpos.size))


def reset_yaw(env: EventTarget, ids: np.ndarray) -> None:
    """Base yaw ~ U(-pi, pi) about world z, the base position rotated with it so the feet stay where they stood
    (``env.reset_yaw`` false: no rotation, no draws)."""
    if not env.cfg.env.reset_yaw:
        return
    yaw = env.rng.uniform(-np.pi, np.pi, ids.size)
    env.state[ids, env.base_quat] = frames.quat_mul(frames.yaw_quat(yaw), env.state[ids, env.base_quat])
    xy = env.state[ids, env.base_pos][:, :2]  # a copy (fancy indexing)
    c, sn = np.cos(yaw), np.sin(yaw)
    x0 = env.base_pos.start
    env.state[ids, x0], env.state[ids, x0 + 1] = c * xy[:, 0] - sn * xy[:, 1], sn * xy[:, 0] + c * xy[:, 1]


def push(env: EventTarget, ids: np.ndarray) -> None:
    """Base velocity impulse, uniform planar direction, |dv_xy| ~ U(0, max) with max following the curriculum level
    (or the push curriculum's own, ``env.push_level``, when it is set) from ``push_dv_start`` to ``push_dv_end``,
    dv_z ~ U(-push_dv_z, push_dv_z) (both maxima 0: no push, no draws)."""
    ec = env.cfg.env
    if pushes_off(ec):
        return
    level = env.level if env.push_level is None else env.push_level
    max_dv = perturbations.curriculum_max_dv(level, dv_start=ec.push_dv_start, dv_end=ec.push_dv_end)
    env.push(ids, perturbations.sample_push(env.rng, ids.size, max_dv, ec.push_dv_z))


_DR_DOCS = {
    "delay": "action delay ~ U{0..level * action_delay_steps} control steps",
    "friction": "friction scale of every geom ~ U(1 -+ level * dr_friction)",
    "link_mass": "every link's mass and inertia scale ~ U(1 -+ level * dr_link_mass)",
    "payload": "torso payload ~ U(-+ level * dr_payload) kg",
    "com_offset": "torso CoM offset ~ U(-+ level * dr_com_offset) m per axis",
    "kp": "servo stiffness scale ~ U(1 -+ level * dr_kp)",
    "kd": "servo damping scale ~ U(1 -+ level * dr_kd)",
    "strength": "motor strength (torque and its limit) scale ~ U(1 -+ level * dr_motor_strength)",
}
# a randomisation term is named as the cfg.env key of its range ('action_delay' for action_delay_steps)
_DR_NAMES = {f: ("action_delay" if f == "delay" else k) for f, k in randomisation.FIELD_KEYS.items()}

EVENTS: dict[str, EventTerm] = {
    **{
        _DR_NAMES[f]: EventTerm(
            _DR_NAMES[f], "reset", _randomise(f), _DR_DOCS[f], randomisation=True, model=f != "delay"
        )
        for f in randomisation.FIELD_KEYS
    },
    "reset_joint_noise": EventTerm("reset_joint_noise", "reset", reset_joint_noise, "joint angle noise at reset"),
    "reset_yaw": EventTerm("reset_yaw", "reset", reset_yaw, "random heading at reset"),
    "push": EventTerm("push", "interval", push, "training pushes", interval_key="push_interval_s"),
}


class EventManager:
    """The enabled terms of one env, by mode, and the clocks of its interval terms."""

    def __init__(
        self,
        cfg: EnvConfig,
        num_envs: int,
        dt: float,
        *,
        randomise: bool = True,
        registry: dict[str, EventTerm] | None = None,
    ) -> None:
        table = EVENTS if registry is None else registry
        off = set(cfg.events_off)
        unknown = sorted(off - set(table))
        if unknown:
            raise ValueError(f"env.events_off: unknown event(s) {unknown} (known: {list(table)})")
        for t in table.values():
            if t.mode not in MODES:
                raise ValueError(f"event '{t.name}': mode '{t.mode}' is not one of {MODES}")
        self.terms = [t for t in table.values() if t.name not in off and (randomise or not t.randomisation)]
        self._by_mode = {m: [t for t in self.terms if t.mode == m] for m in MODES}
        self.clocks = {
            t.name: IntervalClock(num_envs, getattr(cfg, t.interval_key), dt, t.interval_key)
            for t in self._by_mode["interval"]
        }
        self.writes_models = any(t.model for t in self.terms)  # the models need rewriting after a reset

    @property
    def names(self) -> list[str]:
        """The enabled terms, in the order they run."""
        return [t.name for t in self.terms]

    def enabled(self, name: str) -> bool:
        return name in self.names

    def startup(self, env: EventTarget) -> None:
        ids = np.arange(env.E)
        for t in self._by_mode["startup"]:
            t.fn(env, ids)

    def reset(self, env: EventTarget, env_ids: np.ndarray) -> None:
        """The reset terms on ``env_ids`` (registry order)."""
        for t in self._by_mode["reset"]:
            t.fn(env, env_ids)

    def rearm(self, rng: np.random.Generator, env_ids: np.ndarray) -> None:
        """New interval clocks for ``env_ids`` (at their reset)."""
        ids = np.asarray(env_ids, dtype=np.int64)
        for clock in self.clocks.values():
            clock.rearm(rng, ids)

    def interval(self, env: EventTarget) -> None:
        """One control step of every interval clock: the due envs get the term, then a new interval."""
        for t in self._by_mode["interval"]:
            clock = self.clocks[t.name]
            due = clock.tick()
            if due.size:
                t.fn(env, due)
                clock.rearm(env.rng, due)
