"""The batched G1 env: terminations, pushes, determinism, standing, time-outs, commands, rewards, randomisation."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from common.config import Config, ConfigError, load_config
from common.env import commands, frames, perturbations, randomisation, rewards, terminations
from common.env.env import G1Env
from common.robot import names

QUIET = [
    "env.reset_joint_noise=0.0",
    "env.reset_yaw=false",
    "env.push_dv_start=0.0",
    "env.push_dv_end=0.0",
    "env.obs_noise=0.0",
    "env.action_delay_steps=0",
]


def _cfg(*overrides: str) -> Config:
    return load_config(overrides=list(overrides))


@pytest.fixture(scope="module")
def quiet_env() -> G1Env:
    """Two envs at the settled standing pose, no randomisation, noise or pushes."""
    return G1Env(_cfg(*QUIET), num_envs=2, randomise=False)


# ---------------------------------------------------------------------------------------------------------------
# Terminations


def test_termination_conditions_on_arrays() -> None:
    g_level = [0.0, 0.0, -1.0]
    g_pitch = [0.81, 0.0, -0.587]  # |g_x| = 0.81 > 0.8 (pitch ~ 54 deg)
    g_roll = [0.0, -0.79, -0.613]  # |g_y| = 0.79 < 0.8: not yet
    t = terminations.terminations(
        torso_contact_count=np.array([0, 1, 0, 0, 0]),
        base_height=np.array([0.76, 0.76, 0.29, 0.76, 0.76]),
        gravity_b=np.array([g_level, g_level, g_level, g_pitch, g_roll]),
        episode_step=np.array([5, 5, 5, 5, 1000]),
        max_episode_steps=1000,
    )
    np.testing.assert_array_equal(t.torso_contact, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(t.base_low, [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(t.tilted, [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(t.fell, [0, 1, 1, 1, 0])
    np.testing.assert_array_equal(t.timeout, [0, 0, 0, 0, 1])  # last env: time-out, not a fall
    # a fall on the last step of an episode is a fall, not a time-out
    t2 = terminations.terminations(
        torso_contact_count=np.array([1]),
        base_height=np.array([0.76]),
        gravity_b=np.array([g_level]),
        episode_step=np.array([1000]),
        max_episode_steps=1000,
    )
    assert t2.fell[0] and not t2.timeout[0]


def _set_base(env: G1Env, e: int, *, z: float, quat: tuple[float, float, float, float]) -> None:
    st = env.state
    st[e, env.base_pos] = (0.0, 0.0, z)
    st[e, env.base_quat] = quat
    st[e, env.qvel_sl] = 0.0


def test_each_termination_fires_in_a_constructed_state_and_not_standing() -> None:
    env = G1Env(_cfg(*QUIET), num_envs=3, randomise=False)
    s45 = np.sin(np.deg2rad(60) / 2)
    # env 0: standing (settled); env 1: pitched 60 deg, high in the air (only the tilt fires);
    # env 2: lying face down, torso capsule (radius 0.09) just touching the floor: contact, base low, tilted
    _set_base(env, 1, z=2.0, quat=(np.cos(np.deg2rad(60) / 2), 0.0, s45, 0.0))
    _set_base(env, 2, z=0.08, quat=(np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0))
    env.step(np.zeros((3, env.A)))
    d = env.diagnostics()
    np.testing.assert_array_equal(d["fell"], [False, True, True])
    np.testing.assert_array_equal(d["tilted"], [False, True, True])
    np.testing.assert_array_equal(d["torso_contact"], [False, False, True])
    np.testing.assert_array_equal(d["base_low"], [False, False, True])
    assert not d["timeout"].any()


def test_time_out_is_told_apart_from_a_fall() -> None:
    # 0.1 / 0.02 = 5 steps; curriculum off: a survival curriculum needs curriculum_up_s <= episode_length_s
    env = G1Env(_cfg(*QUIET, "env.episode_length_s=0.1", "env.curriculum=off"), num_envs=2, randomise=False)
    out = [env.step(np.zeros((2, env.A))) for _ in range(5)]
    assert not any(o.done.any() for o in out[:4])
    assert out[4].timeout.all() and out[4].done.all() and not out[4].fell.any()
    assert np.all(env.episode_step == 0)  # auto-reset
    assert np.isfinite(out[4].terminal_critic_obs).all()


# ---------------------------------------------------------------------------------------------------------------
# Standing, pushes, determinism


def test_zero_actions_at_standing_stay_up_for_2_s(quiet_env: G1Env) -> None:
    quiet_env.reset()
    for _ in range(100):  # 100 * 0.02 s = 2 s
        r = quiet_env.step(np.zeros((2, quiet_env.A)))
        assert not r.done.any()
    d = quiet_env.diagnostics()
    assert np.all(d["base_height"] > 0.7)
    assert np.all(np.abs(d["roll"]) < 0.05) and np.all(np.abs(d["pitch"]) < 0.05)
    np.testing.assert_array_equal(d["contact"], np.ones((2, 2)))


def test_push_changes_base_velocity_by_dv(quiet_env: G1Env) -> None:
    env = quiet_env
    env.reset()
    env.step(np.zeros((2, env.A)))
    before = np.array(env.state[:, env.base_linvel])
    dv = np.array([[0.0, 3.0, 0.0], [-1.5, 0.5, 0.2]])
    env.push(np.array([0, 1]), dv)
    np.testing.assert_allclose(env.state[:, env.base_linvel] - before, dv, atol=1e-12)
    yaw = frames.yaw_of(env.state[:, env.base_quat])  # the direction is the push seen from each robot's heading
    np.testing.assert_array_equal(env.pushes.direction, perturbations.push_direction(dv, yaw))
    # independently: MuJoCo's own pelvis-site velocity and whole-robot CoM velocity change by dv too
    m, d = env.model0, mujoco.MjData(env.model0)
    lin = names.sensor_slice(m, names.Sensor.PELVIS_LINVEL)
    com = names.sensor_slice(m, names.Sensor.COM_LINVEL)
    for e in range(2):
        vals = []
        for v in (before[e], before[e] + dv[e]):
            d.qpos[:] = env.state[e, env.qpos_sl]
            d.qvel[:] = env.state[e, env.qvel_sl]
            d.qvel[env.idx.base_dof : env.idx.base_dof + 3] = v
            mujoco.mj_forward(m, d)
            vals.append((np.array(d.sensordata[lin]), np.array(d.sensordata[com])))
        np.testing.assert_allclose(vals[1][0] - vals[0][0], dv[e], atol=1e-9)
        np.testing.assert_allclose(vals[1][1] - vals[0][1], dv[e], atol=1e-9)
    assert env.pushes.steps_since[0] == 0


def test_same_seed_same_rollout() -> None:
    cfg = _cfg(
        "env.push_interval_s=[0.1, 0.2]", 'env.push_curriculum="level"'
    )  # randomisation, noise, delay and pushes all on

    def run(seed: int) -> list[np.ndarray]:
        env = G1Env(cfg, num_envs=3, seed=seed)
        rng = np.random.default_rng(7)
        out = []
        for _ in range(25):
            r = env.step(rng.normal(size=(3, env.A)))
            out += [r.obs, r.critic_obs, r.window, *r.reward_terms.values()]
        env.close()
        return out

    a, b, c = run(1), run(1), run(2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_rollout_threads_do_not_change_the_rollout() -> None:
    """env.nthread only spreads the envs over threads: 2 threads (what adp up picks for a lone actor on 2 cores),
    1 thread and the calling thread give bit-identical rollouts, randomisation and pushes on."""

    def run(nthread: int) -> list[np.ndarray]:
        env = G1Env(
            _cfg("env.push_interval_s=[0.1, 0.2]", 'env.push_curriculum="level"', f"env.nthread={nthread}"),
            num_envs=5,
            seed=4,
        )
        assert env.nthread == (1 if nthread < 0 else nthread)
        rng = np.random.default_rng(3)
        out = []
        for _ in range(20):
            r = env.step(rng.normal(size=(5, env.A)))
            out += [r.obs, r.critic_obs, r.window]
        env.close()
        return out

    ref = run(1)
    for n in (2, 0, -1):
        for x, y in zip(ref, run(n), strict=True):
            np.testing.assert_array_equal(x, y)


def test_shapes_and_fixed_commands() -> None:
    env = G1Env(_cfg(*QUIET), num_envs=2, randomise=False, kinematic=True)
    env.reset_envs(np.array([0, 1]), commands=np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.3]]))
    for _ in range(3):
        r = env.step(np.zeros((2, env.A)))
    H = env.cfg.env.obs_history  # frames stacked newest first (5 by default)
    assert r.obs.shape == (2, env.obs_dim) == (2, 84 * H) and r.critic_obs.shape == (2, env.critic_obs_dim)
    assert r.window.shape == (2, env.K * 22) and r.kin is not None and r.kin.shape == (2, 76)
    newest = r.obs[:, :84]
    np.testing.assert_allclose(newest[:, -5:-2], [[0.5, 0.0, 0.0], [0.0, 0.0, 0.3]], atol=1e-7)  # command, clock
    d = env.diagnostics()
    for key in ("base_linvel_h", "roll", "pitch", "base_angvel_b", "z", "kin"):
        assert np.isfinite(d[key]).all()
    # the AMP features are those of the kinematic reference (one definition, two code paths)
    from common.reference.kinematic import frame_features

    ref = frame_features(env.model0, env.state[:, env.qpos_sl], env.state[:, env.qvel_sl])
    np.testing.assert_allclose(d["kin"], ref, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------------
# Pure parts: commands, pushes, rewards, randomisation


def test_commands_from_the_dataset_grid_resampling_and_fixed() -> None:
    ds = SimpleNamespace(
        walk_commands=((0.3, 0.0, 0.0), (0.9, 0.15, 0.0)),
        turn_commands=((0.0, 0.0, -1.0), (0.5, 0.0, 1.0)),
        stand_commands=((0.0, 0.0, 0.0),),
        window=8,
    )
    boxes = commands.command_boxes(ds)  # modes in name order: stand, turn, walk
    np.testing.assert_array_equal(
        boxes, [[[0, 0], [0, 0], [0, 0]], [[0, 0.5], [0, 0], [-1, 1]], [[0.3, 0.9], [0, 0.15], [0, 0]]]
    )
    rng = np.random.default_rng(0)
    c = commands.sample_commands(rng, 3000, boxes, zero_prob=0.0, deadband=0.0)
    turning = c[:, 2] != 0.0
    assert np.all(c[turning, 1] == 0.0) and np.all(c[turning, 0] <= 0.5)  # only the turn box turns
    assert np.all(c[c[:, 1] > 0.0, 2] == 0.0)  # only the walk box steps sideways, without turning
    assert np.all(c[:, 1] >= 0.0) and np.all(np.abs(c[:, 2]) <= 1.0)
    assert 0.28 < np.mean(np.all(c == 0, axis=1)) < 0.39  # the stand mode: 1 of 3 modes
    full = commands.command_boxes(load_config().dataset)
    assert full.shape == (6, 3, 2) and full[:, 0, 1].max() == 2.4 and full[:, 0, 0].min() == -0.6
    st = commands.CommandState(3, boxes, interval_s=(0.04, 0.04), dt=0.02, zero_prob=0.0, deadband=0.0)
    st.resample(rng, np.arange(3))
    st.set(np.array([2]), np.array([[0.3, 0.1, 0.2]]))
    assert st.tick(rng).size == 0  # 0.04 s / 0.02 s = 2 steps
    np.testing.assert_array_equal(st.tick(rng), [0, 1])  # fixed env 2 is never resampled
    np.testing.assert_array_equal(st.command[2], [0.3, 0.1, 0.2])


def test_push_curriculum_and_sampling() -> None:
    # linear in the level: 0.5 + (3.0 - 0.5) * 0.25 = 1.125; a level beyond 1 is clipped to 1
    assert perturbations.curriculum_max_dv(0.25, dv_start=0.5, dv_end=3.0) == pytest.approx(1.125)
    assert perturbations.curriculum_max_dv(5.0, dv_start=0.5, dv_end=3.0) == 3.0
    assert perturbations.curriculum_max_dv(0.0, dv_start=0.0, dv_end=3.0) == 0.0
    dv = perturbations.sample_push(np.random.default_rng(0), 500, 2.0)
    assert np.all(np.linalg.norm(dv[:, :2], axis=1) <= 2.0) and np.all(dv[:, 2] == 0.0)


def _reward_inputs(**kw: np.ndarray) -> rewards.RewardInputs:
    E = 1
    base = dict(
        base_linvel_h=np.zeros((E, 3)),
        base_angvel_b=np.zeros((E, 3)),
        yaw_rate=np.zeros(E),
        gravity_b=np.array([[0.0, 0.0, -1.0]]),
        base_height=np.full(E, 0.76),
        command=np.zeros((E, 3)),
        torques=np.zeros((E, 29)),
        joint_vel=np.zeros((E, 29)),
        joint_pos=np.zeros((E, 29)),
        action=np.zeros((E, 15)),
        prev_action=np.zeros((E, 15)),
        soft_lower=np.full(29, -1.0),
        soft_upper=np.full(29, 1.0),
        pose_error=np.zeros((E, 5)),
        first_contact=np.zeros((E, 2), bool),
        air_time=np.zeros((E, 2)),
        swing_time=np.zeros((E, 2)),
        stance_time=np.zeros((E, 2)),
        contact=np.zeros((E, 2), bool),
        foot_vel_xy=np.zeros((E, 2, 2)),
        fell=np.zeros(E, bool),
        stance_expected=np.zeros((E, 2), bool),
        clock_on=np.ones(E, bool),
        foot_load=np.zeros((E, 2)),
    )
    base.update(kw)
    return rewards.RewardInputs(**base)


def test_reward_terms_hand_computed() -> None:
    p = rewards.RewardParams(tracking_sigma=0.25, base_height_target=0.76, feet_air_time_target=0.4)
    x = _reward_inputs(
        base_linvel_h=np.array([[0.5, 0.0, 0.1]]),
        command=np.array([[1.0, 0.0, 0.5]]),
        yaw_rate=np.array([0.0]),
        joint_pos=np.full((1, 29), 1.5),
        first_contact=np.array([[1, 0]]),
        air_time=np.array([[0.6, 0.0]]),
        contact=np.array([[1, 0]]),
        foot_vel_xy=np.array([[[0.3, 0.4], [9.0, 9.0]]]),
    )
    assert rewards.tracking_lin_vel(x, p)[0] == pytest.approx(np.exp(-1.0))  # exp(-0.5^2 / 0.25)
    assert rewards.tracking_ang_vel(x, p)[0] == pytest.approx(np.exp(-1.0))  # exp(-0.5^2 / 0.25)
    assert rewards.lin_vel_z(x, p)[0] == pytest.approx(0.01)  # 0.1^2
    assert rewards.joint_limits(x, p)[0] == pytest.approx(29 * 0.5)  # each 0.5 beyond +1
    assert rewards.feet_air_time(x, p)[0] == pytest.approx(0.2)  # (0.6 - 0.4) on the left touch-down
    assert rewards.feet_slip(x, p)[0] == pytest.approx(0.25)  # 0.3^2 + 0.4^2, right foot not in contact
    weights = {n: 0.0 for n in (*rewards.TASK_TERMS, *rewards.REG_TERMS)} | {"tracking_lin_vel": 2.0, "lin_vel_z": -1.0}
    terms = rewards.weighted_terms(x, p, weights)
    assert set(terms) == {"task/tracking_lin_vel", "reg/lin_vel_z"}
    assert terms["reg/lin_vel_z"][0] == pytest.approx(-0.01)


def test_tracking_terms_on_a_given_average_hand_computed() -> None:
    """With track_vel_xy / track_yaw_rate given, the kernels compare those with the command, not the instantaneous
    velocity (which the other terms still read)."""
    p = rewards.RewardParams(tracking_sigma=0.25, base_height_target=0.76, feet_air_time_target=0.4)
    x = _reward_inputs(
        base_linvel_h=np.array([[0.5, 0.0, 0.1]]),
        command=np.array([[1.0, 0.0, 0.5]]),
        yaw_rate=np.array([0.0]),
        track_vel_xy=np.array([[0.75, 0.25]]),
        track_yaw_rate=np.array([0.25]),
    )
    assert rewards.tracking_lin_vel(x, p)[0] == pytest.approx(np.exp(-0.5))  # (0.25^2 + 0.25^2) / 0.25
    assert rewards.tracking_ang_vel(x, p)[0] == pytest.approx(np.exp(-0.25))  # 0.25^2 / 0.25
    assert rewards.lin_vel_z(x, p)[0] == pytest.approx(0.01)  # still the instantaneous v_z


def test_env_tracking_terms_follow_the_velocity_average() -> None:
    """env.tracking_smooth_s = tau: each step's tracking terms are the kernels of an exponential average of the
    step's (v_x, v_y, omega_z), x_s <- x_s + (1 - exp(-dt / tau)) (x - x_s), restarted at a reset and at a command
    change; computed here from the env's own diagnostics, independently of the env's average. With 0 they are
    the kernels of the instantaneous velocity."""
    over = (*QUIET, "env.command_resample_s=[0.1,0.3]", "env.tracking_ang_vel=1.0", "env.tracking_lin_vel=2.0")
    rng = np.random.default_rng(0)
    for tau in (0.5, 0.0):
        cfg = _cfg(*over, f"env.tracking_smooth_s={tau}")
        env = G1Env(cfg, num_envs=4, seed=1, randomise=False)
        try:
            env.reset()
            alpha = 1.0 - np.exp(-env.dt / tau) if tau > 0 else 1.0
            avg, last_cmd, restart = None, None, np.ones(4, bool)
            changes = 0
            for _ in range(60):
                r = env.step(rng.normal(0.0, 0.5, (4, env.A)))
                d = env.diagnostics()
                x = np.concatenate([d["base_linvel_h"][:, :2], d["yaw_rate"][:, None]], axis=1)
                cmd = d["command"]
                if avg is None:
                    avg = x.copy()
                else:
                    fresh = restart | np.any(cmd != last_cmd, axis=1)
                    changes += int(np.any(cmd != last_cmd, axis=1).sum())
                    avg = np.where(fresh[:, None], x, avg + alpha * (x - avg))
                last_cmd, restart = cmd.copy(), r.done.copy()
                lin = 2.0 * np.exp(-np.sum((avg[:, :2] - cmd[:, :2]) ** 2, axis=1) / cfg.env.tracking_sigma)
                ang = np.exp(-((avg[:, 2] - cmd[:, 2]) ** 2) / cfg.env.tracking_sigma)
                np.testing.assert_allclose(r.reward_terms["task/tracking_lin_vel"], lin, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(r.reward_terms["task/tracking_ang_vel"], ang, rtol=1e-12, atol=1e-12)
            assert changes >= 8  # commands changed under way: the restarts were exercised
            if tau > 0:  # and the average is not the instantaneous velocity
                assert np.abs(avg - x).max() > 1e-3
        finally:
            env.close()
    with pytest.raises(ConfigError, match="tracking_smooth_s"):
        _cfg("env.tracking_smooth_s=-0.1")


def test_feet_single_stance_hand_computed() -> None:
    p = rewards.RewardParams(tracking_sigma=0.25, base_height_target=0.76, feet_air_time_target=0.4)
    walk = np.array([[0.5, 0.0, 0.0]] * 4)
    x = _reward_inputs(
        command=np.vstack([walk, np.zeros((1, 3))]),
        contact=np.array([[1, 0], [1, 0], [1, 1], [0, 0], [0, 1]], bool),
        stance_time=np.array([[0.30, 0.0], [0.90, 0.0], [0.5, 0.5], [0.0, 0.0], [0.0, 0.3]]),
        swing_time=np.array([[0.0, 0.12], [0.0, 0.70], [0.0, 0.0], [0.3, 0.3], [0.3, 0.0]]),
    )
    r = rewards.feet_single_stance(x, p)
    # single stance: min(0.30, 0.12) = 0.12; min(0.9, 0.7) = 0.7 capped at 0.4; double stance, flight: 0;
    # single stance but no motion commanded: 0
    np.testing.assert_allclose(r, [0.12, 0.4, 0.0, 0.0, 0.0])


def test_gait_contact_hand_computed() -> None:
    p = rewards.RewardParams(tracking_sigma=0.25, base_height_target=0.76, feet_air_time_target=0.4)
    walk = np.array([0.5, 0.0, 0.0])
    left_stance = [[True, False]] * 5 + [[True, True]]
    x = _reward_inputs(
        command=np.array([walk, walk, walk, walk, [0.0, 0.0, 0.0], walk]),
        contact=np.array([[1, 0], [1, 1], [0, 1], [1, 0], [1, 0], [1, 0]], bool),
        foot_load=np.array([[1.0, 0.0], [0.5, 0.5], [0.2, 0.8], [1.0, 0.0], [1.0, 0.0], [0.9, 0.1]]),
        stance_expected=np.array(left_stance, bool),
        clock_on=np.array([True, True, True, False, True, True]),
    )
    # stepping in time: (1 + 1) / 2; even load: (1 + (1 - 2)) / 2 = 0; wrong foot down: (-1 + clip(1 - 3.2)) / 2;
    # no clock: 0; nothing commanded: 0; double support wanted, right foot up: (1 - 1) / 2
    np.testing.assert_allclose(rewards.gait_contact(x, p), [1.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    half = _reward_inputs(
        command=np.array([walk]),
        contact=np.array([[1, 1]], bool),
        foot_load=np.array([[0.9, 0.1]]),
        stance_expected=np.array([[True, False]]),
    )
    assert rewards.gait_contact(half, p)[0] == pytest.approx((1.0 + 0.6) / 2)  # 1 - 4 * 0.1 on the swing foot
    # the speed gate: at a standing command the clock is scored once the base moves faster than the gate
    gated = dataclasses.replace(p, gait_speed_gate=0.3)
    pushed = _reward_inputs(
        command=np.zeros((3, 3)),
        base_linvel_h=np.array([[0.4, 0.0, 0.0], [0.0, -0.25, 0.0], [0.2, 0.25, 0.0]]),  # |v_xy| 0.4, 0.25, 0.32
        contact=np.array([[1, 0]] * 3, bool),
        foot_load=np.array([[1.0, 0.0]] * 3),
        stance_expected=np.array([[True, False]] * 3, bool),
    )
    np.testing.assert_allclose(rewards.gait_contact(pushed, gated), [1.0, 0.0, 1.0])  # stepping in time, above
    np.testing.assert_allclose(rewards.gait_contact(pushed, p), [0.0, 0.0, 0.0])  # off: a zero command scores 0
    # stepping in place (dataset.stand_steps): a zero command scores the clock whatever the speed
    at_rest = dataclasses.replace(p, gait_at_rest=True)
    np.testing.assert_allclose(rewards.gait_contact(pushed, at_rest), [1.0, 1.0, 1.0])
    still = dataclasses.replace(pushed, contact=np.ones((3, 2), bool), foot_load=np.full((3, 2), 0.5))
    np.testing.assert_allclose(rewards.gait_contact(still, at_rest), [0.0, 0.0, 0.0])  # (1 + clip(1 - 2)) / 2
    env = G1Env(load_config(None, ["env.gait_contact_speed=0.3", "dataset.stand_steps=false"]), num_envs=1, seed=0)
    try:
        assert env.reward_params.gait_speed_gate == 0.3  # the key reaches the term
        assert not env.reward_params.gait_at_rest
    finally:
        env.close()
    env = G1Env(load_config(None, ["dataset.stand_steps=true"]), num_envs=1, seed=0)
    try:
        assert env.reward_params.gait_at_rest  # one key for the references and the reward
    finally:
        env.close()
    for bad in ("-0.1", "nan"):
        with pytest.raises(ConfigError, match="gait_contact_speed"):
            load_config(None, [f"env.gait_contact_speed={bad}"])


def test_env_gait_clock_follows_the_walking_schedule() -> None:
    env = G1Env(_cfg("env.num_envs=2"), num_envs=2, seed=0, randomise=False)
    try:
        env.reset()
        period, duty = env.cfg.dataset.walk_gait
        np.testing.assert_allclose(env.clock(), [[0.0, 1.0]] * 2)  # phase 0 at reset
        steps = round(0.25 * period / env.dt)  # a quarter period
        for _ in range(steps):
            env.step(np.zeros((2, env.A)))
        phase = steps * env.dt / period
        np.testing.assert_allclose(env.clock()[0], [np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)])
        obs, _ = env.observe()
        frame = obs[:, : env.obs_dim // env.cfg.env.obs_history]  # the newest of the stacked frames
        np.testing.assert_allclose(frame[:, -2:], env.clock(), atol=1e-6)  # the last two of a frame
        # left stance for phase < duty, right half a period later: at 0.25 both (0.25 < 0.6, 0.75 >= 0.6 -> no)
        assert env.clock_stance().tolist() == [[True, False]] * 2
    finally:
        env.close()
    off = G1Env(_cfg("env.num_envs=1", "env.gait_clock=false"), num_envs=1, seed=0, randomise=False)
    try:
        assert not off.clock().any() and not off.clock_stance().any()
    finally:
        off.close()


def test_env_stance_and_swing_timers_follow_contacts() -> None:
    env = G1Env(_cfg("env.num_envs=2", "env.dr_friction=0"), num_envs=2, seed=0, randomise=False)
    try:
        env.reset()
        for _ in range(25):  # standing on both feet under zero actions
            env.step(np.zeros((2, env.A)))
        assert np.all(env.last["contact"] > 0.5)
        np.testing.assert_allclose(env.stance_time, 25 * env.dt, atol=3 * env.dt)  # down since the first steps
        assert np.all(env.air_time == 0.0)
    finally:
        env.close()


def test_domain_randomisation_zero_disables_and_applies() -> None:
    cfg = _cfg()
    env_cfg_off = _cfg(
        "env.dr_friction=0",
        "env.dr_link_mass=0",
        "env.dr_payload=0",
        "env.dr_com_offset=0",
        "env.dr_kp=0",
        "env.dr_kd=0",
        "env.dr_motor_strength=0",
        "env.action_delay_steps=0",
    ).env
    rng = np.random.default_rng(0)
    off = randomisation.sample_dr(rng, 4, 31, env_cfg_off)
    nominal = randomisation.DRParams.nominal(4, 31)
    for f in ("friction", "link_mass", "payload", "com_offset", "kp", "kd", "strength", "delay"):
        np.testing.assert_array_equal(getattr(off, f), getattr(nominal, f))
    env = G1Env(cfg, num_envs=2, seed=3)
    m0, m1 = env.model0, env.models[1]
    torso = env.idx.torso
    assert m1.body_mass[torso] != m0.body_mass[torso]
    assert abs(m1.body_mass.sum() - m0.body_mass.sum()) < 0.1 * m0.body_mass.sum() + 2.0
    np.testing.assert_allclose(m1.geom_friction[:, 0], m0.geom_friction[:, 0] * env.dr.friction[1])
    np.testing.assert_allclose(m1.body_subtreemass[env.idx.pelvis], m1.body_mass[1:].sum())  # mj_setConst ran
    assert m0.body_mass[torso] == env.model0.body_mass[torso]  # the nominal model is untouched


# ---------------------------------------------------------------------------------------------------------------
# The shared feature interface: a standing robot against the dataset's standing mode


def test_standing_robot_features_match_the_standing_reference(tmp_path: Path) -> None:
    """Tolerances (units of the feature interface): velocities 0.01 m/s, angular momentum 0.01 kg m^2/s and its
    rate 0.1 N m, normalised foot forces 0.01 (1 % of m g), contacts and command exact. (Measured: all within
    1.1e-4 -- the feet carry 0.4999 / 0.5001 m g.) The reference is the quiet stance (dataset.stand_steps =
    false; the default steps in place), solved alone."""
    from common.config import DatasetConfig
    from common.prior.features import XI_LAYOUT
    from common.reference.dataset import ReferenceDataset, build_dataset

    quiet = DatasetConfig(
        stand_steps=False,
        walk_commands=(),
        run_commands=(),
        turn_commands=(),
        lateral_commands=(),
        backward_commands=(),
    )
    build_dataset(quiet, tmp_path, quick=True, workers=1)
    ds = ReferenceDataset(str(tmp_path))
    stand = [e["name"] for e, _ in ds.iter_trajectories() if not np.any(e["command"])]
    assert stand, "the dataset has a standing mode"
    ref = ds.trajectory(stand[0])["xi"]  # [T, 22]
    env = G1Env(_cfg(*QUIET), num_envs=1, randomise=False)
    env.reset_envs(np.array([0]), commands=np.zeros((1, 3)))
    for _ in range(25):  # 0.5 s at the standing pose
        r = env.step(np.zeros((1, env.A)))
    xi = env.diagnostics()["xi"][0]
    assert r.window.shape[1] == ds.K * xi.shape[0] == ds.windows.shape[1]  # same interface
    tol = {
        "v_com_h": 0.01,
        "L_com_h": 0.01,
        "Ldot_xy_h": 0.1,
        "f_L_h": 0.01,
        "f_R_h": 0.01,
        "c_L": 0.0,
        "c_R": 0.0,
        "v_cmd": 0.0,
        "e": 0.01,
    }
    ref_mean = ref.mean(axis=0)
    for name, sl in XI_LAYOUT.items():
        np.testing.assert_allclose(xi[sl], ref_mean[sl], atol=tol[name] + 1e-9, err_msg=name)


def test_rollout_forces_are_divided_by_the_nominal_model_weight() -> None:
    """f / (m g) of the rollout features uses the nominal model's mass (the sum of its MuJoCo body masses, no DR
    payload), not dataset.mass; a dataset.mass more than 5 % off that mass is refused, naming the key."""
    from common.config import ConfigError, RobotConfig
    from common.prior.features import Z_LAYOUT
    from common.robot import mjcf

    independent = mujoco.MjModel.from_xml_string(mjcf.build_g1_xml(RobotConfig()))
    m = sum(float(independent.body(b).mass[0]) for b in range(independent.nbody))  # 33.341142 kg
    cfg = _cfg(*QUIET, "dataset.mass=32.0", "env.dr_payload=2.0", "env.dr_link_mass=0.1")  # 4 % off: accepted
    env = G1Env(cfg, num_envs=2, randomise=True)
    try:
        assert env.mass == pytest.approx(m, abs=1e-9) and env.gravity == pytest.approx(9.81)
        assert np.any(env.dr.payload != 0.0)  # randomised bodies, same divisor
        env.step(np.zeros((2, env.A)))
        d = env.diagnostics()
        f = d["foot_force_w"].sum(axis=1)  # [E, 3] N, world frame
        z = d["z"]
        f_feat = z[:, Z_LAYOUT["f_L_h"]] + z[:, Z_LAYOUT["f_R_h"]]  # [E, 3] heading frame: same norm
        np.testing.assert_allclose(np.linalg.norm(f_feat, axis=1), np.linalg.norm(f, axis=1) / (m * 9.81), rtol=1e-9)
    finally:
        env.close()
    with pytest.raises(ConfigError, match=r"'dataset.mass' \(30.0 kg\).*33.341 kg"):
        G1Env(_cfg(*QUIET, "dataset.mass=30.0"), num_envs=1, randomise=False)
    with pytest.raises(ConfigError, match="'dataset.gravity'"):
        G1Env(_cfg(*QUIET, "dataset.gravity=9.8"), num_envs=1, randomise=False)
