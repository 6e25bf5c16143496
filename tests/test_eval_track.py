"""``adp eval track`` (services/eval/track.py): velocity tracking without pushes, nominal and randomised."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import load_config
from common.eval.metrics import pooled_rms
from common.reference.srbd import Gait
from services.eval.track import track_one


def test_pooled_rms_hand_computed() -> None:
    err = np.array([[[3.0, 4.0], [1.0, 0.0]], [[0.0, 0.0], [9.0, 9.0]]])  # [T=2, E=2, 2]
    valid = np.array([[True, True], [True, False]])
    # |e|^2 of the valid samples: 25, 1, 0 -> sqrt(26 / 3)
    assert pooled_rms(err, valid) == pytest.approx(np.sqrt(26.0 / 3.0))
    assert np.isnan(pooled_rms(err, np.zeros((2, 2), bool)))  # nothing valid


def test_a_standing_robot_misses_a_walk_command_by_the_command() -> None:
    """The PD stand holds still for its first 0.3 s (it tips over after about 1 s, docs/robot.md): its velocity
    error is then the command itself, and its contacts agree with the clock where the clock wants a foot down."""
    cfg = load_config()

    def stand(command: tuple[float, float, float]) -> dict[str, Any]:
        return track_one(cfg, "scripted:stand", command, randomise=False, envs=2, duration_s=0.3, settle_s=0.1, seed=0)

    walk, still = stand((0.5, 0.0, 0.0)), stand((0.0, 0.0, 0.0))
    assert walk["fell"] == 0 and walk["samples"] == 2 * 10  # 0.2 s of 0.02 s steps, both envs up
    assert abs(walk["mean_velocity"][0]) < 0.1
    assert walk["rms_vel_error"] == pytest.approx(0.5, abs=0.07)
    assert still["rms_vel_error"] < 0.1 and still["rms_yaw_rate_error"] < 0.1
    assert still["single_stance"] == 0.0  # both feet down throughout


def test_clock_agreement_counts_the_schedule_of_each_counted_step() -> None:
    """Both feet down: the agreement is the share of feet the schedule (the TO's walking gait) wants down. The window
    (episode steps 11-20) holds the right foot's scheduled touch-down at step 20 (0.40 s): an off-by-one shows."""
    cfg = load_config()
    cell = track_one(
        cfg, "scripted:stand", (0.0, 0.0, 0.0), randomise=False, envs=1, duration_s=0.4, settle_s=0.2, seed=0
    )
    dt = cfg.robot.control_dt
    wanted = lambda first: Gait(*cfg.dataset.walk_gait).contact(np.arange(first, first + 10) * dt) > 0.5  # noqa: E731
    assert wanted(11).mean() != wanted(10).mean() and wanted(11).mean() != wanted(12).mean()  # the window discriminates
    assert cell["single_stance"] == 0.0 and cell["fell"] == 0
    assert cell["clock_agreement"] == pytest.approx(float(wanted(11).mean()))


def test_cli_track_writes_json_and_markdown_and_refuses_bad_input(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "track"
    args = ["eval", "track", "scripted:stand", "--envs", "2", "--duration", "0.4", "--settle", "0.1", "--out", str(out)]
    r = CliRunner().invoke(app, [*args, "--command", "0.5,0,0", "--label", "stand"])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "track.json").read_text())
    assert [c["condition"] for c in doc["cells"]] == ["nominal", "randomised"]
    assert doc["cells"][0]["command"] == [0.5, 0.0, 0.0] and doc["label"] == "stand"
    assert "| (+0.50, +0.00, +0.00) | nominal |" in (out / "track.md").read_text()
    assert (out / "track.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(app, [*args, "--command", "0.5,zero"])
    assert bad.exit_code == 2 and "three numbers" in bad.output
    late = CliRunner().invoke(app, ["eval", "track", "scripted:stand", "--duration", "1", "--settle", "2"])
    assert late.exit_code == 2 and "shorter" in late.output
    rounded = CliRunner().invoke(app, ["eval", "track", "scripted:stand", "--duration", "0.1", "--settle", "0.095"])
    assert rounded.exit_code == 2 and "5 steps" in rounded.output  # equal once rounded to control steps
    missing = CliRunner().invoke(app, ["eval", "track", str(tmp_path / "nope.pt")])
    assert missing.exit_code == 2 and "does not exist" in missing.output
