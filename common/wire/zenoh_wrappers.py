"""Zenoh subscriber and queryable wrappers that encode and decode through ``common.wire.messages``.

The zenoh callbacks never block: they only enqueue into bounded queues (a subscriber drops the oldest sample when
full, a queryable answers 'unavailable'), and every drop, malformed message and handler failure is counted. Import
these names from here (``common.wire.transport`` does not re-export them). See docs/transport.md.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from common.wire.codec import DEFAULT_LIMITS, Message, WireError, WireLimits
from common.wire.messages import decode, encode

log = logging.getLogger("common.wire.transport")  # same logger name as before the split (log filters keep working)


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


class Rejections:
    """Every message a handler refused or failed on, counted by (message kind, error class), logged rate-limited.

    One per service process (``ServiceRuntime.rejections``), shared by all its subscribers, queryables and loops;
    the runtime exposes it as ``adp_<role>_messages_rejected_total{kind, error}``. Both labels come from the code
    (the kind a handler serves, an exception class name), never from the message, so their number is bounded.
    A (kind, error) pair is logged on its first occurrence and then at most once per ``log_every_s``, with the
    number suppressed in between: a flood of bad messages cannot flood the log."""

    def __init__(self, *, log_every_s: float = 10.0, logger: logging.Logger | None = None) -> None:
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str], int] = {}
        self._last_log: dict[tuple[str, str], tuple[float, int]] = {}  # key -> (time logged, count then)
        self.log_every_s = float(log_every_s)
        self._log = logger or log

    def record(self, kind: str, error: BaseException, where: str = "") -> None:
        key = (kind, type(error).__name__)
        now = time.monotonic()
        with self._lock:
            n = self._counts.get(key, 0) + 1
            self._counts[key] = n
            last = self._last_log.get(key)
            due = last is None or now - last[0] >= self.log_every_s
            if due:
                self._last_log[key] = (now, n)
        if due:
            skipped = 0 if last is None else n - last[1] - 1
            more = f" (+{skipped} more since the last report)" if skipped > 0 else ""
            text = str(error)  # may quote the message (a field name): bounded in the log
            self._log.warning(
                "rejected a %s%s: %s: %s%s",
                kind,
                f" on {where}" if where else "",
                type(error).__name__,
                text if len(text) <= 500 else text[:500] + "...",
                more,
            )

    def snapshot(self) -> dict[tuple[str, str], float]:
        """(kind, error class) -> count."""
        with self._lock:
            return {k: float(v) for k, v in self._counts.items()}

    def total(self, kind: str | None = None) -> float:
        return sum(v for (k, _e), v in self.snapshot().items() if kind is None or k == kind)


def _kind_label(expect: str | tuple[str, ...]) -> str:
    return expect if isinstance(expect, str) else "|".join(expect)


Check = Callable[[Message], None]


class MessageSubscriber:
    """Decodes samples of ``key`` into a bounded queue; the zenoh callback never blocks. When the queue is full,
    in messages (``maxsize``) or in their wire bytes (``limits.max_queue_bytes``), the OLDEST samples are dropped
    (fresh weights / rollouts matter more than stale ones) and counted, so a sender of large messages cannot make
    the receiver hold more than the byte budget."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        expect: str | tuple[str, ...],
        maxsize: int = 64,
        limits: WireLimits | None = None,
        check: Check | None = None,
        rejections: Rejections | None = None,
    ) -> None:
        """``check(message)`` (the consumer's semantic check against its local state, e.g. its network's
        parameter shapes) runs in the callback after decoding: a message it raises on is rejected there, before
        it can take a queue slot from a good one. Rejections are counted in ``rejections`` (by kind and error
        class) and in ``decode_errors_total``."""
        self.key, self._expect, self._limits, self._check = key, expect, limits, check
        self._kind = _kind_label(expect)
        self.rejections = rejections if rejections is not None else Rejections()
        self.queue: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self.max_bytes = (limits or DEFAULT_LIMITS).max_queue_bytes
        self._bytes = 0  # wire bytes of the queued samples
        self._bytes_lock = threading.RLock()  # _on_sample holds it while it drops through _take
        self.counters = _Counters("received_total", "dropped_total", "decode_errors_total")
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            data = sample.payload.to_bytes()
            msg = decode(data, expect=self._expect, limits=self._limits)
            if self._check is not None:
                self._check(msg)
        except Exception as e:  # whatever the sample holds, the callback returns normally
            self.counters.inc("decode_errors_total", f"{sample.key_expr}: {e}")
            self.rejections.record(self._kind, e, str(sample.key_expr))
            return
        self.counters.inc("received_total")
        item = Received(str(sample.key_expr), msg, len(data))
        with self._bytes_lock:  # one producer (zenoh's callback); consumers only take out
            while self._bytes + item.nbytes > self.max_bytes and self._take() is not None:
                self.counters.inc("dropped_total")  # the byte budget: the oldest make room
            while True:
                try:
                    self.queue.put_nowait(item)
                    self._bytes += item.nbytes
                    return
                except queue.Full:
                    if self._take() is not None:
                        self.counters.inc("dropped_total")

    def _take(self, timeout: float | None = 0.0) -> Received | None:
        """The oldest queued sample (waiting up to ``timeout`` s; 0: not at all), its bytes off the budget."""
        try:
            item = self.queue.get_nowait() if timeout == 0.0 else self.queue.get(timeout=timeout)
        except queue.Empty:
            return None
        with self._bytes_lock:
            self._bytes -= item.nbytes
        return item

    @property
    def queued_bytes(self) -> int:
        return self._bytes

    def get(self, timeout: float | None = None) -> Received | None:
        """The next sample, or None after ``timeout`` seconds (None = wait forever)."""
        return self._take(timeout=None if timeout is None else max(timeout, 1e-9))

    def drain(self, max_items: int | None = None) -> list[Received]:
        """Everything queued now (up to ``max_items``), without waiting."""
        out: list[Received] = []
        while max_items is None or len(out) < max_items:
            item = self._take()
            if item is None:
                break
            out.append(item)
        return out

    def stats(self) -> dict[str, float]:
        return {**self.counters.snapshot(), "queue_len": float(self.queue.qsize()), "queue_bytes": float(self._bytes)}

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

    def __init__(
        self,
        session: zenoh.Session,
        keys: str | Sequence[str],
        handler: Handler,
        *,
        expect: str | tuple[str, ...],
        complete: bool = True,
        maxsize: int = 64,
        limits: WireLimits | None = None,
        name: str = "",
        rejections: Rejections | None = None,
    ) -> None:
        self._handler, self._expect, self._limits = handler, expect, limits
        self._kind = _kind_label(expect)
        self.rejections = rejections if rejections is not None else Rejections()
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
            self.rejections.record(self._kind, e, key)
            body = {"error": "bad_request", "field": e.field or None, "message": e.reason, "request_kind": req_kind}
            self._reply(key, query, "error", body)
            return
        except ValueError as e:
            self.counters.inc("bad_requests_total", str(e))
            self.rejections.record(self._kind, e, key)
            self._reply(key, query, "error", {"error": "bad_request", "message": str(e), "request_kind": req_kind})
            return
        except Exception as e:  # keep serving whatever the handler does
            self.counters.inc("errors_total", repr(e))
            self.rejections.record(self._kind, e, key)
            log.debug("handler of %s failed", key, exc_info=True)  # counted + rate-limited warning above
            self._reply(key, query, "error", {"error": "internal", "message": f"{type(e).__name__}: {e}"[:4096]})
            return
        try:
            self._reply(key, query, kind, body)
        except WireError as e:  # the handler built an invalid reply: a server bug, not the client's
            self.counters.inc("errors_total", str(e))
            self.rejections.record(self._kind, e, key)
            self._reply(key, query, "error", {"error": "internal", "message": f"invalid reply: {e}"[:4096]})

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
