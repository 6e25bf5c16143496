"""A small pool of evaluation worker processes that talk length-prefixed msgpack over their stdin/stdout.

No pickle crosses the process boundary: a job is a msgpack map of primitives (the chunk spec, the checkpoint
path, the config as a dict), a result is a map of numpy arrays packed as dtype / shape / raw bytes. Workers are
long-lived (``python -m services.eval.pool``) so torch / MuJoCo import once per process, not once per chunk, and
they report progress frames (control steps done) that drive the caller's progress bar.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from queue import Empty, Queue
from typing import IO, Any

import msgpack
import numpy as np

MAX_FRAME_BYTES = 512 * 1024 * 1024
_DTYPES = frozenset({"float32", "float64", "int32", "int64", "uint8", "bool"})
_HEADER = struct.Struct("<Q")


class WorkerError(RuntimeError):
    """A worker process failed a job or died; the message carries its error text."""


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"array dtype {obj.dtype} is not allowed between eval workers")
        return {"__nd__": obj.dtype.name, "shape": list(obj.shape), "data": np.ascontiguousarray(obj).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"type {type(obj).__name__} cannot cross the eval worker boundary")


def _hook(m: dict[str, Any]) -> Any:
    if "__nd__" in m:
        name = m["__nd__"]
        if name not in _DTYPES:
            raise ValueError(f"array dtype '{name}' is not allowed between eval workers")
        return np.frombuffer(m["data"], dtype=np.dtype(name)).reshape(m["shape"]).copy()
    return m


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_hook, raw=False, max_bin_len=MAX_FRAME_BYTES, strict_map_key=False)


def write_frame(stream: IO[bytes], obj: Any) -> None:
    data = pack(obj)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def read_frame(stream: IO[bytes]) -> Any | None:
    """One frame, or None at end of stream."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    if n > MAX_FRAME_BYTES:
        raise WorkerError(f"frame of {n} bytes exceeds the limit of {MAX_FRAME_BYTES}")
    data = stream.read(n)
    if len(data) < n:
        return None
    return unpack(data)


# ---------------------------------------------------------------------------------------------------------------
# Caller side


def run_jobs(
    jobs: Sequence[Mapping[str, Any]],
    *,
    workers: int,
    on_progress: Callable[[int], None] | None = None,
    in_process: Callable[[Mapping[str, Any], Callable[[int], None]], dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Run every job, results in job order. ``workers <= 0`` runs them here with ``in_process`` (tests, debugging).

    Progress: ``on_progress(n)`` is called with control steps completed since the last call (thread-safe from the
    caller's view: it is only ever called from this thread).
    """
    progress = on_progress or (lambda n: None)
    if workers <= 0:
        if in_process is None:
            raise ValueError("workers <= 0 needs an in-process runner")
        return [in_process(j, progress) for j in jobs]
    events: Queue[tuple[str, int, Any]] = Queue()
    todo: Queue[int] = Queue()
    for i in range(len(jobs)):
        todo.put(i)
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")  # one core per worker, no oversubscription
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "services.eval.pool"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )
        for _ in range(min(workers, max(1, len(jobs))))
    ]

    def drive(p: subprocess.Popen[bytes]) -> None:
        assert p.stdin is not None and p.stdout is not None
        try:
            while True:
                try:
                    i = todo.get_nowait()
                except Empty:
                    break
                write_frame(p.stdin, {"op": "job", "job": dict(jobs[i])})
                while True:
                    msg = read_frame(p.stdout)
                    if msg is None:
                        events.put(("error", i, f"worker {p.pid} exited during job {i}"))
                        return
                    if msg["op"] == "progress":
                        events.put(("progress", i, int(msg["steps"])))
                    elif msg["op"] == "error":
                        events.put(("error", i, str(msg["error"])))
                        return
                    else:
                        events.put(("result", i, msg["result"]))
                        break
        except (BrokenPipeError, OSError) as e:
            events.put(("error", -1, f"worker {p.pid}: {e}"))
        finally:
            events.put(("done", -1, None))

    threads = [threading.Thread(target=drive, args=(p,), daemon=True) for p in procs]
    for t in threads:
        t.start()
    alive, error = len(threads), None
    try:
        while alive:
            kind, i, payload = events.get()
            if kind == "progress":
                progress(payload)
            elif kind == "result":
                results[i] = payload
            elif kind == "error":
                error = error or payload
            else:
                alive -= 1
    finally:
        for p in procs:
            if p.stdin is not None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    if error is not None:
        raise WorkerError(error)
    missing = [i for i, r in enumerate(results) if r is None]
    if missing:
        raise WorkerError(f"jobs {missing} produced no result")
    return [r for r in results if r is not None]


# ---------------------------------------------------------------------------------------------------------------
# Worker side


def serve(
    stdin: IO[bytes], stdout: IO[bytes], runner: Callable[[Mapping[str, Any], Callable[[int], None]], dict[str, Any]]
) -> None:
    """Answer job frames until stdin closes; each job emits progress frames then one result (or error) frame."""
    while True:
        msg = read_frame(stdin)
        if msg is None:
            return
        try:
            result = runner(msg["job"], lambda n: write_frame(stdout, {"op": "progress", "steps": int(n)}))
        except Exception as e:  # the caller reports it with the job; the worker stops (state may be bad)
            write_frame(stdout, {"op": "error", "error": f"{type(e).__name__}: {e}"})
            return
        write_frame(stdout, {"op": "result", "result": result})


if __name__ == "__main__":  # pragma: no cover - exercised through run_jobs in tests
    from services.eval.rollout import run_chunk

    out = sys.stdout.buffer
    sys.stdout = sys.stderr  # stray prints must never corrupt the frame stream
    serve(sys.stdin.buffer, out, run_chunk)
