"""Actor scaling of the embedded stack (issue 13): ``adp up`` with 1, 2, 4, ... actors up to the cores available.

For each actor count N the real stack runs (``bench/stack_run.run_up``: router, dataset, D trainer and a reward
replica for ADP, the learner, N actors, mutual TLS) for ``--updates`` timed updates after ``--skip`` warm-up
ones; ``ppo.chunks_per_update`` is left at auto, so every update gathers one chunk from each actor (a batch of
N x num_envs x rollout_steps env steps). Printed per N:

- env steps/s consumed by the learner between its first and last timed update (its own metrics.jsonl);
- parallel efficiency = (steps/s at N) / (N x steps/s at 1 actor): 1.0 is perfect scaling;
- the learner's update-time share of that wall time (near 1: the learner is the bottleneck, actors wait);
- the reward-query latency seen by the actors, p50 and p99 (each actor's newest 512 queries, read from its
  status over the run's router while it trains: the median of the actors' p50s and the highest p99).

Usage: python bench/bench_scaling.py [--max-actors N] [--updates 20] [--method adp] [--json OUT]
       [--set ppo.device="cuda" --set discriminator.device="cuda"] [--no-dataset-build --data-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a file (python bench/x.py): make 'bench' importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.stack_run import ROOT, chunks_per_update, run_up, throughput  # noqa: E402


def actor_counts(most: int) -> list[int]:
    """1, 2, 4, ... below ``most``, then ``most`` itself: 2 -> [1, 2]; 14 -> [1, 2, 4, 8, 14]."""
    counts, n = [], 1
    while n < most:
        counts.append(n)
        n *= 2
    return [*counts, max(1, most)]


def reward_latency(status: dict[str, dict[str, float]]) -> tuple[float, float, int]:
    """(median of the actors' p50, highest actor p99, actors that reported) from their last status metrics."""
    per = [m for sid, m in status.items() if sid.startswith("actor-") and m.get("reward_latency_samples", 0) > 0]
    if not per:
        return float("nan"), float("nan"), 0
    return (
        statistics.median(m["reward_latency_p50_seconds"] for m in per),
        max(m["reward_latency_p99_seconds"] for m in per),
        len(per),
    )


def measure(args: argparse.Namespace, n: int) -> dict[str, Any]:
    from common import methods
    from common.config import load_config

    cfg = load_config(None, list(args.set))
    per_update = cfg.env.num_envs * cfg.env.rollout_steps * chunks_per_update(cfg, n)
    extra = [
        *(["--quick-dataset"] if args.quick_dataset else []),
        *(["--no-dataset-build"] if args.no_dataset_build else []),
    ]
    with tempfile.TemporaryDirectory(prefix=f"bench-scaling-{n}-") as tmp:
        res = run_up(
            Path(tmp),
            total_steps=per_update * (args.updates + args.skip),
            method=args.method,
            actors=n,
            data_dir=args.data_dir,
            sets=args.set,
            extra=extra,
            timeout_s=args.timeout,
            poll_roles=("actor",) if methods.spec(args.method).has_discriminator else (),
        )
        if args.keep_metrics is not None and res.run_dir is not None:
            args.keep_metrics.mkdir(parents=True, exist_ok=True)
            (args.keep_metrics / f"metrics_{n}_actors.jsonl").write_bytes((res.run_dir / "metrics.jsonl").read_bytes())
    out: dict[str, Any] = {"actors": n, **throughput(res.rows, args.skip), "wall_s": res.wall_s}
    out["reward_p50_s"], out["reward_p99_s"], out["reward_actors"] = reward_latency(res.status)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max-actors", type=int, default=os.cpu_count() or 1, help="largest actor count (cores)")
    ap.add_argument("--counts", type=str, default="", help="comma-separated actor counts instead of 1, 2, 4, ...")
    ap.add_argument("--updates", type=int, default=20, help="timed updates per actor count")
    ap.add_argument("--skip", type=int, default=3, help="warm-up updates left out")
    ap.add_argument("--method", default="adp")
    ap.add_argument("--data-dir", type=Path, default=ROOT / "datasets")
    ap.add_argument("--quick-dataset", action="store_true")
    ap.add_argument("--no-dataset-build", action="store_true", help="serve the prebuilt dataset under --data-dir")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per actor count")
    ap.add_argument("--json", type=Path, default=None, help="write the results here (atomically)")
    ap.add_argument("--keep-metrics", type=Path, default=None, help="copy each run's metrics.jsonl into DIR")
    ap.add_argument("--set", action="append", default=[], help="config override section.key=value")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",") if c.strip()] or actor_counts(args.max_actors)
    results: list[dict[str, Any]] = []
    for n in counts:
        r = measure(args, n)
        results.append(r)
        print(
            f"{n:3d} actor(s): {r['env_steps_per_s']:9,.0f} env steps/s  update share {r['update_share']:.2f}  "
            f"update {r['update_s']:.2f} s  chunks/update {r['chunks_per_update']:.1f}  lag {r['lag']:.2f}  "
            f"reward query p50 {1e3 * r['reward_p50_s']:.1f} ms p99 {1e3 * r['reward_p99_s']:.1f} ms "
            f"({r['reward_actors']} actors)",
            flush=True,
        )
    base = next((r["env_steps_per_s"] for r in results if r["actors"] == 1), None)
    print(
        "\n| actors | env steps/s | efficiency vs 1 | update share | reward p50 / p99 ms |\n|---:|---:|---:|---:|---:|"
    )
    for r in results:
        r["efficiency"] = r["env_steps_per_s"] / (r["actors"] * base) if base else float("nan")
        print(
            f"| {r['actors']} | {r['env_steps_per_s']:,.0f} | {r['efficiency']:.2f} | {r['update_share']:.2f} | "
            f"{1e3 * r['reward_p50_s']:.1f} / {1e3 * r['reward_p99_s']:.1f} |"
        )
    if args.json is not None:
        from common.store.atomic import atomic_write_text

        atomic_write_text(
            args.json,
            json.dumps({"method": args.method, "sets": args.set, "cores": os.cpu_count(), "results": results}, indent=2)
            + "\n",
        )


if __name__ == "__main__":
    main()
