"""The TO job grid of D_dyn: one SRBD solve per (mode, command), and its dynamics-feature frames.

``solve_job`` is what the builder runs, in this process or in a ``common.reference.dataset_worker`` child; both
import it from here, so the dataset and its workers do not import each other.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from common.config import DatasetConfig, section_from_dict
from common.prior.features import conditioned_features, dynamics_features
from common.reference.srbd import Gait, SRBDParams, SRBDTrajectory, solve_srbd_to

MODES: tuple[str, ...] = ("stand", "walk", "run", "turn", "lateral", "backward")
RAW_FIELDS: tuple[str, ...] = ("t", "p_com", "v_com", "L_com", "p_L", "p_R", "f_L", "f_R", "contact", "yaw")


@dataclass(frozen=True)
class Job:
    """One TO solve of the grid: a mode, its gait, one command and the horizon."""

    name: str
    mode: str
    command: tuple[float, float, float]
    period: float
    duty: float
    n_knots: int
    cut_start: int
    cut_end: int


def _mode_gait(cfg: DatasetConfig, mode: str) -> tuple[float, float]:
    """(period s, duty) of a mode: the stand mode is quiet stance (duty 1), or with ``stand_steps`` the walking
    gait at a zero command (stepping in place)."""
    if mode == "stand":
        return tuple(cfg.walk_gait) if cfg.stand_steps else (1.0, 1.0)  # type: ignore[return-value]
    return tuple(getattr(cfg, f"{mode}_gait"))  # type: ignore[return-value]


def srbd_params(cfg: DatasetConfig, mode: str) -> SRBDParams:
    """Model and cost constants for one mode: every SRBDParams field is the dataset key of its name, except that
    running takes ``run_q_z`` / ``run_q_vz`` for the height terms (see docs/dataset.md)."""
    values = {f.name: getattr(cfg, f.name) for f in fields(SRBDParams)}
    if mode == "run":
        values.update(q_z=cfg.run_q_z, q_vz=cfg.run_q_vz)
    return SRBDParams(**values)


def job_name(mode: str, command: tuple[float, float, float]) -> str:
    return f"{mode}_vx{command[0]:+.2f}_vy{command[1]:+.2f}_wz{command[2]:+.2f}"


def make_jobs(cfg: DatasetConfig, quick: bool = False) -> list[Job]:
    """The grid of modes x commands; ``quick``: first command of each mode on a shorter horizon."""
    jobs = []
    for mode in MODES:
        commands = list(getattr(cfg, f"{mode}_commands"))
        if quick:
            commands = commands[:1]
        period, duty = _mode_gait(cfg, mode)
        if mode == "stand" and not cfg.stand_steps:  # quiet stance: no gait period to count the horizon in
            horizon = cfg.stand_horizon_s * (0.5 if quick else 1.0)
            cut_start, cut_end = round(0.25 * horizon / cfg.dt), max(1, round(0.1 * horizon / cfg.dt))
        else:
            horizon = (cfg.quick_horizon_periods if quick else cfg.horizon_periods) * period
            cut_start = round(cfg.cut_start_periods * period / cfg.dt)
            cut_end = max(1, round(cfg.cut_end_periods * period / cfg.dt))  # always drop the unconstrained last knot
        n = round(horizon / cfg.dt) + 1
        if n - cut_start - cut_end - 1 < cfg.window:  # T cut knots give T - 1 feature frames
            raise ValueError(f"dataset horizon of mode '{mode}' leaves fewer than K={cfg.window} steps after cuts")
        for c in commands:
            cmd = (float(c[0]), float(c[1]), float(c[2]))
            jobs.append(Job(job_name(mode, cmd), mode, cmd, float(period), float(duty), n, cut_start, cut_end))
    return jobs


def reference_features(traj: SRBDTrajectory, mass: float, gravity: float) -> np.ndarray:
    """xi [T-1, 22] of an SRBD trajectory on T knots, under the frame timing of ``common.prior.features``.

    Frame k (knots k = 1..T-1) = v_k, L_k, yaw_k and the command, with the force f_{k-1}, contact c_{k-1} and
    L-dot_{k-1} = sum_i (p^i_{k-1} - p_{k-1}) x f^i_{k-1} that drove knot k-1 -> k (eq. 2b; equal to
    (L_k - L_{k-1}) / dt under the Euler integration): the pairing a rollout frame has (state after the control
    step, forces over it). Knot 0 has no incoming force and gives no frame. Heading = the integrated command yaw,
    yaw rate = omega_z^cmd.
    """
    Ldot = traj.Ldot()  # [T, 3], the rate over [k, k+1)
    z = dynamics_features(
        v_com_w=traj.v_com[1:],
        L_com_w=traj.L_com[1:],
        Ldot_com_w=Ldot[:-1],
        f_L_w=traj.f_L[:-1],
        f_R_w=traj.f_R[:-1],
        contact=traj.contact[:-1],
        yaw=traj.yaw[1:],
        mass=mass,
        gravity=gravity,
    )  # [T-1, 16]
    return conditioned_features(z, np.broadcast_to(traj.command, (len(traj.t) - 1, 3)), traj.command[2])


def solve_job(job: Job, cfg_table: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Solve one job (eq. 3) and cut it; returns (JSON-able status dict, raw arrays RAW_FIELDS -> [T, ...]).

    Runs in this process (workers=1) or in a ``common.reference.dataset_worker`` child, which writes both out as files.
    """
    cfg = section_from_dict(DatasetConfig, cfg_table, "dataset")
    traj = solve_srbd_to(np.array(job.command), Gait(job.period, job.duty), job.n_knots, srbd_params(cfg, job.mode))
    cut = traj.slice(job.cut_start, job.n_knots - job.cut_end)
    arrays = {f: getattr(cut, f) for f in RAW_FIELDS}
    finite = all(bool(np.isfinite(a).all()) for a in arrays.values())
    status = {
        "status": traj.status,
        "success": bool(traj.success and finite),
        "iterations": traj.iterations,
        "solve_time_s": traj.solve_time_s,
        "cost": traj.cost if np.isfinite(traj.cost) else None,
        "finite": finite,
    }
    return status, arrays
