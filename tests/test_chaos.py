"""Chaos (issue 12, item 8): ``scripts/chaos.sh`` shortened (a few replica kills, two learner kills during
checkpoint saves), plus the accounting helpers of ``services/stack/chaos.py`` on hand-made figures."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from services.stack.chaos import Incarnation, _longest_stall, attribute_tap, learner_balance

ROOT = Path(__file__).resolve().parents[1]


def test_tap_runs_go_to_the_process_seen_last_before_their_first_chunk() -> None:
    incs = {
        ("actor-0", 10): Incarnation("actor-0", 10, first_seen=0.0),
        ("actor-0", 11): Incarnation("actor-0", 11, first_seen=5.0),
    }
    # two runs of rising seqs: 4 chunks from t=1 (pid 10), 3 from t=9 (pid 11); one from a never-seen id
    orphans = attribute_tap(incs, {"actor-0": [[1.0, 4.0], [9.0, 3.0]], "actor-9": [[2.0, 1.0]]})
    assert (incs[("actor-0", 10)].tap, incs[("actor-0", 11)].tap, orphans) == (4, 3, 1)


def test_learner_balance_names_every_bucket() -> None:
    m = {
        "inbox_received_total": 20,
        "inbox_dropped_total": 1,
        "inbox_decode_errors_total": 2,
        "inbox_queue_len": 1,
        "chunks_received_total": 18,
        "chunks_rejected_total": 1,
        "chunks_dropped_stale_total": 6,
        "chunks_dropped_incarnation_total": 2,
        "chunks_expired_total": 3,
        "chunks_accepted_total": 14,
        "chunks_used_total": 8,
        "chunks_dropped_queue_full_total": 1,
        "chunks_dropped_nonfinite_total": 0,
        "queue_depth": 2,
    }
    b = learner_balance(m)
    # 6 stale = 2 other incarnation + 3 expired after acceptance + 1 at arrival; 18 = 1 + (6 - 3) + 14
    assert (b["dropped_stale_at_arrival"], b["dropped_incarnation"], b["dropped_expired"]) == (1, 2, 3)
    assert (b["inbox_total"], b["unbalanced_inbox"], b["unbalanced_received"]) == (22, 0, 0)
    assert b["unbalanced_accepted"] == 14 - 8 - 3 - 1 - 0 - 2 == 0
    assert learner_balance({**m, "chunks_used_total": 7})["unbalanced_accepted"] == 1


def test_longest_stall() -> None:
    # versions 1 @0, 1 @2, 2 @3, 2 @9, 3 @10, then nothing new until 14: longest gap 3 -> 10 = 7 s
    pts = [(0.0, 1), (2.0, 1), (3.0, 2), (9.0, 2), (10.0, 3), (14.0, 3)]
    assert _longest_stall(pts, since=0.0) == 7.0


@pytest.mark.slow
def test_chaos_script_shortened(quick_dataset: Path, tmp_path: Path) -> None:
    data_dir = tmp_path / "datasets"
    data_dir.mkdir()
    (data_dir / "quick").symlink_to(quick_dataset, target_is_directory=True)
    figures = tmp_path / "chaos.json"
    res = subprocess.run(
        [
            "bash",
            "scripts/chaos.sh",
            "--duration",
            "15",
            "--kill-every",
            "3",
            "--learner-kills",
            "2",
            "--data-dir",
            str(data_dir),
            "--runs",
            str(tmp_path / "runs"),
            "--json",
            str(figures),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    fig = json.loads(figures.read_text())
    assert fig["problems"] == [], out
    a = fig["replicas"]
    assert sum(a["kills"].values()) >= 2, out
    assert a["unaccounted"] == 0 and a["tap_total"] == a["learner"]["inbox_total"] > 0, out
    assert a["learner"]["accepted"] > 0 and a["version_end"] > a["version_start"], out
    b = fig["learner"]
    assert len(b) == 3 and all(k["resumed_from"] == k["expected"] for k in b), out
    assert all("killed by SIGKILL" in k["summary_reason"] for k in b[:-1]), out
    assert b[-1]["resumed_from"] is not None, "no checkpoint survived two kills"
    assert "chaos A:" in res.stdout and "chaos B:" in res.stdout
