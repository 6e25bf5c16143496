"""G1Env.step's stages and event terms, and the recorded rollout they must reproduce (tests/env_golden.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from env_golden import GOLDEN, scenarios

from common.config import EnvConfig, load_config
from common.env import dynamics, events, randomisation, rewards
from common.env.env import G1Env
from common.robot import names


def test_step_reproduces_the_recorded_rollout() -> None:
    """obs, critic obs, reward terms, dones, windows, kinematic features of tests/data/env_golden.npz come out the
    same: every float field within 1e-5 of max(1, its largest |value|) (MuJoCo 4.0.1 against 4.2.0 differ by 1.4e-6;
    a wrong index, sign or scale moves a field by far more), dones, falls and time-outs exactly."""
    ref = np.load(GOLDEN)
    got = scenarios()
    assert set(got) == set(ref.files) - {"mujoco_version"}
    for k, v in got.items():
        want = ref[k]
        assert v.shape == want.shape and v.dtype == want.dtype, k
        if v.dtype == np.bool_:
            np.testing.assert_array_equal(v, want, err_msg=k)
        else:
            scale = max(1.0, float(np.abs(want).max()))
            np.testing.assert_allclose(v, want, rtol=0.0, atol=1e-5 * scale, err_msg=k)


# ---------------------------------------------------------------------------------------------------------------
# Stages of G1Env.step

QUIET = [
    "env.reset_joint_noise=0.0",
    "env.reset_yaw=false",
    "env.push_dv_start=0.0",
    "env.push_dv_end=0.0",
    "env.obs_noise=0.0",
    "env.action_delay_steps=0",
]


def _env(*overrides: str, num_envs: int = 2, **kw: Any) -> G1Env:
    return G1Env(load_config(overrides=list(overrides)), num_envs=num_envs, **kw)


def test_actions_stage_clips_delays_and_targets() -> None:
    env = _env(*QUIET, randomise=False)
    env.hist = np.zeros((2, 2, env.A))  # a delay line of 2 (the config's delay is 0)
    env.dr.delay[:] = [0, 1]
    a1, a2 = np.full((2, env.A), 0.4), np.full((2, env.A), -20.0)
    env._actions(a1)
    a, target = env._actions(a2)
    np.testing.assert_array_equal(a, np.full((2, env.A), -env.cfg.env.action_clip))  # clipped to -10
    scale = env.action_scales  # [A] per driven joint (common/env/actions.py)
    # env 0 acts on this step's action, env 1 on the previous one; inactive joints hold the default pose
    np.testing.assert_array_equal(target[0, env.active], env.q_default[env.active] + scale * -10.0)
    np.testing.assert_array_equal(target[1, env.active], env.q_default[env.active] + scale * 0.4)
    inactive = np.setdiff1d(np.arange(29), env.active)
    np.testing.assert_array_equal(target[:, inactive], np.tile(env.q_default[inactive], (2, 1)))
    env.close()


def test_effort_action_scale_asks_the_same_share_of_every_motor_limit() -> None:
    """env.action_scale_mode = effort: q* = q_default + action_scale * tau_max / kp * a, per driven joint; by
    hand from the figures sheet: a hip pitch (tau_max 88, kp 75) moves 0.25 * 88 / 75 = 0.29333 rad per unit
    action, a knee (139, 75) 0.46333, an ankle (50, 20) 0.625, the waist roll (50, 75) 0.16667."""
    env = _env(*QUIET, 'env.action_scale_mode="effort"', randomise=False)
    a, target = env._actions(np.ones((2, env.A)))
    joints = [names.JOINT_NAMES[j] for j in env.active]
    by_hand = {
        "left_hip_pitch_joint": 0.25 * 88 / 75,
        "left_knee_joint": 0.25 * 139 / 75,
        "right_ankle_pitch_joint": 0.25 * 50 / 20,
        "right_ankle_roll_joint": 0.25 * 50 / 20,
        "waist_roll_joint": 0.25 * 50 / 75,
    }
    for name, s in by_hand.items():
        j = joints.index(name)
        assert target[0, env.active[j]] - env.q_default[env.active[j]] == pytest.approx(s, rel=1e-12)
    # at unit action the servo from rest asks kp * s = 0.25 tau_max of every driven motor
    kp = env.model0.actuator_gainprm[env.idx.actuator[env.active], 0]
    tau = env.model0.actuator_forcerange[env.idx.actuator[env.active], 1]
    np.testing.assert_allclose(kp * (target[0, env.active] - env.q_default[env.active]), 0.25 * tau, rtol=1e-12)
    env.close()


def test_physics_stage_equals_substeps_of_mj_step() -> None:
    """One control step = S mj_step calls on each env's own (randomised) model from its state, zero warm-start."""
    env = _env(num_envs=2, seed=4)
    state0 = env.state.copy()
    _, target = env._actions(np.random.default_rng(0).normal(size=(2, env.A)))
    sens = env._physics(target)
    assert env.episode_step.tolist() == [1, 1] and env.env_steps == 2
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    for e in range(2):
        m = env.models[e]
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, state0[e], full)
        d.ctrl[env.idx.actuator] = target[e]
        for _ in range(env.S):
            mujoco.mj_step(m, d)
        out = np.zeros(env.nstate)
        mujoco.mj_getState(m, d, out, full)
        np.testing.assert_allclose(env.state[e], out, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sens[e], d.sensordata, rtol=0, atol=1e-12)  # computed at the last substep's start
    env.close()


def _set_foot_fz(env: G1Env, side: int, fz: np.ndarray) -> None:
    """Floor-on-foot normal force [E, S] of one foot in the sensor record (sensor layout: found, fx, fy, fz)."""
    env.sens_out[:, :, env.sensors.foot_force[side].start + 3] = fz


def test_features_stage_on_a_hand_made_sensor_record() -> None:
    env = _env(*QUIET, randomise=False)
    k = env._frames()
    S, dt = env.S, env.dt
    env.sens_out[:] = 0.0
    _set_foot_fz(env, 0, np.tile(100.0 * np.arange(1, S + 1), (2, 1)))  # left: 100, 200, ..., 100 S N
    env.sens_out[:, -1, env.sensors.com_angmom] = [1.0, 2.0, 3.0]
    f = env._features(k, env.sens_out[:, -1])
    # just reset: the first substep stands in for the previous step's last one -> (100 + 100 + ... + 100 (S-1)) / S
    expected = (100.0 + 100.0 * np.arange(1, S).sum()) / S
    np.testing.assert_allclose(f.f_feet[:, 0, 2], expected)
    np.testing.assert_array_equal(f.contact, [[1.0, 0.0], [1.0, 0.0]])  # threshold 10 N
    z0, _ = dynamics.dynamics_frame(
        v_com_w=np.zeros((2, 3)),
        L_com_w=np.tile([1.0, 2.0, 3.0], (2, 1)),
        Ldot_w=np.zeros((2, 3)),
        f_feet_w=f.f_feet,
        contact=f.contact,
        yaw=k["yaw"],
        yaw_rate=k["yaw_rate"],
        command=env.commands.command,
        mass=env.mass,
        gravity=env.gravity,
    )
    np.testing.assert_array_equal(f.z, z0)  # L-dot := 0 on an episode's first step
    np.testing.assert_array_equal(f.window[:, -22:], f.xi)
    # next step: the previous step's last substep (100 S N) joins this step's first S-1 substeps (50 N each)
    _set_foot_fz(env, 0, np.full((2, S), 50.0))
    env.sens_out[:, -1, env.sensors.com_angmom] = [1.5, 2.0, 3.0]
    f2 = env._features(k, env.sens_out[:, -1])
    np.testing.assert_allclose(f2.f_feet[:, 0, 2], (100.0 * S + 50.0 * (S - 1)) / S)
    z1, _ = dynamics.dynamics_frame(
        v_com_w=np.zeros((2, 3)),
        L_com_w=np.tile([1.5, 2.0, 3.0], (2, 1)),
        Ldot_w=np.tile([0.5 / dt, 0.0, 0.0], (2, 1)),
        f_feet_w=f2.f_feet,
        contact=f2.contact,
        yaw=k["yaw"],
        yaw_rate=k["yaw_rate"],
        command=env.commands.command,
        mass=env.mass,
        gravity=env.gravity,
    )
    np.testing.assert_allclose(f2.z, z1, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(f2.window[:, -44:-22], f.xi)  # the window moved on by one frame
    env.close()


def test_terminations_stage_on_hand_values() -> None:
    env = _env(*QUIET, "env.episode_length_s=0.1", "env.curriculum=off", num_envs=3, randomise=False)  # 5 steps
    env.sens_out[:] = 0.0
    env.sens_out[1, 2, env.sensors.torso_contact] = 1.0  # a torso contact in one substep only
    env.episode_step[:] = [5, 1, 1]
    level = [0.0, 0.0, -1.0]
    k = {"base_pos": np.array([[0, 0, 0.76], [0, 0, 0.76], [0, 0, 0.29]]), "gravity_b": np.array([level] * 3)}
    t = env._terminations(k)
    np.testing.assert_array_equal(t.timeout, [True, False, False])
    np.testing.assert_array_equal(t.torso_contact, [False, True, False])
    np.testing.assert_array_equal(t.base_low, [False, False, True])
    np.testing.assert_array_equal(t.fell, [False, True, True])
    env.close()


def test_feet_timers_hand_worked_sequence() -> None:
    """One foot (the other stays down): air, touch-down, stance, lift-off, air, touch-down; dt = 0.02 s."""
    dt = 0.02
    air, stance, last = np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2), bool)
    rows = []
    for c in (False, True, True, False, False, True):
        now = np.array([[c, True]])
        t = rewards.advance_feet_timers(air, stance, last, now, dt)
        air, stance, last = t.air_time, t.stance_time, now
        rows.append((bool(t.first_contact[0, 0]), t.air_before[0, 0], t.air_time[0, 0], t.stance_time[0, 0]))
    expected = [
        (False, 0.02, 0.02, 0.0),
        (True, 0.04, 0.0, 0.02),
        (False, 0.02, 0.0, 0.04),
        (False, 0.02, 0.02, 0.0),
        (False, 0.04, 0.04, 0.0),
        (True, 0.06, 0.0, 0.02),
    ]
    for got, want in zip(rows, expected, strict=True):
        assert got[0] == want[0]
        np.testing.assert_allclose(got[1:], want[1:], atol=1e-15)
    np.testing.assert_allclose(stance[0, 1], 6 * dt)  # the foot that stayed down
    assert not t.first_contact[0, 1]


def test_rewards_stage_torques_and_timers() -> None:
    """The torque term uses each env's servo law clipped at its limit; the stage advances the env's timers."""
    env = _env(*QUIET, "env.torques=-1.0", num_envs=1, randomise=False)
    env.kp[:], env.kv[:], env.tau_max[:] = 100.0, 2.0, 5.0
    k = env._frames()
    k = {**k, "joint_pos": np.zeros((1, 29)), "joint_vel": np.full((1, 29), 1.0)}
    target = np.zeros((1, 29))
    target[0, :3] = [0.01, 0.1, -1.0]  # tau = 100 (q* - q) - 2 qdot = -1, 8 -> 5 (limit), -102 -> -5
    f = env._features(k, env.sens_out[:, -1])
    f = dataclasses.replace(f, contact=np.array([[1.0, 0.0]]))
    term = env._terminations(k)
    terms = env._rewards(k, f, term, np.zeros((1, env.A)), target, env.sens_out[:, -1])
    tau = np.r_[-1.0, 5.0, -5.0, np.full(26, -2.0)]
    assert terms["reg/torques"][0] == pytest.approx(-np.sum(tau**2))
    np.testing.assert_allclose(env.stance_time, [[env.dt, 0.0]])
    np.testing.assert_allclose(env.air_time, [[0.0, env.dt]])
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Event terms


def _step_parts(env: G1Env) -> tuple[dict[str, np.ndarray], Any, Any]:
    a, target = env._actions(np.zeros((env.E, env.A)))
    sens = env._physics(target)
    k = env._frames()
    return k, env._features(k, sens), env._terminations(k)


def test_record_stage_keeps_this_steps_quantities_before_resets() -> None:
    env = _env(*QUIET, num_envs=2, randomise=False)
    try:
        k, f, term = _step_parts(env)
        term = dataclasses.replace(term, fell=np.array([True, False]))
        env._record(k, f, term, kin=None)
        d = env.diagnostics()
        np.testing.assert_array_equal(d["base_height"], k["base_pos"][:, 2])
        np.testing.assert_array_equal(d["contact"], f.contact)
        np.testing.assert_array_equal(d["xi"], f.xi)
        assert d["fell"].tolist() == [True, False] and "kin" not in d
        env.commands.command[:] = 9.0  # a copy was recorded: later command changes do not reach it
        assert not np.any(d["command"] == 9.0)
    finally:
        env.close()


def test_events_stage_ticks_commands_and_push_ages() -> None:
    env = _env(*QUIET, "env.command_resample_s=[0.02, 0.02]", num_envs=3, randomise=False)
    try:
        before = env.commands.command.copy()
        age = env.pushes.steps_since.copy()
        env._events()  # a 1-step resample interval: every env draws a new command now
        assert not np.array_equal(env.commands.command, before)
        np.testing.assert_array_equal(env.pushes.steps_since, age + 1)
    finally:
        env.close()


def test_observe_and_reset_stage_resets_done_envs_and_keeps_their_terminal_obs() -> None:
    env = _env(*QUIET, num_envs=2, randomise=False)
    try:
        for _ in range(5):
            env.step(np.zeros((2, env.A)))
        k, f, _ = _step_parts(env)
        steps = env.episode_step.copy()
        obs, cobs, terminal = env._observe_and_reset(k, f, np.array([False, True]))
        assert env.episode_step[1] == 0 and env.episode_step[0] == steps[0]  # only the done env was reset
        np.testing.assert_array_equal(terminal[0], cobs[0])  # not done: terminal = the observation itself
        assert not np.array_equal(terminal[1], cobs[1])  # done: the pre-reset state is kept for the bootstrap
        fresh_obs, fresh_cobs = env.observe()
        np.testing.assert_array_equal(cobs[1], fresh_cobs[1])  # ... and the observation is the fresh episode's
        np.testing.assert_array_equal(obs[1], fresh_obs[1])
    finally:
        env.close()


def test_registry_modes_and_config_doc() -> None:
    assert list(events.EVENTS) == [
        "action_delay",
        "dr_friction",
        "dr_link_mass",
        "dr_payload",
        "dr_com_offset",
        "dr_kp",
        "dr_kd",
        "dr_motor_strength",
        "reset_joint_noise",
        "reset_yaw",
        "push",
    ]
    assert {t.mode for t in events.EVENTS.values()} == {"reset", "interval"}
    assert [n for n, t in events.EVENTS.items() if t.randomisation][0] == "action_delay"
    doc = next(f for f in dataclasses.fields(EnvConfig) if f.name == "events_off").metadata["doc"]
    for name in events.EVENTS:
        assert name in doc, name
    # old run directories' configs (no events_off key) load unchanged, every event on
    cfg = load_config(Path(__file__).resolve().parents[1] / "results" / "adp-noclock-seed0" / "config.toml")
    assert cfg.env.events_off == ()
    with pytest.raises(ValueError, match="unknown event.*'pushes'"):
        events.EventManager(load_config(overrides=["env.events_off=['pushes']"]).env, 2, 0.02)


def test_per_field_randomisation_draws_the_stream_of_sample_dr() -> None:
    """The randomisation terms draw field by field in sample_dr's order: the same numbers, so the same
    distributions, as the single draw they replace."""
    ec = load_config().env
    whole = randomisation.sample_dr(np.random.default_rng(3), 5, 31, ec, level=0.6)
    rng = np.random.default_rng(3)
    for field in randomisation.FIELD_KEYS:
        np.testing.assert_array_equal(randomisation.sample_field(rng, field, 5, 31, ec, 0.6), getattr(whole, field))


class _FakeEnv:
    def __init__(self, E: int) -> None:
        self.E, self.rng = E, np.random.default_rng(0)
        self.log: list[tuple[str, list[int]]] = []


def test_manager_runs_startup_once_reset_on_ids_and_intervals_on_schedule() -> None:
    def note(tag: str) -> events.EventFn:
        return lambda env, ids: env.log.append((tag, ids.tolist()))  # type: ignore[attr-defined]

    registry = {
        "s": events.EventTerm("s", "startup", note("s"), ""),
        "r": events.EventTerm("r", "reset", note("r"), ""),
        "i": events.EventTerm("i", "interval", note("i"), "", interval_key="push_interval_s"),
        "off": events.EventTerm("off", "reset", note("off"), ""),
    }
    ec = load_config(
        overrides=["env.push_interval_s=[0.04, 0.08]", 'env.push_curriculum="level"', "env.events_off=['off']"]
    ).env
    mgr = events.EventManager(ec, 3, 0.02, registry=registry)  # type: ignore[arg-type]
    env = _FakeEnv(3)
    assert mgr.names == ["s", "r", "i"] and not mgr.enabled("off")
    mgr.startup(env)  # type: ignore[arg-type]
    mgr.reset(env, np.array([0, 2]))  # type: ignore[arg-type]
    assert env.log == [("s", [0, 1, 2]), ("r", [0, 2])]
    mgr.rearm(env.rng, np.arange(3))
    clock = mgr.clocks["i"]
    due_at = clock.countdown.copy()  # 2..4 steps (0.04-0.08 s)
    assert set(due_at.tolist()) <= {2, 3, 4}
    env.log.clear()
    fired: dict[int, list[int]] = {}
    for step in range(1, 5):
        mgr.interval(env)  # type: ignore[arg-type]
        for tag, ids in env.log:
            assert tag == "i"
            fired.setdefault(step, []).extend(ids)
        env.log.clear()
    for e in range(3):  # each env fires exactly when its countdown runs out, then gets a new one (>= 2 steps)
        assert [s for s, ids in fired.items() if e in ids][0] == due_at[e]
    with pytest.raises(ValueError, match="push_interval_s"):
        events.IntervalClock(2, (0.0, 1.0), 0.02, "push_interval_s")


def test_push_event_fires_on_its_interval_and_can_be_switched_off() -> None:
    on = _env(
        *QUIET,
        "env.push_dv_start=1.0",
        "env.push_dv_end=1.0",
        "env.push_interval_s=[0.04, 0.04]",
        'env.push_curriculum="level"',
        randomise=False,
    )
    off = _env(
        *QUIET,
        "env.push_dv_start=1.0",
        "env.push_dv_end=1.0",
        "env.push_interval_s=[0.04, 0.04]",
        'env.push_curriculum="level"',
        "env.events_off=['push']",
        randomise=False,
    )
    assert "push" not in off.events.clocks
    zero = np.zeros((2, on.A))
    pushed = []
    for _ in range(6):
        on.step(zero)
        off.step(zero)
        pushed.append(bool(np.all(on.pushes.steps_since == 0)))
        assert np.all(off.pushes.last_dv == 0.0)
    assert pushed == [False, True, False, True, False, True]  # every 0.04 s / 0.02 s = 2 steps
    assert np.all(np.linalg.norm(on.pushes.last_dv[:, :2], axis=1) <= 1.0)
    # an evaluation push still works, and its age still counts, with the training pushes off
    off.push(np.array([0]), np.array([[0.5, 0.0, 0.0]]))
    off.step(zero)
    off.step(zero)
    assert off.pushes.steps_since[0] == 2 and off.pushes.last_dv[0, 0] == 0.5
    on.close()
    off.close()


def test_switched_off_randomisation_and_reset_terms_stay_nominal() -> None:
    env = _env(
        "env.events_off=['dr_friction', 'action_delay', 'reset_yaw']", "env.action_delay_steps=2", num_envs=3, seed=1
    )
    m0 = env.model0
    assert np.all(env.dr.friction == 1.0) and np.all(env.dr.delay == 0)
    for m in env.models:
        np.testing.assert_array_equal(m.geom_friction, m0.geom_friction)
    assert not np.all(env.dr.link_mass == 1.0)  # the others still randomise
    assert not np.array_equal(env.models[0].body_mass, m0.body_mass)
    settled = env.settled
    bq = env.idx.base_qpos
    np.testing.assert_array_equal(env.state[:, env.base_quat], np.tile(settled[bq + 3 : bq + 7], (3, 1)))  # no yaw
    assert not np.array_equal(env.state[:, env.joint_qpos], np.tile(settled[env.idx.qpos], (3, 1)))  # joint noise
    env.close()
    ev = _env(num_envs=1, randomise=False)  # evaluation: no randomisation term at all
    assert ev.events.names == ["reset_joint_noise", "reset_yaw", "push"] and not ev.events.writes_models
    ev.close()
