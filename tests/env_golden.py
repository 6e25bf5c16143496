"""A short recorded G1Env rollout with every perturbation on: the numerical regression guard of the env's step.

``tests/data/env_golden.npz`` holds what ``scenarios()`` produced; tests/test_env_stages.py replays it and asks
for agreement to 1e-5 of each field's scale, with dones, falls and time-outs exact. It runs everywhere: the
physics of the recording is free of constraints (``mjDSBL_CONSTRAINT``: no contacts, joint limits or friction
loss), so the rollout is a smooth function of its inputs. Measured (session 8): a 1e-13 relative change of the
initial qpos moves no field by more than 3e-13 of its scale, and MuJoCo 4.0.1 against 4.2.0 differ by at most
1.4e-6 (the settled standing pose, solved with contacts, differs by 4e-7). With constraints on, the same change
moved the fields by 2e-3 (friction loss and joint limits alone) to 0.3 (contacts): the Newton solve stops on a
tolerance, so its result jumps with its iteration count, and the recording before this one (contacts on,
compared bit for bit) failed on an AVX2 EPYC with the MuJoCo version it was recorded with. Contacts, foot
forces and the contact rewards are checked stage by stage on hand-made sensor records (test_env_stages.py) and
against MuJoCo's own contact forces (test_dynamics.py).

What still moves with the constraints off: the actions stage (clip, 2-step delay, targets), 4 substeps of PD
servos under implicitfast, every DR field of the model (mass, inertia, CoM, payload, gains, motor strength),
observation noise, interval pushes with a vertical part, falls (the robot drops through the floor: base too
low), time-outs, resets with joint noise and yaw, kinematic features and feature windows.
Re-record (only for an intended change of the numbers):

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
            env.push(np.array([1, 2]), np.array([[1.0, -0.5, 0.0], [0.0, 2.0, -2.0]]))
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


def without_constraints(env: G1Env) -> G1Env:
    """Switch off every constraint of the env's physics (contacts, joint limits, friction loss): a smooth rollout."""
    for m in (env.model0, *env.models):
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return env


# The defaults the record was made under, where main's defaults have changed since (session 13, docs/learner.md
# (q)): the record stays a check of the same physics and pipeline.
RECORDED_WITH = (
    'env.push_curriculum="level"',
    "env.push_dv_start=0.0",
    "env.push_success_up=0.8",
    "env.push_success_down=0.6",
    "env.obs_history=1",
    "dataset.stand_steps=false",
)


def scenarios() -> dict[str, np.ndarray]:
    """{'<scenario>/<field>': [T, E, ...]} of two short rollouts, both without constraints.

    'train': DR, observation noise, a 2-step action delay, pushes every 0.1-0.2 s with a vertical part at
    curriculum level 0.7, episodes of 0.3 s (time-outs), a downward evaluation push that drops env 2 below the fall
    height, kinematic features, a fixed-command reset and an evaluation push mid-rollout. 'eval':
    ``randomise=False`` with reset noise and yaw, pushes off by dv = 0, a free fall (falls)."""
    train = G1Env(
        load_config(
            overrides=[
                *RECORDED_WITH,
                "env.push_interval_s=[0.1, 0.2]",
                "env.episode_length_s=0.3",
                "env.curriculum=off",
                "env.action_delay_steps=2",
                "env.push_dv_z=0.3",
            ]
        ),
        num_envs=3,
        seed=5,
        kinematic=True,
    )
    train.level = 0.7
    out = _run(without_constraints(train), STEPS, 1.0, "train", eval_calls=True)
    ev = G1Env(
        load_config(overrides=[*RECORDED_WITH, "env.push_dv_start=0.0", "env.push_dv_end=0.0", "env.curriculum=off"]),
        num_envs=2,
        seed=6,
        randomise=False,
    )
    out |= _run(without_constraints(ev), 20, 0.5, "eval", eval_calls=False)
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
