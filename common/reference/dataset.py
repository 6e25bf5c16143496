"""The reference set D_dyn (paper Sec. III-B/C): mode x command grid, parallel SRBD solves, features, storage.

A dataset directory holds ``trajectories.npz`` (raw SRBD arrays per trajectory), ``windows.npz`` (flattened
windows, their commands and trajectory index, normaliser stats) and ``manifest.json`` (written last). The dataset
id is a content hash of the arrays. Everything loads with ``allow_pickle=False``. Parallel solves run in
``common.reference.dataset_worker`` child processes that take JSON jobs and hand back npz + JSON files: no
pickle crosses the process boundary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from common.config import DatasetConfig, config_to_dict, fill_stored, section_from_dict
from common.prior.features import (
    FEATURE_GROUPS,
    XI_DIM,
    XI_LAYOUT,
    Z_LAYOUT,
    FeatureStats,
    layout_to_json,
    windows_from_sequence,
)
from common.reference.dataset_worker import BuildCancelled, Result, cancelled, failure, solve_in_workers
from common.reference.jobs import Job, make_jobs, reference_features, solve_job
from common.reference.srbd import SRBDTrajectory
from common.store.atomic import atomic_write_bytes, atomic_write_text, npz_bytes

FORMAT = "adp-dataset"
FORMAT_VERSION = 2  # 2: frame k pairs v_k, L_k with the force over [k-1, k) (common.prior.features timing)


def command_range_indices(
    commands: np.ndarray, command_lo: np.ndarray | None = None, command_hi: np.ndarray | None = None
) -> np.ndarray:
    """Indices of rows of ``commands`` [N, 3] inside [lo, hi] (inclusive per component, 1e-6 slack)."""
    keep = np.ones(len(commands), dtype=bool)
    if command_lo is not None:
        keep &= (commands >= np.asarray(command_lo, np.float32) - 1e-6).all(1)
    if command_hi is not None:
        keep &= (commands <= np.asarray(command_hi, np.float32) + 1e-6).all(1)
    return np.flatnonzero(keep)


def sample_in_range(
    rng: np.random.Generator,
    windows: np.ndarray,
    commands: np.ndarray,
    n: int,
    command_lo: np.ndarray | None = None,
    command_hi: np.ndarray | None = None,
    *,
    what: str = "reference windows",
) -> tuple[np.ndarray, np.ndarray]:
    """n rows drawn uniformly (with replacement) from those whose command is in [lo, hi]: (windows [n, W],
    commands [n, 3]); ValueError naming ``what`` when the range holds none."""
    idx = command_range_indices(commands, command_lo, command_hi)
    if len(idx) == 0:
        raise ValueError(f"command range [{command_lo}, {command_hi}] holds no {what}")
    pick = idx[rng.integers(0, len(idx), size=n)]
    return windows[pick], commands[pick]


def _cfg_table(cfg: DatasetConfig) -> dict[str, Any]:
    return config_to_dict(cfg)


# dataset keys that change how a build runs or how it is served, not what it writes
RUNTIME_KEYS = frozenset({"workers", "max_batch", "dir"})


def build_table(cfg: DatasetConfig) -> dict[str, Any]:
    """The keys of ``cfg`` that decide what a build writes (every dataset key but ``RUNTIME_KEYS``)."""
    return {k: v for k, v in _cfg_table(cfg).items() if k not in RUNTIME_KEYS}


def build_fingerprint(cfg: DatasetConfig) -> str:
    """A short digest of ``build_table(cfg)``: two configs share it iff they build the same dataset."""
    return hashlib.sha256(json.dumps(_canon_table(build_table(cfg)), sort_keys=True).encode()).hexdigest()[:10]


def _canon_table(t: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _canon(v) for k, v in t.items()}


def build_mismatch(manifest: Mapping[str, Any], cfg: DatasetConfig) -> list[str]:
    """The build keys whose value in a dataset's manifest differs from ``cfg``'s. A key the manifest lacks (one
    added after it was built) counts at the value every build before the key had: its
    ``common.config.STORED_BEFORE_KEY`` value where its default has changed since, else its default."""
    built = {**build_table(DatasetConfig()), **fill_stored(dict(manifest.get("config", {})), "dataset")}
    want = build_table(cfg)
    return sorted(k for k in want if _canon(built.get(k)) != _canon(want[k]))


def _canon(v: Any) -> Any:
    """A value as compared across a manifest and a config: numbers as floats, sequences as lists."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, int | float):
        return float(v)
    if isinstance(v, list | tuple):
        return [_canon(x) for x in v]
    return v


def content_hash(arrays: Mapping[str, np.ndarray], extra: Mapping[str, Any]) -> str:
    """sha256 over sorted (name, dtype, shape, bytes) of the arrays and the JSON of ``extra``; first 16 hex."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()[:16]


def build_dataset(
    cfg: DatasetConfig,
    out: str | Path,
    *,
    quick: bool = False,
    workers: int | None = None,
    on_done: Callable[[str, bool, dict[str, Any]], None] | None = None,
    stop: threading.Event | None = None,
) -> dict[str, Any]:
    """Solve the grid in parallel processes, drop failed solves (listed by name), write the dataset; returns manifest.

    ``workers`` > 1: that many ``common.reference.dataset_worker`` children (JSON jobs in, npz + JSON status files
    out in a scratch directory under ``out``, removed afterwards); 1: in this process. A crashed child, a missing or
    unreadable result file count as a failed solve. ``on_done(name, ok, status)`` is called as each solve finishes
    (the CLI drives a progress bar with it). Results are assembled in grid order whatever the completion order.

    ``stop`` (the service passes ``rt.stop``): checked between jobs (in-process) or every
    ``dataset_worker.STOP_POLL_S`` (workers, mid-solve too); once set, the children are terminated, the scratch
    directory removed, ``out`` left as it was (removed if this call created it), and ``BuildCancelled`` raised.
    """
    t0 = time.perf_counter()
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _build(cfg, out, t0, quick=quick, workers=workers, on_done=on_done, stop=stop)
    except BuildCancelled:
        if created:
            with contextlib.suppress(OSError):  # only if empty: never remove anything but our own directory
                out.rmdir()
        raise


def _build(
    cfg: DatasetConfig,
    out: Path,
    t0: float,
    *,
    quick: bool,
    workers: int | None,
    on_done: Callable[[str, bool, dict[str, Any]], None] | None,
    stop: threading.Event | None,
) -> dict[str, Any]:
    """The body of ``build_dataset`` (``out`` exists)."""
    jobs = make_jobs(cfg, quick=quick)
    table = _cfg_table(cfg)
    results: dict[str, Result] = {}
    n_workers = max(1, min(workers or cfg.workers, len(jobs)))

    def record(job: Job, result: Result) -> None:
        if result[1] is None:
            result[0]["success"] = False  # no arrays, never kept
        results[job.name] = result
        if on_done is not None:
            on_done(job.name, bool(result[0]["success"]), result[0])

    if n_workers == 1:  # in-process: no start-up cost, and the solver cache is shared across jobs
        for n, job in enumerate(jobs):
            if (cancel := cancelled(stop, n, len(jobs))) is not None:
                raise cancel
            try:
                record(job, solve_job(job, table))
            except Exception as e:  # a crashed solve is reported by name, never kept
                record(job, failure(f"error: {e!r}"))
    else:
        scratch = Path(tempfile.mkdtemp(dir=out, prefix=".solves-"))
        try:
            solve_in_workers(
                [asdict(j) for j in jobs], table, n_workers, scratch, lambda i, result: record(jobs[i], result), stop
            )
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    raw: dict[str, np.ndarray] = {}
    win_parts, cmd_parts, idx_parts = [], [], []
    entries: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    offset = 0
    for job in jobs:  # grid order, not completion order: the content hash must not depend on scheduling
        status, arrays = results[job.name]
        if not status["success"] or arrays is None:
            failed.append({"name": job.name, "mode": job.mode, "command": list(job.command), **status})
            continue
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
        entries.append(
            {
                "name": job.name,
                "mode": job.mode,
                "command": list(job.command),
                "period": job.period,
                "duty": job.duty,
                "n_steps": int(len(xi)),
                "n_windows": int(len(w)),
                "window_offset": offset,
                **status,
            }
        )
        offset += len(w)
    if not entries:
        raise RuntimeError(f"every solve failed: {[f['name'] for f in failed]}")
    windows = np.concatenate(win_parts)  # [N_w, K*22]
    stats = FeatureStats.from_windows(windows, std_floor=cfg.std_floor)
    win_arrays = {
        "windows": windows,
        "command": np.concatenate(cmd_parts),
        "traj_index": np.concatenate(idx_parts),
        "stats_mean": stats.mean,
        "stats_std": stats.std,
    }
    meta = {"K": cfg.window, "xi_dim": XI_DIM, "quick": quick, "config": table}
    ds_id = content_hash({**raw, **win_arrays}, meta)
    atomic_write_bytes(out / "trajectories.npz", npz_bytes(raw))
    atomic_write_bytes(out / "windows.npz", npz_bytes(win_arrays))
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "id": ds_id,
        "created_unix": time.time(),
        "K": cfg.window,
        "xi_dim": XI_DIM,
        "window_dim": cfg.window * XI_DIM,
        "quick": quick,
        "xi_layout": layout_to_json(XI_LAYOUT),
        "z_layout": layout_to_json(Z_LAYOUT),
        "feature_groups": {k: list(v) for k, v in FEATURE_GROUPS.items()},
        "mass": cfg.mass,
        "gravity": cfg.gravity,
        "dt": cfg.dt,
        "n_windows": int(len(windows)),
        "n_trajectories": len(entries),
        "trajectories": entries,
        "failed": failed,
        "build_time_s": time.perf_counter() - t0,
        "workers": n_workers,
        "config": table,
        "files": {"trajectories": "trajectories.npz", "windows": "windows.npz"},
        "stats_std_floor": cfg.std_floor,
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1))
    return manifest


class DatasetError(ValueError):
    """A dataset directory is missing, incomplete or corrupt: the message names the file and the fix."""

    def __init__(self, path: str | Path, problem: str, directory: str | Path | None = None) -> None:
        d = Path(directory) if directory is not None else Path(path).parent
        super().__init__(f"dataset '{path}': {problem}; rebuild the dataset with `adp dataset build --out {d}`")
        self.path, self.problem = Path(path), problem


def _load_npz(path: Path, directory: Path) -> dict[str, np.ndarray]:
    """Every array of ``path`` (read fully now, so a truncated member fails here, not at first use)."""
    if not path.is_file():
        raise DatasetError(path, "missing", directory)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # BadZipFile, EOFError, ValueError (pickled object), OSError, zlib.error...
        raise DatasetError(path, f"unreadable or truncated ({type(e).__name__}: {e})", directory) from e


class ReferenceDataset:
    """A loaded dataset directory: windows [N, K*F] float32, their commands [N, 3], stats, raw trajectories.

    Any missing, truncated or inconsistent file raises ``DatasetError`` (a ValueError) naming the file and the
    fix; a directory without a manifest raises FileNotFoundError (no dataset there: ``load_or_build`` builds)."""

    def __init__(self, path: str | Path, *, verify: bool = True) -> None:
        self.path = Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise FileNotFoundError(
                f"no dataset at '{self.path}' (manifest.json missing); build one with "
                f"`adp dataset build --out {self.path}`"
            )
        try:
            manifest = json.loads(mpath.read_bytes())
        except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            raise DatasetError(mpath, f"not valid JSON ({type(e).__name__}: {e})", self.path) from e
        if not isinstance(manifest, dict):
            raise DatasetError(mpath, f"holds a JSON {type(manifest).__name__}, not an object", self.path)
        self.manifest: dict[str, Any] = manifest
        if self.manifest.get("format") != FORMAT or self.manifest.get("format_version") != FORMAT_VERSION:
            raise DatasetError(mpath, f"not an {FORMAT} v{FORMAT_VERSION} manifest", self.path)
        self._win = _load_npz(self.path / "windows.npz", self.path)
        self._raw = _load_npz(self.path / "trajectories.npz", self.path)
        absent = [
            k
            for k in ("id", "K", "xi_dim", "quick", "config", "trajectories", "stats_std_floor")
            if k not in self.manifest
        ]
        if absent:
            raise DatasetError(mpath, f"lacks the fields {absent}", self.path)
        meta = {
            "K": self.manifest["K"],
            "xi_dim": self.manifest["xi_dim"],
            "quick": self.manifest["quick"],
            "config": self.manifest["config"],
        }
        missing = [k for k in ("windows", "command", "traj_index", "stats_mean", "stats_std") if k not in self._win]
        if missing:
            raise DatasetError(self.path / "windows.npz", f"lacks the arrays {missing}", self.path)
        if verify:
            got = content_hash({**self._raw, **self._win}, meta)
            if got != self.manifest["id"]:
                raise DatasetError(self.path, f"content hash {got} != manifest id {self.manifest['id']}", self.path)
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
        return {k[len(prefix) :]: v for k, v in self._raw.items() if k.startswith(prefix)}

    def iter_trajectories(self) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray]]]:
        for entry in self.manifest["trajectories"]:
            yield entry, self.trajectory(entry["name"])

    def select(self, command_lo: np.ndarray | None = None, command_hi: np.ndarray | None = None) -> np.ndarray:
        """Indices of windows whose command lies in [lo, hi] (inclusive, per component)."""
        return command_range_indices(self.commands, command_lo, command_hi)

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        command_lo: np.ndarray | None = None,
        command_hi: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """n windows drawn uniformly (with replacement) from those in the command range: ([n, K*F], [n, 3])."""
        return sample_in_range(rng, self.windows, self.commands, n, command_lo, command_hi)

    def cluster_stats(self, std_floor: float | None = None) -> dict[str, np.ndarray]:
        """Per-trajectory (command cluster) centres [C, 3], window mean and std [C, D] (Dynamics Reward, eq. 11)."""
        floor = float(self.manifest["stats_std_floor"]) if std_floor is None else std_floor
        C = len(self.manifest["trajectories"])
        centres = np.array([t["command"] for t in self.manifest["trajectories"]], np.float64)
        mean = np.stack([self.windows[self.traj_index == c].mean(0) for c in range(C)])
        std = np.stack([np.maximum(self.windows[self.traj_index == c].std(0), floor) for c in range(C)])
        return {"centres": centres, "mean": mean, "std": std}


def config_from_manifest(manifest: Mapping[str, Any]) -> DatasetConfig:
    """The DatasetConfig a dataset was built with."""
    known = {f.name for f in dataclasses.fields(DatasetConfig)}
    table = fill_stored(manifest["config"], "dataset")  # keys it predates: the values it was built with
    return section_from_dict(DatasetConfig, {k: v for k, v in table.items() if k in known}, "dataset")
