"""Transport against a real zenoh router on loopback (embedded, multicast scouting off, a free port)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pytest
import zenoh

from common.config import TransportConfig
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import Message, WireError
from common.wire.messages import decode, encode

WAIT = 10.0  # generous: events, not sleeps


@pytest.fixture(scope="module")
def router() -> Iterator[tp.EmbeddedRouter]:
    with tp.EmbeddedRouter(tp.loopback_endpoint()) as r:
        yield r


@pytest.fixture(scope="module")
def cfg(router: tp.EmbeddedRouter) -> TransportConfig:
    return dataclasses.replace(TransportConfig(), mode="client", connect=(router.endpoint,))


@pytest.fixture(scope="module")
def pair(cfg: TransportConfig) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    a, b = tp.open_session(cfg), tp.open_session(cfg)
    yield a, b
    a.close()
    b.close()


def _reward_handler(req: Message) -> tuple[str, Mapping[str, Any]]:
    w = req.body["windows"]  # [N, W]
    return "reward_reply", {
        "request_id": req.body["request_id"],
        "rewards": w.sum(axis=1),
        "d": w[:, 0].copy(),
        "d_version": 7,
        "replica_id": "r0",
    }


def test_put_through_router(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = tp.status_key("actor", "a0")
    with zw.MessageSubscriber(b, tp.STATUS_ALL, expect="status") as sub:
        pub = tp.declare_publisher(a, key)
        assert tp.wait_for_subscribers(pub, WAIT)
        n = tp.publish(pub, "status", {"role": "actor", "id": "a0", "version": 3, "metrics": {"fps": 1200.0}})
        got = sub.get(timeout=WAIT)
        assert got is not None and got.key == key and got.nbytes == n
        assert got.message.body == {"role": "actor", "id": "a0", "version": 3, "metrics": {"fps": 1200.0}}
        pub.undeclare()
    # Large messages (4 MiB of windows each) cross intact and in order with BLOCK congestion control.
    w = np.random.default_rng(0).standard_normal((32768, 32)).astype(np.float32)
    with zw.MessageSubscriber(b, tp.WINDOWS_ALL, expect="feature_windows") as wsub:
        pub = tp.declare_publisher(a, tp.windows_key("a0"))
        assert tp.wait_for_subscribers(pub, WAIT)
        tp.publish(pub, "feature_windows", {"actor_id": "a0", "seq": 1, "windows": w})
        tp.put_msg(a, tp.windows_key("a0"), "feature_windows", {"actor_id": "a0", "seq": 2, "windows": -w})
        first, second = wsub.get(timeout=WAIT), wsub.get(timeout=WAIT)
        assert first is not None and second is not None
        assert (first.message.body["seq"], second.message.body["seq"]) == (1, 2)
        np.testing.assert_array_equal(first.message.body["windows"], w)
        np.testing.assert_array_equal(second.message.body["windows"], -w)
        pub.undeclare()


def test_subscriber_counts_malformed_and_drops_oldest(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = tp.status_key("learner", "l0")
    with zw.MessageSubscriber(b, key, expect="status", maxsize=2) as sub:
        pub = a.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        assert tp.wait_for_subscribers(pub, WAIT)
        pub.put(b"\x93garbage")  # malformed: counted, not queued
        for v in range(4):
            tp.publish(pub, "status", {"role": "learner", "id": "l0", "version": v, "metrics": {}})
        assert tp.wait_until(lambda: sub.stats()["received_total"] == 4, WAIT)
        s = sub.stats()
        assert s["decode_errors_total"] == 1 and s["dropped_total"] == 2  # 4 in, queue of 2: the 2 oldest dropped
        assert [r.message.body["version"] for r in sub.drain()] == [2, 3]
        pub.undeclare()


def test_subscriber_holds_at_most_its_byte_budget(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    """A sender of large messages cannot make a receiver queue more than ``max_queue_bytes``: five 1 MiB-ish
    messages into a budget of 2.5 of them keep the newest two, the three oldest are dropped and counted, and the
    budget is given back as they are taken (maxsize alone would have kept all five)."""
    from common.wire.codec import WireLimits

    a, b = pair
    key = tp.windows_key("bytes0")
    w = np.zeros((8192, 32), np.float32)  # 1 MiB of windows
    n = len(encode("feature_windows", {"actor_id": "bytes0", "seq": 0, "windows": w}))
    limits = WireLimits(max_queue_bytes=int(2.5 * n))
    with zw.MessageSubscriber(b, key, expect="feature_windows", maxsize=64, limits=limits) as sub:
        pub = tp.declare_publisher(a, key)
        assert tp.wait_for_subscribers(pub, WAIT)
        for seq in range(5):
            tp.publish(pub, "feature_windows", {"actor_id": "bytes0", "seq": seq, "windows": w})
        assert tp.wait_until(lambda: sub.stats()["received_total"] == 5, WAIT)
        s = sub.stats()
        assert s["dropped_total"] == 3 and s["queue_len"] == 2 and s["queue_bytes"] == 2 * n
        first = sub.get(timeout=WAIT)
        assert first is not None and first.message.body["seq"] == 3 and sub.queued_bytes == n
        assert [r.message.body["seq"] for r in sub.drain()] == [4] and sub.queued_bytes == 0
        pub.undeclare()
    with pytest.raises(Exception, match="max_queue_bytes"):
        from common.config import load_config

        load_config(None, ["transport.max_queue_bytes=1024"])


def test_a_chunk_of_an_older_schema_version_is_rejected_and_counted(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    """A rollout_chunk v2 (before issue 14: ADP's r^D in its own adp_reward field) from a stale actor: the
    subscriber refuses it and counts it as (rollout_chunk, UnsupportedVersion), what the learner exposes as
    ``adp_learner_messages_rejected_total{kind="rollout_chunk", error="UnsupportedVersion"}``."""
    import msgpack

    a, b = pair
    key = tp.rollout_key("stale-actor")
    old = {
        "kind": "rollout_chunk",
        "v": 2,
        "body": {"actor_id": "stale-actor", "seq": 0, "policy_version": 0, "adp_reward": [[0.5, 0.5]]},
    }  # the version is checked first: the body is not looked at
    rejections = zw.Rejections()
    with zw.MessageSubscriber(b, key, expect="rollout_chunk", rejections=rejections) as sub:
        pub = tp.declare_publisher(a, key)
        assert tp.wait_for_subscribers(pub, WAIT)
        pub.put(msgpack.packb(old))
        assert tp.wait_until(lambda: sub.stats()["decode_errors_total"] == 1, WAIT)
        assert rejections.snapshot() == {("rollout_chunk", "UnsupportedVersion"): 1.0}
        assert sub.stats()["received_total"] == 0
        pub.undeclare()


def test_query_through_router(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    with zw.MessageQueryable(b, [tp.REWARD_SHARED, tp.reward_key("r0")], _reward_handler, expect="reward_request"):
        assert tp.wait_for_queryable(a, tp.REWARD_SHARED, WAIT)
        w = np.array([[1.0, 2.0], [3.0, -4.0]], np.float32)
        m = tp.query_msg(
            a,
            tp.REWARD_SHARED,
            "reward_request",
            {"request_id": "q1", "windows": w},
            timeout=WAIT,
            expect="reward_reply",
        )
        assert m.kind == "reward_reply" and m.body["d_version"] == 7
        np.testing.assert_array_equal(m.body["rewards"], [3.0, -1.0])  # 1+2, 3-4
        m2 = tp.query_msg(
            a,
            tp.reward_key("r0"),
            "reward_request",
            {"request_id": "q2", "windows": w},
            timeout=WAIT,
            expect="reward_reply",
        )
        assert m2.body["request_id"] == "q2"


def test_query_nobody_serves_times_out(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, _ = pair
    key = tp.reward_key("nobody")
    with pytest.raises(tp.TransportTimeout, match="adp/disc/reward/nobody") as ei:
        tp.query_msg(
            a,
            key,
            "reward_request",
            {"request_id": "x", "windows": np.zeros((1, 2), np.float32)},
            timeout=0.5,
            expect="reward_reply",
        )
    assert ei.value.key == key and isinstance(ei.value, TimeoutError)


def test_queryable_answers_bad_requests_and_keeps_serving(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = tp.reward_key("r1")

    def handler(req: Message) -> tuple[str, Mapping[str, Any]]:
        if req.body["request_id"] == "boom":
            raise RuntimeError("handler bug")
        return _reward_handler(req)

    with zw.MessageQueryable(b, key, handler, expect="reward_request") as q:
        assert tp.wait_for_queryable(a, key, WAIT)
        # Garbage bytes: an error reply, decodable as the 'error' message.
        replies = list(a.get(key, payload=b"\xc1\xc1not msgpack", timeout=WAIT))
        assert len(replies) == 1 and replies[0].ok is not None
        err = decode(replies[0].ok.payload.to_bytes(), expect="error")
        assert err.body["error"] == "bad_request"
        # A NaN in the windows: the error names the field.
        bad = np.array([[0.0, np.nan]], np.float32)
        raw = encode("reward_request", {"request_id": "n", "windows": bad}, validate_body=False)  # forged
        with pytest.raises(WireError, match="windows"):
            decode(raw)
        replies = list(a.get(key, payload=raw, timeout=WAIT))
        body = decode(replies[0].ok.payload.to_bytes(), expect="error").body  # type: ignore[union-attr]
        assert body["field"] == "windows" and "non-finite" in body["message"]
        # The wrong message kind: RemoteError naming the key and the field.
        with pytest.raises(tp.RemoteError, match=key) as ei:
            tp.query_msg(
                a,
                key,
                "status",
                {"role": "x", "id": "y", "version": 0, "metrics": {}},
                timeout=WAIT,
                expect="reward_reply",
            )
        assert ei.value.error == "bad_request" and ei.value.field == "kind"
        with pytest.raises(tp.RemoteError, match="internal"):
            tp.query_msg(
                a,
                key,
                "reward_request",
                {"request_id": "boom", "windows": np.zeros((1, 2), np.float32)},
                timeout=WAIT,
                expect="reward_reply",
            )
        # ...and it still serves good requests.
        ok = tp.query_msg(
            a,
            key,
            "reward_request",
            {"request_id": "good", "windows": np.ones((3, 2), np.float32)},
            timeout=WAIT,
            expect="reward_reply",
        )
        np.testing.assert_array_equal(ok.body["rewards"], [2.0, 2.0, 2.0])
        s = q.stats()
        assert s == {"requests_total": 5.0, "bad_requests_total": 3.0, "errors_total": 1.0, "rejected_total": 0.0}


def test_liveliness_join_and_leave(cfg: TransportConfig, pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    events: list[tuple[str, str, bool]] = []
    with tp.AliveWatcher(b, "actor", on_change=lambda r, i, j: events.append((r, i, j))) as w:
        tok = tp.declare_alive(a, "actor", "a7")
        assert w.wait_for(lambda s: ("actor", "a7") in s, WAIT)
        # One-shot listing from a session without a watcher (zenoh 1.10 answers a liveliness get from a session
        # that also holds a liveliness subscriber from an incomplete local table: use the watcher there).
        c = tp.open_session(cfg)
        assert ("actor", "a7") in tp.list_alive(c, "actor", timeout=WAIT)
        tok.undeclare()
        assert w.wait_for(lambda s: ("actor", "a7") not in s, WAIT)
        # A session that goes away takes its token with it.
        tok8 = tp.declare_alive(c, "actor", "a8")  # noqa: F841  (a dropped token is undeclared: keep it)
        assert w.wait_for(lambda s: ("actor", "a8") in s, WAIT)
        c.close()
        assert w.wait_for(lambda s: ("actor", "a8") not in s, WAIT)
    assert events == [("actor", "a7", True), ("actor", "a7", False), ("actor", "a8", True), ("actor", "a8", False)]


def test_session_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="transport.mode"):
        tp.zenoh_config("broker")
    dead = dataclasses.replace(TransportConfig(), connect=(tp.loopback_endpoint(),))  # nobody listens there
    with pytest.raises(tp.TransportError, match="cannot open a zenoh client session"):
        tp.open_session(dead)


def test_keys_are_built_in_one_place() -> None:
    assert tp.rollout_key("a0") == "adp/rollout/a0"
    assert tp.reward_key("r1") == "adp/disc/reward/r1"
    assert tp.admin_listen_keys("actor", "a0") == ("adp/admin/all", "adp/admin/actor", "adp/admin/actor/a0")
    assert tp.parse_alive_key(tp.alive_key("learner", "l0")) == ("learner", "l0")
    for bad in ("", "a/b", "a*", "x y"):
        with pytest.raises(ValueError, match="actor_id"):
            tp.rollout_key(bad)


def test_a_status_poll_keeps_every_good_reply_when_one_service_errs_or_replies_garbage(cfg: TransportConfig) -> None:
    """``adp status`` over three services on adp/admin/all: a learner that answers, an actor whose handler raises
    (an 'internal' error reply, as a busy or broken service gives) and a queryable that replies bytes that are no
    message. The first bad reply used to raise out of the poll and lose the learner's row; now each bad one is
    handed back beside the good ones, and the CLI shows the bad services alive but not answered."""
    import time

    from cli.admin_cmd import collect_status

    def boom(_m: Message) -> tuple[str, Mapping[str, Any]]:
        raise RuntimeError("busy")

    status = {"role": "learner", "id": "l0", "version": 3, "metrics": {}}
    cli, good, bad, raw = (tp.open_session(cfg) for _ in range(4))
    try:
        q1 = zw.MessageQueryable(
            good, tp.admin_listen_keys("learner", "l0"), lambda m: ("status", status), expect="admin"
        )
        q2 = zw.MessageQueryable(bad, tp.admin_listen_keys("actor", "a0"), boom, expect="admin")
        q3 = raw.declare_queryable(tp.admin_key(), lambda q: q.reply(tp.admin_key(), b"\xc1 not msgpack"))
        tokens = [tp.declare_alive(good, "learner", "l0"), tp.declare_alive(bad, "actor", "a0")]
        errors: list[tp.TransportError | WireError] = []
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:  # until all three queryables have reached the router (a reply each)
            errors = []
            got = tp.query_all(
                cli, tp.admin_key(), "admin", {"command": "status"}, timeout=WAIT, expect="status", errors=errors
            )
            if len(got) == 1 and len(errors) == 2:
                break
        assert [m.body["id"] for m in got] == ["l0"]
        assert sorted(type(e).__name__ for e in errors) == ["RemoteError", "WireError"]
        with pytest.raises((tp.RemoteError, WireError)):  # without ``errors`` a bad reply still raises
            tp.query_all(cli, tp.admin_key(), "admin", {"command": "status"}, timeout=WAIT, expect="status")
        rows = {r["id"]: r for r in collect_status(cli, WAIT)}
        assert rows["l0"]["answered"] and rows["l0"]["version"] == 3
        assert rows["a0"]["alive"] and not rows["a0"]["answered"]
        del tokens
        q1.close()
        q2.close()
        q3.undeclare()
    finally:
        for s in (cli, good, bad, raw):
            s.close()
