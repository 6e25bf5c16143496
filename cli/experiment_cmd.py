"""``adp experiment``: the paper's runs as presets (``experiments/*.toml``), trained one after another through the
whole distributed stack (``adp up`` machinery: embedded router + every service as a process), then evaluated
into Table I (methods), Table III (feature ablations), Table II (sensitivity) and Fig. 6 (window length K).

    adp experiment list
    adp experiment run vanilla adp amp dynamics_reward --total-steps 2000000 [--quick-dataset] [--set k=v]
    adp experiment eval runs/vanilla runs/adp runs/amp runs/dynamics_reward [--sensitivity] [--out eval/paper]
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from cli.common_opts import SetOpt, resolve_config, run_dir_config
from common import methods
from common.config import DatasetConfig

app = typer.Typer(
    help="Train the paper's presets through the stack and evaluate them (Tables I-III, Fig. 6).", no_args_is_help=True
)

EXPERIMENTS_DIR = Path(__file__).resolve().parent.parent / "experiments"
GROUP_LABELS = {"momentum": "Momentum", "contact_force": "Contact Force", "contact_indicator": "Contact Indicator"}
Z_PEN = 5.0  # Table III: d_dyn assigned to fallen episodes (paper Sec. IV-C)


def preset_path(name: str) -> Path:
    """``experiments/<name>.toml``, or ``name`` itself when it is a TOML file."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        return p
    q = EXPERIMENTS_DIR / f"{name}.toml"
    if not q.is_file():
        known = sorted(f.stem for f in EXPERIMENTS_DIR.glob("*.toml"))
        typer.secho(f"preset '{name}': no {q} (known: {', '.join(known)})", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    return q


def label_for(cfg: Any) -> str:
    """The paper's row name of a run from its config: method, dropped groups, window K."""
    label = methods.spec(cfg.ppo.method).label
    if cfg.discriminator.drop_groups:
        label += " w/o " + " + ".join(GROUP_LABELS.get(g, g) for g in cfg.discriminator.drop_groups)
    if (
        cfg.dataset.window != DatasetConfig().window and methods.prior_input_for(cfg) == "dynamics"
    ):  # K is its window length
        label += f" (K={cfg.dataset.window})"
    return label


def dyn_distance(d: np.ndarray, fallen: np.ndarray, *, push_step: int, post_steps: int, penalty: float) -> float:
    """Table III's Dyn. Dist.: mean over episodes of the post-push average of d_dyn(t) [N, T], a fallen episode
    counting ``penalty`` (Z_pen) whatever its samples; NaN for no episodes."""
    if len(d) == 0:
        return float("nan")
    post = np.asarray(d, np.float64)[:, push_step : push_step + post_steps].mean(1)  # [N]
    return float(np.where(np.asarray(fallen, bool), penalty, post).mean())


# ---------------------------------------------------------------------------------------------------------------
# Training


def _learner_status(session: Any) -> dict[str, Any] | None:
    from common.wire.transport import TransportError, admin_key, query_all

    try:
        replies = query_all(session, admin_key("learner"), "admin", {"command": "status"}, timeout=2.0, expect="status")
    except (TransportError, ValueError):  # no answer, an error reply, or a malformed one (WireError): poll again
        return None
    return dict(replies[0].body) if replies else None


def train_preset(
    cfg: Any,
    run_dir: Path,
    *,
    endpoint: str,
    actors: int,
    reward_replicas: int,
    data_dir: Path,
    quick_dataset: bool,
    resume: bool,
) -> int:
    """One preset through the embedded stack until the learner spends the step budget; its exit code
    (1 if the dataset or discriminator trainer died first). Writes the run directory like ``adp up``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from common.wire.transport import open_session
    from services.stack.report import finalise_run
    from services.stack.supervisor import EmbeddedStack

    stack = EmbeddedStack(
        cfg,
        run_dir,
        endpoint=endpoint,
        actors=actors,
        reward_replicas=reward_replicas,
        data_dir=data_dir,
        quick_dataset=quick_dataset,
        resume=resume,
    )
    rc: int | None = None
    stack.start()
    session = open_session(stack.cfg.transport, mode="client", connect=[stack.endpoint], identity="admin")
    try:
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("env steps"),
            TimeElapsedColumn(),
        ) as bar:
            task = bar.add_task(run_dir.name, total=cfg.run.total_steps)
            while (rc := stack.learner_done()) is None:
                st = _learner_status(session)
                if st is not None:
                    bar.update(task, completed=min(cfg.run.total_steps, int(st["metrics"].get("env_steps_total", 0))))
                dead = [c.id for c in stack.children if c.role in ("dataset", "disc_trainer") and not c.running]
                if dead:
                    typer.secho(f"{', '.join(dead)} exited; see {run_dir / 'logs'}", fg=typer.colors.RED, err=True)
                    rc = 1
                    break
                time.sleep(1.0)
    finally:
        session.close()
        stack.stop()
    finalise_run(
        run_dir,
        extra={"method": cfg.ppo.method, "preset": run_dir.name, "actors": actors, "ended": f"learner exit {rc}"},
    )
    return int(rc or 0)


@app.command("list")
def list_presets() -> None:
    """The presets in experiments/ and what each reproduces."""
    for p in sorted(EXPERIMENTS_DIR.glob("*.toml")):
        first = p.read_text().splitlines()[0].lstrip("# ") if p.read_text() else ""
        typer.echo(f"{p.stem:28s} {first}")


@app.command("run")
def run(
    presets: Annotated[list[str], typer.Argument(help="preset names (experiments/<name>.toml) or TOML files")],
    total_steps: Annotated[int | None, typer.Option("--total-steps", help="env steps per preset")] = None,
    actors: Annotated[int, typer.Option("--actors", help="actor processes per run")] = 1,
    reward_replicas: Annotated[int, typer.Option("--reward-replicas", help="reward replicas (ADP / AMP)")] = 1,
    data_dir: Annotated[Path, typer.Option("--data-dir", help="dataset cache shared by the runs")] = Path("datasets"),
    quick_dataset: Annotated[bool, typer.Option("--quick-dataset", help="use the quick SRBD grid")] = False,
    out: Annotated[Path, typer.Option("--out", help="runs go to OUT/<preset>")] = Path("runs"),
    resume: Annotated[bool, typer.Option("--resume", help="continue runs whose directory exists")] = False,
    set_: SetOpt = None,
) -> None:
    """Train each preset in turn (a fresh embedded stack each) into OUT/<preset>/."""
    import logging

    from common.wire.transport import free_port

    logging.basicConfig(level=logging.WARNING)
    paths = [preset_path(p) for p in presets]
    results: list[tuple[str, int, Path]] = []
    for path in paths:
        run_dir = out / path.stem
        exists = (run_dir / "config.toml").is_file()
        if exists and not resume:
            typer.secho(f"{run_dir} exists: pass --resume to continue it, or remove it", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        overrides = [
            *(set_ or []),
            *([f"run.total_steps={total_steps}"] if total_steps is not None else []),
            f'transport.connect=["{endpoint}"]',
        ]
        cfg = run_dir_config(run_dir, overrides) if exists else resolve_config(path, overrides)
        typer.echo(
            f"== {path.stem}: {label_for(cfg)}, method {cfg.ppo.method}, K={cfg.dataset.window}, "
            f"{cfg.run.total_steps:,} env steps, {actors} actor(s) -> {run_dir}"
        )
        rc = train_preset(
            cfg,
            run_dir,
            endpoint=endpoint,
            actors=actors,
            reward_replicas=reward_replicas,
            data_dir=data_dir,
            quick_dataset=quick_dataset,
            resume=exists,
        )
        results.append((path.stem, rc, run_dir))
    failed = [name for name, rc, _ in results if rc != 0]
    for name, rc, run_dir in results:
        typer.echo(f"{name:28s} {'ok' if rc == 0 else f'FAILED (exit {rc})':14s} {run_dir}")
    if failed:
        raise typer.Exit(1)


# ---------------------------------------------------------------------------------------------------------------
# Evaluation


def newest_checkpoint(run_dir: Path) -> Path:
    from common.store.checkpoint import list_checkpoints

    found = list_checkpoints(run_dir / "checkpoints")
    if not found:
        typer.secho(f"{run_dir}: no checkpoint under {run_dir / 'checkpoints'}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    return found[-1]


def table3_markdown(rows: Mapping[str, Mapping[str, float]]) -> str:
    """Table III layout: success %, velocity error, Dyn. Dist. (when measured), recovery time."""
    from common.eval.plots import _fmt

    lines = [
        "| Method | Success Rate (%) ↑ | Vel. Error (m/s) ↓ | Dyn. Dist. ↓ | Recovery Time (s) ↓ |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {_fmt(100.0 * r['success_rate'], 1)} | {_fmt(r['vel_error_mps'], 2)} | "
            f"{_fmt(r.get('dyn_dist', float('nan')), 2)} | {_fmt(r['recovery_time_s'], 2)} |"
        )
    return "\n".join(lines) + "\n"


def measure_dyn_dist(cfg: Any, spec: str, *, workers: int, dataset_dir: str) -> float:
    """Dyn. Dist. of one checkpoint: the four directions at the unified push with z_t recorded (own plan)."""
    from common.eval import metrics as ev
    from common.eval import protocol as proto
    from services.eval.core import dyn_reference_for, run_plan

    ec = dataclasses.replace(cfg.eval, dv_sweep=(cfg.eval.dv_unified,))
    timing = proto.Timing.from_config(ec, cfg.robot.control_dt)
    chunks = [dict(c, features=True) for c in proto.plan_chunks(ec, envs_per_chunk=ec.envs_per_worker)]
    run_cfg = dataclasses.replace(cfg, eval=ec)
    res = run_plan(run_cfg, spec, chunks, timing, workers=workers)
    z = np.asarray(res["z"], np.float64)  # [N, T, 16]
    rows = np.asarray(res["z_rows"])
    fallen = np.asarray(res["fall_step"])[rows] >= 0
    ref = dyn_reference_for(cfg, dataset_dir, np.asarray(cfg.eval.command))
    if ref is None:  # no dataset: the pre-push walking of the same episodes
        pre = z[:, timing.push_step - int(round(ec.sens_pre_s / timing.dt)) : timing.push_step].reshape(-1, z.shape[-1])
        ref = (pre.mean(0), np.maximum(pre.std(0), 1e-2))
    d = ev.normalized_deviation(z, ref[0], ref[1])  # [N, T]
    dirs = np.array(res["direction"])[rows]
    post = min(int(round(ec.sens_post_s / timing.dt)), timing.post_steps)
    per_dir = [
        dyn_distance(d[dirs == k], fallen[dirs == k], push_step=timing.push_step, post_steps=post, penalty=Z_PEN)
        for k in ec.directions
    ]
    return float(np.nanmean(per_dir))


@app.command("eval")
def evaluate(
    run_dirs: Annotated[list[Path], typer.Argument(help="run directories (OUT/<preset>) to compare")],
    out: Annotated[Path, typer.Option("--out", "-o", help="output directory")] = Path("eval/experiments"),
    workers: Annotated[int, typer.Option("--workers", help="eval processes (-1: eval.workers, 0: in-process)")] = -1,
    sensitivity: Annotated[
        bool, typer.Option("--sensitivity", help="also Table II and Table III's Dyn. Dist.")
    ] = False,
    dataset: Annotated[str, typer.Option("--dataset", help="dataset dir for the d_dyn reference")] = "",
    set_: SetOpt = None,
) -> None:
    """Table I of every run, Table III of the ADP ablations, Fig. 6 of the K variants (newest checkpoints)."""
    import json

    from common.eval import plots as eval_plots
    from common.store.atomic import atomic_write_text
    from services.eval.core import evaluate_push, evaluate_sensitivity

    specs = [str(newest_checkpoint(d)) for d in run_dirs]
    cfgs = [run_dir_config(d, set_) for d in run_dirs]
    cfg = cfgs[0]  # one protocol (env, eval) for all: every checkpoint sees the same robots and pushes
    labels = [label_for(c) for c in cfgs]
    labels = [lab if labels.count(lab) == 1 else f"{lab} [{d.name}]" for lab, d in zip(labels, run_dirs, strict=True)]
    n_workers = cfg.eval.workers if workers < 0 else workers
    doc = evaluate_push(cfg, specs, out, workers=n_workers, labels=labels)
    reports: dict[str, dict[str, Any]] = doc["checkpoints"]
    ablation = {
        lab: c
        for lab, c in zip(labels, cfgs, strict=True)
        if methods.spec(c.ppo.method).ablations and c.dataset.window == DatasetConfig().window
    }
    dataset_dir = dataset or cfg.eval.dataset_dir
    notes: list[str] = []
    if sensitivity:
        try:
            evaluate_sensitivity(cfg, specs, out, workers=n_workers, dataset_dir=dataset_dir, labels=labels)
            notes.append("Table II (sensitivity): `sensitivity.md`, Fig. 5: `fig5_sensitivity.png`.\n")
        except ValueError as e:  # e.g. every episode fell (untrained policies): Table III still gets Z_pen
            typer.secho(f"Table II skipped: {e}", fg=typer.colors.YELLOW, err=True)
            notes.append(f"Table II skipped: {e}.\n")
        for lab in ablation:
            reports[lab]["dyn_dist"] = measure_dyn_dist(
                cfg, specs[labels.index(lab)], workers=n_workers, dataset_dir=dataset_dir
            )
    md = [
        "# Experiments\n",
        f"Runs: {', '.join(f'{lab} = `{s}`' for lab, s in zip(labels, specs, strict=True))}\n",
        "## Table I: push recovery (direction-averaged at the unified push)\n",
        eval_plots.table1_markdown(reports),
        *notes,
    ]
    if len(ablation) > 1 or any(c.discriminator.drop_groups for c in ablation.values()):
        md += [
            "## Table III: dynamics-feature component ablation\n",
            table3_markdown({lab: reports[lab] for lab in ablation}),
        ]
    windows = {
        c.dataset.window: lab
        for lab, c in zip(labels, cfgs, strict=True)
        if methods.spec(c.ppo.method).ablations and not c.discriminator.drop_groups
    }
    if len(windows) > 1:
        keys = {
            "Success": "success_rate",
            "J80": "j80_ns",
            "Recovery time": "recovery_time_s",
            "Vel. error": "vel_error_mps",
        }
        # zero (never passed / nobody survived) cannot be scored against the best variant: a tiny value draws
        # an empty bar, which is what it is
        bars = {
            f"K={k}": {m: max(float(reports[windows[k]][key]), 1e-6) for m, key in keys.items()}
            for k in sorted(windows)
        }
        png = eval_plots.plot_window_ablation(
            out / "fig6_window_ablation.png", bars, lower_is_better=("Recovery time", "Vel. error")
        )
        md += [
            "## Fig. 6: window length K\n",
            eval_plots.table1_markdown({f"K={k}": reports[windows[k]] for k in sorted(windows)}),
            f"\n![Fig. 6]({png.name})\n",
        ]
    atomic_write_text(out / "experiments.md", "\n".join(md))
    atomic_write_text(
        out / "experiments.json",
        json.dumps(
            {
                lab: {
                    k: (v if not isinstance(v, float) or np.isfinite(v) else None)
                    for k, v in r.items()
                    if isinstance(v, int | float | str)
                }
                for lab, r in reports.items()
            },
            indent=2,
        ),
    )
    typer.echo("\n".join(md))
    typer.echo(f"written: {out / 'experiments.md'}, {out / 'push.md'}")
