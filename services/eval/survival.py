"""Survival in training conditions (``adp eval survival``): how long a checkpoint stays up under the training
distribution at a fixed curriculum level, with the training pushes and without them, and what fells it.

For each condition, E envs run the deterministic policy mu(o) for ``seconds``: domain randomisation, observation
noise and action delay at ``level`` (1: their full training range), commands resampled as in training from the
first ``modes`` command modes (default: as many as the checkpoint's run had reached, ``trained_modes``),
training pushes on their interval clock up to the level's size (or none), and
episodes of ``env.episode_length_s`` that reset on a fall or a time-out. The figures:

- **episode length** of the episodes that started at least one episode length before the end: each of them has
  ended inside the run, so short episodes are not over-counted (``uncensored_lengths``). Median, mean and the
  fraction that timed out. This is the issue's episode-length target measured at a fixed difficulty, where the
  training figure follows the run's curriculum;
- **falls**: per minute of env time, by cause (torso contact, base low, tilt), under a moving or a zero command,
  within ``push_window_s`` of a push, within 1 s of a command change;
- **push trials**, as the push curriculum counts them (``push_outcome_masks``: a push of at least
  ``env.push_success_min_dv`` survived for ``env.push_success_window_s``), binned by |dv|: the training-time
  counterpart of ``adp eval push``'s success rate (``survival.png``, right).
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config
from common.env import perturbations
from common.env.curriculum import push_outcome_masks
from common.env.env import G1Env
from common.eval.metrics import binned_success, uncensored_lengths
from common.eval.plots import plot_survival
from common.store.atomic import atomic_write_text
from services.eval.core import jsonable
from services.eval.rollout import make_controller

CONDITIONS = ("pushes", "no pushes")
DV_EDGES = (0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # m/s: the push-trial bins (the last one open above)


def trained_modes(cfg: Config, spec: str) -> int:
    """How many command modes the checkpoint's run had reached: its checkpointed curriculum state's
    ``command/active``; for a checkpoint without one, ``env.command_modes_start`` under the command curriculum
    (the least it trained on), else 0 (all modes)."""
    if not spec.startswith("scripted:"):
        from common.store.checkpoint import load_checkpoint

        payload = load_checkpoint(spec)
        state = (payload.get("learner") or {}).get("curriculum") or {}
        if "command/active" in state:
            return int(state["command/active"])
        env = (payload.get("config") or {}).get("env") or {}  # the run's own settings, not the eval's config
        if env.get("command_curriculum", cfg.env.command_curriculum) != "tracking":
            return 0
        return int(env.get("command_modes_start", cfg.env.command_modes_start))
    return cfg.env.command_modes_start if cfg.env.command_curriculum == "tracking" else 0


def survival_one(
    cfg: Config,
    spec: str,
    *,
    pushes: bool,
    level: float,
    push_level: float | None,
    modes: int,
    envs: int,
    seconds: float,
    push_window_s: float,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """One condition: the figures of the module docstring."""
    ec = cfg.env if pushes else dataclasses.replace(cfg.env, push_dv_start=0.0, push_dv_end=0.0)
    env = G1Env(dataclasses.replace(cfg, env=ec), num_envs=envs, seed=seed, randomise=True)
    try:
        order = [m for m in ec.command_mode_order if m in env.command_modes]
        used = order[:modes] if modes > 0 else order
        env.commands.active = np.array([m in set(used) for m in env.command_modes])
        env.level = level
        env.push_level = push_level  # None: the pushes follow the level (as in 'level' mode)
        act, _ = make_controller(spec, cfg, env.obs_dim, env.A)
        obs, _ = env.reset()
        dt, steps, max_steps = env.dt, int(round(seconds / env.dt)), env.max_steps
        window = max(1, int(round(ec.push_success_window_s / dt)))
        start = np.zeros(envs, np.int64)  # step at which each env's current episode began
        never = np.iinfo(np.int64).max // 2  # "no command change yet in this episode"
        last_cmd, since_cmd = env.commands.command.copy(), np.full(envs, never, np.int64)
        ep_starts: list[int] = []
        ep_lengths: list[int] = []
        ep_timeout: list[bool] = []
        falls: list[dict[str, Any]] = []
        trial_dv: list[float] = []
        trial_ok: list[bool] = []
        for k in range(steps):
            age = env.pushes.steps_since + 1  # before a fall's reset forgets the push
            dv = np.linalg.norm(env.pushes.last_dv[:, :2], axis=1)
            r = env.step(act(obs))
            obs = r.obs
            d = env.diagnostics()
            won, lost = push_outcome_masks(
                age, r.fell, dv, window_steps=window, min_dv=ec.push_success_min_dv, timeout=r.timeout
            )
            for e in np.flatnonzero(won | lost):
                if k + 1 - int(age[e]) <= steps - window:  # only pushes whose window fits the run: near the
                    trial_dv.append(float(dv[e]))  # end only failures could be decided
                    trial_ok.append(bool(won[e]))
            cmd = d["command"]
            since_cmd = np.where(np.any(cmd != last_cmd, axis=1), 0, np.minimum(since_cmd + 1, never))
            last_cmd = cmd.copy()
            for e in np.flatnonzero(r.fell):
                cause = "torso contact" if d["torso_contact"][e] else ("base low" if d["base_low"][e] else "tilt")
                falls.append(
                    {
                        "cause": cause,
                        "moving": bool(np.any(cmd[e] != 0.0)),  # as the curricula tell it
                        "push_age_s": float(age[e] * dt),
                        "push_dv": float(dv[e]),
                        "since_command_s": float(since_cmd[e] * dt),
                    }
                )
            for e in np.flatnonzero(r.done):
                ep_starts.append(int(start[e]))
                ep_lengths.append(k + 1 - int(start[e]))
                ep_timeout.append(bool(r.timeout[e]))
            start[r.done] = k + 1
            since_cmd[r.done] = never  # a new episode: its first command is not a change
            if progress is not None:
                progress(envs)
    finally:
        env.close()
    starts_a, lengths_a, timeout_a = np.array(ep_starts), np.array(ep_lengths), np.array(ep_timeout, bool)
    lengths_s = uncensored_lengths(starts_a, lengths_a, max_steps=max_steps, run_steps=steps) * dt
    timed_out = uncensored_lengths(starts_a, timeout_a, max_steps=max_steps, run_steps=steps)  # the same episodes
    env_s = steps * envs * dt
    near = [f for f in falls if f["push_age_s"] < push_window_s and f["push_dv"] >= ec.push_success_min_dv]
    return {
        "condition": "pushes" if pushes else "no pushes",
        "level": level,
        "push_level": push_level,
        "largest_push": perturbations.curriculum_max_dv(
            level if push_level is None else push_level, dv_start=ec.push_dv_start, dv_end=ec.push_dv_end
        ),
        "modes": used,
        "envs": envs,
        "seconds": steps * dt,
        "env_seconds": env_s,
        "episode_length_s": ec.episode_length_s,
        "episodes": int(lengths_s.size),
        "median_episode_s": float(np.median(lengths_s)) if lengths_s.size else float("nan"),
        "mean_episode_s": float(np.mean(lengths_s)) if lengths_s.size else float("nan"),
        "timed_out": float(timed_out.mean()) if timed_out.size else float("nan"),
        "lengths_s": lengths_s.tolist(),
        "falls": len(falls),
        "falls_per_min": 60.0 * len(falls) / env_s,
        "causes": dict(Counter(f["cause"] for f in falls)),
        "falls_moving": sum(f["moving"] for f in falls),
        "falls_near_push": len(near),
        "near_push_dv": [f["push_dv"] for f in near],
        "falls_near_command_change": sum(f["since_command_s"] < 1.0 for f in falls),
        "push_window_s": push_window_s,
        "trials": len(trial_ok),
        "trials_survived": float(np.mean(trial_ok)) if trial_ok else float("nan"),
        "trials_by_dv": binned_success(np.array(trial_dv), np.array(trial_ok, bool), DV_EDGES),
    }


def evaluate_survival(
    cfg: Config,
    spec: str,
    out_dir: Path,
    *,
    level: float = 1.0,
    push_level: float | None = None,
    modes: int = 0,
    envs: int = 32,
    seconds: float = 60.0,
    push_window_s: float = 1.5,
    label: str | None = None,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> dict[str, Any]:
    """Both conditions; writes ``survival.json``, ``survival.md`` and ``survival.png`` into ``out_dir``.
    ``progress(description, total env steps)`` returns a per-step callback (env steps done)."""
    for name, v in (("level", level), ("push level", push_level)):
        if v is not None and not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} {v}: a curriculum level is in [0, 1]")
    if seconds < cfg.env.episode_length_s:
        raise ValueError(
            f"{seconds:g} s is shorter than one episode ({cfg.env.episode_length_s:g} s): no episode would be "
            "counted (only those that started one episode length before the end are)"
        )
    cells = []
    for name in CONDITIONS:
        tick = progress(name, int(round(seconds / cfg.robot.control_dt)) * envs) if progress is not None else None
        cells.append(
            survival_one(
                cfg,
                spec,
                pushes=name == "pushes",
                level=level,
                push_level=push_level,
                modes=modes,
                envs=envs,
                seconds=seconds,
                push_window_s=push_window_s,
                seed=cfg.eval.seed,
                progress=tick,
            )
        )
    doc = {"checkpoint": spec, "label": label or Path(spec).stem, "cells": cells}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "survival.json", json.dumps(jsonable(doc), indent=1) + "\n")
    atomic_write_text(out_dir / "survival.md", survival_markdown(doc))
    plot_survival(out_dir / "survival.png", doc)
    return doc


def _f(x: float, digits: int = 1) -> str:
    return "—" if x != x else f"{x:.{digits}f}"


def survival_markdown(doc: dict[str, Any]) -> str:
    c0 = doc["cells"][0]
    pushes = f"pushes up to {c0['largest_push']:g} m/s" + (
        f" (push level {c0['push_level']:g})" if c0["push_level"] is not None else " (from the level)"
    )
    lines = [
        f"# Survival in training conditions: {doc['label']}",
        "",
        f"`{doc['checkpoint']}`, deterministic policy. DR, observation noise and delay at curriculum level "
        f"{c0['level']:g} (1: their full training range), {pushes} on the training interval clock, command modes "
        f"{', '.join(c0['modes'])}, {c0['envs']} envs x {c0['seconds']:g} s per condition. Episodes: those that "
        f"started at least {c0['episode_length_s']:g} s (one time-out) before the end, all of which ended.",
        "",
        "| condition | episodes | median episode (s) | mean (s) | timed out | falls / min | falls near a push "
        "| push trials survived |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in doc["cells"]:
        near = f"{c['falls_near_push']} of {c['falls']}" if c["falls"] else "0"
        trials = f"{_f(100 * c['trials_survived'], 0)} % of {c['trials']}" if c["trials"] else "—"
        timed_out = "—" if c["timed_out"] != c["timed_out"] else f"{100 * c['timed_out']:.0f} %"
        lines.append(
            f"| {c['condition']} | {c['episodes']} | {_f(c['median_episode_s'])} | {_f(c['mean_episode_s'])} "
            f"| {timed_out} | {c['falls_per_min']:.2f} | {near} | {trials} |"
        )
    lines += ["", f"A fall within {c0['push_window_s']:g} s of a push of trial size is near it. Causes:", ""]
    for c in doc["cells"]:
        causes = ", ".join(f"{k} {v}" for k, v in sorted(c["causes"].items())) or "no falls"
        lines.append(
            f"- {c['condition']}: {causes}; {c['falls_moving']} under a moving command, "
            f"{c['falls'] - c['falls_moving']} standing; {c['falls_near_command_change']} within 1 s of a command "
            "change"
        )
    by_dv = [b for b in doc["cells"][0]["trials_by_dv"] if b["trials"]]
    if by_dv:
        lines += [
            "",
            "Push trials by \\|dv\\| (survived: no fall within the push curriculum's window; pushes whose window "
            "ends after the run are left out):",
            "",
            "| \\|dv\\| (m/s) | trials | survived |",
            "|---|---:|---:|",
        ]
        for b in by_dv:
            hi = "" if b["hi"] == float("inf") else f"{b['hi']:g}"
            lines.append(f"| {b['lo']:g}–{hi} | {b['trials']} | {_f(100 * b['rate'], 0)} % |")
    return "\n".join(lines) + "\n"
