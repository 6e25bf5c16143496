"""``adp eval``: the paper's push-recovery protocol (Table I, Fig. 4), representation sensitivity (Table II,
Fig. 5) and velocity tracking without pushes, for learner checkpoints or the scripted PD stand
(``scripted:stand``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import typer

from cli.common_opts import ConfigOpt, SetOpt, resolve_config
from common.config import Config, RobotConfig, pushes_off

app = typer.Typer(
    help="Evaluate checkpoints: push recovery, representation sensitivity, velocity tracking, survival in training "
    "conditions, push recovery as a run trains; compare runs' curves.",
    no_args_is_help=True,
)

CompareOpt = typer.Option(None, "--compare", help="further checkpoints (or scripted:stand) in the same table")
LabelOpt = typer.Option(None, "--label", help="row names, one per checkpoint in order (default: from the path)")
OutOpt = typer.Option(None, "--out", "-o", help="output directory (default: eval.out_dir)")
# adp eval track's commands after eval.command: standing, faster, turning, sideways, backward (the dataset's modes)
DEFAULT_TRACK_COMMANDS = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.5), (0.0, 0.3, 0.0), (-0.3, 0.0, 0.0))
WorkersOpt = typer.Option(-1, "--workers", help="worker processes (-1: eval.workers; 0: in this process)")


def _quality_was_instant(cfg_file: Path) -> bool:
    """Whether a run's ``episode/tracking_quality`` is the instantaneous measure: its config.toml predates
    env.command_curriculum_smooth_s (before session 10) or sets it to 0. Unreadable: False (nothing is mapped)."""
    import tomllib

    try:
        env = tomllib.loads(cfg_file.read_text()).get("env", {})
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    smooth = env.get("command_curriculum_smooth_s") if isinstance(env, dict) else None
    return smooth is None or smooth == 0


@contextmanager
def _progress() -> Iterator[Callable[[str, int], Callable[[int], None]]]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("env steps"),
        TimeElapsedColumn(),
    ) as progress:

        def factory(name: str, total: int) -> Callable[[int], None]:
            task = progress.add_task(name, total=total)
            return lambda n: progress.update(task, advance=n)

        yield factory


def _specs(checkpoint: str, compare: list[str] | None) -> list[str]:
    specs = [checkpoint, *(compare or [])]
    for s in specs:
        if not s.startswith("scripted:") and not Path(s).is_file():
            typer.secho(f"checkpoint '{s}' does not exist (or use scripted:stand)", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
    return specs


def _check_policies(cfg: Config, specs: list[str]) -> None:
    """Load each checkpoint's policy here, before any worker starts: one that does not fit this config's env
    (other active joints, other action scales) is a clear error, not a worker's traceback."""
    from common.env import observations
    from common.robot import names
    from common.store.checkpoint import CheckpointError
    from services.eval.rollout import ControllerError, load_policy

    A = len(names.joint_group(cfg.env.active_joints))
    for s in specs:
        if s.startswith("scripted:"):
            continue
        try:
            load_policy(s, cfg, observations.policy_obs_dim(A, cfg.env.obs_history), A)
        except (ControllerError, CheckpointError) as e:
            typer.secho(str(e), fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from None


def _labels(labels: list[str] | None, specs: list[str]) -> list[str] | None:
    if labels and len(labels) != len(specs):
        typer.secho(f"--label given {len(labels)} times for {len(specs)} checkpoints", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    return labels or None


@app.command("push")
def push(
    checkpoint: str = typer.Argument(..., help="checkpoint file (ckpt_*.pt) or scripted:stand"),
    compare: list[str] | None = CompareOpt,
    label: list[str] | None = LabelOpt,
    out: Path | None = OutOpt,
    workers: int = WorkersOpt,
    video: Path | None = typer.Option(
        None,
        "--video",
        help="also render each checkpoint's representative lateral "
        "push (trial 0 of the eval.sens_direction cell at eval.dv_unified) to "
        "DIR/<label>.mp4",
    ),
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Four-direction pushes: J80 sweep and Table I at the unified Δv; writes push.json, push.md, Fig. 4 PNG."""
    if video is not None:  # MuJoCo's GL backend is chosen when mujoco is first imported: before the evaluation
        from services.play.gl import GLError, configure_gl

        try:
            configure_gl()
        except GLError as e:
            typer.secho(f"--video: cannot render: {e}", fg=typer.colors.RED, err=True)
            raise typer.Exit(3) from e
    from services.eval.core import evaluate_push

    cfg = resolve_config(config, set_)
    specs = _specs(checkpoint, compare)
    _check_policies(cfg, specs)
    out_dir = out or Path(cfg.eval.out_dir)
    names = _labels(label, specs)
    with _progress() as factory:
        doc = evaluate_push(
            cfg,
            specs,
            out_dir,
            workers=cfg.eval.workers if workers < 0 else workers,
            labels=names,
            progress_factory=factory,
        )
    typer.echo((out_dir / "push.md").read_text())
    typer.echo(f"wrote {out_dir / 'push.json'}, {out_dir / 'push.md'}, {out_dir / 'fig4_push_recovery.png'}")
    if video is not None:
        _videos(cfg, specs, list(doc["checkpoints"]), video)


def _command(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(np.isfinite(vals)):
        typer.secho(f"--command '{text}': need three numbers vx,vy,wz", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    return (vals[0], vals[1], vals[2])


@app.command("track")
def track(
    checkpoint: str = typer.Argument(..., help="checkpoint file (ckpt_*.pt) or scripted:stand"),
    command: list[str] | None = typer.Option(
        None,
        "--command",
        help="vx,vy,wz to hold (repeatable; default: eval.command, then "
        + " ".join(",".join(f"{v:g}" for v in c) for c in DEFAULT_TRACK_COMMANDS)
        + ")",
    ),
    envs: int = typer.Option(16, "--envs", min=1, help="envs per (command, condition) cell"),
    duration: float = typer.Option(10.0, "--duration", min=0.1, help="seconds each command is held"),
    settle: float = typer.Option(1.0, "--settle", min=0.0, help="first seconds left out of the errors"),
    label: str | None = typer.Option(None, "--label", help="name in track.md (default: the file stem)"),
    out: Path | None = OutOpt,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Velocity tracking without pushes, nominal and fully randomised: RMS velocity / yaw-rate error, falls, gait;
    writes track.json, track.md, track.png."""
    from services.eval.track import evaluate_track, track_steps

    cfg = resolve_config(config, set_)
    spec = _specs(checkpoint, None)[0]
    _check_policies(cfg, [spec])
    try:
        track_steps(duration, settle, cfg.robot.control_dt)
    except ValueError as e:
        typer.secho(f"--settle / --duration: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    cmds = [_command(c) for c in command] if command else [tuple(cfg.eval.command), *DEFAULT_TRACK_COMMANDS]
    out_dir = out or Path(cfg.eval.out_dir)
    evaluate_track(
        cfg,
        spec,
        cmds,
        out_dir,
        envs=envs,
        duration_s=duration,
        settle_s=settle,
        label=label,
        progress=lambda what: typer.echo(f"tracking: {what}", err=True),
    )
    typer.echo((out_dir / "track.md").read_text())
    typer.echo(f"wrote {out_dir / 'track.json'}, {out_dir / 'track.md'}, {out_dir / 'track.png'}")


@app.command("survival")
def survival(
    checkpoint: str = typer.Argument(..., help="checkpoint file (ckpt_*.pt) or scripted:stand"),
    level: float = typer.Option(1.0, "--level", min=0.0, max=1.0, help="curriculum level (1: full training range)"),
    modes: int = typer.Option(
        -1,
        "--modes",
        min=-1,
        help="command modes sampled: the first N of env.command_mode_order (0: all the dataset has; -1: as many as "
        "the checkpoint's run had reached)",
    ),
    push_level: float | None = typer.Option(
        None,
        "--push-level",
        min=0.0,
        max=1.0,
        help="push size level of a run with env.push_curriculum = 'success' (default: the pushes follow --level)",
    ),
    envs: int = typer.Option(32, "--envs", min=1, help="envs per condition"),
    seconds: float = typer.Option(60.0, "--seconds", min=0.1, help="simulated seconds per env (>= one episode)"),
    push_window: float = typer.Option(1.5, "--push-window", min=0.0, help="a fall this soon after a push is near it"),
    label: str | None = typer.Option(None, "--label", help="name in survival.md (default: the file stem)"),
    out: Path | None = OutOpt,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Survival in training conditions at a fixed level, with the training pushes and without: episode lengths,
    falls and their causes, push trials by |dv|; writes survival.json, survival.md, survival.png."""
    from services.eval.survival import evaluate_survival, trained_modes

    cfg = resolve_config(config, set_)
    spec = _specs(checkpoint, None)[0]
    _check_policies(cfg, [spec])
    if seconds < cfg.env.episode_length_s:
        typer.secho(
            f"--seconds {seconds:g} is shorter than one episode ({cfg.env.episode_length_s:g} s): only episodes that "
            "start one episode length before the end are counted",
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(2)
    out_dir = out or Path(cfg.eval.out_dir)
    if modes < 0:
        modes = trained_modes(cfg, spec)
    with _progress() as factory:
        evaluate_survival(
            cfg,
            spec,
            out_dir,
            level=level,
            push_level=push_level,
            modes=modes,
            envs=envs,
            seconds=seconds,
            push_window_s=push_window,
            label=label,
            progress=factory,
        )
    typer.echo((out_dir / "survival.md").read_text())
    typer.echo(f"wrote {out_dir / 'survival.json'}, {out_dir / 'survival.md'}, {out_dir / 'survival.png'}")


def _videos(cfg: Config, specs: list[str], names: list[str], out_dir: Path) -> None:
    """The representative lateral push of each checkpoint, rendered from the same rollout as the evaluation's."""
    import re

    from services.play.core import eval_trial, eval_trial_steps
    from services.play.video import VideoWriter

    steps = eval_trial_steps(cfg)  # the clip runs from the reset to the end of the trial's window
    with _progress() as factory:
        for spec, name in zip(specs, names, strict=True):
            path = out_dir / (re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") + ".mp4")
            with VideoWriter(path, 25.0) as writer:
                res = eval_trial(cfg, spec, writer.append, label=name, progress=factory(f"video {name}", steps))
            fell = res.fell_at_s[0]
            outcome = f"fell at {fell:.2f} s" if fell is not None else "stood"
            typer.echo(
                f"wrote {path}: {cfg.eval.sens_direction} push of {cfg.eval.dv_unified} m/s, trial 0 ({outcome})"
            )


@app.command("sensitivity")
def sensitivity(
    checkpoints: list[str] = typer.Argument(..., help="checkpoints (or scripted:stand) whose episodes are pooled"),
    label: list[str] | None = LabelOpt,
    dataset: Path | None = typer.Option(
        None, "--dataset", help="reference dataset for d_dyn (default: eval.dataset_dir; none: pre-push statistics)"
    ),
    out: Path | None = OutOpt,
    workers: int = WorkersOpt,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """d_dyn vs d_kin under the lateral unified push: Table II and Fig. 5 (sensitivity.json, .md, PNG)."""
    from services.eval.core import evaluate_sensitivity

    cfg = resolve_config(config, set_)
    specs = _specs(checkpoints[0], checkpoints[1:])
    _check_policies(cfg, specs)
    out_dir = out or Path(cfg.eval.out_dir)
    ds = str(dataset) if dataset is not None else cfg.eval.dataset_dir
    with _progress() as factory:
        evaluate_sensitivity(
            cfg,
            specs,
            out_dir,
            workers=cfg.eval.workers if workers < 0 else workers,
            dataset_dir=ds,
            labels=_labels(label, specs),
            progress_factory=factory,
        )
    typer.echo((out_dir / "sensitivity.md").read_text())
    typer.echo(f"wrote {out_dir / 'sensitivity.json'}, {out_dir / 'fig5_sensitivity.png'}")


@app.command("progress")
def progress(
    run_dir: Path = typer.Argument(..., help="a training run directory (its checkpoints/ and config.toml)"),
    every: float = typer.Option(2e6, "--every", help="env steps at least between two points"),
    watch: bool = typer.Option(False, "--watch", help="keep taking points as the run writes checkpoints"),
    poll_s: float = typer.Option(60.0, "--poll", help="--watch: seconds between looks at the checkpoints"),
    until: float | None = typer.Option(
        None, "--until", help="--watch: stop after a point at this many env steps (default: the run's total_steps)"
    ),
    source: list[Path] | None = typer.Option(
        None, "--from", help="further directories of this run's checkpoints (e.g. copies kept aside)"
    ),
    out: Path | None = typer.Option(None, "--out", "-o", help="output directory (default: RUN_DIR/eval_progress)"),
    workers: int = typer.Option(1, "--workers", help="worker processes (0: in this process)"),
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """The push protocol on a run's checkpoints as it trains, a point every --every env steps: success against
    env steps per Δv and per direction (progress.json, .md, .png). Defaults: 8 trials, Δv 0.5 / 1.0 / 1.5 m/s."""
    from services.eval.progress import DEFAULT_OVERRIDES, ProgressWatcher

    cfg_file = config or run_dir / "config.toml"
    if not cfg_file.is_file():
        typer.secho(f"{run_dir}: no config.toml (pass --config)", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    if not every > 0 or not poll_s > 0:
        typer.secho("--every and --poll must be > 0", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    cfg = resolve_config(cfg_file, [*DEFAULT_OVERRIDES, *(set_ or [])], stored=config is None)  # the run's own
    out_dir = out or run_dir / "eval_progress"
    with _progress() as factory:
        w = ProgressWatcher(
            cfg, run_dir, out_dir, every=every, workers=workers, sources=source or (), progress_factory=factory
        )
        last = int(until if until is not None else cfg.run.total_steps)  # the run's last checkpoint is always taken
        if watch:
            w.watch(poll_s=poll_s, until_steps=last)
        else:
            w.pass_once(final_steps=last)
    typer.echo((out_dir / "progress.md").read_text() if (out_dir / "progress.md").is_file() else "no points")
    typer.echo(f"wrote {out_dir / 'progress.json'}, {out_dir / 'progress.md'}, {out_dir / 'progress.png'}")


@app.command("curves")
def curves(
    runs: list[Path] = typer.Argument(..., help="run directories (each with metrics.jsonl or metrics.jsonl.gz)"),
    label: list[str] | None = typer.Option(None, "--label", help="one name per run (default: the folder name)"),
    out: Path = typer.Option(Path("curves"), "--out", "-o", help="output directory: curves.png, curves.md"),
    bin_steps: float = typer.Option(2e6, "--bin", help="env steps per bin of the medians"),
) -> None:
    """Runs side by side at equal env steps: per-bin medians of episode length, survival, curriculum level,
    tracking quality, r^D, clipped fraction, lr, KL, policy asymmetry and throughput (a PNG and a table)."""
    from services.stack.report import compare_runs, read_metrics, with_instant_quality, with_largest_push

    names = label or [r.name for r in runs]
    if len(names) != len(runs):
        typer.secho(f"--label given {len(names)} times for {len(runs)} runs", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    rows, dts = {}, {}
    for name, run in zip(names, runs, strict=True):
        got = read_metrics(run / "metrics.jsonl")
        if not got:
            typer.secho(f"{run}: no metrics.jsonl(.gz) rows", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
        cfg_file = run / "config.toml"  # the run's own control period converts its episode lengths to seconds
        run_cfg = resolve_config(cfg_file, None, stored=True) if cfg_file.is_file() else None
        dts[name] = (run_cfg.robot if run_cfg is not None else RobotConfig()).control_dt
        if run_cfg is not None:  # the largest training push, from the level that sets it in the run's mode
            e = run_cfg.env
            off = pushes_off(e)  # no training pushes: the largest is 0 whatever the level
            got = with_largest_push(
                got,
                push_curriculum=e.push_curriculum,
                dv_start=0.0 if off else e.push_dv_start,
                dv_end=0.0 if off else e.push_dv_end,
            )
        if _quality_was_instant(cfg_file):
            got = with_instant_quality(got)
        rows[name] = got
    try:
        png, table = compare_runs(
            rows, out / "curves.png", control_dt=dts, bin_steps=bin_steps, title=" vs ".join(names)
        )
    except ValueError as e:  # a --bin that is not a finite number > 0, or too many bins for the runs' length
        typer.secho(f"adp eval curves: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from e
    from common.store.atomic import atomic_write_text

    head = f"# {' vs '.join(names)}\n\nMedians per {bin_steps / 1e6:g}M env steps (`adp eval curves`).\n\n"
    atomic_write_text(out / "curves.md", head + table)
    typer.echo(table)
    typer.echo(f"wrote {png}, {out / 'curves.md'}")
