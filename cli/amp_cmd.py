"""``adp dataset-kin``: the AMP baseline's kinematic reference windows (whole-body IK of the SRBD trajectories)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config
from common.prior.features import AMP_WINDOW

app = typer.Typer(help="Build and inspect the AMP kinematic reference windows of a dataset.", no_args_is_help=True)


@app.command("build")
def build(
    dataset_dir: Path = typer.Argument(..., help="dataset directory (from `adp dataset build`)"),
    window: int = typer.Option(
        0, "--window", "-K", help=f"window length K (0: {AMP_WINDOW}, AMP's (s_t, s_t+1) transitions)"
    ),
    max_residual: float = typer.Option(0.02, "--max-residual", help="worst CoM / foot IK error kept, m"),
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """IK every trajectory, write kinematic_windows.npz + kinematic_windows.json into DATASET_DIR."""
    import json

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from common.reference.kinematic_windows import META_FILE, build_kinematic_windows

    cfg = resolve_config(config, set_)
    manifest_path = dataset_dir / "manifest.json"
    if not manifest_path.is_file():
        typer.secho(f"no dataset at '{dataset_dir}' (manifest.json missing)", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    n = len(json.loads(manifest_path.read_text())["trajectories"])
    console = Console()
    with Progress(
        TextColumn("[bold]IK"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.description}"),
        console=console,
    ) as progress:
        task = progress.add_task("", total=n)

        def on_done(name: str, ok: bool, s: dict[str, float]) -> None:
            if not ok:
                progress.console.print(
                    f"[red]LEFT OUT[/red] {name}: CoM {1e3 * s['com_err_max']:.1f} mm, "
                    f"foot {1e3 * s['foot_err_max']:.1f} mm"
                )
            progress.update(task, advance=1, description=name)

        path = build_kinematic_windows(
            dataset_dir, K=window or None, robot=cfg.robot, max_residual=max_residual, on_done=on_done
        )
    meta = json.loads((dataset_dir / META_FILE).read_text())
    r = meta["residuals"]
    console.print(
        f"kinematic windows -> {path}: {meta['n_windows']} windows of {meta['window_dim']} dims (K="
        f"{meta['K']}), dataset {meta['dataset_id']}, {len(meta['failed'])} left out, "
        f"{meta['build_time_s']:.1f} s; IK CoM max {1e3 * r['com_err_max']:.1f} mm, foot max "
        f"{1e3 * r['foot_err_max']:.1f} mm"
    )


@app.command("inspect")
def inspect(dataset_dir: Path = typer.Argument(..., help="dataset directory")) -> None:
    """Per-trajectory IK residuals and the CoM height the G1 tracked."""
    from rich.console import Console
    from rich.table import Table

    from common.reference.kinematic_windows import load_kinematic_windows

    try:
        windows, _, meta = load_kinematic_windows(dataset_dir)
    except (FileNotFoundError, ValueError) as e:
        typer.secho(str(e), fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from e
    table = Table(
        title=f"kinematic windows of {meta['dataset_id']}  K={meta['K']}  dim={windows.shape[1]}  "
        f"windows={len(windows)}"
    )
    for col in (
        "trajectory",
        "mode",
        "windows",
        "h_G1 m",
        "CoM max mm",
        "foot max mm",
        "foot rot max mrad",
        "pelvis rot max mrad",
        "kept",
    ):
        table.add_column(col)
    rows = [(t, "yes") for t in meta["trajectories"]] + [(t, "[red]no[/red]") for t in meta["failed"]]
    for t, kept in rows:
        table.add_row(
            t["name"],
            t["mode"],
            str(t.get("n_windows", 0)),
            f"{t['robot_com_height']:.3f}",
            f"{1e3 * t['com_err_max']:.1f}",
            f"{1e3 * t['foot_err_max']:.1f}",
            f"{1e3 * t['foot_rot_err_max']:.1f}",
            f"{1e3 * t['pelvis_rot_err_max']:.1f}",
            kept,
        )
    Console().print(table)
