"""Multi-host partition (issue 12, item 9): two network namespaces, a router in each, the link cut for 10 s.

Needs root and ``ip netns`` (skipped with the reason otherwise). Runs ``scripts/partition.sh``, which trains
across the two routers, cuts and restores the veth, and prints the figures; the test checks them.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from services.stack.partition import netns_available

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_partition_heals_without_restarts(quick_dataset: Path, tmp_path: Path) -> None:
    if why := netns_available():
        pytest.skip(f"partition test skipped: {why}")
    data_dir = tmp_path / "datasets"
    data_dir.mkdir()
    (data_dir / "quick").symlink_to(quick_dataset, target_is_directory=True)
    figures = tmp_path / "partition.json"
    res = subprocess.run(
        [
            "bash",
            "scripts/partition.sh",
            "--cut",
            "10",
            "--data-dir",
            str(data_dir),
            "--work",
            str(tmp_path / "work"),
            "--json",
            str(figures),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    fig = json.loads(figures.read_text())
    assert fig["problems"] == [] and fig["restarted"] == [], out
    assert fig["version_end"] > fig["version_at_restore"] >= fig["version_at_cut"] >= 3, out
    assert fig["resumed"] > 0 and fig["sent"] > 0 and fig["lost"] >= 0, out
    assert "== partition:" in res.stdout
