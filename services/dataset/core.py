"""Request handling of the dataset service, testable without a network: dataset_query body -> dataset_reply body.

Two reference sets are served from one dataset directory: D_dyn (``features='dynamics'``, the default) and the
AMP baseline's kinematic windows (``features='kinematic'``: the IK sidecar of ``common/reference/kinematic.py``,
built on first use). ``what='clusters'`` serves the per-trajectory window statistics of the Dynamics Reward
baseline (paper eq. 11), so actors never need the dataset on their own disk.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common.reference.dataset import ReferenceDataset, command_range_indices, sample_in_range
from common.wire.codec import WireError
from common.wire.messages import DATASET_FEATURES, DATASET_WHAT, validate

log = logging.getLogger(__name__)


def served_manifest(ds: ReferenceDataset) -> dict[str, Any]:
    """The manifest as served: id, K, feature layout, sizes, trajectory summary (not the full build record)."""
    m = ds.manifest
    return {
        "id": m["id"],
        "format": m["format"],
        "format_version": m["format_version"],
        "K": m["K"],
        "xi_dim": m["xi_dim"],
        "window_dim": m["window_dim"],
        "layout": m["xi_layout"],
        "z_layout": m["z_layout"],
        "feature_groups": m["feature_groups"],
        "n_windows": m["n_windows"],
        "mass": m["mass"],
        "gravity": m["gravity"],
        "dt": m["dt"],
        "quick": m["quick"],
        "stats_std_floor": m["stats_std_floor"],
        "trajectories": [
            {"name": t["name"], "mode": t["mode"], "command": t["command"], "n_windows": t["n_windows"]}
            for t in m["trajectories"]
        ],
        "failed": [f["name"] for f in m["failed"]],
    }


class WindowSource(Protocol):
    """What the sampler needs of a reference set (``ReferenceDataset`` and ``KinematicReference`` both are one)."""

    windows: np.ndarray  # [N, W]
    commands: np.ndarray  # [N, 3]

    def select(self, command_lo: np.ndarray | None = None, command_hi: np.ndarray | None = None) -> np.ndarray: ...

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        command_lo: np.ndarray | None = None,
        command_hi: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class KinematicReference:
    """The AMP reference served by the dataset service: windows [N, K*76], commands [N, 3], normaliser, summary."""

    windows: np.ndarray
    commands: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    manifest: dict[str, Any]  # JSON-friendly summary (id = the D_dyn id it was built from, K, layout, sizes)

    @staticmethod
    def load(dataset_dir: str | Path) -> KinematicReference:
        """From the sidecar (``load_kinematic_windows``: dataset id and content hash checked)."""
        from common.reference.kinematic_windows import load_kinematic_windows

        windows, stats, meta = load_kinematic_windows(dataset_dir)
        summary: dict[str, Any] = {
            k: meta[k]
            for k in (
                "K",
                "kin_dim",
                "window_dim",
                "layout",
                "ee_order",
                "n_windows",
                "hash",
                "residuals",
                "max_residual",
            )
            if k in meta
        }
        summary.update(
            id=meta["dataset_id"],
            features="kinematic",
            format=meta["format"],
            format_version=meta["format_version"],
            failed=[f["name"] for f in meta.get("failed", [])],
            trajectories=[
                {"name": t["name"], "mode": t["mode"], "command": t["command"], "n_windows": t["n_windows"]}
                for t in meta.get("trajectories", [])
            ],
        )
        return KinematicReference(
            np.asarray(windows, np.float32),
            np.asarray(meta["command"], np.float32),
            np.asarray(stats.mean),
            np.asarray(stats.std),
            summary,
        )

    def select(self, command_lo: np.ndarray | None = None, command_hi: np.ndarray | None = None) -> np.ndarray:
        """Indices of windows whose command lies in [lo, hi] (inclusive), as ``ReferenceDataset.select``."""
        return command_range_indices(self.commands, command_lo, command_hi)

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        command_lo: np.ndarray | None = None,
        command_hi: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        return sample_in_range(rng, self.windows, self.commands, n, command_lo, command_hi, what="kinematic windows")


class NotReady(RuntimeError):
    """The requested reference set is still being built (the reply is 'unavailable': ask again later)."""


class KinematicSidecar:
    """Loads the kinematic sidecar of a dataset directory, building it in a background thread when it is missing
    or stale (rebuilt dataset) — like ``load_or_build`` does for D_dyn, but without blocking the queryable:
    until it is ready ``get()`` raises ``NotReady``; a failed build raises RuntimeError with the reason."""

    def __init__(
        self,
        dataset_dir: str | Path,
        *,
        K: int | None = None,
        build: Callable[[Path, int | None], object] | None = None,
    ) -> None:
        self.dir = Path(dataset_dir)
        self.K = K
        self._build = build or _build_sidecar
        self._lock = threading.Lock()
        self._ref: KinematicReference | None = None
        self._thread: threading.Thread | None = None
        self._error: str | None = None

    def start(self) -> None:
        """Load now, or start building (returns at once)."""
        with self._lock:
            if self._ref is not None or self._thread is not None:
                return
            try:
                self._ref = KinematicReference.load(self.dir)
                log.info(
                    "kinematic windows of %s loaded (%d windows, K=%d)",
                    self.dir,
                    len(self._ref.windows),
                    self._ref.manifest["K"],
                )
                return
            except (FileNotFoundError, ValueError) as e:
                log.info("kinematic windows of %s: %s; building them (IK of every trajectory)", self.dir, e)
            self._error = None
            self._thread = threading.Thread(target=self._run, name="kinematic-build", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        try:
            self._build(self.dir, self.K)
            ref = KinematicReference.load(self.dir)
        except Exception as e:  # reported to every query; a later start() tries again
            log.exception("building the kinematic windows of %s failed", self.dir)
            with self._lock:
                self._error, self._thread = f"{type(e).__name__}: {e}", None
            return
        with self._lock:
            self._ref, self._thread = ref, None
        log.info("kinematic windows of %s built (%d windows)", self.dir, len(ref.windows))

    def wait(self, timeout: float | None = None) -> KinematicReference:
        """Block until built (tests, eager callers)."""
        self.start()
        th = self._thread
        if th is not None:
            th.join(timeout)
        return self.get()

    def get(self) -> KinematicReference:
        with self._lock:
            if self._ref is not None:
                return self._ref
            if self._error is not None:
                raise RuntimeError(f"building the kinematic windows failed: {self._error}")
        self.start()
        with self._lock:
            if self._ref is not None:
                return self._ref
        raise NotReady(f"kinematic windows of {self.dir} are being built (IK); ask again in a few seconds")


def _build_sidecar(dataset_dir: Path, K: int | None) -> object:
    from common.reference.kinematic_windows import build_kinematic_windows

    return build_kinematic_windows(dataset_dir, K=K)


class DatasetServiceCore:
    """Answers ``dataset_query``: windows (uniform, or within a command range), normaliser stats, manifest, of the
    dynamics or the kinematic reference, and the Dynamics Reward clusters.

    Invalid requests raise ``WireError`` naming the field; the queryable turns that into a 'bad_request' reply.
    A kinematic query while the sidecar is being built gets an 'unavailable' error reply (retry).
    """

    def __init__(
        self, ds: ReferenceDataset, *, max_batch: int, seed: int = 0, kinematic: KinematicSidecar | None = None
    ) -> None:
        self.ds = ds
        self.max_batch = int(max_batch)
        self.kinematic = kinematic
        self._rng = np.random.default_rng(seed)
        self._manifest = served_manifest(ds)
        self._clusters: dict[str, np.ndarray] | None = None
        self.prepared: tuple[str, ...] = ()
        self.counts = {
            "windows_served_total": 0.0,
            "kinematic_windows_served_total": 0.0,
            "queries_not_ready_total": 0.0,
            **{f"queries_{w}_total": 0.0 for w in DATASET_WHAT},
            **{f"queries_{f}_total": 0.0 for f in DATASET_FEATURES},
        }

    def prepare(self, parts: Iterable[str]) -> None:
        """Get ready at start the dataset parts the configured method needs (``methods.dataset_parts_for``):
        ``kinematic_windows`` starts loading (or building, in the background) the IK sidecar, ``clusters``
        computes eq. 11's per-trajectory statistics; ``dynamics_windows`` are loaded with the dataset. Parts not
        prepared are still served, built on their first query."""
        self.prepared = tuple(parts)
        if "kinematic_windows" in self.prepared and self.kinematic is not None:
            self.kinematic.start()
        if "clusters" in self.prepared:
            self._cluster_stats()

    def _cluster_stats(self) -> dict[str, np.ndarray]:
        if self._clusters is None:  # eq. 11's mu_k, sigma_k (floored), c_k: one cluster per trajectory
            self._clusters = self.ds.cluster_stats()
        return self._clusters

    def handle(self, body: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
        body = validate("dataset_query", body)  # idempotent after decode; bodies from tests get it too
        what, features = body["what"], body.get("features") or "dynamics"  # choices and cross-field rules: the schema's
        self.counts[f"queries_{what}_total"] += 1
        self.counts[f"queries_{features}_total"] += 1
        if features == "kinematic":
            return self._kinematic(what, body)
        out: dict[str, Any] = {"what": what, "dataset_id": self.ds.id}
        if what == "manifest":
            out["manifest"] = self._manifest
        elif what == "stats":
            out["stats"] = {"mean": self.ds.stats.mean, "std": self.ds.stats.std}
        elif what == "clusters":
            out["clusters"] = self._cluster_stats()
        else:
            out["windows"], out["commands"] = self._sample(self.ds, body)
            self.counts["windows_served_total"] += len(out["windows"])
        return "dataset_reply", out

    def _kinematic(self, what: str, body: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
        if self.kinematic is None:
            raise WireError("this dataset service serves no kinematic windows", "features")
        try:
            ref = self.kinematic.get()
        except NotReady as e:
            self.counts["queries_not_ready_total"] += 1
            return "error", {"error": "unavailable", "message": str(e), "request_kind": "dataset_query"}
        out: dict[str, Any] = {"what": what, "dataset_id": self.ds.id, "features": "kinematic"}
        if what == "manifest":
            out["manifest"] = ref.manifest
        elif what == "stats":
            out["stats"] = {"mean": ref.mean, "std": ref.std}
        else:
            out["windows"], out["commands"] = self._sample(ref, body)
            self.counts["kinematic_windows_served_total"] += len(out["windows"])
        return "dataset_reply", out

    def _sample(self, src: WindowSource, body: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        n = body["n"]  # present for what='windows' (dataset_query's check)
        if not 1 <= int(n) <= self.max_batch:
            raise WireError(f"{n} is outside [1, {self.max_batch}] (dataset.max_batch)", "n")
        lo = hi = None
        rng_ = body.get("command_range")
        if rng_ is not None:
            r = np.asarray(rng_, dtype=np.float64)  # [3, 2]: (vx, vy, wz) x (lo, hi), lo <= hi (dataset_query)
            lo, hi = r[:, 0], r[:, 1]
            if len(src.select(lo, hi)) == 0:
                raise WireError(
                    f"{r.tolist()} holds no reference windows (commands in the dataset: "
                    f"{sorted({tuple(t['command']) for t in self._manifest['trajectories']})})",
                    "command_range",
                )
        seed = body.get("seed")
        rng = np.random.default_rng(int(seed)) if seed is not None else self._rng
        w, c = src.sample(rng, int(n), lo, hi)
        return w.astype(np.float32), c.astype(np.float32)

    def metrics(self) -> dict[str, float]:
        ready = self.kinematic is not None and self.kinematic._ref is not None
        return {
            **self.counts,
            "windows": float(len(self.ds.windows)),
            "kinematic_ready": float(ready),
            "clusters_ready": float(self._clusters is not None),
        }
