"""Options shared by every ``adp`` command: the config file and ``--set`` overrides."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from common.config import Config, ConfigError, load_config

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="TOML config file (default: $ADP_CONFIG)")]
SetOpt = Annotated[
    list[str] | None, typer.Option("--set", "-s", help="override a config key: section.key=value (repeatable)")
]


def resolve_config(config: Path | None, overrides: list[str] | None, *, stored: bool = False) -> Config:
    """Load the effective config or exit with a message that names the bad key (``stored``: ``load_config``'s)."""
    if config is None and os.environ.get("ADP_CONFIG"):
        config = Path(os.environ["ADP_CONFIG"])  # how compose hands every container the same file
    try:
        return load_config(config, overrides or [], stored=stored)
    except ConfigError as e:
        typer.secho(f"config error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from e


def run_dir_config(run_dir: Path, overrides: list[str] | None) -> Config:
    """The config a run directory holds (what ``--resume`` continues with, what its evaluation reads): its
    ``config.toml`` read as a stored config (a key it predates takes the value it ran with,
    ``common.config.STORED_BEFORE_KEY``), then ``overrides``."""
    return resolve_config(run_dir / "config.toml", overrides, stored=True)
