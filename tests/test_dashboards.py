"""The Grafana dashboard against a real Prometheus (issue 15): the Prometheus server binary scrapes a running
embedded stack (the secured ``adp up`` stack, every /metrics on loopback) with the job names of
deploy/prometheus/prometheus.yml, and every PromQL expression of deploy/grafana/dashboards/adp.json is evaluated
through Prometheus's HTTP query API. Each must return a non-empty, finite result; one that does not fails naming
its panel.

Waits are on events: the stack's status replies (learner updated, an episode ended), Prometheus's readiness
endpoint, ``up == 1`` for every target, then each query until it answers (or a deadline, which fails the test).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from common.config import load_config
from common.wire.transport import admin_key, free_port, open_session, query_all, wait_until
from services.stack.presets import SMALL_TRAINING
from services.stack.supervisor import EmbeddedStack

ROOT = Path(__file__).resolve().parents[1]
SMALL = [*SMALL_TRAINING, "ppo.checkpoint_every=0", "run.total_steps=100000000"]
WAIT = 300.0
# compose service name (deploy/prometheus/prometheus.yml's DNS names) -> the role whose processes it runs
COMPOSE_ROLE = {
    "actor": "actor",
    "discriminator": "reward",
    "discriminator-trainer": "disc_trainer",
    "learner": "learner",
    "dataset": "dataset",
}

pytestmark = pytest.mark.skipif(
    shutil.which("prometheus") is None,
    reason="the prometheus binary is missing: bash scripts/test.sh installs it (apt-get install prometheus)",
)


def dashboard_queries() -> list[tuple[str, str]]:
    """(panel title, expr) of every target of every panel (rows' nested panels included)."""
    board = json.loads((ROOT / "deploy/grafana/dashboards/adp.json").read_text())
    out: list[tuple[str, str]] = []

    def walk(panels: list[dict[str, Any]]) -> None:
        for p in panels:
            out.extend((p.get("title", "?"), t["expr"]) for t in p.get("targets", []) if t.get("expr"))
            walk(p.get("panels", []))

    walk(board["panels"])
    return out


def scrape_config(ports: dict[str, list[int]]) -> dict[str, Any]:
    """deploy/prometheus/prometheus.yml with each DNS discovery replaced by the stack's loopback ports."""
    deployed = yaml.safe_load((ROOT / "deploy/prometheus/prometheus.yml").read_text())
    jobs = []
    for job in deployed["scrape_configs"]:
        names = [n for sd in job["dns_sd_configs"] for n in sd["names"]]
        targets = [f"127.0.0.1:{p}" for n in names for p in ports.get(COMPOSE_ROLE[n], [])]
        assert targets, f"job {job['job_name']}: no running process of {names}"
        jobs.append(
            {
                "job_name": job["job_name"],
                "scrape_interval": "1s",
                "scrape_timeout": "1s",
                "static_configs": [{"targets": targets}],
            }
        )
    return {"global": {"scrape_interval": "1s", "evaluation_interval": "1s"}, "scrape_configs": jobs}


class QueryError(RuntimeError):
    """Prometheus refused a query."""


class Prometheus:
    def __init__(self, config: dict[str, Any], workdir: Path) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "prometheus.yml").write_text(yaml.safe_dump(config))
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(workdir / "prometheus.log", "wb")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(
            [
                "prometheus",
                f"--config.file={workdir / 'prometheus.yml'}",
                f"--storage.tsdb.path={workdir / 'data'}",
                f"--web.listen-address=127.0.0.1:{self.port}",
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.logfile = workdir / "prometheus.log"

    def ready(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"prometheus exited {self.proc.returncode}: {self.logfile.read_text()[-2000:]}")
        try:
            return urllib.request.urlopen(f"{self.url}/-/ready", timeout=2).status == 200
        except OSError:
            return False

    def query(self, expr: str) -> list[dict[str, Any]]:
        """The instant-query result; a query Prometheus refuses (bad syntax: 400, execution error: 422) raises
        QueryError with Prometheus's message."""
        url = f"{self.url}/api/v1/query?{urllib.parse.urlencode({'query': expr})}"
        try:
            body = json.loads(urllib.request.urlopen(url, timeout=10).read())
        except urllib.error.HTTPError as e:
            detail = json.loads(e.read() or b"{}")
            raise QueryError(f"{e.code} {detail.get('errorType')}: {detail.get('error')}") from e
        assert body["status"] == "success", body
        result: list[dict[str, Any]] = body["data"]["result"]
        return result

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def finite_answer(result: Any) -> bool:
    """A non-empty vector of finite samples (not an error message, not [], no NaN / Inf)."""
    return isinstance(result, list) and bool(result) and all(math.isfinite(float(r["value"][1])) for r in result)


@pytest.fixture()
def stack(quick_dataset: Path, tmp_path: Path) -> Iterator[EmbeddedStack]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data_dir = tmp_path / "datasets"
    data_dir.mkdir()
    (data_dir / "quick").symlink_to(quick_dataset, target_is_directory=True)
    cfg = load_config(None, [*SMALL, f'transport.connect=["{endpoint}"]'])
    st = EmbeddedStack(
        cfg, tmp_path / "run", endpoint=endpoint, actors=1, reward_replicas=1, data_dir=data_dir, quick_dataset=True
    )
    st.start()
    try:
        yield st
    finally:
        st.stop(grace_s=30.0)


def test_every_dashboard_query_answers_from_a_real_prometheus(stack: EmbeddedStack, tmp_path: Path) -> None:
    st = stack
    session = open_session(st.cfg.transport, mode="client", connect=[st.endpoint], identity="admin")
    prom: Prometheus | None = None
    try:

        def statuses() -> dict[str, dict[str, Any]]:
            replies = query_all(session, admin_key(), "admin", {"command": "status"}, timeout=3.0, expect="status")
            return {m.body["id"]: m.body for m in replies}

        def trained() -> bool:  # two updates and an ended episode: the learner's gauges all exist
            m = statuses().get("learner-0", {}).get("metrics", {})
            return m.get("version", 0) >= 2 and "episode_return" in m

        assert wait_until(trained, WAIT), "the learner never updated / no episode ended"
        ports: dict[str, list[int]] = {}
        for body in statuses().values():
            port = int(body["metrics"].get("metrics_port", 0))
            if port:
                ports.setdefault(body["role"], []).append(port)
        config = scrape_config(ports)
        n_targets = sum(len(j["static_configs"][0]["targets"]) for j in config["scrape_configs"])
        prom = Prometheus(config, tmp_path / "prometheus")
        assert wait_until(prom.ready, 60.0), "prometheus never became ready"

        def all_up() -> bool:
            up = prom.query('up{job=~"adp-.*"}') if prom else []
            return len(up) == n_targets and all(r["value"][1] == "1" for r in up)

        assert wait_until(all_up, 60.0), f"targets not up: {prom.query('up')}"
        # rate() needs two samples of each series: wait until every target has been scraped three times
        assert wait_until(
            lambda: all(
                float(r["value"][1]) >= 3
                for r in prom.query(  # type: ignore[union-attr]
                    'count_over_time(up{job=~"adp-.*"}[1m])'
                )
            ),
            60.0,
        )

        queries = dashboard_queries()
        assert len(queries) >= 20, queries
        answers: dict[str, Any] = {}  # expr -> result list, or the error message Prometheus gave

        def answered() -> bool:
            for _, expr in queries:
                if not finite_answer(answers.get(expr)):
                    try:
                        answers[expr] = prom.query(expr)  # type: ignore[union-attr]
                    except QueryError as e:
                        answers[expr] = str(e)
            return all(finite_answer(answers[e]) for _, e in queries)

        t0 = time.monotonic()
        ok = wait_until(answered, 90.0)
        bad = [
            f"panel '{title}': {expr} -> {answers.get(expr)}"
            for title, expr in queries
            if not finite_answer(answers.get(expr))
        ]
        assert ok and not bad, "dashboard queries with no (finite) answer:\n" + "\n".join(bad)
        print(
            f"{len(queries)} dashboard queries answered by Prometheus ({n_targets} targets) in "
            f"{time.monotonic() - t0:.1f} s after three scrapes"
        )
        # the per-job queries see every job of the scrape config
        jobs = {r["metric"].get("job") for r in prom.query('sum by (job) (up{job=~"adp-.*"})')}
        assert jobs == {j["job_name"] for j in config["scrape_configs"]}
    finally:
        if prom is not None:
            prom.stop()
        session.close()
