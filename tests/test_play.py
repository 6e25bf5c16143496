"""Offscreen rendering (issue 15): real frames from mujoco.Renderer through EGL / OSMesa, real videos through
imageio, and the evaluation's representative push reproduced frame for frame of the same rollout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import Config, load_config
from services.play.gl import configure_gl

ROOT = Path(__file__).resolve().parents[1]
STILL = ["eval.randomise=false", "env.reset_joint_noise=0", "env.obs_noise=0"]


@pytest.fixture(scope="module")
def gl() -> str:
    # raises GLError naming the missing library and the fix; leaves MUJOCO_GL unset for processes started later
    return configure_gl(export_env=False)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(None, STILL)


def standing(cfg: Config) -> np.ndarray:
    from common.robot import model as robot_model

    return robot_model.settle_standing(robot_model.load_model(cfg.robot))


def robot_mask(renderer: object, qpos: np.ndarray) -> np.ndarray:
    """[H, W] bool: pixels showing a robot geom (segmentation render: every geom but the floor)."""
    import mujoco

    from common.robot import names

    r = renderer.renderer  # type: ignore[attr-defined]
    renderer.scene(qpos)  # type: ignore[attr-defined]
    r.enable_segmentation_rendering()
    try:
        seg = r.render()  # [H, W, 2]: object id, object type
    finally:
        r.disable_segmentation_rendering()
    floor = names.geom_id(renderer.model, names.FLOOR_GEOM)  # type: ignore[attr-defined]
    is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return np.asarray(is_geom & (seg[..., 0] >= 0) & (seg[..., 0] != floor))


def test_a_frame_is_not_blank_and_shows_the_robot(gl: str, cfg: Config) -> None:
    from services.play.render import SceneRenderer

    r = SceneRenderer(cfg.robot, width=320, height=240)
    try:
        q = standing(cfg)
        img = r.frame(q)
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8
        # a black / single-colour buffer (a failed GL context) has variance 0; floor, sky and robot give ~35^2
        assert img.astype(np.float64).std() > 15.0, img.std()
        mask = robot_mask(r, q)
        # the 1.3 m G1 at 3.2 m fills a few percent of the frame, limbs drawn (visual capsules) included
        assert 0.01 < mask.mean() < 0.5, mask.mean()
        assert r.model.ngeom > 20  # limb capsules (robot.visual_geoms) are in the render model
    finally:
        r.close()


def test_robot_pixels_move_when_the_robot_moves(gl: str, cfg: Config) -> None:
    from common.robot import model as robot_model
    from common.robot import names
    from services.play.render import CameraSpec, SceneRenderer

    q0 = standing(cfg)
    q1 = q0.copy()
    base = names.RobotIndex.from_model(robot_model.load_model(cfg.robot)).base_qpos
    q1[base] += 0.5  # 0.5 m along world +x
    # fixed camera looking along +y (azimuth 90): world +x is screen right
    fixed = SceneRenderer(
        cfg.robot, width=320, height=240, camera=CameraSpec(mode="fixed", azimuth=90.0, elevation=0.0, distance=3.2)
    )
    track = SceneRenderer(
        cfg.robot, width=320, height=240, camera=CameraSpec(mode="track", azimuth=90.0, elevation=0.0, distance=3.2)
    )
    try:
        cols = np.arange(320)
        cx = {}
        for name, r in (("fixed", fixed), ("track", track)):
            m0, m1 = robot_mask(r, q0), robot_mask(r, q1)
            assert m0.any() and m1.any()
            cx[name] = (float((m0 * cols).sum() / m0.sum()), float((m1 * cols).sum() / m1.sum()))
            # the RGB frames differ too (not only the segmentation)
            diff = np.abs(r.frame(q0).astype(int) - r.frame(q1).astype(int)).mean()
            if name == "fixed":
                assert diff > 1.0, diff
        # 0.5 m at 3.2 m with MuJoCo's 45 deg fovy: 0.5 / (2 * 3.2 * tan 22.5 deg) * 240 px = 45 px to the right
        shift = cx["fixed"][1] - cx["fixed"][0]
        assert 30.0 < shift < 60.0, shift
        # the tracking camera keeps the robot where it was (its look-at point follows the pelvis)
        assert abs(cx["track"][1] - cx["track"][0]) < 3.0, cx["track"]
    finally:
        fixed.close()
        track.close()


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_has_the_expected_frames_and_size(gl: str, cfg: Config, tmp_path: Path, suffix: str) -> None:
    from services.play.core import PlayOptions, Push, play
    from services.play.video import VideoWriter, read_video

    opts = PlayOptions(duration_s=0.4, fps=25.0, width=160, height=120, pushes=(Push("+y", 0.5, 0.2),))
    out = tmp_path / f"clip{suffix}"
    with VideoWriter(out, opts.fps) as w:
        res = play(cfg, ["scripted:stand"], opts, w.append)
    # 0.4 s = 20 control steps of 20 ms, a frame every 2 steps, plus the frame at t = 0
    assert res.steps == 20 and res.frames == 11 and w.frames == 11
    assert read_video(out) == (11, (160, 120))
    assert not list(tmp_path.glob(".*tmp*")), "a temp file was left behind"


def test_compare_side_by_side_under_the_same_push(gl: str, cfg: Config) -> None:
    from services.play.core import PlayOptions, Push, play

    frames: list[np.ndarray] = []
    opts = PlayOptions(duration_s=0.2, fps=25.0, width=160, height=120, pushes=(Push("+x", 1.0, 0.1),))
    res = play(cfg, ["scripted:stand", "scripted:stand"], opts, frames.append)
    assert len(frames) == res.frames == 6
    assert frames[0].shape == (120, 2 * 160 + 4, 3)
    # the same controller under the same seed and push: both panels show the same robot (labels aside)
    last = frames[-1]
    left, right = last[30:, :160].astype(int), last[30:, 164:].astype(int)
    assert np.abs(left - right).mean() < 1.0


def test_eval_video_reproduces_the_evaluated_trial(gl: str, tmp_path: Path) -> None:
    """The representative lateral push is the same rollout as in the evaluation: the same fall step."""
    from common.eval import protocol as proto
    from services.eval.core import run_plan
    from services.play.core import eval_trial, representative_trial

    cfg = load_config(
        None,
        [
            *STILL,
            "eval.trials=3",
            "eval.envs_per_worker=4",
            "eval.directions=['+x', '+y']",
            "eval.dv_sweep=[0.3, 3.0]",
            "eval.dv_unified=3.0",
            "eval.push_time_s=0.4",
            "eval.post_window_s=1.0",
            "env.obs_noise=1.0",
        ],
    )
    timing = proto.Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunks = proto.plan_chunks(cfg.eval, envs_per_chunk=cfg.eval.envs_per_worker)
    run = run_plan(cfg, "scripted:stand", chunks, timing, workers=0)
    chunk, index = representative_trial(cfg)
    assert chunk["direction"][index] == "+y" and chunk["dv"][index] == 3.0 and index > 0  # not trivially env 0
    row = sum(len(c["dv"]) for c in chunks[: chunk["chunk"]]) + index
    expected = int(np.asarray(run["fall_step"])[row])
    assert expected >= timing.push_step  # a 3 m/s lateral push topples the PD stand after the push
    frames: list[np.ndarray] = []
    res = eval_trial(cfg, "scripted:stand", frames.append, width=96, height=64)
    assert res.fall_step == [expected]
    # trial 0 of 3 starts its window floor(0.5 / 3 * 40) = 6 steps after the reset (eval.push_time_spread_s 0.8)
    off = int(proto.push_offsets(np.array([0]), 3, timing.spread_steps)[0])
    assert off == 6 and res.steps == off + timing.total_steps
    assert len(frames) == (off + timing.total_steps) // 2 + 1


def test_cli_play_and_a_clear_error_without_gl(tmp_path: Path) -> None:
    out = tmp_path / "stand.gif"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "play",
            "scripted:stand",
            "--video",
            str(out),
            "--duration",
            "0.2",
            "--size",
            "96x64",
            "--push",
            "+y:0.5@0.1",
            "--no-randomise",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "6 frames" in res.stdout and out.is_file()
    bad = subprocess.run(
        [sys.executable, "-m", "cli.main", "play", "scripted:stand", "--video", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={"PATH": "/usr/bin:/bin", "MUJOCO_GL": "glfw", "PYTHONPATH": str(ROOT)},
    )
    assert bad.returncode == 3 and "egl" in bad.stderr and "apt-get install" in bad.stderr, bad.stderr
    res = subprocess.run(
        [sys.executable, "-m", "cli.main", "play", "scripted:stand", "--push", "sideways"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert res.returncode == 2 and "DIR:DV@T" in res.stderr


def test_cli_eval_push_video(tmp_path: Path) -> None:
    sets = [
        a
        for s in [
            *STILL,
            "eval.trials=1",
            "eval.directions=['+y']",
            "eval.dv_sweep=[3.0]",
            "eval.dv_unified=3.0",
            "eval.envs_per_worker=1",
            "eval.push_time_s=0.2",
            "eval.post_window_s=0.4",
        ]
        for a in ("--set", s)
    ]
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "eval",
            "push",
            "scripted:stand",
            "--workers",
            "0",
            "--out",
            str(tmp_path / "eval"),
            "--video",
            str(tmp_path / "videos"),
            *sets,
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    from services.play.video import read_video

    # the one trial is pushed in the middle of the 0.8 s spread (0.4 s later): 0.4 + 0.2 + 0.4 s = 50 control
    # steps, a frame every 2 + the first
    assert read_video(tmp_path / "videos" / "PD_stand.mp4") == (26, (640, 480))
    assert "trial 0" in res.stdout and (tmp_path / "eval" / "push.json").is_file()


def test_backend_choice_and_its_errors() -> None:
    from services.play.gl import GLError, choose_backend, library_present

    assert choose_backend({}) in ("egl", "osmesa")  # whichever is installed (scripts/system_deps.sh makes sure)
    with pytest.raises(GLError, match="needs 'egl' or 'osmesa'.*apt-get install libosmesa6"):
        choose_backend({"MUJOCO_GL": "glfw"})  # needs a display
    for backend, lib in (("osmesa", "libOSMesa"), ("egl", "libEGL")):
        if library_present(backend):
            assert choose_backend({"MUJOCO_GL": backend.upper()}) == backend
        else:
            with pytest.raises(GLError, match=f"{lib} is not installed.*apt-get install"):
                choose_backend({"MUJOCO_GL": backend})
