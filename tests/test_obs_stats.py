"""Known observation statistics (common/env/obs_stats.py, ``ppo.obs_norm_known``, docs/learner.md (r)): the moments
against hand-computed values and a Monte-Carlo draw of the env's own command sampler, the normaliser's pins, and
a G1 learner fed by a real actor whose commands never turn: a later yaw-rate command is scaled, not clipped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cli.common_opts import run_dir_config
from common.config import Config, load_config, to_toml
from common.env import commands, obs_stats, observations
from common.rl.networks import STD_FLOOR, RunningMeanStd, first_linear
from services.actor.core import ActorCore
from services.learner.core import LearnerCore, learner_for_task, task_mirror


def test_uniform_moments_by_hand() -> None:
    m1, m2 = obs_stats.uniform_moments(np.array([0.0, -1.0, -0.6]), np.array([1.0, 1.0, -0.2]))
    np.testing.assert_allclose(m1, [0.5, 0.0, -0.4])
    # (lo^2 + lo hi + hi^2) / 3: 1/3, (1 - 1 + 1)/3, (0.36 + 0.12 + 0.04)/3
    np.testing.assert_allclose(m2, [1.0 / 3.0, 1.0 / 3.0, 0.52 / 3.0])


def test_command_moments_by_hand() -> None:
    boxes = np.array(
        [
            [[0.0, 1.0], [0.0, 0.0], [-1.0, 1.0]],  # mode A
            [[-0.6, -0.2], [0.2, 0.4], [0.0, 0.0]],  # mode B
        ]
    )
    mean, var = obs_stats.command_moments(boxes, zero_prob=0.1)
    # v_x: E = 0.9 (0.5 - 0.4) / 2 = 0.045; E[x^2] = 0.9 (1/3 + 0.52/3) / 2 = 0.228; var = 0.228 - 0.045^2
    # v_y: E = 0.9 (0 + 0.3) / 2 = 0.135; E[x^2] = 0.9 (0 + (0.04 + 0.08 + 0.16)/3) / 2 = 0.042
    # omega: E = 0; E[x^2] = 0.9 (1/3 + 0) / 2 = 0.15
    np.testing.assert_allclose(mean, [0.045, 0.135, 0.0], atol=1e-12)
    np.testing.assert_allclose(var, [0.228 - 0.045**2, 0.042 - 0.135**2, 0.15], atol=1e-12)
    with pytest.raises(ValueError, match="zero_prob"):
        obs_stats.command_moments(boxes, zero_prob=1.5)


@pytest.mark.parametrize("zero_prob", [0.0, 0.2])
def test_command_moments_match_the_env_sampler(zero_prob: float) -> None:
    """An independent computation: the env's own sampler (with its deadband), every mode active, 400k draws."""
    cfg = load_config()
    boxes = commands.command_boxes(cfg.dataset)
    draws = commands.sample_commands(
        np.random.default_rng(0), 400_000, boxes, zero_prob=zero_prob, deadband=cfg.env.command_deadband
    )
    mean, var = obs_stats.command_moments(boxes, zero_prob)
    np.testing.assert_allclose(draws.mean(axis=0), mean, atol=4e-3)
    np.testing.assert_allclose(draws.var(axis=0), var, rtol=1.5e-2)


def test_default_command_std_by_hand() -> None:
    """Six modes at the defaults; omega_z is non-zero only in the turn mode, U(-1, 1): E[w^2] = (1/6)(1/3)."""
    cfg = load_config()
    assert cfg.env.command_zero_prob == 0.0 and len(commands.command_boxes(cfg.dataset)) == 6
    actor, _ = obs_stats.known_stats(cfg, 15)
    np.testing.assert_allclose(np.sqrt(actor.var[2]), np.sqrt(1.0 / 18.0))
    # v_x: walk U(0.3, 1.1), run U(1.5, 2.4), turn U(0, 0.5), backward U(-0.6, -0.2), stand and lateral 0
    m = (0.7 + 1.95 + 0.25 - 0.4) / 6.0
    np.testing.assert_allclose(actor.mean[0], m)


def test_mirror_boxes_negate_the_lateral_and_yaw_ranges() -> None:
    b = np.array([[[0.1, 0.5], [0.2, 0.4], [-0.3, 1.0]]])
    np.testing.assert_array_equal(obs_stats.mirror_boxes(b), [[[0.1, 0.5], [-0.4, -0.2], [-1.0, 0.3]]])


def test_dr_moments_are_those_of_the_uniform_ranges_and_constant_when_off() -> None:
    cfg = load_config(overrides=["env.dr_friction=0.3", "env.dr_payload=2.0", "env.dr_kp=0.1"])
    m, v = obs_stats.dr_moments(cfg, "friction")
    np.testing.assert_allclose([m[0], v[0]], [1.0, 0.09 / 3.0])  # U(0.7, 1.3)
    m, v = obs_stats.dr_moments(cfg, "payload")
    np.testing.assert_allclose([m[0], v[0]], [0.0, 4.0 / 3.0])  # U(-2, 2) kg
    off = load_config(overrides=['env.events_off=["dr_friction"]'])
    m, v = obs_stats.dr_moments(off, "friction")
    np.testing.assert_allclose([m[0], v[0]], [1.0, 0.0])


def test_known_stats_cover_every_history_frame_and_the_critic_physics() -> None:
    cfg = load_config(overrides=["env.obs_history=3"])
    a = 15
    actor, critic = obs_stats.known_stats(cfg, a)
    d = observations.actor_obs_dim(a)
    cmd = [s for n, s, _ in observations.actor_obs_layout(a) if n == "command"][0]
    assert actor.index.tolist() == [cmd + k * d + i for k in range(3) for i in range(3)]
    np.testing.assert_allclose(actor.mean[:3], actor.mean[3:6])
    assert critic.index[:3].tolist() == [cmd, cmd + 1, cmd + 2]
    off = d + 3 + 1 + 6 + 2  # base_linvel_b, base_height, foot_force_h, contact: then friction, payload, gains
    assert critic.index[3:].tolist() == [off, off + 1, off + 2, off + 3, off + 4]
    np.testing.assert_allclose(critic.mean[3:], [1.0, 0.0, 1.0, 1.0, 1.0])
    e = cfg.env
    np.testing.assert_allclose(
        critic.var[3:], np.square([e.dr_friction, e.dr_payload, e.dr_kp, e.dr_kd, e.dr_motor_strength]) / 3.0
    )


@pytest.mark.parametrize("augment", [True, False])
def test_pinned_statistics_commute_with_the_mirror_under_augmentation(augment: bool) -> None:
    """Turns one way only (an asymmetric command set): under augmentation the pinned law is that of the commands
    and their mirrors, so normalise(M x) == M normalise(x); without it the mean keeps the asymmetry."""
    cfg = load_config(
        overrides=[
            f"ppo.symmetry_augment={str(augment).lower()}",
            "ppo.obs_norm_known=true",
            "dataset.turn_commands=[[0.0, 0.0, 0.5], [0.0, 0.0, 1.0]]",
            "dataset.lateral_commands=[[0.0, 0.2, 0.0], [0.0, 0.4, 0.0]]",
        ]
    )
    learner = learner_for_task(cfg, seed=0)
    mirror = task_mirror(cfg)
    actor, _ = learner.known  # type: ignore[misc]
    if not augment:
        assert actor.mean[1] > 0.0 and actor.mean[2] > 0.0
        return
    assert actor.mean[1] == actor.mean[2] == 0.0
    x = np.random.default_rng(0).normal(0.0, 1.0, (64, learner.dims[0]))
    xc = np.random.default_rng(1).normal(0.0, 1.0, (64, learner.dims[1]))
    np.testing.assert_allclose(
        learner.obs_norm.normalize(mirror.obs(x)), mirror.obs(learner.obs_norm.normalize(x)), atol=1e-6
    )
    np.testing.assert_allclose(
        learner.critic_norm.normalize(mirror.critic_obs(xc)),
        mirror.critic_obs(learner.critic_norm.normalize(xc)),
        atol=1e-6,
    )


def test_pinned_columns_keep_their_statistics_through_updates_and_copies() -> None:
    norm = RunningMeanStd(3)
    norm.pin(np.array([2]), np.array([0.5]), np.array([0.25]))
    rng = np.random.default_rng(0)
    norm.update(rng.normal(3.0, 2.0, (1000, 3)))
    norm.update(np.zeros((500, 3)))  # the pinned column only ever sees zeros here
    assert norm.mean[2] == 0.5 and norm.var[2] == 0.25
    assert abs(norm.mean[0] - 2.0) < 0.2  # the running columns follow the data: 1000 at 3, 500 at 0
    c = norm.copy()
    c.update(np.ones((10, 3)) * 100.0)
    assert c.mean[2] == 0.5 and c.var[2] == 0.25
    assert RunningMeanStd.from_state(norm.state()).mean[2] == 0.5  # in the published state: no pins needed there
    np.testing.assert_allclose(norm.normalize(np.array([[0.0, 0.0, 1.5]]))[0, 2], 2.0)  # (1.5 - 0.5) / 0.5
    with pytest.raises(ValueError, match="distinct"):
        norm.pin(np.array([1, 1]), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="var"):
        norm.pin(np.array([1]), np.zeros(1), -np.ones(1))


def _cfg(*extra: str) -> Config:
    # the command curriculum's first modes only (stand, walk): omega_z is 0 in every chunk, as in a run before the
    # turn mode joins
    return load_config(
        overrides=[
            "env.num_envs=8",
            "env.rollout_steps=8",
            'ppo.method="vanilla"',
            "env.command_curriculum_hold=1000000",
            "env.command_modes_start=2",  # session 13's start (today's samples the turn mode too)
            *extra,
        ]
    )


@pytest.mark.parametrize("known", [True, False])
def test_a_yaw_command_unseen_in_training_is_scaled_not_clipped(known: bool) -> None:
    cfg = _cfg(f"ppo.obs_norm_known={str(known).lower()}", "ppo.num_threads=1")
    learner = learner_for_task(cfg, seed=0)
    actor = ActorCore(cfg, "known-stats", seed=0)
    try:
        actor.load_weights(learner.export_weights())
        chunk = actor.rollout(cfg.env.rollout_steps)
        assert learner.submit(chunk)
        learner.update()
    finally:
        actor.close()
    cmd = [s for n, s, _ in observations.actor_obs_layout(15) if n == "command"][0]
    assert np.all(np.asarray(chunk["obs"])[..., cmd + 2] == 0.0)  # no turn command was sampled
    obs = np.zeros((1, learner.dims[0]))
    obs[0, cmd + 2] = 0.5  # a 0.5 rad/s turn
    y = learner.obs_norm.normalize(obs)[0, cmd + 2]
    if known:  # omega_z's std at the defaults is sqrt(1/18) (test_default_command_std_by_hand)
        np.testing.assert_allclose(y, 0.5 / np.sqrt(1.0 / 18.0), rtol=1e-6)
    else:  # the running std is 0: divided by the floor, the turn sits on the clip
        assert learner.obs_norm.std()[cmd + 2] == STD_FLOOR
        assert y == cfg.ppo.obs_clip


def test_a_checkpoint_of_running_statistics_resumes_with_the_known_ones_as_the_same_function() -> None:
    """Resumed with pins, the checkpoint's first layers are refit: the policy mean and the value of a raw input are
    unchanged wherever neither normalisation clips (here: every input), and the pins are published."""
    old = learner_for_task(_cfg("ppo.obs_norm_known=false"), seed=0)
    rng = np.random.default_rng(0)
    old.obs_norm.update(rng.normal(0.3, 0.5, (400, old.dims[0])))  # running statistics unlike the pinned ones
    old.critic_norm.update(rng.normal(0.3, 0.5, (400, old.dims[1])))
    old.norm_history[old.version] = old.obs_norm.copy()
    new = learner_for_task(
        _cfg("ppo.obs_norm_known=true"), seed=1
    )  # other initial weights: all of it must come from the checkpoint
    new.load_state_dict(old.state_dict())
    actor, critic = new.known  # type: ignore[misc]
    np.testing.assert_allclose(new.obs_norm.var[actor.index], actor.var)
    np.testing.assert_allclose(new.critic_norm.mean[critic.index], critic.mean)
    published = RunningMeanStd.from_state(new.export_weights()["obs_norm"])
    np.testing.assert_allclose(published.var[actor.index], actor.var)
    x = rng.normal(0.3, 0.3, (32, old.dims[0]))
    x[:, actor.index] = rng.uniform(-0.3, 0.3, (32, actor.index.size))  # commands within both scales
    xc = rng.normal(0.3, 0.3, (32, old.dims[1]))
    xc[:, critic.index[:3]] = rng.uniform(-0.3, 0.3, (32, 3))  # the command
    xc[:, critic.index[3:]] = 1.0 + rng.uniform(-0.05, 0.05, (32, critic.index.size - 3))  # friction ... gains

    def outputs(core: LearnerCore) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            mu = core.actor(core.obs_norm.normalize_torch(torch.as_tensor(x, dtype=torch.float32)))
            v = core.critic(core.critic_norm.normalize_torch(torch.as_tensor(xc, dtype=torch.float32)))
        return mu.numpy(), v.numpy()

    assert np.abs(old.obs_norm.normalize(x)).max() < old.cfg.obs_clip
    assert np.abs(new.obs_norm.normalize(x)).max() < new.cfg.obs_clip
    assert np.abs(new.critic_norm.normalize(xc)).max() < new.cfg.obs_clip
    (mu0, v0), (mu1, v1) = outputs(old), outputs(new)
    np.testing.assert_allclose(mu1, mu0, atol=2e-5)
    np.testing.assert_allclose(v1, v0, atol=2e-5)
    assert not np.allclose(
        new.obs_norm.normalize(x)[:, actor.index], old.obs_norm.normalize(x)[:, actor.index]
    )  # the inputs did change


def test_refit_keeps_the_init_weights_of_an_input_that_never_varied() -> None:
    """The yaw-rate command of a run before the turn mode: running var 0. Its column is not scaled by
    s' / 1e-2 (23.6x random weights); the output where the input sits at its old mean is unchanged."""
    old = learner_for_task(_cfg("ppo.obs_norm_known=false"), seed=0)
    actor, _ = learner_for_task(_cfg("ppo.obs_norm_known=true"), seed=0).known  # type: ignore[misc]
    w_col = actor.index[2]  # omega_z of the newest frame
    data = np.random.default_rng(0).normal(0.3, 0.5, (400, old.dims[0]))
    rng = np.random.default_rng(1)
    data[:, actor.index[0::3]] = rng.uniform(0.0, 0.5, (400, actor.index.size // 3))  # walking forward,
    data[:, actor.index[1::3]] = rng.uniform(-0.15, 0.15, (400, actor.index.size // 3))  # a little sideways,
    data[:, actor.index[2::3]] = 0.0  # never a turn command
    old.obs_norm.update(data)
    old.norm_history[old.version] = old.obs_norm.copy()
    assert old.obs_norm.var[w_col] == 0.0
    w_before = first_linear(old.actor.mean_net).weight[:, w_col].detach().clone()
    new = learner_for_task(_cfg("ppo.obs_norm_known=true"), seed=1)
    new.load_state_dict(old.state_dict())
    torch.testing.assert_close(first_linear(new.actor.mean_net).weight[:, w_col], w_before)
    x = data[:8].copy()
    with torch.no_grad():
        h0 = first_linear(old.actor.mean_net)(
            old.actor.net_input(old.obs_norm.normalize_torch(torch.as_tensor(x, dtype=torch.float32)))
        )
        h1 = first_linear(new.actor.mean_net)(
            new.actor.net_input(new.obs_norm.normalize_torch(torch.as_tensor(x, dtype=torch.float32)))
        )
    torch.testing.assert_close(h1, h0, atol=2e-5, rtol=0.0)


def test_a_run_directory_config_is_read_as_stored(tmp_path: Path) -> None:
    """A key the run's config.toml predates takes the value it ran with (adp up --resume, eval progress, curves);
    a user's partial file takes today's default; a --set wins over both."""
    cfg = load_config()
    assert cfg.ppo.symmetry_augment is True  # today's default; before session 13 there was no such key
    text = "\n".join(ln for ln in to_toml(cfg).splitlines() if not ln.startswith("symmetry_augment"))
    (tmp_path / "config.toml").write_text(text)
    assert load_config(tmp_path / "config.toml", stored=True).ppo.symmetry_augment is False
    assert load_config(tmp_path / "config.toml").ppo.symmetry_augment is True
    assert run_dir_config(tmp_path, []).ppo.symmetry_augment is False  # what adp up --resume reads
    assert run_dir_config(tmp_path, []).discriminator.symmetry_augment is False
    assert run_dir_config(tmp_path, ["ppo.symmetry_augment=true"]).ppo.symmetry_augment is True
