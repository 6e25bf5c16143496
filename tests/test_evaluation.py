"""The evaluation reductions (Table I / Table II metrics) against hand-computed synthetic cases."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from common.eval import metrics as ev


def test_success_rate_counts_non_fallen() -> None:
    # 1 of 4 fell -> 0.75; 0 of 2 -> 1.0
    assert ev.success_rate(np.array([0, 1, 0, 0])) == pytest.approx(0.75)
    assert ev.success_rate(np.array([[0, 0], [1, 1]])).tolist() == [1.0, 0.0]


def test_j80_hand_made_table() -> None:
    mags = [1.5, 2.0, 2.5, 3.0, 3.5]
    # rows = 4 directions, cols = magnitudes
    success = np.array(
        [
            [1.0, 1.0, 0.9, 0.8, 0.9],
            [1.0, 0.9, 0.9, 0.7, 0.9],
            [1.0, 0.9, 0.8, 0.7, 0.9],
            [1.0, 0.8, 0.7, 0.6, 0.9],
        ]
    )
    # direction means: 1.0, 0.9, 0.825, 0.7, 0.9 -> pass (> 0.8): T, T, T, F, T
    # contiguous: largest passing before the first failure is 2.5 -> J80 = 33.0 * 2.5 = 82.5
    assert ev.j80(mags, success, mass=33.0) == pytest.approx(82.5)
    # non-contiguous: largest passing anywhere is 3.5 -> 33.0 * 3.5 = 115.5 (the paper's ADP value)
    assert ev.j80(mags, success, mass=33.0, contiguous=False) == pytest.approx(115.5)
    # exactly 0.8 is not "above 80 %": mean of col 3 of the first row alone is 0.8
    assert ev.j80([3.0], np.array([0.8]), mass=33.0) == 0.0
    # nothing passes -> 0
    assert ev.j80(mags, np.zeros(5), mass=33.34) == 0.0
    # 99 N s at 3 m/s for a 33 kg robot (paper text)
    assert ev.j80([3.0], np.array([0.81]), mass=33.0) == pytest.approx(99.0)


def test_j80_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="magnitudes"):
        ev.j80([1.0, 2.0], np.ones(3), mass=1.0)
    with pytest.raises(ValueError, match="increasing"):
        ev.j80([2.0, 1.0], np.ones(2), mass=1.0)


def test_recovery_time_constructed_trace() -> None:
    dt = 0.02
    # velocity error above 0.3 until sample 4, then below; attitude error spikes once at sample 6
    vel = np.array([[2.0, 1.5, 1.0, 0.5, 0.31, 0.2, 0.1, 0.1, 0.1, 0.1]])
    att = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0]])
    # thresholds 0.3 m/s and 0.05 rad: violations at 0..4 (vel) and 6 (att); last violation j = 6
    # -> recovered from (6 + 1) * 0.02 = 0.14 s
    t = ev.recovery_time(vel, att, dt=dt, vel_threshold=0.3, att_threshold=0.05)
    assert t.tolist() == pytest.approx([0.14])
    # never violating -> 0; violating at the last sample -> the whole window 10 * 0.02 = 0.2 s
    t = ev.recovery_time(np.zeros((1, 10)), np.zeros((1, 10)), dt=dt, vel_threshold=0.3, att_threshold=0.05)
    assert t.tolist() == [0.0]
    t = ev.recovery_time(np.full((1, 10), 1.0), np.zeros((1, 10)), dt=dt, vel_threshold=0.3, att_threshold=0.05)
    assert t.tolist() == pytest.approx([0.2])


def test_recovery_time_smoothing() -> None:
    # an oscillating velocity error 0.5, 0.0, 0.5, 0.0 ... (gait-like) has a 2-sample mean 0.25 < 0.3 from
    # sample 1 on; sample 0 averages only itself (0.5) -> last violation j = 0 -> (0 + 1) * 0.1 = 0.1 s
    vel = np.array([[0.5, 0.0] * 5])
    att = np.zeros((1, 10))
    assert ev.recovery_time(
        vel, att, dt=0.1, vel_threshold=0.3, att_threshold=1.0, smooth_steps=2
    ).tolist() == pytest.approx([0.1])
    # unsmoothed, the last violation is sample 8 -> 0.9 s
    assert ev.recovery_time(vel, att, dt=0.1, vel_threshold=0.3, att_threshold=1.0).tolist() == pytest.approx([0.9])


def test_moving_average() -> None:
    # [1, 2, 3, 4] with 2 samples: [1, 1.5, 2.5, 3.5]
    assert ev.moving_average(np.array([1.0, 2.0, 3.0, 4.0]), 2).tolist() == pytest.approx([1.0, 1.5, 2.5, 3.5])


def test_rms_velocity_error_and_penalties() -> None:
    # norm trace [3, 4] -> sqrt((9 + 16) / 2) = sqrt(12.5) = 3.5355
    assert ev.rms_velocity_error(np.array([[3.0, 4.0]])).tolist() == pytest.approx([12.5**0.5])
    # vector trace [[3, 4], [0, 0]] -> norms^2 25, 0 -> sqrt(25 / 2) = 3.5355
    assert ev.rms_velocity_error(np.array([[[3.0, 4.0], [0.0, 0.0]]])).tolist() == pytest.approx([12.5**0.5])
    out = ev.apply_fall_penalty(np.array([1.0, 2.0, 3.0]), np.array([False, True, False]), 11.0)
    assert out.tolist() == [1.0, 11.0, 3.0]
    assert ev.direction_average({"+x": 1.0, "-x": 0.5, "+y": 0.0, "-y": 0.5}) == pytest.approx(0.5)


def test_cell_metrics_mixes_penalties() -> None:
    dt = 0.5
    fallen = np.array([False, True])
    vel = np.array([[1.0, 0.0, 0.0, 0.0], [np.nan, np.nan, np.nan, np.nan]])
    att = np.zeros((2, 4))
    m = ev.cell_metrics(
        fallen=fallen,
        vel_err=vel,
        att_err=att,
        dt=dt,
        vel_threshold=0.3,
        att_threshold=0.1,
        smooth_steps=1,
        penalty_recovery_s=11.0,
        penalty_vel_mps=3.0,
    )
    # success 1/2; trial 0 recovers after (0 + 1) * 0.5 = 0.5 s, trial 1 gets 11 -> mean 5.75
    # RMS of trial 0 = sqrt(1 / 4) = 0.5, trial 1 gets 3.0 -> mean 1.75
    assert m["success_rate"] == pytest.approx(0.5)
    assert m["recovery_time_s"] == pytest.approx(5.75)
    assert m["vel_error_mps"] == pytest.approx(1.75)
    assert m["recovery_time_nonfallen_s"] == pytest.approx(0.5)


def test_own_band_is_the_worse_of_the_fixed_threshold_and_the_smoothed_pre_push_trace() -> None:
    # trial 0: pre-push [0.1, 0.5, 0.1], MA over 2 -> [0.1, 0.3, 0.3], max 0.3 < 0.4 -> 0.4 (the fixed one)
    # trial 1: pre-push [0.2, 0.8, 0.6], MA over 2 -> [0.2, 0.5, 0.7], max 0.7 -> 0.7
    pre = np.array([[0.1, 0.5, 0.1], [0.2, 0.8, 0.6]])
    assert ev.own_band(pre, 0.4, smooth_steps=2).tolist() == pytest.approx([0.4, 0.7])
    assert ev.own_band(np.zeros((2, 0)), 0.4).tolist() == pytest.approx([0.4, 0.4])  # no pre-push samples


def test_recovery_time_takes_one_threshold_per_trial() -> None:
    # both trials' velocity errors [0.6, 0.5, 0.5, 0.1], dt 0.5: against 0.3 the last violation is sample 2
    # -> 1.5 s; against 0.55 (trial 1's band) only sample 0 violates -> 0.5 s
    vel = np.tile([0.6, 0.5, 0.5, 0.1], (2, 1))
    att = np.zeros((2, 4))
    t = ev.recovery_time(vel, att, dt=0.5, vel_threshold=np.array([0.3, 0.55]), att_threshold=np.array([1.0, 1.0]))
    assert t.tolist() == pytest.approx([1.5, 0.5])


def test_cell_metrics_reports_the_own_band_recovery_with_the_fall_penalty() -> None:
    # trial 0 as above with band 0.55 -> 0.5 s (1.5 s at the fixed 0.3); trial 1 fell -> 11 s: means 5.75 and 6.25
    cell = functools.partial(
        ev.cell_metrics,
        fallen=np.array([False, True]),
        vel_err=np.array([[0.6, 0.5, 0.5, 0.1], [np.nan] * 4]),
        att_err=np.zeros((2, 4)),
        dt=0.5,
        vel_threshold=0.3,
        att_threshold=0.1,
        smooth_steps=1,
        penalty_recovery_s=11.0,
        penalty_vel_mps=3.0,
    )
    m = cell(vel_band=np.array([0.55, 0.3]), att_band=np.array([0.1, 0.1]))
    assert m["recovery_time_s"] == pytest.approx(6.25)
    assert m["recovery_time_own_band_s"] == pytest.approx(5.75)
    assert "recovery_time_own_band_s" not in cell()  # no bands, no own-band figure


def test_normalized_deviation() -> None:
    # x = [3, 0] against mu = [1, 0], sigma = [1, 2]: z = [2, 0] -> sqrt((4 + 0) / 2) = sqrt(2)
    d = ev.normalized_deviation(np.array([[3.0, 0.0]]), np.array([1.0, 0.0]), np.array([1.0, 2.0]))
    assert d.tolist() == pytest.approx([2.0**0.5])
    with pytest.raises(ValueError, match="std"):
        ev.normalized_deviation(np.zeros((1, 2)), np.zeros(2), np.zeros(2))


def _synthetic_curve() -> np.ndarray:
    # pre-push 4 samples at 2.0, push before index 4, then 8, 14, 10, 6, 2, 2
    return np.array([[2.0, 2.0, 2.0, 2.0, 8.0, 14.0, 10.0, 6.0, 2.0, 2.0]])


def test_fold_change_peak_rise_auc() -> None:
    dt = 0.02
    fold = ev.fold_change(_synthetic_curve(), push_index=4, pre_steps=4)
    # divided by the pre-push mean 2.0 -> [1, 1, 1, 1, 4, 7, 5, 3, 1, 1]
    assert fold[0].tolist() == pytest.approx([1, 1, 1, 1, 4, 7, 5, 3, 1, 1])
    c = fold[0]
    # a baseline below the floor is floored: pre-push mean 0.01 with floor 0.1 -> 0.5 / 0.1 = 5
    floored = ev.fold_change(np.array([[0.01, 0.01, 0.5]]), push_index=2, pre_steps=2, min_baseline=0.1)
    assert floored[0].tolist() == pytest.approx([0.1, 0.1, 5.0])
    # peak over 6 post samples = 7
    assert ev.peak_fold_change(c, 4, 6) == pytest.approx(7.0)
    # 50 % level = 1 + 0.5 (7 - 1) = 4; first reached at k = 0 -> (0 + 1) * 20 ms = 20 ms
    assert ev.rise_time_50(c, 4, 4, 6, dt) == pytest.approx(0.02)
    # AUC = 0.02 * ((4-1) + (7-1) + (5-1) + (3-1) + 0 + 0) = 0.02 * 15 = 0.3
    assert ev.post_push_auc(c, 4, 6, dt) == pytest.approx(0.3)
    # a slower riser: [1, 1, 2, 3, 5] after a push at 2 with pre 2: level 1 + 0.5 * 4 = 3 reached at k = 1 -> 40 ms
    slow = np.array([1.0, 1.0, 2.0, 3.0, 5.0])
    assert ev.rise_time_50(slow, 2, 2, 3, dt) == pytest.approx(0.04)


def test_roc_auc_mann_whitney() -> None:
    # perfect separation -> 1; reversed -> 0
    assert ev.roc_auc([0.0, 1.0], [2.0, 3.0]) == pytest.approx(1.0)
    assert ev.roc_auc([2.0, 3.0], [0.0, 1.0]) == pytest.approx(0.0)
    # neg [1, 2, 3], pos [2, 4]: pairs pos > neg: 2 > 1 (1) + 2 = 2 (tie 0.5) + 4 > all (3) -> 4.5 of 6 = 0.75
    assert ev.roc_auc([1.0, 2.0, 3.0], [2.0, 4.0]) == pytest.approx(0.75)
    # all tied -> 0.5
    assert ev.roc_auc([1.0, 1.0], [1.0]) == pytest.approx(0.5)


def test_sensitivity_metrics_on_synthetic_episodes() -> None:
    dt = 0.02
    ep = _synthetic_curve()[0]
    # three episodes: the curve, the curve scaled by 2 (same fold change), and a flat one at 3.0
    d = np.stack([ep, 2.0 * ep, np.full(10, 3.0)])
    fold = ev.fold_change(d, push_index=4, pre_steps=4)
    # fold rows: [1,1,1,1,4,7,5,3,1,1] twice and all ones -> median = [1,1,1,1,4,7,5,3,1,1]
    m = ev.sensitivity_metrics(fold, push_index=4, pre_steps=4, post_steps=6, dt=dt)
    assert m["peak_fold_change"] == pytest.approx(7.0)
    assert m["rise_time_50_ms"] == pytest.approx(20.0)
    assert m["post_push_auc"] == pytest.approx(0.3)
    # separability: 12 pre samples all 1.0; 18 post samples: rows 0,1 have [4,7,5,3,1,1], row 2 six 1.0
    # post > pre: 2 * 4 = 8 samples strictly above -> 8 * 12 pairs = 96; ties: 10 post samples at 1.0 -> 0.5 * 120
    # = 60 -> AUC = (96 + 60) / (18 * 12) = 156 / 216 = 0.72222
    assert m["separability_auc"] == pytest.approx(156.0 / 216.0)
    assert m["episodes"] == 3.0


def test_median_iqr_ignores_nan() -> None:
    x = np.array([[1.0, np.nan], [2.0, 4.0], [3.0, 6.0], [4.0, np.nan], [5.0, 8.0]])
    med, lo, hi = ev.median_iqr(x)
    # col 0: 1..5 -> median 3, q25 2, q75 4; col 1: [4, 6, 8] -> 6, 5, 7
    assert med.tolist() == pytest.approx([3.0, 6.0])
    assert lo.tolist() == pytest.approx([2.0, 5.0])
    assert hi.tolist() == pytest.approx([4.0, 7.0])


def test_markdown_tables_and_plots(tmp_path: Path) -> None:
    from common.eval import plots as eval_plots

    # Table I: success 0.914 -> "91.4", J80 115.5, recovery 2.48, vel 0.84 (the paper's ADP row)
    row = {"success_rate": 0.914, "j80_ns": 115.5, "recovery_time_s": 2.48, "vel_error_mps": 0.84}
    assert "| ADP | 91.4 | 115.5 | 2.48 | 0.84 |" in eval_plots.table1_markdown({"ADP": row})
    t2 = {"peak_fold_change": 6.0, "rise_time_50_ms": 20.0, "post_push_auc": 3.9, "separability_auc": 1.0}
    assert "| Dynamics | 6.0× | 20 | 3.90 | 1.00 |" in eval_plots.table2_markdown({"Dynamics": t2})
    assert "n/a" in eval_plots.table1_markdown({"x": {**row, "recovery_time_s": float("nan")}})
    sweep = eval_plots.sweep_markdown([0.25, 1.5, 2.0], {"ADP": [1.0, 0.5, 0.0]})
    assert "| Method | 0.25 m/s | 1.5 m/s | 2.0 m/s |" in sweep and "| ADP | 100.0 | 50.0 | 0.0 |" in sweep
    t = np.arange(-5, 20) * 0.02
    rng = np.random.default_rng(0)
    s = {k: rng.normal(size=(6, t.size)) for k in ("vel_err", "att_err_deg", "roll_rate_dps", "pitch_rate_dps")}
    s["vel_err"][0, 10:] = np.nan  # a fallen trial
    files = [
        eval_plots.plot_recovery_timeseries(tmp_path / "f4.png", t, {"a": s, "b": s}, title="t", vel_threshold=0.3),
        eval_plots.plot_sensitivity(
            tmp_path / "f5.png", t, {"Dynamics": s["vel_err"], "Kinematic": s["att_err_deg"]}, title="t"
        ),
        eval_plots.plot_window_ablation(
            tmp_path / "f6.png",
            {"K=1": {"success": 0.28, "recovery_s": 8.0}, "K=8": {"success": 0.91, "recovery_s": 2.5}},
            lower_is_better=("recovery_s",),
        ),
    ]
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
