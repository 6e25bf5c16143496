"""``adp certs``: make the credentials of a deployment (a CA and one certificate per role) for mutual TLS."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Make the TLS credentials of a deployment (mutual TLS + access control).", no_args_is_help=True)

HostOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--host",
        help="name or IP clients use to reach the router (repeatable; localhost and "
        "127.0.0.1 always, plus 'router' for compose)",
    ),
]
DaysOpt = Annotated[int, typer.Option("--days", help="validity of the certificates in days")]


def _hosts(extra: list[str] | None) -> list[str]:
    out = ["localhost", "127.0.0.1", "router"]
    for h in extra or []:
        if h not in out:
            out.append(h)
    return out


@app.command("init")
def init(
    directory: Annotated[Path, typer.Argument(help="where to write ca.pem, ca.key and <identity>.pem/.key")],
    host: HostOpt = None,
    days: DaysOpt = 365,
    force: Annotated[bool, typer.Option("--force", help="replace an existing CA (every certificate changes)")] = False,
) -> None:
    """A new CA and one certificate per identity: router, admin, monitor, dataset, actor, learner, disc_trainer,
    reward."""
    from common.wire.security import IDENTITIES, make_credentials

    if (directory / "ca.pem").exists() and not force:
        typer.secho(
            f"{directory} already holds a CA (ca.pem); pass --force to replace it and every certificate",
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(2)
    hosts = _hosts(host)
    make_credentials(directory, hosts=hosts, days=days)
    typer.echo(
        f"wrote {directory}: ca.pem, ca.key (keep it offline; only `adp certs issue` needs it) and "
        f"{', '.join(f'{i}.pem/.key' for i in IDENTITIES)}; router names: {', '.join(hosts)}"
    )
    typer.echo("each host gets ca.pem and the .pem/.key of the roles it runs (docs/operations.md)")


@app.command("issue")
def issue(
    directory: Annotated[Path, typer.Argument(help="a directory made by `adp certs init` (with ca.key)")],
    identity: Annotated[
        str,
        typer.Argument(
            help="router, admin, monitor, dataset, actor, learner, disc_trainer, "
            "reward, or relay (a router's certificate for a link to another "
            "router)"
        ),
    ],
    host: HostOpt = None,
    days: DaysOpt = 365,
) -> None:
    """Re-issue one identity's certificate with the existing CA (e.g. a router reachable under new names)."""
    from common.wire.security import IDENTITIES, RELAY, issue_certificate

    if identity not in (*IDENTITIES, RELAY):
        typer.secho(
            f"unknown identity {identity!r}: one of {', '.join((*IDENTITIES, RELAY))}", fg=typer.colors.RED, err=True
        )
        raise typer.Exit(2)
    if not (directory / "ca.key").is_file():
        typer.secho(f"{directory / 'ca.key'} not found: issuing needs the CA key", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    creds = issue_certificate(directory, identity, hosts=_hosts(host), days=days)
    typer.echo(f"wrote {creds.cert} and {creds.key}")
