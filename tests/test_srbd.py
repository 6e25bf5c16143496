"""SRBD TO physics (eqs. 2-3) checked on the quick dataset by independent numpy computations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import DatasetConfig
from common.reference.dataset import ReferenceDataset
from common.reference.jobs import srbd_params
from common.reference.srbd import Gait, footholds, nominal_path, solve_srbd_to

M, G, DT, MU = 33.34, 9.81, 0.02, 0.7  # the DatasetConfig defaults (test_srbd_params_come_from_the_config)
W = M * G  # 327.07 N


@pytest.fixture(scope="module")
def ds(quick_dataset: Path) -> ReferenceDataset:
    return ReferenceDataset(quick_dataset)


def test_quick_dataset_covers_all_modes_and_all_solves_succeed(ds: ReferenceDataset) -> None:
    modes = {t["mode"] for t in ds.manifest["trajectories"]}
    assert modes == {"stand", "walk", "run", "turn", "lateral", "backward"}
    assert ds.manifest["failed"] == []
    assert all(t["status"] == "Solve_Succeeded" for t in ds.manifest["trajectories"])


def test_finite_difference_residuals_of_both_srbd_equations(ds: ReferenceDataset) -> None:
    """Tolerance: 1e-5 m g for eq. (2a) and 1e-5 m g * 1 m for eq. (2b) (IPOPT constr_viol_tol 1e-9)."""
    for _, tr in ds.iter_trajectories():
        p, v, L, fL, fR = tr["p_com"], tr["v_com"], tr["L_com"], tr["f_L"], tr["f_R"]
        # eq. (2a): m (v_{k+1} - v_k)/dt = m g + f_L + f_R, with g = (0, 0, -9.81)
        res_a = M * np.diff(v, axis=0) / DT - (np.array([0.0, 0.0, -M * G]) + fL[:-1] + fR[:-1])
        assert np.abs(res_a).max() < 1e-5 * W
        # eq. (2b): (L_{k+1} - L_k)/dt = sum_i (p^i - p) x f^i, explicit cross product components
        rL, rR = tr["p_L"][:-1] - p[:-1], tr["p_R"][:-1] - p[:-1]

        def cross(r: np.ndarray, f: np.ndarray) -> np.ndarray:
            return np.stack(
                [
                    r[:, 1] * f[:, 2] - r[:, 2] * f[:, 1],
                    r[:, 2] * f[:, 0] - r[:, 0] * f[:, 2],
                    r[:, 0] * f[:, 1] - r[:, 1] * f[:, 0],
                ],
                axis=1,
            )

        res_b = np.diff(L, axis=0) / DT - (cross(rL, fL[:-1]) + cross(rR, fR[:-1]))
        assert np.abs(res_b).max() < 1e-5 * W
        # position: zero-order-hold force -> (p_{k+1} - p_k)/dt = (v_k + v_{k+1})/2
        res_p = np.diff(p, axis=0) / DT - 0.5 * (v[1:] + v[:-1])
        assert np.abs(res_p).max() < 1e-6


def test_swing_forces_zero_and_stance_forces_inside_the_cone(ds: ReferenceDataset) -> None:
    for _, tr in ds.iter_trajectories():
        for j, f in enumerate((tr["f_L"], tr["f_R"])):
            c = tr["contact"][:, j] > 0.5
            assert np.abs(f[~c]).max(initial=0.0) < 1e-6 * W  # swing: rho = 0 forces f = 0
            fz, fxy = f[c, 2], np.hypot(f[c, 0], f[c, 1])
            assert fz.min(initial=0.0) > -1e-6 * W
            assert fz.max(initial=0.0) <= 1000.0 + 1e-6  # F_max
            assert (fxy <= MU * fz + 1e-6 * W).all()  # exact cone; the 8-face pyramid lies inside it


def test_mean_heading_velocity_over_whole_periods_matches_command(ds: ReferenceDataset) -> None:
    """Tolerance 0.05 m/s over the steady part (after the cut), averaged over whole gait periods.

    (The quick run keeps ~0.03 m/s of lateral drift left over from its start transient.)
    """
    for entry, tr in ds.iter_trajectories():
        n_per = round(entry["period"] / DT) if entry["mode"] != "stand" else 1
        n = (len(tr["t"]) // n_per) * n_per
        v_h = tr["xi"][:n, 0:2].mean(0)
        np.testing.assert_allclose(v_h, entry["command"][:2], atol=0.05, err_msg=entry["name"])
        assert abs(tr["p_com"][:, 2].mean() - 0.70) < 0.05  # CoM height objective keeps it near h


def test_running_has_flight_and_walking_has_double_support(ds: ReferenceDataset) -> None:
    for entry, tr in ds.iter_trajectories():
        n_contacts = tr["contact"].sum(1)
        if entry["mode"] == "run":
            assert (n_contacts == 0).any() and not (n_contacts == 2).any()
        if entry["mode"] == "walk":
            assert (n_contacts == 2).any() and not (n_contacts == 0).any()


def test_standing_static_equilibrium_hand_computed() -> None:
    # symmetric stance, no command: each foot carries m g / 2 = 163.53 N, no horizontal force, L = 0
    # (rtol 1e-3: R_f trades against Q_z, leaving a sub-millimetre sag that bends f_z by ~0.01 %)
    tr = solve_srbd_to(np.zeros(3), Gait(1.0, 1.0), 30, srbd_params(DatasetConfig(), "stand"))
    # the last 5 knots are cut as in the dataset: with no future cost the solver unloads the feet at the end
    assert tr.success
    np.testing.assert_allclose(tr.f_L[:-5, 2], W / 2, rtol=1e-3)
    np.testing.assert_allclose(tr.f_R[:-5, 2], W / 2, rtol=1e-3)
    assert np.abs(tr.L_com).max() < 1e-6 and np.abs(tr.f_L[:-1, :2]).max() < 1e-3


def test_nominal_path_closed_form_matches_numerical_integration() -> None:
    cmd = np.array([0.5, 0.2, 0.8])
    t = np.linspace(0.0, 2.0, 20001)
    p, yaw = nominal_path(cmd, t, 0.7)
    vx = np.cos(0.8 * t) * 0.5 - np.sin(0.8 * t) * 0.2
    vy = np.sin(0.8 * t) * 0.5 + np.cos(0.8 * t) * 0.2
    dt = t[1] - t[0]
    x_num = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y_num = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    np.testing.assert_allclose(p[:, 0], x_num, atol=1e-7)
    np.testing.assert_allclose(p[:, 1], y_num, atol=1e-7)
    np.testing.assert_allclose(yaw[-1], 1.6)


def test_foothold_schedule_feet_fixed_in_stance_and_apart() -> None:
    params = srbd_params(DatasetConfig(), "walk")
    t = np.arange(200) * DT
    for cmd in ([0.6, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 1.0]):
        pL, pR, c = footholds(np.array(cmd), Gait(0.8, 0.6), t, params)
        for p, j in ((pL, 0), (pR, 1)):
            st = c[:, j] > 0.5
            assert np.all(p[st, 2] == 0.0)
            moving = np.linalg.norm(np.diff(p, axis=0), axis=1) > 0
            assert not (moving & st[1:] & st[:-1]).any()  # a stance foot never slides
        both = (c[:, 0] > 0.5) & (c[:, 1] > 0.5)
        assert np.linalg.norm(pL[both, :2] - pR[both, :2], axis=1).min() >= params.min_stance_width - 1e-9


def test_srbd_params_come_from_the_config() -> None:
    """SRBDParams has no defaults of its own: each field is the dataset key of its name (running: run_q_z /
    run_q_vz for the height terms), so a --set reaches the TO."""
    import dataclasses

    from common.config import load_config
    from common.reference.srbd import SRBDParams

    with pytest.raises(TypeError):
        SRBDParams()  # type: ignore[call-arg]
    cfg = DatasetConfig()
    assert (cfg.mass, cfg.gravity, cfg.dt, cfg.mu) == (M, G, DT, MU)  # the constants this file computes with
    walk = srbd_params(cfg, "walk")
    assert all(getattr(walk, f.name) == getattr(cfg, f.name) for f in dataclasses.fields(SRBDParams))
    run = srbd_params(cfg, "run")
    assert (run.q_z, run.q_vz) == (cfg.run_q_z, cfg.run_q_vz) and (run.q_z, run.q_vz) != (walk.q_z, walk.q_vz)
    assert dataclasses.replace(run, q_z=walk.q_z, q_vz=walk.q_vz) == walk
    tuned = load_config(None, ["dataset.mu=0.5", "dataset.com_height=0.65", "dataset.max_iter=100"]).dataset
    assert (srbd_params(tuned, "stand").mu, srbd_params(tuned, "stand").com_height) == (0.5, 0.65)
    assert srbd_params(tuned, "lateral").max_iter == 100


def test_stand_steps_references_step_in_place_on_the_walking_gait() -> None:
    """dataset.stand_steps: the stand job takes the walking gait at a zero command, so its references alternate
    single support (each foot lifts in turn) while the CoM stays put: mean planar velocity ~ 0 over whole periods,
    and each stance foot carries the whole weight on average, f_z = m g in single support within 10 %."""
    from common.config import config_to_dict
    from common.reference.jobs import make_jobs, solve_job

    cfg = DatasetConfig(stand_steps=True)
    quiet = next(j for j in make_jobs(DatasetConfig(stand_steps=False), quick=True) if j.mode == "stand")
    job = next(j for j in make_jobs(cfg, quick=True) if j.mode == "stand")
    assert (quiet.period, quiet.duty) == (1.0, 1.0) and (job.period, job.duty) == tuple(cfg.walk_gait)
    status, tr = solve_job(job, config_to_dict(cfg))
    assert status["success"], status
    n_contacts = tr["contact"].sum(1)
    assert (n_contacts == 1).any() and (n_contacts == 2).any() and not (n_contacts == 0).any()
    assert tr["contact"][:, 0].min() == 0 and tr["contact"][:, 1].min() == 0  # both feet lift
    n_per = round(job.period / DT)
    n = (len(tr["t"]) // n_per) * n_per
    np.testing.assert_allclose(tr["v_com"][:n, :2].mean(0), 0.0, atol=0.05)
    single = n_contacts[:-1] == 1
    fz = (tr["f_L"][:-1, 2] + tr["f_R"][:-1, 2])[single]
    assert abs(fz.mean() / W - 1.0) < 0.1
