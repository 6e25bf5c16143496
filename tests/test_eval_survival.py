"""``adp eval survival`` (services/eval/survival.py): episode lengths, falls and push trials in training conditions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.config import load_config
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


SHORT = [
    "env.episode_length_s=2.0",
    "env.curriculum=off",
    "env.push_interval_s=[0.3, 0.5]",
    'env.push_curriculum="level"',
    "env.push_success_window_s=0.2",
]


def test_survival_bookkeeping_against_the_same_rollout_counted_by_hand() -> None:
    """The PD stand in 2 s episodes with pushes every 0.3-0.5 s, 4 s: the same env (config, seed, level, modes)
    stepped here with zero actions, its episodes and push trials counted directly from dones, time-outs and the
    push state read before each step, give the eval's lengths, kept episodes, time-outs, falls and trials."""
    from common.env.env import G1Env
    from services.eval.survival import survival_one

    cfg = load_config(overrides=SHORT)
    envs, seconds, seed = 3, 4.0, 7
    got = survival_one(
        cfg,
        "scripted:stand",
        pushes=True,
        level=1.0,
        push_level=None,
        modes=0,
        envs=envs,
        seconds=seconds,
        push_window_s=1.5,
        seed=seed,
    )
    env = G1Env(cfg, num_envs=envs, seed=seed, randomise=True)
    env.commands.active = np.array([m in cfg.env.command_mode_order for m in env.command_modes])
    env.level = 1.0
    env.reset()
    steps, window = int(round(seconds / env.dt)), int(round(0.2 / env.dt))
    began = [0] * envs
    episodes: list[tuple[int, int, bool]] = []  # (start step, length in steps, timed out)
    trials: list[bool] = []
    falls = 0
    last_push = [-1] * envs  # step after which each env's last push came, and its size
    last_dv = [0.0] * envs
    for k in range(steps):
        for e in range(envs):  # the push state before this step: a push at step j has age k - j + 1 here
            if env.pushes.steps_since[e] == 0:
                last_push[e], last_dv[e] = k, float(np.linalg.norm(env.pushes.last_dv[e, :2]))
        r = env.step(np.zeros((envs, env.A)))
        for e in range(envs):
            age = k - last_push[e] + 1 if last_push[e] >= 0 else 10**9
            trial = last_dv[e] >= cfg.env.push_success_min_dv and last_push[e] + window <= steps
            if trial and r.fell[e] and age <= window:
                trials.append(False)
            elif trial and not r.fell[e] and (age == window or (r.timeout[e] and window / 2 <= age < window)):
                trials.append(True)
            if r.done[e]:
                episodes.append((began[e], k + 1 - began[e], bool(r.timeout[e])))
                began[e], last_push[e] = k + 1, -1
        falls += int(r.fell.sum())
    env.close()
    kept = [ep for ep in episodes if ep[0] <= steps - env.max_steps]
    assert sorted(got["lengths_s"]) == pytest.approx(sorted(n * env.dt for _, n, _ in kept))
    assert got["episodes"] == len(kept) and got["falls"] == falls > 0
    assert got["timed_out"] == pytest.approx(np.mean([t for _, _, t in kept]))
    assert got["trials"] == len(trials) > 0 and got["trials_survived"] == pytest.approx(np.mean(trials))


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
        'env.push_curriculum="level"',
        "env.push_success_window_s=0.2",
    ]
    args = ["eval", "survival", "scripted:stand", "--envs", "3", "--seconds", "4", "--out", str(out)]
    r = CliRunner().invoke(app, [*args, *[a for s in sets for a in ("--set", s)]])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "survival.json").read_text())
    e = load_config().env
    first_modes = list(e.command_mode_order[: e.command_modes_start])
    pushed, quiet = doc["cells"]
    assert (pushed["condition"], quiet["condition"]) == ("pushes", "no pushes")
    for c in (pushed, quiet):
        assert c["episodes"] == len(c["lengths_s"]) >= 3  # each env's first episode started at 0 <= 4 - 2 s
        assert all(0.0 < x <= 2.0 + 1e-9 for x in c["lengths_s"])
        assert c["falls_per_min"] == pytest.approx(60.0 * c["falls"] / (3 * 4.0))
        assert c["modes"] == first_modes == ["stand", "walk", "turn"]  # scripted: the curriculum's first modes
    assert pushed["trials"] >= 1 and sum(b["trials"] for b in pushed["trials_by_dv"]) == pushed["trials"]
    assert quiet["trials"] == 0 and quiet["falls_near_push"] == 0 and quiet["near_push_dv"] == []
    md = (out / "survival.md").read_text()
    assert "| pushes |" in md and "| no pushes |" in md
    assert (out / "survival.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    short = CliRunner().invoke(app, ["eval", "survival", "scripted:stand", "--seconds", "5"])
    assert short.exit_code == 2 and "shorter than one episode" in short.output
