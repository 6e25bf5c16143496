"""The left-right mirror (common/env/symmetry.py): hand-computed entries, the joint rule against the compiled
model's axes, and physics: a state and its mirror simulated side by side (bare MuJoCo, then the whole env with
its observations and feature windows) stay each other's mirror."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from common.config import load_config
from common.env import observations, symmetry
from common.env.env import G1Env
from common.prior import features
from common.robot import model as robot_model
from common.robot import names

R = np.diag([1.0, -1.0, 1.0])  # the reflection y -> -y
LEGS_WAIST = names.JOINT_GROUPS["legs_waist"]


def test_every_map_is_an_involution_of_the_right_size() -> None:
    A = len(LEGS_WAIST)
    maps = {
        "actor": (symmetry.actor_obs(LEGS_WAIST), observations.actor_obs_dim(A)),
        "critic": (symmetry.critic_obs(LEGS_WAIST), observations.critic_obs_dim(A)),
        "window": (symmetry.window(8 * features.XI_DIM), 8 * features.XI_DIM),
        "amp": (symmetry.window(2 * features.KIN_DIM, kinematic=True), 2 * features.KIN_DIM),
        "actions": (symmetry.joints(LEGS_WAIST), A),
    }
    for name, (m, dim) in maps.items():
        assert m.dim == dim, name
        assert m.is_involution(), name
        x = np.random.default_rng(0).normal(size=(4, dim))
        np.testing.assert_array_equal(m(m(x)), x)
        assert not np.allclose(m(x), x), name  # not the identity
    with pytest.raises(ValueError, match="partners"):
        symmetry.joints(names.LEG_JOINTS[:6])  # left leg only
    with pytest.raises(ValueError, match="whole number"):
        symmetry.window(8 * features.XI_DIM + 1)


def test_hand_computed_entries() -> None:
    A = len(LEGS_WAIST)
    lay = {n: slice(a, b) for n, a, b in observations.actor_obs_layout(A)}
    o = np.zeros(observations.actor_obs_dim(A))
    o[lay["gyro"]] = (1.0, 2.0, 3.0)
    o[lay["gravity"]] = (0.1, 0.2, -0.97)
    j = lay["joint_pos"].start
    o[j + names.JOINT_NAMES.index("left_hip_roll_joint")] = 0.1
    o[j + names.JOINT_NAMES.index("left_knee_joint")] = 0.4
    o[j + names.JOINT_NAMES.index("waist_yaw_joint")] = 0.3
    o[j + names.JOINT_NAMES.index("waist_pitch_joint")] = 0.2
    o[lay["prev_action"].start + LEGS_WAIST.index("right_hip_yaw_joint")] = 0.5
    o[lay["command"]] = (0.5, 0.2, 0.3)
    o[lay["clock"]] = (0.6, 0.8)
    m = symmetry.actor_obs(LEGS_WAIST)(o)
    np.testing.assert_allclose(m[lay["gyro"]], (-1.0, 2.0, -3.0))
    np.testing.assert_allclose(m[lay["gravity"]], (0.1, -0.2, -0.97))
    assert m[j + names.JOINT_NAMES.index("right_hip_roll_joint")] == -0.1
    assert m[j + names.JOINT_NAMES.index("right_knee_joint")] == 0.4
    assert m[j + names.JOINT_NAMES.index("left_knee_joint")] == 0.0
    assert m[j + names.JOINT_NAMES.index("waist_yaw_joint")] == -0.3
    assert m[j + names.JOINT_NAMES.index("waist_pitch_joint")] == 0.2
    assert m[lay["prev_action"].start + LEGS_WAIST.index("left_hip_yaw_joint")] == -0.5
    np.testing.assert_allclose(m[lay["command"]], (0.5, -0.2, -0.3))
    np.testing.assert_allclose(m[lay["clock"]], (-0.6, -0.8))
    # one step of the dynamics feature: L foot force (0.1, 0.2, 0.7) becomes R's (0.1, -0.2, 0.7); L_com axial
    z = np.zeros(features.XI_DIM)
    L = features.XI_LAYOUT
    z[L["f_L_h"]] = (0.1, 0.2, 0.7)
    z[L["c_L"]] = 1.0
    z[L["L_com_h"]] = (1.0, 2.0, 3.0)
    z[L["Ldot_xy_h"]] = (4.0, 5.0)
    z[L["v_com_h"]] = (0.5, 0.1, 0.0)
    z[L["e"]] = (0.1, 0.2, 0.3)
    mz = symmetry.window(features.XI_DIM)(z)
    np.testing.assert_allclose(mz[L["f_R_h"]], (0.1, -0.2, 0.7))
    np.testing.assert_allclose(mz[L["f_L_h"]], 0.0)
    assert mz[L["c_R"]][0] == 1.0 and mz[L["c_L"]][0] == 0.0
    np.testing.assert_allclose(mz[L["L_com_h"]], (-1.0, 2.0, -3.0))
    np.testing.assert_allclose(mz[L["Ldot_xy_h"]], (-4.0, 5.0))
    np.testing.assert_allclose(mz[L["v_com_h"]], (0.5, -0.1, 0.0))
    np.testing.assert_allclose(mz[L["e"]], (0.1, -0.2, -0.3))


@pytest.fixture(scope="module")
def g1() -> mujoco.MjModel:
    return robot_model.load_model(load_config().robot)


def _symmetrised(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy whose right-side (and centre) inertias are exactly the left's mirrors: the figures sheet's G1 is
    mirror-symmetric to < 0.7 mm in link CoMs (torso, waist), 10 um in the shoulder frames and 1e-5 kg m^2 in
    inertias (knees), which the
    bare-physics test would otherwise see."""
    out = copy.copy(m)
    for name in names.BODY_NAMES:
        i, k = names.body_id(m, name), names.body_id(m, symmetry.partner(name))
        if name.startswith("right_"):
            continue
        if i == k:  # a centre body: its CoM on the plane
            out.body_ipos[i, 1] = 0.0
            w, x, y, z = m.body_iquat[i]
            out.body_iquat[i] = np.array([w, 0.0, y, 0.0]) / np.linalg.norm([w, y])
            continue
        out.body_pos[k] = R @ m.body_pos[i]
        w, x, y, z = m.body_quat[i]
        out.body_quat[k] = (w, -x, y, -z)
        out.body_ipos[k] = R @ m.body_ipos[i]
        w, x, y, z = m.body_iquat[i]
        out.body_iquat[k] = (w, -x, y, -z)
        out.body_inertia[k] = m.body_inertia[i]
        out.body_mass[k] = m.body_mass[i]
    return out


def test_joint_rule_matches_the_model_axes_and_the_model_is_mirror_symmetric(g1: mujoco.MjModel) -> None:
    """A hinge's mirror partner turns about -R a (R conjugates a rotation about a into one about det(R) R a);
    the rule's sign says whether the partner's own axis is that or its opposite. Bodies pair up mirrored."""
    d = mujoco.MjData(g1)
    mujoco.mj_forward(g1, d)  # qpos0: every hinge at 0
    for j in names.JOINT_NAMES:
        a = d.xaxis[names.joint_id(g1, j)]
        b = d.xaxis[names.joint_id(g1, symmetry.partner(j))]
        assert float(b @ (-R @ a)) * symmetry.joint_sign(j) == pytest.approx(1.0, abs=1e-6), j
    for name in names.BODY_NAMES:
        i, k = names.body_id(g1, name), names.body_id(g1, symmetry.partner(name))
        np.testing.assert_allclose(d.xpos[k], R @ d.xpos[i], atol=1e-4, err_msg=name)  # frames to 0.1 mm
        assert g1.body_mass[k] == pytest.approx(g1.body_mass[i]), name
        np.testing.assert_allclose(d.xipos[k], R @ d.xipos[i], atol=1e-3, err_msg=name)  # CoMs to < 1 mm
        np.testing.assert_allclose(g1.body_inertia[k], g1.body_inertia[i], atol=1e-5, err_msg=name)


def _mirror_qpos(m: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    idx = names.RobotIndex.from_model(m)
    out = qpos.copy()
    b = idx.base_qpos
    out[b : b + 3] = R @ qpos[b : b + 3]
    w, x, y, z = qpos[b + 3 : b + 7]
    out[b + 3 : b + 7] = (w, -x, y, -z)  # R rot(q) R
    out[idx.qpos] = symmetry.ALL_JOINTS(qpos[idx.qpos])
    return out


def _mirror_qvel(m: mujoco.MjModel, qvel: np.ndarray) -> np.ndarray:
    idx = names.RobotIndex.from_model(m)
    out = qvel.copy()
    b = idx.base_dof
    out[b : b + 3] = R @ qvel[b : b + 3]  # linear, world
    out[b + 3 : b + 6] = -R @ qvel[b + 3 : b + 6]  # angular, body frame: axial
    out[idx.dof] = symmetry.ALL_JOINTS(qvel[idx.dof])
    return out


def test_mirrored_state_and_controls_give_the_mirrored_motion(g1: mujoco.MjModel) -> None:
    """Bare MuJoCo: a random state in the air and its mirror, random servo targets and their mirrors, 0.5 s."""
    g1 = _symmetrised(g1)
    rng = np.random.default_rng(1)
    idx = names.RobotIndex.from_model(g1)
    a, b = mujoco.MjData(g1), mujoco.MjData(g1)
    a.qpos[:] = g1.qpos0
    a.qpos[idx.base_qpos + 2] = 3.0  # clear of the floor for the whole 0.5 s
    quat = rng.normal(size=4) * np.array([1.0, 0.1, 0.1, 0.1]) + np.array([3.0, 0.0, 0.0, 0.0])
    a.qpos[idx.base_qpos + 3 : idx.base_qpos + 7] = quat / np.linalg.norm(quat)
    a.qpos[idx.qpos] = rng.uniform(-0.2, 0.2, 29)
    a.qvel[:] = rng.normal(scale=0.5, size=g1.nv)
    b.qpos[:] = _mirror_qpos(g1, a.qpos)
    b.qvel[:] = _mirror_qvel(g1, a.qvel)
    for _ in range(100):
        u = rng.uniform(-0.3, 0.3, 29)
        a.ctrl[idx.actuator] = u
        b.ctrl[idx.actuator] = symmetry.ALL_JOINTS(u)
        mujoco.mj_step(g1, a)
        mujoco.mj_step(g1, b)
    assert np.abs(a.qvel[idx.dof]).max() > 0.1  # it moved
    np.testing.assert_allclose(b.qpos, _mirror_qpos(g1, a.qpos), atol=1e-7)
    np.testing.assert_allclose(b.qvel, _mirror_qvel(g1, a.qvel), atol=1e-6)


def test_env_observations_and_windows_of_a_mirrored_rollout_are_the_mirrors(monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole env on the floor, contacts included: env 1 starts as env 0's mirror (state, command, half a gait
    period on) and gets the mirrored actions; its actor and critic observations, dynamics windows and AMP features
    are the maps applied to env 0's. On the symmetrised model, with a converged contact solve and each step started
    from the exact mirror of env 0's state, they agree to ~1e-5 (free-running, the two drift apart chaotically
    after a few steps, how soon depending on the CPU). A wrong sign or partner is an O(1) error. (On the figures
    sheet's own model, the 0.7 mm torso CoM asymmetry shows most in the finite-difference L-dot: 0.2 N m after 5
    steps.)"""
    load = robot_model.load_model
    monkeypatch.setattr(robot_model, "load_model", lambda rc: _symmetrised(load(rc)))
    cfg = load_config(
        overrides=[
            "env.obs_noise=0.0",
            "env.action_delay_steps=0",
            "env.push_dv_start=0.0",
            "env.push_dv_end=0.0",
            "env.obs_history=1",  # one frame's map here; the stacked frames' map: tests/test_obs_history.py
            "env.curriculum=off",
            "env.command_curriculum=off",
            "env.command_resample_s=[100.0, 100.0]",
            # a converged contact solve: the training default (4 Newton iterations) stops early, and where it stops
            # depends on the order of the contacts, which the mirror swaps (left foot first in one env, right in
            # the other): one step from mirrored states then came out up to 0.5 apart on an AVX2 EPYC
            "robot.solver_iterations=100",
            "robot.ls_iterations=50",
        ]
    )
    env = G1Env(cfg, num_envs=2, seed=0, randomise=False, kinematic=True)
    m, A = env.model0, env.A
    cmd = np.array([[0.4, 0.2, 0.3]])
    env.reset_envs(np.array([0]), commands=cmd)
    env.reset_envs(np.array([1]), commands=symmetry.COMMAND(cmd))
    rng = np.random.default_rng(2)
    qpos = env.state[0, env.qpos_sl].copy()
    qpos[env.idx.qpos] += rng.uniform(-0.05, 0.05, 29)  # an asymmetric start
    env.state[0, env.qpos_sl] = qpos
    env.state[1, env.qpos_sl] = _mirror_qpos(m, qpos)
    half = round(cfg.dataset.walk_gait[0] / 2 / env.dt)
    env.episode_step[1] = half  # the mirrored gait is the same schedule half a period on
    env.max_steps = 10_000
    active = [names.JOINT_NAMES[i] for i in env.active]
    obs_m, cobs_m = symmetry.actor_obs(active), symmetry.critic_obs(active)
    win_m, act_m = symmetry.window(env.K * features.XI_DIM), symmetry.joints(active)
    kin_m = symmetry.kinematic_step()
    worst = {"obs": 0.0, "critic": 0.0, "window": 0.0, "amp": 0.0}
    asym = 0.0  # how far env 0's own rollout is from being symmetric (the test is not about mirror-invariant data)
    reward_gap = 0.0
    for t in range(25):
        # each step starts env 1 in the exact mirror of env 0's state: the two simulations are chaotic (a touch-down
        # a few 1e-5 apart amplifies x10 per step; on an AVX2 EPYC the free-running rewards were 0.03 apart within
        # 25 steps even with the converged solve), so what is compared is one step of the maps, with the histories
        # (windows, L-dot, previous actions, contact timers) carried along
        env.state[1, env.qpos_sl] = _mirror_qpos(m, env.state[0, env.qpos_sl])
        env.state[1, env.qvel_sl] = _mirror_qvel(m, env.state[0, env.qvel_sl])
        if t == 8:  # a push and its mirror (world frame: env 1's world is env 0's mirrored)
            dv = np.array([0.3, 0.4, 0.0])
            env.push(np.array([0]), dv[None])
            env.push(np.array([1]), (R @ dv)[None])
        a0 = 0.5 * np.sin(0.3 * t + np.arange(A))  # smooth, asymmetric
        r = env.step(np.stack([a0, act_m(a0)]))
        assert not r.done.any(), t
        # the reward is mirror-invariant: every term the same for the two
        reward_gap = max(reward_gap, max(abs(float(v[0] - v[1])) for v in r.reward_terms.values()))
        assert r.kin is not None
        for key, x, mp in (
            ("obs", r.obs, obs_m),
            ("critic", r.critic_obs, cobs_m),
            ("window", r.window, win_m),
            ("amp", r.kin, kin_m),
        ):
            x = x.reshape(2, -1)
            worst[key] = max(worst[key], float(np.abs(x[1] - mp(x[0])).max()))
            asym = max(asym, float(np.abs(x[0] - mp(x[0])).max()))
    assert asym > 0.5
    assert reward_gap < 1e-3, reward_gap
    push = slice(observations.critic_obs_dim(A) - 4, observations.critic_obs_dim(A) - 1)  # push_dv_h
    assert np.abs(r.critic_obs[0, push]).max() > 0.2  # the push state is in what was compared
    print("largest gaps:", worst, "reward", reward_gap)
    for key, w in worst.items():  # measured ~1e-5 (see above); asserted with room for other BLAS / CPUs
        assert w < 1e-3, (key, w)


def test_the_clock_mirror_assumes_the_right_foot_half_a_period_behind() -> None:
    """(sin, cos) -> -(sin, cos) is the mirror only for a right-foot offset of half a period (o = -o mod 1)."""
    from common.reference.srbd import Gait

    gait = Gait(*load_config().dataset.walk_gait)
    assert gait.offset == 0.5
    t = np.arange(100) * 0.02 + 0.005  # off the schedule's switching instants
    np.testing.assert_array_equal(gait.contact(t)[:, ::-1], gait.contact(t + gait.period / 2))
