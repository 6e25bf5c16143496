"""common/env/actions.py: the per-joint action scale, by hand."""

from __future__ import annotations

import numpy as np
import pytest

from common.env.actions import joint_action_scales


def test_uniform_scale_is_the_same_for_every_joint() -> None:
    s = joint_action_scales("uniform", 0.25, kp=np.array([75.0, 20.0]), tau_max=np.array([139.0, 50.0]))
    np.testing.assert_array_equal(s, [0.25, 0.25])


def test_effort_scale_is_action_scale_times_torque_over_stiffness() -> None:
    # knee 0.25 * 139 / 75 = 0.463333..., ankle 0.25 * 50 / 20 = 0.625, waist roll 0.5 * 50 / 75 = 0.3333...
    s = joint_action_scales("effort", 0.25, kp=np.array([75.0, 20.0]), tau_max=np.array([139.0, 50.0]))
    np.testing.assert_allclose(s, [0.4633333333333333, 0.625], rtol=1e-15)
    assert joint_action_scales("effort", 0.5, kp=np.array([75.0]), tau_max=np.array([50.0]))[0] == pytest.approx(1 / 3)


def test_bad_inputs_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="kp > 0"):
        joint_action_scales("effort", 0.25, kp=np.array([0.0]), tau_max=np.array([50.0]))
    with pytest.raises(ValueError, match="same 1-d shape"):
        joint_action_scales("uniform", 0.25, kp=np.ones(2), tau_max=np.ones(3))
    with pytest.raises(ValueError, match="uniform | effort"):
        joint_action_scales("torque", 0.25, kp=np.ones(1), tau_max=np.ones(1))  # type: ignore[arg-type]
