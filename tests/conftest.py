"""Shared pytest fixtures; each block is owned by the area named in its header comment."""

from __future__ import annotations

from pathlib import Path

import pytest


# --- dataset (issue 3): one quick SRBD reference set per test session --------------------------------------------
@pytest.fixture(scope="session")
def quick_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Directory of a ``--quick`` dataset (6 SRBD solves, ~5-10 s), built once per session."""
    from common.config import DatasetConfig
    from common.dataset import build_dataset

    out = tmp_path_factory.mktemp("quick_dataset")
    build_dataset(DatasetConfig(), out, quick=True, workers=2)
    return out
