"""AMP kinematic reference: IK residuals by independent forward kinematics, joint limits, feature layout,
finite-difference velocities, sidecar windows with the dataset-id check and the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from common.config import Config, DatasetConfig
from common.prior.features import KIN_DIM, KIN_LAYOUT
from common.reference.jobs import srbd_params
from common.reference.kinematic import (
    IKParams,
    finite_difference_qvel,
    foot_targets,
    heading_yaw,
    kinematic_reference,
)
from common.reference.kinematic_windows import META_FILE, build_kinematic_windows, load_kinematic_windows
from common.reference.srbd import Gait, footholds, nominal_path
from common.robot import names
from common.robot.model import load_model

DT = 0.02
SRBD_H = 0.70


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model(Config().robot)


def synthetic_walk(command: tuple[float, float, float], seconds: float = 1.6) -> dict[str, np.ndarray]:
    """CoM on the commanded path at constant speed, Raibert footholds of srbd.footholds (no TO solve)."""
    t = np.arange(round(seconds / DT) + 1) * DT
    cmd = np.array(command)
    params = dataclasses.replace(srbd_params(DatasetConfig(), "walk"), com_height=SRBD_H)
    p_L, p_R, contact = footholds(cmd, Gait(0.8, 0.6), t, params)
    p_com, yaw = nominal_path(cmd, t, SRBD_H)
    return {"t": t, "p_com": p_com, "p_L": p_L, "p_R": p_R, "contact": contact, "yaw": yaw, "command": cmd}


@pytest.fixture(scope="module", params=[(0.4, 0.0, 0.0), (0.3, 0.0, 0.6)], ids=["walk", "turn"])
def case(request: pytest.FixtureRequest, model: mujoco.MjModel) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    traj = synthetic_walk(request.param)
    return traj, kinematic_reference(model, traj, srbd_com_height=SRBD_H)


def _fk(model: mujoco.MjModel, q: np.ndarray) -> mujoco.MjData:
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_forward(model, d)  # the full pipeline, not the IK's kinematics + comPos
    return d


def test_ik_residuals_by_independent_forward_kinematics(model: mujoco.MjModel, case: Any) -> None:
    traj, ref = case
    h = float(ref["robot_com_height"])
    sites = [names.site_id(model, s) for s in names.FOOT_SITES]
    mass = model.body_mass[1:]
    pel = names.body_id(model, names.PELVIS)
    for t in range(len(traj["t"])):
        d = _fk(model, ref["qpos"][t])
        com = (mass[:, None] * d.xipos[1:]).sum(0) / mass.sum()  # sum m_b c_b / m, not subtree_com
        # CoM: the SRBD path in x, y; its height with h = 0.70 swapped for the G1's h
        np.testing.assert_allclose(com[:2], traj["p_com"][t, :2], atol=0.01)
        assert abs(com[2] - (traj["p_com"][t, 2] - SRBD_H + h)) < 0.01
        for i, key in enumerate(("p_L", "p_R")):
            foot = d.site_xpos[sites[i]]
            if traj["contact"][t, i] > 0.5:  # stance: on the SRBD foothold, sole flat
                np.testing.assert_allclose(foot, traj[key][t], atol=0.01)
                assert d.site_xmat[sites[i]].reshape(3, 3)[2, 2] > np.cos(0.02)
            else:  # swing: above the floor, below apex + tolerance
                assert -0.01 < foot[2] < IKParams().swing_height + 0.01
        r = d.xmat[pel].reshape(3, 3)
        assert r[2, 2] > np.cos(0.02)  # pelvis roll / pitch ~ 0
        yaw_err = np.arctan2(r[1, 0], r[0, 0]) - traj["yaw"][t]
        assert abs(np.angle(np.exp(1j * yaw_err))) < 0.02  # pelvis yaw = heading
    assert ref["com_err"].max() < 0.01 and ref["foot_err"].max() < 0.01


def test_joint_limits_respected(model: mujoco.MjModel, case: Any) -> None:
    _, ref = case
    idx = names.RobotIndex.from_model(model)
    jid = [names.joint_id(model, j) for j in names.JOINT_NAMES]
    q = ref["qpos"][:, idx.qpos]  # [T, 29]
    lim = model.jnt_limited[jid].astype(bool)
    assert np.all(q[:, lim] >= model.jnt_range[jid][lim, 0] - 1e-9)
    assert np.all(q[:, lim] <= model.jnt_range[jid][lim, 1] + 1e-9)


def test_features_layout_and_finite_differences(model: mujoco.MjModel, case: Any) -> None:
    _, ref = case
    idx = names.RobotIndex.from_model(model)
    qpos, f = ref["qpos"], ref["features"]
    T = len(qpos)
    assert f.shape == (T, KIN_DIM) == (T, 76)
    np.testing.assert_array_equal(f[:, KIN_LAYOUT["qpos_j"]], qpos[:, idx.qpos])
    # joint velocities: central differences (q[t+1] - q[t-1]) / (2 dt), one-sided at the ends
    qj = qpos[:, idx.qpos]
    fd = np.gradient(qj, DT, axis=0, edge_order=1)  # numpy's central / one-sided scheme, independent code
    np.testing.assert_allclose(f[:, KIN_LAYOUT["qvel_j"]], fd, atol=1e-9)
    rots = np.stack([_fk(model, q).xmat[idx.pelvis].reshape(3, 3) for q in qpos])  # [T, 3, 3]
    # base linear velocity: world finite difference of the base position, rotated into the base frame
    v_w = np.gradient(qpos[:, :3], DT, axis=0, edge_order=1)
    np.testing.assert_allclose(f[:, KIN_LAYOUT["base_linvel_b"]], np.einsum("tji,tj->ti", rots, v_w), atol=1e-9)
    # base angular velocity (body frame): vee(R_a^T R_b - R_b^T R_a) / 2 / span for small rotations
    for t in range(1, T - 1):
        rel = rots[t - 1].T @ rots[t + 1]
        w = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]) / 2 / (2 * DT)
        np.testing.assert_allclose(f[t, KIN_LAYOUT["base_angvel_b"]], w, atol=2e-3)
    # end effectors: R^T (p - p_base), feet = sole sites, hands = wrist_yaw bodies (env's convention)
    for t in (0, T // 2, T - 1):
        d = _fk(model, qpos[t])
        pts = [d.site_xpos[names.site_id(model, s)] for s in names.FOOT_SITES]
        pts += [d.xpos[names.body_id(model, f"{s}_wrist_yaw_link")] for s in ("left", "right")]
        want = np.concatenate([rots[t].T @ (p - qpos[t, :3]) for p in pts])
        np.testing.assert_allclose(f[t, KIN_LAYOUT["ee_pos_b"]], want, atol=1e-9)


def test_finite_difference_hand_values(model: mujoco.MjModel) -> None:
    idx = names.RobotIndex.from_model(model)
    q = np.tile(model.qpos0, (3, 1))
    q[:, idx.qpos[3]] = (0.0, 0.02, 0.06)  # left knee
    qv = finite_difference_qvel(model, q, DT)
    # ends one-sided: 0.02 / 0.02 = 1.0, 0.04 / 0.02 = 2.0; middle central: 0.06 / 0.04 = 1.5
    np.testing.assert_allclose(qv[:, idx.dof[3]], [1.0, 1.5, 2.0], atol=1e-12)


def test_foot_targets_hand_values() -> None:
    c = np.array([1, 1, 0, 0, 0, 1, 1], float)
    p = np.zeros((7, 3))
    p[5:, 0] = 0.4  # second foothold 0.4 m ahead
    pos, fy = foot_targets(p, c, np.zeros(7), swing_height=0.08)
    # swing k = 2..4: s = 1/4, 2/4, 3/4 -> x = 0.1, 0.2, 0.3; z = 0.08 sin^2(pi s) = 0.04, 0.08, 0.04
    np.testing.assert_allclose(pos[2:5, 0], [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(pos[2:5, 2], [0.04, 0.08, 0.04], atol=1e-12)
    np.testing.assert_allclose(pos[[0, 1, 5, 6], 2], 0.0)
    np.testing.assert_allclose(fy, 0.0)
    # heading without a stored yaw: omega_z t = 0.5 * 0.4 = 0.2 at t = 0.4
    assert heading_yaw({"t": np.array([0.0, 0.4]), "command": np.array([0.0, 0.0, 0.5])})[1] == pytest.approx(0.2)


# ---------------------------------------------------------------------------------------------------------------
# Sidecar windows of a real (tiny) dataset


@pytest.fixture(scope="module")
def dataset_dir(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The team's session quick dataset if conftest provides one (copied: we write into it), else one walk solve."""
    import shutil

    try:
        src = Path(request.getfixturevalue("quick_dataset"))
        out = tmp_path_factory.mktemp("kin_ds")
        shutil.copytree(src, out, dirs_exist_ok=True)
        return out
    except pytest.FixtureLookupError:
        from common.reference.dataset import build_dataset

        out = tmp_path_factory.mktemp("kin_ds")
        empty: tuple[tuple[float, float, float], ...] = ()
        cfg = DatasetConfig(
            stand_commands=empty,
            run_commands=empty,
            turn_commands=empty,
            lateral_commands=empty,
            backward_commands=empty,
            quick_horizon_periods=2.5,
        )
        build_dataset(cfg, out, quick=True, workers=1)
        return out


def test_build_and_load_windows(dataset_dir: Path) -> None:
    from common.reference.dataset import ReferenceDataset

    path = build_kinematic_windows(dataset_dir, K=4)
    assert path == dataset_dir / "kinematic_windows.npz"
    windows, stats, meta = load_kinematic_windows(dataset_dir)
    ds = ReferenceDataset(dataset_dir)
    assert meta["dataset_id"] == ds.id and meta["K"] == 4 and meta["window_dim"] == 4 * 76
    assert windows.shape[1] == 4 * 76 and windows.dtype == np.float32
    np.testing.assert_allclose(stats.mean, windows.astype(np.float64).mean(0), atol=1e-6)
    fs = meta["frame_stats"]
    assert fs.mean.shape == (76,) and np.all(fs.std >= 1e-2)
    assert meta["residuals"]["com_err_max"] < 0.02 and meta["residuals"]["foot_err_max"] < 0.02
    # each window's command and mode come from its trajectory; windows = K consecutive IK frames
    first = meta["trajectories"][0]
    sl = slice(first["window_offset"], first["window_offset"] + first["n_windows"])
    entry = next(t for t in ds.manifest["trajectories"] if t["name"] == first["name"])
    np.testing.assert_allclose(meta["command"][sl], np.broadcast_to(entry["command"], (first["n_windows"], 3)))
    assert set(meta["mode"][sl].tolist()) == {entry["mode"]}
    ref = kinematic_reference(load_model(Config().robot), ds.trajectory(first["name"]))
    np.testing.assert_allclose(windows[sl][1], ref["features"][1:5].reshape(-1), atol=1e-5)


def test_load_rejects_other_dataset_and_corruption(dataset_dir: Path) -> None:
    build_kinematic_windows(dataset_dir, K=2)
    mpath = dataset_dir / META_FILE
    good = mpath.read_text()
    try:
        mpath.write_text(json.dumps({**json.loads(good), "dataset_id": "0000000000000000"}))
        with pytest.raises(ValueError, match="built from dataset 0000000000000000"):
            load_kinematic_windows(dataset_dir)
        mpath.write_text(json.dumps({**json.loads(good), "K": 3}))
        with pytest.raises(ValueError, match="content hash"):
            load_kinematic_windows(dataset_dir)
    finally:
        mpath.write_text(good)
    load_kinematic_windows(dataset_dir)


def test_cli_build_and_inspect(dataset_dir: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["dataset-kin", "build", str(dataset_dir)])
    assert res.exit_code == 0, res.output
    assert "kinematic windows" in res.output
    windows, _, meta = load_kinematic_windows(dataset_dir)
    assert meta["K"] == 2 and windows.shape[1] == 152  # default: AMP transitions, 2 x 76
    res = runner.invoke(app, ["dataset-kin", "inspect", str(dataset_dir)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["dataset-kin", "build", str(dataset_dir / "missing")])
    assert res.exit_code == 2 and "manifest.json missing" in res.output
