"""What a run directory shows a person: PNG learning curves and a short Markdown summary from ``metrics.jsonl``.

The learner appends one JSON object per iteration to ``<run_dir>/metrics.jsonl`` (keys like ``episode/return``,
``reward/<term>``, ``ppo/<loss>``, ``perf/env_steps_per_s``); this module only reads it.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from common.config import EnvConfig
from common.env.perturbations import PUSH_DIRECTIONS
from common.store.atomic import atomic_write_text, atomic_writer
from common.store.jsonl import read_rows

log = logging.getLogger(__name__)

# Panels of the learning-curve figure: (title, key prefixes, log y); a panel with no matching key is left out.
PANELS: tuple[tuple[str, tuple[str, ...], bool], ...] = (
    ("episode length (control steps)", ("episode/length",), False),
    ("survival time (s) and curriculum level", ("episode/survival_s", "episode/curriculum_level"), False),
    ("training pushes survived (their window) and push level", ("episode/push_success", "episode/push_level"), False),
    ("command tracking quality and modes sampled", ("episode/tracking_quality", "episode/command_modes"), False),
    ("tracking quality per command mode", ("episode/mode_quality_",), False),
    ("eq. 1 parts (per step)", ("reward/r_G", "reward/r_D", "reward/r_R", "reward/total"), False),
    ("task and prior terms (per step)", ("reward/task/", "reward/prior/"), False),
    ("regularisation terms (per step)", ("reward/reg/",), False),
    ("steps clipped to 0 (only-positive)", ("reward/clipped_fraction",), False),
    ("PPO losses", ("ppo/surrogate", "ppo/value", "ppo/entropy"), False),
    ("update KL and actor learning rate", ("ppo/kl", "ppo/learning_rate"), True),
    ("critic explained variance", ("ppo/explained_variance",), False),
    ("discriminator", ("disc/", "adp/"), False),
    ("discriminator rounds: separation AUC, mean D(ref), D(policy)", ("disc_round/",), False),
    ("throughput (env steps/s)", ("perf/env_steps_per_s",), False),
)
STEP_KEYS = ("env_steps", "learner/env_steps_total")  # the x axis: env steps (older rows: 'env_steps')
HEADLINE = (
    "episode/length",
    "episode/survival_s",
    "episode/curriculum_level",
    "episode/push_success",
    "episode/push_level",
    "reward/task/tracking_lin_vel",
    "episode/tracking_quality",
    "episode/tracking_quality_instant",
    "episode/command_modes",
    "reward/r_G",
    "reward/r_D",
    "reward/r_R",
    "reward/clipped_fraction",
    "ppo/learning_rate",
    "ppo/kl",
    "ppo/explained_variance",
    "ppo/action_std",
    "perf/env_steps_per_s",
)


def suptitle_rect(height_in: float, room_in: float = 0.45) -> tuple[float, float, float, float]:
    """``tight_layout``'s rect leaving ``room_in`` inches on top of a ``height_in`` tall figure for its suptitle
    (plain ``tight_layout`` lays the first row's titles under it)."""
    return (0.0, 0.0, 1.0, 1.0 - room_in / height_in)


def smooth(ys: list[float], window: int) -> list[float]:
    """Trailing moving average over ``window`` points (the first points average what there is)."""
    out, acc = [], 0.0
    for i, y in enumerate(ys):
        acc += y
        if i >= window:
            acc -= ys[i - window]
        out.append(acc / min(i + 1, window))
    return out


# the axes a row is placed on; a value beyond this is no env-step count, time or iteration a run can reach
AXIS_KEYS = (*STEP_KEYS, "time", "iteration")
AXIS_LIMIT = 1e15


def _axis_ok(v: Any) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= AXIS_LIMIT


def step_key(rows: list[dict[str, Any]]) -> str | None:
    """The env-step key of the newest row that has one (older runs log 'env_steps'), or None."""
    return next((k for r in reversed(rows) for k in STEP_KEYS if k in r), None)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Every complete JSON line of ``metrics.jsonl`` (a torn last line after a crash is skipped); a committed
    run's ``metrics.jsonl.gz`` is read when only it exists. A row's step count, time or iteration that is not a
    plausible number (null, as a NaN is logged, text, 1e300) is dropped from that row, with a warning, so one odd
    row cannot stop the summary, the curves or a comparison."""
    gz = path.with_name(path.name + ".gz")
    src = path if path.is_file() else gz if gz.is_file() else None
    rows = list(read_rows(src)) if src is not None else []
    odd = 0
    for r in rows:
        for k in AXIS_KEYS:
            if k in r and not _axis_ok(r[k]):
                del r[k]
                odd += 1
    if odd:
        log.warning("%s: %d step / time / iteration values that are not numbers left out", src, odd)
    return rows


def _series(rows: list[dict[str, Any]], x_key: str) -> dict[str, tuple[list[float], list[float]]]:
    out: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
    for i, row in enumerate(rows):
        x = float(row.get(x_key, i))
        for k, v in row.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                out[k][0].append(x)
                out[k][1].append(float(v))
    return out


DISC_ROUND_KEYS = ("disc/auc", "disc/d_ref_mean", "disc/d_policy_mean")


def disc_rounds_on_steps(rows: list[dict[str, Any]], disc_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The trainer's per-round rows (``<run>/disc/metrics.jsonl``) as rows of the learner's x axis: each round
    placed at the env-step count the learner had reached at its wall time (linear in between), its AUC and mean
    outputs under ``disc_round/``. Rounds before the first or after the last learner row are left out."""
    x_key = step_key(rows)
    if x_key is None:
        return []
    pts = [(float(r["time"]), float(r[x_key])) for r in rows if _axis_ok(r.get(x_key)) and _axis_ok(r.get("time"))]
    if not pts:
        return []
    ts, xs = zip(*sorted(pts), strict=True)
    out = []
    for d in disc_rows:
        t = d.get("time")
        if not _axis_ok(t) or not ts[0] <= t <= ts[-1]:
            continue
        row: dict[str, Any] = {x_key: float(np.interp(t, ts, xs))}
        for k in DISC_ROUND_KEYS:
            if isinstance(d.get(k), int | float):
                row["disc_round/" + k.split("/", 1)[1]] = d[k]
        out.append(row)
    return out


def plot_learning_curves(
    rows: list[dict[str, Any]], out: Path, *, title: str = "", extra_rows: list[dict[str, Any]] | None = None
) -> Path | None:
    """One PNG with a panel per metric group against environment steps; None if there is nothing to plot.
    ``extra_rows``: more rows on the same x axis (the discriminator's rounds, ``disc_rounds_on_steps``)."""
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_key = step_key(rows) or "iteration"
    series = _series(rows + list(extra_rows or []), x_key)
    panels = []
    for name, prefixes, log in PANELS:
        keys = sorted(k for k in series if k.startswith(prefixes) and not k.endswith("_total"))
        if keys:
            panels.append((name, keys[:14], log))
    if not panels:
        return None
    cols = min(3, len(panels))
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.6 * nrows), squeeze=False)
    window = max(1, len(rows) // 150)  # long runs: a moving average, so trends show through the noise
    for ax, (name, keys, log) in zip(axes.flat, panels, strict=False):
        for k in keys:
            xs, ys = series[k]
            ax.plot(xs, smooth(ys, window), label=k.split("/", 1)[-1], lw=1.2)
        ax.set_title(name + (f" (mean of {window})" if window > 1 else ""), fontsize=10)
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("iteration" if x_key == "iteration" else "environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=suptitle_rect(fig.get_figheight()) if title else None)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(out) as f:  # a reader never sees half a PNG
        fig.savefig(f, format=out.suffix.lstrip(".") or "png", dpi=110)
    plt.close(fig)
    return out


def _steps_text(row: dict[str, Any]) -> str:
    steps = next((int(row[k]) for k in STEP_KEYS if _axis_ok(row.get(k))), None)
    return "n/a" if steps is None else f"{steps:,}"


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def write_summary(run_dir: Path, rows: list[dict[str, Any]], *, extra: dict[str, Any] | None = None) -> Path:
    """``summary.md``: what ran, how far it got, first vs last values of the headline metrics, where things are."""
    first, last = (rows[0], rows[-1]) if rows else ({}, {})
    headline: list[str] = [k for k in HEADLINE if k in last]
    lines = [f"# Run {run_dir.name}", ""]
    for k, v in (extra or {}).items():
        lines.append(f"- **{k}**: {v}")
    times = [float(r["time"]) for r in rows if _axis_ok(r.get("time"))]
    lines += [
        f"- **iterations**: {last.get('iteration', len(rows))}",
        f"- **environment steps**: {_steps_text(next((r for r in reversed(rows) if step_key([r])), {}))}",
        f"- **wall time**: {_fmt(times[-1] - times[0]) if times else 'n/a'} s",
        "",
    ]
    if headline:
        tail = rows[-min(len(rows), 50) :]  # the last iteration alone is one noisy chunk
        lines += ["| metric | first iteration | mean of the last 50 | median over the run |", "|---|---|---|---|"]
        for k in headline:
            vals = [float(r[k]) for r in rows if isinstance(r.get(k), int | float)]
            recent = [float(r[k]) for r in tail if isinstance(r.get(k), int | float)]
            lines.append(
                f"| {k} | {_fmt(first.get(k, ''))} | {_fmt(sum(recent) / max(1, len(recent)))} | "
                f"{_fmt(sorted(vals)[len(vals) // 2] if vals else float('nan'))} |"
            )
        lines.append("")
    ckpts = sorted((run_dir / "checkpoints").glob("*.pt")) if (run_dir / "checkpoints").is_dir() else []
    lines += [
        "## Files",
        "",
        "- `config.toml` — the effective config",
        "- `metrics.jsonl` — one line per iteration",
        "- `learning_curves.png` — the curves",
        f"- `checkpoints/` — {len(ckpts)} checkpoint(s)" + (f", newest `{ckpts[-1].name}`" if ckpts else ""),
        "- `logs/` — one log per service process",
        "",
    ]
    path = run_dir / "summary.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def finalise_run(run_dir: Path, *, extra: dict[str, Any] | None = None) -> dict[str, Path | None]:
    """Write the plots and the summary of a run directory; returns their paths. Each is made on its own and is
    derived output: one that fails (a metrics file this code cannot draw, a full disk) is logged and returned
    as None, so the end of ``adp up`` still prints the run directory and its resume hint, and ``adp experiment
    run`` goes on to its next preset."""
    out: dict[str, Path | None] = {"learning_curves": None, "summary": None}
    rows: list[dict[str, Any]] = []
    disc: list[dict[str, Any]] = []
    try:
        rows = read_metrics(run_dir / "metrics.jsonl")
        disc = disc_rounds_on_steps(rows, read_metrics(run_dir / "disc" / "metrics.jsonl"))
    except Exception:  # broad on purpose: the run itself is done and saved whatever its logs hold
        log.exception("%s: the metrics could not be read; the summary will have no figures", run_dir)
    try:
        out["learning_curves"] = plot_learning_curves(
            rows, run_dir / "learning_curves.png", title=run_dir.name, extra_rows=disc
        )
    except Exception:
        log.exception("%s: learning_curves.png not written", run_dir)
    try:
        out["summary"] = write_summary(run_dir, rows, extra=extra)
    except Exception:
        log.exception("%s: summary.md not written", run_dir)
    return out


# Run comparison at equal env steps (``adp eval curves``): (title, key, scale, format) per column / panel; a scale
# of None is the run's control period (episode lengths are in control steps).
COMPARE: tuple[tuple[str, str, float | None, str], ...] = (
    ("episode length (s)", "episode/length", None, "{:.1f}"),
    ("survival (s)", "episode/survival_s", 1.0, "{:.1f}"),
    ("curriculum level", "episode/curriculum_level", 1.0, "{:.2f}"),
    ("push trials survived (pooled)", "episode/push_success", 1.0, "{:.2f}"),
    *(
        (f"{sign} ({name}) push trials survived", f"episode/push_success_{name}", 1.0, "{:.2f}")
        for sign, name in PUSH_DIRECTIONS
    ),
    ("largest training push (m/s)", "episode/largest_push_dv", 1.0, "{:.2f}"),
    ("tracking quality q (instantaneous)", "episode/tracking_quality_instant", 1.0, "{:.3f}"),
    *(  # per mode, on the curriculum's smoothed velocity (stand is never a moving command)
        (f"q, {mode} commands", f"episode/mode_quality_{mode}", 1.0, "{:.3f}")
        for mode in EnvConfig.command_mode_order
        if mode != "stand"
    ),
    ("r^D", "reward/r_D", 1.0, "{:.3f}"),
    ("clipped fraction", "reward/clipped_fraction", 1.0, "{:.3f}"),
    ("actor lr", "ppo/learning_rate", 1.0, "{:.1e}"),
    ("update KL", "ppo/kl", 1.0, "{:.4f}"),
    ("policy asymmetry", "ppo/mirror_error", 1.0, "{:.3f}"),
    ("env steps/s", "perf/env_steps_per_s", 1.0, "{:.0f}"),
)


LARGEST_PUSH = "episode/largest_push_dv"
INSTANT_QUALITY = "episode/tracking_quality_instant"


def with_instant_quality(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` with ``INSTANT_QUALITY`` wherever a row has a tracking quality: rows from before session 10 have
    only ``episode/tracking_quality``, which then was the instantaneous measure (the command curriculum now
    compares a smoothed velocity, env.command_curriculum_smooth_s), so runs of either age compare on one measure."""
    out = []
    for r in rows:
        v = r.get("episode/tracking_quality")
        if INSTANT_QUALITY not in r and isinstance(v, int | float):
            r = {**r, INSTANT_QUALITY: v}
        out.append(r)
    return out


def with_largest_push(
    rows: list[dict[str, Any]], *, push_curriculum: str, dv_start: float, dv_end: float
) -> list[dict[str, Any]]:
    """``rows`` with ``LARGEST_PUSH`` added where it can be known: the largest planar push (m/s) the chunk's
    resets drew from, dv_start + (dv_end - dv_start) x level, the level being the push level under
    ``env.push_curriculum = 'success'`` and the survival curriculum's level under 'level'. It puts runs of the
    two modes on one axis (their levels are not the same quantity)."""
    from common.env.perturbations import curriculum_max_dv

    key = "episode/push_level" if push_curriculum == "success" else "episode/curriculum_level"
    out = []
    for r in rows:
        v = r.get(key)
        if isinstance(v, int | float) and math.isfinite(v):
            r = {**r, LARGEST_PUSH: curriculum_max_dv(float(v), dv_start=dv_start, dv_end=dv_end)}
        out.append(r)
    return out


# keys whose per-bin figure pools the rows' trials (sum of successes / sum of trials) instead of taking the
# median of per-row fractions: a chunk reports a handful of push trials, so its fraction is 0, 0.25, 0.5 ...
# and the median of those is not the fraction of trials survived
POOLED = {
    "episode/push_success": "episode/push_trials",
    **{f"episode/push_success_{name}": f"episode/push_trials_{name}" for _, name in PUSH_DIRECTIONS},
    # the same for a mode's tracking quality, the mean over its moving env steps
    **{f"episode/mode_quality_{mode}": f"episode/mode_steps_{mode}" for mode in EnvConfig.command_mode_order},
}


def binned_pooled(
    rows: list[dict[str, Any]], key: str, weight_key: str, edges: np.ndarray, min_weight: float = 5.0
) -> np.ndarray:
    """Per bin of env steps, sum(key x weight) / sum(weight) over the rows that have both: the fraction of all the
    bin's trials, with ``key`` a per-row fraction of ``weight`` trials. NaN where fewer than ``min_weight`` trials."""
    x_key = step_key(rows)
    out = np.full(len(edges) - 1, np.nan)
    if x_key is None:
        return out
    pts = [
        (float(r[x_key]), float(r[key]), float(r[weight_key]))
        for r in rows
        if _axis_ok(r.get(x_key)) and isinstance(r.get(key), int | float) and isinstance(r.get(weight_key), int | float)
    ]
    pts = [p for p in pts if np.isfinite(p[1]) and np.isfinite(p[2]) and p[2] > 0]
    if not pts:
        return out
    xs, ys, ws = np.array(pts).T
    for i in range(len(edges) - 1):
        sel = (xs >= edges[i]) & (xs < edges[i + 1])
        if ws[sel].sum() >= min_weight:
            out[i] = float((ys[sel] * ws[sel]).sum() / ws[sel].sum())
    return out


def binned_medians(rows: list[dict[str, Any]], key: str, edges: np.ndarray, min_rows: int = 5) -> np.ndarray:
    """Median of ``key`` over the rows whose env-step count falls in each [edges[i], edges[i + 1]); NaN where fewer
    than ``min_rows`` (a run's last few updates past a bin edge are not a bin's worth)."""
    x_key = step_key(rows)
    out = np.full(len(edges) - 1, np.nan)
    if x_key is None:
        return out
    pts = [
        (float(r[x_key]), float(r[key])) for r in rows if _axis_ok(r.get(x_key)) and isinstance(r.get(key), int | float)
    ]
    if not pts:
        return out
    xs, ys = np.array(pts).T
    for i in range(len(edges) - 1):
        sel = ys[(xs >= edges[i]) & (xs < edges[i + 1])]
        sel = sel[np.isfinite(sel)]
        if sel.size >= min_rows:
            out[i] = float(np.median(sel))
    return out


MAX_BINS = 10_000  # a comparison's bins: a table and a figure a person can read, and a bound on the work


def compare_runs(
    runs: dict[str, list[dict[str, Any]]],
    out_png: Path,
    *,
    control_dt: dict[str, float],
    bin_steps: float = 2e6,
    title: str = "",
) -> tuple[Path, str]:
    """Per-bin medians of the ``COMPARE`` metrics (``POOLED`` ones pooled over their trials) of several runs on one
    env-step axis: a PNG (one panel per
    metric, one line per run) and a Markdown table (one row per bin and run), up to the longest run.
    ``control_dt``: each run's control period in s (its config's ``robot.control_dt``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def last_steps(rows: list[dict[str, Any]]) -> float:
        return max((float(r[k]) for r in rows for k in STEP_KEYS if _axis_ok(r.get(k))), default=0.0)

    if not (math.isfinite(bin_steps) and bin_steps > 0):
        raise ValueError(f"bin of {bin_steps} env steps: give a finite number > 0")
    top = max((last_steps(r) for r in runs.values()), default=0.0)
    if top / bin_steps > MAX_BINS:
        raise ValueError(
            f"{top:.3g} env steps in bins of {bin_steps:.3g} is {top / bin_steps:.3g} bins, more than {MAX_BINS}: "
            "give a larger bin"
        )
    edges = np.arange(0.0, top + bin_steps, bin_steps)
    if edges.size < 2:
        edges = np.array([0.0, bin_steps])
    mids = (edges[:-1] + edges[1:]) / 2

    def figure(rows: list[dict[str, Any]], key: str) -> np.ndarray:
        if key in POOLED:
            return binned_pooled(rows, key, POOLED[key], edges)
        return binned_medians(rows, key, edges)

    med = {
        name: {key: figure(rows, key) * (control_dt[name] if scale is None else scale) for _, key, scale, _ in COMPARE}
        for name, rows in runs.items()
    }
    shown = [c for c in COMPARE if any(np.isfinite(med[n][c[1]]).any() for n in runs)]
    cols = min(3, len(shown)) or 1
    nrows = max(1, math.ceil(len(shown) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(5.0 * cols, 3.3 * nrows), squeeze=False)
    for ax, (label, key, _, _) in zip(axes.flat, shown, strict=False):
        for name in runs:
            ys = med[name][key]
            ok = np.isfinite(ys)
            ax.plot(mids[ok] / 1e6, ys[ok], marker="o", ms=3, lw=1.4, label=name)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("environment steps (M)")
        if key in ("ppo/learning_rate", "ppo/kl"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    fig.suptitle(title or f"medians per {bin_steps / 1e6:g}M env steps")
    fig.tight_layout(rect=suptitle_rect(fig.get_figheight()))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(out_png) as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)
    head = "| env steps | run | " + " | ".join(c[0] for c in shown) + " |"
    lines = [head, "|---|---|" + "---:|" * len(shown)]
    for i in range(len(mids)):
        for name in runs:
            vals = [med[name][key][i] for _, key, _, _ in shown]
            if not any(np.isfinite(v) for v in vals):
                continue
            cells = [fmt.format(v) if np.isfinite(v) else "" for v, (_, _, _, fmt) in zip(vals, shown, strict=True)]
            lines.append(f"| {edges[i] / 1e6:g}–{edges[i + 1] / 1e6:g}M | {name} | " + " | ".join(cells) + " |")
    return out_png, "\n".join(lines) + "\n"
