"""The command curriculum's tracking quality of a trained policy, for several smoothing time constants.

One actor (64 envs, curriculum level 0, stochastic policy as in training) runs the checkpoint for a few chunks
per time constant tau of ``env.command_curriculum_smooth_s`` and prints the chunk means of the quality that
``env.command_curriculum_up`` is compared with (docs/learner.md (m)). tau = 0 is the instantaneous velocity,
whose ceiling the gait's own sway sets.

Usage: python scripts/tracking_quality_probe.py RUN/config.toml CKPT [--tau 0 --tau 0.5] [--chunks 12]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from common.config import load_config
from common.store.checkpoint import load_checkpoint
from services.actor.core import ActorCore
from services.learner.core import learner_for_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--tau", type=float, action="append", default=[])
    ap.add_argument("--chunks", type=int, default=12, help="chunks per tau; the first third is left out")
    ap.add_argument("--envs", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ckpt = load_checkpoint(args.checkpoint)
    for tau in args.tau or [0.0, 0.25, 0.5, 1.0]:
        sets = [
            f"env.command_curriculum_smooth_s={tau}",
            f"env.num_envs={args.envs}",
            "env.command_curriculum_hold=1000000",
        ]
        cfg = load_config(args.config, overrides=sets)  # the hold keeps the modes where they start
        learner = learner_for_task(cfg, seed=0)
        learner.restore(ckpt, restore_rng=False)
        actor = ActorCore(cfg, "quality-probe", seed=0)
        try:
            actor.load_weights(learner.export_weights())
            qs = [
                actor.rollout(cfg.env.rollout_steps)["episode_stats"].get("tracking_quality", np.nan)
                for _ in range(args.chunks)
            ]
        finally:
            actor.close()
        kept = np.asarray(qs[args.chunks // 3 :], np.float64)
        print(f"tau {tau:g} s: q per chunk {np.round(kept, 3).tolist()}, mean {np.nanmean(kept):.3f}", flush=True)


if __name__ == "__main__":
    main()
