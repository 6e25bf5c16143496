"""When would the command curriculum have added its next mode under another bar or average? Replays
``CommandCurriculum`` over a run's logged per-chunk tracking quality (each chunk weighted by its moving steps),
up to the first mode the run itself added or the step given (docs/learner.md (v)).

    python scripts/curriculum_replay.py results/adp-e1-seed0/metrics.jsonl.gz --until 25.93e6 \\
        --bar 0.40 --bar 0.42 --bar 0.45 --bar 0.5 --window 0 --window 40

A replay is only good to the first join: from there on the run trained on different commands.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.env.curriculum import CommandCurriculum, chunk_decay  # noqa: E402


def chunks(path: Path, until: float) -> list[tuple[float, float, float]]:
    """(env steps, chunk q, moving steps) per logged chunk before ``until`` and before the run's own first join."""
    opener = gzip.open if path.suffix == ".gz" else open
    out: list[tuple[float, float, float]] = []
    first_modes = None
    with opener(path, "rt") as f:
        for line in f:
            r = json.loads(line)
            steps = float(r.get("learner/env_steps_total", 0.0))
            if steps >= until or "episode/tracking_quality" not in r:
                continue
            modes = r.get("episode/command_modes")
            first_modes = modes if first_modes is None else first_modes
            if modes is not None and modes != first_modes:
                break
            n = sum(v for k, v in r.items() if k.startswith("episode/mode_steps_"))
            out.append((steps, float(r["episode/tracking_quality"]), float(n)))
    return out


def replay(data: list[tuple[float, float, float]], bar: float, decay: float, hold: int, active: int) -> float | None:
    """The env step at which the next mode would have joined (None: not within the data)."""
    c = CommandCurriculum(n_modes=active + 1, active=active, up=bar, hold=hold, decay=decay)
    known = [n for _, _, n in data if n > 0]
    fallback = sum(known) / len(known) if known else 1.0  # chunks logged before the per-mode counts: equal weights
    for steps, q, n in data:
        n = n if n > 0 else fallback
        if c.observe(q * n, int(round(n))) > active:
            return steps
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("metrics", type=Path, help="a run's metrics.jsonl or metrics.jsonl.gz")
    ap.add_argument("--until", type=float, default=float("inf"), help="replay chunks before this env step only")
    ap.add_argument("--bar", type=float, action="append", help="env.command_curriculum_up values (repeatable)")
    ap.add_argument("--window", type=float, action="append", help="env.command_curriculum_window_s (0: 0.9/chunk)")
    ap.add_argument("--chunk-s", type=float, default=0.48, help="simulated s per chunk (rollout_steps x control dt)")
    ap.add_argument("--hold", type=int, default=50, help="env.command_curriculum_hold")
    ap.add_argument("--active", type=int, default=3, help="modes the run had over the replayed span")
    a = ap.parse_args()
    data = chunks(a.metrics, a.until)
    if not data:
        sys.exit(f"{a.metrics}: no chunk with episode/tracking_quality before {a.until:g}")
    print(f"{len(data)} chunks, {data[0][0] / 1e6:.2f}M to {data[-1][0] / 1e6:.2f}M env steps")
    print("| window (s) | bar | next mode joins at |\n|---:|---:|---:|")
    for window in a.window or [40.0]:
        for bar in a.bar or [0.5]:
            at = replay(data, bar, chunk_decay(a.chunk_s, window), a.hold, a.active)
            print(f"| {window:g} | {bar:.2f} | {'never' if at is None else f'{at / 1e6:.2f}M'} |")


if __name__ == "__main__":
    main()
