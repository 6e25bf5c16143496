"""How noisy one PPO mini-batch gradient is: the gradient noise scale B_simple = tr(Sigma) / |G|^2.

McCandlish et al. (2018, "An empirical model of large-batch training"): for a mini-batch of b samples drawn from
the batch, E |g_b|^2 = |G|^2 + tr(Sigma) / b, with G the full gradient and Sigma the per-sample covariance. A
mini-batch much smaller than B_simple gives a step that is mostly noise; one of about B_simple gives half the
improvement a noiseless step would. Adam then scales every step to about lr per parameter whatever it holds, so
below B_simple the KL an update spends is spent mostly on noise (docs/learner.md (b), `lr_batch_probe.py`).

From a checkpoint, one actor collects ``--chunks`` chunks with that policy (real G1 rollouts); the learner builds
the PPO batch (normalisation, critic, GAE; advantages normalised over the batch as the update does, no mirrored
half). At the update's start the ratio is 1, so the surrogate's gradient is -mean(A grad log pi). For each
mini-batch size b the script averages |g_b|^2 over disjoint mini-batches of a permutation and computes the
gradient over the whole batch; ``noise_scale`` turns them into tr Sigma, |G|^2 and B_simple (sampling without
replacement and the batch's own noise accounted for), for the surrogate and for the critic's value loss. About
a minute of rollouts and gradients at 16 chunks.

Usage: python scripts/gradient_noise_probe.py CKPT --config RUN/config.toml [--chunks 16] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from common.config import load_config
from common.store.checkpoint import load_checkpoint
from services.actor.core import ActorCore
from services.learner.core import learner_for_task


def noise_scale(n: int, sizes: list[int], sq_norms: list[float], full_sq: float) -> dict[str, Any]:
    """|G|^2, tr Sigma and B_simple from the mean squared gradient norm S(b) of disjoint mini-batches of each size b
    drawn without replacement from n samples, and the squared norm |G_n|^2 of the gradient over all n.

    Without replacement, E S(b) = |G_n|^2 + (1/b - 1/n) tr Sigma, so each size gives tr Sigma; their median is
    taken. G_n itself holds the noise of n samples, E |G_n|^2 = |G|^2 + tr Sigma / n, so |G|^2 = |G_n|^2 - tr / n;
    at or below 0 the batch does not resolve the true gradient and B_simple is reported as inf (it exceeds n)."""
    trs = [(s - full_sq) / (1.0 / b - 1.0 / n) for b, s in zip(sizes, sq_norms, strict=True)]
    tr = float(np.median(trs))
    g2 = full_sq - tr / n
    return {"G2": g2, "trSigma": tr, "B_simple": tr / g2 if g2 > 0 else float("inf"), "trSigma_by_size": trs}


def minibatch_grads(
    params: Sequence[torch.Tensor],
    loss_of: Callable[[torch.Tensor], torch.Tensor],
    n: int,
    b: int,
    gen: torch.Generator,
) -> tuple[float, list[torch.Tensor]]:
    """(mean |g|^2 over the n // b disjoint mini-batches of b samples of one permutation, their mean gradient:
    the gradient over all n samples when b divides n)."""
    perm = torch.randperm(n, generator=gen)
    sq, total = [], [torch.zeros_like(p, dtype=torch.float64) for p in params]
    for k in range(n // b):
        grads = torch.autograd.grad(loss_of(perm[k * b : (k + 1) * b]), params)
        sq.append(float(sum((g.double() ** 2).sum() for g in grads)))
        for t, g in zip(total, grads, strict=True):
            t += g.double()
    return float(np.mean(sq)), [t / (n // b) for t in total]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--config", required=True)
    ap.add_argument("--chunks", type=int, default=16, help="rollout chunks of the batch (128 envs x 24 steps each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", default="vanilla", help="ppo.method of the probe's reward (vanilla: no D needed)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config, overrides=["ppo.max_policy_lag=0", f"ppo.method={args.method}"])
    actor = ActorCore(cfg, "probe", seed=args.seed)
    learner = learner_for_task(cfg, seed=args.seed)
    payload = load_checkpoint(args.checkpoint)
    # the probe's actor has no D to query: an ADP / AMP checkpoint is probed on r^G + r^R (vanilla's reward),
    # whose advantages are of the same size; the policy and critic are the checkpoint's
    payload = {**payload, "method": args.method, "learner": {**payload["learner"], "method": args.method}}
    learner.restore(payload, restore_rng=False)
    learner.augment = False  # the real samples only: the noise of the data, not of its mirror
    actor.load_weights(learner.export_weights())
    with torch.no_grad():
        parts = [
            learner._chunk_batch(learner.parse_chunk(actor.rollout(cfg.env.rollout_steps))) for _ in range(args.chunks)
        ]
    actor.env.close()
    batch = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    n = int(batch["obs"].shape[0])
    adv = batch["advantages"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)  # as ppo.normalize_advantage does over the update's batch
    ppo = learner.ppo

    def surrogate(idx: torch.Tensor) -> torch.Tensor:
        mean, _ = ppo._forward(batch["obs"][idx], batch["critic_obs"][idx[:1]])
        dist = torch.distributions.Normal(mean, ppo.actor.log_std.exp().expand_as(mean))
        return -(adv[idx] * dist.log_prob(batch["actions"][idx]).sum(-1)).mean()

    def value(idx: torch.Tensor) -> torch.Tensor:
        return (ppo.critic(batch["critic_obs"][idx]) - batch["returns"][idx]).square().mean()

    sizes = [b for b in (64, 192, 768, 3072, 12288) if n % b == 0 and n // b >= 4]
    gen = torch.Generator().manual_seed(args.seed)
    for name, params, loss_of in (
        ("actor surrogate", [p for p in ppo.actor.parameters() if p.requires_grad], surrogate),
        ("critic value loss", list(ppo.critic.parameters()), value),
    ):
        runs = [minibatch_grads(params, loss_of, n, b, gen) for b in sizes]
        full_sq = float(sum((g**2).sum() for g in runs[0][1]))  # the mean of the smallest size's gradients
        row = {
            "checkpoint": args.checkpoint,
            "loss": name,
            "samples": n,
            "sizes": sizes,
            "mean_sq_grad": [r[0] for r in runs],
            "full_batch_sq_grad": full_sq,
            **noise_scale(n, sizes, [r[0] for r in runs], full_sq),
            "mini_batch_real": n // args.chunks // cfg.ppo.num_minibatches,
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
