"""PPO learns on the real MuJoCo G1 (issue 6 item 8): improvement, not completion.

One process, no network: ``ActorCore`` (batched G1 envs, common/env) and ``LearnerCore`` in synchronous mode
(lag 0, one actor): roll out with the current weights -> submit the chunk -> update -> load the new weights.
Method ``vanilla`` (no discriminator), fixed seeds.

Measured on *fresh evaluation rollouts* (its own env seed and sampling seed, the same for both policies; not on
training-batch statistics): the per-step velocity-tracking reward ``task/tracking_lin_vel``
= exp(-|v_xy,h - v_cmd|^2 / 0.25) of the policy after ITERS updates vs the initial policy's, under the command
v_x = 0.5 m/s. The policy is evaluated as the actors run it (sampled actions): the initial deterministic mean
action depends on the random init (it drifts at +0.08 m/s for one seed, -0.16 for another) while the sampled
policy's baseline is the same 0.32 for every seed.

Short horizon, easy task (config overrides): one forward command, no domain randomisation / pushes / action
delay, exact standing reset (with 0.05 rad joint noise the passive robot falls in ~1.5 s), small networks,
sigma_0 = e^-1, fixed lr 2e-3 for actor and critic, no KL early stop, entropy 0.01, fp32 (this test's setup
predates those options; the default config's schedule is tested below), curriculum off (the evaluation env
runs at level 1: noise on), r = tracking + termination (-10 on a
fall). In ~38k env steps PPO learns to lean and step forward in the commanded direction;
it does not yet walk stably (nearly every env falls within the 3 s evaluation, as the initial policy's do:
31-32 falls of 32 envs before, 31-39 after), so survival is not claimed; the "masked" tracking (no credit after
an env's first fall) shows the gain is not only from falling and respawning.

Observed (3 s x 32 envs evaluation, 50 updates of 32 envs x 24 steps; learner / actor seed 0, 1, 2, 3, 4):
  tracking         0.317 -> 0.527 | 0.322 -> 0.522 | 0.314 -> 0.490 | 0.319 -> 0.498 | 0.319 -> 0.460
                   gain >= +0.14, asserted +0.07
  masked tracking  gain +0.068 | +0.072 | +0.082 | +0.080 | +0.073, asserted +0.03
  mean v_x (m/s)   -0.08 -> 0.31 | 0.26 | 0.21 | 0.25 | 0.21, gain >= +0.27, asserted +0.12
(40 updates at lr 1e-3 gave tracking gains of only +0.07..+0.14 and a masked gain of +0.007 for seed 1.)
Session 19, 2 PPO epochs (pinned below), seeds 0, 1, 2: tracking 0.329 -> 0.469 | 0.332 -> 0.542 | 0.325 -> 0.514,
masked gain +0.041 | +0.064 | +0.096, v_x gain +0.30 | +0.31 | +0.29. At 1 epoch (the default since session 19)
and this test's *fixed* lr, an update takes half the gradient steps, and seeds 1 / 2 gain only +0.04 / +0.08
tracking (masked -0.015 / +0.008); the default's adaptive lr makes up for that (the second test: 6.7e-4 median).
Runtime ~40 s on the 2-core build machine when it is quiet (training 20-30 s), ~70 s under load.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from common.config import Config, load_config
from common.env.env import G1Env
from common.rl.networks import ActorPolicy
from services.actor.core import ActorCore
from services.learner.core import learner_for_task

SEED, EVAL_SEED = 0, 1000
E, T, ITERS = 32, 24, 50  # 768 env steps per update, 38 400 in all
EVAL_E, EVAL_T = 32, 150  # 3 s from fresh resets
COMMAND_VX = 0.5
TERM = "task/tracking_lin_vel"
ZEROED = (
    "tracking_ang_vel",
    "lin_vel_z",
    "ang_vel_xy",
    "orientation",
    "base_height",
    "torques",
    "joint_vel",
    "action_rate",
    "joint_limits",
    "feet_air_time",
    "feet_single_stance",
    "gait_contact",
    "feet_slip",
    "pose_deviation",
    "alive",
)
NO_DR = ("dr_friction", "dr_link_mass", "dr_payload", "dr_com_offset", "dr_kp", "dr_kd", "dr_motor_strength")


def _config(*extra: str) -> Config:
    return load_config(
        overrides=[
            "ppo.method=vanilla",
            "ppo.actor_hidden=[64, 64]",
            "ppo.critic_hidden=[64, 64]",
            "ppo.max_policy_lag=0",
            "ppo.init_log_std=-1.0",
            "ppo.schedule=fixed",
            "ppo.learning_rate=0.002",
            "ppo.critic_learning_rate=0.002",
            "ppo.kl_early_stop=0.0",
            "ppo.entropy_coef=0.01",
            "ppo.precision=fp32",
            "ppo.num_epochs=2",  # the margins are measured at 2 epochs with this fixed lr (see above)
            "env.curriculum=off",
            "env.command_curriculum=off",
            # the margins above were measured over 5 seeds with one 0.25 rad scale for every joint; the per-joint
            # effort scale (the default from session 6) is measured by the 30M run instead (docs/learner.md (i))
            'env.action_scale_mode="uniform"',
            # and so were they with one observation frame and no mirrored samples (main's defaults from session
            # 13, measured by results/adp-steps-seed0 and its vanilla twin)
            "env.obs_history=1",
            "ppo.symmetry_augment=false",
            "env.tracking_lin_vel=1.0",
            "env.episode_length_s=4.0",
            "env.reset_joint_noise=0.0",
            "env.action_delay_steps=0",
            "env.push_dv_start=0.0",
            "env.push_dv_end=0.0",
            *(f"env.{k}=0.0" for k in NO_DR + ZEROED),
            # the command grid the env samples from: forward walking at 0.5 m/s only
            *(f"dataset.{m}_commands=[]" for m in ("stand", "run", "turn", "lateral", "backward")),
            f"dataset.walk_commands=[[{COMMAND_VX}, 0.0, 0.0]]",
            *extra,
        ]
    )


@pytest.fixture()
def one_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as the services run; the machine has 2 shared cores
    yield
    torch.set_num_threads(before)


def evaluate(cfg: Config, weights: dict[str, Any]) -> dict[str, float]:
    """Sampled rollout of ``weights`` on fresh envs (same env and sampling seeds for every policy evaluated)."""
    policy = ActorPolicy.from_weights(
        weights, hidden=cfg.ppo.actor_hidden, activation=cfg.ppo.activation, obs_clip=cfg.ppo.obs_clip
    )
    env = G1Env(cfg, num_envs=EVAL_E, seed=EVAL_SEED)
    gen = torch.Generator().manual_seed(EVAL_SEED)
    obs, _ = env.reset()
    alive = np.ones(EVAL_E, dtype=bool)  # no fall yet since the evaluation started
    tracking, masked, vx, falls = 0.0, 0.0, 0.0, 0
    try:
        for _ in range(EVAL_T):
            actions, _ = policy.act(obs, gen)
            r = env.step(actions)
            tracking += float(r.reward_terms[TERM].mean())
            masked += float((r.reward_terms[TERM] * alive).mean())
            vx += float(env.diagnostics()["base_linvel_h"][:, 0].mean())  # before any reset of this step
            falls += int(r.fell.sum())
            alive &= ~r.fell
            obs = r.obs
    finally:
        env.close()
    return {"tracking": tracking / EVAL_T, "masked": masked / EVAL_T, "vx": vx / EVAL_T, "falls": float(falls)}


def test_ppo_improves_velocity_tracking_on_the_g1(one_thread: None) -> None:
    cfg = _config()
    assert cfg.env.tracking_lin_vel == 1.0  # the measured term is the raw exp kernel (set in _config)
    actor = ActorCore(cfg, "actor-learn", num_envs=E, seed=SEED)
    learner = learner_for_task(cfg, seed=SEED)
    try:
        w0 = learner.export_weights()
        before = evaluate(cfg, w0)
        actor.load_weights(w0)
        for i in range(ITERS):
            assert learner.submit(actor.rollout(T))  # lag 0: the chunk of the current version is accepted
            m = learner.update()
            assert m["learner/version"] == i + 1 and np.isfinite(m["ppo/surrogate"]) and np.isfinite(m["ppo/value"])
            assert actor.load_weights(learner.export_weights()) == i + 1
        after = evaluate(cfg, learner.export_weights())
    finally:
        actor.close()
    report = f"before {before}, after {after}"
    assert after["tracking"] > before["tracking"] + 0.07, report
    assert after["masked"] > before["masked"] + 0.03, report
    assert after["vx"] > before["vx"] + 0.12, report  # it moves the commanded way (v_cmd = +0.5 m/s)


def test_default_ppo_keeps_lr_off_its_floor_and_kl_near_target(one_thread: None) -> None:
    """The pathologies of issue 11 that a short run can show, on the default config (vanilla, every reward term,
    the adaptive schedule, sigma_0 = 0.5): the lr must not walk to lr_min (the old per-mini-batch rule took it from
    1e-3 to 2.6e-5 inside the first update), the update KL must sit near desired_kl, the critic must learn
    (explained variance), and the only-positive clip must not zero most steps (76-88 % before the alive term).

    Observed (seed 0, 40 updates of 64 envs x 24 steps): median lr 6.7e-4 at the default 1 epoch (3.0e-4 at 2,
    1.3e-4 at 5), median KL 0.014, explained variance of the last 10 updates 0.86 (0.9+ at 2), clipped fraction
    0.1-0.3."""
    cfg = load_config(overrides=["ppo.method=vanilla", "ppo.max_policy_lag=0"])
    actor = ActorCore(cfg, "actor-learn-default", num_envs=64, seed=SEED)
    learner = learner_for_task(cfg, seed=SEED)
    rows = []
    try:
        actor.load_weights(learner.export_weights())
        for _ in range(40):
            assert learner.submit(actor.rollout(cfg.env.rollout_steps))
            rows.append(learner.update())
            actor.load_weights(learner.export_weights())
    finally:
        actor.close()
    lr = float(np.median([r["ppo/learning_rate"] for r in rows]))
    kl = float(np.median([r["ppo/kl"] for r in rows]))
    ev = float(np.median([r["ppo/explained_variance"] for r in rows[-10:]]))
    clipped = float(np.median([r["reward/clipped_fraction"] for r in rows]))
    report = f"median lr {lr:.2e}, KL {kl:.4f}, EV(last 10) {ev:.2f}, clipped {clipped:.2f}"
    print(report)
    assert lr > 3 * cfg.ppo.lr_min, report
    assert 0.25 * cfg.ppo.desired_kl < kl < 2.0 * cfg.ppo.desired_kl, report
    assert ev > 0.5, report
    assert clipped < 0.5, report
