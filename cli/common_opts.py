"""Options shared by every ``adp`` command: the config file and ``--set`` overrides."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from common.config import Config, ConfigError, load_config

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="TOML config file")]
SetOpt = Annotated[
    list[str] | None, typer.Option("--set", "-s", help="override a config key: section.key=value (repeatable)")
]


def resolve_config(config: Path | None, overrides: list[str] | None) -> Config:
    """Load the effective config or exit with a message that names the bad key."""
    try:
        return load_config(config, overrides or [])
    except ConfigError as e:
        typer.secho(f"config error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from e
