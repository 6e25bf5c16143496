"""Supervision of ``adp up`` (issue 12, items 4 and 5): admin limits of ``scale``, restarts of crashed actors and
reward replicas with back-off and a bounded count, the learner's death ending the run with its reason, and
SIGTERM / SIGHUP stopping every child.

Real processes on a real router; every wait is on an event (a status reply, a liveliness token, process exit).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cli.admin_cmd import stack_children
from common.config import load_config
from common.wire.transport import (
    RemoteError,
    TransportError,
    admin_key,
    free_port,
    list_alive,
    open_session,
    query_all,
    wait_until,
)
from services.stack.supervisor import EmbeddedStack, exit_reason, restart_delay, run_transport

ROOT = Path(__file__).resolve().parents[1]
SMALL = [
    "env.num_envs=4",
    "env.rollout_steps=8",
    "ppo.actor_hidden=[32, 32]",
    "ppo.critic_hidden=[32, 32]",
    "ppo.num_epochs=1",
    "ppo.num_minibatches=1",
    "discriminator.hidden=[32, 32]",
]
WAIT = 240.0
ROLES = {
    "dataset": "dataset-0",
    "disc_trainer": "disc-trainer-0",
    "reward": "reward-0",
    "learner": "learner-0",
    "actor": "actor-0",
}


def test_restart_delay_doubles_up_to_the_cap() -> None:
    # base 0.5 s: 0.5, 1, 2, 4, then the 3 s cap
    assert [restart_delay(n, 0.5, 3.0) for n in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert exit_reason(-9) == "killed by SIGKILL" and exit_reason(1) == "exit 1" and exit_reason(None) == "running"


def pid_gone(pid: int) -> bool:
    """The process no longer runs (never existed, reaped, or a zombie waiting for its reaper)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def stack_metrics(session: Any) -> dict[str, float]:
    replies = query_all(session, admin_key("stack"), "admin", {"command": "status"}, timeout=3.0, expect="status")
    return dict(replies[0].body["metrics"]) if replies else {}


def child_info(session: Any) -> dict[str, dict[str, float]]:
    return {sid: v for (_role, sid), v in stack_children(stack_metrics(session)).items()}


def adp(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cli.main", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


@pytest.fixture()
def data_dir(quick_dataset: Path, tmp_path: Path) -> Path:
    d = tmp_path / "datasets"
    d.mkdir()
    (d / "quick").symlink_to(quick_dataset, target_is_directory=True)
    return d


def start_up(data_dir: Path, runs: Path, port: int, *sets: str) -> subprocess.Popen[str]:
    args = [a for s in [*SMALL, f'run.out_dir="{runs}"', *sets] for a in ("--set", s)]
    return subprocess.Popen(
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
            "100000000",
            "--port",
            str(port),
            *args,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


class UpSession:
    """An admin session to the router of an ``adp up`` that is starting: adp up is secure (mutual TLS, access
    control), so the session presents the run's admin certificate, found through ``<run>/config.toml`` (what
    ``adp status --config`` reads), once the router listens."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session: Any = None
        self.run_dir: Path | None = None

    def connect(self, proc: subprocess.Popen[str], runs: Path) -> Any:
        def opened() -> bool:
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            for run_dir in sorted(runs.glob("*")):
                transport = run_transport(run_dir, self.port)
                if transport is None:
                    continue
                try:
                    self.session = open_session(transport, mode="client", identity="admin")
                except TransportError:
                    return False
                self.run_dir = run_dir
                return True
            return False

        assert wait_until(opened, WAIT, interval=0.2), "the router of adp up never listened"
        return self.session

    @property
    def config(self) -> str:
        """The run's config.toml: ``adp status / scale --config`` present the admin certificate it names."""
        assert self.run_dir is not None
        return str(self.run_dir / "config.toml")


@pytest.fixture()
def up_session() -> Iterator[UpSession]:
    up = UpSession()
    try:
        yield up
    finally:
        if up.session is not None:
            up.session.close()


def wait_all_up(up: UpSession, proc: subprocess.Popen[str], runs: Path) -> dict[str, int]:
    """Wait until every child of the stack holds its liveliness token; returns their pids by id."""
    session = up.connect(proc, runs)

    def ready() -> bool:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        alive = {sid for _role, sid in list_alive(session, timeout=2.0)}
        return set(ROLES.values()) <= alive and set(ROLES.values()) <= set(child_info(session))

    assert wait_until(ready, WAIT, interval=0.5), "the stack never came up"
    return {sid: int(v["pid"]) for sid, v in child_info(session).items()}


def kill_if_running(proc: subprocess.Popen[str]) -> None:
    """After a failed assertion: do not leave ``adp up`` behind (it then stops its children itself)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_stop_every_child(
    signum: int, data_dir: Path, tmp_path: Path, up_session: UpSession
) -> None:
    proc = start_up(data_dir, tmp_path / "runs", up_session.port)
    try:
        pids = wait_all_up(up_session, proc, tmp_path / "runs")
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=WAIT)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 0, out
    name = signal.Signals(signum).name
    assert f"{name}: stopping every process" in out
    # every child has ended: adp up waited for them, so none is left running or reparented to init
    assert wait_until(lambda: all(pid_gone(p) for p in pids.values()), 60.0), {
        sid: p for sid, p in pids.items() if not pid_gone(p)
    }
    (run_dir,) = list((tmp_path / "runs").glob("*"))
    assert f"interrupted ({name})" in (run_dir / "summary.md").read_text()


def test_crashed_replicas_restart_bounded_and_learner_death_ends_the_run(
    data_dir: Path, tmp_path: Path, up_session: UpSession
) -> None:
    backoff = 0.3
    proc = start_up(
        data_dir,
        tmp_path / "runs",
        up_session.port,
        f"stack.restart_backoff_s={backoff}",
        "stack.max_restarts=2",
        "stack.restart_reset_s=600",
    )
    seen_pids: set[int] = set()
    try:
        pids = wait_all_up(up_session, proc, tmp_path / "runs")
        session = up_session.session
        seen_pids |= set(pids.values())

        # a reward replica crashes: it comes back (new process, same id, its token again) after the back-off
        t_kill = time.monotonic()
        os.kill(pids["reward-0"], signal.SIGKILL)
        assert wait_until(lambda: child_info(session)["reward-0"]["restarts"] == 1, WAIT, interval=0.05)
        assert time.monotonic() - t_kill >= backoff
        new = int(child_info(session)["reward-0"]["pid"])
        assert new != pids["reward-0"]
        seen_pids.add(new)
        assert wait_until(lambda: ("reward", "reward-0") in list_alive(session, "reward", timeout=2.0), WAIT)

        # an actor crashing again and again: restarted twice in a row, then left down
        for n in (1, 2, 3):
            pid = int(child_info(session)["actor-0"]["pid"])
            seen_pids.add(pid)
            os.kill(pid, signal.SIGKILL)
            what, want = ("restarts", float(n)) if n < 3 else ("gave_up", 1.0)

            def reached(w: str = what, v: float = want) -> bool:
                return child_info(session)["actor-0"][w] == v

            assert wait_until(reached, WAIT, interval=0.05)
        assert child_info(session)["actor-0"]["restarts"] == 2

        # adp status shows the restart counts per service and the actor left down
        res = adp("status", "--json", "--config", up_session.config)
        rows = {r["id"]: r for r in json.loads(res.stdout)}
        assert rows["reward-0"]["restarts"] == 1 and rows["reward-0"]["process"] == "running"
        assert rows["actor-0"]["restarts"] == 2 and rows["actor-0"]["process"] == "left down"
        assert rows["learner-0"]["restarts"] == 0

        # the learner dies: the run ends (exit 1) with the reason in summary.md, every child stopped
        os.kill(pids["learner-0"], signal.SIGKILL)
        out, _ = proc.communicate(timeout=WAIT)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 1, out
    (run_dir,) = list((tmp_path / "runs").glob("*"))
    summary = (run_dir / "summary.md").read_text()
    assert "learner died: learner-0 killed by SIGKILL" in summary, summary
    assert "actor-0 x2 (left down)" in summary and "reward-0 x1" in summary, summary
    assert wait_until(lambda: all(pid_gone(p) for p in seen_pids), 60.0)


def test_scale_limits_and_live_counts(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, [*SMALL, f'transport.connect=["{endpoint}"]', "stack.max_actors=2", "stack.max_restarts=0"])
    st = EmbeddedStack(cfg, tmp_path / "run", endpoint=endpoint, actors=0).start_control()
    assert st.endpoint.startswith("tls/")  # secure by default: only the run's certificates get in
    session = open_session(st.cfg.transport, mode="client", identity="admin")
    config = ("--config", str(st.config_path))  # the CLI presents the run's admin certificate
    # wait for a first reply of the stack's queryable: a query sent before the route to it exists gets no reply
    # at all, which CI on a loaded machine saw
    assert wait_until(lambda: bool(stack_metrics(session)), WAIT, 0.05), "the stack's admin never answered"

    def scale(replicas: Any, role: str = "actor") -> dict[str, Any]:
        (ack,) = query_all(
            session,
            admin_key("stack"),
            "admin",
            {"command": "scale", "args": {"role": role, "replicas": replicas}},
            timeout=30.0,
            expect="ack",
        )
        return dict(ack.body["result"])

    try:
        for bad in (True, False, 2.0, 1.5, 0, -1, 3, "2", None):
            with pytest.raises(RemoteError) as err:
                scale(bad)
            assert err.value.error == "bad_request" and err.value.field == "args.replicas", (bad, err.value)
        with pytest.raises(RemoteError) as err:
            scale(1, role="learner")
        assert err.value.field == "args.role"
        assert st.live_actors() == []  # nothing was started by a refused request

        res = adp("scale", "actor", "3", *config)  # over stack.max_actors: refused by the stack
        assert res.returncode == 5 and "args.replicas" in res.stderr and "from 1 to 2" in res.stderr, res.stderr
        res = adp("scale", "actor", "0", *config)
        assert res.returncode == 2
        res = adp("scale", "actor", "2", *config)
        assert res.returncode == 0, res.stderr
        assert "actors: 0 live -> 2; started actor-0, actor-1" in res.stdout

        # a crashed actor is not live: scaling to 2 again starts one more and does not restart the dead one
        (a0,) = [c for c in st.children if c.id == "actor-0"]
        a0.proc.send_signal(signal.SIGKILL)
        a0.proc.wait(timeout=30)
        r = scale(2)
        assert (r["before"], r["after"], r["started"], r["retired"]) == (1, 2, ["actor-2"], ["actor-0"]), r
        r = scale(1)
        assert (r["before"], r["after"], r["stopped"]) == (2, 1, ["actor-2"]), r
        assert [c.id for c in st.live_actors()] == ["actor-1"]
        assert set(child_info(session)) == {"actor-1", "actor-2"} or set(child_info(session)) == {"actor-1"}
    finally:
        session.close()
        st.stop(grace_s=30.0)
    assert all(not c.running for c in st.children)


def test_child_environment_sleeps_openmp_threads_unless_told_otherwise() -> None:
    from services.stack.supervisor import child_environment

    env = child_environment({"PATH": "/bin", "PYTHONUNBUFFERED": "0"})
    assert env == {"PATH": "/bin", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    mine = child_environment({"OMP_WAIT_POLICY": "ACTIVE", "OMP_NUM_THREADS": "2"})  # the user's choice wins
    assert (mine["OMP_WAIT_POLICY"], mine["OMP_NUM_THREADS"]) == ("ACTIVE", "2")


def test_the_stack_evaluator_runs_at_the_lowest_priority_and_takes_points(tmp_path: Path) -> None:
    """run.eval_every_steps > 0: `adp eval progress --watch` runs beside the run at nice 19 (its autogroup too,
    where the kernel has them), writes a point for the run's checkpoint, and is stopped with the stack."""
    from common.config import config_to_dict, to_toml
    from common.env.env import G1Env
    from common.store.checkpoint import save_checkpoint
    from services.learner.core import learner_for_task

    cfg = load_config(
        None,
        [
            "ppo.actor_hidden=[16]",
            "ppo.critic_hidden=[16]",
            "run.eval_every_steps=1000000",
            "run.total_steps=1000000000",  # the watcher keeps watching until the stack stops it
            "eval.trials=1",
            "eval.push_time_s=0.2",
            "eval.post_window_s=0.2",
            "eval.directions=['+x']",
            "eval.randomise=false",
        ],
    )
    run = tmp_path / "run"
    env = G1Env(cfg, num_envs=1, randomise=False)
    learner = learner_for_task(cfg)
    env.close()
    learner.counters["env_steps"] = 2_000_000
    save_checkpoint(run / "checkpoints", 3, learner.checkpoint_payload(config=config_to_dict(cfg)), keep_last=1)
    st = EmbeddedStack(cfg, run, endpoint="tcp/127.0.0.1:1", actors=0, secure=False)
    run.mkdir(exist_ok=True)
    st.config_path.write_text(to_toml(cfg))  # what start_control writes; this test starts no router
    child = st.start_evaluator()
    try:
        with open(f"/proc/{child.proc.pid}/stat") as f:
            assert int(f.read().rsplit(")", 1)[1].split()[16]) == 19  # field 19 of stat: nice
        if Path(f"/proc/{child.proc.pid}/autogroup").exists():
            assert Path(f"/proc/{child.proc.pid}/autogroup").read_text().split()[-1] == "19"
        progress = run / "eval_progress" / "progress.json"
        assert wait_until(lambda: progress.is_file() and "ckpt_000003.pt" in progress.read_text(), WAIT, 0.2), (
            st.log_path("evaluator-0").read_text()[-2000:]
        )
        assert st.metrics()["evaluator_running"] == 1.0
    finally:
        st.stop(grace_s=10.0)
    assert not child.running and st.metrics()["evaluator_running"] == 0.0
