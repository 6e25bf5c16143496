"""The embedded stack of ``adp up``: an in-process zenoh router and every service as its own process.

Processes are ``adp serve <role>`` children with deterministic ids and one log file each under
``<run_dir>/logs``; which roles run is the method's ``processes`` (common/methods.py). The stack holds a
liveliness token (role ``stack``) and answers ``adp scale actor N`` on its admin key (1..``stack.max_actors``). A
supervision thread restarts a crashed actor or reward replica under its id after a back-off that doubles per
crash in a row, at most ``stack.max_restarts`` times in a row; the learner, the discriminator trainer and the
dataset are not restarted (their death ends the run, see ``cli/up_cmd.py``).
Stopping sends SIGTERM to actors first (they stop producing), then the learner (it writes a final checkpoint),
then the discriminator and the dataset; what is still alive after a grace period is killed.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from common import methods
from common.config import Config, TransportConfig, load_config, to_toml
from common.store.atomic import atomic_write_text
from common.wire.codec import Message, WireError
from common.wire.security import identity_for_role, make_credentials
from common.wire.transport import (
    EmbeddedRouter,
    admin_listen_keys,
    declare_alive,
    open_session,
)
from common.wire.zenoh_wrappers import MessageQueryable

log = logging.getLogger(__name__)

# Stop order: producers first, the learner before its inputs disappear so its last checkpoint is complete.
STOP_ORDER = ("evaluator", "actor", "learner", "reward", "disc_trainer", "dataset")
CREDENTIALS_DAYS = 30  # a run's certificates; a resume makes new ones
# Stateless servers the stack restarts after a crash; the others end the run when they die.
RESTARTABLE = ("actor", "reward", "evaluator")


@dataclass
class Child:
    """One service process of the stack (a restart replaces ``proc`` and keeps the id)."""

    role: str
    id: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    log_file: IO[bytes]
    started: float = field(default_factory=time.monotonic)
    restarts: int = 0  # every restart so far
    streak: int = 0  # restarts in a row (a run longer than stack.restart_reset_s resets it)
    stopping: bool = False  # asked to stop (scale down, stop): its exit is not a crash
    gave_up: bool = False  # crashed stack.max_restarts times in a row: left down
    restart_at: float | None = None  # monotonic time of the pending restart of a crashed child

    @property
    def running(self) -> bool:
        return self.proc.poll() is None


def restart_delay(streak: int, base_s: float, max_s: float) -> float:
    """Back-off before the restart that follows ``streak`` restarts in a row: base, 2 base, 4 base, ... <= max."""
    return float(min(max_s, base_s * 2.0 ** max(0, streak)))


def exit_reason(returncode: int | None) -> str:
    """'exit 0', 'exit 1', 'killed by SIGKILL' (Popen's negative return code is the signal)."""
    if returncode is None:
        return "running"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit {returncode}"


def last_error_line(log_path: Path, max_bytes: int = 65536) -> str:
    """The last line of a child's log that names an error (a traceback's last line, ERROR, ...), or ''."""
    try:
        with open(log_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - max_bytes))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return ""
    for line in reversed(lines):
        text = line.strip()
        if text and (
            " ERROR " in text
            or " CRITICAL " in text
            or "Error" in text.split(":")[0]
            or text.startswith(("SystemExit", "Traceback"))
        ):
            return text[:300]
    return ""


def run_transport(run_dir: Path, port: int) -> TransportConfig | None:
    """How a tool on this machine reaches a running ``adp up`` (what ``adp status --config <run>/config.toml``
    does): the transport section of the run's ``config.toml``, which names the run's credentials and its tls/
    endpoint, once that file is there and names ``port`` (a resumed run rewrites it with its new port); else
    None. Open a session from it with ``open_session(cfg, identity="admin")`` (or ``"monitor"``)."""
    path = Path(run_dir) / "config.toml"
    if not path.is_file():
        return None
    transport = load_config(path, []).transport
    if not any(ep.rsplit(":", 1)[-1] == str(port) for ep in transport.connect):
        return None
    return transport


def child_environment(parent: Mapping[str, str]) -> dict[str, str]:
    """The environment of every child service: the parent's, unbuffered output, and OpenMP threads that sleep
    rather than spin at a barrier (OMP_WAIT_POLICY=PASSIVE): the children share the cores, and a torch
    thread spinning while it waits takes a core from the physics. One OpenMP thread each unless the parent
    says otherwise. Values the parent sets win."""
    env = dict(parent)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return env


def lowest_priority(pid: int) -> bool:
    """Nice 19 for a child and for its session's autogroup. The scheduler first shares the CPU between
    autogroups (one per session: every child has its own), so nice alone would leave the child an equal share
    beside the learner (docs/operations.md). True if both took; best effort, nothing raises."""
    ok = True
    try:
        os.setpriority(os.PRIO_PROCESS, pid, 19)
    except OSError:
        ok = False
    try:
        Path(f"/proc/{pid}/autogroup").write_text("19")
    except OSError:  # no autogroup scheduling here (or not allowed): nice alone then orders it
        ok = False
    return ok


def evaluator_args(run_dir: Path, every_steps: float) -> list[str]:
    """``adp`` arguments of the stack's evaluator: ``adp eval progress`` watching this run."""
    return ["eval", "progress", str(run_dir), "--watch", "--every", f"{every_steps:g}", "--workers", "1"]


def adp_argv() -> list[str]:
    """How to run the ``adp`` CLI as a child with this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "cli.main"]


class EmbeddedStack:
    """Router + the processes of ``cfg.ppo.method`` (common/methods.py: dataset, discriminator trainer, reward
    replicas, learner, actors, as the method needs them), on one machine."""

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        *,
        endpoint: str,
        actors: int,
        reward_replicas: int = 1,
        data_dir: Path = Path("datasets"),
        quick_dataset: bool = False,
        resume: bool = False,
        metrics_ports: bool = True,
        secure: bool = True,
        build_dataset: bool = True,
    ) -> None:
        self.run_dir, self.secure = Path(run_dir), secure
        if secure:
            # mutual TLS + access control: a fresh CA and one certificate per role in <run_dir>/credentials
            # (start() writes them); every child reads their path from config.toml and presents its role's.
            scheme, rest = endpoint.split("/", 1)
            if scheme not in ("tcp", "tls"):
                raise ValueError(f"endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
            endpoint = f"tls/{rest}"
            self.credentials_dir = (self.run_dir / "credentials").resolve()
            cfg = replace(
                cfg, transport=replace(cfg.transport, credentials_dir=str(self.credentials_dir), connect=(endpoint,))
            )
        self.cfg, self.endpoint = cfg, endpoint
        self.want_actors, self.reward_replicas = actors, reward_replicas
        self.data_dir, self.quick_dataset, self.resume = Path(data_dir), quick_dataset, resume
        self.build_dataset = build_dataset
        self.roles = methods.spec(cfg.ppo.method).processes  # what the method needs (ValueError if unknown)
        self.metrics_ports = metrics_ports
        self.children: list[Child] = []
        self._next_actor = 0
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self.hurry = threading.Event()  # set by a second Ctrl-C / SIGTERM: kill instead of waiting the grace
        self._watcher: threading.Thread | None = None
        self.router: EmbeddedRouter | None = None
        self.session: Any = None
        self._token: Any = None
        self._admin: MessageQueryable | None = None
        self.config_path = self.run_dir / "config.toml"

    # -- processes ---------------------------------------------------------------------------------------------
    def log_path(self, sid: str) -> Path:
        return self.run_dir / "logs" / f"{sid}.log"

    def _popen(self, sid: str, argv: list[str]) -> tuple[subprocess.Popen[bytes], IO[bytes]]:
        self.log_path(sid).parent.mkdir(parents=True, exist_ok=True)
        log_file = open(self.log_path(sid), "ab")  # noqa: SIM115 - closed in stop() or at a restart
        env = child_environment(os.environ)
        proc = subprocess.Popen(
            argv, stdout=log_file, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )  # own group: Ctrl-C reaches us, not them
        if sid.startswith("evaluator"):
            lowest_priority(proc.pid)
        return proc, log_file

    def _spawn(self, role: str, sid: str, args: Sequence[str]) -> Child:
        argv = [*adp_argv(), "serve", *args, "--connect", self.endpoint, "--id", sid, "--config", str(self.config_path)]
        if self.metrics_ports:
            argv += ["--metrics-port", "0"]
        return self._start_child(role, sid, argv)

    def _start_child(self, role: str, sid: str, argv: list[str]) -> Child:
        with self._lock:
            if self._stopping.is_set():
                raise RuntimeError(f"the stack is stopping: {sid} not started")
            proc, log_file = self._popen(sid, argv)
            child = Child(role, sid, argv, proc, log_file)
            self.children.append(child)
        log.info("started %s (pid %d)", sid, proc.pid)
        return child

    # -- supervision -------------------------------------------------------------------------------------------
    def supervise_once(self) -> None:
        """Notice crashed actors / reward replicas, schedule their restart with back-off, restart those due."""
        sc = self.cfg.stack
        now = time.monotonic()
        with self._lock:
            if self._stopping.is_set():
                return
            for c in self.children:
                if c.role not in RESTARTABLE or c.stopping or c.gave_up or c.running:
                    continue
                if c.restart_at is None:  # just found dead
                    ran = now - c.started
                    if ran >= sc.restart_reset_s:
                        c.streak = 0
                    why = exit_reason(c.proc.returncode)
                    if c.streak >= sc.max_restarts:
                        c.gave_up = True
                        log.error(
                            "%s %s after %.1f s; %d restarts in a row: left down (see %s)",
                            c.id,
                            why,
                            ran,
                            c.streak,
                            self.log_path(c.id),
                        )
                        continue
                    delay = restart_delay(c.streak, sc.restart_backoff_s, sc.restart_backoff_max_s)
                    c.restart_at = now + delay
                    log.warning("%s %s after %.1f s: restart %d in %.1f s", c.id, why, ran, c.restarts + 1, delay)
                elif now >= c.restart_at:
                    c.log_file.close()
                    c.proc, c.log_file = self._popen(c.id, c.argv)
                    c.started, c.restart_at = time.monotonic(), None
                    c.restarts += 1
                    c.streak += 1
                    log.warning("restarted %s (pid %d, restart %d)", c.id, c.proc.pid, c.restarts)

    def _watch(self) -> None:
        while not self._stopping.wait(0.2):
            try:
                self.supervise_once()
            except Exception:  # the watcher must outlive anything one restart does (a full disk, ...)
                log.exception("supervision failed")

    def start_control(self) -> EmbeddedStack:
        """Router, the stack's own session, liveliness token, admin queryable and supervision thread (no
        service yet; ``start`` does both)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        creds: Path | None = None
        if self.secure:
            # Fresh on every start (a resume too): nothing outlives the run but the files, and the CA key is
            # never written, so no one can issue another certificate for this router.
            creds = make_credentials(self.credentials_dir, write_ca_key=False, days=CREDENTIALS_DAYS)
        atomic_write_text(self.config_path, to_toml(self.cfg))  # every child reads it: never half a file
        self.router = EmbeddedRouter(
            self.endpoint, multicast_scouting=self.cfg.transport.multicast_scouting, credentials_dir=creds
        ).start()
        self.session = open_session(
            self.cfg.transport, mode="client", connect=[self.endpoint], identity=identity_for_role("stack")
        )
        self._token = declare_alive(self.session, "stack", "stack-0")
        self._admin = MessageQueryable(
            self.session, list(admin_listen_keys("stack", "stack-0")), self._on_admin, expect="admin", name="stack"
        )
        self._watcher = threading.Thread(target=self._watch, name="stack-supervisor", daemon=True)
        self._watcher.start()
        return self

    def plan(self) -> list[tuple[str, str, list[str]]]:
        """(role, id, ``adp serve`` args) of every process ``start`` spawns before the actors, in start order:
        the roles of the method's ``processes`` (the actors, also one of them, come from ``scale_actors``)."""
        out: list[tuple[str, str, list[str]]] = []
        if "dataset" in self.roles:
            out.append(
                (
                    "dataset",
                    "dataset-0",
                    ["dataset", "--data-dir", str(self.data_dir)]
                    + (["--quick"] if self.quick_dataset else [])
                    + ([] if self.build_dataset else ["--no-build"]),
                )
            )
        if "disc_trainer" in self.roles:
            out.append(
                (
                    "disc_trainer",
                    "disc-trainer-0",
                    ["discriminator", "--role", "trainer", "--checkpoint-dir", str(self.run_dir / "disc")],
                )
            )
        if "reward" in self.roles:
            out += [
                ("reward", f"reward-{j}", ["discriminator", "--role", "reward"]) for j in range(self.reward_replicas)
            ]
        out.append(
            (
                "learner",
                "learner-0",
                ["learner", "--run-dir", str(self.run_dir)] + (["--resume"] if self.resume else []),
            )
        )
        return out

    def start(self) -> EmbeddedStack:
        self.start_control()
        for role, sid, args in self.plan():
            self._spawn(role, sid, args)
        self.scale_actors(self.want_actors)
        if self.cfg.run.eval_every_steps > 0:
            self.start_evaluator()
        return self

    def start_evaluator(self) -> Child:
        """``adp eval progress --watch`` on this run at the lowest priority (``lowest_priority``); no router:
        it reads the run's checkpoints and config.toml. Stopped first, restarted like an actor if it crashes."""
        args = evaluator_args(self.run_dir, self.cfg.run.eval_every_steps)
        return self._start_child("evaluator", "evaluator-0", [*adp_argv(), *args, "--config", str(self.config_path)])

    def live_actors(self) -> list[Child]:
        """Actor processes running now and not asked to stop (crashed ones and those stopping do not count)."""
        return [c for c in self.children if c.role == "actor" and c.running and not c.stopping]

    def scale_actors(self, n: int) -> dict[str, Any]:
        """Start or stop actor processes until ``n`` are live; returns the counts before and after and the ids.

        Crashed actors waiting for their restart are retired (not restarted): the live ones are what the
        operator sees in ``adp status``, and restarting them as well would overshoot ``n``."""
        with self._lock:
            live = self.live_actors()
            before = len(live)
            retired = [c.id for c in self.children if c.role == "actor" and not c.running and not c.stopping]
            for c in self.children:
                if c.id in retired:
                    c.stopping, c.restart_at = True, None
            started, stopped = [], []
            for _ in range(max(0, n - before)):
                sid = f"actor-{self._next_actor}"
                self._next_actor += 1
                self._spawn("actor", sid, ["actor"])  # each actor derives its seed from env.seed and its id
                started.append(sid)
            for c in live[n:] if n < before else []:
                c.stopping = True
                c.proc.send_signal(signal.SIGTERM)
                stopped.append(c.id)
            self.want_actors = n
            return {
                "before": before,
                "after": before + len(started) - len(stopped),
                "started": started,
                "stopped": stopped,
                "retired": retired,
                "max": self.cfg.stack.max_actors,
            }

    def _on_admin(self, req: Message) -> tuple[str, dict[str, Any]]:
        command, args = req.body["command"], req.body.get("args") or {}  # a map: the admin schema's check
        if command == "status":
            return "status", {
                "role": "stack",
                "id": "stack-0",
                "version": 0,
                "metrics": self.metrics(),
                "time": time.time(),
            }
        if command == "scale":
            if args.get("role") != "actor":
                raise WireError(f"only 'actor' scales, not {args.get('role')!r}", "args.role")
            replicas, most = args.get("replicas"), self.cfg.stack.max_actors
            # bool is an int subclass in Python and msgpack keeps true apart from 1: refuse it explicitly
            if isinstance(replicas, bool) or not isinstance(replicas, int) or not 1 <= replicas <= most:
                raise WireError(
                    f"expected an integer from 1 to {most} (stack.max_actors), got "
                    f"{type(replicas).__name__} {replicas!r}",
                    "args.replicas",
                )
            r = self.scale_actors(replicas)
            message = f"actors: {r['before']} live -> {r['after']}"
            if r["started"]:
                message += f"; started {', '.join(r['started'])}"
            if r["stopped"]:
                message += f"; stopping {', '.join(r['stopped'])}"
            if r["retired"]:
                message += f"; not restarting crashed {', '.join(r['retired'])}"
            return "ack", {"ok": True, "message": message, "result": r}
        raise ValueError(f"command: the stack does not handle '{command}'")

    # -- watching ----------------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        """Counts per role, plus ``child/<role>/<id>/{pid,running,restarts,gave_up}`` for every child (status only:
        the stack serves no /metrics, so these keys never become Prometheus labels)."""
        with self._lock:
            out = {"children_running": float(sum(c.running for c in self.children))}
            for role in STOP_ORDER:
                out[f"{role}_running"] = float(sum(c.running for c in self.children if c.role == role))
            out["actors_wanted"] = float(self.want_actors)
            out["restarts_total"] = float(sum(c.restarts for c in self.children))
            for c in self.children:
                if c.stopping and not c.running:
                    continue  # scaled away: no longer part of the stack
                pre = f"child/{c.role}/{c.id}/"
                out |= {
                    pre + "pid": float(c.proc.pid),
                    pre + "running": float(c.running),
                    pre + "restarts": float(c.restarts),
                    pre + "gave_up": float(c.gave_up),
                }
            return out

    def by_role(self, role: str) -> list[Child]:
        return [c for c in self.children if c.role == role]

    def exited(self) -> Mapping[str, int]:
        """Ids and exit codes of children that have ended."""
        return {c.id: int(c.proc.returncode) for c in self.children if c.proc.poll() is not None}

    def learner_done(self) -> int | None:
        """The learner's exit code once it has ended (it ends when the step budget is spent), else None."""
        learners = self.by_role("learner")
        return None if not learners or learners[0].running else int(learners[0].proc.returncode)

    def end_reason(self, child: Child) -> str:
        """Why a child ended, for the run's summary: exit code or signal and the last error line of its log."""
        why = exit_reason(child.proc.poll())
        line = last_error_line(self.log_path(child.id))
        return f"{child.id} {why}" + (f" ({line})" if line else "")

    # -- stopping ----------------------------------------------------------------------------------------------
    def stop(self, grace_s: float = 60.0) -> None:
        """Stop every child (actors first, see STOP_ORDER); SIGKILL to the process group after ``grace_s`` or at
        once when ``hurry`` is set. Safe to call twice."""
        with self._lock:
            self._stopping.set()  # no restart and no new child from here on
            for c in self.children:
                c.stopping = True
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(timeout=5.0)
        for role in STOP_ORDER:
            group = [c for c in self.children if c.role == role and c.running]
            for c in group:
                c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for c in group:
                while c.proc.poll() is None and time.monotonic() < deadline and not self.hurry.is_set():
                    try:
                        c.proc.wait(timeout=0.2)
                    except subprocess.TimeoutExpired:
                        pass
                if c.proc.poll() is None:
                    log.warning(
                        "%s did not stop%s: killing its process group",
                        c.id,
                        " (hurried)" if self.hurry.is_set() else f" in {grace_s:.0f} s",
                    )
                    try:  # start_new_session=True: pgid == pid, so this also ends its own children (solvers)
                        os.killpg(c.proc.pid, signal.SIGKILL)
                    except ProcessLookupError:  # the group is already gone
                        pass
                    c.proc.wait()
        for c in self.children:
            c.log_file.close()
        for close in (
            getattr(self._admin, "close", None),
            getattr(self._token, "undeclare", None),
            getattr(self.session, "close", None),
        ):
            if close is not None:
                try:
                    close()
                except Exception:
                    log.debug("close failed", exc_info=True)
        if self.router is not None:
            self.router.close()
            self.router = None

    def __enter__(self) -> EmbeddedStack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
