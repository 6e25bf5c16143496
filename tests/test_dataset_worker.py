"""Pickle-free parallel build: same content hash as in-process, a killed solver process fails its job by name, and
a stop event (the dataset service's SIGTERM) cancels a build without leaving a solver process or scratch dir."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import DatasetConfig
from common.reference.dataset import BuildCancelled, ReferenceDataset, build_dataset, make_jobs
from common.reference.dataset_worker import load_result, result_paths

WAIT = 60.0  # generous: the 2-core machine is shared


def _worker_children() -> list[int]:
    """pids of this process's ``common.reference.dataset_worker`` children (from /proc: ppid field and cmdline)."""
    me, found = os.getpid(), []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):  # exited while we looked
            continue
        if ppid == me and b"common.reference.dataset_worker" in cmd:
            found.append(int(d.name))
    return found


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (a reaped child is gone from /proc)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _pids_with_arg(arg: str) -> list[int]:
    """pids of live processes with ``arg`` on their command line (any parent)."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if arg.encode() in (d / "cmdline").read_bytes().split(b"\0") and _alive(int(d.name)):
                    found.append(int(d.name))
            except OSError:
                continue
    return found


def _small_cfg() -> DatasetConfig:
    # 5 quick solves (a quick grid takes the first command of each mode): stand, walk, turn, lateral, backward
    return dataclasses.replace(DatasetConfig(), run_commands=())


def test_parallel_build_matches_in_process_and_cleans_up(quick_dataset: Path, tmp_path: Path) -> None:
    # the session fixture is a workers=2 build; grid order (not completion order) makes the id scheduling-free
    man = build_dataset(DatasetConfig(), tmp_path, quick=True, workers=1)
    par = ReferenceDataset(quick_dataset)
    assert man["id"] == par.id and man["workers"] == 1 and par.manifest["workers"] == 2
    assert (
        [t["name"] for t in man["trajectories"]]
        == par.names()
        == [j.name for j in make_jobs(DatasetConfig(), quick=True)]
    )
    for a, b in zip(man["trajectories"], par.manifest["trajectories"], strict=True):
        assert a["iterations"] == b["iterations"] and a["status"] == b["status"]
    # only the dataset files remain: the scratch directory of the children is gone
    assert sorted(p.name for p in quick_dataset.iterdir()) == ["manifest.json", "trajectories.npz", "windows.npz"]


def test_killed_solver_process_fails_its_job_by_name(tmp_path: Path) -> None:
    cfg = _small_cfg()
    done: list[tuple[str, bool, dict[str, Any]]] = []
    killed: list[int] = []

    def on_done(name: str, ok: bool, status: dict[str, Any]) -> None:
        done.append((name, ok, status))
        if not killed:  # first completion: SIGKILL both children (one idle, one solving or just replied)
            killed.extend(_worker_children())
            for pid in killed:
                os.kill(pid, signal.SIGKILL)

    man = build_dataset(cfg, tmp_path, quick=True, workers=2, on_done=on_done)
    assert len(killed) == 2
    # the idle child dies holding the job fed to it next; the other dies mid-solve or, had it already replied,
    # holding the job fed after that reply (5 jobs: 2 in flight + 3 pending, so one is always left to feed it):
    # exactly two jobs fail, and replacement children solve the other three
    names = [j.name for j in make_jobs(cfg, quick=True)]
    assert sorted(n for n, _, _ in done) == sorted(names)  # on_done once per job, the progress bar completes
    assert len(man["failed"]) == 2 and len(man["trajectories"]) == 3
    for f in man["failed"]:
        assert f["name"] in names and f["success"] is False
        assert f["status"].startswith("error: solver process exited with code -9"), f["status"]
    kept = [t["name"] for t in man["trajectories"]]
    assert not set(kept) & {f["name"] for f in man["failed"]}
    assert kept == [n for n in names if n in kept]  # grid order
    assert ReferenceDataset(tmp_path).names() == kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "trajectories.npz", "windows.npz"]


def test_missing_or_bad_result_files_are_failures(tmp_path: Path) -> None:
    status, arrays = load_result(tmp_path, 3)  # nothing written
    assert arrays is None and not status["success"] and "result 3 unreadable" in status["status"]
    npz, st = result_paths(tmp_path, 4)
    st.write_text(json.dumps({"status": "Solve_Succeeded", "success": True}))
    npz.write_bytes(b"PK\x03\x04 truncated")  # a zip header and nothing else
    status, arrays = load_result(tmp_path, 4)
    assert arrays is None and not status["success"] and "result 4 unreadable" in status["status"]
    np.savez(npz, t=np.array([{"a": 1}], dtype=object))  # would need pickle: refused by allow_pickle=False
    status, arrays = load_result(tmp_path, 4)
    assert arrays is None and "unreadable" in status["status"]
    np.savez(npz, t=np.arange(3.0))
    status, arrays = load_result(tmp_path, 4)
    assert status["success"] and arrays is not None
    np.testing.assert_array_equal(arrays["t"], [0.0, 1.0, 2.0])


def test_stop_event_cancels_a_parallel_build_promptly(tmp_path: Path) -> None:
    stop = threading.Event()
    workers: list[int] = []
    done: list[str] = []
    set_at: list[float] = []

    def on_done(name: str, ok: bool, status: dict[str, Any]) -> None:
        done.append(name)
        if not stop.is_set():  # first completion: the other child is mid-solve, 3 jobs are pending
            workers.extend(_worker_children())
            set_at.append(time.monotonic())
            stop.set()

    out = tmp_path / "ds"
    errors: list[BaseException] = []

    def build() -> None:
        try:
            build_dataset(_small_cfg(), out, quick=True, workers=2, on_done=on_done, stop=stop)
        except BaseException as e:  # handed to the test thread
            errors.append(e)

    th = threading.Thread(target=build)
    th.start()
    th.join(timeout=WAIT)
    assert not th.is_alive(), "the build ignored its stop event"
    assert set_at and len(workers) == 2
    assert time.monotonic() - set_at[0] < 10.0  # polled every 0.2 s; SIGTERM, 2 s grace, reaped
    assert len(errors) == 1 and isinstance(errors[0], BuildCancelled), errors
    assert "cancelled after" in str(errors[0]) and len(done) < 5
    assert not any(_alive(pid) for pid in workers) and not _worker_children()
    assert not out.exists()  # the build created it: no scratch dir, no partial files, nothing left


def test_in_process_build_checks_stop_between_jobs(tmp_path: Path) -> None:
    stop = threading.Event()
    stop.set()
    (tmp_path / "keep").write_text("x")  # an existing directory is left as it was
    with pytest.raises(BuildCancelled, match="after 0/5 solves"):
        build_dataset(_small_cfg(), tmp_path, quick=True, workers=1, stop=stop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep"]


def test_dataset_service_exits_cleanly_on_sigterm_mid_build(tmp_path: Path) -> None:
    """`adp serve dataset` building its dataset: SIGTERM -> exit 0, solver children gone, no scratch dir."""
    from common.wire.transport import EmbeddedRouter, wait_until

    data = tmp_path / "datasets"
    with EmbeddedRouter() as router:
        args = [
            sys.executable,
            "-m",
            "cli.main",
            "serve",
            "dataset",
            "--connect",
            router.endpoint,
            "--id",
            "ds-p0",
            "--data-dir",
            str(data),
            "--quick",
        ]
        proc = subprocess.Popen(
            args, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )
        try:
            # the build has started once its scratch dir exists and a solver child has it on its command line
            scratch: list[Path] = []

            def started() -> bool:
                scratch[:] = list(data.glob("quick/.solves-*"))
                return bool(scratch)

            assert wait_until(started, WAIT)
            assert wait_until(lambda: bool(_pids_with_arg(str(scratch[0]))), WAIT)
            solvers = _pids_with_arg(str(scratch[0]))
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=WAIT)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    log = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, log
    assert "cancelled after" in log, log
    assert not any(_alive(pid) for pid in solvers) and not _pids_with_arg(str(scratch[0]))
    assert not scratch[0].exists() and not (data / "quick" / "manifest.json").exists()
