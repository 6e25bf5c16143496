"""What a run directory shows a person: PNG learning curves and a short Markdown summary from ``metrics.jsonl``.

The learner appends one JSON object per iteration to ``<run_dir>/metrics.jsonl`` (keys like ``episode/return``,
``reward/<term>``, ``ppo/<loss>``, ``perf/env_steps_per_s``); this module only reads it.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from common.atomic import atomic_write_text, atomic_writer

# Panels of the learning-curve figure: (title, key prefixes); a panel with no matching key is left out.
PANELS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("episode", ("episode/",)),
    ("reward terms (per step)", ("reward/",)),
    ("PPO losses", ("ppo/surrogate", "ppo/value", "ppo/entropy")),
    ("KL and learning rate", ("ppo/kl", "ppo/learning_rate")),
    ("discriminator", ("disc/", "adp/")),
    ("throughput (env steps/s)", ("perf/env_steps_per_s",)),
)


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Every complete JSON line of ``metrics.jsonl`` (a torn last line after a crash is skipped)."""
    rows: list[dict[str, Any]] = []
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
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


def plot_learning_curves(rows: list[dict[str, Any]], out: Path, *, title: str = "") -> Path | None:
    """One PNG with a panel per metric group against environment steps; None if there is nothing to plot."""
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_key = "env_steps" if "env_steps" in rows[-1] else "iteration"
    series = _series(rows, x_key)
    panels = []
    for name, prefixes in PANELS:
        keys = sorted(k for k in series if k.startswith(prefixes) and not k.endswith("_total"))
        if keys:
            panels.append((name, keys[:8]))
    if not panels:
        return None
    cols = min(3, len(panels))
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.6 * nrows), squeeze=False)
    for ax, (name, keys) in zip(axes.flat, panels, strict=False):
        for k in keys:
            xs, ys = series[k]
            ax.plot(xs, ys, label=k.split("/", 1)[-1], lw=1.4)
        ax.set_title(name)
        ax.set_xlabel("environment steps" if x_key == "env_steps" else "iteration")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(out) as f:  # a reader never sees half a PNG
        fig.savefig(f, format=out.suffix.lstrip(".") or "png", dpi=110)
    plt.close(fig)
    return out


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def write_summary(run_dir: Path, rows: list[dict[str, Any]], *, extra: dict[str, Any] | None = None) -> Path:
    """``summary.md``: what ran, how far it got, first vs last values of the headline metrics, where things are."""
    first, last = (rows[0], rows[-1]) if rows else ({}, {})
    headline: list[str] = [k for k in ("episode/return", "episode/length", "reward/track_lin_vel", "reward/track_ang_vel",
                            "reward/adp", "disc/loss", "ppo/value_loss", "perf/env_steps_per_s") if k in last]  # fmt: skip
    headline += sorted(k for k in last if k.startswith("reward/") and k not in headline)[:8]
    lines = [f"# Run {run_dir.name}", ""]
    for k, v in (extra or {}).items():
        lines.append(f"- **{k}**: {v}")
    lines += [f"- **iterations**: {last.get('iteration', len(rows))}",
              f"- **environment steps**: {last.get('env_steps', 'n/a')}",
              f"- **wall time**: {_fmt(float(last.get('time', 0.0)) - float(first.get('time', 0.0)))} s", ""]  # fmt: skip
    if headline:
        lines += ["| metric | first iteration | last iteration |", "|---|---|---|"]
        lines += [f"| {k} | {_fmt(first.get(k, ''))} | {_fmt(last[k])} |" for k in headline]
        lines.append("")
    ckpts = sorted((run_dir / "checkpoints").glob("*.pt")) if (run_dir / "checkpoints").is_dir() else []
    lines += ["## Files", "", "- `config.toml` — the effective config", "- `metrics.jsonl` — one line per iteration",
              "- `learning_curves.png` — the curves", f"- `checkpoints/` — {len(ckpts)} checkpoint(s)"
              + (f", newest `{ckpts[-1].name}`" if ckpts else ""), "- `logs/` — one log per service process", ""]  # fmt: skip
    path = run_dir / "summary.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def finalise_run(run_dir: Path, *, extra: dict[str, Any] | None = None) -> dict[str, Path | None]:
    """Write the plots and the summary of a run directory; returns their paths."""
    rows = read_metrics(run_dir / "metrics.jsonl")
    png = plot_learning_curves(rows, run_dir / "learning_curves.png", title=run_dir.name)
    md = write_summary(run_dir, rows, extra=extra)
    return {"learning_curves": png, "summary": md}
