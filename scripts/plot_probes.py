"""Before/after learning curves of the training fixes (docs/learner.md), from scripts/training_probe.py outputs.

    python scripts/plot_probes.py OUT.png probe1.jsonl[.gz] probe2.jsonl[.gz] ...

One line per probe (its label), against env steps, cut at the smallest budget of the set so every curve covers
the same env steps; panels: episode length, the clipped fraction, the actor lr, the update KL, the critic's
explained variance and the value loss. Also prints the medians of each probe as a Markdown table.
"""

from __future__ import annotations

import gzip
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.store.atomic import atomic_writer  # noqa: E402

PANELS = (
    ("episode/length", "episode length (control steps, 50 Hz)", False),
    ("reward/clipped_fraction", "steps clipped to 0 (only-positive)", False),
    ("ppo/learning_rate", "actor learning rate", True),
    ("ppo/kl", "KL of the update (desired 0.01)", True),
    ("ppo/explained_variance", "critic explained variance", False),
    ("ppo/value", "value loss", True),
)


def main() -> None:
    out, files = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    runs = []
    for f in files:
        text = gzip.decompress(f.read_bytes()).decode() if f.suffix == ".gz" else f.read_text()
        rows = [json.loads(line) for line in text.splitlines() if line.strip()]
        runs.append((rows[0].get("label") or f.stem, rows))
    budget = min(r[-1]["env_steps"] for _, r in runs)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    for ax, (key, title, log) in zip(axes.flat, PANELS, strict=True):
        for i, (label, rows) in enumerate(runs):  # one colour per probe in every panel
            pts = [(r["env_steps"], r[key]) for r in rows if key in r and r["env_steps"] <= budget]
            if pts:
                ax.plot(*zip(*pts, strict=True), label=label, lw=1.2, color=f"C{i}")
        ax.set_title(title)
        ax.set_xlabel("env steps")
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"synchronous probe, vanilla, seed 0, 128 envs x 24 steps per update, {budget:,} env steps each")
    fig.tight_layout()
    with atomic_writer(out) as f:
        fig.savefig(f, format="png", dpi=90)
    print(f"wrote {out}")
    keys = [k for k, _, _ in PANELS]
    print("| probe | " + " | ".join(f"median {k}" for k in keys) + " | last-20 episode length |")
    print("|---" * (len(keys) + 2) + "|")
    for label, rows in runs:
        rows = [r for r in rows if r["env_steps"] <= budget]
        med = [
            statistics.median([r[k] for r in rows if k in r]) if any(k in r for r in rows) else float("nan")
            for k in keys
        ]
        tail = [r["episode/length"] for r in rows[-20:] if "episode/length" in r]
        print(
            f"| {label} | "
            + " | ".join(f"{v:.3g}" for v in med)
            + f" | {statistics.mean(tail) if tail else float('nan'):.0f} |"
        )


if __name__ == "__main__":
    main()
