"""Child process of a parallel dataset build: SRBD solves in, npz + JSON files out, no pickle either way.

``python -m common.dataset_worker RESULT_DIR`` reads one JSON request per stdin line,
``{"id": i, "job": {Job fields}, "config": {dataset table}}``, solves it (``common.dataset.solve_job``), writes
``RESULT_DIR/<id>.npz`` (the raw arrays, ``np.savez``) then ``RESULT_DIR/<id>.json`` (the status), each atomically,
and answers ``{"id": i}`` on its protocol line. It exits 0 when stdin closes. The parent (``build_dataset``) keeps
the solver processes alive across jobs so each builds its IPOPT problem once per horizon, as the old pool did.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import atomic_write_bytes, atomic_write_text, npz_bytes


def result_paths(result_dir: Path, job_id: int) -> tuple[Path, Path]:
    """(arrays .npz, status .json) of request ``job_id``."""
    return result_dir / f"{job_id:04d}.npz", result_dir / f"{job_id:04d}.json"


def load_result(result_dir: Path, job_id: int) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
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


def main(argv: list[str]) -> int:
    from common.dataset import Job, solve_job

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
