"""Actor throughput vs raw physics, measured in the same run (issue 4, item 10).

Prints control steps/s of one actor process (ActorCore.rollout: mujoco.rollout physics, policy inference,
observations, rewards, terminations, dynamics-feature windows, auto-resets) beside raw ``mj_step`` throughput of
the same model on one core, and their ratio per core:

    ratio = (actor control steps/s * substeps) / (raw mj_step/s * threads)

Both sides are timed in wall seconds and in CPU seconds of this process (``time.process_time``: all its threads);
on a shared machine the CPU-time ratio is the stable one (other processes' load does not enter it).

Usage: python bench/bench_actor.py [--envs 32 64 128] [--rounds 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import mujoco
import numpy as np
import torch

from common.config import load_config
from common.robot import model as robot_model
from common.robot import names, pose
from services.actor.core import ActorCore


def env_action_scales(cfg: Any, model: mujoco.MjModel) -> np.ndarray:
    """The env's rad-per-unit-action of the driven joints (common/env/actions.py), for the raw workload."""
    from common.env.actions import model_action_scales

    idx = names.RobotIndex.from_model(model)
    return model_action_scales(
        cfg.env.action_scale_mode, cfg.env.action_scale, model, idx.actuator[idx.group(cfg.env.active_joints)]
    )


def raw_mj_step(
    model: mujoco.MjModel,
    settled: np.ndarray,
    seconds: float,
    *,
    active: np.ndarray,
    action_scales: np.ndarray,
    substeps: int,
) -> tuple[float, float]:
    """(wall, CPU) mj_step/s of one MjData on this core, on the actor's workload: servo targets = default pose
    + s_j N(0, 1) on the active joints (s_j: the env's per-joint action scales; sigma 1), new every control
    step; reset when it falls."""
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
    noise = rng.normal(size=(4096, active.size)) * np.asarray(action_scales)  # drawn up front: time only the physics
    n, k, t0, c0 = 0, 0, time.perf_counter(), time.process_time()
    zq, zz = idx.base_qpos + 2, idx.pelvis
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            d.ctrl[act] = q_default[active] + noise[k % 4096]
            k += 1
            for _ in range(substeps):
                mujoco.mj_step(model, d)
            # reset at once on a fall, as the env does (a robot lying still would be cheaper to simulate)
            if d.qpos[zq] < 0.3 or d.xmat[zz][8] < 0.6:  # height, or tilt beyond ~53 deg
                reset()
        n += 50 * substeps
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def actor_rate(core: ActorCore, chunks: int, T: int) -> tuple[float, float]:
    """(wall, CPU) control steps/s (all envs) of ``chunks`` calls of ActorCore.rollout(T)."""
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(chunks):
        core.rollout(T)
    n = chunks * T * core.E
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--rounds", type=int, default=5, help="alternating (raw, actor) measurements per env count")
    ap.add_argument("--chunk", type=int, default=24, help="T of each rollout chunk")
    ap.add_argument("--threads", type=int, default=1, help="mujoco.rollout threads (env.nthread)")
    ap.add_argument("--raw-seconds", type=float, default=1.0, help="raw mj_step time per round")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    model = robot_model.load_model(cfg.robot)
    settled = robot_model.settle_standing(model)
    active = names.RobotIndex.from_model(model).group(cfg.env.active_joints)
    S = robot_model.substeps(cfg.robot)
    th = max(1, args.threads)
    print(
        f"model: nq={model.nq} nv={model.nv} nu={model.nu} nsensordata={model.nsensordata} "
        f"dt={model.opt.timestep}; {S} substeps; rollout threads={args.threads}; policy "
        f"{cfg.ppo.actor_hidden} with 1 torch thread"
    )
    print("raw = mj_step of one MjData on one core, same model, servo targets default + 0.25 N(0, 1)")
    print(
        f"{'envs':>5} {'raw mj_step/s':>14} {'actor ctrl steps/s':>19} {'ratio wall':>11} "
        f"{'raw /CPU-s':>11} {'actor /CPU-s':>13} {'ratio CPU':>10}   (medians over rounds; CPU ratio range)"
    )
    for E in args.envs:
        core = ActorCore(
            load_config(overrides=[f"env.nthread={args.threads}", "ppo.method=vanilla", f"env.num_envs={E}"]),
            "bench",
            seed=0,
        )
        core.init_policy(seed=0)
        core.rollout(5)  # warm-up (allocations, torch kernels)
        chunks = max(1, round(2 * 2400 / (E * args.chunk)))  # ~2 s of actor work per round
        res = []
        for _ in range(args.rounds):  # alternate, so load changes on a shared machine hit both sides
            rw, rc = raw_mj_step(
                model, settled, args.raw_seconds, active=active, action_scales=env_action_scales(cfg, model), substeps=S
            )
            aw, ac = actor_rate(core, chunks, args.chunk)
            res.append((rw, aw, aw * S / (rw * th), rc, ac, ac * S / rc))
        core.close()
        m = np.median(np.array(res), axis=0)
        lo, hi = min(r[5] for r in res), max(r[5] for r in res)
        print(
            f"{E:>5} {m[0]:>14,.0f} {m[1]:>19,.0f} {m[2]:>11.3f} {m[3]:>11,.0f} {m[4]:>13,.0f} {m[5]:>10.3f}"
            f"   [{lo:.3f}, {hi:.3f}]"
        )


if __name__ == "__main__":
    main()
