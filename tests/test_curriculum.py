"""The curricula (common/env/curriculum.py): the perturbation level and what it scales in the env, and the command
modes that join as the policy tracks."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError, load_config, to_toml
from common.env import commands, perturbations, randomisation, rewards
from common.env.curriculum import (
    STATE_BOUNDS,
    CommandCurriculum,
    PushCurriculum,
    SmoothedVelocity,
    SurvivalCurriculum,
    baseline_corrected_success,
    check_state,
    chunk_decay,
    ema_alpha,
    next_level,
    push_outcomes,
    quality_by_mode,
    state_from_stats,
    survival_time_s,
    tracking_quality,
    window_survival,
)


def test_survival_time_hand_computed() -> None:
    # 3 falls in 3 000 env steps of 0.02 s: one fall per 1 000 steps = 20 s; capped at the 20 s time-out
    assert survival_time_s(3, 3000, 0.02, 30.0) == pytest.approx(20.0)
    assert survival_time_s(3, 3000, 0.02, 15.0) == pytest.approx(15.0)
    assert survival_time_s(0, 3000, 0.02, 20.0) == 20.0  # no fall yet: the cap
    assert survival_time_s(30, 3000, 0.02, 20.0) == pytest.approx(2.0)


def test_next_level_moves_by_step_with_a_dead_band_and_clips() -> None:
    kw = {"up": 12.0, "down": 6.0, "step": 0.25}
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

    cfg = load_config(
        None, ["env.push_interval_s=[0.02, 0.04]", 'env.push_curriculum="level"', "env.push_dv_start=0.0"]
    )  # a push due every step or two at level > 0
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


# --- push recovery -------------------------------------------------------------------------------------------------


def test_push_outcomes_decide_each_push_once() -> None:
    # window 100 steps, pushes below 0.25 m/s not counted. Envs: 0 falls 30 steps after a 1 m/s push (failed);
    # 1 reaches 100 steps after one without a fall (survived); 2 falls 101 steps after (not the push's fall);
    # 3 falls 10 steps after a 0.2 m/s push (too small to count); 4 is at step 99, undecided; 5 falls at 100 (failed)
    age = np.array([30, 100, 101, 10, 99, 100])
    fell = np.array([True, False, True, True, False, True])
    dv = np.array([1.0, 1.5, 1.0, 0.2, 2.0, 0.25])
    assert push_outcomes(age, fell, dv, window_steps=100, min_dv=0.25) == (1, 2)
    # the same push one step later: env 1 is past its window (already counted), env 4 now survives
    assert push_outcomes(age + 1, np.zeros(6, bool), dv, window_steps=100, min_dv=0.25) == (1, 0)
    # a time-out inside the window: survived from half the window on (env 1, age 50), not counted before (env 0,
    # age 49); a time-out never hides a fall (env 2 falls, failed)
    age, fell, dv = np.array([49, 50, 20]), np.array([False, False, True]), np.ones(3)
    timeout = np.array([True, True, False])
    assert push_outcomes(age, fell, dv, window_steps=100, min_dv=0.25, timeout=timeout) == (1, 1)


def test_push_trial_is_decided_at_the_window_in_the_real_env() -> None:
    """G1Env timing: push with env.push, step (zero actions, no fall within 0.1 s); the trial is undecided for the
    first 4 steps and survived at step 5 = round(0.1 s / 0.02 s), the age read as the actor reads it."""
    from common.env.env import G1Env

    env = G1Env(
        load_config(None, ["env.push_dv_start=0.0", "env.push_dv_end=0.0"]), num_envs=2, seed=0, randomise=False
    )
    try:
        env.push(np.arange(2), np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]))
        decided = []
        for _ in range(7):
            age = env.pushes.steps_since + 1
            dv = np.linalg.norm(env.pushes.last_dv[:, :2], axis=1)
            r = env.step(np.zeros((2, env.A)))
            assert not r.fell.any()
            decided.append(push_outcomes(age, r.fell, dv, window_steps=5, min_dv=0.25, timeout=r.timeout))
        assert decided == [(0, 0)] * 4 + [(2, 0)] + [(0, 0)] * 2
    finally:
        env.close()


def test_push_curriculum_rises_while_pushes_are_survived_and_backs_off() -> None:
    c = PushCurriculum(up=0.8, down=0.6, step=0.1)
    assert c.observe(0, 0, counting=False) == pytest.approx(0.1)  # pushes too small to be trials: grow
    assert c.observe(0, 0) == pytest.approx(0.1)  # big enough, none decided (a young policy fell first): hold
    for _ in range(3):
        c.observe(9, 1)  # 90 % survived
    assert c.level == pytest.approx(0.4) and c.success == pytest.approx(0.9)
    # counts (decay 0.9): survived 9 + 8.1 + 7.29 = 24.39 of 10 + 9 + 8.1 = 27.1; then 20 pushes all failed:
    # 0.9 * 24.39 = 21.951 of 0.9 * 27.1 + 20 = 44.39, a rate of 0.4945 < 0.6: down
    c.observe(0, 20)
    assert c.success == pytest.approx(21.951 / 44.39) and c.level == pytest.approx(0.3)
    # 20 survived: (0.9 * 21.951 + 20) / (0.9 * 44.39 + 20) = 39.756 / 59.951 = 0.663, in [0.6, 0.8): unchanged
    c.observe(20, 0)
    assert c.success == pytest.approx(39.7559 / 59.951) and c.level == pytest.approx(0.3)
    lo = PushCurriculum(up=0.8, down=0.6, step=0.5, level=0.2)
    assert lo.observe(0, 5) == 0.0  # clipped at 0
    # at 0 the pushes are below trial size: p leaves 0 again instead of freezing on its old failures
    assert lo.observe(0, 0, counting=False) == 0.5


def test_baseline_corrected_push_success_hand_computed() -> None:
    # 2 falls outside trials in 30 s: h = 1/15 per s, B = exp(-2 s / 15 s) = 0.875173 for a 2 s window
    assert window_survival(2.0, 30.0, 2.0) == pytest.approx(0.8751733)
    assert window_survival(2.0, 0.0, 2.0) == 1.0 and window_survival(2.0, 30.0, 0.0) == 1.0  # nothing measured
    assert baseline_corrected_success(0.7, 0.8751733) == pytest.approx(0.7998416)  # just below an 80 % bar
    assert baseline_corrected_success(0.95, 0.9) == 1.0  # clipped: more survived than the baseline predicts
    assert baseline_corrected_success(0.5, 1.0) == 0.5  # no unrelated falls: the raw rate
    # a policy that falls every second (B = exp(-2) = 0.135) and survives 30 % of its trials: the floor 0.75
    # reads 0.4 (< 0.6: p falls), where S / B would read 1 and raise p blindly
    assert baseline_corrected_success(0.3, float(np.exp(-2.0))) == pytest.approx(0.4)


def test_push_curriculum_with_the_baseline_rises_where_the_raw_rate_holds() -> None:
    """75 % of the trials survived, while one env in 20 falls within 2 s of no push at all (2.5 falls per 100 s
    outside trials, B = exp(-2 * 0.025) = 0.951): raw 0.75 < 0.8 holds p, corrected 0.75 / 0.951 = 0.789 holds
    too; at 3.5 falls per 100 s (B = 0.932) the corrected 0.805 rises."""
    raw = PushCurriculum(up=0.8, down=0.6, step=0.1)
    low = PushCurriculum(up=0.8, down=0.6, step=0.1, window_s=2.0)
    high = PushCurriculum(up=0.8, down=0.6, step=0.1, window_s=2.0)
    for c, falls in ((raw, 3.5), (low, 2.5), (high, 3.5)):
        c.observe(15, 5, other_falls=falls, other_s=100.0)
    assert raw.level == 0.0 and raw.rate == pytest.approx(0.75)
    assert low.level == 0.0 and low.rate == pytest.approx(0.75 / np.exp(-0.05))
    assert high.level == pytest.approx(0.1) and high.rate == pytest.approx(0.75 / np.exp(-0.07))
    assert high.state()["push/falls"] == 3.5 and high.state()["push/exposure_s"] == 100.0


def test_curriculum_states_round_trip_and_bad_ones_are_refused() -> None:
    s = SurvivalCurriculum(dt=0.02, cap_s=20.0, up_s=12.0, down_s=6.0, step=0.1)
    p = PushCurriculum(up=0.8, down=0.6, step=0.1, window_s=2.0)
    c = CommandCurriculum(n_modes=3, active=3, up=0.6, hold=1)
    s.observe(0, 1000)
    p.observe(9, 1, other_falls=1, other_s=40.0)
    c.observe(5.0, 10)
    state = s.state() | p.state() | c.state()
    assert set(state) == set(STATE_BOUNDS) and check_state(state) is None
    s2 = SurvivalCurriculum(dt=0.02, cap_s=20.0, up_s=12.0, down_s=6.0, step=0.1)
    p2 = PushCurriculum(up=0.8, down=0.6, step=0.1, window_s=2.0)
    c2 = CommandCurriculum(n_modes=2, active=1, up=0.0, hold=1)  # this run has fewer modes
    assert s2.load(state) and p2.load(state) and c2.load(state)
    assert s2 == s and p2 == p and (c2.active, c2.q_sum, c2.since) == (2, 5.0, 1)  # 3 modes -> at most 2
    assert isinstance(c2.active, int) and isinstance(c2.since, int)
    assert not SurvivalCurriculum(dt=0.02, cap_s=20.0, up_s=12.0, down_s=6.0, step=0.1).load(p.state())  # not its
    for bad in (
        {"survival/level": 2.0},
        {"level": 0.3},
        {"command/since": 0.5},
        {"push/decided": 1e300},  # beyond MAX_COUNT: would hold a fresh actor's level for thousands of chunks
        {"survival/falls": 10.0, "survival/steps": 5.0},  # more falls than steps
        {"command/q_sum": 3.0, "command/q_count": 2.0},  # a mean quality above 1
    ):
        with pytest.raises(ValueError, match="curriculum state"):
            s2.load(bad)
    assert s2 == s  # nothing taken from a refused state


def test_levels_from_a_metrics_row_of_an_older_run() -> None:
    row = {"episode/curriculum_level": 0.78, "episode/push_level": 1.2, "episode/command_modes": 2.4, "x": 1.0}
    assert state_from_stats(row) == {"survival/level": 0.78, "push/level": 1.0, "command/active": 3.0}  # ceil
    assert state_from_stats({"curriculum_level": float("nan")}) == {} and state_from_stats({"ppo/kl": 0.01}) == {}


def test_push_success_curriculum_sets_the_push_size_and_reports_it() -> None:
    from services.actor.core import ActorCore

    # pushes due every step or two; the perturbation level is 1 (curriculum off: pushes up to 3 m/s in level
    # mode), so the push size comes from the push level alone
    over = ["env.push_interval_s=[0.02, 0.04]", "env.push_success_window_s=0.02", "env.curriculum=off"]
    cfg = load_config(None, [*over, 'env.push_curriculum="success"', "env.push_dv_start=0.0"])
    actor = ActorCore(cfg, "push-curriculum", num_envs=16, seed=0)
    try:
        actor.init_policy(seed=0)
        assert actor.env.push_level == 0.0 and actor.env.level == 1.0
        stats = actor.rollout(10)["episode_stats"]
        assert stats["push_level"] == 0.0
        assert np.all(actor.env.pushes.last_dv == 0.0)  # p = 0: pushes of size 0, none counted as a trial
        assert actor.env.push_level > 0.0  # pushes below trial size: p rose after the chunk
        actor.env.push_level = 0.5  # max |dv| 1.5 m/s (level 1 alone would give U(0, 3): P(16 below 1.5) = 2^-16)
        actor.rollout(10)
        dv = np.linalg.norm(actor.env.pushes.last_dv[:, :2], axis=1)
        assert np.all(dv <= 1.5) and np.any(dv > 0.5)
    finally:
        actor.close()


def test_survival_level_leaves_failed_push_trials_to_the_push_curriculum() -> None:
    from services.actor.core import ActorCore

    # large pushes every step or two, a one-step window (0.02 s): most falls of a random policy follow a push of note
    over = ["env.push_interval_s=[0.02, 0.04]", "env.push_success_window_s=0.02", "env.push_success_min_dv=0.01"]
    seen = {}
    for mode in ("level", "success"):
        actor = ActorCore(load_config(None, [*over, f'env.push_curriculum="{mode}"']), f"pc-{mode}", num_envs=8, seed=0)
        try:
            actor.init_policy(seed=0)
            actor.env.level = 1.0
            if actor.push_curriculum is not None:
                actor.env.push_level = 1.0
            assert actor.curriculum is not None
            trials = 0.0
            for _ in range(6):
                trials += actor.rollout(24).get("episode_stats", {}).get("push_trials", 0.0)
            seen[mode] = (actor.curriculum.falls, trials)
        finally:
            actor.close()
    # same seed, same pushes (level 1 either way): the survival curriculum saw fewer falls where they were trials
    assert seen["level"][0] > 0.0 and seen["success"][0] < seen["level"][0], seen
    assert seen["level"][1] >= 1.0 and seen["success"][1] >= 1.0  # trials were decided in both modes


def test_push_curriculum_config_is_checked() -> None:
    bad = [
        ['env.push_curriculum="success"', "env.push_success_down=0.9", "env.push_success_up=0.8"],
        ['env.push_curriculum="success"', "env.push_curriculum_step=0.0"],
        ['env.push_curriculum="success"', "env.push_dv_end=0.5"],  # below push_dv_start (1.0): cannot grow
        ['env.push_curriculum="success"', "env.push_dv_end=1.0"],
        ['env.push_curriculum="success"', "env.push_interval_s=[1.0, 2.0]"],  # inside the 2 s window
        ["env.push_success_window_s=0.0"],
        ["env.push_success_min_dv=0.0"],
    ]
    for over in bad:
        with pytest.raises(ConfigError, match="push"):
            load_config(None, over)
    assert load_config(None, []).env.push_curriculum == "success"  # the default, and consistent
    for off in (['env.events_off=["push"]'], ["env.push_dv_start=0.0", "env.push_dv_end=0.0"]):
        # pushes off: the default mode has nothing to grow and idles, even with pushes due every step
        load_config(None, [*off, "env.push_interval_s=[0.02, 0.04]"])


def test_push_success_is_reported_in_level_mode_too() -> None:
    from services.actor.core import ActorCore

    # every push large, a window of one step: with a random policy the trials are decided within a few chunks
    cfg = load_config(
        None,
        [
            "env.push_interval_s=[0.02, 0.04]",
            "env.curriculum=off",
            "env.push_success_window_s=0.02",
            'env.push_curriculum="level"',
        ],
    )
    actor = ActorCore(cfg, "push-success", num_envs=4, seed=0)
    try:
        actor.init_policy(seed=0)
        stats = actor.rollout(20)["episode_stats"]
        assert "push_level" not in stats and actor.env.push_level is None
        assert 0.0 <= stats["push_success"] <= 1.0 and stats["push_trials"] >= 1.0
        # by direction seen from the robot: the trials split over front / back / left / right without loss
        names = [n for _, n in perturbations.PUSH_DIRECTIONS]
        by = {n: stats[f"push_trials_{n}"] for n in names if f"push_trials_{n}" in stats}
        assert by and sum(by.values()) == stats["push_trials"]
        won = sum(stats[f"push_success_{n}"] * t for n, t in by.items())
        assert won == pytest.approx(stats["push_success"] * stats["push_trials"])
    finally:
        actor.close()


def test_push_direction_is_the_dominant_heading_frame_axis() -> None:
    """Hand-computed: at yaw 0 the world axes are the heading axes; at yaw pi/2 a world +y push comes from behind
    (+x, front) and a world +x push goes to the robot's right (-y); a tie |x| = |y| counts as x."""
    dv = np.array([[1.0, 0.2, 0], [-1.0, 0.3, 0], [0.1, 1.0, 0], [0.2, -1.0, 0], [1.0, 1.0, 0]])
    np.testing.assert_array_equal(perturbations.push_direction(dv, np.zeros(5)), [0, 1, 2, 3, 0])
    turned = perturbations.push_direction(np.array([[0.0, 1.0, 0], [1.0, 0.0, 0]]), np.full(2, np.pi / 2))
    np.testing.assert_array_equal(turned, [0, 3])
    ps = perturbations.PushState(3)
    ps.record(np.array([0, 2]), np.array([[0.0, -2.0, 0], [-1.0, 0, 0]]), np.zeros(2))
    np.testing.assert_array_equal(ps.direction, [3, -1, 1])
    ps.forget(np.array([2]))
    np.testing.assert_array_equal(ps.direction, [3, -1, -1])
    ps.record(np.array([1]), np.array([[1.0, 0, 0]]))  # no heading given: no direction
    assert ps.direction[1] == -1


# --- command modes -------------------------------------------------------------------------------------------------


def test_tracking_quality_hand_computed() -> None:
    v = np.array([[0.5, 0.0], [0.0, 0.0], [0.3, 0.4], [0.0, 0.0]])
    yaw = np.array([0.0, 0.0, 0.5, 0.0])
    cmd = np.array([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    q, moving = tracking_quality(v, yaw, cmd, 0.25)
    # exact; 0.5 m/s short: exp(-0.25 / 0.25); |(0.3, 0.4)|^2 + 0.5^2 = 0.5 -> exp(-2); standing still: 1
    np.testing.assert_allclose(q, [1.0, np.exp(-1.0), np.exp(-2.0), 1.0])
    np.testing.assert_array_equal(moving, [True, True, False, False])  # a zero command says nothing of tracking


def test_smoothed_velocity_hand_computed_and_restarts() -> None:
    assert ema_alpha(0.02, 0.0) == 1.0 and ema_alpha(0.02, 0.5) == pytest.approx(1.0 - np.exp(-0.04))
    sv = SmoothedVelocity(alpha=0.5)
    cmd = np.array([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    no = np.zeros(3, bool)
    out = sv.update(np.array([[0.4, 0.0], [0.0, 0.2], [1.0, 0.0]]), np.array([0.6, 0.0, 0.0]), cmd, no)
    np.testing.assert_allclose(out, [[0.4, 0.0, 0.6], [0.0, 0.2, 0.0], [1.0, 0.0, 0.0]])  # first step: the sample
    cmd2 = cmd.copy()
    cmd2[2] = [0.0, 0.0, 0.5]  # env 2's command changes; env 1 was reset
    out = sv.update(
        np.array([[0.6, 0.0], [0.2, 0.0], [0.0, 0.0]]), np.array([-0.6, 0.0, 0.4]), cmd2, np.array([0, 1, 0], bool)
    )
    # env 0: 0.4 + 0.5 (0.6 - 0.4) = 0.5 and 0.6 + 0.5 (-0.6 - 0.6) = 0: the sway cancels; envs 1, 2 start again
    np.testing.assert_allclose(out, [[0.5, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.4]])
    # a yaw sway of +-0.5 rad/s at the 0.8 s stride, 0.5 s time constant, 50 Hz: the instantaneous quality is
    # low, the smoothed one near 1 (the sway's amplitude shrinks by |1 / (1 + i w tau)| ~ 0.25)
    t = np.arange(400) * 0.02
    yaw = 0.5 * np.sin(2 * np.pi * t / 0.8)
    sv = SmoothedVelocity(alpha=ema_alpha(0.02, 0.5))
    c = np.array([[0.5, 0.0, 0.0]])
    smooth = np.array([sv.update(np.array([[0.5, 0.0]]), np.array([y]), c, np.zeros(1, bool))[0, 2] for y in yaw])
    q_raw = tracking_quality(np.full((400, 2), [0.5, 0.0]), yaw, np.tile(c, (400, 1)), 0.25)[0]
    q_s = tracking_quality(np.full((400, 2), [0.5, 0.0]), smooth, np.tile(c, (400, 1)), 0.25)[0]
    assert np.abs(smooth[200:]).max() == pytest.approx(0.5 / np.hypot(1.0, 2 * np.pi / 0.8 * 0.5), rel=0.05)
    # mean of exp(-sin^2) over a period: exp(-1/2) I_0(1/2) = 0.6450 (the instantaneous measure's ceiling here)
    assert q_raw[200:].mean() == pytest.approx(0.6450, abs=0.005) and q_s[200:].mean() > 0.95


def test_command_curriculum_adds_a_mode_when_tracking_is_good_after_the_hold() -> None:
    c = CommandCurriculum(n_modes=3, active=1, up=0.6, hold=3)
    assert c.observe(50.0, 100) == 1 and c.observe(70.0, 100) == 1  # (0.9 * 50 + 70) / 190 = 0.605: 2 chunks held
    assert c.observe(70.0, 100) == 2  # (0.81 * 50 + 0.9 * 70 + 70) / 271 = 0.640 >= 0.6 after 3 chunks
    assert c.q_count == 0.0 and c.since == 0  # the average restarts: the new mode is measured from here
    for _ in range(10):  # tracks badly now: no further mode, none removed
        assert c.observe(30.0, 100) == 2
    assert c.quality == pytest.approx(0.3)
    # resumed with a larger command_modes_start: the saved 2 modes become 3 at once, and the average restarts
    c3 = CommandCurriculum(n_modes=4, active=3, up=0.6, hold=3, start=3)
    assert c3.load(c.state()) and c3.active == 3 and (c3.q_sum, c3.q_count, c3.since) == (0.0, 0.0, 0)
    c4 = CommandCurriculum(n_modes=4, active=1, up=0.6, hold=3, start=1)  # a floor below the saved count: no-op
    assert c4.load(c.state()) and c4.active == 2 and c4.q_sum == pytest.approx(c.q_sum)
    c2 = CommandCurriculum(n_modes=2, active=2, up=0.0, hold=1)
    assert c2.observe(100.0, 100) == 2  # all modes in: nothing more joins
    assert CommandCurriculum(n_modes=2, active=1, up=0.1, hold=1).observe(0.0, 0) == 1  # no moving step: q = 0


def test_chunk_decay_is_the_time_constant_in_simulated_time() -> None:
    assert chunk_decay(0.48, 40.0) == pytest.approx(math.exp(-0.012), rel=1e-12)  # 24 steps x 20 ms over 40 s
    assert chunk_decay(0.48, 0.0) == 0.9  # the behaviour before the key: 0.9 per chunk
    # d^(tau / dt) = 1/e: after one time constant of chunks a sample keeps 1/e of its weight
    assert chunk_decay(0.32, 8.0) ** 25 == pytest.approx(math.exp(-1.0), rel=1e-12)


def test_command_curriculum_over_synchronised_episodes_follows_their_mean() -> None:
    """Every env of an actor starts an episode at once (start-up, a resume, then each time-out while nothing falls),
    and a fresh episode tracks better (adp-e1-seed0 after its resume at 25.9M: q 0.55-0.60 for about 5 s, 0.42-0.45
    settled). Per chunk of 0.48 s, a 20 s episode is 10 chunks at 0.57 then 32 at 0.38: mean
    (10 * 0.57 + 32 * 0.38) / 42 = 0.4252, below a bar of 0.5. Settled, an average of decay d per chunk peaks at
    the end of each fresh start at 0.38 + 0.19 (1 - d^10) / (1 - d^42) (the starts before it weigh d^42, d^84, ...)
    and falls to 0.38 + (peak - 0.38) d^32: for 0.9 (4.6 s) 0.5052, above the bar; for 40 s (d = exp(-0.012))
    0.4343 and 0.4169, about the mean."""

    def levels(decay: float, n_modes: int) -> tuple[int, list[float]]:
        c = CommandCurriculum(n_modes=n_modes, active=3, up=0.5, hold=50, decay=decay)
        qs = []
        for i in range(20 * 42):
            c.observe((0.57 if i % 42 < 10 else 0.38) * 1000.0, 1000)
            qs.append(c.quality)
            if c.active > 3:
                return i, qs
        return -1, qs

    def peak(d: float) -> float:
        return 0.38 + 0.19 * (1 - d**10) / (1 - d**42)

    _, qs = levels(0.9, n_modes=3)  # nothing can join: the settled cycle
    assert max(qs[42 * 10 :]) == pytest.approx(peak(0.9), abs=1e-4) and peak(0.9) == pytest.approx(0.5052, abs=1e-4)
    joined, _ = levels(0.9, n_modes=4)
    assert joined == 51  # the first fresh start after the 50-chunk hold adds a mode the mean does not earn
    window = chunk_decay(0.48, 40.0)
    _, qs = levels(window, n_modes=3)
    assert peak(window) == pytest.approx(0.4343, abs=1e-4)
    assert max(qs[42 * 10 :]) == pytest.approx(peak(window), abs=2e-3)
    assert min(qs[42 * 10 :]) == pytest.approx(0.38 + (peak(window) - 0.38) * window**32, abs=2e-3)
    assert levels(window, n_modes=4)[0] == -1  # no mode joins
    c = CommandCurriculum(n_modes=4, active=3, up=0.5, hold=50, decay=window)
    assert [c.observe(520.0, 1000) for _ in range(50)][-2:] == [3, 4]  # a settled 0.52 joins after the hold


def test_actor_command_curriculum_decay_comes_from_the_window() -> None:
    from services.actor.core import ActorCore

    cfg = load_config(None, ["env.command_curriculum_window_s=40", "env.rollout_steps=24"])
    actor = ActorCore(cfg, "command-window", num_envs=2, seed=0)
    legacy = ActorCore(load_config(None, ["env.command_curriculum_window_s=0"]), "command-legacy", num_envs=2, seed=0)
    try:
        assert actor.command_curriculum is not None and legacy.command_curriculum is not None
        assert actor.command_curriculum.decay == pytest.approx(math.exp(-24 * actor.env.dt / 40.0), rel=1e-12)
        assert legacy.command_curriculum.decay == 0.9
    finally:
        actor.close()
        legacy.close()
    for bad in ("-1", "601"):
        with pytest.raises(ConfigError, match="command_curriculum_window_s"):
            load_config(None, [f"env.command_curriculum_window_s={bad}"])


def test_a_run_that_predates_the_window_keeps_the_old_average(tmp_path: Path) -> None:
    """A run directory's config.toml without the key (adp-e1-seed0's) resumes with 0.9 per chunk, as it ran; a
    user's partial file takes today's 40 s."""
    lines = to_toml(load_config()).splitlines()
    text = "\n".join(ln for ln in lines if not ln.startswith("command_curriculum_window_s"))
    (tmp_path / "config.toml").write_text(text)
    assert load_config(tmp_path / "config.toml", stored=True).env.command_curriculum_window_s == 0.0
    assert load_config(tmp_path / "config.toml").env.command_curriculum_window_s == 40.0


def test_sample_commands_only_from_active_modes() -> None:
    names, boxes = commands.command_modes(load_config().dataset)
    assert names == ("backward", "lateral", "run", "stand", "turn", "walk")
    rng = np.random.default_rng(0)
    active = np.array([m in ("stand", "walk") for m in names])
    c = commands.sample_commands(rng, 4000, boxes, zero_prob=0.0, deadband=0.0, active=active)
    walking = np.any(c != 0.0, axis=1)
    assert 0.45 < walking.mean() < 0.55  # half stand, half walk
    w = boxes[names.index("walk")]
    assert np.all((c[walking] >= w[:, 0]) & (c[walking] <= w[:, 1]))  # inside the walk box: no run, no turn
    with pytest.raises(ValueError, match="no active command mode"):
        commands.sample_commands(rng, 1, boxes, zero_prob=0.0, deadband=0.0, active=np.zeros(6, bool))


def test_quality_by_mode_groups_the_counted_envs_by_their_mode() -> None:
    """Envs (q, mode, counted): (0.5, 0, y), (0.25, 2, y), (1.0, 2, y), (0.9, 1, n: not moving), (0.7, -1, y: a
    command set from outside): mode 0 sums 0.5 over 1 step, mode 1 nothing, mode 2 1.25 over 2."""
    q = np.array([0.5, 0.25, 1.0, 0.9, 0.7])
    sums, counts = quality_by_mode(q, np.array([0, 2, 2, 1, -1]), np.array([1, 1, 1, 0, 1], bool), 3)
    np.testing.assert_allclose(sums, [0.5, 0.0, 1.25])
    np.testing.assert_array_equal(counts, [1, 0, 2])


def test_command_state_knows_which_mode_drew_each_command() -> None:
    names, boxes = commands.command_modes(load_config().dataset)
    st = commands.CommandState(500, boxes, interval_s=(1.0, 1.0), dt=0.02, zero_prob=0.0, deadband=0.0)
    np.testing.assert_array_equal(st.mode, -1)  # nothing drawn yet
    st.active = np.array([m in ("walk", "turn", "run") for m in names])
    st.resample(np.random.default_rng(1), np.arange(500))
    assert set(np.unique(st.mode)) == {names.index(m) for m in ("walk", "turn", "run")}
    b = boxes[st.mode]  # [E, 3, 2]: each command inside the box of the mode it is tagged with
    assert np.all((st.command >= b[..., 0]) & (st.command <= b[..., 1]))
    st.set(np.array([3]), np.array([[0.1, 0.0, 0.0]]))
    assert st.mode[3] == -1  # an evaluation's fixed command belongs to no mode
    # tagging the modes changes no command a seed gives: the draw order of session 18's sampler, written out
    # (a mode index among the active ones, then a point in its box, then the zero-command coin), with a zero
    # share and a deadband so that every draw is used
    again = commands.CommandState(500, boxes, interval_s=(1.0, 1.0), dt=0.02, zero_prob=0.2, deadband=0.1)
    again.active = st.active
    again.resample(np.random.default_rng(1), np.arange(500))
    rng = np.random.default_rng(1)
    on = np.flatnonzero(st.active)
    b = boxes[on[rng.integers(0, on.size, 500)]]
    ref = b[..., 0] + (b[..., 1] - b[..., 0]) * rng.random((500, 3))
    ref[np.linalg.norm(ref[:, :2], axis=1) < 0.1, :2] = 0.0
    ref[np.abs(ref[:, 2]) < 0.1, 2] = 0.0
    ref[rng.random(500) < 0.2] = 0.0
    np.testing.assert_array_equal(again.command, ref)
    assert np.all(ref == 0.0, axis=1).mean() > 0.1  # the zero share acted
    np.testing.assert_array_equal(
        commands.sample_commands(np.random.default_rng(1), 500, boxes, zero_prob=0.2, deadband=0.1, active=st.active),
        ref,
    )


def test_actor_starts_with_the_first_modes_and_adds_the_next() -> None:
    from services.actor.core import ActorCore

    def on(actor: ActorCore) -> set[str]:
        return {m for m, a in zip(actor.env.command_modes, actor.env.commands.active, strict=True) if a}

    # instantaneous quality (no moving average), so that it is the product of the reward's kernels below
    two = "env.command_modes_start=2"  # stand and walk first (the default also starts with turn)
    easy = load_config(
        None,
        [two, "env.command_curriculum_up=1e-9", "env.command_curriculum_hold=1", "env.command_curriculum_smooth_s=0"],
    )
    hard = load_config(None, [two, "env.command_curriculum_up=1.0", "env.command_curriculum_hold=1"])
    actor = ActorCore(easy, "command-curriculum", num_envs=8, seed=0)
    strict = ActorCore(hard, "command-curriculum-strict", num_envs=8, seed=0)
    try:
        actor.init_policy(seed=0)
        strict.init_policy(seed=0)
        assert on(actor) == {"stand", "walk"}
        c = actor.env.commands.command  # the reset's commands: stand or walk, 0 <= v_x <= 1.1, no turn
        assert np.all((c[:, 0] >= 0.0) & (c[:, 0] <= 1.1)) and np.all(c[:, 2] == 0.0) and np.any(c != 0.0)
        body = actor.rollout(3)
        stats = body["episode_stats"]
        assert stats["command_modes"] == 2.0 and 0.0 < stats["tracking_quality"] < 1.0
        assert on(actor) == {"stand", "walk", "turn"}  # any quality > 0 after one chunk adds the next mode
        for _ in range(3):  # no policy tracks perfectly: at up = 1 nothing joins
            assert strict.rollout(3)["episode_stats"]["command_modes"] == 2.0
        assert on(strict) == {"stand", "walk"}
        # the quality is the product of the chunk's two tracking kernels (reward terms / weights) over moving envs
        lin = body["reward_terms"]["task/tracking_lin_vel"] / easy.env.tracking_lin_vel  # [T, E]
        ang = body["reward_terms"]["task/tracking_ang_vel"] / easy.env.tracking_ang_vel
        moving = np.any(body["obs"][..., -5:-2] != 0.0, axis=2)  # the command entries of the actor obs [T, E]
        assert moving.any()
        np.testing.assert_allclose(stats["tracking_quality"], float((lin * ang)[moving].mean()), rtol=1e-5)
        assert stats["tracking_quality_instant"] == pytest.approx(stats["tracking_quality"], rel=1e-12)  # unsmoothed
        # per mode: only walk moved in this chunk (stand is never moving), and the step-weighted mean over the modes
        # is the chunk's quality (every command was drawn, none set from outside)
        per = {k.removeprefix("mode_quality_"): v for k, v in stats.items() if k.startswith("mode_quality_")}
        assert set(per) == {"walk"} and stats["mode_steps_walk"] == float(moving.sum())
        assert per["walk"] == pytest.approx(stats["tracking_quality"], rel=1e-12)
        body2 = actor.rollout(3)["episode_stats"]  # stand, walk and turn now
        steps = {m: body2[f"mode_steps_{m}"] for m in ("walk", "turn") if f"mode_steps_{m}" in body2}
        pooled = sum(body2[f"mode_quality_{m}"] * n for m, n in steps.items()) / sum(steps.values())
        assert pooled == pytest.approx(body2["tracking_quality"], rel=1e-9)
    finally:
        actor.close()
        strict.close()


def test_actor_tracking_quality_smooths_and_restarts_the_average() -> None:
    """Under env.command_curriculum_smooth_s the quality uses each env's moving average, which starts at the first
    sample: a first step's quality is the instantaneous one; later ones differ, while the instantaneous measure is
    still the product of the reward's two tracking kernels."""
    from services.actor.core import ActorCore

    cfg = load_config(None, ["env.command_curriculum_smooth_s=0.5", "env.command_curriculum_up=1.0"])
    actor = ActorCore(cfg, "command-smooth", num_envs=8, seed=0)
    try:
        actor.init_policy(seed=0)
        first = actor.rollout(1)["episode_stats"]
        assert first["tracking_quality"] == pytest.approx(first["tracking_quality_instant"], rel=1e-12)
        body = actor.rollout(6)
        stats = body["episode_stats"]
        lin = body["reward_terms"]["task/tracking_lin_vel"] / cfg.env.tracking_lin_vel
        ang = body["reward_terms"]["task/tracking_ang_vel"] / cfg.env.tracking_ang_vel
        moving = np.any(body["obs"][..., -5:-2] != 0.0, axis=2)
        np.testing.assert_allclose(stats["tracking_quality_instant"], float((lin * ang)[moving].mean()), rtol=1e-5)
        assert abs(stats["tracking_quality"] - stats["tracking_quality_instant"]) > 1e-3
    finally:
        actor.close()
    # a state adopted from the learner (before the first chunk) resets every env: every average starts again
    fresh = ActorCore(cfg, "command-smooth-adopt", num_envs=2, seed=0)
    try:
        fresh._velocity_restart[:] = False  # as after a first chunk that failed part-way (seq still 0)
        state = {"command/active": 2.0, "command/q_sum": 0.0, "command/q_count": 0.0, "command/since": 0.0}
        assert fresh.adopt_curriculum(state) and fresh._velocity_restart.all()
    finally:
        fresh.close()


def test_command_curriculum_config_checks_and_off() -> None:
    with pytest.raises(ConfigError, match="missing: \\['walk'\\]"):
        load_config(None, ['env.command_mode_order=["stand", "turn", "lateral", "backward", "run"]'])
    for bad in ("-1", "61", "nan"):
        with pytest.raises(ConfigError, match="command_curriculum_smooth_s"):
            load_config(None, [f"env.command_curriculum_smooth_s={bad}"])
    with pytest.raises(ConfigError, match="command_modes_start"):
        load_config(None, ["env.command_modes_start=0"])
    with pytest.raises(ConfigError, match="'env.command_curriculum_up' \\(1.5\\) and 'env.command_curriculum_hold'"):
        load_config(None, ["env.command_curriculum_up=1.5"])
    with pytest.raises(ConfigError, match="need 0 < up <= 1"):
        load_config(None, ["env.command_curriculum_hold=0"])
    with pytest.raises(ConfigError, match="no command modes"):
        load_config(None, [f"dataset.{m}_commands=[]" for m in ("stand", "walk", "run", "turn", "lateral", "backward")])
    # a dataset without some modes: the order skips them
    cfg = load_config(None, [*(f"dataset.{m}_commands=[]" for m in ("stand", "run", "lateral", "backward"))])
    from services.actor.core import ActorCore

    actor = ActorCore(cfg, "command-order", num_envs=2, seed=0)
    try:
        assert actor.command_order == ["walk", "turn"] and actor.env.commands.active.tolist() == [True, True]
    finally:
        actor.close()
    off = ActorCore(load_config(None, ["env.command_curriculum=off"]), "command-off", num_envs=2, seed=0)
    try:
        off.init_policy(seed=0)
        assert off.env.commands.active.all() and "command_modes" not in off.rollout(2)["episode_stats"]
    finally:
        off.close()
