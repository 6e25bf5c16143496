"""AMP baseline reference sidecar of a dataset directory: ``kinematic_windows.npz`` + ``kinematic_windows.json``.

``build_kinematic_windows`` runs the whole-body IK of ``common.reference.kinematic`` (paper Sec. IV, Experiments)
over every SRBD trajectory of a dataset and writes the K-step windows of AMP kinematic features (76 dims per frame)
with their normaliser and a content hash; ``load_kinematic_windows`` reads them back, refusing a sidecar of another
dataset id or a corrupt one. File format and decisions: docs/amp.md.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.config import RobotConfig
from common.prior.features import (
    AMP_WINDOW,
    KIN_DIM,
    KIN_LAYOUT,
    FeatureStats,
    layout_to_json,
    windows_from_sequence,
)
from common.reference.dataset import ReferenceDataset, config_from_manifest, content_hash
from common.reference.kinematic import (
    EE_ORDER,
    IKParams,
    kinematic_reference,
    residual_summary,
    worst_residual,
)
from common.robot.model import load_model
from common.store.atomic import atomic_write_bytes, atomic_write_text, npz_bytes

FORMAT = "adp-kinematic-windows"
FORMAT_VERSION = 1
WINDOWS_FILE = "kinematic_windows.npz"
META_FILE = "kinematic_windows.json"


def _dataset_id(dataset_dir: Path) -> str:
    mpath = dataset_dir / "manifest.json"
    if not mpath.is_file():
        raise FileNotFoundError(f"no dataset at '{dataset_dir}' (manifest.json missing)")
    return str(json.loads(mpath.read_text())["id"])


def build_kinematic_windows(
    dataset_dir: str | Path,
    *,
    K: int | None = None,
    robot: RobotConfig | None = None,
    params: IKParams | None = None,
    max_residual: float = 0.02,
    on_done: Callable[[str, bool, dict[str, float]], None] | None = None,
) -> Path:
    """IK every trajectory of a dataset, window its AMP features, write ``kinematic_windows.npz`` + ``.json``.

    K defaults to ``AMP_WINDOW`` (2, the actor's kinematic window); any K works. ``params`` defaults to
    ``IKParams()``. A trajectory whose worst CoM or foot residual exceeds ``max_residual`` (m) is reported by name
    in the JSON ('failed') and left out. ``on_done(name, ok, summary)`` runs after each trajectory (the CLI's
    progress bar). Returns the npz path.
    """
    import mujoco  # noqa: F401 (fail early if missing)

    t0 = time.perf_counter()
    ds = ReferenceDataset(dataset_dir)
    K = AMP_WINDOW if K is None else int(K)
    robot = RobotConfig() if robot is None else robot
    model = load_model(robot)
    srbd_h = config_from_manifest(ds.manifest).com_height  # the dataset's own (absent keys: the config default)
    params = IKParams() if params is None else params
    params = replace(params, dt=float(ds.manifest.get("dt", params.dt)))
    arrays: dict[str, np.ndarray] = {}
    win: list[np.ndarray] = []
    cmd: list[np.ndarray] = []
    mode: list[np.ndarray] = []
    tidx: list[np.ndarray] = []
    resid: list[dict[str, np.ndarray]] = []
    frames: list[np.ndarray] = []
    entries: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    offset = 0
    for entry, traj in ds.iter_trajectories():
        name = entry["name"]
        ref = kinematic_reference(model, traj, params=params, srbd_com_height=srbd_h)
        summary = {**residual_summary(ref), "robot_com_height": float(ref["robot_com_height"])}
        ok = (
            worst_residual(ref) <= max_residual
            and len(ref["features"]) >= K
            and bool(np.isfinite(ref["features"]).all())
        )
        if on_done is not None:
            on_done(name, ok, summary)
        if not ok:
            failed.append({"name": name, "mode": entry["mode"], **summary})
            continue
        w = windows_from_sequence(ref["features"], K).astype(np.float32)  # [T-K+1, K*76]
        arrays[f"qpos/{name}"] = ref["qpos"]
        win.append(w)
        cmd.append(np.broadcast_to(np.asarray(entry["command"], np.float32), (len(w), 3)))
        mode.append(np.full(len(w), entry["mode"]))
        tidx.append(np.full(len(w), len(entries), np.int32))
        resid.append(ref)
        frames.append(ref["features"])
        entries.append(
            {
                "name": name,
                "mode": entry["mode"],
                "command": entry["command"],
                "n_windows": len(w),
                "window_offset": offset,
                **summary,
            }
        )
        offset += len(w)
    if not entries:
        raise RuntimeError(f"IK failed on every trajectory: {[f['name'] for f in failed]}")
    windows = np.concatenate(win)  # [N, K*76]
    floor = float(ds.manifest.get("stats_std_floor", 1e-2))
    stats = FeatureStats.from_windows(windows, std_floor=floor)
    fstats = FeatureStats.from_windows(np.concatenate(frames), std_floor=floor)  # per frame [76], for d_kin
    arrays.update(
        {
            "windows": windows,
            "command": np.concatenate(cmd),
            "mode": np.concatenate(mode),
            "traj_index": np.concatenate(tidx),
            "stats_mean": stats.mean,
            "stats_std": stats.std,
            "frame_mean": fstats.mean,
            "frame_std": fstats.std,
        }
    )
    info = {"dataset_id": ds.id, "K": K, "kin_dim": KIN_DIM, "ik": asdict(params), "robot": asdict(robot)}
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **info,
        "hash": content_hash(arrays, info),
        "window_dim": K * KIN_DIM,
        "layout": layout_to_json(KIN_LAYOUT),
        "ee_order": list(EE_ORDER),
        "n_windows": int(len(windows)),
        "trajectories": entries,
        "failed": failed,
        "max_residual": max_residual,
        "residuals": residual_summary(
            {
                k: np.concatenate([np.reshape(r[k], -1) for r in resid])
                for k in ("com_err", "foot_err", "foot_rot_err", "pelvis_rot_err")
            }
        ),
        "build_time_s": time.perf_counter() - t0,
        "files": {"windows": WINDOWS_FILE},
    }
    out = Path(dataset_dir)
    atomic_write_bytes(out / WINDOWS_FILE, npz_bytes(arrays))
    atomic_write_text(out / META_FILE, json.dumps(meta, indent=1))  # written last: marks completion
    return out / WINDOWS_FILE


def load_kinematic_windows(dataset_dir: str | Path) -> tuple[np.ndarray, FeatureStats, dict[str, Any]]:
    """(windows [N, K*76] float32, their normaliser [K*76], the JSON meta + arrays 'command' [N, 3], 'mode' [N],
    'traj_index' [N] and 'frame_stats' (the per-frame normaliser [76], e.g. for the sensitivity analysis's
    d_kin)). Raises FileNotFoundError when there is no sidecar, and ValueError naming the file when it belongs to
    another dataset id, its content hash is off, or a file is unreadable, truncated or lacks a field (a corrupt
    sidecar is rebuilt like a stale one: ``services.dataset.core.KinematicSidecar``)."""
    d = Path(dataset_dir)
    mpath, wpath = d / META_FILE, d / WINDOWS_FILE
    if not mpath.is_file():
        raise FileNotFoundError(f"no kinematic windows in '{d}' (run `adp dataset-kin build {d}`)")
    fix = f"rebuild with `adp dataset-kin build {d}`"
    try:
        meta: dict[str, Any] = json.loads(mpath.read_bytes())
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError: a torn or mangled file
        raise ValueError(f"'{mpath}' is not valid JSON ({type(e).__name__}: {e}); {fix}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"'{mpath}' is not an {FORMAT} v{FORMAT_VERSION} file")
    absent = [k for k in ("dataset_id", "K", "kin_dim", "ik", "robot", "hash") if k not in meta]
    if absent:
        raise ValueError(f"'{mpath}' lacks the fields {absent}; {fix}")
    ds_id = _dataset_id(d)
    if meta["dataset_id"] != ds_id:
        raise ValueError(
            f"kinematic windows in '{d}' were built from dataset {meta['dataset_id']}, the dataset "
            f"is now {ds_id}: {fix}"
        )
    if not wpath.is_file():
        raise FileNotFoundError(f"'{wpath}' is missing; {fix}")
    try:  # read every member now, so a truncated one fails here, as a ValueError naming the file
        with np.load(wpath, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # BadZipFile, EOFError, OSError, zlib.error, ValueError (a pickled object)...
        raise ValueError(f"'{wpath}' is unreadable or truncated ({type(e).__name__}: {e}); {fix}") from e
    info = {k: meta[k] for k in ("dataset_id", "K", "kin_dim", "ik", "robot")}
    if content_hash(arrays, info) != meta["hash"]:
        raise ValueError(f"'{d / WINDOWS_FILE}' content hash does not match '{mpath}' (corrupt or partial)")
    stats = FeatureStats(mean=arrays["stats_mean"], std=arrays["stats_std"])
    meta = {
        **meta,
        "command": arrays["command"],
        "mode": arrays["mode"],
        "traj_index": arrays["traj_index"],
        "frame_stats": FeatureStats(mean=arrays["frame_mean"], std=arrays["frame_std"]),
    }
    return arrays["windows"], stats, meta
