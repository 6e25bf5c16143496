"""Chaos runs against ``adp up`` (issue 12, item 8); ``scripts/chaos.sh`` and ``tests/test_chaos.py`` drive it.

Phase A (``kill_replicas``): ``adp up`` trains while a random actor or reward replica is SIGKILLed every few
seconds for a bounded time (the stack restarts them). Training must not stop, and every rollout chunk an actor
sent must be accepted by the learner or counted as dropped, by reason. Actor counters die with the process, so
chunks are counted per actor *incarnation* (actor id + pid):

- each actor reports ``chunks_sent_total`` and its pid in its status, polled a few times a second;
- a tap (a second subscriber on ``adp/rollout/*``, on the same router as the learner, with the read-only
  ``monitor`` identity: the stack is secure, statuses and commands go as ``admin``) records every chunk's
  actor id and ``seq``; ``seq`` restarts at 0 with a new process, which splits an id's chunks into incarnations;
- a killed incarnation sent ``max(last polled sent, chunks the tap saw)``; chunks it had counted as sent at its
  last poll that never reached the router were in flight at the kill (``lost_at_kill``);
- at the end the actors are paused and the run quiesces: a live incarnation's last sent count must equal what
  the tap saw; the tap's total must equal the learner's inbox (decoded + undecodable); the learner's counters
  must balance (received = rejected + dropped at arrival + accepted; accepted = used + expired + pushed out of
  the full queue + non-finite + queued). ``unaccounted`` is what is left over and must be 0.

Phase B (``kill_learner_in_saves``): the learner is SIGKILLed the moment it creates a checkpoint temp file
(inotify), N times; each time ``adp up`` ends the run with the reason in summary.md, and ``adp up --resume``
must start from the newest complete checkpoint (the newest ``ckpt_*.pt``: a torn write only ever leaves a
``.tmp`` file behind).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import random
import re
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.config import TransportConfig
from common.store.atomic import atomic_write_text
from common.store.checkpoint import checkpoint_iteration, list_checkpoints, load_checkpoint
from common.wire import transport as tp
from common.wire.codec import WireError
from common.wire.messages import decode
from services.stack.presets import SMALL_TRAINING
from services.stack.supervisor import run_transport


def log(msg: str) -> None:
    print(f"[chaos {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------------------------------------------------------
# adp up as a child process


class Up:
    """One ``adp up`` process, a client session to its router and helpers to ask its services."""

    def __init__(
        self,
        data_dir: Path,
        runs: Path,
        *,
        actors: int,
        reward_replicas: int = 1,
        method: str = "adp",
        resume: Path | None = None,
        sets: Sequence[str] = (),
        quick_dataset: bool = True,
        log_path: Path | None = None,
    ) -> None:
        self.port = tp.free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"  # adp up --port P secures it: mutual TLS + access control
        args = [a for s in [*SMALL_TRAINING, f'run.out_dir="{runs}"', *sets] for a in ("--set", s)]
        argv = [
            sys.executable,
            "-m",
            "cli.main",
            "up",
            "--data-dir",
            str(data_dir),
            "--actors",
            str(actors),
            "--reward-replicas",
            str(reward_replicas),
            "--port",
            str(self.port),
            "--method",
            method,
            *(["--quick-dataset"] if quick_dataset else []),
            *(["--resume", str(resume)] if resume else []),
            *args,
        ]
        self.log_path = log_path or runs / f"up-{self.port}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._out = open(self.log_path, "ab")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(argv, stdout=self._out, stderr=subprocess.STDOUT)
        self.runs, self.resume = runs, resume
        self.run_dir: Path | None = None  # known once connected
        self.transport: TransportConfig | None = None  # the run's (mutual TLS with its credentials)
        self.session: Any = None  # identity admin: statuses and admin commands
        self._monitor: Any = None  # identity monitor: the read-only tap on adp/rollout/*

    def _find_run(self) -> tuple[Path, TransportConfig] | None:
        """The run directory of this ``adp up`` (the one whose config.toml names our port) and its transport."""
        if self.resume is not None:
            candidates = [self.resume]
        else:
            candidates = sorted(self.runs.iterdir()) if self.runs.is_dir() else []
        for run_dir in candidates:
            if (transport := run_transport(run_dir, self.port)) is not None:
                return run_dir, transport
        return None

    def connect(self, timeout: float = 120.0) -> Any:
        """An admin session to the stack's router, with the run's credentials (adp up is secure: mutual TLS and
        access control; it writes fresh credentials into <run>/credentials before its router listens)."""

        def opened() -> bool:
            self.check_running()
            found = self._find_run()
            if found is None:
                return False
            try:  # refused until the router listens (and, on a resume, until the new credentials are all there)
                self.session = tp.open_session(found[1], mode="client", identity="admin")
            except tp.TransportError:
                return False
            self.run_dir, self.transport = found
            return True

        if not tp.wait_until(opened, timeout, interval=0.2):
            raise TimeoutError(f"the router of adp up never listened on {self.endpoint} (see {self.log_path})")
        return self.session

    def monitor(self) -> Any:
        """A second session as ``monitor`` (may only subscribe to ``adp/rollout/*``) for the tap."""
        if self.transport is None:
            raise RuntimeError("connect() first")
        if self._monitor is None:
            self._monitor = tp.open_session(self.transport, mode="client", identity="monitor")
        return self._monitor

    def check_running(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"adp up exited ({self.proc.returncode}); see {self.log_path}")

    def statuses(self, role: str | None = None, timeout: float = 3.0) -> dict[str, dict[str, Any]]:
        try:
            replies = tp.query_all(
                self.session, tp.admin_key(role), "admin", {"command": "status"}, timeout=timeout, expect="status"
            )
        except tp.TransportError:
            return {}
        return {m.body["id"]: m.body for m in replies}

    def children(self) -> dict[str, dict[str, Any]]:
        """``{id: {role, pid, running, restarts, gave_up}}`` from the stack's status."""
        stack = self.statuses("stack").get("stack-0")
        out: dict[str, dict[str, Any]] = {}
        for k, v in (stack["metrics"] if stack else {}).items():
            parts = k.split("/")
            if len(parts) == 4 and parts[0] == "child":
                out.setdefault(parts[2], {"role": parts[1]})[parts[3]] = v
        return out

    def admin(self, role: str, command: str, args: dict[str, Any] | None = None, timeout: float = 10.0) -> int:
        acks = tp.query_all(
            self.session,
            tp.admin_key(role),
            "admin",
            {"command": command, "args": args or {}},
            timeout=timeout,
            expect="ack",
        )
        return len(acks)

    def wait(self, timeout: float = 300.0) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        finally:
            for s in (self._monitor, self.session):
                if s is not None:
                    s.close()
            self.session = self._monitor = None
            self._out.close()
        return int(rc)

    def stop(self, timeout: float = 300.0) -> int:
        """SIGTERM (stops every child in order, like Ctrl-C) and wait."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.wait(timeout)


# ---------------------------------------------------------------------------------------------------------------
# Phase A: kill actors and reward replicas, account for every chunk


@dataclass
class Incarnation:
    """One actor process: its last polled counters and what the tap saw of it."""

    actor_id: str
    pid: int
    first_seen: float
    sent: int = 0  # chunks_sent_total at the last poll
    not_sent: int = 0  # chunks_dropped_total at the last poll (no r^D from any replica, unpublishable)
    tap: int = 0  # chunks the tap received from it
    killed: bool = False


class RolloutTap:
    """A second subscriber on ``adp/rollout/*``: (actor id, seq) of every chunk, split into incarnations."""

    def __init__(self, session: Any, limits: Any = None) -> None:
        self._lock = threading.Lock()
        self.total = 0
        self.undecodable = 0
        self.last_seq: dict[str, int] = {}
        self.tap_incarnations: dict[str, list[list[float]]] = {}  # id -> [[first arrival, count], ...]
        self._limits = limits
        self._sub = session.declare_subscriber(tp.ROLLOUT_ALL, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        now = time.monotonic()
        try:
            msg = decode(sample.payload.to_bytes(), expect="rollout_chunk", limits=self._limits)
        except WireError:
            with self._lock:
                self.total += 1
                self.undecodable += 1
            return
        aid, seq = str(msg.body.get("actor_id", "")), int(msg.body.get("seq", -1))
        with self._lock:
            self.total += 1
            runs = self.tap_incarnations.setdefault(aid, [])
            if not runs or seq <= self.last_seq.get(aid, -1):  # seq restarts at 0 with a new process
                runs.append([now, 0.0])
            runs[-1][1] += 1
            self.last_seq[aid] = seq

    def snapshot(self) -> tuple[int, int, dict[str, list[list[float]]]]:
        with self._lock:
            return self.total, self.undecodable, {k: [list(r) for r in v] for k, v in self.tap_incarnations.items()}

    def close(self) -> None:
        self._sub.undeclare()


class Poller:
    """Polls every actor's status (sent counters, pid) and the learner's version a few times a second."""

    def __init__(self, up: Up, interval: float = 0.3) -> None:
        self.up, self.interval = up, interval
        self.incarnations: dict[tuple[str, int], Incarnation] = {}
        self.versions: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="chaos-poller", daemon=True)

    def start(self) -> Poller:
        self._thread.start()
        return self

    def poll_once(self) -> None:
        now = time.monotonic()
        for sid, child in self.up.children().items():
            if child["role"] == "actor" and child.get("running"):
                key = (sid, int(child["pid"]))
                with self._lock:
                    self.incarnations.setdefault(key, Incarnation(sid, key[1], now))
        for sid, body in self.up.statuses().items():
            m = body["metrics"]
            if body["role"] == "actor" and "pid" in m:
                key = (sid, int(m["pid"]))
                with self._lock:
                    inc = self.incarnations.setdefault(key, Incarnation(sid, key[1], now))
                    inc.sent = max(inc.sent, int(m.get("chunks_sent_total", 0)))
                    inc.not_sent = max(inc.not_sent, int(m.get("chunks_dropped_total", 0)))
            elif body["role"] == "learner":
                with self._lock:
                    self.versions.append((now, int(body["version"])))

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.poll_once()
            except Exception as e:  # a query racing a kill: try again next time
                log(f"poll failed: {e}")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)

    def mark_killed(self, actor_id: str, pid: int) -> None:
        with self._lock:
            inc = self.incarnations.setdefault((actor_id, pid), Incarnation(actor_id, pid, time.monotonic()))
            inc.killed = True

    def version(self) -> int:
        with self._lock:
            return self.versions[-1][1] if self.versions else -1


def attribute_tap(incarnations: dict[tuple[str, int], Incarnation], tap: dict[str, list[list[float]]]) -> int:
    """Give each tap incarnation (a run of rising seqs of one id) to the process of that id seen most recently
    before its first chunk arrived (a process is seen seconds before it can send: it starts, then waits for
    weights). Returns chunks no process could be found for (0 expected)."""
    orphan = 0
    for aid, runs in tap.items():
        procs = sorted((i for i in incarnations.values() if i.actor_id == aid), key=lambda i: i.first_seen)
        for first, count in runs:
            owner = [p for p in procs if p.first_seen <= first]
            if owner:
                owner[-1].tap += int(count)
            else:
                orphan += int(count)
    return orphan


def learner_balance(m: Mapping[str, float]) -> dict[str, int]:
    """The learner's chunk counters, each chunk in exactly one bucket (see LearnerCore.counters)."""
    g = {
        k: int(m.get(k, 0))
        for k in (
            "inbox_received_total",
            "inbox_dropped_total",
            "inbox_decode_errors_total",
            "inbox_queue_len",
            "chunks_received_total",
            "chunks_accepted_total",
            "chunks_rejected_total",
            "chunks_dropped_stale_total",
            "chunks_dropped_incarnation_total",
            "chunks_expired_total",
            "chunks_used_total",
            "chunks_dropped_queue_full_total",
            "chunks_dropped_nonfinite_total",
            "chunks_dropped_failed_update_total",
            "chunks_in_update",
            "queue_depth",
        )
    }
    stale_at_arrival = g["chunks_dropped_stale_total"] - g["chunks_expired_total"]
    return {
        "inbox_total": g["inbox_received_total"] + g["inbox_decode_errors_total"],
        "accepted": g["chunks_accepted_total"],
        "used": g["chunks_used_total"],
        "queued": g["queue_depth"],
        "dropped_stale_at_arrival": stale_at_arrival - g["chunks_dropped_incarnation_total"],
        "dropped_incarnation": g["chunks_dropped_incarnation_total"],
        "dropped_expired": g["chunks_expired_total"],
        "dropped_queue_full": g["chunks_dropped_queue_full_total"],
        "dropped_nonfinite": g["chunks_dropped_nonfinite_total"],
        "dropped_failed_update": g["chunks_dropped_failed_update_total"],
        "in_update": g["chunks_in_update"],
        "rejected": g["chunks_rejected_total"],
        "inbox_dropped_full": g["inbox_dropped_total"],
        "inbox_undecodable": g["inbox_decode_errors_total"],
        "inbox_queued": g["inbox_queue_len"],
        # the learner's own identities (0 when its counters are consistent)
        "unbalanced_inbox": g["inbox_received_total"]
        - g["inbox_dropped_total"]
        - g["inbox_queue_len"]
        - g["chunks_received_total"],
        "unbalanced_received": g["chunks_received_total"]
        - g["chunks_rejected_total"]
        - stale_at_arrival
        - g["chunks_accepted_total"],
        "unbalanced_accepted": g["chunks_accepted_total"]
        - g["chunks_used_total"]
        - g["chunks_expired_total"]
        - g["chunks_dropped_queue_full_total"]
        - g["chunks_dropped_nonfinite_total"]
        - g["chunks_dropped_failed_update_total"]
        - g["chunks_in_update"]
        - g["queue_depth"],
    }


@dataclass
class ReplicaChaos:
    """Figures of phase A."""

    duration_s: float
    kills: dict[str, int] = field(default_factory=dict)
    incarnations: int = 0
    sent: int = 0
    tap_total: int = 0
    lost_at_kill: int = 0
    not_sent_by_actors: int = 0
    learner: dict[str, int] = field(default_factory=dict)
    unaccounted: int = 0
    live_mismatch: dict[str, int] = field(default_factory=dict)
    tap_orphans: int = 0
    version_start: int = 0
    version_end: int = 0
    longest_stall_s: float = 0.0

    def problems(self, max_stall_s: float) -> list[str]:
        out = []
        if self.unaccounted:
            out.append(f"{self.unaccounted} chunks unaccounted")
        if self.tap_total != self.learner.get("inbox_total"):
            out.append(f"tap saw {self.tap_total} chunks, the learner's inbox {self.learner.get('inbox_total')}")
        for k in ("unbalanced_inbox", "unbalanced_received", "unbalanced_accepted"):
            if self.learner.get(k):
                out.append(f"learner {k} = {self.learner[k]}")
        if self.live_mismatch:
            out.append(f"live actors' sent != received: {self.live_mismatch}")
        if self.tap_orphans:
            out.append(f"{self.tap_orphans} tapped chunks of no known actor process")
        if self.version_end <= self.version_start:
            out.append(f"training stopped: version {self.version_start} -> {self.version_end}")
        if self.longest_stall_s > max_stall_s:
            out.append(f"no update for {self.longest_stall_s:.0f} s (> {max_stall_s:.0f} s)")
        if sum(self.kills.values()) == 0:
            out.append("nothing was killed")
        return out


def kill_replicas(
    data_dir: Path,
    runs: Path,
    *,
    duration_s: float,
    kill_every_s: float,
    actors: int = 2,
    reward_replicas: int = 2,
    seed: int = 0,
    sets: Sequence[str] = (),
    quick_dataset: bool = True,
) -> ReplicaChaos:
    """Phase A (module docstring). Returns the figures; raises only when the stack cannot be run at all."""
    rng = random.Random(seed)
    up = Up(
        data_dir,
        runs,
        actors=actors,
        reward_replicas=reward_replicas,
        quick_dataset=quick_dataset,
        sets=[
            "stack.restart_backoff_s=0.5",
            "stack.restart_backoff_max_s=2.0",
            "stack.max_restarts=1000",
            "ppo.checkpoint_every=0",
            "run.total_steps=1000000000",
            *sets,
        ],
    )
    fig = ReplicaChaos(duration_s=duration_s, kills={"actor": 0, "reward": 0})
    tap: RolloutTap | None = None
    poller: Poller | None = None
    try:
        up.connect()
        tap = RolloutTap(up.monitor())  # before any actor can send: the learner has published no weights yet
        poller = Poller(up).start()
        log(f"adp up on {up.endpoint}; waiting for training to start")

        def training() -> bool:
            up.check_running()
            return poller.version() >= 2

        if not tp.wait_until(training, 600.0, interval=0.5):
            raise TimeoutError("the learner never updated")
        fig.version_start = poller.version()
        t_end = time.monotonic() + duration_s
        log(f"killing an actor or reward replica every ~{kill_every_s:.1f} s for {duration_s:.0f} s")
        while time.monotonic() < t_end:
            time.sleep(kill_every_s * rng.uniform(0.5, 1.5))  # the pace of the chaos, not a wait for an event
            up.check_running()
            victims = [
                (sid, c)
                for sid, c in sorted(up.children().items())
                if c["role"] in ("actor", "reward") and c.get("running")
            ]
            if not victims:
                continue
            sid, child = rng.choice(victims)
            pid = int(child["pid"])
            if child["role"] == "actor":
                poller.mark_killed(sid, pid)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            fig.kills[child["role"]] += 1
            log(f"SIGKILL {sid} (pid {pid}); learner version {poller.version()}")
        fig.version_end = poller.version()
        fig.longest_stall_s = _longest_stall(poller.versions, since=t_end - duration_s)
        log("chaos over: waiting for every actor and replica to be back, then pausing the actors")
        want = {sid for sid, c in up.children().items() if c["role"] in ("actor", "reward")}
        alive = lambda: want <= {sid for _r, sid in tp.list_alive(up.session, timeout=2.0)}  # noqa: E731
        if not tp.wait_until(alive, 180.0, interval=0.5):
            raise TimeoutError(f"not every actor / replica came back: {want}")
        actor_ids = {sid for sid, c in up.children().items() if c["role"] == "actor"}
        n_actors = len(actor_ids)

        def paused() -> bool:  # a restarted actor answers 'pause' only once its loop is set up: ask again
            try:
                up.admin("actor", "pause")
            except tp.RemoteError:
                return False
            st = up.statuses("actor")
            return actor_ids <= set(st) and all(st[a]["metrics"].get("paused") == 1.0 for a in actor_ids)

        if not tp.wait_until(paused, 180.0, interval=1.0):
            raise TimeoutError("not every actor could be paused")
        log(f"{n_actors} actors paused; waiting for the run to quiesce")
        _quiesce(up, poller, tap)
        learner = up.statuses("learner")["learner-0"]["metrics"]
        poller.stop()
        total, _undecodable, runs_by_id = tap.snapshot()
        incs = poller.incarnations
        fig.tap_orphans = attribute_tap(incs, runs_by_id)
        fig.incarnations = len(incs)
        fig.tap_total = total
        for inc in incs.values():
            if inc.killed:
                fig.lost_at_kill += max(0, inc.sent - inc.tap)
            elif inc.sent != inc.tap:
                fig.live_mismatch[f"{inc.actor_id}/{inc.pid}"] = inc.sent - inc.tap
            fig.sent += max(inc.sent, inc.tap)
            fig.not_sent_by_actors += inc.not_sent
        fig.learner = learner_balance(learner)
        b = fig.learner
        accounted = (
            b["accepted"]
            + b["dropped_stale_at_arrival"]
            + b["dropped_incarnation"]
            + b["rejected"]
            + b["inbox_dropped_full"]
            + b["inbox_undecodable"]
            + b["inbox_queued"]
            + fig.lost_at_kill
        )
        fig.unaccounted = fig.sent - accounted
        up.admin("actor", "resume")
    finally:
        if poller is not None:
            poller.stop()
        if tap is not None:
            tap.close()
        rc = up.stop()
        log(f"adp up stopped (exit {rc})")
    return fig


def _longest_stall(versions: list[tuple[float, int]], since: float) -> float:
    """Longest time between learner version increases after ``since`` (including the time after the last)."""
    points = [(t, v) for t, v in versions if t >= since]
    if not points:
        return float("inf")
    longest, t_last, v_last = 0.0, points[0][0], points[0][1]
    for t, v in points[1:]:
        if v > v_last:
            longest, t_last, v_last = max(longest, t - t_last), t, v
    return max(longest, points[-1][0] - t_last)


def _quiesce(up: Up, poller: Poller, tap: RolloutTap, timeout: float = 120.0) -> None:
    """Wait until nothing moves: actor sent counters, the tap, the learner's counters (two polls alike)."""
    state: dict[str, Any] = {"last": None}

    def still() -> bool:
        poller.poll_once()
        learner = up.statuses("learner").get("learner-0")
        if learner is None:
            return False
        m = learner["metrics"]
        now = (
            tuple(sorted((k, i.sent) for k, i in poller.incarnations.items())),
            tap.snapshot()[0],
            tuple(sorted((k, v) for k, v in m.items() if k.startswith(("chunks_", "inbox_", "queue_depth")))),
        )
        same = now == state["last"] and m.get("inbox_queue_len", 1) == 0
        state["last"] = now
        return bool(same)

    if not tp.wait_until(still, timeout, interval=1.5):
        raise TimeoutError("the run did not quiesce after pausing the actors")


# ---------------------------------------------------------------------------------------------------------------
# Phase B: SIGKILL the learner while it writes a checkpoint


class Inotify:
    """Minimal inotify(7) through libc: wait for a file created in one directory."""

    IN_CREATE = 0x100

    def __init__(self, directory: Path) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self._libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise OSError(ctypes.get_errno(), "inotify_init1")
        wd = self._libc.inotify_add_watch(self.fd, str(directory).encode(), self.IN_CREATE)
        if wd < 0:
            raise OSError(ctypes.get_errno(), f"inotify_add_watch {directory}")

    def created(self, timeout: float) -> Iterator[str]:
        """Names created within ``timeout`` seconds, as they come."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.fd], [], [], left)
            if not ready:
                return
            data = os.read(self.fd, 65536)
            i = 0
            while i < len(data):
                _wd, _mask, _cookie, n = struct.unpack_from("iIII", data, i)
                yield data[i + 16 : i + 16 + n].rstrip(b"\0").decode(errors="replace")
                i += 16 + n

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class LearnerKill:
    attempt: int
    resumed_from: int | None  # iteration the learner said it resumed from (None: fresh start)
    expected: int | None  # newest complete checkpoint before this start
    killed_mid_write: bool  # the checkpoint temp file was still there after the kill
    summary_reason: str


def newest_complete(ckpt_dir: Path) -> int | None:
    """Iteration of the newest ``ckpt_*.pt`` (complete by construction: a write in progress is a temp file), after
    checking that it loads."""
    ckpts = list_checkpoints(ckpt_dir)
    if not ckpts:
        return None
    load_checkpoint(ckpts[-1])  # raises CheckpointError if the newest final-named file were torn
    return checkpoint_iteration(ckpts[-1])


def kill_learner_in_saves(
    data_dir: Path, runs: Path, *, kills: int, quick_dataset: bool = True, seed: int = 0, sets: Sequence[str] = ()
) -> list[LearnerKill]:
    """Phase B (module docstring). Each start lets 0-2 saves complete before the kill, so runs move on."""
    rng = random.Random(seed)
    out: list[LearnerKill] = []
    run_dir: Path | None = None
    common_sets = ["ppo.checkpoint_every=1", "ppo.keep_checkpoints=3", "run.total_steps=1000000000", *sets]
    for attempt in range(kills + 1):
        expected = newest_complete(run_dir / "checkpoints") if run_dir else None
        up = Up(
            data_dir,
            runs,
            actors=1,
            method="vanilla",
            resume=run_dir,
            quick_dataset=quick_dataset,
            sets=common_sets,
            log_path=runs / "chaos-learner-up.log",
        )
        try:
            up.connect()
            fresh = run_dir is None
            if run_dir is None:
                run_dir = up.run_dir
            assert run_dir is not None
            learner_log = run_dir / "logs" / "learner-0.log"
            ckpt_dir = run_dir / "checkpoints"
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            # the learner's first words about its start: a resume (with its iteration) or a fresh start
            offset = learner_log.stat().st_size if learner_log.exists() else 0
            said: dict[str, Any] = {}

            def started(
                log_file: Path = learner_log,
                skip: int = offset,
                note: dict[str, Any] = said,
                fresh: bool = fresh,
                up: Up = up,
            ) -> bool:
                up.check_running()
                if not log_file.exists():
                    return False
                with open(log_file, "rb") as f:
                    f.seek(skip)
                    text = f.read().decode(errors="replace")
                if m := re.search(r"resumed version (\d+) from \S*ckpt_(\d+)\.pt", text):
                    note["from"] = int(m.group(2))
                    return True
                if "--resume but no loadable checkpoint" in text or (fresh and "learner-0 up" in text):
                    note["from"] = None
                    return True
                return False

            if not tp.wait_until(started, 300.0, interval=0.2):
                raise TimeoutError("the learner never started")
            if attempt == kills:  # the last start only checks the resume
                out.append(LearnerKill(attempt, said["from"], expected, False, ""))
                break
            pid = next(int(c["pid"]) for sid, c in up.children().items() if sid == "learner-0")
            watch = Inotify(ckpt_dir)
            try:
                tmp, skip = None, rng.randint(0, 2)
                for name in watch.created(300.0):
                    if name.startswith(".ckpt_") and name.endswith(".tmp"):
                        if skip > 0:
                            skip -= 1
                            continue
                        os.kill(pid, signal.SIGKILL)  # mid-write: torch.save into the temp file has begun
                        tmp = name
                        break
                if tmp is None:
                    raise TimeoutError("the learner wrote no checkpoint")
            finally:
                watch.close()
            rc = up.wait(300.0)
            if rc != 1:
                raise RuntimeError(f"adp up exited {rc} after the learner was killed (expected 1)")
            summary = (run_dir / "summary.md").read_text()
            m = re.search(r"\*\*ended\*\*: (.*)", summary)
            reason = m.group(1) if m else ""
            out.append(LearnerKill(attempt, said["from"], expected, (ckpt_dir / tmp).exists(), reason))
            log(
                f"learner kill {attempt + 1}/{kills}: started from {said['from']} (newest complete {expected}), "
                f"killed {'mid-write' if out[-1].killed_mid_write else 'after the write'}; ended: {reason}"
            )
        finally:
            if up.proc.poll() is None:
                up.stop()
    return out


# ---------------------------------------------------------------------------------------------------------------
# CLI


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Chaos runs against adp up (docs/operations.md, Chaos).")
    p.add_argument("--duration", type=float, default=120.0, help="seconds of replica kills (phase A; 0: skip)")
    p.add_argument("--kill-every", type=float, default=4.0, help="mean seconds between replica kills")
    p.add_argument("--learner-kills", type=int, default=20, help="learner SIGKILLs during saves (phase B; 0: skip)")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--reward-replicas", type=int, default=2)
    p.add_argument("--data-dir", type=Path, default=Path("datasets"))
    p.add_argument("--runs", type=Path, default=Path("runs/chaos"))
    p.add_argument("--full-dataset", action="store_true", help="use the full dataset (default: --quick-dataset)")
    p.add_argument("--max-stall", type=float, default=90.0, help="longest time without an update that passes, s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config override for adp up")
    a = p.parse_args(argv)
    a.runs.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Any] = {}
    problems: list[str] = []
    if a.duration > 0:
        fig = kill_replicas(
            a.data_dir,
            a.runs / "replicas",
            duration_s=a.duration,
            kill_every_s=a.kill_every,
            actors=a.actors,
            reward_replicas=a.reward_replicas,
            seed=a.seed,
            sets=a.sets,
            quick_dataset=not a.full_dataset,
        )
        figures["replicas"] = asdict(fig)
        problems += fig.problems(a.max_stall)
        b = fig.learner
        print(
            f"\n== chaos A: {fig.kills['actor']} actor and {fig.kills['reward']} reward-replica kills in "
            f"{fig.duration_s:.0f} s, {fig.incarnations} actor incarnations"
        )
        print(
            f"   chunks sent {fig.sent} = accepted {b['accepted']} (used {b['used']}, expired {b['dropped_expired']},"
            f" pushed out {b['dropped_queue_full']}, non-finite {b['dropped_nonfinite']}, queued {b['queued']})"
            f" + dropped at arrival: stale {b['dropped_stale_at_arrival']}, other learner incarnation "
            f"{b['dropped_incarnation']}, rejected {b['rejected']}, inbox full {b['inbox_dropped_full']}, "
            f"undecodable {b['inbox_undecodable']}, inbox queued {b['inbox_queued']}"
            f" + lost in flight at a kill {fig.lost_at_kill}; unaccounted {fig.unaccounted}"
        )
        print(
            f"   tap {fig.tap_total} / learner inbox {b['inbox_total']}; chunks actors made but could not send"
            f" (no reward replica answered, ...) {fig.not_sent_by_actors}"
        )
        print(
            f"   learner version {fig.version_start} -> {fig.version_end}, longest time without an update "
            f"{fig.longest_stall_s:.1f} s"
        )
    if a.learner_kills > 0:
        kills = kill_learner_in_saves(
            a.data_dir,
            a.runs / "learner",
            kills=a.learner_kills,
            seed=a.seed,
            quick_dataset=not a.full_dataset,
            sets=a.sets,
        )
        figures["learner"] = [asdict(k) for k in kills]
        wrong = [k for k in kills if k.resumed_from != k.expected]
        no_reason = [k for k in kills[:-1] if "killed by SIGKILL" not in k.summary_reason]
        mid = sum(k.killed_mid_write for k in kills)
        problems += [f"start {k.attempt} resumed from {k.resumed_from}, newest complete {k.expected}" for k in wrong]
        problems += [f"kill {k.attempt}: summary.md says {k.summary_reason!r}" for k in no_reason]
        print(
            f"\n== chaos B: {len(kills) - 1} learner SIGKILLs during checkpoint saves ({mid} with the temp file "
            f"still there, i.e. mid-write); {len(kills) - len(wrong)}/{len(kills)} starts resumed from the newest "
            f"complete checkpoint"
        )
    if a.json is not None:
        atomic_write_text(a.json, json.dumps({**figures, "problems": problems}, indent=2))
    for pr in problems:
        print(f"PROBLEM: {pr}")
    print("chaos: OK" if not problems else f"chaos: {len(problems)} problem(s)")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
