"""Zenoh transport: every key expression of the system, the session factory, the embedded router, and helpers.

Services never build key strings by hand (use the functions below) and never call msgpack directly: ``put_msg`` /
``query_msg`` here and ``MessageSubscriber`` / ``MessageQueryable`` in ``common.wire.zenoh_wrappers`` encode and
decode through ``common.wire.messages``. Large messages go reliable with BLOCK congestion
control (zenoh drops large fragmented messages under DROP); callbacks never block (bounded queues, drop-oldest,
counted). See docs/transport.md.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from common.wire.codec import Message, WireError, WireLimits
from common.wire.messages import decode, encode
from common.wire.security import Credentials, access_control, require_tls, tls_section

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------------------
# Key expressions (the one place they are named)

PREFIX = "adp"
ROLLOUT_ALL = "adp/rollout/*"  # learner subscribes
WINDOWS_ALL = "adp/windows/*"  # discriminator trainer subscribes
POLICY_WEIGHTS = "adp/policy/weights"  # learner -> actors
DISC_WEIGHTS = "adp/disc/weights"  # trainer -> reward replicas
REWARD_SHARED = "adp/disc/reward"  # every replica serves it (complete=True); a query reaches one of them
REWARD_ALL = "adp/disc/reward/*"
DATASET_QUERY = "adp/dataset/query"
STATUS_ALL = "adp/status/**"
ADMIN_ALL = "adp/admin/**"
ALIVE_ALL = "adp/alive/**"
ROLES = ("actor", "learner", "disc_trainer", "reward", "dataset", "cli")


def _chunk(name: str, value: str) -> str:
    """An id used inside a key: one non-empty chunk without zenoh's special characters."""
    if not value or any(c in value for c in "/*$?#@ "):
        raise ValueError(f"{name} {value!r} cannot be used in a key expression (empty, or has one of /*$?#@ space)")
    return value


def rollout_key(actor_id: str) -> str:
    return f"adp/rollout/{_chunk('actor_id', actor_id)}"


def windows_key(actor_id: str) -> str:
    return f"adp/windows/{_chunk('actor_id', actor_id)}"


def reward_key(replica_id: str) -> str:
    """The key only this replica serves (for pinning a client to one replica)."""
    return f"adp/disc/reward/{_chunk('replica_id', replica_id)}"


def status_key(role: str, id: str) -> str:
    return f"adp/status/{_chunk('role', role)}/{_chunk('id', id)}"


def admin_key(role: str | None = None, id: str | None = None) -> str:
    """Where to send an admin command: all services, one role, or one service."""
    if role is None:
        return "adp/admin/all"
    if id is None:
        return f"adp/admin/{_chunk('role', role)}"
    return f"adp/admin/{_chunk('role', role)}/{_chunk('id', id)}"


def admin_listen_keys(role: str, id: str) -> tuple[str, str, str]:
    """The admin keys a service with this role and id listens on."""
    return admin_key(), admin_key(role), admin_key(role, id)


def alive_key(role: str, id: str) -> str:
    return f"adp/alive/{_chunk('role', role)}/{_chunk('id', id)}"


def alive_pattern(role: str | None = None) -> str:
    return ALIVE_ALL if role is None else f"adp/alive/{_chunk('role', role)}/*"


def parse_alive_key(key: str) -> tuple[str, str]:
    """'adp/alive/<role>/<id>' -> (role, id)."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[:2] != ["adp", "alive"]:
        raise ValueError(f"{key!r} is not a liveliness key adp/alive/<role>/<id>")
    return parts[2], parts[3]


# ---------------------------------------------------------------------------------------------------------------
# Sessions and the embedded router


class TransportError(RuntimeError):
    """A transport operation failed."""


class TransportTimeout(TransportError, TimeoutError):
    """Nobody answered a query on ``key`` within ``timeout`` seconds."""

    def __init__(self, key: str, timeout: float) -> None:
        super().__init__(f"no reply on '{key}' within {timeout:g} s (no queryable answered: is the service up?)")
        self.key, self.timeout = key, timeout


class RemoteError(TransportError):
    """The service behind ``key`` answered with an error reply."""

    def __init__(self, key: str, error: str, message: str, field: str = "") -> None:
        where = f" (field '{field}')" if field else ""
        super().__init__(f"'{key}' replied {error}{where}: {message}")
        self.key, self.error, self.remote_message, self.field = key, error, message, field


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and `port = 0` defaults)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    return f"tcp/127.0.0.1:{free_port() if port is None else port}"


def zenoh_config(
    mode: str,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
    tls: Mapping[str, Any] | None = None,
    access_control: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh config with explicit endpoints; multicast scouting off unless asked (it does not cross containers).
    ``tls``: the ``transport/link/tls`` section (``common.wire.security.tls_section``); ``access_control``: the
    router's rules (``common.wire.security.access_control``)."""
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"transport.mode {mode!r}: expected 'client', 'peer' or 'router'")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(dict(tls)))
    if access_control is not None:
        conf.insert_json5("access_control", json.dumps(dict(access_control)))
    return conf


def client_tls(credentials_dir: str | Path, identity: str | None, endpoints: Sequence[str]) -> dict[str, Any]:
    """The TLS section a client of ``identity`` presents (its certificate, the CA); every endpoint must be tls/."""
    if identity is None:
        raise TransportError("transport.credentials_dir is set but no identity was given (which certificate?)")
    try:
        require_tls(endpoints, f"{identity} connect endpoints")
        return tls_section(Credentials(Path(credentials_dir), identity), listen=False)
    except (ValueError, FileNotFoundError) as e:
        raise TransportError(str(e)) from e


def open_session(
    cfg: Any,
    *,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    identity: str | None = None,
) -> zenoh.Session:
    """Open a zenoh session from a ``TransportConfig``. Clients and peers connect to ``cfg.connect``; only a
    router listens on ``cfg.listen`` by default (a peer listening on the router's port would clash). With
    ``cfg.credentials_dir`` set the session presents ``identity``'s certificate (``common.wire.security``: a service
    role, or ``admin`` for operator tools) over tls/ endpoints."""
    m = mode or cfg.mode
    eps_listen = listen if listen is not None else (cfg.listen if m == "router" else ())
    eps_connect = connect if connect is not None else (cfg.connect if m != "router" else ())
    tls = None
    creds_dir = getattr(cfg, "credentials_dir", "")
    if creds_dir:
        tls = client_tls(creds_dir, identity, [*eps_connect, *eps_listen])
    conf = zenoh_config(m, connect=eps_connect, listen=eps_listen, multicast_scouting=cfg.multicast_scouting, tls=tls)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        who = f" as '{identity}'" if tls is not None else ""
        raise TransportError(
            f"cannot open a zenoh {m} session{who} (connect={list(eps_connect)}, listen={list(eps_listen)}): {e}"
        ) from e


class EmbeddedRouter:
    """A zenoh router inside this process (a Python session in router mode), for the single-machine default.
    With ``credentials_dir`` it listens on tls/ only, requires client certificates signed by that directory's CA
    and enforces ``common.wire.security.PERMISSIONS`` (deny by default)."""

    def __init__(
        self,
        listen: str | Sequence[str] | None = None,
        *,
        multicast_scouting: bool = False,
        credentials_dir: str | Path | None = None,
    ) -> None:
        scheme = "tls" if credentials_dir else "tcp"
        eps = [listen] if isinstance(listen, str) else list(listen or [f"{scheme}/127.0.0.1:{free_port()}"])
        self.endpoints: tuple[str, ...] = tuple(eps)
        self._multicast = multicast_scouting
        self.credentials_dir = Path(credentials_dir) if credentials_dir else None
        self.session: zenoh.Session | None = None

    @property
    def endpoint(self) -> str:
        return self.endpoints[0]

    def start(self) -> EmbeddedRouter:
        tls: dict[str, Any] | None = None
        acl: dict[str, Any] | None = None
        if self.credentials_dir is not None:
            try:
                require_tls(self.endpoints, "router listen endpoints")
                tls = tls_section(Credentials(self.credentials_dir, "router"), listen=True)
            except (ValueError, FileNotFoundError) as e:
                raise TransportError(f"cannot start the embedded zenoh router: {e}") from e
            acl = access_control()
        conf = zenoh_config(
            "router", listen=self.endpoints, multicast_scouting=self._multicast, tls=tls, access_control=acl
        )
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise TransportError(f"cannot start the embedded zenoh router on {list(self.endpoints)}: {e}") from e
        return self

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> EmbeddedRouter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_until(pred: Callable[[], bool], timeout: float, interval: float = 0.01) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` passes (for zenoh states that have no event to wait on)."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(interval)
    return True


# ---------------------------------------------------------------------------------------------------------------
# Put / query


def declare_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A reliable, BLOCK publisher (large fragmented messages are dropped under DROP)."""
    return session.declare_publisher(
        key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
    )


def publish(pub: zenoh.Publisher, kind: str, body: Mapping[str, Any], *, limits: WireLimits | None = None) -> int:
    """Encode and put on a publisher; returns the bytes sent."""
    data = encode(kind, body, limits=limits)
    pub.put(data)
    return len(data)


def put_msg(
    session: zenoh.Session, key: str, kind: str, body: Mapping[str, Any], *, limits: WireLimits | None = None
) -> int:
    """Encode and put with BLOCK congestion control; returns the bytes sent."""
    data = encode(kind, body, limits=limits)
    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
    return len(data)


def wait_for_subscribers(pub: zenoh.Publisher, timeout: float) -> bool:
    """True once some subscriber matches the publisher (so a put is not lost to a not-yet-routed subscription)."""
    return wait_until(lambda: bool(pub.matching_status.matching), timeout)  # type: ignore[attr-defined]


def wait_for_queryable(session: zenoh.Session, key: str, timeout: float) -> bool:
    """True once some queryable serves ``key``."""
    querier = session.declare_querier(key)
    try:
        return wait_until(lambda: bool(querier.matching_status.matching), timeout)  # type: ignore[attr-defined]
    finally:
        querier.undeclare()


def _reply_message(key: str, reply: zenoh.Reply, expect: tuple[str, ...], limits: WireLimits | None) -> Message:
    if reply.ok is not None:
        msg = decode(reply.ok.payload.to_bytes(), expect=(*expect, "error"), limits=limits)
    else:
        raw = reply.err.payload.to_bytes() if reply.err is not None else b""
        try:
            msg = decode(raw, expect="error", limits=limits)
        except WireError:
            raise RemoteError(key, "zenoh_error", raw[:500].decode("utf-8", "replace")) from None
    if msg.kind == "error":
        b = msg.body
        raise RemoteError(key, b["error"], b["message"], b.get("field", ""))
    return msg


def query_msg(
    session: zenoh.Session,
    key: str,
    kind: str,
    body: Mapping[str, Any],
    *,
    timeout: float,
    expect: str | tuple[str, ...],
    target: zenoh.QueryTarget | None = None,
    limits: WireLimits | None = None,
) -> Message:
    """Send one request, return the first reply decoded as ``expect``. Raises ``TransportTimeout`` when nobody
    answers, ``RemoteError`` on an error reply, ``WireError`` on a malformed reply."""
    return _query(session, key, kind, body, timeout=timeout, expect=expect, target=target, limits=limits, first=True)[0]


def query_all(
    session: zenoh.Session,
    key: str,
    kind: str,
    body: Mapping[str, Any],
    *,
    timeout: float,
    expect: str | tuple[str, ...],
    limits: WireLimits | None = None,
    errors: list[TransportError | WireError] | None = None,
) -> list[Message]:
    """Send one request to every matching queryable; all replies. Empty list if none. An error reply or a
    malformed one raises (``RemoteError``, ``WireError``), unless ``errors`` is given: then each such reply is
    appended there and the others are still returned (a status poll where one service is busy or broken keeps
    every other service's row)."""
    try:
        return _query(
            session,
            key,
            kind,
            body,
            timeout=timeout,
            expect=expect,
            target=zenoh.QueryTarget.ALL,
            limits=limits,
            first=False,
            errors=errors,
        )
    except TransportTimeout:
        return []


def _query(
    session: zenoh.Session,
    key: str,
    kind: str,
    body: Mapping[str, Any],
    *,
    timeout: float,
    expect: str | tuple[str, ...],
    target: zenoh.QueryTarget | None,
    limits: WireLimits | None,
    first: bool,
    errors: list[TransportError | WireError] | None = None,
) -> list[Message]:
    wanted = (expect,) if isinstance(expect, str) else tuple(expect)
    data = encode(kind, body, limits=limits)
    # query_all: every replier answers on the same key (e.g. adp/admin/all), which zenoh's default consolidation
    # would fold into one reply; keep them all.
    consolidation = None if first else zenoh.ConsolidationMode.NONE
    replies = session.get(
        key,
        payload=data,
        timeout=timeout,
        target=target,
        consolidation=consolidation,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    out: list[Message] = []
    bad = 0
    for reply in replies:
        try:
            out.append(_reply_message(key, reply, wanted, limits))
        except (RemoteError, WireError) as e:
            if errors is None:
                raise
            errors.append(e)
            bad += 1
            log.warning("%s: a reply left out: %s", key, e)
        if first:
            break
    if not out and not bad:
        raise TransportTimeout(key, timeout)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Liveliness


def declare_alive(session: zenoh.Session, role: str, id: str) -> zenoh.LivelinessToken:
    """Announce this service; the token vanishes when undeclared, garbage-collected (KEEP A REFERENCE) or when
    the session dies."""
    return session.liveliness().declare_token(alive_key(role, id))


def list_alive(session: zenoh.Session, role: str | None = None, *, timeout: float = 2.0) -> list[tuple[str, str]]:
    """(role, id) of every live service (of ``role``), sorted. Call it from a session WITHOUT an AliveWatcher:
    zenoh 1.10 may answer from an incomplete local table there (seen ~40% on fresh sessions); use
    ``AliveWatcher.alive()`` instead."""
    found: set[tuple[str, str]] = set()
    for reply in session.liveliness().get(alive_pattern(role), timeout=timeout):
        if reply.ok is not None:
            found.add(parse_alive_key(str(reply.ok.key_expr)))
    return sorted(found)


class AliveWatcher:
    """Tracks live (role, id) pairs from liveliness join / leave events (current tokens included)."""

    def __init__(
        self, session: zenoh.Session, role: str | None = None, on_change: Callable[[str, str, bool], None] | None = None
    ) -> None:
        self._cond = threading.Condition()
        self._alive: set[tuple[str, str]] = set()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(alive_pattern(role), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            rid = parse_alive_key(str(sample.key_expr))
        except ValueError:
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self._alive.add if joined else self._alive.discard)(rid)
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(rid[0], rid[1], joined)

    def alive(self) -> set[tuple[str, str]]:
        with self._cond:
            return set(self._alive)

    def wait_for(self, pred: Callable[[set[tuple[str, str]]], bool], timeout: float) -> bool:
        """Wait until ``pred(alive set)`` holds; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: pred(self._alive), timeout=timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> AliveWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
