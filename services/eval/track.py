"""Velocity tracking without pushes (``adp eval track``): how well a checkpoint goes where it is told.

For each command, E envs hold it fixed for ``duration_s`` under the deterministic policy mu(o), once with the
nominal robot (no randomisation, no observation noise) and once under the training randomisation at its full
range (curriculum level 1: DR, observation noise, action delay; no pushes). After ``settle_s`` every control step
of every env that has not fallen counts: the RMS planar velocity error in the heading frame (the issue's target
figure at the evaluation command (0.5, 0, 0)), the RMS yaw-rate error, the mean velocity reached, the falls,
and the gait: the fraction of steps on one foot and, with a gait clock, how often the contacts agree with it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config
from common.env.env import G1Env
from common.eval.metrics import pooled_rms
from common.eval.plots import plot_tracking
from common.store.atomic import atomic_write_text
from services.eval.core import jsonable
from services.eval.rollout import make_controller

CONDITIONS = (("nominal", False), ("randomised", True))


def track_steps(duration_s: float, settle_s: float, dt: float) -> tuple[int, int]:
    """(control steps run, steps left out) of ``duration_s`` and ``settle_s`` at period ``dt``, rounded; raises
    ValueError unless at least one step counts."""
    steps, settle = int(round(duration_s / dt)), int(round(settle_s / dt))
    if not 0 <= settle < steps:
        raise ValueError(
            f"eval track: the settle time ({settle_s} s = {settle} steps) must be shorter than the duration "
            f"({duration_s} s = {steps} steps of {dt} s)"
        )
    return steps, settle


def track_one(
    cfg: Config,
    spec: str,
    command: Sequence[float],
    *,
    randomise: bool,
    envs: int,
    duration_s: float,
    settle_s: float,
    seed: int,
) -> dict[str, Any]:
    """One (command, condition) cell: the metrics of the module docstring over ``envs`` envs."""
    steps, settle = track_steps(duration_s, settle_s, cfg.robot.control_dt)
    env_cfg = dataclasses.replace(
        cfg.env, push_dv_start=0.0, push_dv_end=0.0, episode_length_s=(steps + 10) * cfg.robot.control_dt
    )
    env = G1Env(dataclasses.replace(cfg, env=env_cfg), num_envs=envs, seed=seed, randomise=randomise)
    try:
        env.level = 1.0 if randomise else 0.0  # level 0: no observation noise, no delay
        act, _ = make_controller(spec, cfg, env.obs_dim, env.A)
        cmd = np.tile(np.asarray(command, dtype=np.float64), (envs, 1))  # [E, 3]
        env.reset_envs(np.arange(envs), cmd)
        obs, _ = env.observe()
        up = np.ones(envs, dtype=bool)  # not fallen yet
        T = steps - settle
        v_err = np.zeros((T, envs, 2))
        w_err = np.zeros((T, envs, 1))
        vel = np.zeros((T, envs, 3))
        single = np.zeros((T, envs))
        agree = np.zeros((T, envs))
        valid = np.zeros((T, envs), dtype=bool)
        for k in range(steps):
            r = env.step(act(obs))
            obs = r.obs
            d = env.diagnostics()
            up &= ~r.fell
            if k < settle:
                continue
            t = k - settle
            valid[t] = up
            v_err[t] = d["base_linvel_h"][:, :2] - cmd[:, :2]
            w_err[t, :, 0] = d["yaw_rate"] - cmd[:, 2]
            vel[t] = np.c_[d["base_linvel_h"][:, :2], d["yaw_rate"]]
            contact = d["contact"] > 0.5  # [E, 2]
            single[t] = contact.sum(axis=1) == 1
            if env.gait is not None:  # the schedule gait_contact scored this step against (a fallen env was
                # reset, its clock restarted: it is masked out by ``valid``)
                agree[t] = np.mean(contact == env.clock_stance(), axis=1)
    finally:
        env.close()
    n = int(valid.sum())

    def mean(x: np.ndarray) -> float:
        return float(x[valid].mean()) if n else float("nan")

    return {
        "command": [float(c) for c in command],
        "condition": "randomised" if randomise else "nominal",
        "envs": envs,
        "fell": int((~up).sum()),
        "rms_vel_error": pooled_rms(v_err, valid),
        "rms_yaw_rate_error": pooled_rms(w_err, valid),
        "mean_velocity": [float(vel[valid][:, i].mean()) if n else float("nan") for i in range(3)],
        "single_stance": mean(single),
        "clock_agreement": mean(agree) if env.gait is not None else None,
        "samples": n,
    }


def evaluate_track(
    cfg: Config,
    spec: str,
    commands: Sequence[Sequence[float]],
    out_dir: Path,
    *,
    envs: int = 16,
    duration_s: float = 10.0,
    settle_s: float = 1.0,
    label: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every command under both conditions; writes ``track.json``, ``track.md`` and ``track.png`` (commanded
    against reached velocity per command) into ``out_dir``."""
    dt = cfg.robot.control_dt
    steps, settle = track_steps(duration_s, settle_s, dt)  # refuse before any env is built
    cells = []
    for command in commands:
        for name, randomise in CONDITIONS:
            if progress is not None:
                progress(f"{name} {tuple(command)}")
            cells.append(
                track_one(
                    cfg,
                    spec,
                    command,
                    randomise=randomise,
                    envs=envs,
                    duration_s=duration_s,
                    settle_s=settle_s,
                    seed=cfg.eval.seed,
                )
            )
    doc = {
        "checkpoint": spec,
        "label": label or Path(spec).stem,
        "protocol": {  # as run: whole control steps
            "envs": envs,
            "duration_s": steps * dt,
            "settle_s": settle * dt,
            "seed": cfg.eval.seed,
        },
        "cells": cells,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "track.json", json.dumps(jsonable(doc), indent=1) + "\n")
    atomic_write_text(out_dir / "track.md", track_markdown(doc))
    plot_tracking(out_dir / "track.png", cells, title=f"velocity tracking: {doc['label']} (no pushes)")
    return doc


def track_markdown(doc: dict[str, Any]) -> str:
    p = doc["protocol"]
    lines = [
        f"# Velocity tracking: {doc['label']}",
        "",
        f"{p['envs']} envs per cell, {p['duration_s']} s per command, the first {p['settle_s']} s left out; no "
        "pushes. *nominal*: no randomisation, no observation noise; *randomised*: the training randomisation, "
        "observation noise and action delay at their full range (curriculum level 1). Errors pool every "
        "control step of every env until it falls.",
        "",
        "| command (v_x, v_y, ω_z) | condition | RMS planar vel. error (m/s) | RMS yaw-rate error (rad/s) "
        "| mean (v_x, v_y, ω_z) | fell | one foot down | clock agreement |",
        "|---|---|---:|---:|---|---:|---:|---:|",
    ]
    for c in doc["cells"]:
        v = c["mean_velocity"]
        clock = "—" if c["clock_agreement"] is None else f"{c['clock_agreement']:.2f}"
        lines.append(
            f"| ({c['command'][0]:+.2f}, {c['command'][1]:+.2f}, {c['command'][2]:+.2f}) | {c['condition']} "
            f"| {c['rms_vel_error']:.3f} | {c['rms_yaw_rate_error']:.3f} "
            f"| ({v[0]:+.2f}, {v[1]:+.2f}, {v[2]:+.2f}) | {c['fell']}/{c['envs']} "
            f"| {c['single_stance']:.2f} | {clock} |"
        )
    return "\n".join(lines) + "\n"
