"""Authentication and authorisation on a real zenoh router on loopback (mutual TLS + access control).

The expected matrix below is written out by hand (who may do what on which key), independently of
``common.wire.security.PERMISSIONS``: the router built from PERMISSIONS must allow exactly these and deny the rest.
Every identity of the system (``monitor`` included: it may only subscribe to rollout chunks), plus ``stranger``
(a certificate signed by the CA whose name is no role), is tried for every operation on every key of a table.

Waiting: an allowed operation is waited for as an event (a sample, a reply, a token) with a generous timeout. A
denial cannot send an event, so it is the absence of one for ``DENY_WINDOW`` after the allowed operations of the
same round have arrived (the denied ones were issued first), and for queries the query's own timeout.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common.config import TransportConfig
from common.wire import transport as tp
from common.wire.security import (
    IDENTITIES,
    PERMISSIONS,
    RELAY,
    access_control,
    identity_for_role,
    issue_certificate,
    make_credentials,
    router_config_json5,
    router_tls_section,
)

WHO = ("admin", "monitor", "dataset", "actor", "learner", "disc_trainer", "reward", "stranger")
DENY_WINDOW = 1.0  # s: nothing denied may arrive within this after the allowed ones have
EVENT_TIMEOUT = 20.0  # s: an allowed sample / reply / token arrives well within this on loopback
QUERY_TIMEOUT = 2.0  # s: a denied query is never answered; it ends at this timeout

# key -> (a subscriber allowed to receive it, identities whose put on it is delivered)
PUT = {
    "adp/policy/weights": ("actor", {"learner"}),
    "adp/disc/weights": ("reward", {"disc_trainer"}),
    "adp/rollout/a1": ("learner", {"actor"}),
    "adp/windows/a1": ("disc_trainer", {"actor"}),
}
# key -> (who publishes it, identities that receive it when subscribed)
SUBSCRIBE = {
    "adp/policy/weights": ("learner", {"actor", "disc_trainer"}),
    "adp/disc/weights": ("disc_trainer", {"reward"}),
    "adp/rollout/a2": ("actor", {"learner", "monitor"}),  # monitor: the chaos tool's read-only tap
    "adp/windows/a2": ("actor", {"disc_trainer"}),
}
# key -> (who serves it, identities whose query is answered)
QUERY = {
    "adp/dataset/query": ("dataset", {"actor", "disc_trainer"}),
    "adp/disc/reward": ("reward", {"actor"}),
    "adp/disc/reward/r1": ("reward", {"actor"}),
    "adp/disc/weights": ("disc_trainer", {"reward"}),
    "adp/admin/all": ("learner", {"admin"}),
    "adp/admin/learner": ("learner", {"admin"}),
    "adp/admin/learner/l1": ("learner", {"admin"}),
    "adp/admin/disc_trainer": ("disc_trainer", {"admin", "learner"}),
    "adp/status/learner/l1": ("learner", {"admin"}),
    "adp/admin/stack": ("admin", {"admin"}),
}
# key -> (who queries it, identities whose queryable on it answers)
SERVE = {
    "adp/dataset/query": ("actor", {"dataset"}),
    "adp/disc/reward": ("actor", {"reward"}),
    "adp/disc/reward/r2": ("actor", {"reward"}),
    "adp/disc/weights": ("reward", {"disc_trainer"}),
    "adp/admin/learner": ("admin", {"learner"}),
    "adp/admin/stack": ("admin", {"admin"}),
    "adp/admin/all": ("admin", {"admin", "dataset", "actor", "learner", "disc_trainer", "reward"}),
}
# liveliness role -> identities that may declare adp/alive/<role>/<id>
TOKEN = {
    "actor": {"actor"},
    "learner": {"learner"},
    "disc_trainer": {"disc_trainer"},
    "reward": {"reward"},
    "dataset": {"dataset"},
    "stack": {"admin"},
}
# liveliness pattern -> (whose token is under it, identities that see it by subscription and by get)
WATCH = {
    "adp/alive/reward/*": ("reward", {"admin", "actor"}),
    "adp/alive/learner/*": ("learner", {"admin"}),
    "adp/alive/actor/*": ("actor", {"admin", "learner"}),
    "adp/alive/**": ("dataset", {"admin"}),
}


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = make_credentials(tmp_path_factory.mktemp("creds"))
    issue_certificate(d, "stranger")  # signed by the CA, but its name is no role
    return d


@pytest.fixture(scope="module")
def router(creds: Path) -> Iterator[tp.EmbeddedRouter]:
    with tp.EmbeddedRouter(credentials_dir=creds) as r:
        yield r


def tcfg(router: tp.EmbeddedRouter, creds: Path) -> TransportConfig:
    return TransportConfig(connect=(router.endpoint,), credentials_dir=str(creds))


class Sessions:
    """Fresh sessions per identity (a session answers its own queries / samples locally, so the publisher or
    server of a round never shares a session with the ones it is checked against)."""

    def __init__(self, cfg: TransportConfig) -> None:
        self.cfg = cfg
        self.opened: list[zenoh.Session] = []

    def __call__(self, identity: str) -> zenoh.Session:
        s = tp.open_session(self.cfg, identity=identity)
        self.opened.append(s)
        return s

    def close(self) -> None:
        for s in self.opened:
            s.close()


@pytest.fixture()
def sessions(router: tp.EmbeddedRouter, creds: Path) -> Iterator[Sessions]:
    s = Sessions(tcfg(router, creds))
    yield s
    s.close()


class Inbox:
    """Who a subscriber / watcher heard from (the payload or key names the sender)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: set[str] = set()

    def add(self, who: str) -> None:
        with self.cond:
            self.got.add(who)
            self.cond.notify_all()

    def wait_for(self, want: set[str], timeout: float = EVENT_TIMEOUT) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: want <= self.got, timeout=timeout)

    def snapshot(self) -> set[str]:
        with self.cond:
            return set(self.got)


def _adder(box: Inbox, who: str) -> Callable[[zenoh.Sample], None]:
    return lambda _sample: box.add(who)


def _replier(key: str, who: str) -> Callable[[zenoh.Query], None]:
    return lambda q: q.reply(key, who.encode())


def test_the_rules_are_those_of_the_table() -> None:
    """Every identity but the router has a policy; every service role maps to its own identity."""
    assert set(PERMISSIONS) == set(IDENTITIES) - {"router"}
    acl = access_control()
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    for role in ("actor", "learner", "disc_trainer", "reward", "dataset"):
        assert identity_for_role(role) == role
    assert identity_for_role("stack") == identity_for_role("cli") == "admin"
    with pytest.raises(ValueError, match="no identity"):
        identity_for_role("intruder")


@pytest.mark.parametrize("key", sorted(PUT))
def test_put_matrix(sessions: Sessions, key: str) -> None:
    observer_id, allowed = PUT[key]
    owner = next(iter(allowed))
    inbox = Inbox()
    observer = sessions(observer_id)
    sub = observer.declare_subscriber(key, lambda s: inbox.add(s.payload.to_bytes().decode()))
    route = tp.declare_publisher(sessions(owner), key)
    assert tp.wait_for_subscribers(route, EVENT_TIMEOUT), "the rightful publisher never saw the subscriber"
    putters = {who: sessions(who) for who in WHO}
    for who in sorted(WHO, key=lambda w: w in allowed):  # denied ones first
        putters[who].put(key, who.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
    assert inbox.wait_for(allowed), f"{key}: allowed puts from {sorted(allowed - inbox.snapshot())} never arrived"
    time.sleep(DENY_WINDOW)  # a denial has no event: the absence of the denied samples over this window
    assert inbox.snapshot() == allowed, f"{key}: puts accepted from {sorted(inbox.snapshot() - allowed)}"
    sub.undeclare()


@pytest.mark.parametrize("key", sorted(SUBSCRIBE))
def test_subscribe_matrix(sessions: Sessions, key: str) -> None:
    owner, allowed = SUBSCRIBE[key]
    inboxes = {who: Inbox() for who in WHO}
    subs = [sessions(who).declare_subscriber(key, _adder(inboxes[who], who)) for who in WHO]
    pub = tp.declare_publisher(sessions(owner), key)
    assert tp.wait_for_subscribers(pub, EVENT_TIMEOUT)

    def received() -> set[str]:
        return {w for w, box in inboxes.items() if box.snapshot()}

    # keep publishing (a subscription may reach the router a moment after another) until every allowed
    # subscriber has a sample, then for DENY_WINDOW more: no denied subscriber may get one
    deadline = time.monotonic() + EVENT_TIMEOUT
    while not allowed <= received() and time.monotonic() < deadline:
        pub.put(b"x")
        time.sleep(0.05)
    assert allowed <= received(), f"{key}: {sorted(allowed - received())} never received"
    end = time.monotonic() + DENY_WINDOW
    while time.monotonic() < end:
        pub.put(b"x")
        time.sleep(0.05)
    assert received() == allowed, f"{key}: delivered to {sorted(received() - allowed)}"
    for s in subs:
        s.undeclare()


def _replies(handler: Any) -> set[str]:
    return {r.ok.payload.to_bytes().decode() for r in handler if r.ok is not None}


@pytest.mark.parametrize("key", sorted(QUERY))
def test_query_matrix(sessions: Sessions, key: str) -> None:
    server, allowed = QUERY[key]
    qable = sessions(server).declare_queryable(key, lambda q: q.reply(key, server.encode()))
    probe = sessions(next(iter(allowed)))
    assert tp.wait_for_queryable(probe, key, EVENT_TIMEOUT)
    # every identity asks at once; an answered query ends at the reply, a denied one at its timeout
    handlers = {who: sessions(who).get(key, timeout=QUERY_TIMEOUT) for who in WHO}
    answered = {who for who, h in handlers.items() if _replies(h) == {server}}
    assert answered == allowed, f"{key}: answered {sorted(answered)}, expected {sorted(allowed)}"
    qable.undeclare()


@pytest.mark.parametrize("key", sorted(SERVE))
def test_serve_matrix(sessions: Sessions, key: str) -> None:
    querier_id, allowed = SERVE[key]
    qables = [sessions(who).declare_queryable(key, _replier(key, who)) for who in WHO]
    querier = sessions(querier_id)

    def ask() -> set[str]:
        return _replies(
            querier.get(
                key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=QUERY_TIMEOUT
            )
        )

    # the declarations reach the router one by one: ask until every allowed server has answered
    got = tp.wait_until(lambda: allowed <= ask(), EVENT_TIMEOUT, interval=0.05)
    assert got, f"{key}: allowed servers never answered"
    answered = ask()  # the router routes the query to every queryable it accepted, and only to those
    assert answered == allowed, f"{key}: answered by {sorted(answered)}, expected {sorted(allowed)}"
    for q in qables:
        q.undeclare()


def test_token_matrix(sessions: Sessions) -> None:
    seen = Inbox()

    def on_change(role: str, sid: str, joined: bool) -> None:
        if joined:
            seen.add(sid)

    watcher = tp.AliveWatcher(sessions("admin"), on_change=on_change)
    tokens = []
    expected = {f"{role}.{who}" for role, who_may in TOKEN.items() for who in who_may}
    for who in sorted(WHO, key=lambda w: w != "stranger"):
        s = sessions(who)
        for role in TOKEN:
            tokens.append(tp.declare_alive(s, role, f"{role}.{who}"))
    assert seen.wait_for(expected), f"missing tokens {sorted(expected - seen.snapshot())}"
    time.sleep(DENY_WINDOW)
    assert seen.snapshot() == expected, f"forged tokens accepted: {sorted(seen.snapshot() - expected)}"
    # a one-shot liveliness get (another session, no watcher in it) sees the same
    listed = {sid for _, sid in tp.list_alive(sessions("admin"), timeout=QUERY_TIMEOUT)}
    assert listed == expected
    watcher.close()
    del tokens


@pytest.mark.parametrize("pattern", sorted(WATCH))
def test_watch_matrix(sessions: Sessions, pattern: str) -> None:
    owner, allowed = WATCH[pattern]
    inboxes = {who: Inbox() for who in WHO}
    subs = [
        sessions(who).liveliness().declare_subscriber(pattern, _adder(inboxes[who], who), history=True) for who in WHO
    ]
    token = tp.declare_alive(sessions(owner), owner, "w1")
    for who in allowed:
        assert inboxes[who].wait_for({who}), f"{pattern}: {who} never saw the token"
    time.sleep(DENY_WINDOW)
    watchers = {w for w, box in inboxes.items() if box.snapshot()}
    assert watchers == allowed, f"{pattern}: token seen by {sorted(watchers - allowed)}"
    handlers = {who: sessions(who).liveliness().get(pattern, timeout=QUERY_TIMEOUT) for who in WHO}
    getters = {who for who, h in handlers.items() if any(r.ok is not None for r in h)}
    assert getters == allowed, f"{pattern}: liveliness get answered for {sorted(getters)}"
    for s in subs:
        s.undeclare()
    token.undeclare()


# ---------------------------------------------------------------------------------------------------------------
# Refused at the router / by the client


def _client_conf(endpoint: str, tls: dict[str, Any] | None) -> zenoh.Config:
    return tp.zenoh_config("client", connect=[endpoint], tls=tls)


def test_a_client_without_a_certificate_is_refused(router: tp.EmbeddedRouter, creds: Path) -> None:
    # TLS that trusts the router but presents no client certificate
    conf = _client_conf(router.endpoint, {"root_ca_certificate": str(creds / "ca.pem")})
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_plain_tcp_is_refused(router: tp.EmbeddedRouter) -> None:
    with pytest.raises(tp.TransportError):
        tp.open_session(TransportConfig(connect=("tcp/" + router.endpoint.split("/", 1)[1],)))


def test_a_certificate_from_another_ca_is_refused(router: tp.EmbeddedRouter, tmp_path: Path) -> None:
    other = make_credentials(tmp_path / "other", identities=("learner",))
    conf = TransportConfig(connect=(router.endpoint,), credentials_dir=str(other))
    with pytest.raises(tp.TransportError, match="as 'learner'"):
        tp.open_session(conf, identity="learner")


def test_the_router_certificate_does_not_work_as_a_client(router: tp.EmbeddedRouter, creds: Path) -> None:
    with pytest.raises(tp.TransportError):  # it is for serverAuth only
        tp.open_session(tcfg(router, creds), identity="router")


def test_a_client_refuses_an_impostor_router(creds: Path, tmp_path: Path) -> None:
    fake = make_credentials(tmp_path / "fake", identities=("router",))
    with tp.EmbeddedRouter(credentials_dir=fake) as impostor:
        with pytest.raises(tp.TransportError):
            tp.open_session(TransportConfig(connect=(impostor.endpoint,), credentials_dir=str(creds)), identity="actor")


def test_credentials_require_tls_endpoints_and_an_identity(creds: Path) -> None:
    with pytest.raises(tp.TransportError, match="tls/"):
        tp.open_session(TransportConfig(connect=("tcp/127.0.0.1:1",), credentials_dir=str(creds)), identity="actor")
    with pytest.raises(tp.TransportError, match="identity"):
        tp.open_session(TransportConfig(connect=("tls/127.0.0.1:1",), credentials_dir=str(creds)))
    with pytest.raises(tp.TransportError, match="tls/"):
        tp.EmbeddedRouter("tcp/127.0.0.1:1", credentials_dir=creds).start()
    with pytest.raises(tp.TransportError, match="missing"):
        tp.open_session(TransportConfig(connect=("tls/127.0.0.1:1",), credentials_dir=str(creds)), identity="nobody")


def test_credential_files_and_permissions(creds: Path) -> None:
    assert (creds.stat().st_mode & 0o777) == 0o700
    for name in IDENTITIES:
        assert ((creds / f"{name}.key").stat().st_mode & 0o777) == 0o600
        assert (creds / f"{name}.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
    assert ((creds / "ca.key").stat().st_mode & 0o777) == 0o600


# ---------------------------------------------------------------------------------------------------------------
# Services and the compose router config with credentials


def test_a_service_runtime_runs_with_its_role_certificate(secure_router: tuple[Any, Callable[..., Any]]) -> None:
    """The conftest helper: a runtime presents its role's certificate; only admin can ask it for its status."""
    from services.runtime import ServiceRuntime

    _, make_cfg = secure_router
    cfg = make_cfg()
    admin = tp.open_session(cfg.transport, identity="admin")
    actor = tp.open_session(cfg.transport, identity="actor")
    try:
        with tp.AliveWatcher(admin, "learner") as watcher, ServiceRuntime(cfg, role="learner", instance_id="l-9"):
            assert watcher.wait_for(lambda a: ("learner", "l-9") in a, EVENT_TIMEOUT)
            assert tp.wait_for_queryable(admin, tp.admin_key("learner", "l-9"), EVENT_TIMEOUT)
            reply = tp.query_msg(
                admin,
                tp.admin_key("learner", "l-9"),
                "admin",
                {"command": "status"},
                timeout=EVENT_TIMEOUT,
                expect="status",
            )
            assert reply.body["id"] == "l-9"
            with pytest.raises(tp.TransportTimeout):  # an actor cannot pause the learner
                tp.query_msg(
                    actor, tp.admin_key("learner"), "admin", {"command": "pause"}, timeout=QUERY_TIMEOUT, expect="ack"
                )
    finally:
        admin.close()
        actor.close()


def test_the_compose_router_config_is_generated_and_enforces_the_rules(creds: Path) -> None:
    """deploy/zenoh/router.json5 is what ``python -m common.wire.security`` writes, and zenoh runs it: a router from
    it (paths pointed at a local credentials dir) accepts the learner's weights and drops an actor's."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "deploy/zenoh/router.json5").read_text()
    assert text == router_config_json5("/run/secrets", ("tls/0.0.0.0:7447",)), (
        "regenerate: python -m common.wire.security"
    )
    port = tp.free_port()
    local = text.replace("/run/secrets", str(creds)).replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")
    conf = json.loads("\n".join(line for line in local.splitlines() if not line.startswith("//")))
    assert conf["plugins"]["rest"]["http_port"].startswith("127.0.0.1:")  # REST (no ACL) on loopback only
    del conf["plugins"]  # zenohd loads the REST plugin; a Python router has none
    zconf = zenoh.Config.from_json5(json.dumps(conf))
    with zenoh.open(zconf):
        cfg = TransportConfig(connect=(f"tls/127.0.0.1:{port}",), credentials_dir=str(creds))
        learner, actor, actor2 = (tp.open_session(cfg, identity=i) for i in ("learner", "actor", "actor"))
        try:
            inbox = Inbox()
            sub = actor2.declare_subscriber(tp.POLICY_WEIGHTS, lambda s: inbox.add(s.payload.to_bytes().decode()))
            pub = tp.declare_publisher(learner, tp.POLICY_WEIGHTS)
            assert tp.wait_for_subscribers(pub, EVENT_TIMEOUT)
            actor.put(tp.POLICY_WEIGHTS, b"actor")
            pub.put(b"learner")
            assert inbox.wait_for({"learner"})
            time.sleep(DENY_WINDOW)
            assert inbox.snapshot() == {"learner"}
            sub.undeclare()
        finally:
            for s in (learner, actor, actor2):
                s.close()


# ---------------------------------------------------------------------------------------------------------------
# Two routers (one per host, services/stack/partition.py): the link between them relays, each enforces the rules


def _router(creds: Path, listen: str, *, connect: str | None = None, peers: tuple[str, ...] = ()) -> zenoh.Session:
    return zenoh.open(
        tp.zenoh_config(
            "router",
            listen=[listen],
            connect=[connect] if connect else [],
            tls=router_tls_section(creds, relay=connect is not None),
            access_control=access_control(peer_routers=peers),
        )
    )


def test_two_routers_relay_for_each_other_and_still_enforce_the_rules(tmp_path: Path) -> None:
    """Router B connects to router A with the relay certificate. Allowed traffic crosses (an actor on B to the
    learner on A, the learner's weights to an actor on B); what B's rules deny never reaches A; and a router that
    names no peer (every single-router deployment) relays nothing for a relay certificate."""
    d = make_credentials(tmp_path / "creds", identities=(*IDENTITIES, RELAY))
    ea, eb, ec = (f"tls/127.0.0.1:{tp.free_port()}" for _ in range(3))
    ra = _router(d, ea, peers=(RELAY,))
    rb = _router(d, eb, connect=ea, peers=("router",))
    rc = _router(d, ec, connect=ea)  # B's twin, but router A's link to it is accepted under no rule of C
    opened: list[zenoh.Session] = [ra, rb, rc]

    def client(endpoint: str, identity: str) -> zenoh.Session:
        opened.append(tp.open_session(TransportConfig(connect=(endpoint,), credentials_dir=str(d)), identity=identity))
        return opened[-1]

    try:
        chunks, weights, on_c = Inbox(), Inbox(), Inbox()
        learner = client(ea, "learner")
        learner.declare_subscriber("adp/rollout/*", lambda s: chunks.add(s.payload.to_bytes().decode()))
        client(eb, "actor").declare_subscriber(
            "adp/policy/weights", lambda s: weights.add(s.payload.to_bytes().decode())
        )
        client(ec, "actor").declare_subscriber("adp/policy/weights", lambda s: on_c.add(s.payload.to_bytes().decode()))
        actor_b = client(eb, "actor")
        forger_b = client(eb, "actor")  # an actor on B publishing policy weights: denied by B
        pub = tp.declare_publisher(actor_b, "adp/rollout/b1")
        assert tp.wait_for_subscribers(pub, EVENT_TIMEOUT), "the learner's subscription never crossed the link"
        pub.put(b"chunk")
        wpub = tp.declare_publisher(learner, "adp/policy/weights")
        assert tp.wait_for_subscribers(wpub, EVENT_TIMEOUT)
        forger_b.put("adp/policy/weights", b"forged", congestion_control=zenoh.CongestionControl.BLOCK)
        wpub.put(b"learner")
        assert chunks.wait_for({"chunk"}) and weights.wait_for({"learner"})
        time.sleep(DENY_WINDOW)
        assert weights.snapshot() == {"learner"}, "B relayed a put its own rules deny"
        assert on_c.snapshot() == set(), "a router without peers relayed for a relay certificate"
    finally:
        for s in reversed(opened):
            s.close()
