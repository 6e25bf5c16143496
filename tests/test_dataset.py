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
from common.dataset import ReferenceDataset, build_dataset, make_jobs, reference_features
from common.features import XI_LAYOUT, FeatureStats, layout_to_json, windows_from_sequence
from common.srbd import SRBDTrajectory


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
        T = entry["n_steps"]
        assert tr["xi"].shape == (T, 22) and tr["p_com"].shape == (T, 3) and tr["contact"].shape == (T, 2)
        assert entry["n_windows"] == T - 8 + 1
        # stored windows are the windows of the stored xi, at the recorded offset
        a = entry["window_offset"]
        np.testing.assert_allclose(ds.windows[a:a + entry["n_windows"]],
                                   windows_from_sequence(tr["xi"], 8).astype(np.float32))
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
    cfg = dataclasses.replace(DatasetConfig(), max_iter=15, run_commands=(), turn_commands=(), lateral_commands=(),
                              backward_commands=(), walk_commands=((0.5, 0.0, 0.0),))
    man = build_dataset(cfg, tmp_path, quick=True, workers=1)
    assert [t["name"] for t in man["trajectories"]] == ["stand_vx+0.00_vy+0.00_wz+0.00"]
    assert [(f["name"], f["status"]) for f in man["failed"]] == [
        ("walk_vx+0.50_vy+0.00_wz+0.00", "Maximum_Iterations_Exceeded")]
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
    res = runner.invoke(app, ["dataset", "plot", str(quick_dataset), "--out", str(tmp_path),
                              "--only", "run_vx+1.50_vy+0.00_wz+0.00"])
    assert res.exit_code == 0, res.output
    png = tmp_path / "run_vx+1.50_vy+0.00_wz+0.00.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
