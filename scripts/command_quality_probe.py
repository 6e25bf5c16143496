"""Where the command curriculum's tracking quality is lost (docs/learner.md (u)).

A checkpoint in training conditions (curriculum level 1, the run's first ``--modes`` command modes, by default
its ``env.command_modes_start``), 32 envs x 60 s,
without pushes and with the largest training pushes (push level 1): the quality q of ``CommandCurriculum``
(exp(-(|v_xy - v_cmd|^2 + (omega_z - omega_cmd)^2) / sigma) on the smoothed velocity, moving commands only),
per command mode, inside and outside push-trial windows, for the deterministic policy and for actions sampled
with the policy's own sigma, as the actors train.

Usage: python scripts/command_quality_probe.py RUN/config.toml CKPT [--sampled] [--modes N]
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from common.config import load_config
from common.env.curriculum import SmoothedVelocity, ema_alpha, quality_by_mode, tracking_quality
from common.env.env import G1Env
from services.eval.rollout import load_policy_parts


def controller(actor: Any, norm: Any, sampled: bool, gen: torch.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """mu(o), or a ~ N(mu(o), sigma^2) with the policy's own sigma as ActorCore samples."""

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        mu = actor(norm.normalize_torch(torch.as_tensor(np.asarray(obs, dtype=np.float32))))
        if sampled:
            mu = mu + actor.log_std.exp() * torch.randn(mu.shape, generator=gen)
        out: np.ndarray = mu.numpy()
        return out

    return act


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--sampled", action="store_true", help="sample actions with the policy's sigma")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--modes", type=int, default=0, help="command modes sampled (0: env.command_modes_start)")
    args = ap.parse_args()
    cfg = load_config(args.config, stored=True)
    ec = cfg.env
    gen = torch.Generator().manual_seed(0)
    print(f"{args.checkpoint}: {'sampled' if args.sampled else 'deterministic'} actions, level 1")
    print("| pushes | steps | in a push window | q, all moving | q per mode |")
    print("|---|---:|---|---:|---|")
    for push_level in (None, 1.0):
        e = ec if push_level is not None else dataclasses.replace(ec, push_dv_start=0.0, push_dv_end=0.0)
        env = G1Env(dataclasses.replace(cfg, env=e), num_envs=args.envs, seed=3, randomise=True)
        try:
            order = [m for m in ec.command_mode_order if m in env.command_modes]
            used = order[: args.modes or ec.command_modes_start]
            env.commands.active = np.array([m in set(used) for m in env.command_modes])
            env.level, env.push_level = 1.0, push_level or 0.0
            act = controller(*load_policy_parts(args.checkpoint, cfg, env.obs_dim, env.A), args.sampled, gen)
            obs, _ = env.reset()
            smooth = SmoothedVelocity(ema_alpha(env.dt, ec.command_curriculum_smooth_s))
            restart = np.ones(args.envs, bool)
            window = max(1, int(round(ec.push_success_window_s / env.dt)))
            M = len(env.command_modes)
            acc = {key: [np.zeros(M), np.zeros(M, np.int64)] for key in ("yes", "no")}
            for _ in range(args.steps):
                age = env.pushes.steps_since + 1  # read before the step, as the actor does
                dv = np.linalg.norm(env.pushes.last_dv[:, :2], axis=1)
                in_trial = (age <= window) & (dv >= ec.push_success_min_dv)
                r = env.step(act(obs))
                obs, d = r.obs, env.last
                v = smooth.update(d["base_linvel_h"][:, :2], d["yaw_rate"], d["command"], restart)
                restart = np.array(r.done, bool)
                q, moving = tracking_quality(v[:, :2], v[:, 2], d["command"], ec.tracking_sigma)
                for key, sel in (("yes", in_trial), ("no", ~in_trial)):
                    s, c = quality_by_mode(q, d["command_mode"], moving & sel, M)
                    acc[key][0] += s
                    acc[key][1] += c
        finally:
            env.close()
        for key, (s, c) in acc.items():
            if not c.sum():
                continue
            per = ", ".join(f"{n} {s[i] / c[i]:.3f}" for i, n in enumerate(env.command_modes) if c[i])
            label = "none" if push_level is None else "push level 1"
            print(f"| {label} | {int(c.sum())} | {key} | {s.sum() / c.sum():.3f} | {per} |", flush=True)


if __name__ == "__main__":
    main()
