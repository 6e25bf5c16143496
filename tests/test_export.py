"""``adp export`` (issue 15): the ONNX graph run by onnxruntime agrees with the torch policy + the env's action
path, on random and on recorded observations; the sidecar describes the layout the env really uses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]
# onnxruntime and torch sum the 5-frame input (420 values, the default env.obs_history) in other orders: a few
# float32 ulps of outputs up to ~10 (1.1e-5 measured on random observations; 1e-5 held with one frame)
TOL = 2e-5


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Config, Path, np.ndarray]:
    """A freshly initialised learner checkpoint made non-trivial: the normaliser fitted to recorded observations
    of the PD stand under pushes (so mean / std are far from 0 / 1), the actor's last layer scaled up (so actions
    reach the action clip). Returns (config, checkpoint, recorded observations [N, Do])."""
    from common.config import config_to_dict
    from common.env.env import G1Env
    from common.store.checkpoint import save_checkpoint
    from services.learner.core import learner_for_task

    tmp = tmp_path_factory.mktemp("export")
    cfg = load_config(
        None,
        [
            "ppo.actor_hidden=[64, 32]",
            "ppo.critic_hidden=[16]",
            "env.action_scale=0.3",
            'env.action_scale_mode="effort"',
        ],
    )
    env = G1Env(cfg, num_envs=8, seed=3)
    rng = np.random.default_rng(0)
    recorded = []
    obs, _ = env.observe()
    for k in range(60):
        if k % 20 == 10:
            env.push(np.arange(8), rng.uniform(-1.0, 1.0, (8, 3)))
        recorded.append(obs)
        obs = env.step(rng.normal(0.0, 0.5, (8, env.A))).obs
    rec = np.concatenate(recorded).astype(np.float32)  # [480, Do]
    learner = learner_for_task(cfg)
    env.close()
    learner.obs_norm.update(rec)
    learner.norm_history[learner.version] = learner.obs_norm.copy()
    with torch.no_grad():
        last = learner.actor.mean_net[-1]
        assert isinstance(last, torch.nn.Linear)
        last.weight.mul_(300.0)  # |mu| up to ~15: some actions beyond the clip (10)
    path = save_checkpoint(tmp, 5, learner.checkpoint_payload(config=config_to_dict(cfg)), keep_last=1)
    return cfg, path, rec


@pytest.fixture(scope="module")
def exported(
    setup: tuple[Config, Path, np.ndarray], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path, dict]:
    from services.export.core import export_onnx

    cfg, ckpt, _ = setup
    return export_onnx(str(ckpt), cfg, tmp_path_factory.mktemp("onnx") / "policy.onnx")


def reference(cfg: Config, path: Path, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(joint targets [N, 29], clipped action [N, A]) the way evaluation and G1Env.step compute them."""
    from common.robot import names
    from common.robot.pose import standing_joint_targets
    from services.eval.rollout import load_policy

    active = [names.JOINT_NAMES.index(j) for j in names.joint_group(cfg.env.active_joints)]
    act = load_policy(str(path), cfg, obs.shape[1], len(active))
    a = np.clip(act(obs).astype(np.float64), -cfg.env.action_clip, cfg.env.action_clip)
    targets = np.tile(standing_joint_targets(), (obs.shape[0], 1))
    targets[:, active] += sheet_scales(cfg) * a
    return targets, a


def sheet_scales(cfg: Config) -> np.ndarray:
    """s_j = action_scale * tau_max / kp from the figures sheet itself (not the compiled model the env reads)."""
    from common.robot import names
    from common.robot.mjcf import joint_spec

    specs = [joint_spec(j) for j in names.joint_group(cfg.env.active_joints)]
    return np.array([cfg.env.action_scale * float(sp["torque"]) / float(sp["kp"]) for sp in specs])


def test_onnx_agrees_with_the_torch_policy(
    setup: tuple[Config, Path, np.ndarray], exported: tuple[Path, Path, dict]
) -> None:
    import onnxruntime as ort

    from services.export.core import read_metadata

    cfg, ckpt, rec = setup
    out, side, desc = exported
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    Do = rec.shape[1]
    random_obs = (rng.normal(0.0, 3.0, (512, Do)) * rec.std(0) + rec.mean(0)).astype(np.float32)
    worst = {}
    for name, obs in (("random", random_obs), ("recorded", rec)):
        targets, action = sess.run(["joint_targets", "action"], {"obs": obs})
        ref_t, ref_a = reference(cfg, ckpt, obs)
        worst[name] = max(float(np.abs(targets - ref_t).max()), float(np.abs(action - ref_a).max()))
        assert worst[name] <= TOL, (name, worst[name])
        print(f"onnx vs torch, {name} obs: max |diff| {worst[name]:.2e}")
        assert targets.shape == (obs.shape[0], 29)
    ref_t, ref_a = reference(cfg, ckpt, random_obs)
    assert np.abs(ref_a).max() == cfg.env.action_clip  # the clip is exercised, not only the linear range
    assert np.ptp(ref_t, axis=0).max() > 1.0  # targets move: the test is not comparing constants
    # a batch of one (deployment) and any batch size
    one = sess.run(["joint_targets"], {"obs": rec[:1]})[0]
    assert np.abs(one - reference(cfg, ckpt, rec[:1])[0]).max() <= TOL
    # the sidecar and the embedded metadata agree and describe the env's layout
    meta = read_metadata(out)
    on_disk = json.loads(side.read_text())
    assert (
        {k: v for k, v in on_disk.items() if k not in ("onnx", "onnx_sha256")}
        == meta
        == {k: v for k, v in desc.items() if k not in ("onnx", "onnx_sha256")}
    )
    terms: dict[str, tuple[int, int]] = {}
    for t in meta["observation"]["terms"]:  # every frame's terms, newest frame first: keep the newest
        terms.setdefault(t["name"], (t["start"], t["stop"]))
    assert meta["observation"]["history"] == cfg.env.obs_history
    F = Do // cfg.env.obs_history  # one frame's size; the input stacks H of them, newest first
    assert terms["gyro"] == (0, 3) and terms["command"] == (F - 5, F - 2) and terms["clock"] == (F - 2, F)
    assert terms["prev_action"] == (F - 5 - len(meta["active_joints"]), F - 5)
    assert np.allclose(meta["action_scale"], sheet_scales(cfg)) and meta["action_scale_mode"] == "effort"
    assert meta["action_scale"][4] == pytest.approx(0.3 * 50 / 20)  # left ankle pitch: tau_max 50 N m, kp 20
    assert meta["control_dt"] == cfg.robot.control_dt
    assert len(meta["pd"]["kp"]) == len(meta["joint_names"]) == len(meta["default_pose"]) == 29
    assert all(k > 0 for k in meta["pd"]["kp"]) and all(d > 0 for d in meta["pd"]["kd"])
    # the recorded obs really follow the layout: gravity is a unit vector, joint_pos is relative to the default
    g = rec[:, slice(*terms["gravity"])]
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=0.2)  # noisy (obs_noise) unit vectors


def test_play_runs_the_exported_file(
    setup: tuple[Config, Path, np.ndarray], exported: tuple[Path, Path, dict], tmp_path: Path
) -> None:
    from services.export.core import onnx_controller

    cfg, ckpt, rec = setup
    out = exported[0]
    act = onnx_controller(out, rec.shape[1], 15)
    assert np.abs(act(rec[:7]) - reference(cfg, ckpt, rec[:7])[1]).max() <= TOL
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "play",
            "--onnx",
            str(out),
            "--video",
            str(tmp_path / "o.gif"),
            "--duration",
            "0.2",
            "--size",
            "64x48",
            "--set",
            "env.action_scale=0.3",
            # settings the graph was not exported for: play takes H, the joints and the scale rule from its metadata
            "--set",
            "env.obs_history=2",
            "--set",
            'env.active_joints="all"',
            "--set",
            'env.action_scale_mode="uniform"',
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "6 frames" in res.stdout
    # a graph for another obs size is refused with the reason
    from services.export.core import ExportError

    with pytest.raises(ExportError, match=f"active_joints.*exported for env.obs_history = {cfg.env.obs_history}"):
        onnx_controller(out, rec.shape[1] + 14, 29)
    # and a graph for other action scales (the uniform 0.3 of the same config without the effort mode)
    with pytest.raises(ExportError, match="action_scale_mode"):
        onnx_controller(out, rec.shape[1], 15, np.full(15, 0.3))
    onnx_controller(out, rec.shape[1], 15, sheet_scales(cfg))  # its own scales pass
    from services.play.core import onnx_config

    other = load_config(overrides=["env.obs_history=3", 'env.active_joints="all"', 'env.action_scale_mode="uniform"'])
    got = onnx_config(other, str(out)).env
    assert (got.obs_history, got.active_joints, got.action_scale_mode) == (cfg.env.obs_history, "legs_waist", "effort")
    assert onnx_config(other, str(ckpt)) is other  # not an exported graph: the config stays


def test_cli_export(setup: tuple[Config, Path, np.ndarray], tmp_path: Path) -> None:
    cfg, ckpt, _ = setup
    out = tmp_path / "cli.onnx"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "export",
            str(ckpt),
            "--onnx",
            str(out),
            "--set",
            "env.action_scale=0.3",
            "--set",
            'env.action_scale_mode="effort"',
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert out.is_file() and out.with_suffix(".json").is_file()
    res = subprocess.run(
        [sys.executable, "-m", "cli.main", "export", str(ckpt), "--onnx", str(out), "--set", "env.active_joints=all"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 2 and "active_joints" in res.stderr


def test_checkpoint_refused_in_an_env_with_other_action_scales(
    setup: tuple[Config, Path, np.ndarray],
) -> None:
    """The .pt path refuses what the ONNX path refuses: the checkpoint (effort, 0.3) under the default config
    (uniform, 0.25) would drive its joints by other amounts. In process, then as `adp eval track` sees it."""
    from services.eval.rollout import ControllerError, load_policy

    cfg, ckpt, rec = setup
    with pytest.raises(ControllerError, match="action_scale_mode"):
        load_policy(str(ckpt), load_config(None), rec.shape[1], 15)
    load_policy(str(ckpt), cfg, rec.shape[1], 15)  # its own config passes
    res = subprocess.run(
        [sys.executable, "-m", "cli.main", "eval", "track", str(ckpt), "--envs", "1", "--duration", "0.2"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert res.returncode == 2 and "action_scale_mode" in res.stderr and "Traceback" not in res.stderr


def test_checkpoint_from_before_the_option_counts_as_uniform(
    setup: tuple[Config, Path, np.ndarray], tmp_path: Path
) -> None:
    """A checkpoint whose stored config has no env.action_scale_mode was trained before the option existed, with
    the uniform scale: it runs under a uniform config and is refused under the default (effort) one."""
    from common.store.checkpoint import load_checkpoint, save_checkpoint
    from services.eval.rollout import ControllerError, load_policy

    cfg, ckpt, rec = setup
    payload = load_checkpoint(str(ckpt))
    env_cfg = dict(payload["config"]["env"])
    del env_cfg["action_scale_mode"]
    payload["config"] = {**payload["config"], "env": env_cfg}
    old = save_checkpoint(tmp_path, 7, payload, keep_last=1)
    uniform = load_config(None, ["env.action_scale=0.3", 'env.action_scale_mode="uniform"'])
    load_policy(str(old), uniform, rec.shape[1], 15)
    with pytest.raises(ControllerError, match="uniform"):
        load_policy(str(old), load_config(None, ["env.action_scale=0.3"]), rec.shape[1], 15)
