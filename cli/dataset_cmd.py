"""``adp dataset``: build the SRBD reference set (D_dyn), inspect it, plot it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config

app = typer.Typer(help="Build, inspect and plot the SRBD reference dataset.", no_args_is_help=True)


@app.command("build")
def build(
    out: Path = typer.Option(..., "--out", "-o", help="dataset directory to write"),
    quick: bool = typer.Option(False, "--quick", help="first command of each mode, short horizon (tests)"),
    workers: int = typer.Option(0, "--workers", help="solver processes (0: dataset.workers)"),
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Solve the mode x command grid in parallel and write npz + manifest.json (failed solves are listed)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from common.reference.dataset import build_dataset
    from common.reference.jobs import make_jobs

    cfg = resolve_config(config, set_).dataset
    console = Console()
    n = len(make_jobs(cfg, quick=quick))
    with Progress(
        TextColumn("[bold]SRBD TO"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.description}"),
        console=console,
    ) as progress:
        task = progress.add_task("", total=n)

        def on_done(name: str, ok: bool, status: dict[str, Any]) -> None:
            if not ok:
                progress.console.print(f"[red]FAILED[/red] {name}: {status.get('status')}")
            progress.update(task, advance=1, description=name)

        manifest = build_dataset(cfg, out, quick=quick, workers=workers or None, on_done=on_done)
    console.print(
        f"dataset [bold]{manifest['id']}[/bold] -> {out}: {manifest['n_trajectories']} trajectories, "
        f"{manifest['n_windows']} windows, {len(manifest['failed'])} failed, "
        f"{manifest['build_time_s']:.1f} s"
    )
    if manifest["failed"]:
        console.print("[red]left out:[/red] " + ", ".join(f["name"] for f in manifest["failed"]))


def _open(path: Path) -> Any:
    """The dataset at ``path``, or one red line naming the bad file and the fix, exit code 2 (no traceback)."""
    from common.reference.dataset import DatasetError, ReferenceDataset

    try:
        return ReferenceDataset(path)
    except (DatasetError, FileNotFoundError) as e:
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None


@app.command("inspect")
def inspect(path: Path = typer.Argument(..., help="dataset directory")) -> None:
    """Print a summary table: modes, commands, steps, windows, solve status."""
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    ds = _open(path)
    m = ds.manifest
    table = Table(
        title=f"dataset {m.get('id', '?')}  K={m.get('K', '?')}  window dim={m.get('window_dim', '?')}  "
        f"windows={m.get('n_windows', '?')}"
    )
    for col in (
        "name",
        "mode",
        "command (vx, vy, wz)",
        "steps",
        "windows",
        "status",
        "iter",
        "solve s",
        "mean v_h (x, y)",
    ):
        table.add_column(col, no_wrap=True)
    for entry, tr in ds.iter_trajectories():
        vh = tr["xi"][:, 0:2].mean(0)
        table.add_row(
            entry["name"],
            entry["mode"],
            "({:+.2f}, {:+.2f}, {:+.2f})".format(*entry["command"]),
            str(entry["n_steps"]),
            str(entry["n_windows"]),
            entry["status"],
            str(entry["iterations"]),
            f"{entry['solve_time_s']:.2f}",
            f"({vh[0]:+.3f}, {vh[1]:+.3f})",
        )
    for f in m["failed"]:
        table.add_row(
            f["name"],
            f["mode"],
            "({:+.2f}, {:+.2f}, {:+.2f})".format(*f["command"]),
            "-",
            "-",
            f"[red]{f['status']}[/red]",
            str(f.get("iterations", "-")),
            "-",
            "-",
        )
    console = Console(width=max(Console().width, 150))  # the table is wide; do not wrap it under pipes
    console.print(table)
    console.print(
        f"build time {m['build_time_s']:.1f} s on {m['workers']} workers; "
        f"normaliser std range [{float(np.min(ds.stats.std)):.3g}, {float(np.max(ds.stats.std)):.3g}]"
    )


def plot_trajectory(entry: dict[str, Any], tr: dict[str, Any], mass: float, gravity: float, path: Path) -> None:
    """Three panels: heading-frame CoM velocity vs command, contact forces with stance shading, L and L-dot."""
    import matplotlib
    import numpy as np

    from common.store.atomic import atomic_writer

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = tr["t"] - tr["t"][0]
    xi = tr["xi"]
    t_xi = t[len(t) - len(xi) :]  # feature frame k sits at knot k; knot 0 gives no frame (common.prior.features timing)
    cmd = tr["command"]
    weight = mass * gravity
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, (lab, col) in enumerate((("v_x,h", "C0"), ("v_y,h", "C1"))):
        ax[0].plot(t_xi, xi[:, i], color=col, label=lab)
        ax[0].axhline(cmd[i], color=col, ls="--", lw=1, label=f"command {lab}")
    ax[0].set_ylabel("CoM velocity [m/s]")
    ax[0].set_title(f"{entry['name']}  ({entry['mode']}, status {entry['status']})")
    ax[0].legend(loc="upper right", fontsize=8, ncol=2)
    for side, col, key in (("left", "C2", "f_L"), ("right", "C3", "f_R")):
        ax[1].plot(t, tr[key][:, 2] / weight, color=col, label=f"{side} f_z / mg")
        ax[1].plot(t, np.hypot(tr[key][:, 0], tr[key][:, 1]) / weight, color=col, ls=":", label=f"{side} |f_xy| / mg")
    for j, (col, lab) in enumerate((("C2", "left stance"), ("C3", "right stance"))):
        c = tr["contact"][:, j] > 0.5
        ax[1].fill_between(
            t,
            j * 0.0,
            1.0,
            where=c,
            transform=ax[1].get_xaxis_transform(),
            color=col,
            alpha=0.12,
            step="mid",
            lw=0,
            label=lab,
        )
    ax[1].set_ylabel("contact force / weight")
    ax[1].legend(loc="upper right", fontsize=8, ncol=3)
    for i, lab in enumerate(("L_x,h", "L_y,h", "L_z,h")):
        ax[2].plot(t_xi, xi[:, 3 + i], label=lab)
    ax[2].set_ylabel("angular momentum [kg m^2/s]")
    ax[2].set_xlabel("time after the cut transient [s]")
    ax[2].legend(loc="upper right", fontsize=8, ncol=3)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_writer(path) as f:  # a reader never sees half a PNG
        fig.savefig(f, format=Path(path).suffix.lstrip(".") or "png", dpi=80)
    plt.close(fig)


@app.command("plot")
def plot(
    path: Path = typer.Argument(..., help="dataset directory"),
    out: Path | None = typer.Option(None, "--out", "-o", help="folder for the PNGs (default DIR/plots)"),
    only: list[str] | None = typer.Option(None, "--only", help="trajectory names to plot (default: all)"),
) -> None:
    """Write one PNG per trajectory: CoM velocity vs command, contact forces with stance shading, momentum."""
    ds = _open(path)
    out_dir = out or Path(path) / "plots"
    out_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    for entry, tr in ds.iter_trajectories():
        if only and entry["name"] not in only:
            continue
        plot_trajectory(entry, tr, ds.manifest["mass"], ds.manifest["gravity"], out_dir / f"{entry['name']}.png")
        n += 1
    typer.echo(f"wrote {n} plots to {out_dir}")
