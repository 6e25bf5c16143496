"""Operator commands over the router: ``adp status``, ``pause``, ``resume``, ``checkpoint``, ``scale``.

Each opens a short-lived zenoh client session, asks the services through their admin queryables and exits
non-zero with a clear message when no router is reachable or no service of the asked role is alive.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config
from common.config import Config

ConnectOpt = Annotated[list[str] | None, typer.Option("--connect", help="zenoh router endpoint(s)")]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="seconds to wait for replies")]

# Metrics worth a column in `adp status`, first match per service wins.
THROUGHPUT_KEYS = ("env_steps_per_second", "perf_env_steps_per_s", "windows_per_second", "queries_per_second")


def mean_policy_lag(metrics: dict[str, float]) -> float | None:
    """Mean lag of the chunks in the last update, from the learner's ``policy_lag_<n>`` histogram."""
    counts = {
        int(k.rsplit("_", 1)[1]): v
        for k, v in metrics.items()
        if k.startswith("policy_lag_") and k.rsplit("_", 1)[1].isdigit()
    }
    total = sum(counts.values())
    return sum(lag * n for lag, n in counts.items()) / total if total else None


EXIT_NO_ROUTER, EXIT_NO_SERVICE, EXIT_FAILED = 3, 4, 5


def _fail(message: str, code: int) -> typer.Exit:
    typer.secho(message, fg=typer.colors.RED, err=True)
    return typer.Exit(code)


@contextmanager
def admin_session(cfg: Config, connect: list[str] | None) -> Iterator[Any]:
    from common.wire.transport import TransportError, open_session

    try:
        # with transport.credentials_dir set, the operator's certificate (admin.pem / admin.key) is presented
        session = open_session(cfg.transport, mode="client", connect=connect, identity="admin")
    except TransportError as e:
        raise _fail(
            f"no zenoh router reachable at {connect or list(cfg.transport.connect)}: {e}", EXIT_NO_ROUTER
        ) from e
    try:
        yield session
    finally:
        session.close()


def stack_children(metrics: dict[str, float]) -> dict[tuple[str, str], dict[str, float]]:
    """The ``child/<role>/<id>/<what>`` keys of an ``adp up`` stack's status, by (role, id)."""
    out: dict[tuple[str, str], dict[str, float]] = {}
    for k, v in metrics.items():
        parts = k.split("/")
        if len(parts) == 4 and parts[0] == "child":
            out.setdefault((parts[1], parts[2]), {})[parts[3]] = v
    return out


def collect_status(session: Any, timeout: float) -> list[dict[str, Any]]:
    """One row per live service: liveliness joined with its status reply (a service alive but silent shows).

    Under ``adp up`` the stack's status adds each child's restart count, and a row for a child that is down
    (crashed and waiting for its restart, or left down after too many restarts in a row)."""
    from common.wire.transport import admin_key, list_alive, query_all

    alive = list_alive(session, timeout=timeout)
    # a service that answered with an error or a malformed reply: its row (from liveliness) shows it alive but not
    # answered; the reply itself is logged by query_all
    bad: list[Any] = []
    replies = {
        (m.body["role"], m.body["id"]): m.body
        for m in query_all(
            session, admin_key(), "admin", {"command": "status"}, timeout=timeout, expect="status", errors=bad
        )
    }
    children: dict[tuple[str, str], dict[str, float]] = {}
    for (role, _sid), reply in replies.items():
        if role == "stack":
            children |= stack_children(reply["metrics"])
    rows = []
    for role, sid in sorted(set(alive) | set(replies) | set(children)):
        body = replies.get((role, sid))
        metrics = body["metrics"] if body else {}
        child = children.get((role, sid))
        rows.append(
            {
                "role": role,
                "id": sid,
                "alive": (role, sid) in alive,
                "answered": body is not None,
                "version": body["version"] if body else None,
                "throughput": next((metrics[k] for k in THROUGHPUT_KEYS if k in metrics), None),
                "policy_lag": mean_policy_lag(metrics),
                "restarts": int(child["restarts"]) if child else None,
                "process": None
                if child is None
                else (
                    "left down" if child.get("gave_up") else "running" if child.get("running") else "down, restarting"
                ),
                "metrics": metrics,
            }
        )
    return rows


def register(app: typer.Typer) -> None:
    """Add the admin commands to the top-level ``adp`` app."""

    @app.command("status")
    def status(
        config: ConfigOpt = None,
        set_: SetOpt = None,
        connect: ConnectOpt = None,
        timeout: TimeoutOpt = 3.0,
        as_json: bool = typer.Option(False, "--json"),
    ) -> None:
        """List live services (liveliness) with their role, version, throughput and policy lag."""
        cfg = resolve_config(config, set_)
        with admin_session(cfg, connect) as session:
            rows = collect_status(session, timeout)
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
        else:
            from rich.console import Console
            from rich.table import Table

            table = Table(title=f"ADP services ({len(rows)})")
            for col in ("role", "id", "version", "throughput /s", "policy lag", "restarts", "state"):
                table.add_column(col)
            for r in rows:
                state = "ok" if r["answered"] else "alive, no status reply" if r["alive"] else f"process {r['process']}"
                fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
                table.add_row(
                    r["role"],
                    r["id"],
                    str(r["version"]),
                    fmt(r["throughput"]),
                    fmt(r["policy_lag"]),
                    "-" if r["restarts"] is None else str(r["restarts"]),
                    state,
                )
            Console().print(table)
        if not rows:
            raise _fail("no ADP service is alive on this router", EXIT_NO_SERVICE)

    def _command(
        cfg: Config, connect: list[str] | None, role: str, command: str, args: dict[str, Any], timeout: float
    ) -> list[dict[str, Any]]:
        from common.wire.transport import RemoteError, admin_key, list_alive, query_all

        with admin_session(cfg, connect) as session:
            if not list_alive(session, role, timeout=timeout):
                raise _fail(f"no '{role}' service is alive on this router", EXIT_NO_SERVICE)
            try:
                acks = query_all(
                    session, admin_key(role), "admin", {"command": command, "args": args}, timeout=timeout, expect="ack"
                )
            except RemoteError as e:
                where = f" ({e.field})" if e.field and e.field not in e.remote_message else ""
                raise _fail(f"{command} refused by {role}{where}: {e.remote_message}", EXIT_FAILED) from e
        if not acks:
            raise _fail(f"no '{role}' service answered '{command}' within {timeout} s", EXIT_FAILED)
        for a in acks:
            typer.echo(a.body.get("message", "ok"))
        return [a.body.get("result") or {} for a in acks]

    @app.command("pause")
    def pause(
        config: ConfigOpt = None, set_: SetOpt = None, connect: ConnectOpt = None, timeout: TimeoutOpt = 10.0
    ) -> None:
        """Pause training: the learner stops updating (actors keep their current policy)."""
        _command(resolve_config(config, set_), connect, "learner", "pause", {}, timeout)

    @app.command("resume")
    def resume(
        config: ConfigOpt = None, set_: SetOpt = None, connect: ConnectOpt = None, timeout: TimeoutOpt = 10.0
    ) -> None:
        """Resume training after ``adp pause``."""
        _command(resolve_config(config, set_), connect, "learner", "resume", {}, timeout)

    @app.command("scale")
    def scale(
        role: Annotated[str, typer.Argument(help="only 'actor' is scaled this way")],
        replicas: Annotated[int, typer.Argument(help="number of actor processes wanted")],
        config: ConfigOpt = None,
        set_: SetOpt = None,
        connect: ConnectOpt = None,
        timeout: TimeoutOpt = 30.0,
    ) -> None:
        """Scale the actors of the embedded stack (`adp up`) to 1..stack.max_actors live processes; prints the
        counts before and after. Under compose use `docker compose up --scale`."""
        if role != "actor":
            raise _fail(f"scale: only 'actor' can be scaled here, not {role!r}", 2)
        if replicas < 1:
            raise _fail("scale: replicas must be a positive integer (the stack refuses more than stack.max_actors)", 2)
        _command(resolve_config(config, set_), connect, "stack", "scale", {"role": role, "replicas": replicas}, timeout)

    checkpoint = typer.Typer(help="Save or list learner checkpoints.", no_args_is_help=True)
    app.add_typer(checkpoint, name="checkpoint")

    @checkpoint.command("save")
    def checkpoint_save(
        config: ConfigOpt = None, set_: SetOpt = None, connect: ConnectOpt = None, timeout: TimeoutOpt = 60.0
    ) -> None:
        """Ask the learner to write a checkpoint now; prints its path."""
        for r in _command(resolve_config(config, set_), connect, "learner", "checkpoint", {"action": "save"}, timeout):
            typer.echo(r.get("path", ""))

    @checkpoint.command("list")
    def checkpoint_list(
        run_dir: Annotated[Path | None, typer.Option("--run-dir", help="read a run directory instead")] = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
        connect: ConnectOpt = None,
        timeout: TimeoutOpt = 10.0,
    ) -> None:
        """List checkpoints (newest last) of the running learner, or of --run-dir without a router."""
        if run_dir is not None:
            from common.store.checkpoint import list_checkpoints

            ckpt_dir = run_dir / "checkpoints" if (run_dir / "checkpoints").is_dir() else run_dir
            paths = [str(p) for p in list_checkpoints(ckpt_dir)]
        else:
            results = _command(
                resolve_config(config, set_), connect, "learner", "checkpoint", {"action": "list"}, timeout
            )
            paths = [p for r in results for p in r.get("paths", [])]
        for p in paths:
            typer.echo(p)
        if not paths:
            raise _fail("no checkpoints", EXIT_FAILED)
