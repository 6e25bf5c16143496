"""Pure metric reductions of the paper's evaluation (Sec. IV-A Table I, Sec. IV-B Table II / Fig. 5).

Push recovery: success per cell, J80 from a Δv sweep, recovery time under fixed thresholds, post-push RMS planar
velocity error, fixed penalties for fallen trials, direction averaging. Representation sensitivity: normalised
deviation d(t) from a reference distribution, fold change over the pre-push mean, peak fold change, 50 %-rise time,
post-push AUC and the pre/post separability ROC AUC (Mann-Whitney U). Numpy only; no env, no files.

Time convention (both parts): a post-push trace has sample ``k = 0`` observed one control step after the impulse,
so sample k sits at time (k + 1) * dt after the push. A full trace [T] has the push applied just before sample
``push_index``; samples < push_index are pre-push.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import rankdata

FloatArray = np.ndarray

# ---------------------------------------------------------------------------------------------------------------
# Push recovery (Sec. IV-A, Table I)


def success_rate(fallen: FloatArray) -> FloatArray:
    """Success = no termination in the post-push window: fraction of non-fallen trials, fallen [..., N] -> [...]."""
    f = np.asarray(fallen, dtype=bool)
    if f.shape[-1] < 1:
        raise ValueError("fallen must have at least one trial on its last axis")
    return 1.0 - f.mean(axis=-1)


def j80(
    magnitudes: Sequence[float] | FloatArray,
    success: FloatArray,
    *,
    mass: float,
    threshold: float = 0.8,
    contiguous: bool = True,
) -> float:
    """J80 = m * Δv for the largest swept Δv whose direction-averaged success rate is above ``threshold``.

    ``success`` is [D, M] (per direction, per magnitude) or [M] (already direction-averaged); ``magnitudes`` [M]
    must be increasing. "Above" is strict (> 0.8). With ``contiguous`` the sweep stops at the first magnitude that
    fails ("remains above 80 %"): a noisy pass at a larger Δv after a failure does not count. No passing
    magnitude gives 0.0.
    """
    mags = np.asarray(magnitudes, dtype=np.float64)  # [M]
    s = np.asarray(success, dtype=np.float64)
    rate = s.mean(axis=0) if s.ndim == 2 else s  # [M]
    if rate.shape != mags.shape:
        raise ValueError(f"success has {rate.shape} magnitudes, magnitudes has {mags.shape}")
    if np.any(np.diff(mags) <= 0):
        raise ValueError("magnitudes must be strictly increasing")
    passed = rate > threshold  # [M]
    if contiguous:
        fails = np.flatnonzero(~passed)
        passed = passed.copy()
        if fails.size:
            passed[fails[0] :] = False
    if not passed.any():
        return 0.0
    return float(mass * mags[np.flatnonzero(passed)[-1]])


def moving_average(x: FloatArray, steps: int) -> FloatArray:
    """Trailing moving average over the last axis (the first samples average what exists), [..., T] -> [..., T]."""
    a = np.asarray(x, dtype=np.float64)
    if steps <= 1:
        return a.copy()
    c = np.cumsum(a, axis=-1)
    out = c.copy()
    out[..., steps:] = c[..., steps:] - c[..., :-steps]
    n = np.minimum(np.arange(1, a.shape[-1] + 1), steps)  # samples in each window [T]
    return out / n


def recovery_time(
    vel_err: FloatArray,
    att_err: FloatArray,
    *,
    dt: float,
    vel_threshold: float | FloatArray,
    att_threshold: float | FloatArray,
    smooth_steps: int = 1,
) -> FloatArray:
    """Time after the push from which velocity AND attitude errors stay below their thresholds to the window end.

    Post-push traces [N, T] (sample k at (k + 1) dt). Both traces are first smoothed by a trailing moving average of
    ``smooth_steps`` samples (gait oscillation is not a failure to recover). If the last violating sample is j,
    the robot is recovered from (j + 1) dt on; no violation gives 0 s; a trial still violating at the last sample
    gets the window length T dt (censored: it stood but did not settle). Fallen trials: see ``apply_fall_penalty``.
    A threshold is one number, or one per trial [N] (``own_band``).
    """
    v = moving_average(vel_err, smooth_steps)  # [N, T]
    a = moving_average(att_err, smooth_steps)  # [N, T]
    if v.shape != a.shape:
        raise ValueError(f"vel_err {v.shape} and att_err {a.shape} must have the same shape")
    vt = np.asarray(vel_threshold, dtype=np.float64)[..., None]  # [] or [N] -> broadcasts over T
    at = np.asarray(att_threshold, dtype=np.float64)[..., None]
    bad = (v >= vt) | (a >= at)  # [N, T]
    T = bad.shape[-1]
    # index of the last violation + 1, 0 when none: reverse argmax finds the last True.
    last = T - np.argmax(bad[..., ::-1], axis=-1)  # [N]
    last = np.where(bad.any(axis=-1), last, 0)
    return last.astype(np.float64) * dt


def own_band(pre_err: FloatArray, threshold: float, smooth_steps: int = 1) -> FloatArray:
    """Per-trial recovery threshold: the larger of the fixed one and the worst the trial did unperturbed.

    band_i = max(threshold, max_t MA(pre_err_i)(t)), ``pre_err`` [N, T'] the error trace before the push, MA the
    trailing moving average of ``recovery_time``. Recovered against it = back within the trial's own pre-push
    band; a gait whose ripple already crosses the fixed threshold then does not count as never settling.
    """
    pre = moving_average(np.nan_to_num(np.asarray(pre_err, dtype=np.float64)), smooth_steps)  # [N, T']
    worst = pre.max(axis=-1) if pre.shape[-1] else np.zeros(pre.shape[:-1])  # [N]
    return np.maximum(float(threshold), worst)


def rms_velocity_error(vel_err: FloatArray) -> FloatArray:
    """Post-push RMS planar velocity tracking error: sqrt(mean_t |v_xy - v_xy^cmd|^2).

    ``vel_err`` is the planar error norm [N, T] or the error vector [N, T, 2]; returns [N].
    """
    e = np.asarray(vel_err, dtype=np.float64)
    sq = np.sum(e**2, axis=-1) if e.ndim == 3 else e**2  # [N, T]
    return np.sqrt(sq.mean(axis=-1))


def pooled_rms(err: FloatArray, valid: FloatArray) -> float:
    """sqrt(mean over the valid samples of |e|^2): ``err`` [T, E, k] error vectors, ``valid`` [T, E] bool; NaN if
    no sample is valid (every env fell before the first counted step)."""
    e = np.asarray(err, dtype=np.float64)
    m = np.asarray(valid, dtype=bool)
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(e[m] ** 2, axis=-1))))


def apply_fall_penalty(values: FloatArray, fallen: FloatArray, penalty: float) -> FloatArray:
    """Fallen trials get the fixed ``penalty`` in place of their metric, [N] -> [N]."""
    return np.where(np.asarray(fallen, dtype=bool), float(penalty), np.asarray(values, dtype=np.float64))


def direction_average(per_direction: Mapping[str, float] | Sequence[float]) -> float:
    """Equal-weight mean over push directions (each direction has the same number of trials in the protocol)."""
    vals = list(per_direction.values()) if isinstance(per_direction, Mapping) else list(per_direction)
    if not vals:
        raise ValueError("no directions to average")
    return float(np.mean(vals))


def cell_metrics(
    *,
    fallen: FloatArray,
    vel_err: FloatArray,
    att_err: FloatArray,
    dt: float,
    vel_threshold: float,
    att_threshold: float,
    smooth_steps: int,
    penalty_recovery_s: float,
    penalty_vel_mps: float,
    vel_band: FloatArray | None = None,
    att_band: FloatArray | None = None,
) -> dict[str, float]:
    """Table I metrics of one (direction, Δv) cell from post-push traces [N, T] and fall flags [N].

    Traces of fallen trials may hold anything after the fall (they are replaced by the penalties). With per-trial
    bands [N] (``own_band``), also ``recovery_time_own_band_s``: the recovery time against them, same penalty.
    """
    f = np.asarray(fallen, dtype=bool)  # [N]
    v = np.nan_to_num(np.asarray(vel_err, dtype=np.float64))  # [N, T]
    a = np.nan_to_num(np.asarray(att_err, dtype=np.float64))  # [N, T]
    rec = recovery_time(
        v, a, dt=dt, vel_threshold=vel_threshold, att_threshold=att_threshold, smooth_steps=smooth_steps
    )
    rms = rms_velocity_error(v)
    out = {
        "success_rate": float(success_rate(f)),
        "recovery_time_s": float(apply_fall_penalty(rec, f, penalty_recovery_s).mean()),
        "vel_error_mps": float(apply_fall_penalty(rms, f, penalty_vel_mps).mean()),
        "recovery_time_nonfallen_s": float(rec[~f].mean()) if (~f).any() else float("nan"),
        "trials": float(f.size),
    }
    if vel_band is not None and att_band is not None:
        own = recovery_time(v, a, dt=dt, vel_threshold=vel_band, att_threshold=att_band, smooth_steps=smooth_steps)
        out["recovery_time_own_band_s"] = float(apply_fall_penalty(own, f, penalty_recovery_s).mean())
    return out


# ---------------------------------------------------------------------------------------------------------------
# Representation sensitivity (Sec. IV-B, Table II, Fig. 5)


def normalized_deviation(x: FloatArray, mean: FloatArray, std: FloatArray) -> FloatArray:
    """d(t): RMS over feature dims of the z-score against a reference distribution, [..., T, F] -> [..., T].

    d = sqrt(mean_f ((x_f - mu_f) / sigma_f)^2). The RMS (not the sum) keeps d comparable across representations of
    different width; after normalisation by the pre-push mean only its shape matters.
    """
    xa = np.asarray(x, dtype=np.float64)
    mu = np.asarray(mean, dtype=np.float64)
    sd = np.asarray(std, dtype=np.float64)
    if xa.shape[-1] != mu.shape[-1] or mu.shape != sd.shape:
        raise ValueError(f"feature dim mismatch: x {xa.shape}, mean {mu.shape}, std {sd.shape}")
    if np.any(sd <= 0):
        raise ValueError("reference std must be positive (floor it)")
    return np.sqrt(np.mean(((xa - mu) / sd) ** 2, axis=-1))


def fold_change(d: FloatArray, push_index: int, pre_steps: int, min_baseline: float = 1e-12) -> FloatArray:
    """Each curve divided by its own pre-push mean over the ``pre_steps`` samples before the push, [N, T] -> [N, T].

    The baseline is floored at ``min_baseline`` (z-score units): a robot standing perfectly still matches a
    reference made of its own pre-push samples exactly (d = 0), which would make any fold change unbounded.
    """
    da = np.asarray(d, dtype=np.float64)
    if not 1 <= pre_steps <= push_index:
        raise ValueError(f"need 1 <= pre_steps <= push_index, got {pre_steps}, {push_index}")
    base = da[..., push_index - pre_steps : push_index].mean(axis=-1, keepdims=True)  # [N, 1]
    return da / np.maximum(base, max(min_baseline, 1e-12))


def peak_fold_change(curve: FloatArray, push_index: int, post_steps: int) -> float:
    """Maximum of a (median) fold-change curve [T] over the post-push window."""
    c = np.asarray(curve, dtype=np.float64)
    return float(c[push_index : push_index + post_steps].max())


def rise_time_50(curve: FloatArray, push_index: int, pre_steps: int, post_steps: int, dt: float) -> float:
    """50 %-rise time: first post-push time at which the curve reaches b + 0.5 (peak - b), b = pre-push mean.

    Sample push_index + k sits at (k + 1) dt after the push, so the fastest possible answer is one control step.
    """
    c = np.asarray(curve, dtype=np.float64)
    b = float(c[push_index - pre_steps : push_index].mean())
    post = c[push_index : push_index + post_steps]
    level = b + 0.5 * (float(post.max()) - b)
    k = int(np.argmax(post >= level))
    return (k + 1) * dt


def post_push_auc(curve: FloatArray, push_index: int, post_steps: int, dt: float) -> float:
    """Post-push AUC: excess over the pre-push baseline 1, integrated over the window, dt * sum_k (c_k - 1)."""
    c = np.asarray(curve, dtype=np.float64)
    return float(dt * np.sum(c[push_index : push_index + post_steps] - 1.0))


def roc_auc(negatives: ArrayLike, positives: ArrayLike) -> float:
    """ROC AUC = P(pos > neg) + 0.5 P(pos = neg), from the Mann-Whitney U statistic with average ranks for ties.

    U = R_pos - n_pos (n_pos + 1) / 2 with R_pos the rank sum of the positives in the pooled sample; AUC = U /
    (n_pos n_neg).
    """
    neg = np.asarray(negatives, dtype=np.float64).ravel()
    pos = np.asarray(positives, dtype=np.float64).ravel()
    if neg.size == 0 or pos.size == 0:
        raise ValueError("roc_auc needs at least one negative and one positive sample")
    ranks = rankdata(np.concatenate([neg, pos]))  # average ranks for ties
    u = ranks[neg.size :].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def separability_auc(fold: FloatArray, push_index: int, pre_steps: int, post_steps: int) -> float:
    """Pre/post separability: ROC AUC of pooled post-push samples (positives) against pre-push samples, [N, T]."""
    f = np.asarray(fold, dtype=np.float64)
    pre = f[..., push_index - pre_steps : push_index]
    post = f[..., push_index : push_index + post_steps]
    return roc_auc(pre, post)


def sensitivity_metrics(
    fold: FloatArray, *, push_index: int, pre_steps: int, post_steps: int, dt: float
) -> dict[str, float]:
    """Table II row of one representation from per-episode fold-change curves [N, T] (non-fallen episodes only).

    Peak, rise time and AUC are read off the median curve over episodes (the line of Fig. 5); the separability
    AUC pools every pre- and post-push sample of every episode.
    """
    f = np.asarray(fold, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] < 1:
        raise ValueError(f"fold must be [N>=1, T], got {f.shape}")
    med = np.median(f, axis=0)  # [T]
    return {
        "peak_fold_change": peak_fold_change(med, push_index, post_steps),
        "rise_time_50_ms": 1000.0 * rise_time_50(med, push_index, pre_steps, post_steps, dt),
        "post_push_auc": post_push_auc(med, push_index, post_steps, dt),
        "separability_auc": separability_auc(f, push_index, pre_steps, post_steps),
        "episodes": float(f.shape[0]),
    }


def median_iqr(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Median, 25th and 75th percentiles over the first axis, [N, T] -> 3 x [T] (NaNs of fallen tails ignored)."""
    a = np.asarray(x, dtype=np.float64)
    with warnings.catch_warnings():  # an all-NaN column (every trial fallen) is NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        q = np.nanpercentile(a, [50.0, 25.0, 75.0], axis=0)
    return q[0], q[1], q[2]


def uncensored_lengths(starts: np.ndarray, lengths: np.ndarray, *, max_steps: int, run_steps: int) -> np.ndarray:
    """The lengths of the episodes that started at step ``start`` <= ``run_steps - max_steps``: every one of them
    ended inside a run of ``run_steps`` (an episode lasts at most ``max_steps``). Keeping all finished episodes
    would over-count short ones, whose end is more likely to fall inside the run."""
    starts, lengths = np.asarray(starts), np.asarray(lengths)
    return lengths[starts <= run_steps - max_steps]


def binned_success(dv: np.ndarray, survived: np.ndarray, edges: Sequence[float]) -> list[dict[str, float]]:
    """Per |dv| bin [edges[i], edges[i+1]) (the last open above): trials, survived, their fraction (NaN if none)."""
    dv, survived = np.asarray(dv, float), np.asarray(survived, bool)
    out = []
    for i, lo in enumerate(edges):
        hi = edges[i + 1] if i + 1 < len(edges) else np.inf
        sel = (dv >= lo) & (dv < hi)
        n, k = int(sel.sum()), int(survived[sel].sum())
        out.append({"lo": float(lo), "hi": float(hi), "trials": n, "survived": k, "rate": k / n if n else np.nan})
    return out


def primary_axis(command: Sequence[float]) -> int | None:
    """The component of a command that its tracking row reports: the largest in size (v_x on a tie), None for the
    zero command."""
    sizes = [abs(float(c)) for c in command]
    return None if max(sizes) == 0.0 else sizes.index(max(sizes))


def reached_fraction(entry: Mapping[str, Any]) -> float:
    """The reached share of a tracking entry's primary component (1: as commanded, 0: not at all; nan for the
    zero command and for a cell with nothing reached, whose value is NaN or, read back from JSON, None)."""
    k = primary_axis(entry["command"])
    reached = None if k is None else entry["mean_velocity"][k]
    return float("nan") if k is None or reached is None else float(reached) / float(entry["command"][k])
