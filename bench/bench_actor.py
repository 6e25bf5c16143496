"""Actor throughput vs raw physics, measured in the same run (issue 4, item 10).

Prints control steps/s of one actor process (ActorCore.rollout: mujoco.rollout physics, policy inference,
observations, rewards, terminations, dynamics-feature windows, auto-resets) beside raw ``mj_step`` throughput of
the same model on one core, and their ratio per core:

    ratio = (actor control steps/s * substeps) / (raw mj_step/s * threads)

Usage: python bench/bench_actor.py [--envs 32 64 128] [--steps 100] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch

from common.config import load_config
from common.robot import model as robot_model
from common.robot import names, pose
from services.actor.core import ActorCore


def raw_mj_step(model: mujoco.MjModel, settled: np.ndarray, seconds: float, *, active: np.ndarray,
                action_scale: float, substeps: int) -> float:
    """mj_step/s of one MjData on this core, on the actor's workload: servo targets = default pose + action_scale *
    N(0, 1) on the active joints (a fresh policy's sigma = 1), new every control step; reset when it falls."""
    d = mujoco.MjData(model)
    idx = names.RobotIndex.from_model(model)
    rng = np.random.default_rng(0)
    q_default = pose.standing_joint_targets()
    act = idx.actuator[active]

    def reset() -> None:
        d.qpos[:] = settled
        d.qpos[idx.qpos] += rng.uniform(-0.05, 0.05, 29)  # the env's reset noise
        d.qvel[:] = 0.0
        d.ctrl[idx.actuator] = q_default

    reset()
    noise = rng.normal(size=(4096, active.size)) * action_scale  # drawn up front: time only the physics
    n, k, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            d.ctrl[act] = q_default[active] + noise[k % 4096]
            k += 1
            for _ in range(substeps):
                mujoco.mj_step(model, d)
        n += 50 * substeps
        if d.qpos[idx.base_qpos + 2] < 0.3 or d.xmat[idx.pelvis][8] < 0.6:  # fallen (height or ~53 deg tilt)
            reset()
    return n / (time.perf_counter() - t0)


def actor_steps(cfg_overrides: list[str], envs: int, steps: int, T: int) -> tuple[float, int]:
    """Control steps/s (all envs) of ActorCore.rollout with a fresh policy; returns (rate, substeps)."""
    cfg = load_config(overrides=[*cfg_overrides, f"env.num_envs={envs}"])
    core = ActorCore(cfg, "bench", seed=0)
    core.init_policy(seed=0)
    core.rollout(5)  # warm-up (allocations, torch kernels)
    chunks = max(1, steps // T)
    t0 = time.perf_counter()
    for _ in range(chunks):
        core.rollout(T)
    rate = chunks * T * envs / (time.perf_counter() - t0)
    core.close()
    return rate, robot_model.substeps(cfg.robot)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--steps", type=int, default=96, help="control steps per env to time")
    ap.add_argument("--chunk", type=int, default=24, help="T of each rollout chunk")
    ap.add_argument("--threads", type=int, default=1, help="mujoco.rollout threads (env.nthread)")
    ap.add_argument("--raw-seconds", type=float, default=3.0)
    args = ap.parse_args()
    torch.set_num_threads(max(1, args.threads))
    cfg = load_config()
    model = robot_model.load_model(cfg.robot)
    settled = robot_model.settle_standing(model)
    overrides = [f"env.nthread={args.threads}", "ppo.method=vanilla"]
    print(f"model: nq={model.nq} nv={model.nv} nu={model.nu} nsensordata={model.nsensordata} "
          f"dt={model.opt.timestep}; threads={args.threads}")
    active = names.RobotIndex.from_model(model).group(cfg.env.active_joints)
    S = robot_model.substeps(cfg.robot)

    def raw() -> float:
        return raw_mj_step(model, settled, args.raw_seconds, active=active, action_scale=cfg.env.action_scale,
                           substeps=S)

    raw_before = raw()
    rows = []
    for E in args.envs:
        rate, S = actor_steps(overrides, E, args.steps, args.chunk)
        rows.append((E, rate, S))
    raw_after = raw()
    base = 0.5 * (raw_before + raw_after)  # bracket the actor runs: the machine may be shared
    print(f"raw mj_step/s (1 core, same model, random servo targets): {base:,.0f}  (before {raw_before:,.0f}, "
          f"after {raw_after:,.0f}) = {base / S:,.0f} control steps/s at {S} substeps")
    print(f"{'envs':>6} {'actor ctrl steps/s':>20} {'physics steps/s':>16} {'ratio per core':>15}")
    for E, rate, _S in rows:
        ratio = rate * S / (base * max(1, args.threads))
        print(f"{E:>6} {rate:>20,.0f} {rate * S:>16,.0f} {ratio:>15.3f}")


if __name__ == "__main__":
    main()
