"""``adp config``: show the effective configuration."""

from __future__ import annotations

import json

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config
from common.config import config_to_dict, to_toml

app = typer.Typer(help="Inspect the configuration.", no_args_is_help=True)


@app.command("show")
def show(config: ConfigOpt = None, set_: SetOpt = None, as_json: bool = typer.Option(False, "--json")) -> None:
    """Print the effective config (defaults, then the TOML file, then --set overrides)."""
    cfg = resolve_config(config, set_)
    if as_json:
        typer.echo(json.dumps(config_to_dict(cfg), indent=2))
    else:
        typer.echo(to_toml(cfg))
