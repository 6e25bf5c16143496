"""Check what scripts/device/run_device.sh left in OUT, and print the figures: exit 1 if anything is missing.

scaling: scaling.json has a finite env steps/s for every actor count. train: metrics.jsonl has updates with
finite losses, the final learner checkpoint loads (weights_only, map_location='cpu': it was written on the
device the run used) and validates its digest, the discriminator's too (ADP), learning_curves.png exists.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def check_scaling(out: Path) -> list[str]:
    path = out / "scaling.json"
    if not path.is_file():
        return [f"{path}: missing"]
    results = json.loads(path.read_text())["results"]
    if not results:
        return [f"{path}: no results"]
    bad = [r["actors"] for r in results if not math.isfinite(float(r["env_steps_per_s"]))]
    for r in results:
        print(
            f"scaling: {r['actors']:3d} actors {r['env_steps_per_s']:9,.0f} env steps/s  efficiency "
            f"{r.get('efficiency', float('nan')):.2f}  update share {r['update_share']:.2f}  reward p50/p99 "
            f"{1e3 * r['reward_p50_s']:.1f}/{1e3 * r['reward_p99_s']:.1f} ms"
        )
    return [f"{path}: non-finite throughput at {bad} actors"] if bad else []


def check_train(out: Path) -> list[str]:
    from common.store.checkpoint import CheckpointError, load_checkpoint

    errors = []
    rows = []
    metrics = out / "metrics.jsonl"
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue
    rows = [r for r in rows if "learner/env_steps_total" in r]
    if len(rows) < 2:
        errors.append(f"{metrics}: {len(rows)} updates (at least 2 expected)")
    elif not all(math.isfinite(float(r.get("ppo/value") or float("nan"))) for r in rows):
        errors.append(f"{metrics}: a non-finite value loss")
    else:
        first, last = rows[0], rows[-1]
        wall = last["time"] - first["time"]
        steps = last["learner/env_steps_total"] - first["learner/env_steps_total"]
        print(
            f"train: {len(rows)} updates, {int(last['learner/env_steps_total']):,} env steps, "
            f"{steps / max(wall, 1e-9):,.0f} env steps/s, chunks/update {last.get('learner/batch_chunks')}, "
            f"return {last.get('episode/return')}, length {last.get('episode/length')}, "
            f"r_D {last.get('reward/r_D')}"
        )
    for name in ("ckpt_final.pt", "disc_ckpt_final.pt"):
        p = out / name
        if not p.is_file():
            errors.append(f"{p}: missing")
            continue
        try:
            payload = load_checkpoint(p, map_location="cpu")
            print(f"train: {name} loads on the cpu (iteration {payload['iteration']})")
        except CheckpointError as e:
            errors.append(str(e))
    if not (out / "learning_curves.png").is_file():
        errors.append(f"{out / 'learning_curves.png'}: missing")
    return errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--stage", default="all", choices=("scaling", "train", "all"))
    args = ap.parse_args()
    errors = []
    if args.stage != "train":
        errors += check_scaling(args.out)
    if args.stage != "scaling":
        errors += check_train(args.out)
    for e in errors:
        print(f"FAILED: {e}", file=sys.stderr)
    if errors:
        sys.exit(1)
    print(f"device outputs OK in {args.out}: {', '.join(sorted(p.name for p in args.out.iterdir()))}")


if __name__ == "__main__":
    main()
