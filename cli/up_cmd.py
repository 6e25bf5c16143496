"""``adp up``: the whole system on one machine (embedded router + every service as a process) with live progress."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config, run_dir_config
from common import methods


def auto_actors(cores: int | None, method: str, max_actors: int) -> int:
    """``--actors auto``: the cores left after the learner (one) and, for methods with a discriminator
    (common/methods.py: adp, amp), one for the D trainer and its reward replicas; at least 1, at most
    ``stack.max_actors``.

    Each actor steps its MuJoCo envs on one core; the learner and D keep a core each to feed their device (on
    a GPU) or to compute (on the CPU). The dataset service is idle once it has served the reference set, so it
    gets none. 2 cores: 1 actor (ADP) or 1 (vanilla: 2 - 1); 16 cores: 14 (ADP) or 15 (vanilla)."""
    reserved = 1 + (1 if methods.spec(method).has_discriminator else 0)
    return max(1, min(int(max_actors), int(cores or 1) - reserved))


def auto_nthread(cores: int | None, actors: int) -> int:
    """``env.nthread = -1`` under ``adp up``: the mujoco.rollout threads of each actor, min(2, cores // actors),
    at least 1. A lone actor on 2 cores steps its physics on both, on the time the learner and D leave the second
    core idle (measured: +30 % env steps/s at equal steps, same seed, docs/actor.md); 14 actors on 16 cores: 1."""
    return max(1, min(2, int(cores or 1) // max(1, int(actors))))


def parse_actors(value: str | None, *, method: str, max_actors: int, cores: int | None = None) -> int:
    """The ``--actors`` option: 'auto' (default) or an integer >= 1; ValueError names the option otherwise."""
    text = "auto" if value is None else str(value).strip().lower()
    if text == "auto":
        return auto_actors(os.cpu_count() if cores is None else cores, method, max_actors)
    try:
        n = int(text)
    except ValueError:
        raise ValueError(f"--actors: expected 'auto' or an integer >= 1, got {value!r}") from None
    if n < 1:
        raise ValueError(f"--actors: expected 'auto' or an integer >= 1, got {n}")
    return n


def _status(session: Any, role: str, timeout: float = 2.0) -> dict[str, Any] | None:
    from common.wire.transport import TransportError, admin_key, query_all

    try:
        replies = query_all(session, admin_key(role), "admin", {"command": "status"}, timeout=timeout, expect="status")
    except (TransportError, ValueError):  # no answer, an error reply, or a malformed one (WireError): poll again
        return None
    return replies[0].body if replies else None


class RunRate:
    """The ETA of this ``adp up`` from its own pace: env steps since the first learner report it saw, over the time
    since. A resumed run's earlier steps are not this process's work, so ``steps / elapsed`` would read them as
    speed (an ETA of seconds after a resume at 10M)."""

    def __init__(self) -> None:
        self.first: tuple[float, float] | None = None

    def eta_s(self, steps: float, total_steps: int, now: float | None = None) -> float:
        """Seconds to ``total_steps`` at the pace so far (nan until a second report shows progress)."""
        now = time.time() if now is None else now
        if not steps > 0:
            return float("nan")
        if self.first is None:
            self.first = (now, steps)
            return float("nan")
        t0, s0 = self.first
        pace = (steps - s0) / (now - t0) if now > t0 else 0.0
        return max(total_steps - steps, 0.0) / pace if pace > 0 else float("nan")


def duration_text(seconds: float) -> str:
    """'45 s', '12 min', '3.2 h' ('-' when unknown)."""
    if not math.isfinite(seconds):
        return "-"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _progress_table(
    learner: dict[str, Any] | None,
    disc: dict[str, Any] | None,
    stack: dict[str, float],
    total_steps: int,
    started: float,
    pace: RunRate,
) -> Any:
    from rich.table import Table

    m = learner["metrics"] if learner else {}
    steps = float(m.get("env_steps_total", 0.0))
    rate = float(m.get("perf_env_steps_per_s", 0.0))
    elapsed = time.time() - started
    eta = pace.eta_s(steps, total_steps)
    t = Table(title="adp up", show_header=False, expand=False)
    t.add_column("what")
    t.add_column("value")
    t.add_row(
        "iteration / policy version", f"{int(m.get('updates_total', 0))} / {learner['version'] if learner else '-'}"
    )
    t.add_row("env steps", f"{int(steps):,} / {total_steps:,} ({100 * steps / max(total_steps, 1):.1f} %)")
    t.add_row("env steps/s (last iteration)", f"{rate:,.0f}")
    t.add_row(
        "episode return / length",
        f"{m.get('episode_return', float('nan')):.3f} / {m.get('episode_length', float('nan')):.1f}",
    )
    rewards = {k: v for k, v in m.items() if k.startswith("reward_")}
    for k in sorted(rewards)[:10]:
        t.add_row(k, f"{rewards[k]:+.4f}")
    if disc is not None:
        d = disc["metrics"]
        t.add_row("D loss / D version", f"{d.get('loss', float('nan')):.4f} / {disc['version']}")
        t.add_row(
            "D(ref) / D(policy) / accuracy",
            f"{d.get('d_ref_mean', float('nan')):+.3f} / {d.get('d_policy_mean', float('nan')):+.3f} / "
            f"{d.get('accuracy', float('nan')):.3f}",
        )
        t.add_row("ADP reward (mean r_D)", f"{m.get('reward_r_D', d.get('reward_policy_mean', float('nan'))):.4f}")
    if text := _curriculum_text(m):
        t.add_row("curricula", text.removeprefix(" | "))
    t.add_row("processes (actors)", f"{int(stack.get('children_running', 0))} ({int(stack.get('actor_running', 0))})")
    t.add_row("elapsed / ETA", f"{duration_text(elapsed)} / {duration_text(eta)}")
    return t


def _progress_line(
    learner: dict[str, Any] | None,
    disc: dict[str, Any] | None,
    total_steps: int,
    started: float,
    pace: RunRate | None = None,
) -> str:
    m = learner["metrics"] if learner else {}
    d = disc["metrics"] if disc else {}
    steps = float(m.get("env_steps_total", 0.0))
    eta = pace.eta_s(steps, total_steps) if pace is not None else float("nan")
    return (
        f"[{time.time() - started:6.0f} s] version {learner['version'] if learner else '-'} "
        f"steps {int(steps):,}/{total_steps:,} ({float(m.get('perf_env_steps_per_s', 0.0)):,.0f}/s"
        + (f", ETA {duration_text(eta)}) " if math.isfinite(eta) else ") ")
        + f"return {m.get('episode_return', float('nan')):.2f} len {m.get('episode_length', float('nan')):.0f} "
        f"r_G {m.get('reward_r_G', float('nan')):.3f} r_D {m.get('reward_r_D', float('nan')):.3f} "
        f"D loss {d.get('loss', float('nan')):.3f}" + _curriculum_text(m)
    )


def _curriculum_text(m: Mapping[str, Any]) -> str:
    """Where the curricula stand, from the learner's status metrics ('' before any chunk reported them):
    survival s, the DR / noise / delay level, the push level (success mode), the command modes open."""
    parts = []
    for key, label, fmt in (
        ("episode_survival_s", "surv", "{:.1f} s"),
        ("episode_curriculum_level", "level", "{:.2f}"),
        ("episode_push_level", "push level", "{:.2f}"),
        ("episode_command_modes", "modes", "{:.0f}"),
    ):
        v = m.get(key)
        if isinstance(v, int | float) and math.isfinite(v):
            parts.append(f"{label} {fmt.format(v)}")
    return (" | " + " ".join(parts)) if parts else ""


class _StopSignals:
    """SIGINT, SIGTERM and SIGHUP all stop ``adp up`` the way Ctrl-C does (every child stopped in order; the
    default SIGTERM / SIGHUP action would end this process and orphan the children, which run in their own
    sessions). A second signal while stopping kills the children at once instead of waiting out the grace."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, stack: Any) -> None:
        self.stack, self.received = stack, ""
        self._stopping = False
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        if self._stopping or self.received:
            self.stack.hurry.set()
            return
        self.received = name
        raise KeyboardInterrupt(name)

    def __enter__(self) -> _StopSignals:
        for s in self.SIGNALS:
            self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        pass  # handlers stay until the children are stopped (during_stop restores them)

    @contextmanager
    def during_stop(self) -> Iterator[None]:
        self._stopping = True
        try:
            yield
        finally:
            for s, old in self._old.items():
                signal.signal(s, old)


def _restarts_text(stack: Any) -> str:
    done = [
        f"{c.id} x{c.restarts}" + (" (left down)" if c.gave_up else "")
        for c in stack.children
        if c.restarts or c.gave_up
    ]
    return ", ".join(done) if done else "none"


def register(app: typer.Typer) -> None:
    @app.command("up")
    def up(
        actors: Annotated[
            str | None,
            typer.Option(
                "--actors",
                help="actor processes: N or 'auto' (default: the cores left after the learner and the discriminator)",
            ),
        ] = None,
        total_steps: Annotated[int | None, typer.Option("--total-steps", help="env steps budget")] = None,
        resume: Annotated[Path | None, typer.Option("--resume", help="continue the run in RUN_DIR")] = None,
        method: Annotated[
            str | None,
            typer.Option(
                "--method", help=f"{' | '.join(methods.NAMES)} (default: config; what each runs: docs/architecture.md)"
            ),
        ] = None,
        reward_replicas: Annotated[int, typer.Option("--reward-replicas", help="discriminator reward replicas")] = 1,
        data_dir: Annotated[Path, typer.Option("--data-dir", help="dataset cache")] = Path("datasets"),
        quick_dataset: Annotated[bool, typer.Option("--quick-dataset", help="use the quick dataset")] = False,
        no_dataset_build: Annotated[
            bool,
            typer.Option(
                "--no-dataset-build", help="serve the prebuilt dataset under --data-dir only; never build one"
            ),
        ] = False,
        port: Annotated[int | None, typer.Option("--port", help="router port (default: from config / free)")] = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
    ) -> None:
        """Run the whole system on this machine until the step budget is spent; writes a run directory."""
        import logging

        from rich.console import Console
        from rich.live import Live

        from common.wire.transport import free_port, open_session
        from services.stack.report import finalise_run
        from services.stack.supervisor import EmbeddedStack

        logging.basicConfig(level=logging.WARNING)
        console = Console()
        overrides = list(set_ or [])
        if resume is not None:
            if not (resume / "config.toml").is_file():
                console.print(f"[red]--resume: {resume} has no config.toml; not a run directory[/red]")
                raise typer.Exit(2)
        if total_steps is not None:
            overrides.append(f"run.total_steps={total_steps}")
        if method is not None:
            overrides.append(f'ppo.method="{method}"')
        endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        full = [*overrides, f'transport.connect=["{endpoint}"]']
        # a resumed run keeps what it ran with: a key its config.toml predates takes the value from then
        cfg = run_dir_config(resume, full) if resume is not None else resolve_config(config, full)
        run_dir = resume or Path(cfg.run.out_dir) / f"{datetime.now():%Y%m%d-%H%M%S}-{cfg.ppo.method}"
        try:
            n_actors = parse_actors(actors, method=cfg.ppo.method, max_actors=cfg.stack.max_actors)
            from common.devices import (
                resolve_device,  # 'cuda' without a GPU: say so before any process starts
            )

            for key, device in (
                ("ppo.device", cfg.ppo.device),
                ("discriminator.device", cfg.discriminator.device),
                ("env.device", cfg.env.device),
            ):
                resolve_device(device, key)
        except ValueError as e:
            console.print(f"[red]{e}[/red]")
            raise typer.Exit(2) from None
        if cfg.env.nthread == -1:  # auto: fixed into the run's config.toml, so a resumed run keeps it
            env_cfg = dataclasses.replace(cfg.env, nthread=auto_nthread(os.cpu_count(), n_actors))
            cfg = dataclasses.replace(cfg, env=env_cfg)
        stack = EmbeddedStack(
            cfg,
            run_dir,
            endpoint=endpoint,
            actors=n_actors,
            reward_replicas=reward_replicas,
            data_dir=data_dir,
            quick_dataset=quick_dataset,
            resume=resume is not None,
            build_dataset=not no_dataset_build,
        )
        per_update = f"{cfg.ppo.chunks_per_update}" if cfg.ppo.chunks_per_update > 0 else "auto = one per live actor"
        console.print(
            f"[bold]adp up[/bold]: method {cfg.ppo.method}, {n_actors} actor(s) "
            f"(chunks per update: {per_update}; devices: learner {cfg.ppo.device}, D "
            f"{cfg.discriminator.device}, actors {cfg.env.device}), "
            f"{cfg.run.total_steps:,} env steps, router {stack.endpoint} (mutual TLS), run dir {run_dir}\n"
            f"admin commands: adp status --config {stack.config_path}"
        )
        started = time.time()
        interrupted: str | None = None  # the signal that stopped the run
        rc: int | None = None
        ended = ""
        signals = _StopSignals(stack)
        session = None
        try:
            with signals:
                stack.start()
                session = open_session(stack.cfg.transport, mode="client", connect=[stack.endpoint], identity="admin")
                # A terminal gets a live table; a log (CI, nohup) gets one progress line every 10 s.
                with Live(
                    console=console, refresh_per_second=1, transient=False, auto_refresh=console.is_terminal
                ) as live:
                    last_line = 0.0
                    pace = RunRate()
                    while (rc := stack.learner_done()) is None:
                        learner = _status(session, "learner")
                        disc = _status(session, "disc_trainer") if "disc_trainer" in stack.roles else None
                        if console.is_terminal:
                            live.update(
                                _progress_table(learner, disc, stack.metrics(), cfg.run.total_steps, started, pace)
                            )
                        elif time.time() - last_line > 10.0:
                            last_line = time.time()
                            line = _progress_line(learner, disc, cfg.run.total_steps, started, pace)
                            console.print(line, soft_wrap=True)
                        dead = [c for c in stack.children if c.role in ("dataset", "disc_trainer") and not c.running]
                        if dead:
                            ended = "; ".join(stack.end_reason(c) for c in dead)
                            console.print(f"[red]{ended}; see {run_dir / 'logs'}[/red]")
                            rc = 1
                            break
                        time.sleep(1.0)
                    else:
                        (learner_child,) = stack.by_role("learner")
                        ended = (
                            "learner finished: step budget spent (exit 0)"
                            if rc == 0
                            else f"learner died: {stack.end_reason(learner_child)}"
                        )
        except KeyboardInterrupt:
            interrupted = signals.received or "SIGINT"
            ended = f"interrupted ({interrupted})"
            console.print(f"[yellow]{interrupted}: stopping every process (the learner writes a checkpoint)[/yellow]")
        finally:
            with signals.during_stop():
                if session is not None:
                    session.close()
                stack.stop()
        paths = finalise_run(
            run_dir,
            extra={"method": cfg.ppo.method, "actors": n_actors, "ended": ended, "restarts": _restarts_text(stack)},
        )
        console.print(f"run directory: [bold]{run_dir}[/bold]")
        for name, p in paths.items():
            console.print(f"  {name}: {p}")
        if interrupted:
            console.print(f"resume with: adp up --resume {run_dir}")
        elif rc not in (0, None):
            console.print(f"[red]{ended}; see {run_dir / 'logs'}[/red]")
            raise typer.Exit(1)
