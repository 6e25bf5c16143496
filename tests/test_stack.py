"""The embedded stack end to end (issue 7): ``adp up`` with Ctrl-C and resume, ``adp status`` listing every
service, an actor killed mid-run, ``adp scale actor 2``, pause/resume, and real scrapes of every /metrics.

Every wait is on an event (a file, a status reply, process exit) with a generous timeout; nothing sleeps for a
fixed time to let something happen.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from common.config import Config, load_config
from common.store.checkpoint import list_checkpoints, load_checkpoint
from common.wire.transport import admin_key, free_port, open_session, query_all, wait_until
from services.stack.presets import SMALL_TRAINING
from services.stack.supervisor import EmbeddedStack

ROOT = Path(__file__).resolve().parents[1]
SMALL = [*SMALL_TRAINING, "ppo.checkpoint_every=2"]
WAIT = 300.0


def adp(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cli.main", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def data_dir_with(quick_dataset: Path, tmp: Path) -> Path:
    """A --data-dir whose 'quick' dataset is the session's already-built one (no second build)."""
    d = tmp / "datasets"
    d.mkdir()
    (d / "quick").symlink_to(quick_dataset, target_is_directory=True)
    return d


def metrics_rows(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # the line being written
    return rows


def test_adp_up_interrupt_and_resume(quick_dataset: Path, tmp_path: Path) -> None:
    data_dir = data_dir_with(quick_dataset, tmp_path)
    runs = tmp_path / "runs"
    # the survival level rises every chunk (survival >= 0 s), so the resumed run must go on from a level > 0
    rising = ["env.curriculum_up_s=0.0", "env.curriculum_down_s=0.0", "env.curriculum_step=0.05"]
    sets = [a for s in [*SMALL, *rising, f'run.out_dir="{runs}"'] for a in ("--set", s)]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cli.main",
            "up",
            "--quick-dataset",
            "--data-dir",
            str(data_dir),
            "--actors",
            "1",
            "--total-steps",
            "10000000",
            *sets,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert wait_until(lambda: any(len(metrics_rows(p)) >= 3 for p in runs.glob("*")), WAIT), "no iterations"
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        out, _ = proc.communicate(timeout=WAIT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    (run_dir,) = list(runs.glob("*"))
    assert "resume with: adp up --resume" in out
    ckpts = list_checkpoints(run_dir / "checkpoints")
    assert ckpts, "Ctrl-C left no checkpoint"
    assert (run_dir / "config.toml").is_file()
    assert (run_dir / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "interrupted" in (run_dir / "summary.md").read_text()
    rows = metrics_rows(run_dir)
    assert all(r.get("method/adp") == 1.0 for r in rows), "the method is not recorded in every metrics line"
    last_iteration, last_steps = rows[-1]["iteration"], rows[-1]["learner/env_steps_total"]
    payload = load_checkpoint(ckpts[-1])
    assert payload["learner"]["version"] >= 1
    saved_level = payload["learner"]["curriculum"]["survival/level"]
    assert saved_level >= 0.1  # at least two chunks of 0.05

    # resume: the same run directory continues from the newest checkpoint until the new budget
    budget = int(last_steps) + 2 * 8 * 16
    done = adp(
        "up",
        "--resume",
        str(run_dir),
        "--data-dir",
        str(data_dir),
        "--quick-dataset",
        "--actors",
        "1",
        "--total-steps",
        str(budget),
        timeout=WAIT,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    rows = metrics_rows(run_dir)
    assert rows[-1]["iteration"] > last_iteration
    assert rows[-1]["learner/env_steps_total"] >= budget
    # the fresh actor started from the checkpoint's curriculum level (before: from 0 at every resume)
    resumed = [r for r in rows if r["iteration"] > payload["learner"]["version"] and "episode/curriculum_level" in r]
    assert resumed and resumed[0]["episode/curriculum_level"] >= saved_level - 1e-9
    assert len(list_checkpoints(run_dir / "checkpoints")) >= len(ckpts)


@pytest.fixture()
def stack(quick_dataset: Path, tmp_path: Path) -> Iterator[tuple[EmbeddedStack, Config]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # checkpoints only on demand here, so the one `adp checkpoint save` writes is not rotated out before `list`
    # no restarts here: the killed actor stays down (restarts: tests/test_supervision.py)
    cfg = load_config(
        None,
        [
            *SMALL,
            f'transport.connect=["{endpoint}"]',
            "run.total_steps=100000000",
            "ppo.checkpoint_every=0",
            "stack.max_restarts=0",
        ],
    )
    st = EmbeddedStack(
        cfg,
        tmp_path / "run",
        endpoint=endpoint,
        actors=2,
        reward_replicas=1,
        data_dir=data_dir_with(quick_dataset, tmp_path),
        quick_dataset=True,
    )
    st.start()  # secure by default: mutual TLS and access control, credentials in <run>/credentials
    try:
        yield st, st.cfg
    finally:
        st.stop(grace_s=30.0)


def statuses(session: Any) -> dict[str, dict[str, Any]]:
    replies = query_all(session, admin_key(), "admin", {"command": "status"}, timeout=3.0, expect="status")
    return {m.body["id"]: m.body for m in replies}


def learner_version(session: Any) -> int:
    learner = statuses(session).get("learner-0")
    return int(learner["version"]) if learner else -1


def scrape(port: int) -> set[str]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return {s.name for fam in text_string_to_metric_families(text) for s in fam.samples}


def dashboard_metric_names() -> set[str]:
    """Plain metric names the Grafana dashboard queries (regex selectors are checked by prefix elsewhere)."""
    board = json.loads((ROOT / "deploy/grafana/dashboards/adp.json").read_text())
    names: set[str] = set()
    for panel in board["panels"]:
        for t in panel.get("targets", []):
            expr = re.sub(r"\{[^}]*\}", "", t["expr"])  # drop label matchers (and regex selectors)
            names |= set(re.findall(r"\badp_[a-z0-9_]+", expr))
    return names


def test_status_kill_scale_pause_and_metrics(stack: tuple[EmbeddedStack, Config]) -> None:
    st, cfg = stack
    assert st.endpoint.startswith("tls/") and cfg.transport.credentials_dir
    session = open_session(cfg.transport, mode="client", connect=[st.endpoint], identity="admin")
    admin = ("--connect", st.endpoint, "--config", str(st.config_path))  # the run's config names the credentials
    try:
        assert wait_until(lambda: learner_version(session) >= 2, WAIT), "the learner never updated"
        # episode metrics exist once some episode has ended (they are kept between episodes afterwards)
        assert wait_until(
            lambda: "episode_return" in statuses(session).get("learner-0", {}).get("metrics", {}), WAIT
        ), "no episode ever ended"

        # adp status lists every service with an answer
        res = adp("status", "--json", *admin)
        assert res.returncode == 0, res.stderr
        rows = json.loads(res.stdout)
        by_role: dict[str, list[str]] = {}
        for r in rows:
            assert r["alive"] and r["answered"], r
            by_role.setdefault(r["role"], []).append(r["id"])
        assert sorted(by_role["actor"]) == ["actor-0", "actor-1"]
        # without the run's credentials the router refuses the CLI
        res = adp("status", "--json", "--connect", st.endpoint)
        assert res.returncode == 3 and "no zenoh router reachable" in res.stderr, res.stderr
        for role in ("dataset", "disc_trainer", "reward", "learner", "stack"):
            assert by_role.get(role), f"adp status does not list a {role}"

        # every service's /metrics is scraped over HTTP; the dashboard's metrics all exist
        exposed: set[str] = set()
        for body in statuses(session).values():
            port = int(body["metrics"].get("metrics_port", 0))
            if port:
                names = scrape(port)
                assert all(n.startswith("adp_") for n in names), sorted(n for n in names if not n.startswith("adp_"))
                exposed |= names
        missing = {n for n in dashboard_metric_names() if not any(e == n or e.startswith(n + "_") for e in exposed)}
        assert not missing, f"dashboard queries metrics no service exposes: {sorted(missing)}"
        assert any(n.startswith("adp_reward_query_seconds") for n in exposed)  # a latency histogram

        # killing one actor does not stop training; status shows it gone
        (victim,) = [c for c in st.by_role("actor") if c.id == "actor-0"]
        os.kill(victim.proc.pid, signal.SIGKILL)
        v0 = learner_version(session)
        assert wait_until(lambda: "actor-0" not in statuses(session), WAIT)
        assert wait_until(lambda: learner_version(session) >= v0 + 2, WAIT), "training stopped with one actor"
        res = adp("status", "--json", *admin)
        actor_rows = {r["id"]: r for r in json.loads(res.stdout) if r["role"] == "actor"}
        assert [sid for sid, r in actor_rows.items() if r["alive"]] == ["actor-1"]
        assert actor_rows["actor-0"]["process"] == "left down"  # the stack still lists its dead child

        # adp scale actor 2 adds an actor that contributes chunks
        res = adp("scale", "actor", "2", *admin)
        assert res.returncode == 0, res.stderr
        assert wait_until(
            lambda: statuses(session).get("actor-2", {}).get("metrics", {}).get("chunks_total", 0) >= 1, WAIT
        ), "the new actor sent no chunk"
        received = statuses(session)["learner-0"]["metrics"]["chunks_received_total"]
        assert wait_until(lambda: statuses(session)["learner-0"]["metrics"]["chunks_received_total"] > received, WAIT)

        # pause / resume
        res = adp("pause", *admin)
        assert res.returncode == 0, res.stderr
        assert statuses(session)["learner-0"]["metrics"]["paused"] == 1.0
        res = adp("resume", *admin)
        assert res.returncode == 0, res.stderr
        v1 = learner_version(session)
        assert wait_until(lambda: learner_version(session) > v1, WAIT)

        # checkpoint save | list through the running learner
        res = adp("checkpoint", "save", *admin)
        assert res.returncode == 0, res.stderr
        saved = Path(res.stdout.strip().splitlines()[-1])
        assert saved.is_file()
        res = adp("checkpoint", "list", *admin)
        assert str(saved) in res.stdout
    finally:
        session.close()


def test_admin_commands_fail_clearly_without_a_router() -> None:
    dead = f"tcp/127.0.0.1:{free_port()}"
    res = adp("status", "--connect", dead)
    assert res.returncode == 3 and "no zenoh router reachable" in res.stderr
    res = adp("scale", "actor", "2", "--connect", dead)
    assert res.returncode == 3


def test_admin_commands_fail_clearly_without_the_service() -> None:
    from common.wire.transport import EmbeddedRouter

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with EmbeddedRouter(endpoint):
        res = adp("pause", "--connect", endpoint)
        assert res.returncode == 4 and "no 'learner' service is alive" in res.stderr
        res = adp("status", "--connect", endpoint)
        assert res.returncode == 4 and "no ADP service is alive" in res.stderr


def test_progress_line_reports_the_curricula() -> None:
    from cli.up_cmd import _progress_line

    metrics = {"env_steps_total": 3072.0, "episode_survival_s": 9.53, "episode_curriculum_level": 0.25}
    metrics |= {"episode_push_level": float("nan"), "episode_command_modes": 3.0}
    line = _progress_line({"version": 7, "metrics": metrics}, None, 30_000_000, 0.0)
    assert "version 7 steps 3,072/30,000,000" in line
    assert line.endswith("| surv 9.5 s level 0.25 modes 3")  # a non-finite push level (level mode) is left out
    assert "|" not in _progress_line({"version": 0, "metrics": {}}, None, 10, 0.0)  # nothing reported yet


def test_eta_counts_only_this_processes_steps() -> None:
    """After a resume at 10M the ETA comes from the steps this `adp up` made, not from the run's total."""
    from cli.up_cmd import RunRate, _progress_line, duration_text

    pace = RunRate()
    assert math.isnan(pace.eta_s(0.0, 30_000_000, now=100.0))  # nothing trained yet
    assert math.isnan(pace.eta_s(10_000_000.0, 30_000_000, now=100.0))  # first report: no pace yet
    # 1 000 steps/s since the first report: 19.9M steps left take 19 900 s
    assert pace.eta_s(10_100_000.0, 30_000_000, now=200.0) == pytest.approx(19_900.0)
    assert pace.eta_s(30_000_000.0, 30_000_000, now=20_000.0) == 0.0
    assert math.isnan(RunRate().eta_s(5.0, 10, now=1.0))
    assert [duration_text(x) for x in (45.0, 720.0, 19_900.0, float("nan"))] == ["45 s", "12 min", "5.5 h", "-"]
    line_pace = RunRate()
    line_pace.first = (time.time() - 100.0, 1_000.0)  # 1 000 steps made 100 s ago: 10 steps/s
    line = _progress_line({"version": 3, "metrics": {"env_steps_total": 2_000.0}}, None, 38_000, 0.0, line_pace)
    assert "steps 2,000/38,000 (0/s, ETA 60 min) return" in line
