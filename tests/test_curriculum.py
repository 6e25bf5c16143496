"""The perturbation curriculum (common/env/curriculum.py) and what its level scales in the env."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.config import load_config
from common.env import randomisation, rewards
from common.env.curriculum import SurvivalCurriculum, next_level, survival_time_s


def test_survival_time_hand_computed() -> None:
    # 3 falls in 3 000 env steps of 0.02 s: one fall per 1 000 steps = 20 s; capped at the 20 s time-out
    assert survival_time_s(3, 3000, 0.02, 30.0) == pytest.approx(20.0)
    assert survival_time_s(3, 3000, 0.02, 15.0) == pytest.approx(15.0)
    assert survival_time_s(0, 3000, 0.02, 20.0) == 20.0  # no fall yet: the cap
    assert survival_time_s(30, 3000, 0.02, 20.0) == pytest.approx(2.0)


def test_next_level_moves_by_step_with_a_dead_band_and_clips() -> None:
    kw = {"up_s": 12.0, "down_s": 6.0, "step": 0.25}
    assert next_level(0.5, 12.0, **kw) == 0.75  # at the up threshold: up
    assert next_level(0.5, 8.0, **kw) == 0.5  # between: unchanged
    assert next_level(0.5, 5.9, **kw) == 0.25
    assert next_level(0.9, 20.0, **kw) == 1.0 and next_level(0.1, 1.0, **kw) == 0.0


def test_survival_curriculum_rises_for_a_surviving_policy_and_backs_off() -> None:
    c = SurvivalCurriculum(dt=0.02, cap_s=20.0, up_s=12.0, down_s=6.0, step=0.1)
    for _ in range(5):  # 1 fall per 3 072 steps = 61 s > 12 s
        c.observe(1, 3072)
    assert c.level == pytest.approx(0.5)
    # 100 falls per chunk: the weighted counts (decay 0.9) soon give 3072 * 0.02 / 100 = 0.6 s < 6 s
    for _ in range(3):
        c.observe(100, 3072)
    assert c.survival_s < 6.0 and c.level == pytest.approx(0.2)


def test_dr_and_delay_scale_with_the_level() -> None:
    ec = load_config(None, ["env.action_delay_steps=2"]).env
    rng = np.random.default_rng(0)
    off = randomisation.sample_dr(rng, 200, 31, ec, level=0.0)
    assert np.all(off.friction == 1.0) and np.all(off.payload == 0.0) and np.all(off.delay == 0)
    half = randomisation.sample_dr(rng, 2000, 31, ec, level=0.5)
    # friction ~ U(1 - 0.5 * 0.3, 1 + 0.5 * 0.3); payload ~ U(-1, 1) kg; delay <= floor(0.5 * 2) = 1
    assert 0.85 <= half.friction.min() < 0.87 and 1.13 < half.friction.max() <= 1.15
    assert -1.0 <= half.payload.min() < -0.95 and 0.95 < half.payload.max() <= 1.0
    assert set(np.unique(half.delay)) == {0, 1}
    full = randomisation.sample_dr(rng, 2000, 31, ec, level=1.0)
    assert set(np.unique(full.delay)) == {0, 1, 2} and full.friction.min() < 0.72


def test_alive_term_is_one_except_on_a_fall() -> None:
    fell = np.array([False, True, False])
    others = {f.name: np.zeros(1) for f in dataclasses.fields(rewards.RewardInputs) if f.name != "fell"}
    x = rewards.RewardInputs(**others, fell=fell)
    np.testing.assert_array_equal(rewards.alive(x, rewards.RewardParams(0.25, 0.76, 0.4)), [1.0, 0.0, 1.0])


def test_actor_starts_at_level_zero_and_reports_it() -> None:
    from services.actor.core import ActorCore

    cfg = load_config(None, ["env.push_interval_s=[0.02, 0.04]"])  # a push due every step or two at level > 0
    actor = ActorCore(cfg, "curriculum-test", num_envs=4, seed=0)
    try:
        actor.init_policy(seed=0)
        assert actor.env.level == 0.0
        body = actor.rollout(10)
        stats = body["episode_stats"]
        assert stats["curriculum_level"] == 0.0 and 0.0 < stats["survival_s"] <= cfg.env.episode_length_s
        assert np.all(actor.env.pushes.last_dv == 0.0)  # level 0, push_dv_start 0: pushes of size 0
        actor.env.level = 1.0
        actor.rollout(10)
        assert np.any(actor.env.pushes.last_dv != 0.0)
    finally:
        actor.close()


def test_curriculum_off_keeps_level_one() -> None:
    from services.actor.core import ActorCore

    actor = ActorCore(load_config(None, ["env.curriculum=off"]), "curriculum-off", num_envs=2, seed=0)
    try:
        actor.init_policy(seed=0)
        assert actor.env.level == 1.0 and "curriculum_level" not in actor.rollout(2).get("episode_stats", {})
    finally:
        actor.close()
