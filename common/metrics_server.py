"""Prometheus exposition for a service: its own registry, an HTTP /metrics server, core metrics as gauges.

Core code returns ``dict[str, float]``; a service hands it to ``MetricsServer.set_core`` and each entry becomes the
gauge ``adp_<role>_<name>`` (names sanitised). Counters are ``adp_<role>_<name>_total``. No ids as labels: one
process is one scrape target, told apart by the scrape's instance label.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Mapping
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, start_http_server

_BAD = re.compile(r"[^a-zA-Z0-9_]+")


def metric_name(role: str, name: str) -> str:
    """``adp_<role>_<name>`` with every run of characters outside [a-zA-Z0-9_] turned into one '_'.

    e.g. ('actor', 'reward/upright') -> 'adp_actor_reward_upright'; ('learner', 'loss.kl-div') ->
    'adp_learner_loss_kl_div'.
    """
    full = _BAD.sub("_", f"adp_{role}_{name}").strip("_").lower()
    return re.sub(r"__+", "_", full)


class MetricsServer:
    """One service's metrics: ``port=0`` picks a free port (read ``.port`` after ``start``)."""

    def __init__(self, role: str, *, port: int = 0, addr: str = "0.0.0.0") -> None:
        self.role, self._want_port, self.addr = role, port, addr
        self.registry = CollectorRegistry()
        self.port: int | None = None
        self._gauges: dict[str, Gauge] = {}
        self._counters: dict[str, Counter] = {}
        self._seen_totals: dict[str, float] = {}
        self._lock = threading.Lock()
        self._server: Any = None
        self._thread: threading.Thread | None = None

    def start(self) -> int:
        """Serve /metrics in a daemon thread; returns the bound port."""
        self._server, self._thread = start_http_server(self._want_port, addr=self.addr, registry=self.registry)
        self.port = int(self._server.server_port)
        return self.port

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.addr in ("0.0.0.0", "") else self.addr
        return f"http://{host}:{self.port}/metrics"

    def gauge(self, name: str, doc: str = "") -> Gauge:
        full = metric_name(self.role, name)
        with self._lock:
            if full not in self._gauges:
                self._gauges[full] = Gauge(full, doc or f"{self.role} {name}", registry=self.registry)
            return self._gauges[full]

    def counter(self, name: str, doc: str = "") -> Counter:
        """A counter exposed as ``adp_<role>_<name>_total`` (pass the name without ``_total``)."""
        full = metric_name(self.role, name.removesuffix("_total"))
        with self._lock:
            if full not in self._counters:
                self._counters[full] = Counter(full, doc or f"{self.role} {name}", registry=self.registry)
            return self._counters[full]

    def set_core(self, metrics: Mapping[str, float], prefix: str = "") -> None:
        """Set one gauge per entry of a core-code metrics dict (created on first sight)."""
        for name, value in metrics.items():
            self.gauge(f"{prefix}{name}").set(float(value))

    def set_totals(self, totals: Mapping[str, float], prefix: str = "") -> None:
        """Mirror monotonically growing totals (e.g. a MessageSubscriber's ``*_total`` stats) into counters."""
        for name, value in totals.items():
            if not name.endswith("_total"):
                continue
            key = f"{prefix}{name}"
            delta = float(value) - self._seen_totals.get(key, 0.0)  # counters only go up: add what is new
            if delta > 0:
                self.counter(key).inc(delta)
                self._seen_totals[key] = float(value)

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> MetricsServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
