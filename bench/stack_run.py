"""Shared by the end-to-end benchmarks: run ``adp up`` in a temporary run directory and read what it measured.

``run_up`` starts ``python -m cli.main up`` (the real embedded stack: router, dataset, discriminator, learner,
actors, all as ``adp serve`` processes with mutual TLS) with a step budget, optionally polls the services'
status over the run's own router while it trains (the operator's certificate from the run directory), and
returns the learner's ``metrics.jsonl`` rows and the last status of each polled service. ``throughput`` turns
the rows into env steps/s between the first and last timed update, the learner's update-time share and the
mean policy lag (start-up and the dataset build excluded).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class UpResult:
    """What one ``adp up`` left: learner rows (one per update) and the last status metrics per polled service."""

    rows: list[dict[str, Any]]
    status: dict[str, dict[str, float]] = field(default_factory=dict)  # service id -> metrics
    wall_s: float = 0.0
    run_dir: Path | None = None


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _poll_status(
    out: Path, roles: Sequence[str], every_s: float, stop: threading.Event, into: dict[str, dict[str, float]]
) -> None:
    """Every ``every_s`` ask each role's services for their status over the run's router, keep the last reply."""
    from common.config import load_config
    from common.wire.transport import TransportError, admin_key, open_session, query_all

    session = None
    try:
        while not stop.wait(every_s):
            if session is None:
                configs = sorted(out.glob("*/config.toml"))
                if not configs or not (configs[-1].parent / "credentials" / "admin.pem").is_file():
                    continue
                try:
                    cfg = load_config(configs[-1])
                    session = open_session(cfg.transport, mode="client", identity="admin")
                except (TransportError, ValueError, OSError):
                    continue
            for role in roles:
                try:
                    replies = query_all(
                        session, admin_key(role), "admin", {"command": "status"}, timeout=2.0, expect="status"
                    )
                except TransportError:
                    continue
                for r in replies:
                    into[str(r.body["id"])] = dict(r.body["metrics"])
    finally:
        if session is not None:
            session.close()


def run_up(
    out: Path,
    *,
    total_steps: int,
    method: str,
    actors: int | str | None,
    data_dir: Path,
    sets: Sequence[str] = (),
    extra: Sequence[str] = (),
    timeout_s: float = 1800.0,
    poll_roles: Sequence[str] = (),
    poll_every_s: float = 3.0,
) -> UpResult:
    """Run ``adp up`` into ``out`` (a fresh directory) until the learner has consumed ``total_steps``."""
    cmd = [
        sys.executable,
        "-m",
        "cli.main",
        "up",
        "--total-steps",
        str(total_steps),
        "--method",
        method,
        "--data-dir",
        str(data_dir),
        "--set",
        f'run.out_dir="{out}"',
        *extra,
    ]
    if actors is not None:
        cmd += ["--actors", str(actors)]
    for s in sets:
        cmd += ["--set", s]
    status: dict[str, dict[str, float]] = {}
    stop = threading.Event()
    poller = None
    if poll_roles:
        poller = threading.Thread(
            target=_poll_status, args=(out, tuple(poll_roles), poll_every_s, stop, status), daemon=True
        )
        poller.start()
    t0 = time.time()
    try:
        proc = subprocess.run(
            cmd,
            cwd=ROOT,
            env=child_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            timeout=timeout_s,
        )
    finally:
        stop.set()
        if poller is not None:
            poller.join(timeout=10.0)
    wall = time.time() - t0
    if proc.returncode != 0:
        print(proc.stdout[-4000:])
        raise SystemExit(f"adp up exited with {proc.returncode}")
    runs = sorted(out.glob("*/metrics.jsonl"))
    if not runs:
        raise SystemExit(f"no metrics.jsonl under {out}")
    rows = []
    for line in runs[-1].read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:  # a torn line: skip
            continue
    return UpResult(rows=rows, status=status, wall_s=wall, run_dir=runs[-1].parent)


def chunks_per_update(cfg: Any, actors: int) -> int:
    """Chunks in one update of a run with ``actors`` actors: ``ppo.chunks_per_update``, or (0 = auto) one per
    actor, what the learner counts by liveliness once every actor is up."""
    return int(cfg.ppo.chunks_per_update) if cfg.ppo.chunks_per_update > 0 else max(1, int(actors))


def throughput(rows: list[dict[str, Any]], skip: int) -> dict[str, float]:
    """Env steps/s between the first and last update after ``skip`` warm-up updates, the learner's update-time
    share of that wall time, the mean policy lag, the PPO precision chosen, the mean chunks per update."""
    rows = [r for r in rows if "learner/env_steps_total" in r][skip:]
    if len(rows) < 2:
        raise SystemExit("too few updates to time")
    steps = rows[-1]["learner/env_steps_total"] - rows[0]["learner/env_steps_total"]
    wall = rows[-1]["time"] - rows[0]["time"]
    upd = sum(r.get("perf/update_seconds", 0.0) for r in rows[1:])

    def lag(r: dict[str, Any]) -> float:
        counts = {int(k.rsplit("/", 1)[1]): float(v or 0.0) for k, v in r.items() if k.startswith("policy_lag/")}
        return sum(k * n for k, n in counts.items()) / max(1e-9, sum(counts.values()))

    return {
        "env_steps_per_s": steps / wall,
        "update_share": upd / wall,
        "updates": float(len(rows) - 1),
        "bf16": float(rows[-1].get("ppo/bf16", float("nan"))),
        "lag": statistics.mean(lag(r) for r in rows[1:]),
        "chunks_per_update": statistics.mean(float(r.get("learner/batch_chunks", 1.0)) for r in rows[1:]),
        "update_s": statistics.median(float(r.get("perf/update_seconds", 0.0)) for r in rows[1:]),
    }
