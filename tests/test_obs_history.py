"""env.obs_history: the policy sees the last H actor frames, newest first. The stacking rule by hand, the env's
stacked input against an unstacked env stepped with the same actions, resets, a second look at one step, the
mirror of a stacked input, and the sizes the learner, the actor and the export take from the config."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.env import observations, symmetry
from common.env.env import G1Env
from common.robot.names import joint_group
from services.actor.core import ActorCore
from services.learner.core import learner_for_task, policy_dims


def test_stack_frame_by_hand() -> None:
    hist = np.zeros((3, 2, 2), np.float32)
    f1 = np.array([[1, 1], [2, 2]], np.float32)
    h = observations.stack_frame(hist, f1, np.array([True, True]))  # both just reset: every slot holds f1
    assert h[:, 0].tolist() == [[1, 1]] * 3 and h[:, 1].tolist() == [[2, 2]] * 3
    f2 = np.array([[3, 3], [4, 4]], np.float32)
    h = observations.stack_frame(h, f2, np.array([False, True]))  # env 0 steps on, env 1 reset again
    assert h[:, 0].tolist() == [[3, 3], [1, 1], [1, 1]] and h[:, 1].tolist() == [[4, 4]] * 3
    f3 = np.array([[5, 5], [6, 6]], np.float32)
    h = observations.stack_frame(h, f3, np.array([False, False]))
    assert h[:, 0].tolist() == [[5, 5], [3, 3], [1, 1]] and h[:, 1].tolist() == [[6, 6], [4, 4], [4, 4]]
    again = observations.stack_frame(h, f2, np.array([False, False]), shift=False)  # the same step seen again
    assert again[:, 0].tolist() == [[3, 3], [3, 3], [1, 1]]
    flat = observations.flatten_history(h)  # [E, H D], newest first
    assert flat.tolist() == [[5, 5, 3, 3, 1, 1], [6, 6, 4, 4, 4, 4]]
    assert observations.policy_obs_dim(15, 3) == 3 * observations.actor_obs_dim(15)


def _env(history: int, envs: int = 4) -> G1Env:
    cfg = load_config(overrides=[f"env.obs_history={history}", "env.obs_noise=0.0", "run.seed=3"])
    return G1Env(cfg, num_envs=envs, seed=3)


def test_env_stacks_the_frames_an_unstacked_env_sees() -> None:
    """Same seed, same actions: the stacked env's frame k at step t is the unstacked env's obs at step t - k
    (clamped to the episode's first frame), and the physics does not depend on H."""
    one, three = _env(1), _env(3)
    try:
        D = one.obs_dim
        assert three.obs_dim == 3 * D
        o1, _ = one.reset()
        o3, _ = three.reset()
        seen = [o1]  # the unstacked env's observations since the last reset of env 0..E-1
        assert np.array_equal(o3, np.tile(o1, (1, 3)))  # a fresh episode: its first frame everywhere
        rng = np.random.default_rng(0)
        starts = np.zeros(one.E, np.int64)  # index into seen of each env's episode start
        resets = 0
        for t in range(1, 60):
            a = rng.normal(0.0, 1.5, (one.E, one.A))  # rough: some envs fall and restart
            r1, r3 = one.step(a), three.step(a)
            assert np.array_equal(r1.done, r3.done) and np.array_equal(r1.critic_obs, r3.critic_obs)
            seen.append(r1.obs)
            starts[r1.done] = t
            resets += int(r1.done.sum())
            for k in range(3):
                src = np.maximum(t - k, starts)
                want = np.stack([seen[s][e] for e, s in enumerate(src)])
                assert np.array_equal(r3.obs[:, k * D : (k + 1) * D], want), (t, k)
        assert resets > 0, "no env restarted: the reset path went untested"
    finally:
        one.close()
        three.close()


def test_observe_again_replaces_the_newest_frame_and_reset_envs_refills() -> None:
    env = _env(2, envs=2)
    try:
        D = env.obs_dim // 2
        env.reset()
        r = env.step(np.zeros((env.E, env.A)))
        again, _ = env.observe()  # no step in between: still two different frames, not the same one twice
        assert np.array_equal(again, r.obs)
        env.reset_envs(np.array([1]), commands=np.zeros((1, 3)))  # the eval / play path: reset, then observe
        o, _ = env.observe()
        assert np.array_equal(o[1, :D], o[1, D:])  # the restarted env: its first frame in both slots
        assert np.array_equal(o[0, D:], r.obs[0, D:]) and not np.array_equal(o[0, :D], o[0, D:])
    finally:
        env.close()


def test_mirror_of_a_stacked_input_is_the_stack_of_mirrored_frames() -> None:
    active = joint_group(load_config().env.active_joints)
    one = symmetry.PolicyMirror.for_joints(active)
    three = symmetry.PolicyMirror.for_joints(active, 3)
    D = one.obs.dim
    x = np.random.default_rng(1).normal(size=(5, 3 * D)).astype(np.float32)
    assert three.obs.dim == 3 * D
    want = np.concatenate([one.obs(x[:, k * D : (k + 1) * D]) for k in range(3)], axis=1)
    assert np.array_equal(three.obs(x), want)
    assert three.critic_obs.dim == one.critic_obs.dim  # the critic sees the current frame only


def test_sizes_follow_the_config_from_actor_to_learner() -> None:
    sets = ["env.obs_history=4", "ppo.actor_hidden=[32]", "ppo.critic_hidden=[32]", "ppo.method=vanilla"]
    cfg = load_config(overrides=[*sets, "ppo.symmetry_augment=true"])
    do, dc, a = policy_dims(cfg)
    assert do == 4 * observations.actor_obs_dim(a) and dc == observations.critic_obs_dim(a)
    core = ActorCore(cfg, "a0", num_envs=2, seed=0)
    learner = learner_for_task(cfg, seed=0)  # sized from the config, with the 4-frame mirror maps
    assert learner.dims == (do, dc, a) and learner.mirror is not None and learner.mirror.obs.dim == do
    assert core.load_weights(learner.export_weights()) >= 0
    body = core.rollout(3)
    assert body["obs"].shape == (3, 2, do) and learner.submit(body)
    with pytest.raises(ValueError, match="mirror"):  # augmentation without the maps is refused
        learner_for_task(cfg, mirror=False)
    with pytest.raises(ConfigError, match="obs_history"):
        load_config(overrides=["env.obs_history=0"])


def test_export_sidecar_describes_every_stacked_frame() -> None:
    from services.export.core import FORMAT_VERSION, description

    cfg = load_config(overrides=["env.obs_history=2"])
    a = len(joint_group(cfg.env.active_joints))
    D = observations.actor_obs_dim(a)
    desc = description(cfg, 2 * D, a, {})
    obs = desc["observation"]
    assert FORMAT_VERSION == 2 and obs["history"] == 2 and obs["frame_dim"] == D and obs["dim"] == 2 * D
    terms = {(t["name"], t["frame"]): (t["start"], t["stop"]) for t in obs["terms"]}
    assert terms[("gyro", 0)] == (0, 3) and terms[("gyro", 1)] == (D, D + 3)
    assert terms[("clock", 1)] == (2 * D - 2, 2 * D) and len(terms) == 2 * len(observations.actor_obs_layout(a))


def test_history_bounds_and_refill_without_an_observe() -> None:
    from common.config import MAX_ACTOR_FRAME

    assert MAX_ACTOR_FRAME == observations.actor_obs_dim(29)
    with pytest.raises(ConfigError, match="max_message_bytes"):  # 256 envs x 24 steps x 30 frames: > 48 MiB of obs
        load_config(overrides=["env.obs_history=30", "env.num_envs=256"])
    env = _env(2, envs=2)
    try:
        D = env.obs_dim // 2
        env.reset()
        env.step(np.zeros((env.E, env.A)))
        env.reset_envs(np.array([0]))  # reset, then step straight away: the old episode must not leak
        r = env.step(np.zeros((env.E, env.A)))
        assert not r.done[0]
        assert np.array_equal(r.obs[0, :D], r.obs[0, D:])  # its first observed frame in both slots
        assert not np.array_equal(r.obs[1, :D], r.obs[1, D:])  # the other env's history went on
    finally:
        env.close()
