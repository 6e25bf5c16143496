"""``adp serve <role>``: run one service in this process (what compose and ``adp up`` start)."""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config

app = typer.Typer(help="Run one ADP service in the foreground.", no_args_is_help=True)

ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", help="zenoh endpoint(s) of the router, e.g. tcp/HOST:7447")
]
MetricsPortOpt = Annotated[int | None, typer.Option("--metrics-port", help="serve /metrics on this port (0: any)")]
IdOpt = Annotated[str | None, typer.Option("--id", help="instance id (default: role-host-pid)")]

# role name on the CLI -> (module with run(cfg, rt, **options), liveliness role)
SERVICES: dict[str, tuple[str, str]] = {
    "dataset": ("services.dataset.service", "dataset"),
    "actor": ("services.actor.service", "actor"),
    "learner": ("services.learner.service", "learner"),
    "discriminator:trainer": ("services.discriminator.service", "disc_trainer"),
    "discriminator:reward": ("services.discriminator.service", "reward"),
}


def _serve(
    service: str,
    config: Path | None,
    set_: list[str] | None,
    connect: list[str] | None,
    metrics_port: int | None,
    instance_id: str | None,
    **options: Any,
) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = resolve_config(config, set_)
    module_name, role = SERVICES[service]
    module = importlib.import_module(module_name)
    from common.wire.transport import TransportError
    from services.runtime import ServiceRuntime

    try:
        rt = ServiceRuntime(
            cfg, role=role, instance_id=instance_id, metrics_port=metrics_port, connect=connect, handle_signals=True
        )
    except TransportError as e:
        typer.secho(f"cannot reach the zenoh router: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(3) from e
    try:
        module.run(cfg, rt, **options)
    finally:
        rt.close()


@app.command("dataset")
def serve_dataset(
    data_dir: Annotated[Path, typer.Option("--data-dir", help="where datasets are built and cached")] = Path(
        "datasets"
    ),
    quick: Annotated[bool, typer.Option("--quick", help="build the quick dataset if none is cached")] = False,
    no_build: Annotated[
        bool,
        typer.Option(
            "--no-build",
            help="serve a prebuilt dataset only: a missing one is an error, never built (no CasADi needed)",
        ),
    ] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    metrics_port: MetricsPortOpt = None,
    instance_id: IdOpt = None,
) -> None:
    """Serve the reference windows D_dyn (building the dataset first if none is cached, unless --no-build)."""
    _serve(
        "dataset", config, set_, connect, metrics_port, instance_id, data_dir=data_dir, quick=quick, build=not no_build
    )


@app.command("actor")
def serve_actor(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    metrics_port: MetricsPortOpt = None,
    instance_id: IdOpt = None,
) -> None:
    """Run batched G1 environments and stream rollout chunks and feature windows."""
    _serve("actor", config, set_, connect, metrics_port, instance_id)


@app.command("learner")
def serve_learner(
    run_dir: Annotated[Path, typer.Option("--run-dir", help="checkpoints, metrics and plots go here")] = Path(
        "runs/default"
    ),
    resume: Annotated[bool, typer.Option("--resume", help="continue from the newest checkpoint in run-dir")] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    metrics_port: MetricsPortOpt = None,
    instance_id: IdOpt = None,
) -> None:
    """Run PPO on incoming rollout chunks and broadcast policy weights."""
    _serve("learner", config, set_, connect, metrics_port, instance_id, run_dir=run_dir, resume=resume)


@app.command("discriminator")
def serve_discriminator(
    role: Annotated[str, typer.Option("--role", help="'trainer' (one) or 'reward' (replicas)")] = "reward",
    checkpoint_dir: Annotated[Path | None, typer.Option("--checkpoint-dir", help="trainer: save/resume D here")] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    metrics_port: MetricsPortOpt = None,
    instance_id: IdOpt = None,
) -> None:
    """Train D_phi (role trainer) or answer ADP reward queries with the newest D weights (role reward)."""
    if role not in ("trainer", "reward"):
        typer.secho(f"--role: expected 'trainer' or 'reward', got {role!r}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    options: dict[str, Any] = {"role": role}
    if role == "trainer":
        options["checkpoint_dir"] = checkpoint_dir
    _serve(f"discriminator:{role}", config, set_, connect, metrics_port, instance_id, **options)
