"""Synchronous training probe: one ActorCore + one LearnerCore in one process (lag 0), no network.

Used for the before/after learning curves of docs/learner.md (issue 11): the same harness runs against any
checkout (PYTHONPATH) and config overrides, for a fixed env-step budget, and writes one JSON line per update
(every metric the learner returns, plus the env steps so far) to --out.

Usage: python scripts/training_probe.py --steps 400000 --out probe.jsonl [--set section.key=value ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from common.config import load_config
from services.actor.core import ActorCore
from services.learner.core import learner_for_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=400_000)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--label", default="")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(overrides=["ppo.max_policy_lag=0", *args.set])
    actor = ActorCore(cfg, "probe", seed=args.seed)
    learner = learner_for_task(cfg, seed=args.seed)
    actor.load_weights(learner.export_weights())
    steps, t0 = 0, time.time()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w") as f:
        while steps < args.steps:
            body = actor.rollout(cfg.env.rollout_steps)
            learner.submit(body)
            m = learner.update()
            actor.load_weights(learner.export_weights())
            steps += cfg.env.rollout_steps * actor.E
            row = {
                "label": args.label,
                "env_steps": steps,
                "wall_s": time.time() - t0,
                **{k: v for k, v in m.items() if isinstance(v, int | float)},
            }
            f.write(json.dumps(row) + "\n")
            f.flush()
    actor.close()


if __name__ == "__main__":
    main()
