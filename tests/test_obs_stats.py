"""Known observation statistics (common/env/obs_stats.py, ``ppo.obs_norm_known``, docs/learner.md (r)): the moments
against hand-computed values and a Monte-Carlo draw of the env's own command sampler, the normaliser's pins, and
a G1 learner fed by a real actor whose commands never turn: a later yaw-rate command is scaled, not clipped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import Config, load_config, to_toml
from common.env import commands, obs_stats, observations
from common.rl.networks import STD_FLOOR, RunningMeanStd
from services.actor.core import ActorCore
from services.learner.core import learner_for_task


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


def test_command_moments_match_the_env_sampler() -> None:
    """An independent computation: the env's own sampler, every mode active, 400k draws."""
    cfg = load_config()
    boxes = commands.command_boxes(cfg.dataset)
    z = cfg.env.command_zero_prob
    draws = commands.sample_commands(np.random.default_rng(0), 400_000, boxes, zero_prob=z, deadband=0.0)
    mean, var = obs_stats.command_moments(boxes, z)
    np.testing.assert_allclose(draws.mean(axis=0), mean, atol=4e-3)
    np.testing.assert_allclose(draws.var(axis=0), var, rtol=1e-2)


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
    if cfg.ppo.symmetry_augment:  # the mirror flips v_y and omega_z: their pinned means are 0
        assert actor.mean[1] == actor.mean[2] == 0.0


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
    if known:
        boxes = commands.command_boxes(cfg.dataset)
        boxes = np.concatenate([boxes, obs_stats.mirror_boxes(boxes)])  # symmetry augmentation is on
        std = np.sqrt(obs_stats.command_moments(boxes, cfg.env.command_zero_prob)[1][2])
        np.testing.assert_allclose(y, 0.5 / std, rtol=1e-6)
        assert 1.0 < y < 3.0
    else:  # the running std is 0: divided by the floor, the turn sits on the clip
        assert learner.obs_norm.std()[cmd + 2] == STD_FLOOR
        assert y == cfg.ppo.obs_clip


def test_a_checkpoint_of_running_statistics_resumes_with_the_known_ones(tmp_path: Path) -> None:
    old = learner_for_task(_cfg("ppo.obs_norm_known=false"), seed=0)
    rng = np.random.default_rng(0)
    old.obs_norm.update(rng.normal(0.0, 1.0, (100, old.dims[0])) * 0.0)  # every column constant 0
    state = old.state_dict()
    new = learner_for_task(_cfg(), seed=0)
    new.load_state_dict(state)
    actor, _ = new.known  # type: ignore[misc]
    np.testing.assert_allclose(new.obs_norm.var[actor.index], actor.var)
    published = RunningMeanStd.from_state(new.export_weights()["obs_norm"])
    np.testing.assert_allclose(published.var[actor.index], actor.var)


def test_a_resumed_run_keeps_running_statistics_when_its_config_predates_the_key(tmp_path: Path) -> None:
    cfg = load_config()
    text = "\n".join(ln for ln in to_toml(cfg).splitlines() if not ln.startswith("obs_norm_known"))
    (tmp_path / "config.toml").write_text(text)
    assert load_config(tmp_path / "config.toml", stored=True).ppo.obs_norm_known is False
    assert load_config(tmp_path / "config.toml").ppo.obs_norm_known is True  # a user's file: today's default
