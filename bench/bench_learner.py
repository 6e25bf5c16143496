"""Learner PPO update throughput (samples/s) of ``LearnerCore.update`` per batch size, vs a raw baseline.

Both run in this process on one torch thread, on the same batch and the config's network sizes (defaults: actor
5 frames x 84 = 420 -> 512-256-128 -> 15, critic 105 -> 512-256-128 -> 1; ``learner_for_task``'s dims, without the
two product inputs):
- **raw**: the work any trainer of these MLPs must do for the same schedule: ``num_epochs`` x ``num_minibatches``
  steps of (actor mean forward + critic forward, a squared-error loss, backward, Adam step) over a permutation of
  the batch. No distributions, no clipping, no GAE, no normalisers.
- **learner**: ``LearnerCore.update`` on one ``rollout_chunk`` of T x E steps (submitted untimed before): obs
  normalisation, critic evaluation, time-out bootstrap + GAE (eq. 1 reward composed at submit), the PPO epochs
  (Normal log-probs, clipped surrogate + clipped value loss, entropy, analytic KL for the adaptive lr, grad-norm
  clip, non-finite guard), the parameter check, the normaliser updates and the metrics.
Throughput = batch samples / update wall time (each sample is used ``num_epochs`` times). The ratio learner / raw
is the price of PPO's bookkeeping on top of the unavoidable network work.
- **GEMM**: a 1024 x 1024 x 1024 fp32 matmul, the rate this CPU's BLAS reaches on one thread when nothing but the
  multiply runs. The update's FLOP rate (the Linear layers' forward and backward GEMMs, counted by
  ``mlp_train_flops``; the elementwise work and Adam are left out, so the figure is a lower bound) against it says
  how much a faster kernel could still give: near 1, only less network work per sample would.
Rounds of the three
alternate, so both see the same background load (the build machine is shared); wall and process-CPU ratios are
printed. ``submit`` (validation: shapes, dtypes, finiteness) is timed separately.

    python bench/bench_learner.py [--envs 32 128 512] [--steps 24] [--rounds 5]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from common.config import PPOConfig, load_config
from common.rl.networks import Critic, GaussianActor
from services.learner.core import LearnerCore, policy_dims


def chunk(rng: np.random.Generator, T: int, E: int, version: int, dims: tuple[int, int, int]) -> dict[str, Any]:
    """A synthetic ``rollout_chunk`` body of the real shapes (values do not change the work done)."""
    OBS, COBS, ACT = dims
    dones = rng.random((T, E)) < 0.01
    return {
        "actor_id": "bench",
        "seq": 0,
        "policy_version": version,
        "policy_incarnation": "bench",
        "windows": np.zeros((T, E, 176), np.float32),  # K*F of D_dyn: only the schema needs it (vanilla)
        "obs": rng.normal(size=(T, E, OBS)).astype(np.float32),
        "critic_obs": rng.normal(size=(T, E, COBS)).astype(np.float32),
        "actions": rng.normal(size=(T, E, ACT)).astype(np.float32),
        "log_probs": rng.normal(-14.0, 1.0, size=(T, E)).astype(np.float32),
        "reward_terms": {
            "task/tracking_lin_vel": rng.random((T, E)).astype(np.float32),
            "reg/termination": (-10.0 * dones).astype(np.float32),
        },
        "dones": dones,
        "timeouts": dones & (rng.random((T, E)) < 0.5),
        "last_critic_obs": rng.normal(size=(E, COBS)).astype(np.float32),
    }


class RawTrainer:
    """The baseline: forward + backward + Adam over the same MLPs with the same epochs x mini-batches."""

    def __init__(self, cfg: PPOConfig, dims: tuple[int, int, int], seed: int = 0) -> None:
        torch.manual_seed(seed)
        OBS, COBS, ACT = dims
        self.cfg = cfg
        self.actor = GaussianActor(OBS, ACT, cfg.actor_hidden, cfg.activation, cfg.init_log_std)
        self.critic = Critic(COBS, cfg.critic_hidden, cfg.activation)
        self.opt = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()], lr=cfg.learning_rate)
        self.gen = torch.Generator().manual_seed(seed)

    def update(self, obs: torch.Tensor, cobs: torch.Tensor, actions: torch.Tensor, returns: torch.Tensor) -> None:
        n, k = obs.shape[0], self.cfg.num_minibatches
        mb = max(1, n // k)
        for _ in range(self.cfg.num_epochs):
            perm = torch.randperm(n, generator=self.gen)
            for j in range(k):
                idx = perm[j * mb : (j + 1) * mb] if j < k - 1 else perm[j * mb :]
                loss = (self.actor(obs[idx]) - actions[idx]).square().mean() + (
                    self.critic(cobs[idx]) - returns[idx]
                ).square().mean()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()


def mlp_train_flops(dims: list[int]) -> int:
    """FLOPs of one sample's forward + backward through Linear layers of widths ``dims`` (input first):
    forward 2 i o per layer, backward 2 i o for the weight gradient and 2 i o for the input gradient, which the
    first layer does not need (its input is data). Biases and activations are O(o) and left out."""
    flops = 0
    for k, (i, o) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        flops += 2 * i * o * (2 if k == 0 else 3)
    return flops


def gemm_round(n: int = 1024, reps: int = 4) -> float:
    """Seconds of one n^3 fp32 matmul (median-free: the caller takes medians over rounds)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # first-call paths
    w0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return (time.perf_counter() - w0) / reps


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[32, 128, 512], help="E per chunk (batch = T * E)")
    ap.add_argument("--steps", type=int, default=24, help="T per chunk (env.rollout_steps)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds per batch size (medians)")
    ap.add_argument("--set", dest="overrides", nargs="*", default=[], help="config overrides, e.g. ppo.num_epochs=5")
    args = ap.parse_args()
    torch.set_num_threads(1)
    console = Console(width=130)
    # no mirrored half: the raw baseline trains each sample once, so the ratio compares like work (with
    # ppo.symmetry_augment, the default, training does this work twice per sample; the bench has no mirror maps).
    # fp32, so that the GEMM-rate column compares like precision (--set ppo.precision=bf16 measures bf16 against
    # the same fp32 GEMM)
    base = ["ppo.method=vanilla", "ppo.symmetry_augment=false", "ppo.precision=fp32"]
    cfg = load_config(overrides=[*base, *args.overrides])
    p = cfg.ppo
    dims = policy_dims(cfg)
    OBS, COBS, ACT = dims
    rng = np.random.default_rng(0)
    table = Table(
        title=f"LearnerCore.update vs raw fwd+bwd+Adam, actor/critic {list(p.actor_hidden)}, "
        f"{p.num_epochs} epochs x {p.num_minibatches} mini-batches, 1 torch thread"
    )
    for col in (
        "batch (T x E)",
        "raw samples/s",
        "learner samples/s",
        "ratio (wall)",
        "ratio (CPU)",
        "update ms",
        "submit samples/s",
        "update GFLOP/s",
        "of fp32 GEMM rate",
    ):
        table.add_column(col, justify="right")
    for E in args.envs:
        N = args.steps * E
        learner = LearnerCore(p, cfg.reward, obs_dim=OBS, critic_obs_dim=COBS, action_dim=ACT, seed=0)
        raw = RawTrainer(p, dims)
        body = chunk(rng, args.steps, E, 0, dims)
        obs, cobs, acts = (torch.from_numpy(body[k].reshape(N, -1)) for k in ("obs", "critic_obs", "actions"))
        returns = torch.from_numpy(body["reward_terms"]["task/tracking_lin_vel"].reshape(N))
        raw_update = functools.partial(raw.update, obs, cobs, acts, returns)
        rw: list[float] = []
        rc: list[float] = []
        lw: list[float] = []
        lc: list[float] = []
        sw: list[float] = []
        gw: list[float] = []
        for r in range(args.rounds + 1):  # round 0 warms up (allocator, first-call paths) and is dropped
            body["policy_version"], body["policy_incarnation"] = learner.version, learner.incarnation
            s_wall, _ = timed(functools.partial(learner.submit, body))
            a = timed(raw_update)
            b = timed(learner.update)
            g = gemm_round()
            if r > 0:
                for out, v in ((rw, a[0]), (rc, a[1]), (lw, b[0]), (lc, b[1]), (sw, s_wall), (gw, g)):
                    out.append(v)
        raw_w, raw_c, l_w, l_c = (float(np.median(x)) for x in (rw, rc, lw, lc))
        gemm_rate = 2 * 1024**3 / float(np.median(gw))
        per_sample = mlp_train_flops([OBS, *p.actor_hidden, ACT]) + mlp_train_flops([COBS, *p.critic_hidden, 1])
        update_rate = per_sample * N * p.num_epochs / l_w
        table.add_row(
            f"{N:,} ({args.steps} x {E})",
            f"{N / raw_w:,.0f}",
            f"{N / l_w:,.0f}",
            f"{raw_w / l_w:.2f}",
            f"{raw_c / l_c:.2f}",
            f"{1e3 * l_w:.0f}",
            f"{N / float(np.median(sw)):,.0f}",
            f"{update_rate / 1e9:.1f}",
            f"{update_rate / gemm_rate:.2f}",
        )
        console.print(
            f"batch {N}: raw {N / raw_w:,.0f} samples/s, learner {N / l_w:,.0f} samples/s, "
            f"ratio {raw_w / l_w:.2f} (wall) {raw_c / l_c:.2f} (CPU); update {update_rate / 1e9:.1f} GFLOP/s = "
            f"{update_rate / gemm_rate:.2f} of this CPU's 1024^3 fp32 GEMM rate ({gemm_rate / 1e9:.1f} GFLOP/s)"
        )
    console.print(table)


if __name__ == "__main__":
    main()
