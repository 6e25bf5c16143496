"""The ``adp`` command line: one typer app, one sub-app per area (each in its own module)."""

from __future__ import annotations

import typer

from cli import (
    admin_cmd,
    amp_cmd,
    certs_cmd,
    config_cmd,
    dataset_cmd,
    docs_cmd,
    eval_cmd,
    experiment_cmd,
    export_cmd,
    play_cmd,
    serve_cmd,
    up_cmd,
)

app = typer.Typer(
    name="adp",
    help="Adversarial Dynamics Priors: datasets, services, training, evaluation and administration.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(config_cmd.app, name="config")
app.add_typer(serve_cmd.app, name="serve")
app.add_typer(certs_cmd.app, name="certs")
admin_cmd.register(app)
up_cmd.register(app)
app.add_typer(dataset_cmd.app, name="dataset")
app.add_typer(amp_cmd.app, name="dataset-kin")
app.add_typer(eval_cmd.app, name="eval")
app.add_typer(experiment_cmd.app, name="experiment")
play_cmd.register(app)
export_cmd.register(app)
docs_cmd.register(app)

if __name__ == "__main__":  # pragma: no cover
    app()
