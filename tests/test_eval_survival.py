"""``adp eval survival`` (services/eval/survival.py): episode lengths, falls and push trials in training conditions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.eval.metrics import binned_success, uncensored_lengths


def test_uncensored_lengths_keep_the_episodes_that_surely_ended() -> None:
    # a 100-step run, episodes of at most 40 steps: only those that started at step <= 60 must have ended in it
    starts = np.array([0, 30, 60, 61, 90])
    lengths = np.array([30, 30, 40, 10, 10])
    np.testing.assert_array_equal(uncensored_lengths(starts, lengths, max_steps=40, run_steps=100), [30, 30, 40])
    assert uncensored_lengths(np.zeros(0), np.zeros(0), max_steps=40, run_steps=100).size == 0


def test_binned_success_hand_counted() -> None:
    dv = np.array([0.3, 0.4, 1.2, 1.4, 1.6, 5.0])
    ok = np.array([True, False, True, True, False, False])
    bins = binned_success(dv, ok, (0.25, 1.0, 1.5))
    assert [(b["trials"], b["survived"]) for b in bins] == [(2, 1), (2, 2), (2, 0)]  # the last bin is open above
    assert [b["rate"] for b in bins] == [0.5, 1.0, 0.0] and bins[-1]["hi"] == float("inf")
    assert np.isnan(binned_success(dv, ok, (9.0,))[0]["rate"])  # no trial: NaN, not 0


def test_cli_survival_writes_json_markdown_png_and_refuses_a_short_run(tmp_path: Path) -> None:
    """The PD stand (it tips over after about a second, docs/robot.md) in 2 s episodes with pushes every
    0.3-0.5 s: falls, push trials and uncensored episodes under pushes; no push anywhere without them."""
    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "survival"
    sets = [
        "env.episode_length_s=2.0",
        "env.curriculum=off",
        "env.push_interval_s=[0.3, 0.5]",
        "env.push_success_window_s=0.2",
    ]
    args = ["eval", "survival", "scripted:stand", "--envs", "3", "--seconds", "4", "--out", str(out)]
    r = CliRunner().invoke(app, [*args, *[a for s in sets for a in ("--set", s)]])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "survival.json").read_text())
    pushed, quiet = doc["cells"]
    assert (pushed["condition"], quiet["condition"]) == ("pushes", "no pushes")
    for c in (pushed, quiet):
        assert c["episodes"] == len(c["lengths_s"]) >= 3  # each env's first episode started at 0 <= 4 - 2 s
        assert all(0.0 < x <= 2.0 + 1e-9 for x in c["lengths_s"])
        assert c["falls_per_min"] == pytest.approx(60.0 * c["falls"] / (3 * 4.0))
        assert c["modes"] == ["stand", "walk"]  # scripted: the command curriculum's first modes
    assert pushed["trials"] >= 1 and sum(b["trials"] for b in pushed["trials_by_dv"]) == pushed["trials"]
    assert quiet["trials"] == 0 and quiet["falls_near_push"] == 0 and quiet["near_push_dv"] == []
    md = (out / "survival.md").read_text()
    assert "| pushes |" in md and "| no pushes |" in md
    assert (out / "survival.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    short = CliRunner().invoke(app, ["eval", "survival", "scripted:stand", "--seconds", "5"])
    assert short.exit_code == 2 and "shorter than one episode" in short.output
