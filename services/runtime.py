"""What every ADP service process has: a zenoh session, a liveliness token, a ``/metrics`` endpoint, status and
admin queryables, and a stop event set by SIGTERM / SIGINT.

Services stay thin: they build a ``ServiceRuntime``, register their core's metrics function and admin handlers,
and loop until ``runtime.stop`` is set.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from common.config import Config
from common.wire.codec import Message
from common.wire.security import identity_for_role
from common.wire.transport import (
    admin_listen_keys,
    declare_alive,
    open_session,
    status_key,
)
from common.wire.zenoh_wrappers import MessageQueryable, Rejections

log = logging.getLogger(__name__)

AdminHandler = Callable[[Mapping[str, Any]], Mapping[str, Any]]
_BAD = re.compile(r"[^a-zA-Z0-9_]+")


def flat_metrics(metrics: Mapping[str, float], prefix: str) -> dict[str, float]:
    """A core's keys as status/Prometheus keys: ``prefix/`` dropped, '/' -> '_' ('ppo/kl' -> 'ppo_kl')."""
    return {k.removeprefix(f"{prefix}/").replace("/", "_"): float(v) for k, v in metrics.items()}


def metric_name(role: str, key: str) -> str:
    """``adp_<role>_<key>`` with every character Prometheus does not allow replaced by '_' (a leading
    ``<role>/`` of the key is not repeated)."""
    if key.startswith(f"{role}/"):
        key = key[len(role) + 1 :]
    return re.sub(r"__+", "_", _BAD.sub("_", f"adp_{role}_{key}").strip("_").lower())


class RejectionsCollector(Collector):
    """``adp_<role>_messages_rejected_total{kind, error}``: every message a handler of this process refused or
    failed on (``Rejections``), by the kind the handler serves and the error class."""

    def __init__(self, role: str, rejections: Rejections) -> None:
        self._name, self._rejections = metric_name(role, "messages_rejected"), rejections

    def collect(self) -> Iterator[Metric]:
        c = CounterMetricFamily(
            self._name, "messages refused or failed on, by message kind and error class", labels=["kind", "error"]
        )
        for (kind, error), n in sorted(self._rejections.snapshot().items()):
            c.add_metric([kind, error], n)
        yield c


class DictCollector(Collector):
    """Exposes the latest ``dict[str, float]`` of a service's core as Prometheus metrics. Keys ending in
    ``_total`` are cumulative counts and become counters; everything else is a gauge."""

    def __init__(self, role: str, source: Callable[[], Mapping[str, float]]) -> None:
        self._role, self._source = role, source

    def collect(self) -> Iterator[Metric]:
        try:
            values = dict(self._source())
        except Exception:  # a scrape must never take the service down
            log.exception("metrics source of %s failed", self._role)
            return
        for key, value in sorted(values.items()):
            name = metric_name(self._role, key)
            try:
                v = float(value)
            except (TypeError, ValueError):
                continue
            if name.endswith("_total"):
                c = CounterMetricFamily(name[: -len("_total")], f"{self._role} {key}")
                c.add_metric([], v)
                yield c
            else:
                g = GaugeMetricFamily(name, f"{self._role} {key}")
                g.add_metric([], v)
                yield g


def default_instance_id(role: str) -> str:
    """A readable, unique id: role, host name and pid (compose replicas share a role but not a host name)."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:24]
    return f"{role}-{host}-{os.getpid()}"


class ServiceRuntime:
    """Session, liveliness token, metrics server, status/admin queryables and a stop event for one service."""

    def __init__(
        self,
        cfg: Config,
        *,
        role: str,
        instance_id: str | None = None,
        metrics_port: int | None = None,
        connect: Sequence[str] | None = None,
        handle_signals: bool = False,
    ) -> None:
        self.cfg, self.role = cfg, role
        self.id = instance_id or default_instance_id(role)
        self.stop = threading.Event()
        if handle_signals:  # before the liveliness token: whoever sees the token may SIGTERM us at once
            self.install_signal_handlers()
        self.started = time.time()
        self.version = 0
        self._metric_sources: list[Callable[[], Mapping[str, float]]] = []
        self._admin: dict[str, AdminHandler] = {}
        # With credentials the session presents the certificate of its role (access control is by role).
        identity = identity_for_role(role) if cfg.transport.credentials_dir else None
        self.session = open_session(cfg.transport, connect=connect, identity=identity)
        self.rejections = Rejections(logger=logging.getLogger(f"services.{role}"))
        self.registry = CollectorRegistry()
        self.registry.register(DictCollector(role, self.metrics))
        self.registry.register(RejectionsCollector(role, self.rejections))
        self.metrics_port = 0
        self._http: Any = None
        if metrics_port is not None:
            self._http, _ = start_http_server(metrics_port, addr=cfg.run.metrics_host, registry=self.registry)
            self.metrics_port = int(self._http.server_port)
        self._queryable = MessageQueryable(
            self.session,
            [status_key(role, self.id), *admin_listen_keys(role, self.id)],
            self._on_admin,
            expect="admin",
            name=f"admin:{self.id}",
            rejections=self.rejections,
        )
        self._token = declare_alive(self.session, role, self.id)
        log.info("%s up (metrics port %s)", self.id, self.metrics_port or "off")

    # -- metrics -------------------------------------------------------------------------------------------------
    def add_metrics(self, source: Callable[[], Mapping[str, float]]) -> None:
        """Register a function returning the core's current ``dict[str, float]`` metrics."""
        self._metric_sources.append(source)

    def histogram(self, name: str, doc: str, buckets: tuple[float, ...] | None = None) -> Histogram:
        """A latency (or size) histogram ``adp_<role>_<name>`` on this service's registry."""
        kwargs: dict[str, Any] = {"buckets": buckets} if buckets is not None else {}
        return Histogram(metric_name(self.role, name), doc, registry=self.registry, **kwargs)

    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {
            "up": 1.0,
            "uptime_seconds": time.time() - self.started,
            "version": float(self.version),
            "metrics_port": float(self.metrics_port),
        }
        for src in self._metric_sources:
            out.update(src())
        out["rejected_messages"] = self.rejections.total()  # sum; /metrics has it by kind and error
        queryable = getattr(self, "_queryable", None)  # a query can arrive while __init__ is still declaring it
        if queryable is not None:
            out.update({f"admin_{k}": v for k, v in queryable.stats().items()})
        return out

    # -- admin ---------------------------------------------------------------------------------------------------
    def on_admin(self, command: str, handler: AdminHandler) -> None:
        """Answer the admin command ``command`` (pause, resume, checkpoint, scale, stop) with ``handler(args)``."""
        self._admin[command] = handler

    def _on_admin(self, req: Message) -> tuple[str, dict[str, Any]]:
        command = req.body["command"]
        if command == "status":
            return "status", {
                "role": self.role,
                "id": self.id,
                "version": int(self.version),
                "metrics": {k: float(v) for k, v in self.metrics().items()},
                "time": time.time(),
            }
        handler = self._admin.get(command)
        if handler is None:
            raise ValueError(f"command: {self.role} does not handle '{command}'")
        args = req.body.get("args") or {}  # a map (the admin message's own check)
        result = dict(handler(args))
        return "ack", {"ok": True, "message": f"{self.id}: {command} done", "result": result}

    # -- life cycle ----------------------------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT set ``stop`` (call from the main thread)."""

        def handler(signum: int, _frame: object) -> None:
            log.info("%s: signal %d, stopping", self.id, signum)
            self.stop.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def close(self) -> None:
        self.stop.set()
        for close in (self._token.undeclare, self._queryable.close):
            try:
                close()
            except Exception:
                log.debug("close failed", exc_info=True)
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        try:
            self.session.close()
        except Exception:
            log.debug("session close failed", exc_info=True)

    def __enter__(self) -> ServiceRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
