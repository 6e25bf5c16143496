"""Evaluation outputs: the paper's tables as Markdown (Table I, per-direction, Table II) and figures (Fig. 4, Fig. 5,
a window-length ablation bar chart), rendered with matplotlib's Agg backend into PNG files.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.eval.metrics import median_iqr
from common.store.atomic import atomic_writer

# The paper's colours: Vanilla RL red, Dynamics Reward orange, AMP blue, ADP green; other checkpoints cycle on.
_COLORS = ("tab:green", "tab:blue", "tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray")


def _fmt(x: float, digits: int) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def table1_markdown(rows: Mapping[str, Mapping[str, float]]) -> str:
    """Table I layout: one row per checkpoint with success %, J80 N s, recovery time s, velocity error m/s."""
    lines = [
        "| Method | Success Rate (%) ↑ | J80 (N·s) ↑ | Recovery Time (s) ↓ | Vel. Error (m/s) ↓ |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {_fmt(100.0 * r['success_rate'], 1)} | {_fmt(r['j80_ns'], 1)} | "
            f"{_fmt(r['recovery_time_s'], 2)} | {_fmt(r['vel_error_mps'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def directions_markdown(per_direction: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Per-direction breakdown at the unified Δv: {checkpoint: {direction: cell metrics}}; the recovery time against
    each trial's own pre-push band (``metrics.own_band``) beside the fixed-threshold one."""
    lines = [
        "| Method | Direction | Success Rate (%) | Recovery Time (s) | Recovery, own band (s) | Vel. Error (m/s) "
        "| Fall after push (s) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, dirs in per_direction.items():
        for d, r in dirs.items():
            lines.append(
                f"| {name} | {d} | {_fmt(100.0 * r['success_rate'], 1)} | {_fmt(r['recovery_time_s'], 2)} | "
                f"{_fmt(r.get('recovery_time_own_band_s', float('nan')), 2)} | "
                f"{_fmt(r['vel_error_mps'], 2)} | {_fmt(r.get('fall_time_s', float('nan')), 2)} |"
            )
    return "\n".join(lines) + "\n"


def sweep_markdown(magnitudes: Sequence[float], sweep: Mapping[str, Sequence[float]]) -> str:
    """Direction-averaged success rate (%) per swept Δv: {checkpoint: [M]}."""
    # one decimal as in the paper's sweep, more where the magnitude has them (0.25 must not read 0.2)
    head = "| Method | " + " | ".join(f"{m:.1f} m/s" if round(m, 1) == m else f"{m:g} m/s" for m in magnitudes) + " |"
    lines = [head, "|---|" + "---:|" * len(magnitudes)]
    for name, rates in sweep.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(100.0 * r, 1) for r in rates) + " |")
    return "\n".join(lines) + "\n"


def table2_markdown(rows: Mapping[str, Mapping[str, float]]) -> str:
    """Table II layout: peak fold change, 50 %-rise time ms, post-push AUC, pre/post separability AUC."""
    lines = [
        "| Representation | Peak fold change ↑ | 50%-rise time (ms) ↓ | Post-push AUC ↑ | Pre/post sep. AUC ↑ |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {_fmt(r['peak_fold_change'], 1)}× | {_fmt(r['rise_time_50_ms'], 0)} | "
            f"{_fmt(r['post_push_auc'], 2)} | {_fmt(r['separability_auc'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")  # files only; never a display
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: str | Path, *, dpi: int) -> Path:
    """Lay out, write atomically (a reader never sees half a PNG; the format from the suffix) and close ``fig``."""
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(out) as f:
        fig.savefig(f, format=out.suffix.lstrip(".") or "png", dpi=dpi)
    plt.close(fig)
    return out


def plot_recovery_timeseries(
    path: str | Path,
    t: np.ndarray,
    series: Mapping[str, Mapping[str, np.ndarray]],
    *,
    title: str,
    vel_threshold: float | None = None,
    att_threshold_deg: float | None = None,
) -> Path:
    """Fig. 4: velocity error, attitude error, roll and pitch angular velocity; mean line + IQR band per checkpoint.

    ``t`` [T] is time relative to the push in s; ``series[name]`` holds 'vel_err' (m/s), 'att_err_deg',
    'roll_rate_dps', 'pitch_rate_dps', each [N, T] (NaN after a fall, so fallen tails drop out of the statistics).
    """
    plt = _pyplot()
    panels = (
        ("vel_err", "velocity error (m/s)", vel_threshold),
        ("att_err_deg", "attitude error (deg)", att_threshold_deg),
        ("roll_rate_dps", "roll rate (deg/s)", None),
        ("pitch_rate_dps", "pitch rate (deg/s)", None),
    )
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), sharex=True)
    for ax, (key, label, thr) in zip(axes, panels, strict=True):
        for i, (name, s) in enumerate(series.items()):
            x = np.asarray(s[key], dtype=np.float64)  # [N, T]
            c = _COLORS[i % len(_COLORS)]
            with warnings.catch_warnings():  # all-NaN columns after every trial fell
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(x, axis=0)
            _, lo, hi = median_iqr(x)
            fell = int(np.sum(np.isnan(x[:, -1]))) if x.size else 0
            ax.plot(t, mean, color=c, lw=1.6, label=f"{name} ({fell}/{x.shape[0]} fell)")
            ax.fill_between(t, lo, hi, color=c, alpha=0.25, lw=0)
        if thr is not None:
            ax.axhline(thr, color="k", ls=":", lw=1.0, label="threshold")
        ax.axvline(0.0, color="k", lw=0.8, alpha=0.5)
        ax.set_xlabel("time after push (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    return _save(plt, fig, path, dpi=120)


def plot_sensitivity(path: str | Path, t: np.ndarray, curves: Mapping[str, np.ndarray], *, title: str) -> Path:
    """Fig. 5: median and IQR of the fold-change curves d(t) / pre-push mean, one line per representation.

    ``t`` [T] in s relative to the push; ``curves[name]`` is [N, T] over pooled non-fallen episodes.
    """
    plt = _pyplot()
    colors = {"Dynamics": "tab:green", "Kinematic": "tab:blue"}
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for i, (name, x) in enumerate(curves.items()):
        med, lo, hi = median_iqr(x)
        c = colors.get(name, _COLORS[i % len(_COLORS)])
        n = np.asarray(x).shape[0]
        ax.plot(1000.0 * t, med, color=c, lw=1.8, label=f"{name} (median, n={n})")
        ax.fill_between(1000.0 * t, lo, hi, color=c, alpha=0.25, lw=0)
    ax.axvline(0.0, color="k", lw=0.8, alpha=0.5)
    ax.axhline(1.0, color="k", ls=":", lw=0.8)
    ax.set_xlabel("time after push (ms)")
    ax.set_ylabel("normalised deviation (× pre-push mean)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, path, dpi=120)


def plot_window_ablation(
    path: str | Path, results: Mapping[str, Mapping[str, float]], *, lower_is_better: Sequence[str] = ()
) -> Path:
    """Fig. 6-style grouped bars: {variant (e.g. 'K=8'): {metric: value}}, each metric scored against the best
    variant: value / max for higher-is-better, min / value for ``lower_is_better`` (inverted), so every score is
    in (0, 1] and 1 marks the best variant. Values must be positive.
    """
    plt = _pyplot()
    variants = list(results)
    metrics = list(next(iter(results.values())))
    vals = np.array([[results[v][m] for m in metrics] for v in variants], dtype=np.float64)  # [V, M]
    if np.any(vals <= 0):
        raise ValueError("plot_window_ablation needs positive metric values")
    norm = vals / vals.max(0)  # [V, M]
    for j, m in enumerate(metrics):
        if m in lower_is_better:
            norm[:, j] = vals[:, j].min() / vals[:, j]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(metrics), 3.6))
    width = 0.8 / len(variants)
    x = np.arange(len(metrics))
    for i, v in enumerate(variants):
        ax.bar(x + (i - (len(variants) - 1) / 2) * width, norm[i], width, label=v, color=_COLORS[i % len(_COLORS)])
    ax.set_xticks(x, metrics, rotation=15)
    ax.set_ylabel("normalised score (higher = better)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    return _save(plt, fig, path, dpi=120)


def _command_label(command: Sequence[float]) -> str:
    return f"({command[0]:+.1f}, {command[1]:+.1f}, {command[2]:+.1f})"


def plot_tracking(path: str | Path, cells: Sequence[Mapping[str, Any]], *, title: str) -> Path:
    """``adp eval track``'s picture: per command (x axis), commanded against reached v_x, v_y and omega_z, one
    marker per condition; cells are ``services.eval.track`` dicts (command, condition, mean_velocity)."""
    plt = _pyplot()
    labels = list(dict.fromkeys(_command_label(c["command"]) for c in cells))
    x = np.arange(len(labels))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, ("v_x (m/s)", "v_y (m/s)", "ω_z (rad/s)"), strict=True)):
        commanded = np.full(len(labels), np.nan)
        for j, cond in enumerate(("nominal", "randomised")):
            reached = np.full(len(labels), np.nan)
            for c in cells:
                if c["condition"] == cond:
                    i = labels.index(_command_label(c["command"]))
                    commanded[i] = float(c["command"][k])
                    reached[i] = float(c["mean_velocity"][k])
            ax.plot(x + (j - 0.5) * 0.15, reached, "os"[j], color=_COLORS[j], label=f"reached, {cond}")
        ax.plot(x, commanded, "_", color="k", markersize=18, mew=2, label="commanded")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.set_xticks(x, labels, rotation=30, fontsize=7)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    return _save(plt, fig, path, dpi=110)


def plot_survival(path: str | Path, doc: Mapping[str, Any]) -> Path:
    """Left: the episode lengths of both conditions (the time-out marked). Right: push trials survived by |dv|."""
    plt = _pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    T = doc["cells"][0]["episode_length_s"]
    bins = np.linspace(0.0, T, 21)
    for c, colour in zip(doc["cells"], ("tab:red", "tab:blue"), strict=False):
        if c["lengths_s"]:
            ax0.hist(
                c["lengths_s"],
                bins=bins,
                alpha=0.55,
                color=colour,
                label=f"{c['condition']}: median {c['median_episode_s']:.1f} s",
            )
    ax0.axvline(T, color="k", ls=":", lw=1)
    ax0.set_xlabel("episode length (s)")
    ax0.set_ylabel("episodes")
    ax0.legend(loc="upper left", fontsize=8)
    ax0.set_title("episodes at a fixed level")
    by = [b for b in doc["cells"][0]["trials_by_dv"] if b["trials"]]
    if by:
        x = np.arange(len(by))
        ax1.bar(x, [100 * b["rate"] for b in by], color="tab:green")
        for xi, b in zip(x, by, strict=True):
            ax1.text(xi, 100 * b["rate"] + 1, f"n={b['trials']}", ha="center", fontsize=7)
        ax1.set_xticks(x, [f"{b['lo']:g}+" if b["hi"] == float("inf") else f"{b['lo']:g}–{b['hi']:g}" for b in by])
    ax1.set_ylim(0, 105)
    ax1.set_xlabel("training push |dv| (m/s)")
    ax1.set_ylabel("survived (%)")
    ax1.set_title("push trials (training pushes)")
    fig.suptitle(f"survival in training conditions: {doc['label']} (level {doc['cells'][0]['level']:g})")
    return _save(plt, fig, path, dpi=110)


def plot_push_progress(path: str | Path, doc: Mapping[str, Any]) -> Path:
    """``adp eval progress``'s figure of a progress.json document. Left: direction-averaged success against env
    steps, one line per Δv. Middle: each direction at the unified Δv. Right, when points hold tracking: the share
    of each held command reached."""
    from common.eval.metrics import primary_axis, reached_fraction

    plt = _pyplot()
    points, proto = doc["points"], doc["protocol"]
    x = [p["env_steps"] / 1e6 for p in points]
    commands: list[tuple[float, ...]] = []  # the held commands of the tracking panel, first seen first
    for p in points:
        for t in p.get("tracking", ()):
            if primary_axis(t["command"]) is not None and tuple(t["command"]) not in commands:
                commands.append(tuple(t["command"]))
    if commands:
        fig, (a, b, c) = plt.subplots(1, 3, figsize=(16, 4))
        b.sharey(a)
        b.tick_params(labelleft=False)
        for cmd in commands:
            ys = [
                next((reached_fraction(t) for t in p.get("tracking", ()) if tuple(t["command"]) == cmd), np.nan)
                for p in points
            ]
            c.plot(x, ys, marker="o", label="(" + ", ".join(f"{v:g}" for v in cmd) + ")")
        c.axhline(1.0, color="k", lw=0.8, ls="--")
        c.axhline(0.0, color="k", lw=0.5)
        c.set_title("velocity reached / commanded (nominal, no pushes)")
        c.set_xlabel("env steps (M)")
        c.set_ylabel("share of the command reached")
        c.grid(alpha=0.3)
        c.legend(fontsize=8)
    else:
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    dvs = points[0]["dv"] if points else []
    for k, v in enumerate(dvs):
        a.plot(x, [100 * p["success_by_dv"][k] for p in points], marker="o", label=f"Δv = {v:g} m/s")
    for d in proto["directions"]:
        b.plot(x, [100 * p["unified_by_direction"].get(d, np.nan) for p in points], marker="o", label=d)
    a.set_title("direction-averaged success")
    b.set_title(f"per direction at Δv = {proto['dv_unified_mps']:g} m/s")
    for ax in (a, b):
        ax.set_xlabel("env steps (M)")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    a.set_ylabel("trials without a fall (%)")
    fig.suptitle(f"push recovery during training ({proto['trials_per_cell']} trials per cell)")
    return _save(plt, fig, path, dpi=110)
