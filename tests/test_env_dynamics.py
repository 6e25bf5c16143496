"""Centroidal quantities of the articulated G1 against independent computations from the link states."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.config import load_config
from common.env import dynamics, frames
from common.prior.features import Z_LAYOUT
from common.robot import model as robot_model
from common.robot import names


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return robot_model.load_model(load_config().robot)


def _moving_data(model: mujoco.MjModel, seed: int = 0) -> mujoco.MjData:
    """A generic in-air state: standing pose at 1.5 m, perturbed joints, random base twist and joint rates."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(model)
    idx = names.RobotIndex.from_model(model)
    d.qpos[:] = robot_model.settle_standing(model)
    d.qpos[idx.base_qpos + 2] = 1.5
    d.qpos[idx.qpos] += rng.uniform(-0.3, 0.3, 29)
    q = rng.normal(size=4)
    d.qpos[idx.base_qpos + 3 : idx.base_qpos + 7] = q / np.linalg.norm(q)
    d.qvel[:] = rng.normal(scale=1.0, size=model.nv)
    mujoco.mj_forward(model, d)
    return d


def _link_states_fd(model: mujoco.MjModel, d: mujoco.MjData, eps: float = 1e-6) -> tuple[np.ndarray, ...]:
    """Link CoM positions, velocities and angular velocities by central differences of the kinematics along
    qvel: independent of MuJoCo's velocity kinematics (cvel) and of its subtree sensors."""

    def kin(sign: float) -> tuple[np.ndarray, np.ndarray]:
        q = np.array(d.qpos)
        mujoco.mj_integratePos(model, q, np.array(d.qvel), sign * eps)
        s = mujoco.MjData(model)
        s.qpos[:] = q
        mujoco.mj_kinematics(model, s)
        return np.array(s.xipos[1:]), np.array(s.ximat[1:]).reshape(-1, 3, 3)

    p_p, R_p = kin(+1.0)
    p_m, R_m = kin(-1.0)
    v = (p_p - p_m) / (2 * eps)  # [B, 3]
    dR = np.einsum("bij,bkj->bik", R_p, R_m)  # R(+) R(-)^T ~ I + [omega]x 2 eps
    omega = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], 1) / (4 * eps)
    return np.array(d.xipos[1:]), np.array(d.ximat[1:]).reshape(-1, 3, 3), v, omega


def test_centroidal_momentum_matches_link_sum_and_sensors(model: mujoco.MjModel) -> None:
    d = _moving_data(model)
    p, R, v, omega = _link_states_fd(model, d)
    m = model.body_mass[1:]
    M = m.sum()
    v_com = (m[:, None] * v).sum(0) / M
    p_com = (m[:, None] * p).sum(0) / M
    I_w = np.einsum("bij,bj,bkj->bik", R, model.body_inertia[1:], R)
    # eq. (5): L = sum_i I_i,w omega_i + (p_i - p_com) x m_i (v_i - v_com)
    L = (np.einsum("bij,bj->bi", I_w, omega) + np.cross(p - p_com, m[:, None] * (v - v_com))).sum(0)
    assert np.linalg.norm(L) > 0.5  # a real test: the state carries momentum
    tol = float(1e-6 * np.linalg.norm(L) + 1e-8)

    p_e, v_e, L_e = dynamics.centroidal_momentum(model, d)
    np.testing.assert_allclose(p_e, p_com, atol=1e-12)
    np.testing.assert_allclose(v_e, v_com, atol=1e-6)
    np.testing.assert_allclose(L_e, L, atol=tol)

    # the batched path reads the root's subtree sensors: they equal the explicit sum
    sd = d.sensordata
    np.testing.assert_allclose(sd[names.sensor_slice(model, names.Sensor.COM_POS)], p_com, atol=1e-12)
    np.testing.assert_allclose(sd[names.sensor_slice(model, names.Sensor.COM_LINVEL)], v_com, atol=1e-6)
    np.testing.assert_allclose(sd[names.sensor_slice(model, names.Sensor.COM_ANGMOM)], L, atol=tol)


def test_foot_forces_sensor_equals_contact_sum_and_weight(model: mujoco.MjModel) -> None:
    d = mujoco.MjData(model)
    robot_model.reset_standing(model, d, settled=robot_model.settle_standing(model))
    for _ in range(20):
        mujoco.mj_step(model, d)
    mujoco.mj_forward(model, d)
    explicit = dynamics.foot_contact_forces(model, d)  # [2, 3], floor on foot
    readout = dynamics.SensorReadout.from_model(model)
    sensed = readout.foot_forces(np.array(d.sensordata)[None])[0]
    np.testing.assert_allclose(sensed, explicit, atol=1e-9)
    weight = model.body_mass.sum() * 9.81  # 33.34 kg * 9.81 = 327 N, carried by both feet at rest
    assert explicit[:, 2].sum() == pytest.approx(weight, rel=0.01)
    assert np.all(explicit[:, 2] > 0.3 * weight)  # both feet push up (sign: ON the foot FROM the floor)
    np.testing.assert_array_equal(dynamics.contact_indicator(explicit[None], 10.0), [[1.0, 1.0]])


def test_momentum_rate_and_contact_threshold_hand_computed() -> None:
    # (L_t - L_{t-1}) / dt = ([1, 2, 3] - [0, 1, 1]) / 0.02 = [50, 50, 100]
    np.testing.assert_allclose(
        dynamics.momentum_rate(np.array([[1.0, 2, 3]]), np.array([[0.0, 1, 1]]), 0.02), [[50.0, 50.0, 100.0]]
    )
    f = np.array([[[0.0, 0.0, 9.9], [5.0, 0.0, 10.1]]])  # normal forces 9.9 N and 10.1 N vs threshold 10 N
    np.testing.assert_array_equal(dynamics.contact_indicator(f, 10.0), [[0.0, 1.0]])


def test_dynamics_frame_heading_and_weight_normalisation() -> None:
    # robot facing +y (yaw = 90 deg) moving at 1 m/s along world +y: heading-frame v_x = 1
    yaw = np.array([np.pi / 2])
    f = np.array([[[0.0, 0.0, 163.5], [0.0, 10.0, 163.5]]])  # each foot half of 33.34 * 9.81 = 327 N
    z, xi = dynamics.dynamics_frame(
        v_com_w=np.array([[0.0, 1.0, 0.0]]),
        L_com_w=np.zeros((1, 3)),
        Ldot_w=np.zeros((1, 3)),
        f_feet_w=f,
        contact=np.ones((1, 2)),
        yaw=yaw,
        yaw_rate=np.array([0.2]),
        command=np.array([[0.8, 0.0, 0.0]]),
        mass=33.34,
        gravity=9.81,
    )
    np.testing.assert_allclose(z[0, Z_LAYOUT["v_com_h"]], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(z[0, Z_LAYOUT["f_L_h"]], [0.0, 0.0, 163.5 / (33.34 * 9.81)], atol=1e-12)
    # heading frame = R_z(-90 deg): world (0, 10, 0) N -> (10, 0, 0) N, divided by m g = 327.07 N
    np.testing.assert_allclose(z[0, Z_LAYOUT["f_R_h"]][:2], [10.0 / (33.34 * 9.81), 0.0], atol=1e-12)
    # e = [1 - 0.8, 0 - 0, 0.2 - 0] = [0.2, 0, 0.2]
    np.testing.assert_allclose(xi[0, -3:], [0.2, 0.0, 0.2], atol=1e-12)


def test_frames_against_mujoco(model: mujoco.MjModel) -> None:
    d = _moving_data(model, seed=3)
    idx = names.RobotIndex.from_model(model)
    quat = np.array(d.qpos[idx.base_qpos + 3 : idx.base_qpos + 7])[None]
    R = frames.quat_to_mat(quat)[0]
    np.testing.assert_allclose(R, np.array(d.xmat[idx.pelvis]).reshape(3, 3), atol=1e-12)
    np.testing.assert_allclose(frames.projected_gravity(R[None])[0], R.T @ [0.0, 0.0, -1.0], atol=1e-12)
    yaw = frames.yaw_of(quat)[0]
    assert yaw == pytest.approx(np.arctan2(R[1, 0], R[0, 0]))


def test_newton_residual_in_rollout_frames_follows_the_reference_timing() -> None:
    """The frame timing of common/prior/features.py on the articulated robot: frame t's mean foot force over (t-1, t]
    explains (v_t - v_{t-1}) / dt (eq. 2a) much better than the force of frame t-1 does (the old reference's
    pairing of a state with the force that leaves it). The SRBD reference meets it to 1e-13 g
    (tests/test_dataset.py); the robot is looser (joint-limit and actuator effects aside from the feet, contact
    forces of the soft contact model). The env averages the force over exactly the physics steps between two
    sensor readings (v_com is sensed one physics step before the end of the control step).

    8 envs x 80 steps, default randomisation, pushes off (an impulse that is no foot force), random actions
    N(0, 0.5); transitions touching a termination (the torso hits the floor) or a reset are left out.
    Measured RMS in units of g: 0.048 matching vs 0.352 mismatched (0.128 before the force window was aligned
    with the sensor instant). Asserted: matching < 0.1, mismatched > 0.25, ratio < 0.3.
    """
    from common.env.env import G1Env
    from common.prior.features import heading_rotate, newton_residual

    cfg = load_config(None, ["env.push_dv_start=0.0", "env.push_dv_end=0.0"])
    env = G1Env(cfg, num_envs=8, seed=0)
    rng = np.random.default_rng(0)
    z_seq, yaw_seq, done_seq = [], [], []
    for _ in range(80):
        r = env.step(rng.normal(0.0, 0.5, (8, env.A)))
        z_seq.append(env.diagnostics()["z"])  # [E, 16], the frame of this step (before any auto-reset)
        yaw_seq.append(frames.yaw_of(env.state[:, env.base_quat]))  # [E]; done envs are reset, left out below
        done_seq.append(r.done.copy())
    z = np.stack(z_seq, 1)  # [E, T, 16]
    yaw = np.stack(yaw_seq, 1)  # [E, T]
    done = np.stack(done_seq, 1)  # [E, T]
    ok = ~done[:, :-1] & ~done[:, 1:]  # [E, T-1], transition t-1 -> t inside one episode, no fall
    ok[:, 0] = False  # the first transition starts from the reset pose's first frame
    g, dt = cfg.dataset.gravity, env.dt
    match = newton_residual(z, yaw, dt, g)[ok]  # [n, 3]
    # mismatched: the same accelerations against frame t-1's force
    f_w = heading_rotate(z[..., Z_LAYOUT["f_L_h"]] + z[..., Z_LAYOUT["f_R_h"]], -yaw)  # [E, T, 3], units of m g
    mis = match + f_w[:, 1:][ok] - f_w[:, :-1][ok]  # acc / g - f_{t-1} + z_hat

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt((x**2).sum(-1).mean()))

    assert ok.sum() > 500  # most of the 8 x 79 transitions count
    assert rms(match) < 0.1 and rms(mis) > 0.25 and rms(match) < 0.3 * rms(mis), (rms(match), rms(mis))
