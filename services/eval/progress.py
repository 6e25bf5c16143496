"""``adp eval progress``: the push-recovery protocol on a run's checkpoints as training goes, one point every
``every`` env steps, drawn as success against env steps.

A training run keeps only its newest few checkpoints (``run.keep_checkpoints``), so a point has to be taken
while its checkpoint exists. The watcher copies a due checkpoint out of the run before it evaluates it (the
learner may delete the original at any time), validates the copy (digest), and removes it after. Each point's
full report stays under ``points/<checkpoint>/push.{json,md}``; ``progress.json`` / ``.md`` / ``.png`` hold the
summary and are rewritten atomically after every point, so an interrupted watcher resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import Config
from common.eval import plots as eval_plots
from common.eval.metrics import primary_axis
from common.store.atomic import atomic_write_text
from common.store.checkpoint import CheckpointError, checkpoint_iteration, list_checkpoints, load_checkpoint
from services.eval.core import Progress, evaluate_push, jsonable, protocol_json

log = logging.getLogger(__name__)

# What a progress point costs by default: 8 trials x 4 directions x 3 magnitudes, about 3 min on one spare core.
DEFAULT_OVERRIDES = ("eval.trials=8", "eval.dv_sweep=[0.5, 1.0, 1.5]", "eval.dv_unified=1.5")
FORMAT, FORMAT_VERSION = "adp-eval-progress", 1
MAX_FAILURES = 2  # evaluations of one checkpoint that may fail (a worker killed, say) before it is skipped
NUMBER = (int, float)
# what progress.md and progress.png read of a point (its "tracking" is checked apart, since older points lack it)
POINT_KEYS: dict[str, type | tuple[type, ...]] = {
    "checkpoint": str,
    "iteration": int,
    "env_steps": int,
    "dv": list,
    "success_by_dv": list,
    "unified_by_direction": dict,
    "recovery_time_s": NUMBER,
    "vel_error_mps": NUMBER,
}


SETTINGS_SECTIONS = ("robot", "env", "eval")


def progress_settings(cfg: Config) -> dict[str, Any]:
    """Everything that decides a point's trials: the robot, the env and the eval settings (not where they are
    written or how many workers run them), as a plain dict. ``progress.json`` stores it beside its digest."""
    from common.config import config_to_dict

    d = config_to_dict(cfg)
    # the progress-tracking keys decide a point's tracking cells, not its push trials: a file whose points predate
    # them (or used others) stays valid, and a point without tracking shows none
    ev = {k: v for k, v in d["eval"].items() if k not in ("workers", "out_dir") and not k.startswith("progress_track")}
    return {"robot": d["robot"], "env": d["env"], "eval": ev}


def settings_digest(cfg: Config) -> str:
    """The digest of ``progress_settings``."""
    from common.store.checkpoint import digest

    return digest(progress_settings(cfg))


def same_settings(old: Mapping[str, Any], cfg: Config) -> bool:
    """Whether a loaded progress doc was written under ``cfg``'s settings. Its digest decides, unless it stores
    its ``settings``: then they are read as a stored config is (``fill_stored``: a key that came into the code
    after the file was written takes the value the run had before it, the rest today's defaults), so a resume
    under newer code that only adds keys keeps the run's earlier points. A file that predates stored settings
    has only its digest to go by."""
    from common.config import ConfigError, config_from_dict, config_to_dict, fill_stored

    if old.get("settings_digest") == settings_digest(cfg):
        return True
    then = old.get("settings")
    if not isinstance(then, dict) or not all(isinstance(then.get(s), dict) for s in SETTINGS_SECTIONS):
        return False
    try:  # over this run's own other sections: the cross-field checks read the dataset and transport ones too
        then_cfg = config_from_dict(config_to_dict(cfg) | fill_stored({s: then[s] for s in SETTINGS_SECTIONS}))
    except (ConfigError, TypeError, ValueError, ArithmeticError):  # a key the code no longer has, a value it
        return False  # refuses, a float key holding 10**400, a control period of 0
    return settings_digest(then_cfg) == settings_digest(cfg)


COUNT_LIMIT = 2**63  # an iteration or env-step count past this is no count a run reaches (JSON ints are unbounded)


def _is_number(x: Any, missing_ok: bool = False) -> bool:
    """A JSON number the table and the figure can hold: not a bool, and an int within float range (10**400
    parses as an int and overflows their first float()); any float, Infinity included (the file is written
    through ``jsonable``, which writes NaN as null); null only with ``missing_ok``."""
    if x is None:
        return missing_ok
    return isinstance(x, NUMBER) and not isinstance(x, bool) and (isinstance(x, float) or abs(x) < COUNT_LIMIT)


def _is_count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x < COUNT_LIMIT


def check_progress_doc(doc: Any) -> str | None:
    """Why a loaded progress.json cannot be resumed from, or None."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("format_version") != FORMAT_VERSION:
        return f"not an {FORMAT} v{FORMAT_VERSION} file"
    if not isinstance(doc.get("points"), list) or not isinstance(doc.get("skipped"), list):
        return "no 'points' / 'skipped' lists"
    for p in doc["points"]:
        if not isinstance(p, dict) or any(not isinstance(p.get(k), t) for k, t in POINT_KEYS.items()):
            return f"a point lacks one of {sorted(POINT_KEYS)}"
        numbers = [*p["dv"], *p["success_by_dv"], *p["unified_by_direction"].values()]
        numbers += [p["recovery_time_s"], p["vel_error_mps"]]
        if len(p["dv"]) != len(p["success_by_dv"]) or not all(_is_number(x) for x in numbers):
            return "a point's 'dv', 'success_by_dv' and 'unified_by_direction' are not numbers, one success per dv"
        if p["dv"] != doc["points"][0]["dv"]:  # the table's columns and the figure's lines are the first point's
            return "the points' 'dv' lists differ"
        if not (_is_count(p["iteration"]) and _is_count(p["env_steps"])):
            return "a point's 'iteration' / 'env_steps' is not a count (an integer from 0 to 2**63)"
        if "tracking" in p and not _tracking_ok(p["tracking"]):
            return "a point's 'tracking' is not a list of {command, mean_velocity (3 numbers each), errors, falls}"
    for e in doc["skipped"]:
        if not isinstance(e, dict) or not isinstance(e.get("checkpoint"), str) or not isinstance(e.get("reason"), str):
            return "a skipped entry is not {checkpoint, reason}"
        if "iteration" in e and not _is_count(e["iteration"]):
            return "a skipped entry's iteration is not a count"
        if "env_steps" in e and not _is_count(e["env_steps"]):
            return "a skipped entry's env_steps is not a count"
    return None


def _tracking_ok(tracking: Any) -> bool:
    """A point's ``tracking`` as ``tracking_point`` writes it; a figure of a cell whose envs all fell before any
    step counted is NaN, which reads back from JSON as null."""

    def triple(x: Any, missing_ok: bool = False) -> bool:
        return isinstance(x, list) and len(x) == 3 and all(_is_number(v, missing_ok) for v in x)

    return isinstance(tracking, list) and all(
        isinstance(t, dict)
        and triple(t.get("command"))
        and triple(t.get("mean_velocity"), missing_ok=True)
        and all(k in t and _is_number(t[k], missing_ok=True) for k in ("rms_vel_error", "rms_yaw_rate_error"))
        and all(_is_count(t.get(k)) for k in ("fell", "envs"))
        for t in tracking
    )


def due_checkpoints(candidates: Sequence[tuple[int, int]], evaluated: Sequence[int], every: float) -> list[int]:
    """Which checkpoints to evaluate next, as indices into ``candidates`` [(iteration, env_steps)], oldest first:
    walking up in env steps, each one at least ``every`` env steps past the last point taken (the evaluated
    points' env steps) or the first of all when none was taken."""
    if not every > 0.0:
        raise ValueError(f"every must be > 0 env steps, got {every}")
    last = max(evaluated) if evaluated else -math.inf
    out = []
    for i in sorted(range(len(candidates)), key=lambda i: candidates[i][1]):
        steps = candidates[i][1]
        if steps >= last + every:
            out.append(i)
            last = steps
    return out


def checkpoint_env_steps(payload: Mapping[str, Any]) -> int:
    """The env steps the learner had consumed when it wrote this checkpoint (its ``counters.env_steps``)."""
    try:
        return int(payload["learner"]["counters"]["env_steps"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"no learner.counters.env_steps ({type(e).__name__}: {e})") from e


def progress_point(report: Mapping[str, Any], *, name: str, iteration: int, env_steps: int) -> dict[str, Any]:
    """One row of progress.json from a checkpoint's ``push_report``."""
    sweep = report["sweep"]
    return {
        "checkpoint": name,
        "iteration": int(iteration),
        "env_steps": int(env_steps),
        "dv": [float(v) for v in sweep["dv"]],
        "success_by_dv": [float(v) for v in sweep["success_rate"]],
        "per_direction_by_dv": {d: [float(v) for v in vs] for d, vs in sweep["per_direction"].items()},
        "success_rate": float(report["success_rate"]),
        "unified_by_direction": {d: float(c["success_rate"]) for d, c in report["unified"].items()},
        "recovery_time_s": float(report["recovery_time_s"]),
        "vel_error_mps": float(report["vel_error_mps"]),
        "fell_before_push": int(report["fell_before_push"]),
    }


AXES = ("v_x", "v_y", "ω_z")


def tracking_point(cells: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """A point's ``tracking`` list from ``track_one`` cells: the command, the mean velocity reached, the RMS
    errors and the falls of each."""
    return [
        {
            "command": [float(c) for c in cell["command"]],
            "mean_velocity": [float(v) for v in cell["mean_velocity"]],
            "rms_vel_error": float(cell["rms_vel_error"]),
            "rms_yaw_rate_error": float(cell["rms_yaw_rate_error"]),
            "fell": int(cell["fell"]),
            "envs": int(cell["envs"]),
        }
        for cell in cells
    ]


def _tracking_markdown(points: Sequence[Mapping[str, Any]]) -> list[str]:
    commands: list[tuple[float, ...]] = []
    for p in points:
        for t in p.get("tracking", ()):
            if tuple(t["command"]) not in commands:
                commands.append(tuple(t["command"]))
    if not commands:
        return []

    def cell(p: Mapping[str, Any], c: tuple[float, ...]) -> str:
        hit = [t for t in p.get("tracking", ()) if tuple(t["command"]) == c]
        if not hit:
            return "—"
        t, k = hit[0], primary_axis(c)
        fell = f", {t['fell']}/{t['envs']} fell" if t["fell"] else ""
        value = t["rms_vel_error"] if k is None else t["mean_velocity"][k]
        if value is None or not math.isfinite(value):  # every env fell before a step counted
            return f"all {t['envs']} fell"
        return f"planar RMS {value:.2f}{fell}" if k is None else f"{AXES[k]} {value:+.2f}{fell}"

    def name(c: tuple[float, ...]) -> str:
        return "(" + ", ".join(f"{v:g}" for v in c) + ")"

    return [
        "\nVelocity reached at held commands (nominal robot, no pushes; `eval.progress_track_commands`): the mean of "
        "the command's largest component after the first second.\n",
        "| env steps | " + " | ".join(name(c) for c in commands) + " |",
        "|---:|" + "---|" * len(commands),
        *(f"| {p['env_steps'] / 1e6:.2f}M | " + " | ".join(cell(p, c) for c in commands) + " |" for p in points),
    ]


def progress_markdown(doc: Mapping[str, Any]) -> str:
    """The summary table: one row per point, oldest first."""
    proto, points = doc["protocol"], doc["points"]
    dvs = list(points[0]["dv"]) if points else list(proto["dv_sweep_mps"])
    dirs = list(proto["directions"])
    head = [
        "# Push recovery during training (`adp eval progress`)\n",
        f"{proto['trials_per_cell']} trials per (direction, Δv) cell, directions {', '.join(dirs)}, pushes spread "
        f"over {proto.get('push_time_spread_s', 0.0)} s of the gait cycle; success = no fall in "
        f"{proto['post_window_s']} s after the push. Unified Δv = {proto['dv_unified_mps']} m/s.\n",
        "| env steps | checkpoint | "
        + " | ".join(f"success @ {v:g} m/s (%)" for v in dvs)
        + f" | {' / '.join(dirs)} @ {proto['dv_unified_mps']:g} m/s (%) | recovery time (s) | vel. error (m/s) |",
        "|---:|---|" + "---:|" * len(dvs) + "---|---:|---:|",
    ]
    rows = []
    for p in points:
        per = " / ".join(f"{100 * p['unified_by_direction'].get(d, math.nan):.0f}" for d in dirs)
        rows.append(
            f"| {p['env_steps'] / 1e6:.2f}M | {p['checkpoint']} | "
            + " | ".join(f"{100 * s:.1f}" for s in p["success_by_dv"])
            + f" | {per} | {p['recovery_time_s']:.2f} | {p['vel_error_mps']:.2f} |"
        )
    tail = _tracking_markdown(points)
    if doc.get("skipped"):
        tail += ["\nSkipped checkpoints:\n", *(f"- {s['checkpoint']}: {s['reason']}" for s in doc["skipped"])]
    return "\n".join([*head, *rows, *tail]) + "\n"


@dataclass
class ProgressWatcher:
    """Evaluates due checkpoints of ``run_dir`` (and of ``sources``, e.g. an archive of copied checkpoints)."""

    cfg: Config
    run_dir: Path
    out_dir: Path
    every: float = 2e6
    workers: int = 1
    sources: Sequence[Path] = ()
    progress_factory: Callable[[str, int], Progress] | None = None
    doc: dict[str, Any] = field(init=False)
    _steps_cache: dict[tuple[str, int, int], int] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        from common.eval import protocol as proto
        from services.eval.core import robot_mass

        timing = proto.Timing.from_config(self.cfg.eval, self.cfg.robot.control_dt)
        fresh = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "protocol": protocol_json(self.cfg, timing, robot_mass(self.cfg)),
            "settings_digest": settings_digest(self.cfg),
            "settings": progress_settings(self.cfg),
            "points": [],
            "skipped": [],
        }
        fresh = json.loads(json.dumps(jsonable(fresh)))  # as it reads back from the file
        self.doc = fresh
        self._failures: dict[int, int] = {}
        shutil.rmtree(self.out_dir / ".work", ignore_errors=True)  # copies left by a watcher that was killed
        path = self.out_dir / "progress.json"
        if path.is_file():
            try:
                old = json.loads(path.read_text())
                if (why := check_progress_doc(old)) is not None:
                    raise ValueError(why)
                if old.get("protocol") != fresh["protocol"] or not same_settings(old, self.cfg):
                    raise ValueError("written under other robot / env / eval settings")
                self.doc = {**fresh, "points": old["points"], "skipped": old["skipped"]}
            except (ValueError, TypeError, UnicodeDecodeError, RecursionError) as e:  # a broken or foreign file
                n = 0
                while (aside := path.with_name(f"progress.json.{n}.old")).exists():
                    n += 1
                path.rename(aside)
                log.warning("%s: %s; moved to %s and starting afresh", path, e, aside.name)

    @property
    def finished_steps(self) -> int:
        """The most env steps of a checkpoint taken or given up on (a skipped last checkpoint ends a watch too)."""
        seen = [int(p["env_steps"]) for p in self.doc["points"]]
        seen += [int(e["env_steps"]) for e in self.doc["skipped"] if isinstance(e.get("env_steps"), int)]
        return max(seen, default=-1)

    def _candidates(self) -> list[tuple[Path, int, int]]:
        """(path, iteration, env_steps) of every readable checkpoint not yet evaluated, one per iteration."""
        done = {int(p["iteration"]) for p in self.doc["points"]} | {
            int(s["iteration"]) for s in self.doc["skipped"] if "iteration" in s
        }
        seen: dict[int, tuple[Path, int, int]] = {}
        for d in [self.run_dir / "checkpoints", *self.sources]:
            for path in list_checkpoints(d):
                it = checkpoint_iteration(path)
                if it is None or it in done or it in seen:
                    continue
                steps = self._env_steps(path)
                if steps is not None:
                    seen[it] = (path, it, steps)
        return sorted(seen.values(), key=lambda c: c[2])

    def _env_steps(self, path: Path) -> int | None:
        try:
            st = path.stat()
            key = (str(path), st.st_mtime_ns, st.st_size)
            if key not in self._steps_cache:
                self._steps_cache[key] = checkpoint_env_steps(load_checkpoint(path))
            return self._steps_cache[key]
        except FileNotFoundError:  # rotated away by the learner since it was listed
            return None
        except CheckpointError as e:
            if not path.exists():  # rotated away while it was being read: not a bad file
                return None
            self._skip(path, checkpoint_iteration(path), str(e))
            return None

    def _skip(self, path: Path, iteration: int | None, reason: str, env_steps: int | None = None) -> None:
        log.warning("skipping %s: %s", path, reason)
        entry: dict[str, Any] = {"checkpoint": path.name, "reason": reason}
        if iteration is not None:
            entry["iteration"] = iteration
        if env_steps is not None:
            entry["env_steps"] = env_steps
        self.doc["skipped"].append(entry)
        self._write()

    def _write(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.doc["points"].sort(key=lambda p: p["env_steps"])
        atomic_write_text(self.out_dir / "progress.json", json.dumps(jsonable(self.doc), indent=2))
        atomic_write_text(self.out_dir / "progress.md", progress_markdown(self.doc))
        if self.doc["points"]:
            eval_plots.plot_push_progress(self.out_dir / "progress.png", self.doc)

    def pass_once(self, *, final_steps: float = math.inf) -> list[dict[str, Any]]:
        """Evaluate every checkpoint due now, and the newest one if it has ``final_steps`` env steps or more (the
        run's last checkpoint, however close to the point before); returns the new points."""
        cands = self._candidates()
        steps = [int(p["env_steps"]) for p in self.doc["points"]]
        due = due_checkpoints([(c[1], c[2]) for c in cands], steps, self.every)
        if cands and cands[-1][2] >= final_steps and len(cands) - 1 not in due:
            due.append(len(cands) - 1)
        new = []
        for i in due:
            path, it, env_steps = cands[i]
            point = self._evaluate(path, it, env_steps)
            if point is not None:
                new.append(point)
        return new

    def _evaluate(self, path: Path, iteration: int, env_steps: int) -> dict[str, Any] | None:
        work = self.out_dir / ".work"
        work.mkdir(parents=True, exist_ok=True)
        copy = work / path.name
        try:
            try:
                shutil.copyfile(path, copy)  # the learner may rotate the original away while we evaluate
            except FileNotFoundError:
                log.info("%s was rotated away before it could be copied", path)
                return None
            try:
                payload = load_checkpoint(copy)
            except CheckpointError as e:
                self._skip(path, iteration, str(e), env_steps)
                return None
            label = f"{env_steps / 1e6:.2f}M"
            point_dir = self.out_dir / "points" / path.stem
            try:
                doc = evaluate_push(
                    self.cfg,
                    [str(copy)],
                    point_dir,
                    workers=self.workers,
                    labels=[label],
                    progress_factory=self.progress_factory,
                    figure=False,
                )
            except Exception as e:  # a policy that does not fit the env, or a worker that died: not the watcher
                n = self._failures[iteration] = self._failures.get(iteration, 0) + 1
                reason = f"evaluation failed ({type(e).__name__}: {e})"
                if n >= MAX_FAILURES:
                    self._skip(path, iteration, f"{reason}, {n} times", env_steps)
                else:
                    log.warning("%s: %s; trying again at the next pass", path, reason)
                return None
            doc["checkpoints"][label]["checkpoint"] = str(path)  # the original, not the copy that is gone
            atomic_write_text(point_dir / "push.json", json.dumps(jsonable(doc), indent=2))
            point = progress_point(
                doc["checkpoints"][label], name=path.name, iteration=int(payload["iteration"]), env_steps=env_steps
            )
            if self.cfg.eval.progress_track_commands:
                try:
                    point["tracking"] = tracking_point(self._track(copy))
                except Exception as e:  # the push point stands without its tracking columns
                    why = f"{type(e).__name__}: {e}"
                    log.warning("%s: tracking failed (%s); the point has push trials only", path, why)
            self.doc["points"].append(point)
            self._write()
            return point
        finally:
            copy.unlink(missing_ok=True)

    def _track(self, checkpoint: Path) -> list[dict[str, Any]]:
        """``track_one`` (nominal, no pushes) at each of ``eval.progress_track_commands``, in this process."""
        from common.config import PROGRESS_TRACK_SETTLE_S
        from services.eval.track import track_one

        ev = self.cfg.eval
        return [
            track_one(
                self.cfg,
                str(checkpoint),
                command,
                randomise=False,
                envs=ev.progress_track_envs,
                duration_s=ev.progress_track_s,
                settle_s=PROGRESS_TRACK_SETTLE_S,
                seed=ev.seed,
            )
            for command in ev.progress_track_commands
        ]

    def watch(self, *, poll_s: float, until_steps: int, sleep: Callable[[float], None] = time.sleep) -> None:
        """Take points as checkpoints appear until one at ``until_steps`` env steps or more has been taken."""
        while True:
            self.pass_once(final_steps=until_steps)
            if self.finished_steps >= until_steps:
                return
            sleep(poll_s)
