"""``adp play``: render a policy (a checkpoint, scripted:stand or an exported .onnx) offscreen to MP4 / GIF, with
commands, scheduled pushes, a tracking camera and overlays; ``--compare`` puts a second policy beside it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config


def _fail(msg: str, code: int = 2) -> typer.Exit:
    typer.secho(msg, fg=typer.colors.RED, err=True)
    return typer.Exit(code)


def _parse_command(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3:
        raise _fail(f"--command '{text}': expected VX,VY,WZ (m/s, m/s, rad/s), e.g. 0.5,0,0")
    return vals[0], vals[1], vals[2]


def _check_spec(spec: str) -> None:
    if not spec.startswith("scripted:") and not Path(spec).is_file():
        raise _fail(f"'{spec}' does not exist (a checkpoint ckpt_*.pt, an exported .onnx, or scripted:stand)")


def register(app: typer.Typer) -> None:
    @app.command("play")
    def play(
        checkpoint: Annotated[str | None, typer.Argument(help="checkpoint (ckpt_*.pt) or scripted:stand")] = None,
        onnx: Annotated[Path | None, typer.Option("--onnx", help="run an exported policy (adp export) instead")] = None,
        compare: Annotated[
            str | None,
            typer.Option(
                "--compare", help="a second policy side by side, same pushes (checkpoint, .onnx or scripted:stand)"
            ),
        ] = None,
        video: Annotated[Path, typer.Option("--video", "-o", help="output .mp4 or .gif")] = Path("play.mp4"),
        duration: Annotated[float, typer.Option("--duration", help="clip length in s")] = 6.0,
        command: Annotated[
            str | None, typer.Option("--command", help="VX,VY,WZ (default: eval.command; zero for scripted:stand)")
        ] = None,
        push: Annotated[
            list[str] | None,
            typer.Option("--push", help="DIR:DV@T, e.g. +y:3.0@2.0 (heading frame, m/s, s; repeatable)"),
        ] = None,
        fps: Annotated[float, typer.Option("--fps", help="frames per second (divides 1 / robot.control_dt)")] = 25.0,
        size: Annotated[str, typer.Option("--size", help="WIDTHxHEIGHT of one panel")] = "640x480",
        camera: Annotated[str, typer.Option("--camera", help="track (follows the pelvis) | fixed")] = "track",
        distance: Annotated[float, typer.Option("--distance", help="camera distance, m")] = 3.2,
        azimuth: Annotated[float, typer.Option("--azimuth", help="camera azimuth, degrees (world)")] = 160.0,
        elevation: Annotated[float, typer.Option("--elevation", help="camera elevation, degrees")] = -15.0,
        shadows: Annotated[
            bool, typer.Option("--shadows/--no-shadows", help="shadows (2.4x the render time on a software GL)")
        ] = False,
        randomise: Annotated[
            bool | None,
            typer.Option("--randomise/--no-randomise", help="domain randomisation (default: eval.randomise)"),
        ] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="env seed (default: eval.seed)")] = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
    ) -> None:
        """Render CHECKPOINT (or --onnx FILE) walking under a command and pushes to an MP4 / GIF."""
        from services.play.gl import GLError, configure_gl

        try:
            backend = configure_gl()  # before anything imports mujoco
        except GLError as e:
            raise _fail(f"cannot render: {e}", 3) from e
        from services.play.core import PlayError, PlayOptions, Push
        from services.play.core import play as run_play
        from services.play.render import CameraSpec
        from services.play.video import VideoError, VideoWriter

        if (checkpoint is None) == (onnx is None):
            raise _fail("give a CHECKPOINT or --onnx FILE (one of them)")
        spec = str(onnx) if onnx is not None else str(checkpoint)
        specs = [spec] + ([compare] if compare else [])
        for s in specs:
            _check_spec(s)
        cfg = resolve_config(config, set_)
        try:
            w, h = (int(v) for v in size.lower().split("x"))
            opts = PlayOptions(
                duration_s=duration,
                fps=fps,
                width=w,
                height=h,
                command=_parse_command(command),
                pushes=tuple(Push.parse(p) for p in push or []),
                camera=CameraSpec(mode=camera, distance=distance, azimuth=azimuth, elevation=elevation),
                shadows=shadows,
                randomise=randomise,
                seed=seed,
            )
        except (PlayError, ValueError) as e:
            raise _fail(str(e)) from e
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        steps = int(round(duration / cfg.robot.control_dt))
        try:
            with (
                Progress(
                    TextColumn("[bold]{task.description}"),
                    BarColumn(),
                    MofNCompleteColumn(),
                    TextColumn("control steps"),
                    TimeElapsedColumn(),
                ) as progress,
                VideoWriter(video, fps) as writer,
            ):
                task = progress.add_task(f"rendering ({backend})", total=steps)
                result = run_play(cfg, specs, opts, writer.append, progress=lambda n: progress.update(task, advance=n))
        except (PlayError, VideoError) as e:
            raise _fail(str(e)) from e
        except Exception as e:  # a GL context that cannot be created, a checkpoint that does not fit, ...
            from services.eval.rollout import ControllerError
            from services.export.core import ExportError

            if isinstance(e, ControllerError | ExportError):
                raise _fail(str(e)) from e
            if "EGL" in str(e) or "OSMesa" in str(e) or "GL" in type(e).__name__:
                raise _fail(
                    f"cannot render with MUJOCO_GL={backend}: {type(e).__name__}: {e}. Try "
                    f"MUJOCO_GL={'osmesa' if backend == 'egl' else 'egl'} (docs/play.md)",
                    3,
                ) from e
            raise
        for s, fell in zip(specs, result.fell_at_s, strict=True):
            typer.echo(f"{s}: " + (f"fell at {fell:.2f} s" if fell is not None else f"stood for {duration:g} s"))
        typer.echo(
            f"wrote {video}: {result.frames} frames at {fps:g} fps, {w * len(specs)}x{h}; rendering "
            f"{result.render_fps:.1f} frames/s ({backend}), {result.wall_s:.1f} s in all"
        )
