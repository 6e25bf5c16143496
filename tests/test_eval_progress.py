"""``adp eval progress``: which checkpoints are due, and the watcher on real checkpoints and real G1 rollouts."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest

from common.config import Config, config_to_dict, load_config, to_toml
from common.store.checkpoint import save_checkpoint
from services.eval.progress import ProgressWatcher, due_checkpoints, tracking_point
from services.learner.core import LearnerCore, learner_for_task

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# tiny protocol (the PD-stand settings of test_eval_protocol) and a tiny untrained policy
SMALL = [
    "eval.trials=2",
    "eval.push_time_s=0.4",
    "eval.post_window_s=0.6",
    "eval.push_time_spread_s=0.2",
    "eval.randomise=false",
    "env.reset_joint_noise=0.0",
    "eval.envs_per_worker=8",
    "eval.directions=['+x', '+y']",
    "eval.dv_sweep=[0.2, 0.4]",
    "eval.dv_unified=0.4",
    "ppo.actor_hidden=[16]",
    "ppo.critic_hidden=[16]",
    "eval.progress_track_commands=[[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -0.5]]",
    "eval.progress_track_envs=2",
    "eval.progress_track_s=1.5",
]


def test_due_checkpoints_by_hand() -> None:
    # env steps 0.5, 1.4, 2.6, 2.9, 4.7 M (listed out of order), every 2M: the first, then the first >= 2.5M
    # (2.6M), then the first >= 4.6M (4.7M)
    cands = [(30, 2_600_000), (10, 500_000), (50, 4_700_000), (20, 1_400_000), (40, 2_900_000)]
    assert [cands[i][0] for i in due_checkpoints(cands, [], 2e6)] == [10, 30, 50]
    # a point already at 3.0M: nothing before 5.0M is due
    assert due_checkpoints(cands, [3_000_000], 2e6) == []
    assert [cands[i][0] for i in due_checkpoints(cands, [2_000_000], 2e6)] == [50]
    with pytest.raises(ValueError, match="every"):
        due_checkpoints(cands, [], 0.0)


def test_primary_axis_and_reached_fraction_by_hand() -> None:
    from common.eval.metrics import primary_axis, reached_fraction

    assert primary_axis((0.5, 0.0, 0.0)) == 0 and primary_axis((0.0, -0.3, 0.0)) == 1
    assert primary_axis((0.0, 0.0, -0.5)) == 2 and primary_axis((0.5, 0.0, 0.5)) == 0  # a tie: v_x
    assert primary_axis((0.0, 0.0, 0.0)) is None
    assert reached_fraction({"command": [0.0, 0.0, -0.5], "mean_velocity": [0.1, 0.0, -0.2]}) == pytest.approx(0.4)
    assert reached_fraction({"command": [0.5, 0.0, 0.0], "mean_velocity": [-0.1, 0.0, 0.3]}) == pytest.approx(-0.2)
    assert math.isnan(reached_fraction({"command": [0.0, 0.0, 0.0], "mean_velocity": [0.1, 0.0, 0.0]}))


def test_progress_tracking_settings_are_checked() -> None:
    from common.config import ConfigError

    with pytest.raises(ConfigError, match="progress_track_s"):
        load_config(None, ["eval.progress_track_s=1.0"])  # nothing would be left after the first second
    with pytest.raises(ConfigError, match="progress_track_s"):  # 50.5 control steps round to the 50 left out
        load_config(None, ["eval.progress_track_s=1.01", "robot.control_dt=0.02"])
    with pytest.raises(ConfigError, match="progress_track_envs"):
        load_config(None, ["eval.progress_track_envs=0"])
    assert load_config(None, ["eval.progress_track_commands=[]", "eval.progress_track_envs=0"])  # off: unused


def test_a_tracking_cell_whose_envs_all_fell_is_written_and_resumed(tmp_path: Path) -> None:
    """track_one's figures are NaN when every env fell before a step counted (an early checkpoint's usual cell);
    they go to JSON as null, and the file must still resume, with its table and figure."""
    cfg = load_config(None, SMALL)
    out = tmp_path / "out"
    w = ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0)
    nan = float("nan")
    fallen = {"command": [0.0, 0.0, 0.5], "mean_velocity": [nan, nan, nan], "rms_vel_error": nan}
    fallen |= {"rms_yaw_rate_error": nan, "fell": 2, "envs": 2, "condition": "nominal", "samples": 0}
    stand = {**fallen, "command": [0.0, 0.0, 0.0]}
    point = {"checkpoint": "ckpt_000001.pt", "iteration": 1, "env_steps": 100, "dv": [0.2, 0.4]}
    point |= {"success_by_dv": [0.0, 0.0], "per_direction_by_dv": {"+x": [0.0, 0.0], "+y": [0.0, 0.0]}}
    point |= {"success_rate": 0.0, "unified_by_direction": {"+x": 0.0, "+y": 0.0}, "recovery_time_s": 0.6}
    point |= {"vel_error_mps": 0.4, "fell_before_push": 0, "tracking": tracking_point([fallen, stand])}
    w.doc["points"].append(point)
    w._write()
    again = ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0)
    assert not list(out.glob("progress.json.*.old")) and again.doc["points"][0]["tracking"][0]["rms_vel_error"] is None
    again._write()  # the values read back as null: the table and the figure are made from them
    assert "| 0.00M | all 2 fell | all 2 fell |" in (out / "progress.md").read_text()
    assert (out / "progress.png").read_bytes()[:8] == PNG_MAGIC


def _learner(cfg: Config) -> LearnerCore:
    from common.env.env import G1Env

    env = G1Env(cfg, num_envs=1, randomise=False)
    learner = learner_for_task(cfg)
    env.close()
    return learner


def _save(learner: LearnerCore, cfg: Config, ckpts: Path, iteration: int, env_steps: int) -> Path:
    learner.counters["env_steps"] = env_steps
    return save_checkpoint(ckpts, iteration, learner.checkpoint_payload(config=config_to_dict(cfg)), keep_last=99)


def test_watcher_takes_due_points_skips_corrupt_and_resumes(tmp_path: Path) -> None:
    cfg = load_config(None, SMALL)
    run, out = tmp_path / "run", tmp_path / "run" / "eval_progress"
    ckpts = run / "checkpoints"
    learner = _learner(cfg)
    for it, steps in ((10, 500_000), (20, 1_400_000), (30, 2_600_000)):
        _save(learner, cfg, ckpts, it, steps)
    (ckpts / "ckpt_000025.pt").write_bytes(b"not a checkpoint")  # a hostile file under a checkpoint name

    w = ProgressWatcher(cfg, run, out, every=1e6, workers=0)
    new = w.pass_once()
    # 0.5M, then the first >= 1.5M: 2.6M (1.4M is too close)
    assert [p["env_steps"] for p in new] == [500_000, 2_600_000]
    doc = json.loads((out / "progress.json").read_text())
    assert [p["iteration"] for p in doc["points"]] == [10, 30]
    assert doc["skipped"][0]["iteration"] == 25 and "unreadable" in doc["skipped"][0]["reason"]
    p = doc["points"][0]
    full = json.loads((out / "points" / "ckpt_000010" / "push.json").read_text())["checkpoints"]["0.50M"]
    assert p["dv"] == [0.2, 0.4] and p["success_by_dv"] == full["sweep"]["success_rate"]
    assert p["unified_by_direction"] == {d: c["success_rate"] for d, c in full["unified"].items()}
    assert full["checkpoint"] == str(ckpts / "ckpt_000010.pt")  # the original, not the deleted copy
    assert doc["protocol"]["push_time_spread_s"] == 0.2
    assert (out / "points" / "ckpt_000010" / "push.json").is_file()
    assert not (out / "points" / "ckpt_000010" / "fig4_push_recovery.png").exists()
    assert (out / "progress.png").read_bytes()[:8] == PNG_MAGIC
    md = (out / "progress.md").read_text()
    assert "| 0.50M | ckpt_000010.pt |" in md and "ckpt_000025.pt" in md
    assert list((out / ".work").iterdir()) == []  # the copies evaluated are gone
    # each point also held the tracking commands: the same figures as `adp eval track`'s cell of that checkpoint
    from services.eval.track import track_one

    assert [t["command"] for t in p["tracking"]] == [[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -0.5]]
    cell = track_one(
        cfg,
        str(ckpts / "ckpt_000010.pt"),
        (0.0, 0.0, -0.5),
        randomise=False,
        envs=2,
        duration_s=1.5,
        settle_s=1.0,
        seed=0,
    )
    turn = p["tracking"][2]
    assert turn["mean_velocity"] == pytest.approx(cell["mean_velocity"]) and turn["fell"] == cell["fell"]
    assert turn["rms_yaw_rate_error"] == pytest.approx(cell["rms_yaw_rate_error"])
    assert f"| ω_z {turn['mean_velocity'][2]:+.2f}" in md and "planar RMS" in md  # the stand: its planar error

    # a second watcher resumes from progress.json: only the new checkpoint is due; the run's last one (3.9M)
    # is taken although it is closer than --every to the point before
    _save(learner, cfg, ckpts, 40, 3_700_000)
    _save(learner, cfg, ckpts, 50, 3_900_000)
    first = (out / "points" / "ckpt_000010" / "push.json").stat().st_mtime_ns
    slept: list[float] = []
    w2 = ProgressWatcher(cfg, run, out, every=1e6, workers=0)
    w2.watch(poll_s=5.0, until_steps=3_900_000, sleep=slept.append)
    doc = json.loads((out / "progress.json").read_text())
    assert [p["iteration"] for p in doc["points"]] == [10, 30, 40, 50] and slept == []
    assert len(doc["skipped"]) == 1  # the corrupt file is not tried again
    # resumed, not redone: the old file was read, not set aside, and the old points were not evaluated again
    assert not list(out.glob("progress.json.*.old"))
    assert (out / "points" / "ckpt_000010" / "push.json").stat().st_mtime_ns == first

    # other tracking settings (or none, as before they existed) do not set the file aside: they decide no push
    # trial; the new point has no tracking, the old ones keep theirs
    _save(learner, cfg, ckpts, 60, 5_000_000)
    w3 = ProgressWatcher(load_config(None, [*SMALL, "eval.progress_track_commands=[]"]), run, out, every=1e6, workers=0)
    assert [p["env_steps"] for p in w3.pass_once()] == [5_000_000]
    doc = json.loads((out / "progress.json").read_text())
    assert not list(out.glob("progress.json.*.old")) and "tracking" not in doc["points"][-1]
    assert "tracking" in doc["points"][0] and "| 5.00M | — | — | — |" in (out / "progress.md").read_text()


def test_a_policy_that_cannot_run_is_retried_then_skipped(tmp_path: Path) -> None:
    cfg = load_config(None, SMALL)
    run, out = tmp_path / "run", tmp_path / "out"
    good = _learner(cfg)
    # valid file and digest, but a policy for another observation size: the evaluation itself fails
    obs, critic_obs, act = good.dims
    ppo = dataclasses.replace(cfg.ppo, symmetry_augment=False)  # no mirror maps for a foreign observation size
    bad = LearnerCore(ppo, cfg.reward, obs_dim=obs + 1, critic_obs_dim=critic_obs, action_dim=act)
    _save(bad, cfg, run / "checkpoints", 5, 1_000_000)
    w = ProgressWatcher(cfg, run, out, every=1e6, workers=0)
    assert w.pass_once() == [] and w.doc["skipped"] == []  # a first failure may be a dead worker: try again
    assert w.pass_once() == []
    (entry,) = w.doc["skipped"]
    assert entry["iteration"] == 5 and entry["env_steps"] == 1_000_000
    assert "evaluation failed" in entry["reason"] and "2 times" in entry["reason"]
    assert w.finished_steps == 1_000_000  # a skipped last checkpoint ends a --watch


def test_a_broken_progress_file_is_set_aside(tmp_path: Path) -> None:
    cfg = load_config(None, SMALL)
    out = tmp_path / "out"
    out.mkdir()
    (out / "progress.json").write_text("{not json")
    w = ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0)
    assert w.doc["points"] == [] and w.pass_once() == []
    assert (out / "progress.json.0.old").read_text() == "{not json"
    # one written under other settings is set aside too, rather than mixed with new points; so is one whose
    # points are malformed; the files set aside before are kept
    w._write()
    doc = json.loads((out / "progress.json").read_text())
    other = load_config(None, [*SMALL, "env.obs_noise=0.5"])  # the same eval keys, another env
    ProgressWatcher(other, tmp_path / "run", out, every=1e6, workers=0)
    assert json.loads((out / "progress.json.1.old").read_text()) == doc and not (out / "progress.json").exists()
    (out / "progress.json").write_text(json.dumps({**doc, "points": [{"iteration": "x"}]}))
    ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0)
    assert (out / "progress.json.2.old").is_file() and (out / "progress.json.0.old").read_text() == "{not json"
    # a point whose tracking is malformed (it would break the table and the figure) is refused the same way
    good = {"checkpoint": "c.pt", "iteration": 1, "env_steps": 1, "dv": [0.4], "success_by_dv": [1.0]}
    good |= {"unified_by_direction": {"+x": 1.0}, "recovery_time_s": 2.0, "vel_error_mps": 0.1}
    # so is one that lacks what the table and the figure read, or holds text where they want numbers, or a
    # skipped entry without its reason: each would stop the watcher at its first write
    lacking = [{k: v for k, v in good.items() if k != key} for key in ("unified_by_direction", "vel_error_mps")]
    # or numbers no float holds (10**400 parses as an int), or a count that is no count
    huge = [{**good, "success_by_dv": [10**400]}, {**good, "env_steps": 10**400}, {**good, "iteration": -1}]
    for bad_point in [*lacking, *huge, {**good, "success_by_dv": ["1.0"]}, {**good, "success_by_dv": [1.0, 0.5]}]:
        (out / "progress.json").write_text(json.dumps({**doc, "points": [bad_point]}))
        n = len(list(out.glob("progress.json.*.old")))
        assert ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0).doc["points"] == []
        assert len(list(out.glob("progress.json.*.old"))) == n + 1, bad_point
    other_dv = {**good, "iteration": 2, "env_steps": 2, "dv": [0.4, 0.8], "success_by_dv": [1.0, 1.0]}
    (out / "progress.json").write_text(json.dumps({**doc, "points": [good, other_dv]}))  # the columns differ
    assert ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0).doc["points"] == []
    (out / "progress.json").write_text(json.dumps({**doc, "skipped": [{"checkpoint": "c.pt"}]}))
    assert ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0).doc["skipped"] == []
    track = {"command": [0.0, 0.0, 0.5], "mean_velocity": [0.0, 0.0, 0.1], "rms_vel_error": 0.1}
    track |= {"rms_yaw_rate_error": 0.4, "fell": 0, "envs": 2}
    for bad in (
        "x",
        [{**track, "command": [0.5]}],
        [{**track, "fell": "no"}],
        [None],
        [{**track, "command": [10**400, 0, 0]}],
        [{k: v for k, v in track.items() if k != "rms_vel_error"}],  # the table reads it
    ):
        (out / "progress.json").write_text(json.dumps({**doc, "points": [{**good, "tracking": bad}]}))
        n = len(list(out.glob("progress.json.*.old")))
        ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0)
        assert len(list(out.glob("progress.json.*.old"))) == n + 1, bad
    (out / "progress.json").write_text(json.dumps({**doc, "points": [{**good, "tracking": [track]}]}))
    assert ProgressWatcher(cfg, tmp_path / "run", out, every=1e6, workers=0).doc["points"][0]["tracking"] == [track]


def test_a_file_from_older_code_is_resumed_when_it_only_lacks_new_keys(tmp_path: Path) -> None:
    """A resume under newer code that only added config keys keeps the earlier points: the stored settings are
    read as a stored config (a lacking key takes ``STORED_BEFORE_KEY``'s value, else today's default)."""
    from common.store.checkpoint import digest

    cfg = load_config(None, SMALL)
    out = tmp_path / "out"
    point = {"checkpoint": "c.pt", "iteration": 1, "env_steps": 1, "dv": [0.4], "success_by_dv": [1.0]}
    point |= {"unified_by_direction": {"+x": 1.0}, "recovery_time_s": 2.0, "vel_error_mps": 0.1}

    def stored(c: Any) -> dict[str, Any]:
        """progress.json as a watcher under ``c`` writes it, with one point."""
        w = ProgressWatcher(c, tmp_path / "run", out, every=1e6, workers=0)
        w.doc["points"].append(point)
        w._write()
        return dict(json.loads((out / "progress.json").read_text()))

    doc = stored(cfg)
    assert doc["settings"]["env"]["tracking_smooth_s"] == 0.0  # what the file stores, beside its digest

    def older(drop: str, base: dict[str, Any] | None = None, **changes: object) -> None:
        """progress.json as code that lacked env.<drop> would have written it (its digest without the key)."""
        d = base or doc
        env = {k: v for k, v in d["settings"]["env"].items() if k != drop} | changes
        then = {**d["settings"], "env": env}
        (out / "progress.json").write_text(json.dumps({**d, "settings": then, "settings_digest": digest(then)}))

    def kept(c: Any) -> bool:
        n = len(list(out.glob("progress.json.*.old")))
        points = ProgressWatcher(c, tmp_path / "run", out, every=1e6, workers=0).doc["points"]
        assert (points == [point]) == (len(list(out.glob("progress.json.*.old"))) == n)
        return bool(points == [point])

    # a key listed in STORED_BEFORE_KEY takes the value runs had before it, not today's default: a run at
    # obs_history 1 (the value before the key; 5 is today's default) keeps its points, one at 5 does not
    one_frame = load_config(None, [*SMALL, "env.obs_history=1"])
    older("obs_history", base=stored(one_frame))
    assert kept(one_frame)
    older("obs_history", base=stored(one_frame))
    assert not kept(cfg)
    older("tracking_smooth_s")
    assert kept(cfg)
    older("tracking_smooth_s")
    assert not kept(load_config(None, [*SMALL, "env.tracking_smooth_s=0.5"]))  # now set: other trials
    # a key not listed there takes today's default
    older("obs_noise")
    assert kept(cfg)
    older("obs_noise")
    assert not kept(load_config(None, [*SMALL, "env.obs_noise=0.5"]))
    # the stored sections are checked over the run's own other sections: a 0.01 s control period needs the
    # dataset's dt to match (today's default dataset section would refuse it)
    fine = load_config(None, [*SMALL, "robot.control_dt=0.01", "dataset.dt=0.01"])
    older("obs_noise", base=stored(fine))
    assert kept(fine)
    # other stored values, a key this code does not know, a value no float holds, or no stored settings at all
    # (a file older than them, whose digest differs) set the file aside, as before
    older("obs_noise", push_interval_s=[6.0, 9.0])
    assert not kept(cfg)
    older("obs_noise", no_such_key=1.0)
    assert not kept(cfg)
    older("obs_noise", tracking_sigma=10**400)  # an OverflowError in the config's coercion stopped the watcher
    assert not kept(cfg)
    env = {k: v for k, v in doc["settings"]["env"].items() if k != "tracking_smooth_s"}
    bare = {k: v for k, v in doc.items() if k != "settings"}
    (out / "progress.json").write_text(json.dumps({**bare, "settings_digest": digest({**doc["settings"], "env": env})}))
    assert not kept(cfg)


def test_cli_progress_one_pass(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    cfg = load_config(None, SMALL)
    run = tmp_path / "run"
    _save(_learner(cfg), cfg, run / "checkpoints", 7, 1_000_000)
    (run / "config.toml").write_text(to_toml(cfg))
    sets = [x for s in SMALL if s.startswith("eval.") for x in ("--set", s)]
    r = CliRunner().invoke(app, ["eval", "progress", str(run), "--workers", "0", *sets])
    assert r.exit_code == 0, r.output
    assert "| 1.00M | ckpt_000007.pt |" in r.output
    assert (run / "eval_progress" / "progress.png").is_file()
    r = CliRunner().invoke(app, ["eval", "progress", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "no config.toml" in r.output
