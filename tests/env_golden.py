"""A short recorded G1Env rollout with every perturbation on: the numerical regression guard of the env's step.

``tests/data/env_golden.npz`` holds what ``scenarios()`` produced before ``G1Env.step`` was split into stages
and its pushes, resets and randomisation became event terms (issue 14); tests/test_env_stages.py replays it and
asks for bitwise equality. Re-recorded once since, for two intended changes: the gait clock (two more actor-obs
columns, so two more noise draws per env and step: every later draw moves) and forces over the model's mass
(33.341142 kg, was dataset.mass 33.34). With the two draws left out, the new code reproduced the old recording
except xi and the critic's foot forces, which moved by 3e-6 of their scale: the mass ratio. A second
re-record changed only the terms gait_contact and alive (weights 1.5 and 0.2).
Re-record (only for an intended change of the numbers, e.g. a MuJoCo upgrade):

    PYTHONPATH=. python tests/env_golden.py
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from common.config import load_config
from common.env.env import G1Env

GOLDEN = Path(__file__).parent / "data" / "env_golden.npz"
STEPS = 30


def _run(env: G1Env, steps: int, action_scale: float, prefix: str, eval_calls: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(11)
    rec: dict[str, list[np.ndarray]] = {}
    for t in range(steps):
        if eval_calls and t == 3:  # evaluation's entry points between steps
            env.reset_envs(np.array([0]), commands=np.array([[0.6, 0.0, 0.2]]))
        if eval_calls and t == 9:
            env.push(np.array([1, 2]), np.array([[1.0, -0.5, 0.0], [0.0, 2.0, 0.1]]))
        r = env.step(action_scale * rng.normal(size=(env.E, env.A)))
        d = env.diagnostics()
        row = {
            "obs": r.obs,
            "critic_obs": r.critic_obs,
            "done": r.done,
            "timeout": r.timeout,
            "fell": r.fell,
            "terminal_critic_obs": np.where(r.done[:, None], r.terminal_critic_obs, 0.0).astype(np.float32),
            "xi": r.window[:, -d["xi"].shape[1] :],
            **{f"term:{k}": v for k, v in r.reward_terms.items()},
        }
        if r.kin is not None:
            row["kin"] = r.kin
        for k, v in row.items():
            rec.setdefault(k, []).append(np.array(v))
    env.close()
    return {f"{prefix}/{k}": np.stack(v) for k, v in rec.items()}


def scenarios() -> dict[str, np.ndarray]:
    """{'<scenario>/<field>': [T, E, ...]} of two short rollouts.

    'train': DR, observation noise, a 2-step action delay, pushes every 0.1-0.2 s at curriculum level 0.7,
    episodes of 0.4 s (time-outs) and large actions (falls), kinematic features, a fixed-command reset and an
    evaluation push mid-rollout. 'eval': ``randomise=False`` with reset noise and yaw, pushes off by dv = 0."""
    train = G1Env(
        load_config(
            overrides=[
                "env.push_interval_s=[0.1, 0.2]",
                "env.episode_length_s=0.4",
                "env.curriculum=off",
                "env.action_delay_steps=2",
                "env.push_dv_z=0.3",
                'env.action_scale_mode="uniform"',  # as recorded (the default became "effort" in session 6)
            ]
        ),
        num_envs=3,
        seed=5,
        kinematic=True,
    )
    train.level = 0.7
    out = _run(train, STEPS, 4.0, "train", eval_calls=True)
    ev = G1Env(
        load_config(
            overrides=[
                "env.push_dv_start=0.0",
                "env.push_dv_end=0.0",
                "env.episode_length_s=0.2",
                "env.curriculum=off",
                'env.action_scale_mode="uniform"',
            ]
        ),
        num_envs=2,
        seed=6,
        randomise=False,
    )
    out |= _run(ev, 15, 0.5, "eval", eval_calls=False)
    return out


if __name__ == "__main__":
    arrays = scenarios()
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    table: dict[str, Any] = {"mujoco_version": np.array(mujoco.__version__), **arrays}
    np.savez_compressed(GOLDEN, **table)
    print(f"{GOLDEN}: {GOLDEN.stat().st_size / 1024:.0f} KiB, {len(arrays)} arrays")
    for k, v in arrays.items():
        if k.endswith(("/done", "/fell", "/timeout")):
            print(f"  {k}: {int(v.sum())}")
