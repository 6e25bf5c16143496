"""Evaluation orchestration: run the plan for each checkpoint on the worker pool, reduce, write JSON/Markdown/PNG.

``adp eval push`` and ``adp eval sensitivity`` (cli/eval_cmd.py) are thin wrappers around ``evaluate_push`` and
``evaluate_sensitivity``; both are callable in-process (``workers=0``) for tests.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config, config_to_dict
from common.eval import plots as eval_plots
from common.eval import protocol as proto
from common.store.atomic import atomic_write_text
from services.eval import pool
from services.eval.rollout import run_chunk

Progress = Callable[[int], None]


def label_of(spec: str) -> str:
    """A short row name: 'PD stand' for scripted:stand, else '<run dir>/<file stem>'."""
    if spec == "scripted:stand":
        return "PD stand"
    p = Path(spec)
    return f"{p.parent.name}/{p.stem}" if p.parent.name else p.stem


def robot_mass(cfg: Config) -> float:
    """eval.mass if set, else the total mass of the configured robot model (J = m Δv)."""
    if cfg.eval.mass > 0.0:
        return float(cfg.eval.mass)
    from common.robot.model import load_model, total_mass

    return total_mass(load_model(cfg.robot))


def atomic_write(path: Path, text: str) -> None:
    """Outputs are written atomically: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def jsonable(x: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays converted, NaN and inf as null (JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, float | np.floating):
        return float(x) if np.isfinite(x) else None  # JSON has no NaN
    if isinstance(x, np.integer):
        return int(x)
    return x


def plan_size(chunks: Sequence[dict[str, Any]], timing: proto.Timing) -> int:
    """Env control steps of a plan (the progress bar's total)."""
    return sum(len(c["dv"]) for c in chunks) * timing.total_steps


def run_plan(
    cfg: Config,
    spec: str,
    chunks: Sequence[dict[str, Any]],
    timing: proto.Timing,
    *,
    workers: int,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Every chunk of the plan for one controller, merged over trials (``eval_protocol.merge_chunks``)."""
    jobs = [
        {"cfg": config_to_dict(cfg), "controller": spec, "chunk": c, "timing": dataclasses.asdict(timing)}
        for c in chunks
    ]
    results = pool.run_jobs(jobs, workers=workers, on_progress=progress, in_process=run_chunk)
    return proto.merge_chunks(chunks, results)


def protocol_json(cfg: Config, timing: proto.Timing, mass: float) -> dict[str, Any]:
    ec = cfg.eval
    return {
        "trials_per_cell": ec.trials,
        "seed": ec.seed,
        "directions": list(ec.directions),
        "dv_sweep_mps": list(ec.dv_sweep),
        "dv_unified_mps": ec.dv_unified,
        "command": list(ec.command),
        "push_time_s": ec.push_time_s,
        "push_time_spread_s": ec.push_time_spread_s,
        "post_window_s": ec.post_window_s,
        "control_dt_s": timing.dt,
        "vel_threshold_mps": ec.vel_threshold_mps,
        "att_threshold_deg": ec.att_threshold_deg,
        "smooth_s": ec.smooth_s,
        "penalty_recovery_s": ec.penalty_recovery_s,
        "penalty_vel_mps": ec.penalty_vel_mps,
        "mass_kg": mass,
        "impulse_unified_ns": mass * ec.dv_unified,
        "randomise": ec.randomise,
    }


def evaluate_push(
    cfg: Config,
    specs: Sequence[str],
    out_dir: Path,
    *,
    workers: int,
    labels: Sequence[str] | None = None,
    progress_factory: Callable[[str, int], Progress] | None = None,
    figure: bool = True,
) -> dict[str, Any]:
    """Table I for each controller: writes push.json, push.md and (``figure``) fig4_push_recovery.png under
    ``out_dir``."""
    timing = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunks = proto.plan_chunks(cfg.eval, envs_per_chunk=cfg.eval.envs_per_worker)
    mass = robot_mass(cfg)
    names = list(labels) if labels else [label_of(s) for s in specs]
    reports, series = {}, {}
    for name, spec in zip(names, specs, strict=True):
        prog = progress_factory(name, plan_size(chunks, timing)) if progress_factory else None
        run = run_plan(cfg, spec, chunks, timing, workers=workers, progress=prog)
        reports[name] = proto.push_report(run, cfg.eval, timing, mass=mass)
        reports[name]["checkpoint"] = spec
        series[name] = proto.timeseries(run, cfg.eval, timing, cfg.eval.sens_direction)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"protocol": protocol_json(cfg, timing, mass), "checkpoints": reports}
    atomic_write(out_dir / "push.json", json.dumps(jsonable(doc), indent=2))
    md = [
        "# Push recovery (Table I)\n",
        f"Unified push Δv = {cfg.eval.dv_unified} m/s (J = {mass * cfg.eval.dv_unified:.1f} N·s), "
        f"{cfg.eval.trials} trials per cell, directions {', '.join(cfg.eval.directions)}; recovery thresholds "
        f"{cfg.eval.vel_threshold_mps} m/s and {cfg.eval.att_threshold_deg}°; fallen trials "
        f"{cfg.eval.penalty_recovery_s} s / {cfg.eval.penalty_vel_mps} m/s.\n",
        eval_plots.table1_markdown(reports),
        "\n## Per direction at the unified Δv\n",
        eval_plots.directions_markdown({n: r["unified"] for n, r in reports.items()}),
        "\n## J80 sweep: direction-averaged success rate (%)\n",
        eval_plots.sweep_markdown(cfg.eval.dv_sweep, {n: r["sweep"]["success_rate"] for n, r in reports.items()}),
    ]
    atomic_write(out_dir / "push.md", "\n".join(md))
    if not figure:
        return doc
    t = next(iter(series.values()))["t"]
    eval_plots.plot_recovery_timeseries(
        out_dir / "fig4_push_recovery.png",
        t,
        series,
        title=f"{cfg.eval.sens_direction} push, Δv = {cfg.eval.dv_unified} m/s (mean, IQR band)",
        vel_threshold=cfg.eval.vel_threshold_mps,
        att_threshold_deg=cfg.eval.att_threshold_deg,
    )
    return doc


def dyn_reference_for(
    cfg: Config, dataset_dir: str, command: Sequence[float] | np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """z_t reference stats from the dataset's windows at the command nearest ``command``; None without a dataset."""
    if not dataset_dir:
        return None
    from common.prior.features import XI_DIM
    from common.reference.dataset import ReferenceDataset

    ds = ReferenceDataset(dataset_dir)
    return proto.dyn_reference(
        ds.windows,
        ds.commands,
        command,
        K=ds.K,
        xi_dim=XI_DIM,
        std_floor=float(ds.manifest.get("stats_std_floor", 1e-2)),
    )


def evaluate_sensitivity(
    cfg: Config,
    specs: Sequence[str],
    out_dir: Path,
    *,
    workers: int,
    dataset_dir: str = "",
    labels: Sequence[str] | None = None,
    progress_factory: Callable[[str, int], Progress] | None = None,
) -> dict[str, Any]:
    """Table II and Fig. 5: the chunks of the push plan that hold the lateral unified cell, with features."""
    timing = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunks = [
        c
        for c in proto.plan_chunks(cfg.eval, envs_per_chunk=cfg.eval.envs_per_worker, sensitivity=True)
        if c["features"]
    ]
    names = list(labels) if labels else [label_of(s) for s in specs]
    runs, refs, ref_kind = {}, {}, "dataset"
    for name, spec in zip(names, specs, strict=True):
        prog = progress_factory(name, plan_size(chunks, timing)) if progress_factory else None
        runs[name] = run_plan(cfg, spec, chunks, timing, workers=workers, progress=prog)
        command = np.zeros(3) if spec.startswith("scripted:") else np.asarray(cfg.eval.command)
        ref = dyn_reference_for(cfg, dataset_dir, command)
        if ref is None:  # no dataset: the pre-push samples of this run's own episodes, like d_kin
            ref_kind = "prepush"
            z = np.asarray(runs[name]["z"], np.float64)[
                :, timing.push_step - int(round(cfg.eval.sens_pre_s / timing.dt)) : timing.push_step
            ]
            flat = z.reshape(-1, z.shape[-1])
            flat = flat[np.isfinite(flat).all(1)]  # a trial that fell before its window has no samples here
            ref = (flat.mean(0), np.maximum(flat.std(0), 1e-2))
        refs[name] = ref
    curves = proto.sensitivity_curves(runs, refs, cfg.eval, timing)
    table = proto.sensitivity_table(curves, cfg.eval, timing)
    doc = {
        "protocol": {
            **protocol_json(cfg, timing, robot_mass(cfg)),
            "sens_direction": cfg.eval.sens_direction,
            "sens_pre_s": cfg.eval.sens_pre_s,
            "sens_post_s": cfg.eval.sens_post_s,
            "dyn_reference": ref_kind,
            "kin_reference": "prepush",
            "checkpoints": dict(zip(names, specs, strict=True)),
        },
        "table": table,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "sensitivity.json", json.dumps(jsonable(doc), indent=2))
    n = int(table["Dynamics"]["episodes"])
    md = [
        "# Representation sensitivity (Table II)\n",
        f"{cfg.eval.sens_direction} push, Δv = {cfg.eval.dv_unified} m/s, {n} pooled non-fallen episodes of "
        f"{', '.join(names)}; d_dyn reference: {ref_kind}, d_kin reference: pre-push walking.\n",
        eval_plots.table2_markdown(table),
    ]
    atomic_write(out_dir / "sensitivity.md", "\n".join(md))
    p, post = timing.push_step, int(round(cfg.eval.plot_post_s / timing.dt))
    lo = max(0, p - int(round(cfg.eval.plot_pre_s / timing.dt)))
    sl = slice(lo, p + post)
    eval_plots.plot_sensitivity(
        out_dir / "fig5_sensitivity.png",
        curves["t"][sl],
        {k: curves[k][:, sl] for k in ("Dynamics", "Kinematic")},
        title=f"{cfg.eval.sens_direction} push, Δv = {cfg.eval.dv_unified} m/s",
    )
    return doc
