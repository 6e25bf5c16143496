"""Dataset storage, features and sampling on the quick dataset; heading-frame invariance; failed solves; CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from common.config import DatasetConfig
from common.prior.features import (
    XI_LAYOUT,
    Z_LAYOUT,
    FeatureStats,
    layout_to_json,
    newton_residual,
    windows_from_sequence,
)
from common.reference.dataset import ReferenceDataset, build_dataset
from common.reference.jobs import make_jobs, reference_features
from common.reference.srbd import SRBDTrajectory


@pytest.fixture(scope="module")
def ds(quick_dataset: Path) -> ReferenceDataset:
    return ReferenceDataset(quick_dataset)


def test_manifest_layout_and_shapes(ds: ReferenceDataset) -> None:
    m = ds.manifest
    assert m["format"] == "adp-dataset" and len(m["id"]) == 16 and m["K"] == 8 and m["window_dim"] == 8 * 22
    assert m["xi_layout"] == layout_to_json(XI_LAYOUT)
    assert ds.windows.shape == (m["n_windows"], 176) and ds.windows.dtype == np.float32
    assert ds.commands.shape == (m["n_windows"], 3)
    assert sum(t["n_windows"] for t in m["trajectories"]) == m["n_windows"]
    for entry, tr in ds.iter_trajectories():
        T = entry["n_steps"]  # feature frames; the raw arrays hold T + 1 knots (knot 0 gives no frame)
        assert tr["xi"].shape == (T, 22) and tr["p_com"].shape == (T + 1, 3) and tr["contact"].shape == (T + 1, 2)
        assert entry["n_windows"] == T - 8 + 1
        # stored windows are the windows of the stored xi, at the recorded offset
        a = entry["window_offset"]
        np.testing.assert_allclose(
            ds.windows[a : a + entry["n_windows"]], windows_from_sequence(tr["xi"], 8).astype(np.float32)
        )
        # binary contact indicators and the SRBD yaw-rate error (heading turns at exactly omega_cmd)
        assert set(np.unique(tr["xi"][:, 14:16])) <= {0.0, 1.0}
        np.testing.assert_allclose(tr["xi"][:, 21], 0.0, atol=1e-12)


def test_normaliser_stats_are_those_of_the_windows(ds: ReferenceDataset) -> None:
    ref = FeatureStats.from_windows(ds.windows.astype(np.float64), std_floor=1e-2)
    np.testing.assert_allclose(ds.stats.mean, ref.mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ds.stats.std, ref.std, rtol=1e-6)
    assert ds.stats.std.min() >= 1e-2


def test_yawing_a_whole_trajectory_leaves_heading_features_unchanged(ds: ReferenceDataset) -> None:
    alpha = 0.9
    c, s = np.cos(alpha), np.sin(alpha)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    for name in ("turn_vx+0.00_vy+0.00_wz+0.50", "walk_vx+0.30_vy+0.00_wz+0.00"):
        tr = ds.trajectory(name)
        rot = {k: tr[k] @ R.T for k in ("p_com", "v_com", "L_com", "p_L", "p_R", "f_L", "f_R")}
        yawed = SRBDTrajectory(t=tr["t"], contact=tr["contact"], yaw=tr["yaw"] + alpha, command=tr["command"], **rot)
        np.testing.assert_allclose(reference_features(yawed, 33.34, 9.81), tr["xi"], atol=1e-9)


def test_reference_frame_pairs_state_with_the_incoming_force_hand_computed() -> None:
    # 3 knots, dt = 0.1 s, m = 2 kg, g = 10 m/s^2 (m g = 20 N), yaw 0; the Euler steps of common/reference/srbd.py:
    # f_0 = (2, 0, 20) + 0 N       -> a_0 = (1, 0, 10) - (0, 0, 10) = (1, 0, 0) -> v_1 = v_0 + 0.1 a_0 = (0.1, 0, 0)
    # f_1 = (0, 0, 10) + (0, 0, 10) -> a_1 = 0                                   -> v_2 = v_1
    # left foot 0.5 m to the left of the CoM: L-dot_0 = (0, 0.5, 0) x (2, 0, 20) = (10, 0, -1) N m,
    # L_1 = 0.1 (10, 0, -1) = (1, 0, -0.1); L-dot_1 = (0, 0.5, 0) x (0, 0, 10) = (5, 0, 0), L_2 = (1.5, 0, -0.1)
    z3 = np.zeros((3, 3))
    traj = SRBDTrajectory(
        t=np.array([0.0, 0.1, 0.2]),
        p_com=z3,
        v_com=np.array([[0.0, 0, 0], [0.1, 0, 0], [0.1, 0, 0]]),
        L_com=np.array([[0.0, 0, 0], [1.0, 0, -0.1], [1.5, 0, -0.1]]),
        p_L=np.array([[0.0, 0.5, 0]] * 3),
        p_R=z3,
        f_L=np.array([[2.0, 0, 20], [0, 0, 10], [0, 0, 10]]),
        f_R=np.array([[0.0, 0, 0], [0, 0, 10], [0, 0, 10]]),
        contact=np.array([[1.0, 0], [1, 1], [1, 1]]),
        yaw=np.zeros(3),
        command=np.array([0.1, 0.0, 0.0]),
    )
    xi = reference_features(traj, 2.0, 10.0)
    assert xi.shape == (2, 22)  # knot 0 has no incoming force: no frame
    # frame 1 = v_1, L_1 with f_0 / (m g) = (0.1, 0, 1) and (0, 0, 0), c_0 = (1, 0), L-dot_0 = (10, 0) N m
    np.testing.assert_allclose(xi[0, Z_LAYOUT["v_com_h"]], [0.1, 0, 0])
    np.testing.assert_allclose(xi[0, Z_LAYOUT["L_com_h"]], [1.0, 0, -0.1])
    np.testing.assert_allclose(xi[0, Z_LAYOUT["Ldot_xy_h"]], [10.0, 0.0])
    np.testing.assert_allclose(xi[0, Z_LAYOUT["f_L_h"]], [0.1, 0, 1.0])
    np.testing.assert_allclose(xi[0, Z_LAYOUT["f_R_h"]], [0.0, 0, 0.0])
    np.testing.assert_allclose(xi[0, 14:16], [1.0, 0.0])
    # frame 2 = v_2, L_2 with f_1 / (m g) = (0, 0, 0.5) each, c_1 = (1, 1), L-dot_1 = (5, 0) = (L_2 - L_1) / dt
    np.testing.assert_allclose(xi[1, Z_LAYOUT["Ldot_xy_h"]], [5.0, 0.0])
    np.testing.assert_allclose(xi[1, 8:16], [0, 0, 0.5, 0, 0, 0.5, 1, 1])
    # Newton across frames 1 -> 2: (v_2 - v_1) / (dt g) - (f_L + f_R)_2 / (m g) + z = 0 - (0, 0, 1) + (0, 0, 1)
    np.testing.assert_allclose(newton_residual(xi, traj.yaw[1:], 0.1, 10.0), [[0.0, 0.0, 0.0]], atol=1e-12)


def test_newton_residual_vanishes_inside_reference_frames(ds: ReferenceDataset) -> None:
    """Eq. (2a) inside feature frames, (v_t - v_{t-1}) / dt = g (f_L + f_R)_t / (m g) - g z_hat: within 1e-4 g for
    every stored trajectory (IPOPT's constraint tolerance is 1e-9 m/s on v, i.e. ~5e-9 g after / (dt g)); turning
    ones are rotated back with their per-frame yaw. The old pairing (v_k with the outgoing f_k) breaks it."""
    g, dt = ds.manifest["gravity"], ds.manifest["dt"]
    worst_old = 0.0
    for entry, tr in ds.iter_trajectories():
        res = newton_residual(tr["xi"], tr["yaw"][1:], dt, g)  # [T-1, 3], units of g
        assert np.abs(res).max() < 1e-4, (entry["name"], np.abs(res).max())
        # L-dot of frame t is the momentum change over (t-1, t] (eq. 2b, exact under the Euler step)
        dL = np.diff(tr["L_com"], axis=0) / dt  # [T, 3], world; yaw of frame t is yaw[t]
        c, s = np.cos(tr["yaw"][1:]), np.sin(tr["yaw"][1:])
        dL_h = np.stack([c * dL[:, 0] + s * dL[:, 1], -s * dL[:, 0] + c * dL[:, 1]], 1)
        np.testing.assert_allclose(tr["xi"][:, Z_LAYOUT["Ldot_xy_h"]], dL_h, atol=1e-6)
        if entry["mode"] != "stand":
            old = tr["xi"].copy()  # v_k, L_k paired with the force leaving knot k: shift the forces by one
            old[:-1, 8:16] = tr["xi"][1:, 8:16]
            worst_old = max(worst_old, float(np.abs(newton_residual(old[:-1], tr["yaw"][1:-1], dt, g)).max()))
    assert worst_old > 0.5  # the test tells the conventions apart (measured: max 0.96-2.8 g per moving mode)


def test_content_hash_is_checked_on_load(ds: ReferenceDataset, tmp_path: Path) -> None:
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        (tmp_path / f).write_bytes((ds.path / f).read_bytes())
    man = json.loads((tmp_path / "manifest.json").read_text())
    man["id"] = "0" * 16
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="content hash"):
        ReferenceDataset(tmp_path)


def test_sampling_uniform_and_within_a_command_range(ds: ReferenceDataset) -> None:
    rng = np.random.default_rng(0)
    w, c = ds.sample(rng, 500)
    assert w.shape == (500, 176) and len(np.unique(c, axis=0)) == 6  # all 6 quick trajectories appear
    w, c = ds.sample(rng, 50, np.array([-1.0, -1.0, 0.1]), np.array([1.0, 1.0, 1.0]))
    assert (c[:, 2] == np.float32(0.5)).all()  # only the turning trajectory has omega_z in [0.1, 1]
    with pytest.raises(ValueError, match="holds no reference windows"):
        ds.sample(rng, 5, np.array([9.0, 9.0, 9.0]), np.array([10.0, 10.0, 10.0]))


def test_failed_solve_is_reported_by_name_and_left_out(tmp_path: Path) -> None:
    # walking needs ~29 IPOPT iterations, standing 7: a limit of 15 makes exactly the walk fail
    cfg = dataclasses.replace(
        DatasetConfig(stand_steps=False),  # quiet stance: 7 iterations (stepping in place needs more)
        max_iter=15,
        run_commands=(),
        turn_commands=(),
        lateral_commands=(),
        backward_commands=(),
        walk_commands=((0.5, 0.0, 0.0),),
    )
    man = build_dataset(cfg, tmp_path, quick=True, workers=1)
    assert [t["name"] for t in man["trajectories"]] == ["stand_vx+0.00_vy+0.00_wz+0.00"]
    assert [(f["name"], f["status"]) for f in man["failed"]] == [
        ("walk_vx+0.50_vy+0.00_wz+0.00", "Maximum_Iterations_Exceeded")
    ]
    assert ReferenceDataset(tmp_path).names() == ["stand_vx+0.00_vy+0.00_wz+0.00"]


def test_default_grid_has_every_mode() -> None:
    jobs = make_jobs(DatasetConfig())
    assert {j.mode for j in jobs} == {"stand", "walk", "run", "turn", "lateral", "backward"}
    assert len({j.name for j in jobs}) == len(jobs)


def test_cli_inspect_and_plot(quick_dataset: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["dataset", "inspect", str(quick_dataset)])
    assert res.exit_code == 0, res.output
    assert "run_vx+1.50" in res.output and "Solve_Succeeded" in res.output
    res = runner.invoke(
        app, ["dataset", "plot", str(quick_dataset), "--out", str(tmp_path), "--only", "run_vx+1.50_vy+0.00_wz+0.00"]
    )
    assert res.exit_code == 0, res.output
    png = tmp_path / "run_vx+1.50_vy+0.00_wz+0.00.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_service_rebuilds_a_dataset_of_an_older_format(tmp_path: Path) -> None:
    """A cached v1 dataset (the old frame timing) is a stale cache: `load_or_build` rebuilds it in place."""
    from common.config import load_config
    from services.dataset import service

    cfg = load_config(None, [f"dataset.{m}_commands=[]" for m in ("run", "turn", "lateral", "backward")])
    path = service.dataset_path(cfg, tmp_path, quick=True)
    first = service.load_or_build(cfg, tmp_path, quick=True)  # stand + walk
    man = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**man, "format_version": 1, "id": "stale"}))
    with pytest.raises(ValueError, match="not an adp-dataset v2 manifest"):
        ReferenceDataset(path)
    again = service.load_or_build(cfg, tmp_path, quick=True)
    assert again.manifest["format_version"] == 2 and again.id == first.id and again.names() == first.names()


def test_dataset_cache_is_keyed_by_every_key_that_shapes_a_build(tmp_path: Path) -> None:
    """A changed gait, command grid or dataset.stand_steps gets a cache directory of its own; a key that only
    changes how a build runs (workers) does not; a directory built by another config is refused by name."""
    from common.config import load_config
    from services.dataset import service

    base = load_config(None, [f"dataset.{m}_commands=[]" for m in ("run", "turn", "lateral", "backward")])

    def path(*sets: str) -> Path:
        return service.dataset_path(load_config(None, list(sets)), tmp_path)

    assert path() == tmp_path / "default" and path("dataset.workers=1") == tmp_path / "default"
    assert path("dataset.window=4") == tmp_path / "default-K4"
    keyed = {path("dataset.stand_steps=false"), path("dataset.walk_gait=[0.7, 0.6]"), path("dataset.q_v=5")}
    assert len(keyed) == 3 and all(p.name.startswith("default-") and len(p.name) == 18 for p in keyed)
    assert path("dataset.f_max=1000") == tmp_path / "default"  # 1000 == 1000.0: the same build
    built = service.load_or_build(base, tmp_path, quick=True)  # stand + walk
    steps = dataclasses.replace(base, dataset=dataclasses.replace(base.dataset, stand_steps=False))
    assert service.dataset_path(steps, tmp_path, quick=True) != service.dataset_path(base, tmp_path, quick=True)
    _copy(service.dataset_path(base, tmp_path, quick=True), service.dataset_path(steps, tmp_path, quick=True))
    with pytest.raises(ValueError, match="other values of stand_steps"):
        service.load_or_build(steps, tmp_path, quick=True)
    assert service.load_or_build(base, tmp_path, quick=True).id == built.id  # its own cache still serves


def test_a_cache_under_a_name_its_keys_no_longer_give_moves_to_its_own(tmp_path: Path) -> None:
    """A default changed since a cache was built (session 13: dataset.stand_steps), so the default's name holds
    the old default's build: load_or_build moves it to the name its own keys give (nothing is deleted, and it
    still serves that config) and builds the asked one at the name; a manifest that lacks stand_steps (built
    before the key) counts as quiet stance, as it was."""
    from common.config import load_config
    from common.reference.dataset import build_mismatch
    from services.dataset import service

    only = ["dataset.walk_commands=[[0.5, 0.0, 0.0]]"] + [
        f"dataset.{m}_commands=[]" for m in ("run", "turn", "lateral", "backward")
    ]
    old, new = load_config(None, [*only, "dataset.stand_steps=false"]), load_config(None, only)
    old_path, new_path = (service.dataset_path(c, tmp_path, quick=True) for c in (old, new))
    built = service.load_or_build(old, tmp_path, quick=True)
    man = json.loads((old_path / "manifest.json").read_text())
    before_key = {**man, "config": {k: v for k, v in man["config"].items() if k != "stand_steps"}}
    assert build_mismatch(before_key, old.dataset) == [] and build_mismatch(before_key, new.dataset) == ["stand_steps"]
    old_path.rename(new_path)  # where the old default's build sat
    fresh = service.load_or_build(new, tmp_path, quick=True)
    assert fresh.manifest["config"]["stand_steps"] is True and fresh.id != built.id
    assert service.load_or_build(old, tmp_path, quick=True).id == built.id  # moved back to its own name
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([old_path.name, new_path.name])


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        (dst / f).write_bytes((src / f).read_bytes())
    return dst


def _damage(d: Path, how: str) -> str:
    """Break one file of the dataset copy ``d``; returns that file's name."""
    if how == "truncated_npz":
        data = (d / "windows.npz").read_bytes()
        (d / "windows.npz").write_bytes(data[: len(data) // 2])
        return "windows.npz"
    if how == "half_manifest":
        data = (d / "manifest.json").read_bytes()
        (d / "manifest.json").write_bytes(data[: len(data) // 2])
        return "manifest.json"
    assert how == "missing_npz"
    (d / "trajectories.npz").unlink()
    return "trajectories.npz"


@pytest.mark.parametrize("how", ["truncated_npz", "half_manifest", "missing_npz"])
def test_a_corrupt_dataset_gives_one_error_naming_the_file_and_the_fix(
    quick_dataset: Path, tmp_path: Path, how: str
) -> None:
    from common.reference.dataset import DatasetError

    d = _copy(quick_dataset, tmp_path / "ds")
    name = _damage(d, how)
    with pytest.raises(DatasetError) as info:
        ReferenceDataset(d)
    assert name in str(info.value) and f"adp dataset build --out {d}" in str(info.value)
    res = CliRunner().invoke(app, ["dataset", "inspect", str(d)])
    assert res.exit_code == 2, res.output
    assert name in res.output and "adp dataset build --out" in res.output and "Traceback" not in res.output
