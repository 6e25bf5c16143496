"""The push-recovery protocol on the real batched G1 env: plan, rollouts, reports, CLI outputs (small sizes)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from common.config import Config, config_to_dict, load_config
from common.eval import protocol as proto
from services.eval import core, pool
from services.eval.rollout import attitude_error, run_chunk

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# The PD stand is an unstable equilibrium under DR (docs/evaluation.md): these runs use the exact model.
SHORT = [
    "eval.trials=2",
    "eval.push_time_s=0.4",
    "eval.post_window_s=0.6",
    "eval.randomise=false",
    "env.reset_joint_noise=0.0",
    "eval.envs_per_worker=8",
    "eval.sens_pre_s=0.2",
    "eval.sens_post_s=0.3",
    "eval.plot_pre_s=0.2",
    "eval.plot_post_s=0.6",
]


def _cfg(*extra: str) -> Config:
    return load_config(None, [*SHORT, *extra])


def _run(cfg: Config, spec: str = "scripted:stand", sensitivity: bool = False) -> tuple[dict, proto.Timing]:
    timing = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunks = proto.plan_chunks(cfg.eval, envs_per_chunk=cfg.eval.envs_per_worker, sensitivity=sensitivity)
    return core.run_plan(cfg, spec, chunks, timing, workers=0), timing


def test_plan_covers_every_cell_deterministically() -> None:
    cfg = load_config(None, ["eval.trials=3", "eval.dv_sweep=[1.5, 2.0]", "eval.dv_unified=3.0"])
    chunks = proto.plan_chunks(cfg.eval, envs_per_chunk=5, sensitivity=True)
    # 4 directions x {1.5, 2.0, 3.0} x 3 trials = 36 trials in ceil(36 / 5) = 8 chunks
    assert sum(len(c["dv"]) for c in chunks) == 36 and len(chunks) == 8
    again = proto.plan_chunks(cfg.eval, envs_per_chunk=5, sensitivity=True)
    assert [c["seed"] for c in chunks] == [c["seed"] for c in again]
    assert len({c["seed"] for c in chunks}) == 8
    # only chunks holding a (+y, 3.0) trial record features
    for c in chunks:
        has = any(d == "+y" and v == 3.0 for d, v in zip(c["direction"], c["dv"], strict=True))
        assert c["features"] == has
    with pytest.raises(ValueError, match="eval.directions"):
        proto.cells(load_config(None, ["eval.directions=['up']"]).eval)


def test_attitude_error_is_tilt() -> None:
    # roll 0.3, pitch 0 -> tilt 0.3; roll = pitch = 60 deg -> cos = 0.25 -> arccos(0.25) = 75.52 deg
    assert attitude_error(np.array([0.3]), np.array([0.0]))[0] == pytest.approx(0.3)
    r = np.deg2rad(60.0)
    assert np.rad2deg(attitude_error(np.array([r]), np.array([r]))[0]) == pytest.approx(75.5225, abs=1e-3)


def test_zero_push_full_success_zero_recovery() -> None:
    cfg = _cfg("eval.dv_sweep=[0.0]", "eval.dv_unified=0.0")
    run, timing = _run(cfg)
    rep = proto.push_report(run, cfg.eval, timing, mass=33.34)
    assert rep["success_rate"] == 1.0
    assert rep["recovery_time_s"] == 0.0
    assert rep["vel_error_mps"] < 0.05
    assert all(rep["unified"][d]["success_rate"] == 1.0 for d in cfg.eval.directions)
    assert rep["fell_before_push"] == 0 and rep["prepush_within_thresholds"] == 1.0
    assert rep["recovery_time_own_band_s"] == 0.0  # a band is never below the fixed thresholds


def test_ten_mps_push_topples_the_stand() -> None:
    cfg = _cfg("eval.dv_sweep=[10.0]", "eval.dv_unified=10.0")
    run, timing = _run(cfg)
    rep = proto.push_report(run, cfg.eval, timing, mass=33.34)
    assert rep["success_rate"] == 0.0
    # every trial fell after the push and got the fixed penalties
    assert np.all(run["fall_step"] >= timing.push_step)
    assert rep["recovery_time_s"] == cfg.eval.penalty_recovery_s
    assert rep["recovery_time_own_band_s"] == cfg.eval.penalty_recovery_s
    assert rep["vel_error_mps"] == cfg.eval.penalty_vel_mps
    assert rep["j80_ns"] == 0.0
    for d in cfg.eval.directions:  # the reported fall time is the median of that direction's own trials
        sel = np.array(run["direction"]) == d
        want = np.median((run["fall_step"][sel] - timing.push_step + 1) * timing.dt)
        assert rep["unified"][d]["fall_time_s"] == pytest.approx(want) and 0.0 < want < 3.0


def test_fall_time_after_push_by_hand() -> None:
    # push at step 100, dt 0.02: falls at steps 110, 124, 130 end 0.22, 0.50, 0.62 s after it; the median is 0.50.
    # A fall before the push (step 50) and no fall (-1) do not count.
    f = np.array([110, 124, 130, 50, -1])
    assert proto.fall_time_after_push(f, 100, 0.02) == pytest.approx(0.50)
    assert np.isnan(proto.fall_time_after_push(np.array([-1, 20]), 100, 0.02))


def test_push_changes_base_velocity_by_dv() -> None:
    # right after a +y push of 0.3 m/s the planar error (zero command) is about 0.3 m/s; before it, about 0
    cfg = _cfg("eval.dv_sweep=[0.3]", "eval.dv_unified=0.3", "eval.directions=['+y']")
    run, timing = _run(cfg)
    p = timing.push_step
    assert np.all(run["vel_err"][:, p - 1] < 0.01)
    assert np.allclose(run["vel_err"][:, p], 0.3, atol=0.08)


def test_push_offsets_by_hand() -> None:
    # 8 trials over S = 40 steps: floor((t + 0.5) / 8 * 40) = floor(2.5, 7.5, ..., 37.5)
    assert proto.push_offsets(np.arange(8), 8, 40).tolist() == [2, 7, 12, 17, 22, 27, 32, 37]
    assert proto.push_offsets(np.array([0]), 1, 40).tolist() == [20]  # one trial: the middle of the span
    assert proto.push_offsets(np.arange(3), 3, 0).tolist() == [0, 0, 0]  # no spread: every push at push_time_s
    with pytest.raises(ValueError, match="trial indices"):
        proto.push_offsets(np.array([3]), 3, 40)
    timing = proto.Timing.from_config(load_config(None, ["eval.push_time_spread_s=0.8"]).eval, 0.02)
    assert timing.spread_steps == 40 and timing.total_steps == timing.push_step + timing.post_steps
    with pytest.raises(ValueError, match="push_time_spread_s"):
        proto.Timing.from_config(load_config(None, ["eval.push_time_spread_s=-0.1"]).eval, 0.02)


def _policy(tmp_path: Path, cfg: Config) -> str:
    """A fresh (untrained) learner checkpoint: its actions follow the observation, gait clock included."""
    from common.env.env import G1Env
    from common.store.checkpoint import save_checkpoint
    from services.learner.core import learner_for_task

    env = G1Env(cfg, num_envs=1, randomise=False)
    learner = learner_for_task(cfg)
    env.close()
    return str(save_checkpoint(tmp_path, 0, learner.checkpoint_payload(config=config_to_dict(cfg)), keep_last=1))


def test_a_later_trial_is_pushed_later_in_its_own_window(tmp_path: Path) -> None:
    """Trial 1 of 2 over a 0.4 s spread starts its window floor(1.5 / 2 * 20) = 15 steps after the reset: its
    trace is steps 15 ... of the same env run without a spread and pushed 15 steps later (independent run). The
    policy's actions follow the gait clock, so a window that started at the reset would differ."""
    nets = ["ppo.actor_hidden=[16]", "ppo.critic_hidden=[16]", "eval.directions=['+y']"]
    spread = _cfg(*nets, "eval.push_time_spread_s=0.4")
    late = _cfg(*nets, "eval.push_time_spread_s=0.0", "eval.push_time_s=0.7")
    spec = _policy(tmp_path, spread)

    def roll(cfg: Config, dv: float) -> tuple[dict, proto.Timing]:
        t = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
        chunk = {"chunk": 0, "seed": 7, "cell": np.array([0]), "direction": ["+y"], "dv": np.array([dv])}
        chunk |= {"features": False, "trial": np.array([1])}
        job = {"cfg": config_to_dict(cfg), "controller": spec, "chunk": chunk, "timing": dataclasses.asdict(t)}
        return run_chunk(job, lambda n: None), t

    for dv in (0.3, 10.0):  # one it stands (no fall), one that topples it after the push
        (a, timing), (b, tb) = roll(spread, dv), roll(late, dv)
        assert timing.spread_steps == 20 and tb.push_step == timing.push_step + 15
        T, p = timing.total_steps, timing.push_step
        fa, fb = int(a["fall_step"][0]), int(b["fall_step"][0])
        assert (fa, fb) == ((-1, -1) if dv < 1.0 else (fb - 15, fb)) and (dv < 1.0 or fa >= p)
        last = T if fa < 0 else fa  # samples at and after a fall belong to the next episode
        np.testing.assert_allclose(a["att_err"][0, :last], b["att_err"][0, 15 : 15 + last], atol=1e-6)
        np.testing.assert_allclose(a["vel_err"][0, :last], b["vel_err"][0, 15 : 15 + last], atol=1e-6)
        assert not np.allclose(a["att_err"][0, :p], b["att_err"][0, :p], atol=1e-4)


def test_checkpoint_policy_runs(tmp_path: Path) -> None:
    from common.config import config_to_dict
    from common.env.env import G1Env
    from common.store.checkpoint import save_checkpoint
    from services.learner.core import learner_for_task

    cfg = _cfg(
        "eval.dv_sweep=[0.0]",
        "eval.dv_unified=0.0",
        "eval.directions=['+x']",
        "ppo.actor_hidden=[16]",
        "ppo.critic_hidden=[16]",
    )
    env = G1Env(cfg, num_envs=1, randomise=False)
    learner = learner_for_task(cfg)
    env.close()
    path = save_checkpoint(tmp_path, 0, learner.checkpoint_payload(config=config_to_dict(cfg)), keep_last=1)
    run, timing = _run(cfg, spec=str(path))
    assert run["vel_err"].shape == (2, timing.total_steps)
    assert np.all(np.isfinite(run["vel_err"]))


def test_worker_pool_matches_in_process() -> None:
    cfg = _cfg("eval.dv_sweep=[0.5]", "eval.dv_unified=0.5", "eval.directions=['+x', '-y']", "eval.envs_per_worker=2")
    timing = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunks = proto.plan_chunks(cfg.eval, envs_per_chunk=2)
    steps: list[int] = []
    a = core.run_plan(cfg, "scripted:stand", chunks, timing, workers=2, progress=steps.append)
    b = core.run_plan(cfg, "scripted:stand", chunks, timing, workers=0)
    # same seeds per chunk -> bitwise the same trials, whichever process ran them
    assert np.array_equal(a["vel_err"], b["vel_err"]) and np.array_equal(a["fall_step"], b["fall_step"])
    assert sum(steps) == core.plan_size(chunks, timing)  # 4 trials x 50 steps = 200


def test_pool_reports_worker_errors() -> None:
    job = {
        "cfg": {},
        "controller": "scripted:nope",
        "chunk": proto.plan_chunks(_cfg().eval, envs_per_chunk=1)[0],
        "timing": {"dt": 0.02, "push_step": 1, "post_steps": 1, "smooth_steps": 1},
    }
    with pytest.raises(pool.WorkerError, match="unknown scripted controller"):
        pool.run_jobs([job], workers=1)
    with pytest.raises(ValueError, match="unknown scripted"):
        run_chunk(job, lambda n: None)


def test_cli_push_and_sensitivity_outputs(tmp_path: Path, quick_dataset: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    sets = [x for s in [*SHORT, "eval.dv_sweep=[0.2, 0.3]", "eval.dv_unified=0.3"] for x in ("--set", s)]
    out = tmp_path / "eval"
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "push",
            "scripted:stand",
            "--compare",
            "scripted:stand",
            "--label",
            "a",
            "--label",
            "b",
            "--out",
            str(out),
            "--workers",
            "0",
            *sets,
        ],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "push.json").read_text())
    assert set(doc["checkpoints"]) == {"a", "b"}
    row = doc["checkpoints"]["a"]
    for key in ("success_rate", "j80_ns", "recovery_time_s", "vel_error_mps", "unified", "sweep"):
        assert key in row
    assert set(row["unified"]) == {"+x", "-x", "+y", "-y"} and row["sweep"]["dv"] == [0.2, 0.3]
    assert doc["protocol"]["penalty_recovery_s"] == 11.0
    md = (out / "push.md").read_text()
    assert "| Method | Success Rate (%) ↑ | J80 (N·s) ↑ | Recovery Time (s) ↓ | Vel. Error (m/s) ↓ |" in md
    assert (out / "fig4_push_recovery.png").read_bytes()[:8] == PNG_MAGIC

    r = CliRunner().invoke(
        app,
        [
            "eval",
            "sensitivity",
            "scripted:stand",
            "--dataset",
            str(quick_dataset),
            "--out",
            str(out),
            "--workers",
            "0",
            *sets,
        ],
    )
    assert r.exit_code == 0, r.output
    sens = json.loads((out / "sensitivity.json").read_text())
    assert set(sens["table"]) == {"Kinematic", "Dynamics"} and sens["protocol"]["dyn_reference"] == "dataset"
    for rowv in sens["table"].values():
        assert rowv["episodes"] >= 1 and 0.0 <= rowv["separability_auc"] <= 1.0 and rowv["rise_time_50_ms"] >= 20
    assert "Peak fold change" in (out / "sensitivity.md").read_text()
    assert (out / "fig5_sensitivity.png").read_bytes()[:8] == PNG_MAGIC


def test_cli_rejects_missing_checkpoint(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    r = CliRunner().invoke(app, ["eval", "push", str(tmp_path / "nope.pt")])
    assert r.exit_code == 2 and "does not exist" in r.output
