"""Zenoh subscriber and queryable wrappers that decode through ``common.wire`` (re-exported by ``common.transport``).

The zenoh callbacks never block: they only enqueue into bounded queues (a subscriber drops the oldest sample when
full, a queryable answers 'unavailable'), and every drop, malformed message and handler failure is counted. This
module depends on ``common.wire`` only, so ``common.transport`` can import it without a cycle. See
docs/transport.md.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from common.wire import Message, WireError, WireLimits, decode, encode

log = logging.getLogger("common.transport")  # same logger name as before the split (log filters keep working)


@dataclass(frozen=True)
class Received:
    """One decoded sample: the concrete key it arrived on, the message, its size on the wire."""

    key: str
    message: Message
    nbytes: int


class _Counters:
    def __init__(self, *names: str) -> None:
        self._lock = threading.Lock()
        self._c = dict.fromkeys(names, 0)
        self.last_error = ""

    def inc(self, name: str, error: str = "") -> None:
        with self._lock:
            self._c[name] += 1
            if error:
                self.last_error = error

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return {k: float(v) for k, v in self._c.items()}


class MessageSubscriber:
    """Decodes samples of ``key`` into a bounded queue; the zenoh callback never blocks. When the queue is full
    the OLDEST sample is dropped (fresh weights / rollouts matter more than stale ones) and counted."""

    def __init__(self, session: zenoh.Session, key: str, *, expect: str | tuple[str, ...],
                 maxsize: int = 64, limits: WireLimits | None = None) -> None:  # fmt: skip
        self.key, self._expect, self._limits = key, expect, limits
        self.queue: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self.counters = _Counters("received_total", "dropped_total", "decode_errors_total")
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            msg = decode(data, expect=self._expect, limits=self._limits)
        except WireError as e:
            self.counters.inc("decode_errors_total", f"{sample.key_expr}: {e}")
            log.warning("dropping a malformed sample on %s: %s", sample.key_expr, e)
            return
        self.counters.inc("received_total")
        item = Received(str(sample.key_expr), msg, len(data))
        while True:
            try:
                self.queue.put_nowait(item)
                return
            except queue.Full:
                try:
                    self.queue.get_nowait()
                    self.counters.inc("dropped_total")
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> Received | None:
        """The next sample, or None after ``timeout`` seconds (None = wait forever)."""
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, max_items: int | None = None) -> list[Received]:
        """Everything queued now (up to ``max_items``), without waiting."""
        out: list[Received] = []
        while max_items is None or len(out) < max_items:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return out

    def stats(self) -> dict[str, float]:
        return {**self.counters.snapshot(), "queue_len": float(self.queue.qsize())}

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> MessageSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


Handler = Callable[[Message], tuple[str, Mapping[str, Any]]]


class MessageQueryable:
    """Serves ``keys`` with ``handler(request) -> (reply_kind, reply_body)`` on a worker thread (the zenoh callback
    only enqueues). A request that does not decode, or a handler raising ``WireError`` / ``ValueError``, gets an
    ``error`` reply 'bad_request' naming the field; any other exception an 'internal' error reply. Both are
    counted and the queryable keeps serving. A full queue answers 'unavailable' at once (the client tries
    another replica)."""

    def __init__(self, session: zenoh.Session, keys: str | Sequence[str], handler: Handler, *,
                 expect: str | tuple[str, ...], complete: bool = True, maxsize: int = 64,
                 limits: WireLimits | None = None, name: str = "") -> None:  # fmt: skip
        self._handler, self._expect, self._limits = handler, expect, limits
        self.counters = _Counters("requests_total", "bad_requests_total", "errors_total", "rejected_total")
        self._q: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue(maxsize=maxsize)
        ks = [keys] if isinstance(keys, str) else list(keys)
        self._worker = threading.Thread(target=self._serve, name=f"queryable:{name or ks[0]}", daemon=True)
        self._worker.start()
        self._qbls = [session.declare_queryable(k, self._callback(k), complete=complete) for k in ks]

    def _callback(self, key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            try:
                self._q.put_nowait((key, query))
            except queue.Full:
                self.counters.inc("rejected_total")
                self._reply(key, query, "error", {"error": "unavailable", "message": "server queue is full"})

        return on_query

    def _reply(self, key: str, query: zenoh.Query, kind: str, body: Mapping[str, Any]) -> None:
        # Reply on the declared key when it is concrete (a reply must intersect the query's key expression).
        reply_key = key if "*" not in key else str(query.key_expr)
        query.reply(reply_key, encode(kind, body, limits=self._limits))

    def _handle(self, key: str, query: zenoh.Query) -> None:
        self.counters.inc("requests_total")
        req_kind = ""
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            req = decode(raw, expect=self._expect, limits=self._limits)
            req_kind = req.kind
            kind, body = self._handler(req)
        except WireError as e:
            self.counters.inc("bad_requests_total", str(e))
            body = {"error": "bad_request", "field": e.field or None, "message": e.reason, "request_kind": req_kind}
            self._reply(key, query, "error", body)
            return
        except ValueError as e:
            self.counters.inc("bad_requests_total", str(e))
            self._reply(key, query, "error", {"error": "bad_request", "message": str(e), "request_kind": req_kind})
            return
        except Exception as e:  # keep serving whatever the handler does
            self.counters.inc("errors_total", repr(e))
            log.exception("handler of %s failed", key)
            self._reply(key, query, "error", {"error": "internal", "message": f"{type(e).__name__}: {e}"})
            return
        try:
            self._reply(key, query, kind, body)
        except WireError as e:  # the handler built an invalid reply: a server bug, not the client's
            self.counters.inc("errors_total", str(e))
            self._reply(key, query, "error", {"error": "internal", "message": f"invalid reply: {e}"})

    def _serve(self) -> None:
        while (item := self._q.get()) is not None:
            key, query = item
            try:
                with query:  # finalises the query (the querier stops waiting) when we are done
                    self._handle(key, query)
            except Exception as e:  # e.g. a zenoh error while replying: count it, never let the worker die
                self.counters.inc("errors_total", repr(e))
                log.exception("queryable %s: request failed outside the handler", key)

    def stats(self) -> dict[str, float]:
        return self.counters.snapshot()

    def close(self) -> None:
        for q in self._qbls:
            q.undeclare()
        self._q.put(None)
        self._worker.join(timeout=5.0)

    def __enter__(self) -> MessageQueryable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
