"""The G1 model: figures copied faithfully, lean contacts, names, PD standing, contact forces (issue 2, part 2)."""

from __future__ import annotations

import importlib.util

import mujoco
import numpy as np
import pytest

from common.config import RobotConfig
from common.robot import mjcf, names, pose
from common.robot.demo import foot_vertical_force, stand_demo, termination_contacts
from common.robot.model import (
    RobotModelError,
    as_position_servos,
    load_model,
    reset_standing,
    settle_standing,
    substeps,
    total_mass,
)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model(RobotConfig())


@pytest.fixture(scope="module")
def settled(model: mujoco.MjModel) -> np.ndarray:
    return settle_standing(model)


def test_total_mass_is_the_sum_of_the_sheet_bodies(model: mujoco.MjModel) -> None:
    sheet_sum = sum(float(b["inertial"]["mass"]) for b in mjcf.figures()["bodies"])  # 30 bodies, 33.341142 kg
    assert abs(sheet_sum - 33.34) < 0.01
    explicit = sum(float(model.body_mass[b]) for b in range(model.nbody))  # world has 0; visual geoms are massless
    assert explicit == pytest.approx(sheet_sum, abs=1e-9)
    assert total_mass(model) == pytest.approx(33.34, abs=0.01)


def test_actuators_follow_the_sheet_order_and_limits(model: mujoco.MjModel) -> None:
    fig = mjcf.figures()
    assert model.nu == 29 and list(names.JOINT_NAMES) == fig["actuator_order"]
    for i, joint in enumerate(fig["actuator_order"]):
        act = model.actuator(i)
        assert act.name == joint and model.joint(int(act.trnid[0])).name == joint
        spec = mjcf.joint_spec(joint)
        kp, kv, tau = float(spec["kp"]), float(spec["kv"]), float(spec["torque"])
        # position servo: force = kp * ctrl - kp * q - kv * qdot
        assert act.gainprm[0] == kp and list(act.biasprm[:3]) == [0.0, -kp, -kv]
        assert list(act.forcerange) == [-tau, tau] and list(act.ctrlrange) == list(spec["range"])
        jnt = model.joint(joint)
        assert list(jnt.range) == list(spec["range"]) and list(jnt.axis) == list(map(float, spec["axis"]))
        assert model.dof_armature[int(jnt.dofadr[0])] == pytest.approx(spec["armature"])
        assert model.dof_frictionloss[int(jnt.dofadr[0])] == pytest.approx(0.1)
    # A few figures typed by hand from the sheet, so a corrupted copy cannot pass against itself:
    knee = model.actuator("left_knee_joint")
    assert knee.forcerange[1] == 139.0 and knee.gainprm[0] == 75.0
    assert model.actuator("right_ankle_roll_joint").gainprm[0] == 20.0
    assert model.actuator("left_wrist_pitch_joint").forcerange[1] == 5.0
    assert list(model.joint("left_hip_roll_joint").range) == [-0.5236, 2.9671]
    assert list(model.joint("right_shoulder_roll_joint").range) == [-2.2515, 1.5882]


def test_inertials_and_offsets_are_copied(model: mujoco.MjModel) -> None:
    for body in mjcf.figures()["bodies"]:
        b = model.body(body["name"])
        assert b.mass[0] == pytest.approx(body["inertial"]["mass"])
        assert np.allclose(b.ipos, body["inertial"]["pos"])
        assert np.allclose(b.pos, body["pos"])
        # quats are normalised by the compiler; compare up to sign
        if "quat" in body:
            q = np.asarray(body["quat"]) / np.linalg.norm(body["quat"])
            assert min(np.abs(b.quat - q).max(), np.abs(b.quat + q).max()) < 1e-9


@pytest.mark.parametrize("visual", [False, True])
def test_only_feet_and_fall_geoms_touch_the_floor(visual: bool) -> None:
    model = load_model(RobotConfig(visual_geoms=visual))
    assert total_mass(model) == pytest.approx(33.341142, abs=1e-9)  # visual capsules are massless
    colliding = {model.geom(g).name for g in range(model.ngeom) if model.geom_conaffinity[g] or model.geom_contype[g]}
    assert colliding == {names.FLOOR_GEOM, *names.FOOT_GEOMS, *names.TERMINATION_GEOMS}
    robot = [g for g in range(model.ngeom) if model.geom(g).name != names.FLOOR_GEOM]
    # MuJoCo's filter: contact iff (contype_a & conaffinity_b) or (contype_b & conaffinity_a); robot contype is 0
    assert all(model.geom_contype[g] == 0 for g in robot)
    foot = model.geom("left_foot")
    assert foot.type[0] == mujoco.mjtGeom.mjGEOM_BOX and list(foot.size) == [0.09, 0.03, 0.008]


def test_timing_and_substeps(model: mujoco.MjModel) -> None:
    assert model.opt.timestep == 0.005 and substeps(RobotConfig()) == 4  # 0.02 s / 0.005 s
    with pytest.raises(RobotModelError, match="control_dt"):
        substeps(RobotConfig(control_dt=0.013))


def test_standing_base_height_puts_the_soles_on_the_floor(model: mujoco.MjModel) -> None:
    assert pose.standing_base_height(model) == pytest.approx(pose.STANDING_BASE_HEIGHT, abs=1e-4)
    data = mujoco.MjData(model)
    reset_standing(model, data)
    # sole sites sit at the bottom face of the boxes: z ~ 0 for a level pelvis and flat soles
    for site in names.FOOT_SITES:
        assert abs(data.site(site).xpos[2]) < 1e-3
    assert np.allclose(data.qpos[7:], pose.standing_joint_targets())
    key = model.keyframe(names.STAND_KEYFRAME)
    assert np.allclose(key.qpos, data.qpos) and np.allclose(key.ctrl, data.ctrl)


def test_pd_servos_hold_the_standing_pose_for_5_s() -> None:
    summary = stand_demo(5.0)
    assert summary["min_base_height_m"] > 0.7
    assert summary["torso_contact_steps"] == 0.0 and summary["upright"] == 1.0


def test_foot_forces_at_rest_carry_the_weight(model: mujoco.MjModel, settled: np.ndarray) -> None:
    data = mujoco.MjData(model)
    reset_standing(model, data, settled=settled)
    mujoco.mj_step(model, data, nstep=200)  # 1 s
    mg = total_mass(model) * 9.81  # 33.341 * 9.81 = 327.08 N
    fz = foot_vertical_force(model, data)
    assert abs(fz - mg) / mg < 0.02
    assert termination_contacts(model, data) == 0
    # the MJCF contact sensors (world-frame net force, floor on foot) agree with the explicit sum
    sensed = sum(data.sensordata[names.sensor_slice(model, s)][3] for s in ("left_foot_force", "right_foot_force"))
    assert sensed == pytest.approx(fz, rel=1e-6)
    assert data.sensordata[names.sensor_slice(model, names.Sensor.TORSO_CONTACT)][0] == 0.0


def test_sensors_match_independent_computations(model: mujoco.MjModel, settled: np.ndarray) -> None:
    data = mujoco.MjData(model)
    reset_standing(model, data, settled=settled)
    quat = data.sensordata[names.sensor_slice(model, names.Sensor.PELVIS_QUAT)]
    assert np.allclose(quat, data.qpos[3:7])  # the IMU site is aligned with the pelvis frame
    com = data.sensordata[names.sensor_slice(model, names.Sensor.COM_POS)]
    explicit = (model.body_mass[:, None] * data.xipos).sum(0) / model.body_mass.sum()  # sum_b m_b c_b / m
    assert np.allclose(com, explicit)


def test_names_and_index_lookups(model: mujoco.MjModel) -> None:
    idx = names.RobotIndex.from_model(model)
    assert list(idx.qpos) == list(range(7, 36)) and list(idx.dof) == list(range(6, 35))
    assert list(idx.actuator) == list(range(29)) and idx.base_qpos == 0 and idx.base_dof == 0
    assert names.body_id(model, "torso_link") == idx.torso
    assert len(idx.group("legs_waist")) == 15 and len(names.JOINT_GROUPS["all"]) == 29
    assert set(names.BODY_NAMES) == {b["name"] for b in mjcf.figures()["bodies"]}
    assert (
        names.sensor_slice(model, names.Sensor.LEFT_FOOT_FORCE).stop
        - names.sensor_slice(model, names.Sensor.LEFT_FOOT_FORCE).start
        == 4
    )  # found + force xyz
    for sensor in names.SENSOR_NAMES:
        names.sensor_slice(model, sensor)
    for site in names.SITE_NAMES:
        names.site_id(model, site)
    with pytest.raises(names.RobotNameError, match="unknown joint name 'left_toe_joint'"):
        names.qpos_adr(model, "left_toe_joint")
    with pytest.raises(names.RobotNameError, match="unknown sensor name 'nose'"):
        names.sensor_slice(model, "nose")
    with pytest.raises(names.RobotNameError, match="unknown joint group 'tail'"):
        names.joint_group("tail")


@pytest.mark.skipif(importlib.util.find_spec("mujoco_menagerie") is not None, reason="menagerie is installed")
def test_menagerie_without_the_package_says_how_to_get_it() -> None:
    with pytest.raises(RobotModelError, match="pip install mujoco-menagerie"):
        load_model(RobotConfig(model="menagerie"))
    with pytest.raises(RobotModelError, match="robot.menagerie_dir"):
        load_model(RobotConfig(model="menagerie", menagerie_dir="/nonexistent/unitree_g1"))
    # an unknown robot.model ('h1') is refused when the config is read: tests/test_config.py


def test_torque_motors_become_the_sheets_position_servos(model: mujoco.MjModel) -> None:
    spec = mujoco.MjSpec.from_string(mjcf.build_g1_xml(RobotConfig()))
    for act in spec.actuators:
        act.set_to_motor()  # what Menagerie's G1 ships
    as_position_servos(spec)
    converted = spec.compile()
    assert np.array_equal(converted.actuator_gainprm, model.actuator_gainprm)
    assert np.array_equal(converted.actuator_biasprm, model.actuator_biasprm)
    assert np.array_equal(converted.actuator_forcerange, model.actuator_forcerange)
    assert np.array_equal(converted.actuator_ctrlrange, model.actuator_ctrlrange)


def test_a_robot_lying_on_the_floor_reports_torso_contact(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    reset_standing(model, data)
    data.qpos[2] = 0.12
    data.qpos[3:7] = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # pitched 90 deg: lying face down
    mujoco.mj_step(model, data, nstep=100)
    assert termination_contacts(model, data) > 0
    assert data.sensordata[names.sensor_slice(model, names.Sensor.TORSO_CONTACT)][0] > 0
