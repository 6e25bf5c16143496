"""The push-recovery protocol (paper Sec. IV-A/IV-B): the trial plan and the reduction of rollouts into reports.

A plan is a list of chunks, each a batch of envs with a push direction and magnitude per env; the rollouts
themselves run in ``services/eval/rollout.py`` (worker processes). This module turns the per-trial traces of the
chunks back into Table I (J80 sweep, unified-Δv metrics per direction), the Fig. 4 series and Table II / Fig. 5.
Same plan and seed -> same trials, for every checkpoint (common random numbers across the compared methods).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.config import EvalConfig
from common.eval import metrics as ev

# Push directions in the heading frame (x forward, y left), unit planar vectors; keys = the config's Direction.
DIRECTIONS: dict[str, tuple[float, float]] = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}


@dataclass(frozen=True)
class Timing:
    """Protocol timing in control steps. Every trial's trace is a window of ``total_steps`` steps with the push
    applied just before window step ``push_step``; trial t's window starts ``push_offsets(t)`` steps after its
    reset (``spread_steps`` = 0: every window starts at the reset)."""

    dt: float
    push_step: int
    post_steps: int
    smooth_steps: int
    spread_steps: int = 0

    @property
    def total_steps(self) -> int:
        return self.push_step + self.post_steps

    @staticmethod
    def from_config(ec: EvalConfig, dt: float) -> Timing:
        push = int(round(ec.push_time_s / dt))
        post = int(round(ec.post_window_s / dt))
        if push < 1 or post < 1:
            raise ValueError(f"eval.push_time_s and eval.post_window_s must each be >= one control step ({dt} s)")
        if not ec.push_time_spread_s >= 0.0:  # also refuses NaN
            raise ValueError(f"eval.push_time_spread_s must be >= 0, got {ec.push_time_spread_s}")
        return Timing(
            dt=dt,
            push_step=push,
            post_steps=post,
            smooth_steps=max(1, int(round(ec.smooth_s / dt))),
            spread_steps=int(round(ec.push_time_spread_s / dt)),
        )


def push_offsets(trial: np.ndarray, trials: int, spread_steps: int) -> np.ndarray:
    """Control steps by which each trial's push comes later than ``push_step``: floor((t + 0.5) / n * S) for
    trial t of n, a stratified sweep of the span S (the same offset for trial t in every cell and checkpoint,
    so directions, magnitudes and methods meet the same gait phases). [E] int64, each in [0, S)."""
    t = np.asarray(trial, np.int64)
    if trials < 1 or np.any(t < 0) or np.any(t >= trials):
        raise ValueError(f"trial indices must lie in [0, {trials})")
    return ((2 * t + 1) * int(spread_steps)) // (2 * trials)  # = floor((t + 0.5) / n * S), exactly in integers


def cells(ec: EvalConfig) -> list[tuple[str, float]]:
    """(direction, Δv) cells: the J80 sweep plus the unified magnitude (once, if it is not already swept).
    ``eval.directions`` are checked against the config's Direction Literal when the config is read."""
    mags = sorted({float(m) for m in ec.dv_sweep} | {float(ec.dv_unified)})
    return [(d, m) for d in ec.directions for m in mags]


def plan_chunks(ec: EvalConfig, *, envs_per_chunk: int, sensitivity: bool = False) -> list[dict[str, Any]]:
    """Chunks of at most ``envs_per_chunk`` trials: each {chunk, seed, cell [E], direction [E], dv [E], trial [E],
    features}; ``features`` asks the rollout to record z_t and joint states (the sensitivity cell only)."""
    if ec.trials < 1 or envs_per_chunk < 1:
        raise ValueError("eval.trials and eval.envs_per_worker must be >= 1")
    rows = [(c, d, m, t) for c, (d, m) in enumerate(cells(ec)) for t in range(ec.trials)]
    chunks: list[dict[str, Any]] = []
    for i, start in enumerate(range(0, len(rows), envs_per_chunk)):
        part = rows[start : start + envs_per_chunk]
        feats = sensitivity and any(d == ec.sens_direction and m == float(ec.dv_unified) for _, d, m, _ in part)
        chunks.append(
            {
                "chunk": i,
                "seed": int(np.random.SeedSequence([ec.seed, i]).generate_state(1)[0]),
                "cell": np.array([r[0] for r in part], np.int64),
                "direction": [r[1] for r in part],
                "dv": np.array([r[2] for r in part], np.float64),
                "trial": np.array([r[3] for r in part], np.int64),
                "features": bool(feats),
            }
        )
    return chunks


def merge_chunks(chunks: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Concatenate chunk results over trials: arrays [E_chunk, ...] -> [N, ...], plus the plan columns.

    The feature arrays ``z`` [n, T, 16] and ``qj`` [n, T, 58] exist only for chunks that recorded them; their
    trial rows are kept in ``z_rows`` [n].
    """
    out: dict[str, Any] = {
        "cell": np.concatenate([c["cell"] for c in chunks]),
        "direction": [d for c in chunks for d in c["direction"]],
        "dv": np.concatenate([c["dv"] for c in chunks]),
    }
    for k in ("fall_step", "vel_err", "att_err", "roll_rate", "pitch_rate"):
        out[k] = np.concatenate([np.asarray(r[k]) for r in results])
    rows, z, qj, offset = [], [], [], 0
    for c, r in zip(chunks, results, strict=True):
        n = len(c["dv"])
        if "z" in r:
            rows.append(np.arange(offset, offset + n))
            z.append(np.asarray(r["z"]))
            qj.append(np.asarray(r["qj"]))
        offset += n
    if rows:
        out["z_rows"], out["z"], out["qj"] = np.concatenate(rows), np.concatenate(z), np.concatenate(qj)
    return out


def _mask_after_fall(x: np.ndarray, fall_step: np.ndarray) -> np.ndarray:
    """NaN every sample at or after a trial's fall (those belong to the auto-reset episode), x [N, T]."""
    t = np.arange(x.shape[1])[None, :]
    out = np.asarray(x, dtype=np.float64).copy()
    out[(fall_step[:, None] >= 0) & (t >= fall_step[:, None])] = np.nan
    return out


def fall_time_after_push(fall_step: np.ndarray, push_step: int, dt: float) -> float:
    """Median time from the push to the fall over the trials that fell after it, in s (NaN: none did). Step k
    ends (k - push_step + 1) dt after the push, as in ``timeseries``."""
    f = np.asarray(fall_step, np.int64)
    after = f[f >= push_step]
    return float(np.median((after - push_step + 1) * dt)) if after.size else float("nan")


def push_report(run: Mapping[str, Any], ec: EvalConfig, timing: Timing, *, mass: float) -> dict[str, Any]:
    """Table I quantities of one checkpoint from its merged rollouts.

    ``run`` holds fall_step [N] (-1: no fall), vel_err / att_err [N, T] over the whole trial. A fall before the push
    counts as a failure of its cell (reported separately as ``fell_before_push``).
    """
    fall = np.asarray(run["fall_step"], np.int64)
    fallen = fall >= 0
    p, post = timing.push_step, timing.post_steps
    vel = np.asarray(run["vel_err"], np.float64)[:, p : p + post]
    att = np.asarray(run["att_err"], np.float64)[:, p : p + post]
    dirs = np.array(run["direction"])
    dvs = np.asarray(run["dv"], np.float64)
    mags = [float(m) for m in ec.dv_sweep]
    sweep_dir = {d: [float(ev.success_rate(fallen[(dirs == d) & (dvs == m)])) for m in mags] for d in ec.directions}
    sweep_avg = [ev.direction_average([sweep_dir[d][j] for d in ec.directions]) for j in range(len(mags))]
    pre = slice(max(0, p - int(round(1.0 / timing.dt))), p)  # the unperturbed second before the push
    vel_pre = np.asarray(run["vel_err"], np.float64)[:, pre]
    att_pre = np.asarray(run["att_err"], np.float64)[:, pre]
    unified: dict[str, dict[str, float]] = {}
    for d in ec.directions:
        sel = (dirs == d) & (dvs == float(ec.dv_unified))
        unified[d] = ev.cell_metrics(
            vel_band=ev.own_band(vel_pre[sel], ec.vel_threshold_mps, timing.smooth_steps),
            att_band=ev.own_band(att_pre[sel], float(np.deg2rad(ec.att_threshold_deg)), timing.smooth_steps),
            fallen=fallen[sel],
            vel_err=vel[sel],
            att_err=att[sel],
            dt=timing.dt,
            vel_threshold=ec.vel_threshold_mps,
            att_threshold=np.deg2rad(ec.att_threshold_deg),
            smooth_steps=timing.smooth_steps,
            penalty_recovery_s=ec.penalty_recovery_s,
            penalty_vel_mps=ec.penalty_vel_mps,
        )
        unified[d]["fall_time_s"] = fall_time_after_push(fall[sel], p, timing.dt)
    # sanity of the thresholds: the unperturbed second before the push should already count as "recovered"
    ok = ~fallen
    pre_rec = ev.recovery_time(
        vel_pre[ok],
        att_pre[ok],
        dt=timing.dt,
        vel_threshold=ec.vel_threshold_mps,
        att_threshold=np.deg2rad(ec.att_threshold_deg),
        smooth_steps=timing.smooth_steps,
    )
    return {
        "success_rate": ev.direction_average([unified[d]["success_rate"] for d in ec.directions]),
        "j80_ns": ev.j80(mags, np.array(sweep_avg), mass=mass) if mags else float("nan"),
        "recovery_time_s": ev.direction_average([unified[d]["recovery_time_s"] for d in ec.directions]),
        "recovery_time_own_band_s": ev.direction_average(
            [unified[d]["recovery_time_own_band_s"] for d in ec.directions]
        ),
        "vel_error_mps": ev.direction_average([unified[d]["vel_error_mps"] for d in ec.directions]),
        "unified": unified,
        "sweep": {"dv": mags, "success_rate": sweep_avg, "per_direction": sweep_dir},
        "fell_before_push": int(np.sum(fallen & (fall < p))),
        "prepush_within_thresholds": float(np.mean(pre_rec == 0.0)) if pre_rec.size else float("nan"),
    }


def timeseries(run: Mapping[str, Any], ec: EvalConfig, timing: Timing, direction: str) -> dict[str, np.ndarray]:
    """Fig. 4 series of the unified push in ``direction``: t [T'] (s after the push) and [N, T'] traces, NaN after
    falls; errors in m/s and degrees, rates in deg/s."""
    sel = (np.array(run["direction"]) == direction) & (np.asarray(run["dv"]) == float(ec.dv_unified))
    fall = np.asarray(run["fall_step"], np.int64)[sel]
    p = timing.push_step
    lo = max(0, p - int(round(ec.plot_pre_s / timing.dt)))
    hi = min(timing.total_steps, p + int(round(ec.plot_post_s / timing.dt)))
    t = (np.arange(lo, hi) - p + 1) * timing.dt  # sample k sits (k - p + 1) dt after the push

    def cut(key: str, scale: float) -> np.ndarray:
        return _mask_after_fall(np.asarray(run[key], np.float64)[sel], fall)[:, lo:hi] * scale

    deg = float(np.rad2deg(1.0))
    return {
        "t": t,
        "vel_err": cut("vel_err", 1.0),
        "att_err_deg": cut("att_err", deg),
        "roll_rate_dps": cut("roll_rate", deg),
        "pitch_rate_dps": cut("pitch_rate", deg),
    }


def sensitivity_curves(
    runs: Mapping[str, Mapping[str, Any]],
    dyn_refs: Mapping[str, tuple[np.ndarray, np.ndarray]],
    ec: EvalConfig,
    timing: Timing,
) -> dict[str, np.ndarray]:
    """Per-episode fold-change curves d(t) / pre-push mean, pooled over the non-fallen episodes of all runs.

    d_dyn: z_t (eq. 4, command and tracking error excluded) against ``dyn_refs[name]`` = (mean [16], std [16]).
    d_kin: joint positions and velocities [58] against the statistics of the pre-push (unperturbed walking)
    samples of the same pooled episodes. Returns {'Dynamics': [N, T], 'Kinematic': [N, T], 't': [T]}.
    """
    pre = int(round(ec.sens_pre_s / timing.dt))
    p = timing.push_step
    if pre > p:
        raise ValueError(f"eval.sens_pre_s ({ec.sens_pre_s}) exceeds eval.push_time_s ({ec.push_time_s})")
    d_dyn, qj = [], []
    for name, run in runs.items():
        if "z" not in run:
            raise ValueError(f"run '{name}' recorded no dynamics features (sensitivity needs features=True)")
        rows = np.asarray(run["z_rows"])
        fall = np.asarray(run["fall_step"], np.int64)[rows]
        sel = (
            (np.array(run["direction"])[rows] == ec.sens_direction)
            & (np.asarray(run["dv"])[rows] == float(ec.dv_unified))
            & (fall < 0)
        )
        mean, std = dyn_refs[name]
        d_dyn.append(ev.normalized_deviation(np.asarray(run["z"])[sel], mean, std))  # [n, T]
        qj.append(np.asarray(run["qj"], np.float64)[sel])  # [n, T, 58]
    if not d_dyn or sum(len(x) for x in d_dyn) == 0:
        raise ValueError("no non-fallen episodes to pool for the sensitivity analysis")
    dyn = np.concatenate(d_dyn)
    q = np.concatenate(qj)
    ref = q[:, p - pre : p].reshape(-1, q.shape[-1])
    kin = ev.normalized_deviation(q, ref.mean(0), np.maximum(ref.std(0), 1e-2))
    t = (np.arange(q.shape[1]) - p + 1) * timing.dt
    floor = ec.sens_min_baseline
    return {"Dynamics": ev.fold_change(dyn, p, pre, floor), "Kinematic": ev.fold_change(kin, p, pre, floor), "t": t}


def sensitivity_table(curves: Mapping[str, np.ndarray], ec: EvalConfig, timing: Timing) -> dict[str, dict[str, float]]:
    """Table II rows {'Kinematic': ..., 'Dynamics': ...} from ``sensitivity_curves`` output."""
    pre = int(round(ec.sens_pre_s / timing.dt))
    post = min(int(round(ec.sens_post_s / timing.dt)), timing.post_steps)
    return {
        name: ev.sensitivity_metrics(
            curves[name], push_index=timing.push_step, pre_steps=pre, post_steps=post, dt=timing.dt
        )
        for name in ("Kinematic", "Dynamics")
    }


def dyn_reference(
    windows: np.ndarray,
    commands: np.ndarray,
    command: Sequence[float] | np.ndarray,
    *,
    K: int,
    xi_dim: int,
    std_floor: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Frame-level z_t reference (mean [16], std [16]) from the reference windows of the command nearest to
    ``command``: every frame of every such window, command and tracking-error columns dropped."""
    from common.prior.features import Z_DIM

    c = np.asarray(commands, np.float64)
    dist = np.linalg.norm(c - np.asarray(command, np.float64), axis=1)
    near = dist <= dist.min() + 1e-6
    frames = np.asarray(windows, np.float64)[near].reshape(-1, K, xi_dim)[..., :Z_DIM].reshape(-1, Z_DIM)
    return frames.mean(0), np.maximum(frames.std(0), std_floor)
