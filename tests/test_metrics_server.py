"""Metrics server: a real HTTP scrape of /metrics, parsed with prometheus_client's own parser."""

from __future__ import annotations

import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from common.metrics_server import MetricsServer, metric_name


def _scrape(url: str) -> dict[str, float]:
    with urllib.request.urlopen(url, timeout=10) as r:
        text = r.read().decode()
    return {s.name: s.value for fam in text_string_to_metric_families(text) for s in fam.samples}


def test_metric_names_are_sanitised() -> None:
    assert metric_name("actor", "reward/upright") == "adp_actor_reward_upright"
    assert metric_name("learner", "loss.kl-div") == "adp_learner_loss_kl_div"
    assert metric_name("reward", "Queue  len?") == "adp_reward_queue_len"


def test_scrape_core_metrics_and_counters_over_http() -> None:
    with MetricsServer("learner", port=0, addr="127.0.0.1") as ms:
        assert ms.port is not None and ms.port > 0
        ms.set_core({"loss/value": 0.25, "kl": 0.0125, "fps": 4000})
        ms.set_totals({"received_total": 3.0, "queue_len": 7.0})  # only *_total entries become counters
        ms.set_totals({"received_total": 5.0})  # 3 -> 5: the counter adds 2
        got = _scrape(ms.url)
        assert got["adp_learner_loss_value"] == 0.25 and got["adp_learner_kl"] == 0.0125
        assert got["adp_learner_fps"] == 4000.0
        assert got["adp_learner_received_total"] == 5.0
        assert not any(k.startswith("adp_learner_queue_len") for k in got)
        assert not any(k.startswith("python_gc") for k in got)  # a per-service registry, not the global one
        ms.set_core({"kl": 0.5})
        assert _scrape(ms.url)["adp_learner_kl"] == 0.5


def test_two_servers_in_one_process_are_independent() -> None:
    with MetricsServer("actor", addr="127.0.0.1") as a, MetricsServer("actor", addr="127.0.0.1") as b:
        assert a.port != b.port
        a.set_core({"fps": 1.0})
        b.set_core({"fps": 2.0})
        assert _scrape(a.url)["adp_actor_fps"] == 1.0 and _scrape(b.url)["adp_actor_fps"] == 2.0
