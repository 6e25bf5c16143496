"""``adp export``: a checkpoint's policy as one ONNX graph (normaliser, actor mean, action scale, default pose ->
joint targets) with a JSON sidecar describing joints, gains, timing and the observation layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export(
        checkpoint: Annotated[Path, typer.Argument(help="learner checkpoint (ckpt_*.pt)")],
        onnx: Annotated[Path, typer.Option("--onnx", help="output .onnx (the sidecar goes beside it as .json)")],
        config: ConfigOpt = None,
        set_: SetOpt = None,
    ) -> None:
        """Write the deployable policy: ONNX graph + JSON sidecar (also embedded as ONNX metadata)."""
        if not checkpoint.is_file():
            typer.secho(f"checkpoint '{checkpoint}' does not exist", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
        if onnx.suffix.lower() != ".onnx":
            typer.secho(f"--onnx '{onnx}': the file name must end in .onnx", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
        from services.export.core import ExportError, export_onnx

        cfg = resolve_config(config, set_)
        try:
            out, side, desc = export_onnx(str(checkpoint), cfg, onnx)
        except ExportError as e:
            typer.secho(str(e), fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from e
        typer.echo(
            f"wrote {out} (obs {desc['observation']['dim']} -> joint_targets 29, action "
            f"{len(desc['active_joints'])}) and {side}"
        )
