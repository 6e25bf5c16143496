"""Learner PPO update throughput (samples/s) of ``LearnerCore.update`` per batch size, vs a raw baseline.

Both run in this process on one torch thread (as the learner service, ``ppo.num_threads = 1``), on the same
batch and the same network sizes (config defaults: actor 82 -> 512-256-128 -> 15, critic 103 -> 512-256-128 -> 1):
- **raw**: the work any trainer of these MLPs must do for the same schedule: ``num_epochs`` x ``num_minibatches``
  steps of (actor mean forward + critic forward, a squared-error loss, backward, Adam step) over a permutation of
  the batch. No distributions, no clipping, no GAE, no normalisers.
- **learner**: ``LearnerCore.update`` on one ``rollout_chunk`` of T x E steps (submitted untimed before): obs
  normalisation, critic evaluation, time-out bootstrap + GAE (eq. 1 reward composed at submit), the PPO epochs
  (Normal log-probs, clipped surrogate + clipped value loss, entropy, analytic KL for the adaptive lr, grad-norm
  clip, non-finite guard), the parameter check, the normaliser updates and the metrics.
Throughput = batch samples / update wall time (each sample is used ``num_epochs`` times). The ratio learner / raw
is the price of PPO's bookkeeping on top of the unavoidable network work. Rounds of the two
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
from common.env import observations
from common.rl.networks import Critic, GaussianActor
from services.learner.core import LearnerCore

ACT = 15  # legs + waist
OBS, COBS = observations.actor_obs_dim(ACT), observations.critic_obs_dim(ACT)  # 84 / 105 (docs/actor.md)


def chunk(rng: np.random.Generator, T: int, E: int, version: int) -> dict[str, Any]:
    """A synthetic ``rollout_chunk`` body of the real shapes (values do not change the work done)."""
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

    def __init__(self, cfg: PPOConfig, seed: int = 0) -> None:
        torch.manual_seed(seed)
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
    # one frame and no mirrored half: the raw baseline trains each sample once, so the ratio compares like work
    # (with ppo.symmetry_augment, the default, the update does twice the samples; pass --set to measure that)
    base = ["ppo.method=vanilla", "ppo.symmetry_augment=false"]
    cfg = load_config(overrides=[*base, *args.overrides])
    p = cfg.ppo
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
    ):
        table.add_column(col, justify="right")
    for E in args.envs:
        N = args.steps * E
        learner = LearnerCore(p, cfg.reward, obs_dim=OBS, critic_obs_dim=COBS, action_dim=ACT, seed=0)
        raw = RawTrainer(p)
        body = chunk(rng, args.steps, E, 0)
        obs, cobs, acts = (torch.from_numpy(body[k].reshape(N, -1)) for k in ("obs", "critic_obs", "actions"))
        returns = torch.from_numpy(body["reward_terms"]["task/tracking_lin_vel"].reshape(N))
        raw_update = functools.partial(raw.update, obs, cobs, acts, returns)
        rw: list[float] = []
        rc: list[float] = []
        lw: list[float] = []
        lc: list[float] = []
        sw: list[float] = []
        for r in range(args.rounds + 1):  # round 0 warms up (allocator, first-call paths) and is dropped
            body["policy_version"], body["policy_incarnation"] = learner.version, learner.incarnation
            s_wall, _ = timed(functools.partial(learner.submit, body))
            a = timed(raw_update)
            b = timed(learner.update)
            if r > 0:
                for out, v in ((rw, a[0]), (rc, a[1]), (lw, b[0]), (lc, b[1]), (sw, s_wall)):
                    out.append(v)
        raw_w, raw_c, l_w, l_c = (float(np.median(x)) for x in (rw, rc, lw, lc))
        table.add_row(
            f"{N:,} ({args.steps} x {E})",
            f"{N / raw_w:,.0f}",
            f"{N / l_w:,.0f}",
            f"{raw_w / l_w:.2f}",
            f"{raw_c / l_c:.2f}",
            f"{1e3 * l_w:.0f}",
            f"{N / float(np.median(sw)):,.0f}",
        )
        console.print(
            f"batch {N}: raw {N / raw_w:,.0f} samples/s, learner {N / l_w:,.0f} samples/s, "
            f"ratio {raw_w / l_w:.2f} (wall) {raw_c / l_c:.2f} (CPU)"
        )
    console.print(table)


if __name__ == "__main__":
    main()
