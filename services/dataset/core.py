"""Request handling of the dataset service, testable without a network: dataset_query body -> dataset_reply body."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from common.dataset import ReferenceDataset
from common.wire import WireError


def served_manifest(ds: ReferenceDataset) -> dict[str, Any]:
    """The manifest as served: id, K, feature layout, sizes, trajectory summary (not the full build record)."""
    m = ds.manifest
    return {
        "id": m["id"], "format": m["format"], "format_version": m["format_version"], "K": m["K"],
        "xi_dim": m["xi_dim"], "window_dim": m["window_dim"], "layout": m["xi_layout"], "z_layout": m["z_layout"],
        "feature_groups": m["feature_groups"], "n_windows": m["n_windows"], "mass": m["mass"],
        "gravity": m["gravity"], "dt": m["dt"], "quick": m["quick"], "stats_std_floor": m["stats_std_floor"],
        "trajectories": [{"name": t["name"], "mode": t["mode"], "command": t["command"], "n_windows": t["n_windows"]}
                         for t in m["trajectories"]],
        "failed": [f["name"] for f in m["failed"]],
    }


class DatasetServiceCore:
    """Answers ``dataset_query``: windows (uniform, or within a command range), normaliser stats, manifest.

    Invalid requests raise ``WireError`` naming the field; the queryable turns that into a 'bad_request' reply.
    """

    def __init__(self, ds: ReferenceDataset, *, max_batch: int, seed: int = 0) -> None:
        self.ds = ds
        self.max_batch = int(max_batch)
        self._rng = np.random.default_rng(seed)
        self._manifest = served_manifest(ds)
        self.counts = {"windows_served_total": 0.0, "queries_windows_total": 0.0, "queries_stats_total": 0.0,
                       "queries_manifest_total": 0.0}

    def handle(self, body: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
        what = body["what"]
        self.counts[f"queries_{what}_total"] += 1
        out: dict[str, Any] = {"what": what, "dataset_id": self.ds.id}
        if what == "manifest":
            out["manifest"] = self._manifest
        elif what == "stats":
            out["stats"] = {"mean": self.ds.stats.mean, "std": self.ds.stats.std}
        else:
            windows, commands = self._sample(body)
            out["windows"], out["commands"] = windows, commands
            self.counts["windows_served_total"] += len(windows)
        return "dataset_reply", out

    def _sample(self, body: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        n = body.get("n")
        if n is None:
            raise WireError("required when what='windows'", "n")
        if not 1 <= int(n) <= self.max_batch:
            raise WireError(f"{n} is outside [1, {self.max_batch}] (dataset.max_batch)", "n")
        lo = hi = None
        rng_ = body.get("command_range")
        if rng_ is not None:
            r = np.asarray(rng_, dtype=np.float64)  # [3, 2]: (vx, vy, wz) x (lo, hi)
            if (r[:, 0] > r[:, 1]).any():
                raise WireError(f"lo > hi in {r.tolist()} (rows vx, vy, wz; columns lo, hi)", "command_range")
            lo, hi = r[:, 0], r[:, 1]
            if len(self.ds.select(lo, hi)) == 0:
                raise WireError(f"{r.tolist()} holds no reference windows (commands in the dataset: "
                                f"{sorted({tuple(t['command']) for t in self._manifest['trajectories']})})",
                                "command_range")
        seed = body.get("seed")
        rng = np.random.default_rng(int(seed)) if seed is not None else self._rng
        w, c = self.ds.sample(rng, int(n), lo, hi)
        return w.astype(np.float32), c.astype(np.float32)

    def metrics(self) -> dict[str, float]:
        return {**self.counts, "windows": float(len(self.ds.windows))}
