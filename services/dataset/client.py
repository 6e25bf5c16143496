"""Asking the dataset service from another service: one query, or the Dynamics Reward clusters with waiting.

Used by the actor under ``ppo.method='dynamics_reward'`` (eq. 11 needs the per-trajectory window statistics; the
actor's container has no dataset volume, so they come over zenoh instead of from a local directory).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from common.config import Config
from common.wire import transport as tp
from common.wire.codec import WireLimits

log = logging.getLogger(__name__)


def query_dataset(
    session: Any, cfg: Config, body: Mapping[str, Any], *, timeout: float | None = None
) -> dict[str, Any]:
    """One ``dataset_query`` -> the ``dataset_reply`` body; raises TransportTimeout / RemoteError."""
    msg = tp.query_msg(
        session,
        tp.DATASET_QUERY,
        "dataset_query",
        body,
        timeout=cfg.transport.query_timeout_s if timeout is None else timeout,
        expect="dataset_reply",
        limits=WireLimits.from_config(cfg.transport),
    )
    return dict(msg.body)


def fetch_clusters(
    session: Any, cfg: Config, *, stop: threading.Event | None = None, wait_s: float = 600.0, who: str = ""
) -> tuple[dict[str, np.ndarray], str]:
    """The Dynamics Reward clusters ({'centres' [C, 3], 'mean' [C, K*22], 'std' [C, K*22]}) and the dataset id.

    Waits (logging every try) while no dataset service answers or it is not ready, up to ``wait_s`` seconds or
    until ``stop`` is set; then raises TimeoutError naming the key. A bad_request reply, or clusters whose
    window size is not ``dataset.window`` x 22, raises ValueError.
    """
    from common.prior.features import XI_DIM

    deadline = time.monotonic() + wait_s
    while True:
        try:
            rep = query_dataset(session, cfg, {"what": "clusters"})
            break
        except tp.TransportTimeout as e:
            why = f"no dataset service answered on {tp.DATASET_QUERY} ({e})"
        except tp.RemoteError as e:
            if e.error != "unavailable":
                raise ValueError(f"the dataset service refused the clusters query: {e}") from e
            why = e.remote_message
        if (stop is not None and stop.is_set()) or time.monotonic() > deadline:
            raise TimeoutError(f"Dynamics Reward clusters: {why}; is `adp serve dataset` running?")
        log.warning("%s: waiting for the dataset service (Dynamics Reward clusters): %s", who, why)
        if stop is not None:
            stop.wait(1.0)
        else:
            time.sleep(1.0)
    clusters = {k: np.asarray(v, np.float64) for k, v in (rep.get("clusters") or {}).items()}
    missing = {"centres", "mean", "std"} - set(clusters)
    if missing:
        raise ValueError(f"dataset_reply.clusters lacks {sorted(missing)}")
    want = cfg.dataset.window * XI_DIM
    if clusters["mean"].ndim != 2 or clusters["mean"].shape[1] != want:
        raise ValueError(
            f"dataset.window: the served clusters have windows of {clusters['mean'].shape[-1]} "
            f"values, the actor's K={cfg.dataset.window} windows have {want}"
        )
    check_clusters(clusters)
    return clusters, str(rep["dataset_id"])


def check_clusters(clusters: dict[str, np.ndarray]) -> None:
    """ValueError naming the field unless the clusters are C >= 1 consistent rows: 'centres' [C, 3], 'std' the
    shape of 'mean' [C, D], everything finite and no std negative (the matching reward floors a zero one)."""
    c, mean, std = clusters["centres"], clusters["mean"], clusters["std"]
    n = mean.shape[0]
    if n < 1:
        raise ValueError("dataset_reply.clusters holds no cluster")
    if c.shape != (n, 3):
        raise ValueError(f"dataset_reply.clusters.centres has shape {c.shape}, {(n, 3)} expected")
    if std.shape != mean.shape:
        raise ValueError(f"dataset_reply.clusters.std has shape {std.shape}, that of mean {mean.shape} expected")
    for k in ("centres", "mean", "std"):
        if not np.isfinite(clusters[k]).all():
            raise ValueError(f"dataset_reply.clusters.{k} holds non-finite values")
    if (std < 0).any():
        raise ValueError("dataset_reply.clusters.std holds negative values")
