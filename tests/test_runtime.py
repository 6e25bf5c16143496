"""ServiceRuntime over a real embedded router: liveliness, status and admin queries, real /metrics scrapes."""

from __future__ import annotations

import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client.parser import text_string_to_metric_families

from common.config import Config, load_config
from common.wire.transport import (
    EmbeddedRouter,
    RemoteError,
    admin_key,
    list_alive,
    loopback_endpoint,
    open_session,
    query_all,
    query_msg,
    wait_until,
)
from services.runtime import ServiceRuntime, flat_metrics, metric_name


@pytest.fixture()
def router_cfg() -> Iterator[Config]:
    ep = loopback_endpoint()
    with EmbeddedRouter(ep):
        yield load_config(None, [f'transport.connect=["{ep}"]'])


def _scrape(port: int) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return {s.name: s.value for fam in text_string_to_metric_families(text) for s in fam.samples}


def test_metric_name_is_sanitised() -> None:
    assert metric_name("learner", "reward/track_lin_vel") == "adp_learner_reward_track_lin_vel"
    assert metric_name("learner", "learner/env_steps_total") == "adp_learner_env_steps_total"
    assert metric_name("actor", "loss.KL--div") == "adp_actor_loss_kl_div"
    assert flat_metrics({"learner/queue_depth": 2, "ppo/kl": 0.5}, "learner") == {"queue_depth": 2.0, "ppo_kl": 0.5}


def test_runtime_liveliness_status_admin_and_metrics(router_cfg: Config) -> None:
    counts = {"chunks_total": 3.0, "loss/value": 0.25}
    rt = ServiceRuntime(router_cfg, role="learner", instance_id="learner-t", metrics_port=0)
    rt.add_metrics(lambda: counts)
    latency = rt.histogram("update_seconds", "time of one update")
    latency.observe(0.2)
    paused: list[bool] = []

    def pause(_args: object) -> dict[str, bool]:
        paused.append(True)
        return {"paused": True}

    rt.on_admin("pause", pause)
    client = open_session(router_cfg.transport)
    try:
        assert wait_until(lambda: ("learner", "learner-t") in list_alive(client, timeout=1.0), 20.0)
        # status of every service through the 'all' admin key
        replies = query_all(client, admin_key(), "admin", {"command": "status"}, timeout=10.0, expect="status")
        assert [(m.body["role"], m.body["id"]) for m in replies] == [("learner", "learner-t")]
        assert replies[0].body["metrics"]["chunks_total"] == 3.0
        ack = query_msg(client, admin_key("learner"), "admin", {"command": "pause"}, timeout=10.0, expect="ack")
        assert ack.body["ok"] and ack.body["result"] == {"paused": True} and paused == [True]
        # an admin command the service does not handle gets an error reply naming it
        with pytest.raises(RemoteError, match="scale"):
            query_msg(client, admin_key("learner"), "admin", {"command": "scale"}, timeout=10.0, expect="ack")
        # args that are not a map: a bad_request naming 'args', counted; the handler is not called
        from common.wire.codec import WireError
        from common.wire.messages import decode, encode

        with pytest.raises(WireError, match="args"):  # the sender's own encode refuses it (the admin check)
            query_msg(
                client, admin_key("learner"), "admin", {"command": "pause", "args": [1, 2]}, timeout=10.0, expect="ack"
            )
        forged = encode("admin", {"command": "pause", "args": [1, 2]}, validate_body=False)
        raw = list(client.get(admin_key("learner"), payload=forged, timeout=10.0))
        assert raw and raw[0].ok is not None
        err = decode(raw[0].ok.payload.to_bytes(), expect="error")
        assert err.body["error"] == "bad_request" and err.body["field"] == "args" and paused == [True]
        # a real HTTP scrape: counters keep their _total sample, gauges their name
        samples = _scrape(rt.metrics_port)
        assert samples["adp_learner_chunks_total"] == 3.0
        assert samples["adp_learner_loss_value"] == 0.25
        assert samples["adp_learner_up"] == 1.0
        assert samples["adp_learner_update_seconds_count"] == 1.0
        assert samples["adp_learner_update_seconds_sum"] == pytest.approx(0.2)
        assert samples["adp_learner_admin_bad_requests_total"] == 2.0
        text = urllib.request.urlopen(f"http://127.0.0.1:{rt.metrics_port}/metrics", timeout=10).read().decode()
        rejected = {
            tuple(sorted(x.labels.items())): x.value
            for fam in text_string_to_metric_families(text)
            for x in fam.samples
            if x.name == "adp_learner_messages_rejected_total"
        }
        assert rejected == {
            (("error", "ValueError"), ("kind", "admin")): 1.0,  # the unhandled 'scale'
            (("error", "WireError"), ("kind", "admin")): 1.0,
        }
    finally:
        rt.close()
    try:
        assert wait_until(lambda: ("learner", "learner-t") not in list_alive(client, timeout=1.0), 20.0)
    finally:
        client.close()


def test_signal_handlers_are_in_place_before_the_liveliness_token(
    router_cfg: Config, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whoever sees a service's token may SIGTERM it at once (a supervisor, a test): the handler that turns the
    signal into ``rt.stop`` must already be installed, or the default action kills the process mid-start (exit -15).
    """
    import signal

    import services.runtime as runtime

    seen: list[object] = []
    real_declare = runtime.declare_alive

    def declare(*a: object, **kw: object) -> object:
        seen.append(signal.getsignal(signal.SIGTERM))
        return real_declare(*a, **kw)  # type: ignore[arg-type]

    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    monkeypatch.setattr(runtime, "declare_alive", declare)
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        rt = ServiceRuntime(router_cfg, role="actor", instance_id="actor-sig", handle_signals=True)
        try:
            assert seen and seen[0] is not signal.SIG_DFL, "token declared while SIGTERM still had its default action"
            signal.raise_signal(signal.SIGTERM)  # the handler now only sets stop
            assert rt.stop.is_set()
        finally:
            rt.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
