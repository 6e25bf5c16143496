"""Can the robot turn at all with the action space it has? (docs/learner.md (r))

A trained walking policy at a zero command, plus an open-loop offset on the two hip-yaw actions, phase-locked to
the gait clock the policy observes: left += d * f(phase), right -= d * f(phase), f = sin or cos of 2 pi phase
(the (sin, cos) in the observation), or a constant offset on both. Prints the mean yaw rate of 8 nominal envs
over 7 s and their falls, per pattern and size d (in action units; the policy's own sigma there is about 0.4).

Usage: python scripts/turn_openloop.py RUN/config.toml CKPT
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from common.config import load_config
from common.env import observations
from common.env.env import G1Env
from common.robot.names import joint_group
from services.eval.rollout import make_controller


def swing_setup(cfg, ckpt: str, envs: int, command: np.ndarray):  # type: ignore[no-untyped-def]
    """(env, policy, left / right hip-yaw action index, clock obs index, first obs): ``envs`` nominal envs with no
    pushes, each held at ``command`` [3], and the checkpoint's deterministic policy. The caller closes the env."""
    env_cfg = dataclasses.replace(cfg.env, push_dv_start=0.0, push_dv_end=0.0, episode_length_s=30.0)
    env = G1Env(dataclasses.replace(cfg, env=env_cfg), num_envs=envs, seed=0, randomise=False)
    try:
        env.level = 0.0
        act, _ = make_controller(ckpt, cfg, env.obs_dim, env.A)
        active = list(joint_group(cfg.env.active_joints))
        left, right = active.index("left_hip_yaw_joint"), active.index("right_hip_yaw_joint")
        clock = [s for n, s, _ in observations.actor_obs_layout(env.A) if n == "clock"][0]
        env.reset_envs(np.arange(envs), np.tile(np.asarray(command, np.float64), (envs, 1)))
        obs, _ = env.observe()
    except BaseException:
        env.close()
        raise
    return env, act, left, right, clock, obs


def run(cfg, ckpt: str, pattern: str, d: float, envs: int = 8) -> tuple[float, int]:  # type: ignore[no-untyped-def]
    env, act, left, right, clock, obs = swing_setup(cfg, ckpt, envs, np.zeros(3))
    try:
        rates, falls = [], 0
        for k in range(400):
            a = act(obs).copy()
            f = {"sin": obs[:, clock], "cos": obs[:, clock + 1], "const": np.ones(envs)}[pattern]
            a[:, left] += d * f
            a[:, right] += (d if pattern == "const" else -d) * f
            r = env.step(a)
            obs, falls = r.obs, falls + int(r.fell.sum())
            if k >= 50:
                rates.append(float(env.diagnostics()["yaw_rate"].mean()))
        return float(np.mean(rates)), falls
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config, stored=True)
    print(f"none: {run(cfg, args.checkpoint, 'const', 0.0)[0]:+.3f} rad/s")
    for pattern in ("const", "sin", "cos"):
        for d in (0.5, 1.0, -1.0):
            rate, falls = run(cfg, args.checkpoint, pattern, d)
            print(f"{pattern:5s} d={d:+.1f}: mean yaw rate {rate:+.3f} rad/s, falls {falls}", flush=True)


if __name__ == "__main__":
    main()
