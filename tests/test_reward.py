"""Total reward composition, paper eq. 1: r = w_G r^G + w_D r^D + w_R r^R."""

from __future__ import annotations

import numpy as np
import pytest

from common import methods
from common.rl.reward import compose_reward, effective_weights, prior_term


def _terms() -> dict[str, np.ndarray]:
    return {
        "task/lin_vel": np.array([[1.0, 0.5]]),
        "task/ang_vel": np.array([[0.2, 0.0]]),
        "reg/torque": np.array([[-0.1, -0.3]]),
        "reg/action_rate": np.array([[-0.1, 0.0]]),
        "prior/adp": np.array([[0.8, 0.4]]),
    }


def test_adp_composition_hand_computed() -> None:
    # w_G = 2, w_D = 0.5, w_R = 1:
    # env 0: 2*(1.0 + 0.2) + 0.5*0.8 + (-0.1 - 0.1) = 2.4 + 0.4 - 0.2 = 2.6
    # env 1: 2*(0.5 + 0.0) + 0.5*0.4 + (-0.3 + 0.0) = 1.0 + 0.2 - 0.3 = 0.9
    r, m = compose_reward(_terms(), method="adp", w_G=2.0, w_D=0.5, w_R=1.0)
    np.testing.assert_allclose(r, [[2.6, 0.9]], rtol=1e-6)
    assert r.dtype == np.float32
    assert m["reward/r_G"] == pytest.approx((1.2 + 0.5) / 2)
    assert m["reward/r_D"] == pytest.approx(0.6)
    assert m["reward/r_R"] == pytest.approx(-0.25)
    assert m["reward/total"] == pytest.approx(1.75)
    assert m["reward/task/lin_vel"] == pytest.approx(0.75)


def test_vanilla_forces_w_d_zero_and_needs_no_prior() -> None:
    # env 0: 1.2 - 0.2 = 1.0; env 1: 0.5 - 0.3 = 0.2 (the prior term is logged, weighted 0)
    r, m = compose_reward(_terms(), method="vanilla", w_G=1.0, w_D=5.0, w_R=1.0)
    np.testing.assert_allclose(r, [[1.0, 0.2]], rtol=1e-6)
    assert m["reward/prior/adp"] == pytest.approx(0.6)
    terms = {k: v for k, v in _terms().items() if not k.startswith("prior/")}
    r2, _ = compose_reward(terms, method="vanilla", w_G=1.0, w_D=5.0, w_R=1.0)
    np.testing.assert_allclose(r2, r)
    assert effective_weights("vanilla", 1.0, 5.0, 2.0) == (1.0, 0.0, 2.0)


def test_prior_term_per_method() -> None:
    assert prior_term("vanilla") is None
    assert prior_term("adp") == "prior/adp"
    assert prior_term("amp") == "prior/amp"
    assert prior_term("dynamics_reward") == "prior/dynamics_reward"
    with pytest.raises(ValueError, match="ppo.method"):
        prior_term("gail")
    assert all(prior_term(m) == methods.spec(m).reward_term for m in methods.NAMES)  # the table's, not its own


def test_bad_terms_raise_naming_the_term() -> None:
    with pytest.raises(ValueError, match="needs the prior reward term 'prior/amp'"):
        compose_reward({"task/a": np.zeros((1, 2))}, method="amp", w_G=1, w_D=1, w_R=1)
    with pytest.raises(ValueError, match=r"\['prior/adp'\]: prior term of another method"):
        compose_reward(_terms(), method="amp", w_G=1, w_D=1, w_R=1)
    with pytest.raises(ValueError, match=r"\['lin_vel'\]: name must start"):
        compose_reward({"lin_vel": np.zeros((1, 2))}, method="vanilla", w_G=1, w_D=1, w_R=1)
    # no term, or terms of different shapes, are rules of the rollout_chunk schema (tests/test_wire.py), checked
    # when a chunk is decoded; compose_reward does not check them again


def test_total_overflowing_float32_raises() -> None:
    big = np.full((1, 2), 3e38, np.float32)  # finite float32 (max ~3.4e38); 3e38 + 3e38 = 6e38 is not
    with pytest.raises(ValueError, match="overflows float32"):
        compose_reward({"task/a": big, "task/b": big}, method="vanilla", w_G=1, w_D=1, w_R=1)
    with pytest.raises(ValueError, match="overflows float32"):  # a weight can overflow a single term too
        compose_reward({"task/a": big}, method="vanilla", w_G=2, w_D=1, w_R=1)
    r, _ = compose_reward({"task/a": big}, method="vanilla", w_G=1, w_D=1, w_R=1)
    assert np.all(np.isfinite(r))


def test_only_positive_clips_each_step_but_keeps_the_fall_penalty() -> None:
    terms = {
        "task/track": np.array([[0.5, 0.2, 0.9]]),
        "reg/torques": np.array([[-0.1, -0.6, -0.2]]),
        "reg/termination": np.array([[0.0, 0.0, -10.0]]),
    }
    r, m = compose_reward(terms, method="vanilla", w_G=1.0, w_D=1.0, w_R=2.0, only_positive=True)
    # step 0: 0.5 + 2*(-0.1) = 0.3 (kept); step 1: 0.2 + 2*(-0.6) = -1.0 -> clipped to 0
    # step 2: 0.9 + 2*(-0.2) = 0.5 (kept), then the fall penalty 2*(-10) = -20 is added: -19.5
    np.testing.assert_allclose(r, [[0.3, 0.0, -19.5]], atol=1e-6)
    assert m["reward/clipped_fraction"] == pytest.approx(1 / 3)
    unclipped, _ = compose_reward(terms, method="vanilla", w_G=1.0, w_D=1.0, w_R=2.0)
    np.testing.assert_allclose(unclipped, [[0.3, -1.0, -19.5]], atol=1e-6)  # eq. 1 as written
