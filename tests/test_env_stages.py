"""G1Env.step's stages and event terms, and the recorded rollout they must reproduce bit for bit."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from env_golden import GOLDEN, scenarios


def test_step_reproduces_the_recorded_rollout_bitwise() -> None:
    """obs, critic obs, reward terms, dones, windows, kinematic features of tests/data/env_golden.npz (recorded
    from the env before its step was split into stages) come out identical."""
    ref = np.load(GOLDEN)
    if str(ref["mujoco_version"]) != mujoco.__version__:
        pytest.skip(f"golden recorded with MuJoCo {ref['mujoco_version']}, this is {mujoco.__version__}: "
                    "re-record with tests/env_golden.py")
    got = scenarios()
    assert set(got) == set(ref.files) - {"mujoco_version"}
    for k, v in got.items():
        np.testing.assert_array_equal(v, ref[k], err_msg=k)
