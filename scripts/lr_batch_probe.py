"""Why the adaptive rule settles at a small lr: how much of one update's KL is gradient noise.

From a checkpoint, one actor collects chunks with that policy; then, each time from the same learner state
(weights, Adam moments), one PPO update runs at a fixed lr on
  - 1 chunk (the default batch: 128 envs x 24 steps, 4 mini-batches of 768) or 4 chunks (mini-batches of 3 072,
    the same 20 Adam steps),
  - the real advantages or the same advantages shuffled across samples (a pure-noise gradient of the same size),
and the script prints KL(pi_before || pi_after) over the update's batch, the quantity the lr rule holds at
ppo.desired_kl. If shuffled advantages move the policy about as far as real ones, the KL the rule sees is mostly
mini-batch noise, and the lr it finds scales with the mini-batch size, not with anything the policy needs.

Usage: python scripts/lr_batch_probe.py CKPT --config RUN/config.toml [--lr 1.5e-5 --lr 1e-4] [--seed 0]
"""

from __future__ import annotations

import argparse
import copy
import json

import torch

from common.config import load_config
from common.rl.ppo import PPOBatch
from common.store.checkpoint import load_checkpoint
from services.actor.core import ActorCore
from services.learner.core import learner_for_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--config", required=True)
    ap.add_argument("--lr", type=float, action="append", default=[])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2, help="updates per cell from the same state, other shuffles")
    args = ap.parse_args()
    torch.set_num_threads(1)
    overrides = ["ppo.max_policy_lag=0", "ppo.schedule=fixed", "ppo.kl_early_stop=0", "ppo.chunks_per_update=1"]
    cfg = load_config(args.config, overrides=overrides)
    actor = ActorCore(cfg, "probe", seed=args.seed)
    learner = learner_for_task(cfg, seed=args.seed)
    learner.restore(load_checkpoint(args.checkpoint), restore_rng=False)
    actor.load_weights(learner.export_weights())
    chunks = [learner.parse_chunk(actor.rollout(cfg.env.rollout_steps)) for _ in range(4)]
    parts = [learner._chunk_batch(c) for c in chunks]
    state = copy.deepcopy(learner.state_dict())
    gen = torch.Generator().manual_seed(args.seed)
    rows = []
    for lr in args.lr or [1.5e-5, 1e-4]:
        for n_chunks in (1, 4):
            batch = {k: torch.cat([p[k] for p in parts[:n_chunks]]) for k in parts[0]}
            for shuffled in (False, True):
                kls = []
                for _ in range(args.repeats):
                    learner.load_state_dict(copy.deepcopy(state))
                    learner.ppo._set_lr(lr)
                    b = dict(batch)
                    if shuffled:
                        b["advantages"] = b["advantages"][torch.randperm(b["advantages"].numel(), generator=gen)]
                    m = learner.ppo.update(PPOBatch(**b))
                    kls.append(m["ppo/kl"])
                row = {
                    "lr": lr,
                    "chunks": n_chunks,
                    "minibatch": int(batch["obs"].shape[0]) // cfg.ppo.num_minibatches,
                    "advantages": "shuffled" if shuffled else "real",
                    "kl": sum(kls) / len(kls),
                    "kls": kls,
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
    actor.env.close()


if __name__ == "__main__":
    main()
