"""Child process of a parallel dataset build: SRBD solves in, npz + JSON files out, no pickle either way.

``python -m common.reference.dataset_worker RESULT_DIR`` reads one JSON request per stdin line,
``{"id": i, "job": {Job fields}, "config": {dataset table}}``, solves it (``common.reference.jobs.solve_job``), writes
``RESULT_DIR/<id>.npz`` (the raw arrays, ``np.savez``) then ``RESULT_DIR/<id>.json`` (the status), each atomically,
and answers ``{"id": i}`` on its protocol line. It exits 0 when stdin closes. The parent (``build_dataset``) keeps
the solver processes alive across jobs so each builds its IPOPT problem once per horizon, as the old pool did.
The parent side lives here too: ``solve_in_workers`` (scheduling, failures, cancellation), ``load_result``.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.reference.jobs import Job, solve_job
from common.store.atomic import atomic_write_bytes, atomic_write_text, npz_bytes

Result = tuple[dict[str, Any], dict[str, np.ndarray] | None]  # (status, raw arrays; None if the solve failed)


def result_paths(result_dir: Path, job_id: int) -> tuple[Path, Path]:
    """(arrays .npz, status .json) of request ``job_id``."""
    return result_dir / f"{job_id:04d}.npz", result_dir / f"{job_id:04d}.json"


def load_result(result_dir: Path, job_id: int) -> Result:
    """Parent side: (status, raw arrays or None) of request ``job_id``; a missing or unreadable file is a failure."""
    npz, status_path = result_paths(result_dir, job_id)
    try:
        status: dict[str, Any] = json.loads(status_path.read_text())
        if not status.get("success"):
            return status, None
        with np.load(npz, allow_pickle=False) as z:
            return status, {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # no file, bad JSON, a truncated or corrupt zip, an object array: all a failed solve
        return {"status": f"error: result {job_id} unreadable ({type(e).__name__}: {e})", "success": False}, None


def log_tail(path: Path, n: int = 400) -> str:
    """Last ``n`` bytes of a child's stderr log (why it died), as text."""
    data = path.read_bytes() if path.is_file() else b""
    return data[-n:].decode(errors="replace").strip()


STOP_POLL_S = 0.2  # how often a parallel build looks at its stop event while every child is solving
CHILD_GRACE_S = 2.0  # SIGTERM -> SIGKILL grace for solver children when a build ends abnormally


class BuildCancelled(RuntimeError):
    """``build_dataset`` saw its ``stop`` event: children are gone, the scratch dir is removed, nothing written."""


def failure(why: str) -> Result:
    """A failed solve with its reason (no arrays: never kept)."""
    return {"status": why, "success": False}, None


def cancelled(stop: threading.Event | None, done: int, total: int) -> BuildCancelled | None:
    """The exception to raise once ``stop`` is set (after ``done`` of ``total`` solves), else None."""
    if stop is None or not stop.is_set():
        return None
    return BuildCancelled(f"dataset build cancelled after {done}/{total} solves (stop requested); nothing written")


def solve_in_workers(
    jobs: Sequence[Mapping[str, Any]],
    table: dict[str, Any],
    n_workers: int,
    scratch: Path,
    record: Callable[[int, Result], None],
    stop: threading.Event | None = None,
) -> None:
    """Parent side: run ``jobs`` (Job fields as JSON) on ``n_workers`` children of this module, one job in flight
    per child; ``record(job_index, result)`` as each finishes.

    Children are started with subprocess (fork + exec: nothing of a parent holding zenoh/torch threads is
    inherited) and live across jobs, so each builds its IPOPT problem once per horizon. A child that dies
    mid-solve fails that job (exit code and its stderr tail in the status) and is replaced while jobs remain.
    ``stop`` is polled every ``STOP_POLL_S`` (mid-solve too): once set, every child is terminated (SIGTERM, then
    SIGKILL after ``CHILD_GRACE_S``) and reaped, and ``BuildCancelled`` is raised.
    """
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")  # one core per solver, no oversubscription
    pending = deque(range(len(jobs)))
    in_flight: dict[subprocess.Popen[bytes], int | None] = {}
    logs: dict[subprocess.Popen[bytes], Path] = {}
    sel = selectors.DefaultSelector()

    def start() -> None:
        log = scratch / f"worker{len(logs)}.log"
        with open(log, "wb") as err:  # the child keeps its own descriptor
            p = subprocess.Popen(
                [sys.executable, "-m", "common.reference.dataset_worker", str(scratch)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                env=env,
            )
        logs[p] = log
        sel.register(p.stdout, selectors.EVENT_READ, p)  # type: ignore[arg-type]
        feed(p)

    def feed(p: subprocess.Popen[bytes]) -> None:
        assert p.stdin is not None
        i = in_flight[p] = pending.popleft() if pending else None
        try:
            if i is None:
                p.stdin.close()  # no more work: the child exits 0
                return
            req = {"id": i, "job": dict(jobs[i]), "config": table}
            p.stdin.write((json.dumps(req) + "\n").encode())
            p.stdin.flush()
        except BrokenPipeError:  # the child is gone: its stdout reaches EOF and the job is failed there
            pass

    n_done = [0]

    def done(i: int, result: Result) -> None:
        n_done[0] += 1
        record(i, result)

    try:
        for _ in range(n_workers):
            start()
        while sel.get_map():
            if (cancel := cancelled(stop, n_done[0], len(jobs))) is not None:
                raise cancel
            for key, _ in sel.select(timeout=STOP_POLL_S):
                p: subprocess.Popen[bytes] = key.data
                assert p.stdout is not None
                line, i = p.stdout.readline(), in_flight[p]
                if line:
                    if i is not None:
                        ok = line.strip() == json.dumps({"id": i}).encode()
                        done(i, load_result(scratch, i) if ok else failure(f"error: bad reply {line!r}"))
                        feed(p)
                    continue
                sel.unregister(p.stdout)
                rc = p.wait()
                if i is not None:  # died with a job in flight: a failed solve, reported by name, never kept
                    done(i, failure(f"error: solver process exited with code {rc}: {log_tail(logs[p])}"))
                    if pending and not (stop is not None and stop.is_set()):  # no replacement once stopping
                        start()
    finally:  # normally every child has exited already; on stop or an error, end and reap them here
        for p in in_flight:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + CHILD_GRACE_S
        for p in in_flight:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for f in (p.stdin, p.stdout):
                with contextlib.suppress(OSError):  # a dead child's stdin may still hold an unsent job
                    if f is not None:
                        f.close()
        sel.close()


def main(argv: list[str]) -> int:

    result_dir = Path(argv[0])
    # The protocol gets a private copy of stdout; fd 1 then points at stderr, so anything a C library prints
    # (IPOPT's banner, MUMPS warnings) lands in the log and can never corrupt a protocol line.
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    for line in sys.stdin:
        req = json.loads(line)
        job = Job(**{**req["job"], "command": tuple(req["job"]["command"])})
        npz, status_path = result_paths(result_dir, int(req["id"]))
        try:
            status, arrays = solve_job(job, req["config"])
            atomic_write_bytes(npz, npz_bytes(arrays))
        except Exception as e:  # reported by name through the status file; the worker serves the next job
            traceback.print_exc()
            status = {"status": f"error: {e!r}", "success": False}
        atomic_write_text(status_path, json.dumps(status))
        proto.write(json.dumps({"id": int(req["id"])}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
