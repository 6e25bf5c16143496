"""The embedded stack of ``adp up``: an in-process zenoh router and every service as its own process.

Processes are ``adp serve <role>`` children with deterministic ids and one log file each under
``<run_dir>/logs``. The stack holds a liveliness token (role ``stack``) and answers ``adp scale actor N`` on its
admin key. Stopping sends SIGTERM to actors first (they stop producing), then the learner (it writes a final
checkpoint), then the discriminator and the dataset; what is still alive after a grace period is killed.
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

from common.atomic import atomic_write_text
from common.config import Config, to_toml
from common.security import identity_for_role, make_credentials
from common.transport import EmbeddedRouter, MessageQueryable, admin_listen_keys, declare_alive, open_session
from common.wire import Message, WireError

log = logging.getLogger(__name__)

# Stop order: producers first, the learner before its inputs disappear so its last checkpoint is complete.
STOP_ORDER = ("actor", "learner", "reward", "disc_trainer", "dataset")
CREDENTIALS_DAYS = 30  # a run's certificates; a resume makes new ones


@dataclass
class Child:
    """One service process of the stack."""

    role: str
    id: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    log_file: IO[bytes]
    started: float = field(default_factory=time.time)

    @property
    def running(self) -> bool:
        return self.proc.poll() is None


def adp_argv() -> list[str]:
    """How to run the ``adp`` CLI as a child with this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "cli.main"]


class EmbeddedStack:
    """Router + dataset + discriminator trainer + reward replicas + learner + actors, on one machine."""

    def __init__(self, cfg: Config, run_dir: Path, *, endpoint: str, actors: int, reward_replicas: int = 1,
                 data_dir: Path = Path("datasets"), quick_dataset: bool = False, resume: bool = False,
                 with_discriminator: bool = True, metrics_ports: bool = True, secure: bool = True) -> None:  # fmt: skip
        self.run_dir, self.secure = Path(run_dir), secure
        if secure:
            # mutual TLS + access control: a fresh CA and one certificate per role in <run_dir>/credentials
            # (start() writes them); every child reads their path from config.toml and presents its role's.
            scheme, rest = endpoint.split("/", 1)
            if scheme not in ("tcp", "tls"):
                raise ValueError(f"endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
            endpoint = f"tls/{rest}"
            self.credentials_dir = (self.run_dir / "credentials").resolve()
            cfg = replace(cfg, transport=replace(cfg.transport, credentials_dir=str(self.credentials_dir),
                                                 connect=(endpoint,)))  # fmt: skip
        self.cfg, self.endpoint = cfg, endpoint
        self.want_actors, self.reward_replicas = actors, reward_replicas
        self.data_dir, self.quick_dataset, self.resume = Path(data_dir), quick_dataset, resume
        self.with_discriminator, self.metrics_ports = with_discriminator, metrics_ports
        self.children: list[Child] = []
        self._next_actor = 0
        self._lock = threading.RLock()
        self.router: EmbeddedRouter | None = None
        self.session: Any = None
        self._token: Any = None
        self._admin: MessageQueryable | None = None
        self.config_path = self.run_dir / "config.toml"

    # -- processes ---------------------------------------------------------------------------------------------
    def _spawn(self, role: str, sid: str, args: Sequence[str]) -> Child:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        argv = [*adp_argv(), "serve", *args, "--connect", self.endpoint, "--id", sid, "--config",
                str(self.config_path)]  # fmt: skip
        if self.metrics_ports:
            argv += ["--metrics-port", "0"]
        log_file = open(logs / f"{sid}.log", "ab")  # noqa: SIM115 - closed in stop()
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
        proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)  # fmt: skip  # own group: Ctrl-C reaches us, not them
        child = Child(role, sid, argv, proc, log_file)
        self.children.append(child)
        log.info("started %s (pid %d)", sid, proc.pid)
        return child

    def start(self) -> EmbeddedStack:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        creds: Path | None = None
        if self.secure:
            # Fresh on every start (a resume too): nothing outlives the run but the files, and the CA key is
            # never written, so no one can issue another certificate for this router.
            creds = make_credentials(self.credentials_dir, write_ca_key=False, days=CREDENTIALS_DAYS)
        atomic_write_text(self.config_path, to_toml(self.cfg))  # every child reads it: never half a file
        self.router = EmbeddedRouter(self.endpoint, multicast_scouting=self.cfg.transport.multicast_scouting,
                                     credentials_dir=creds).start()  # fmt: skip
        self.session = open_session(self.cfg.transport, mode="client", connect=[self.endpoint],
                                    identity=identity_for_role("stack"))  # fmt: skip
        self._token = declare_alive(self.session, "stack", "stack-0")
        self._admin = MessageQueryable(self.session, list(admin_listen_keys("stack", "stack-0")), self._on_admin,
                                       expect="admin", name="stack")  # fmt: skip
        dataset_args = ["dataset", "--data-dir", str(self.data_dir)] + (["--quick"] if self.quick_dataset else [])
        self._spawn("dataset", "dataset-0", dataset_args)
        if self.with_discriminator:
            self._spawn("disc_trainer", "disc-trainer-0",
                        ["discriminator", "--role", "trainer", "--checkpoint-dir", str(self.run_dir / "disc")])
            for j in range(self.reward_replicas):
                self._spawn("reward", f"reward-{j}", ["discriminator", "--role", "reward"])
        self._spawn("learner", "learner-0",
                    ["learner", "--run-dir", str(self.run_dir)] + (["--resume"] if self.resume else []))  # fmt: skip
        self.scale_actors(self.want_actors)
        return self

    def scale_actors(self, n: int) -> dict[str, Any]:
        """Start or stop actor processes until ``n`` are running; returns the ids started and stopped."""
        with self._lock:
            running = [c for c in self.children if c.role == "actor" and c.running]
            started, stopped = [], []
            for _ in range(max(0, n - len(running))):
                sid = f"actor-{self._next_actor}"
                self._next_actor += 1
                self._spawn("actor", sid, ["actor"])  # each actor derives its seed from env.seed and its id
                started.append(sid)
            for c in running[n:] if n < len(running) else []:
                c.proc.send_signal(signal.SIGTERM)
                stopped.append(c.id)
            self.want_actors = n
            return {"started": started, "stopped": stopped, "actors": n}

    def _on_admin(self, req: Message) -> tuple[str, dict[str, Any]]:
        command, args = req.body["command"], req.body.get("args") or {}
        if not isinstance(args, Mapping):
            raise WireError(f"expected a map of arguments, got {type(args).__name__}", "args")
        if command == "status":
            return "status", {"role": "stack", "id": "stack-0", "version": 0, "metrics": self.metrics(),
                              "time": time.time()}  # fmt: skip
        if command == "scale":
            if args.get("role") != "actor":
                raise ValueError(f"args.role: only 'actor' scales, not {args.get('role')!r}")
            replicas = args.get("replicas")
            if not isinstance(replicas, int) or replicas < 0:
                raise ValueError(f"args.replicas: expected an int >= 0, got {replicas!r}")
            result = self.scale_actors(replicas)
            return "ack", {"ok": True, "message": f"actors scaled to {replicas}", "result": result}
        raise ValueError(f"command: the stack does not handle '{command}'")

    # -- watching ----------------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        with self._lock:
            out = {"children_running": float(sum(c.running for c in self.children))}
            for role in STOP_ORDER:
                out[f"{role}_running"] = float(sum(c.running for c in self.children if c.role == role))
            out["actors_wanted"] = float(self.want_actors)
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

    # -- stopping ----------------------------------------------------------------------------------------------
    def stop(self, grace_s: float = 60.0) -> None:
        for role in STOP_ORDER:
            group = [c for c in self.children if c.role == role and c.running]
            for c in group:
                c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for c in group:
                try:
                    c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop in %.0f s: killing its process group", c.id, grace_s)
                    try:  # start_new_session=True: pgid == pid, so this also ends its own children (solvers)
                        os.killpg(c.proc.pid, signal.SIGKILL)
                    except ProcessLookupError:  # the group is already gone
                        pass
                    c.proc.wait()
        for c in self.children:
            c.log_file.close()
        for close in (getattr(self._admin, "close", None), getattr(self._token, "undeclare", None),
                      getattr(self.session, "close", None)):  # fmt: skip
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
