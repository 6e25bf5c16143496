"""The reference set D_dyn (paper Sec. III-B/C): mode x command grid, parallel SRBD solves, features, storage.

A dataset directory holds ``trajectories.npz`` (raw SRBD arrays per trajectory), ``windows.npz`` (flattened
windows, their commands and trajectory index, normaliser stats) and ``manifest.json`` (written last). The dataset
id is a content hash of the arrays. Everything loads with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import DatasetConfig, config_from_dict, config_to_dict
from common.features import (
    FEATURE_GROUPS,
    XI_DIM,
    XI_LAYOUT,
    Z_LAYOUT,
    FeatureStats,
    conditioned_features,
    dynamics_features,
    layout_to_json,
    windows_from_sequence,
)
from common.srbd import Gait, SRBDParams, SRBDTrajectory, solve_srbd_to

FORMAT = "adp-dataset"
FORMAT_VERSION = 1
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
    return (1.0, 1.0) if mode == "stand" else tuple(getattr(cfg, f"{mode}_gait"))  # type: ignore[return-value]


def srbd_params(cfg: DatasetConfig, mode: str) -> SRBDParams:
    """Model and cost constants for one mode (running softens the height terms, see docs/dataset.md)."""
    q_z, q_vz = (cfg.run_q_z, cfg.run_q_vz) if mode == "run" else (cfg.q_z, cfg.q_vz)
    return SRBDParams(mass=cfg.mass, gravity=cfg.gravity, dt=cfg.dt, com_height=cfg.com_height, mu=cfg.mu,
                      f_max=cfg.f_max, stance_width=cfg.stance_width, min_stance_width=cfg.min_stance_width,
                      swing_height=cfg.swing_height, q_v=cfg.q_v, q_L=cfg.q_L, r_f=cfg.r_f, q_z=q_z, q_vz=q_vz,
                      max_iter=cfg.max_iter)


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
        if mode == "stand":
            horizon = cfg.stand_horizon_s * (0.5 if quick else 1.0)
            cut_start, cut_end = round(0.25 * horizon / cfg.dt), max(1, round(0.1 * horizon / cfg.dt))
        else:
            horizon = (cfg.quick_horizon_periods if quick else cfg.horizon_periods) * period
            cut_start = round(cfg.cut_start_periods * period / cfg.dt)
            cut_end = max(1, round(cfg.cut_end_periods * period / cfg.dt))  # always drop the unconstrained last knot
        n = round(horizon / cfg.dt) + 1
        if n - cut_start - cut_end < cfg.window:
            raise ValueError(f"dataset horizon of mode '{mode}' leaves fewer than K={cfg.window} steps after cuts")
        for c in commands:
            cmd = (float(c[0]), float(c[1]), float(c[2]))
            jobs.append(Job(job_name(mode, cmd), mode, cmd, float(period), float(duty), n, cut_start, cut_end))
    return jobs


def reference_features(traj: SRBDTrajectory, mass: float, gravity: float) -> np.ndarray:
    """xi_t [T, 22] of an SRBD trajectory: heading = integrated command yaw, yaw rate = omega_z^cmd."""
    z = dynamics_features(v_com_w=traj.v_com, L_com_w=traj.L_com, Ldot_com_w=traj.Ldot(), f_L_w=traj.f_L,
                          f_R_w=traj.f_R, contact=traj.contact, yaw=traj.yaw, mass=mass, gravity=gravity)
    return conditioned_features(z, np.broadcast_to(traj.command, (len(traj.t), 3)), traj.command[2])


def solve_job(job: Job, cfg_table: dict[str, Any]) -> tuple[str, dict[str, Any], bytes]:
    """Worker: solve one job, cut it; returns (name, status dict, npz bytes of the raw arrays).

    Results cross the process boundary as plain dicts and npz bytes (decoded with allow_pickle=False), so no
    numpy object is unpickled by the parent.
    """
    cfg = config_from_dict({"dataset": cfg_table}).dataset
    traj = solve_srbd_to(np.array(job.command), Gait(job.period, job.duty), job.n_knots, srbd_params(cfg, job.mode))
    cut = traj.slice(job.cut_start, job.n_knots - job.cut_end)
    arrays = {f: getattr(cut, f) for f in RAW_FIELDS}
    finite = all(bool(np.isfinite(a).all()) for a in arrays.values())
    status = {"status": traj.status, "success": bool(traj.success and finite), "iterations": traj.iterations,
              "solve_time_s": traj.solve_time_s, "cost": traj.cost if np.isfinite(traj.cost) else None,
              "finite": finite}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return job.name, status, buf.getvalue()


def _cfg_table(cfg: DatasetConfig) -> dict[str, Any]:
    return config_to_dict(cfg)


def content_hash(arrays: Mapping[str, np.ndarray], extra: Mapping[str, Any]) -> str:
    """sha256 over sorted (name, dtype, shape, bytes) of the arrays and the JSON of ``extra``; first 16 hex."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()[:16]


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def build_dataset(
    cfg: DatasetConfig, out: str | Path, *, quick: bool = False, workers: int | None = None,
    on_done: Callable[[str, bool, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Solve the grid in parallel processes, drop failed solves (listed by name), write the dataset; returns manifest.

    ``on_done(name, ok, status)`` is called as each solve finishes (the CLI drives a progress bar with it).
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = make_jobs(cfg, quick=quick)
    table = _cfg_table(cfg)
    results: dict[str, tuple[dict[str, Any], bytes]] = {}
    n_workers = max(1, min(workers or cfg.workers, len(jobs)))

    def record(job: Job, get: Callable[[], tuple[str, dict[str, Any], bytes]]) -> None:
        try:
            name, status, blob = get()
        except Exception as e:  # a crashed solve is reported by name, never kept
            name, status, blob = job.name, {"status": f"error: {e!r}", "success": False}, b""
        results[name] = (status, blob)
        if on_done is not None:
            on_done(name, bool(status["success"]), status)

    if n_workers == 1:  # in-process: no start-up cost, and the solver cache is shared across jobs
        for job in jobs:
            record(job, lambda job=job: solve_job(job, table))  # type: ignore[misc]
    else:
        # spawn: a forked child of a process holding zenoh/torch threads can deadlock
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(solve_job, j, table): j for j in jobs}
            for fut in as_completed(futures):
                record(futures[fut], fut.result)
    raw: dict[str, np.ndarray] = {}
    win_parts, cmd_parts, idx_parts = [], [], []
    entries: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    offset = 0
    for job in jobs:  # grid order, not completion order: the content hash must not depend on scheduling
        status, blob = results[job.name]
        if not status["success"]:
            failed.append({"name": job.name, "mode": job.mode, "command": list(job.command), **status})
            continue
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
        traj = SRBDTrajectory(command=np.array(job.command), **arrays)  # type: ignore[arg-type]
        xi = reference_features(traj, cfg.mass, cfg.gravity)  # [T, 22]
        w = windows_from_sequence(xi, cfg.window)  # [T-K+1, K*22]
        ti = len(entries)
        for k, a in arrays.items():
            raw[f"{job.name}/{k}"] = a
        raw[f"{job.name}/command"] = np.array(job.command)
        raw[f"{job.name}/xi"] = xi
        win_parts.append(w.astype(np.float32))
        cmd_parts.append(np.broadcast_to(np.array(job.command, np.float32), (len(w), 3)))
        idx_parts.append(np.full(len(w), ti, np.int32))
        entries.append({"name": job.name, "mode": job.mode, "command": list(job.command), "period": job.period,
                        "duty": job.duty, "n_steps": int(len(xi)), "n_windows": int(len(w)),
                        "window_offset": offset, **status})
        offset += len(w)
    if not entries:
        raise RuntimeError(f"every solve failed: {[f['name'] for f in failed]}")
    windows = np.concatenate(win_parts)  # [N_w, K*22]
    stats = FeatureStats.from_windows(windows, std_floor=cfg.std_floor)
    win_arrays = {"windows": windows, "command": np.concatenate(cmd_parts), "traj_index": np.concatenate(idx_parts),
                  "stats_mean": stats.mean, "stats_std": stats.std}
    meta = {"K": cfg.window, "xi_dim": XI_DIM, "quick": quick, "config": table}
    ds_id = content_hash({**raw, **win_arrays}, meta)
    _atomic_write(out / "trajectories.npz", _npz_bytes(raw))
    _atomic_write(out / "windows.npz", _npz_bytes(win_arrays))
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "id": ds_id, "created_unix": time.time(),
        "K": cfg.window, "xi_dim": XI_DIM, "window_dim": cfg.window * XI_DIM, "quick": quick,
        "xi_layout": layout_to_json(XI_LAYOUT), "z_layout": layout_to_json(Z_LAYOUT),
        "feature_groups": {k: list(v) for k, v in FEATURE_GROUPS.items()},
        "mass": cfg.mass, "gravity": cfg.gravity, "dt": cfg.dt, "n_windows": int(len(windows)),
        "n_trajectories": len(entries), "trajectories": entries, "failed": failed,
        "build_time_s": time.perf_counter() - t0, "workers": n_workers, "config": table,
        "files": {"trajectories": "trajectories.npz", "windows": "windows.npz"},
        "stats_std_floor": cfg.std_floor,
    }
    _atomic_write(out / "manifest.json", json.dumps(manifest, indent=1).encode())
    return manifest


class ReferenceDataset:
    """A loaded dataset directory: windows [N, K*F] float32, their commands [N, 3], stats, raw trajectories."""

    def __init__(self, path: str | Path, *, verify: bool = True) -> None:
        self.path = Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise FileNotFoundError(f"no dataset at '{self.path}' (manifest.json missing)")
        self.manifest: dict[str, Any] = json.loads(mpath.read_text())
        if self.manifest.get("format") != FORMAT or self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"'{mpath}' is not an {FORMAT} v{FORMAT_VERSION} manifest")
        with np.load(self.path / "windows.npz", allow_pickle=False) as z:
            self._win = {k: np.asarray(z[k]) for k in z.files}
        with np.load(self.path / "trajectories.npz", allow_pickle=False) as z:
            self._raw = {k: np.asarray(z[k]) for k in z.files}
        if verify:
            meta = {"K": self.manifest["K"], "xi_dim": self.manifest["xi_dim"], "quick": self.manifest["quick"],
                    "config": self.manifest["config"]}
            got = content_hash({**self._raw, **self._win}, meta)
            if got != self.manifest["id"]:
                raise ValueError(f"dataset '{self.path}' content hash {got} != manifest id {self.manifest['id']}")
        self.windows: np.ndarray = self._win["windows"]  # [N, K*F]
        self.commands: np.ndarray = self._win["command"]  # [N, 3]
        self.traj_index: np.ndarray = self._win["traj_index"]  # [N]
        self.stats = FeatureStats(mean=self._win["stats_mean"], std=self._win["stats_std"])

    @property
    def id(self) -> str:
        return str(self.manifest["id"])

    @property
    def K(self) -> int:
        return int(self.manifest["K"])

    def names(self) -> list[str]:
        return [t["name"] for t in self.manifest["trajectories"]]

    def trajectory(self, name: str) -> dict[str, np.ndarray]:
        """Raw SRBD arrays and xi of one trajectory (keys: RAW_FIELDS, 'command', 'xi')."""
        if name not in self.names():
            raise KeyError(f"unknown trajectory '{name}'")
        prefix = f"{name}/"
        return {k[len(prefix):]: v for k, v in self._raw.items() if k.startswith(prefix)}

    def iter_trajectories(self) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray]]]:
        for entry in self.manifest["trajectories"]:
            yield entry, self.trajectory(entry["name"])

    def select(self, command_lo: np.ndarray | None = None, command_hi: np.ndarray | None = None) -> np.ndarray:
        """Indices of windows whose command lies in [lo, hi] (inclusive, per component)."""
        keep = np.ones(len(self.windows), dtype=bool)
        if command_lo is not None:
            keep &= (self.commands >= np.asarray(command_lo, np.float32) - 1e-6).all(1)
        if command_hi is not None:
            keep &= (self.commands <= np.asarray(command_hi, np.float32) + 1e-6).all(1)
        return np.flatnonzero(keep)

    def sample(self, rng: np.random.Generator, n: int, command_lo: np.ndarray | None = None,
               command_hi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """n windows drawn uniformly (with replacement) from those in the command range: ([n, K*F], [n, 3])."""
        idx = self.select(command_lo, command_hi)
        if len(idx) == 0:
            raise ValueError(f"command range [{command_lo}, {command_hi}] holds no reference windows")
        pick = idx[rng.integers(0, len(idx), size=n)]
        return self.windows[pick], self.commands[pick]

    def cluster_stats(self, std_floor: float | None = None) -> dict[str, np.ndarray]:
        """Per-trajectory (command cluster) centres [C, 3], window mean and std [C, D] (Dynamics Reward, eq. 9)."""
        floor = float(self.manifest["stats_std_floor"]) if std_floor is None else std_floor
        C = len(self.manifest["trajectories"])
        centres = np.array([t["command"] for t in self.manifest["trajectories"]], np.float64)
        mean = np.stack([self.windows[self.traj_index == c].mean(0) for c in range(C)])
        std = np.stack([np.maximum(self.windows[self.traj_index == c].std(0), floor) for c in range(C)])
        return {"centres": centres, "mean": mean, "std": std}


def config_from_manifest(manifest: Mapping[str, Any]) -> DatasetConfig:
    """The DatasetConfig a dataset was built with."""
    known = {f.name for f in dataclasses.fields(DatasetConfig)}
    return config_from_dict({"dataset": {k: v for k, v in manifest["config"].items() if k in known}}).dataset
