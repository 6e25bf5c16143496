"""The run report: JSON-lines logs that survive a torn line, the discriminator's rounds on the learner's x axis,
and the PNG / summary a run directory gets."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from common.store.jsonl import JsonlLog, read_rows
from services.stack import report


def test_jsonl_log_ends_a_torn_line_and_writes_non_finite_as_null(tmp_path: Path) -> None:
    path = tmp_path / "m.jsonl"
    path.write_bytes(b'{"a": 1}\n{"a": 2, "b"')  # a crash mid-write
    log = JsonlLog(path)
    log.append({"a": 3, "x": math.nan, "y": math.inf, "s": "ok"})
    log.append({"a": 4})
    assert path.read_bytes().count(b"\n") == 4  # the torn line was ended, then two whole rows
    rows = list(read_rows(path))
    assert [r["a"] for r in rows] == [1, 3, 4]
    assert rows[1] == {"a": 3, "x": None, "y": None, "s": "ok"}


def test_disc_rounds_are_placed_at_the_learners_env_steps() -> None:
    learner = [{"time": 100.0, "learner/env_steps_total": 1000}, {"time": 200.0, "learner/env_steps_total": 3000}]
    disc = [
        {"time": 50.0, "disc/auc": 0.9},  # before the first learner row: left out
        {"time": 150.0, "disc/auc": 0.8, "disc/d_ref_mean": 0.5, "disc/d_policy_mean": -0.7, "disc/loss": 1.0},
        {"time": 200.0, "disc/auc": 1.0},
        {"time": 250.0, "disc/auc": 0.7},  # after the last: left out
    ]
    out = report.disc_rounds_on_steps(learner, disc)
    assert out == [
        {
            "learner/env_steps_total": 2000.0,
            "disc_round/auc": 0.8,
            "disc_round/d_ref_mean": 0.5,
            "disc_round/d_policy_mean": -0.7,
        },
        {"learner/env_steps_total": 3000.0, "disc_round/auc": 1.0},
    ]
    assert report.disc_rounds_on_steps([], disc) == []


def test_finalise_run_plots_the_discriminator_rounds_panel(tmp_path: Path) -> None:
    rows = [
        {
            "iteration": i,
            "time": 10.0 * i,
            "learner/env_steps_total": 3072 * i,
            "episode/length": 50.0 + i,
            "reward/r_D": 0.5 - 0.01 * i,
        }
        for i in range(1, 30)
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    disc = tmp_path / "disc" / "metrics.jsonl"
    JsonlLog(disc).append({"version": 1, "time": 55.0, "disc/auc": 0.99})
    out = report.finalise_run(tmp_path)
    png, md = out["learning_curves"], out["summary"]
    assert png is not None and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert md is not None and "environment steps**: 89,088" in md.read_text()
    without = tmp_path / "no_disc.png"
    report.plot_learning_curves(rows, without)
    assert png.stat().st_size != without.stat().st_size  # the extra panel is drawn


def test_compare_runs_bins_medians_at_equal_env_steps(tmp_path: Path) -> None:
    """Two synthetic runs: run A's episode length is 50 control steps (1 s) below 2M env steps and 500 (10 s)
    above, run B's 100 (2 s) throughout and only to 3M; bins of 2M; a bin with fewer than 5 rows is left empty."""
    a = [
        {"learner/env_steps_total": s, "episode/length": 50.0 if s < 2e6 else 500.0}
        for s in range(0, 4_000_000, 100_000)
    ]
    b = [{"learner/env_steps_total": s, "episode/length": 100.0, "ppo/kl": 0.01} for s in range(0, 3_000_000, 100_000)]
    b.append({"learner/env_steps_total": 4_100_000, "episode/length": 9999.0})  # one row past 4M: no bin
    png, table = report.compare_runs(
        {"A": a, "B": b}, tmp_path / "c.png", control_dt={"A": 0.02, "B": 0.02}, bin_steps=2e6
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| 0–2M | A | 1.0 |" in table and "| 2–4M | A | 10.0 |" in table
    assert "| 0–2M | B | 2.0 | 0.0100 |" in table and "| 2–4M | B | 2.0 | 0.0100 |" in table
    assert "4–6M" not in table and "200.0" not in table
    edges = [0.0, 2e6, 4e6, 6e6]
    med = report.binned_medians(b, "episode/length", np.array(edges))
    assert med[0] == 100.0 and med[1] == 100.0 and math.isnan(med[2])


def test_push_trials_are_pooled_per_bin_not_medians_of_fractions(tmp_path: Path) -> None:
    """Bin 0-1M: rows of (fraction, trials) (0, 4) x 3, (0.5, 2), (1.0, 10): pooled (0 + 1 + 10) / (12 + 2 + 10) =
    11 / 24 = 0.458, where the median of the fractions is 0.25; a row without trials or with NaN counts nothing. Bin
    1-2M holds 3 trials, under the 5 needed: empty."""
    rows = [
        {"learner/env_steps_total": 100_000 * i, "episode/push_success": 0.0, "episode/push_trials": 4}
        for i in range(3)
    ]
    rows += [
        {"learner/env_steps_total": 400_000, "episode/push_success": 0.5, "episode/push_trials": 2},
        {"learner/env_steps_total": 500_000, "episode/push_success": 1.0, "episode/push_trials": 10},
        {"learner/env_steps_total": 600_000, "episode/push_success": float("nan"), "episode/push_trials": 7},
        {"learner/env_steps_total": 700_000, "episode/push_success": 1.0},  # no trial count: not weighed
        {"learner/env_steps_total": 1_200_000, "episode/push_success": 1.0, "episode/push_trials": 3},
    ]
    pooled = report.binned_pooled(rows, "episode/push_success", "episode/push_trials", np.array([0.0, 1e6, 2e6]))
    assert pooled[0] == pytest.approx(11 / 24) and math.isnan(pooled[1])
    assert report.binned_medians(rows, "episode/push_success", np.array([0.0, 1e6]))[0] == 0.25  # what it replaces
    _, table = report.compare_runs({"A": rows}, tmp_path / "p.png", control_dt={"A": 0.02}, bin_steps=1e6)
    assert "| 0–1M | A | 0.46 |" in table
    # per direction the same way: back trials (0, 3) and (1, 1) pool to 1 / 4, under 5 trials: empty; with (1, 2)
    back = [
        {"learner/env_steps_total": s, "episode/push_success_back": f, "episode/push_trials_back": t}
        for s, f, t in ((0, 0.0, 3), (1, 1.0, 1), (2, 1.0, 2))
    ]
    _, table = report.compare_runs({"B": back}, tmp_path / "b.png", control_dt={"B": 0.02}, bin_steps=1e6)
    assert "-x (back) push trials survived" in table and "| 0–1M | B | 0.50 |" in table


def test_mode_quality_is_pooled_over_its_steps_and_has_its_own_panel(tmp_path: Path) -> None:
    """Per command mode, the bin's quality is the step-weighted mean: turn rows (q, steps) (0.2, 300), (0.8, 100)
    pool to (60 + 80) / 400 = 0.35, where their median is 0.5; walk (0.9, 1000) x 2 gives 0.9."""
    rows = [
        {"learner/env_steps_total": 1_000, "episode/mode_quality_turn": 0.2, "episode/mode_steps_turn": 300},
        {"learner/env_steps_total": 2_000, "episode/mode_quality_turn": 0.8, "episode/mode_steps_turn": 100},
        *(
            {"learner/env_steps_total": s, "episode/mode_quality_walk": 0.9, "episode/mode_steps_walk": 1000}
            for s in (3_000, 4_000)
        ),
    ]
    _, table = report.compare_runs({"A": rows}, tmp_path / "m.png", control_dt={"A": 0.02}, bin_steps=1e6)
    head, _, row = table.splitlines()
    assert "q, walk commands" in head and "q, turn commands" in head and "lateral" not in head
    assert row == "| 0–1M | A | 0.900 | 0.350 |"  # walk before turn: env.command_mode_order
    rows = [{**r, "episode/length": 100.0} for r in rows]
    with_modes = report.plot_learning_curves(rows, tmp_path / "with.png")
    plain = [{k: v for k, v in r.items() if "mode_" not in k} for r in rows]
    without = report.plot_learning_curves(plain, tmp_path / "w.png")
    assert with_modes is not None and without is not None
    assert with_modes.stat().st_size != without.stat().st_size  # the per-mode panel is drawn


def test_largest_push_comes_from_the_level_that_sets_it_in_each_mode() -> None:
    rows = [
        {"episode/curriculum_level": 0.5, "episode/push_level": 0.1},
        {"episode/curriculum_level": 0.2},  # a chunk that reported no push level
        {"other": 1.0},
    ]
    level = report.with_largest_push(rows, push_curriculum="level", dv_start=0.0, dv_end=3.0)
    lp = report.LARGEST_PUSH
    assert level[0][lp] == 1.5 and level[1][lp] == pytest.approx(0.6) and lp not in level[2]  # 3.0 x level
    succ = report.with_largest_push(rows, push_curriculum="success", dv_start=0.5, dv_end=3.0)
    assert succ[0][report.LARGEST_PUSH] == 0.75 and report.LARGEST_PUSH not in succ[1]  # 0.5 + 2.5 x 0.1
    assert report.LARGEST_PUSH not in rows[0]  # the caller's rows are not changed
    q = report.with_instant_quality(
        [{"episode/tracking_quality": 0.17}, {"episode/tracking_quality": 0.6, report.INSTANT_QUALITY: 0.2}, {}]
    )
    assert [r.get(report.INSTANT_QUALITY) for r in q] == [0.17, 0.2, None]  # an old run's q was the instant one


def test_read_metrics_reads_a_committed_gzipped_log(tmp_path: Path) -> None:
    import gzip

    with gzip.open(tmp_path / "metrics.jsonl.gz", "wt") as f:
        f.write(json.dumps({"a": 1}) + "\n{torn\n" + json.dumps({"a": 2}) + "\n")
    assert report.read_metrics(tmp_path / "metrics.jsonl") == [{"a": 1}, {"a": 2}]
    assert report.read_metrics(tmp_path / "absent.jsonl") == []


def test_only_runs_from_before_the_smoothed_quality_are_mapped(tmp_path: Path) -> None:
    from cli.eval_cmd import _quality_was_instant

    old, new, off = (tmp_path / f"{n}.toml" for n in ("old", "new", "off"))
    old.write_text("[env]\ncommand_curriculum_up = 0.6\n")
    new.write_text("[env]\ncommand_curriculum_smooth_s = 0.5\n")
    off.write_text("[env]\ncommand_curriculum_smooth_s = 0.0\n")
    assert _quality_was_instant(old) and _quality_was_instant(off) and not _quality_was_instant(new)
    assert not _quality_was_instant(tmp_path / "missing.toml")


def test_odd_rows_and_a_cut_log_neither_stop_the_report_nor_lose_the_good_rows(tmp_path: Path) -> None:
    """Each of these made finalise_run, and with it the end of ``adp up``, raise: a step count logged as null (a
    NaN), as text or as 1e300 (a comparison's bins then fill memory), a line nested past the stack, a row without
    the step key of the last row; and a .gz cut short lost every row read before the cut."""
    import gzip

    good = [{"iteration": i, "time": 100.0 + i, "env_steps": 1000 * i, "episode/length": 10.0 + i} for i in range(1, 9)]
    odd: list[object] = [
        {"iteration": 9, "time": None, "env_steps": None, "episode/length": 5.0},
        {"iteration": 10, "time": "late", "env_steps": "many", "episode/length": 5.0},
        {"iteration": 11, "time": 111.0, "env_steps": 1e300, "episode/length": 5.0},
        {"iteration": 12, "time": 112.0, "episode/length": 5.0},
    ]
    lines = [json.dumps(r) for r in good[:4]] + ["[" * 100_000] + [json.dumps(r) for r in odd + good[4:]]
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    rows = report.read_metrics(run / "metrics.jsonl")
    assert len(rows) == 12 and [r["iteration"] for r in rows if "env_steps" in r] == list(range(1, 9))
    assert all("time" not in r for r in rows if r["iteration"] in (9, 10))  # the odd values go, the row stays
    paths = report.finalise_run(run)
    assert paths["summary"] is not None and paths["learning_curves"] is not None
    summary = (run / "summary.md").read_text()
    assert "**environment steps**: 8,000" in summary and "**wall time**: 7 s" in summary  # 101 .. 108
    # the table comes from the good rows, though the newest row lacks the step key (it blanked every bin)
    rows.append({"iteration": 13, "time": 113.0, "episode/length": 5.0})
    _, table = report.compare_runs({"r": rows}, tmp_path / "c.png", control_dt={"r": 1.0}, bin_steps=10_000)
    assert "| 0–0.01M | r | 14.5 |" in table  # median of 11 .. 18
    with pytest.raises(ValueError, match="more than"):  # what 1e300 steps would have asked for, refused plainly
        report.compare_runs({"r": rows}, tmp_path / "c.png", control_dt={"r": 0.02}, bin_steps=0.1)
    with pytest.raises(ValueError, match="finite"):
        report.compare_runs({"r": rows}, tmp_path / "c.png", control_dt={"r": 0.02}, bin_steps=math.nan)
    # a committed log cut short keeps the rows before the cut
    blob = gzip.compress(("\n".join(json.dumps(r) for r in good * 200) + "\n").encode())
    (tmp_path / "cut.jsonl.gz").write_bytes(blob[: len(blob) // 2])
    kept = list(read_rows(tmp_path / "cut.jsonl.gz"))
    assert 0 < len(kept) < 1600 and kept == (good * 200)[: len(kept)]
    (tmp_path / "foreign.jsonl.gz").write_bytes(b"not gzip at all\n")
    assert list(read_rows(tmp_path / "foreign.jsonl.gz")) == []
