"""Pickle-free parallel build: same content hash as in-process, a killed solver process fails its job by name."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path
from typing import Any

import numpy as np

from common.config import DatasetConfig
from common.dataset import ReferenceDataset, build_dataset, make_jobs
from common.dataset_worker import load_result, result_paths


def _worker_children() -> list[int]:
    """pids of this process's ``common.dataset_worker`` children (from /proc: ppid field and cmdline)."""
    me, found = os.getpid(), []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):  # exited while we looked
            continue
        if ppid == me and b"common.dataset_worker" in cmd:
            found.append(int(d.name))
    return found


def _small_cfg() -> DatasetConfig:
    # 5 quick solves (a quick grid takes the first command of each mode): stand, walk, turn, lateral, backward
    return dataclasses.replace(DatasetConfig(), run_commands=())


def test_parallel_build_matches_in_process_and_cleans_up(quick_dataset: Path, tmp_path: Path) -> None:
    # the session fixture is a workers=2 build; grid order (not completion order) makes the id scheduling-free
    man = build_dataset(DatasetConfig(), tmp_path, quick=True, workers=1)
    par = ReferenceDataset(quick_dataset)
    assert man["id"] == par.id and man["workers"] == 1 and par.manifest["workers"] == 2
    assert [t["name"] for t in man["trajectories"]] == par.names() == [j.name for j in make_jobs(DatasetConfig(),
                                                                                                   quick=True)]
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
