"""What a policy asks of each joint after a push: per-joint |action| before and after, and how often it hits the clip.

The nominal env (no randomisation, curriculum level 0), ``--envs`` envs at one command, a push ``--push dx,dy``
(m/s, world frame) at ``--at`` s, the deterministic policy. Prints when and why the envs fell after the push, how
many feet were down in each 0.1 s after it (does the policy step?), and per driven joint the mean |a| over the
second before the push, the mean and max |a| over ``--after`` s after it, the share of those steps at the action
clip, and the joint's torque per unit action (kp * s_j). The probe behind docs/learner.md (i) and (l).

    python scripts/action_probe.py CONFIG CHECKPOINT [--push 0,1.0] [--command 0,0,0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load_config  # noqa: E402
from common.env.env import G1Env  # noqa: E402
from common.robot import names  # noqa: E402
from services.eval.rollout import load_policy  # noqa: E402


def _vec(text: str, n: int) -> np.ndarray:
    v = np.array([float(x) for x in text.split(",")], np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise SystemExit(f"'{text}': need {n} comma-separated numbers")
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("checkpoint")
    ap.add_argument("--push", default="0,1.0", help="dx,dy of the push in m/s (world frame)")
    ap.add_argument("--command", default="0,0,0", help="vx,vy,wz held throughout")
    ap.add_argument("--at", type=float, default=2.0, help="push time in s")
    ap.add_argument("--after", type=float, default=0.5, help="seconds after the push that are summarised")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    cfg = load_config(a.config)
    env = G1Env(cfg, num_envs=a.envs, seed=a.seed, randomise=False)
    try:
        env.level = 0.0
        act = load_policy(a.checkpoint, cfg, env.obs_dim, env.A)
        E, dt = a.envs, env.dt
        env.reset_envs(np.arange(E), np.tile(_vec(a.command, 3), (E, 1)))
        obs, _ = env.observe()
        k_push, k_end = int(round(a.at / dt)), int(round((a.at + a.after) / dt))
        acts, fell, feet = [], np.zeros(E, bool), []
        fall_s, cause = np.full(E, np.nan), np.full(E, "", dtype=object)
        for k in range(k_end):
            if k == k_push:
                env.push(np.arange(E), np.tile(np.r_[_vec(a.push, 2), 0.0], (E, 1)))
            u = np.clip(act(obs), -cfg.env.action_clip, cfg.env.action_clip)
            r = env.step(u)
            d = env.diagnostics()
            new = r.fell & ~fell
            fall_s[new] = (k - k_push + 1) * dt
            cause[new & d["torso_contact"]] = "torso"
            cause[new & ~d["torso_contact"] & d["base_low"]] = "low"
            cause[new & ~d["torso_contact"] & ~d["base_low"]] = "tilt"
            obs, fell = r.obs, fell | r.fell
            acts.append(np.abs(u))
            if k >= k_push:
                feet.append(np.where(fell, np.nan, d["contact"].sum(axis=1)))
        A = np.array(acts)  # [T, E, A]
        pre, post = A[max(0, k_push - int(round(1.0 / dt))) : k_push], A[k_push:k_end]
        kp = env.model0.actuator_gainprm[env.idx.actuator[env.active], 0]
        print(f"push {a.push} m/s at {a.at} s, command {a.command}; fell within {a.after} s: {fell.sum()} of {E}")
        if fell.any():
            causes = {c: int(np.sum(cause == c)) for c in ("tilt", "low", "torso") if np.any(cause == c)}
            print(
                f"  s from the push to the fall: median {np.nanmedian(fall_s):.2f}, range "
                f"{np.nanmin(fall_s):.2f}-{np.nanmax(fall_s):.2f}; causes {causes}"
            )
        n = int(round(0.1 / dt))
        F = np.array(feet)  # [T_after, E], NaN once fallen
        bins = [float(np.nanmean(F[i : i + n])) for i in range(0, min(len(F), 6 * n), n)]
        print("  feet down per 0.1 s after the push (mean of the envs still up): " + " ".join(f"{b:.2f}" for b in bins))
        print(f"{'joint':<28}{'pre mean':>9}{'post mean':>10}{'post max':>9}{'at clip':>8}{'N m / unit':>11}")
        for j, name in enumerate(names.JOINT_NAMES[i] for i in env.active):
            at_clip = float(np.mean(post[..., j] >= cfg.env.action_clip - 1e-9))
            print(
                f"{name:<28}{pre[..., j].mean():9.2f}{post[..., j].mean():10.2f}{post[..., j].max():9.2f}"
                f"{at_clip:8.1%}{kp[j] * env.action_scales[j]:11.1f}"
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
