"""``adp export CHECKPOINT --onnx policy.onnx``: the deployable policy as one ONNX graph plus its description.

The graph maps the raw actor observation o [N, Do] (common/env/observations.py, unnormalised, SI units) to

    joint_targets [N, 29] = default_pose + S(s ⊙ clip(mu(clip((o - mean) / std, ±obs_clip)), ±action_clip))
    action        [N, A]  = clip(mu(...), ±action_clip)

exactly what ``G1Env.step`` does with a policy action (S scatters the A active joints into the 29 in
``JOINT_NAMES`` order; inactive joints hold the default pose). ``action`` is what the next observation's
``prev_action`` term must hold. Mean and std are the normaliser the checkpoint's policy version was published
with, as float32 constants, std = max(sqrt(var + eps), STD_FLOOR) (``RunningMeanStd.std``).

Everything a deployment needs besides the graph -- joint order, default pose, PD gains and torque limits, action
scale and clip, control period, the observation layout with each term's slice, unit and scale -- is written to a
JSON sidecar beside it (``policy.json`` for ``policy.onnx``) and embedded in the ONNX file's metadata under
``adp_policy`` (the same JSON), so the file alone is enough. The action delay and noise of training are not in
the graph (they model the robot, not the controller).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.config import Config
from common.env import observations
from common.robot import names
from common.store.atomic import atomic_write_bytes, atomic_write_text

FORMAT = "adp-policy-onnx"
FORMAT_VERSION = 2  # 2: observation.history, frame_dim and the terms of every stacked frame
METADATA_KEY = "adp_policy"
OPSET = 18

OBS_TERMS: dict[str, tuple[str, str]] = {  # term -> (unit, meaning)
    "gyro": ("rad/s", "pelvis angular velocity in the pelvis (IMU) frame"),
    "gravity": ("1", "unit gravity direction in the pelvis frame (projected gravity; [0, 0, -1] upright)"),
    "joint_pos": ("rad", "positions of the 29 joints (joint_names order) minus default_pose"),
    "joint_vel": ("rad/s", "velocities of the 29 joints (joint_names order)"),
    "prev_action": ("1", "the graph's previous 'action' output (zeros after a reset)"),
    "command": ("m/s, m/s, rad/s", "command vx, vy in the heading (yaw-only) frame and yaw rate wz"),
    "clock": ("1", "sin, cos of 2 pi phase, phase = (time since reset / gait_period_s) mod 1; zeros without a clock"),
}


class ExportError(ValueError):
    """The checkpoint cannot be exported, or an ONNX file is not an ADP policy of the expected size."""


class PolicyGraph(nn.Module):
    """Normaliser + actor mean + action clip / scale / default pose -> (joint targets [N, 29], action [N, A])."""

    def __init__(
        self,
        mean_net: nn.Module,
        mean: np.ndarray,
        std: np.ndarray,
        obs_clip: float,
        action_clip: float,
        action_scale: np.ndarray,
        default_pose: np.ndarray,
        active: np.ndarray,
    ) -> None:
        super().__init__()
        self.mean_net = mean_net
        self.register_buffer("obs_mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(np.asarray(std), dtype=torch.float32))
        A = int(np.asarray(active).size)
        scatter = torch.zeros(A, 29)
        scales = np.broadcast_to(np.asarray(action_scale, np.float64), (A,))
        scales_t = torch.as_tensor(scales.copy(), dtype=torch.float32)
        scatter[torch.arange(A), torch.as_tensor(np.asarray(active), dtype=torch.long)] = scales_t
        self.register_buffer("scatter", scatter)  # [A, 29]: s_i on (i, active[i]), exact zeros elsewhere
        self.register_buffer("default_pose", torch.as_tensor(np.asarray(default_pose), dtype=torch.float32))
        self.obs_clip, self.action_clip = float(obs_clip), float(action_clip)

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    scatter: torch.Tensor
    default_pose: torch.Tensor

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        o = ((obs - self.obs_mean) / self.obs_std).clamp(-self.obs_clip, self.obs_clip)  # [N, Do]
        a = self.mean_net(o).clamp(-self.action_clip, self.action_clip)  # [N, A]
        return self.default_pose + a @ self.scatter, a  # [N, 29], [N, A]


def action_scales(cfg: Config) -> np.ndarray:
    """s [A], rad per unit action of the driven joints, exactly as the env scales them (common/env/actions.py)."""
    from common.env.actions import model_action_scales
    from common.robot.model import load_model

    model = load_model(cfg.robot)
    idx = names.RobotIndex.from_model(model)
    return model_action_scales(
        cfg.env.action_scale_mode, cfg.env.action_scale, model, idx.actuator[idx.group(cfg.env.active_joints)]
    )


def build_graph(checkpoint: str, cfg: Config) -> tuple[PolicyGraph, int, int, dict[str, Any]]:
    """(graph, obs dim, action dim, facts about the checkpoint) for ``cfg``'s env (active joints, scales)."""
    from common.robot.pose import standing_joint_targets
    from common.store.checkpoint import load_checkpoint
    from services.eval.rollout import ControllerError, load_policy_parts

    active = np.array([names.JOINT_NAMES.index(j) for j in names.joint_group(cfg.env.active_joints)], np.int64)
    A = int(active.size)
    Do = observations.policy_obs_dim(A, cfg.env.obs_history)
    try:
        actor, norm = load_policy_parts(checkpoint, cfg, Do, A)
    except ControllerError as e:
        raise ExportError(str(e)) from e
    payload = load_checkpoint(checkpoint)
    graph = PolicyGraph(
        actor,  # its forward is the mean mu(o), product inputs included
        norm.mean,
        norm.std(),
        norm.clip,
        cfg.env.action_clip,
        action_scales(cfg),
        standing_joint_targets(),
        active,
    ).eval()
    facts = {
        "checkpoint": str(checkpoint),
        "iteration": int(payload.get("iteration", -1)),
        "activation": actor.activation,
        "hidden": list(actor.hidden),
        "obs_clip": norm.clip,
    }
    return graph, Do, A, facts


def description(cfg: Config, Do: int, A: int, facts: dict[str, Any]) -> dict[str, Any]:
    """The sidecar: everything a deployment needs besides the graph."""
    from common.robot.model import load_model
    from common.robot.pose import standing_joint_targets

    model = load_model(cfg.robot)
    idx = names.RobotIndex.from_model(model)
    act = idx.actuator
    active = [j for j in names.joint_group(cfg.env.active_joints)]
    terms = []
    frame_dim = observations.actor_obs_dim(A)
    for k in range(cfg.env.obs_history):  # frame k: the frame of k control steps ago, newest first
        for name, start, stop in observations.actor_obs_layout(A):
            unit, meaning = OBS_TERMS[name]
            terms.append(
                {
                    "name": name,
                    "frame": k,
                    "start": k * frame_dim + start,
                    "stop": k * frame_dim + stop,
                    "size": stop - start,
                    "scale": 1.0,
                    "unit": unit,
                    "meaning": meaning,
                }
            )
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **facts,
        "inputs": {"obs": {"shape": ["N", Do], "dtype": "float32"}},
        "outputs": {
            "joint_targets": {"shape": ["N", 29], "dtype": "float32", "unit": "rad"},
            "action": {"shape": ["N", A], "dtype": "float32"},
        },
        "joint_names": list(names.JOINT_NAMES),
        "active_joints": active,
        "active_joint_indices": [names.JOINT_NAMES.index(j) for j in active],
        "default_pose": [float(x) for x in standing_joint_targets()],
        "gait_period_s": float(cfg.dataset.walk_gait[0]) if cfg.env.gait_clock else 0.0,
        "pd": {
            "kp": [float(x) for x in model.actuator_gainprm[act, 0]],
            "kd": [float(x) for x in -model.actuator_biasprm[act, 2]],
            "torque_limit": [float(x) for x in model.actuator_forcerange[act, 1]],
            "law": "tau = clip(kp (joint_target - q) - kd qdot, -torque_limit, torque_limit)",
        },
        "action_scale": [float(x) for x in action_scales(cfg)],  # rad per unit action, per active joint
        "action_scale_mode": cfg.env.action_scale_mode,
        "action_clip": float(cfg.env.action_clip),
        "control_dt": float(cfg.robot.control_dt),
        "physics_dt": float(cfg.robot.physics_dt),
        "observation": {
            "dim": Do,
            "history": cfg.env.obs_history,
            "frame_dim": frame_dim,
            "history_rule": "frame 0 is this control step's, frame k the one of k steps before; after a (re)start "
            "every frame holds the first observation",
            "terms": terms,
            "normalisation": "inside the graph: clip((obs - mean) / std, -obs_clip, obs_clip); feed raw values "
            "(each term's scale is 1: observations are SI units, not pre-scaled)",
        },
        "default_command": [float(x) for x in cfg.eval.command],
        "loop": "every control_dt: build obs from the terms, run the graph, send joint_targets to the PD servos, "
        "keep action for the next obs's prev_action",
    }


def export_onnx(checkpoint: str, cfg: Config, out: str | Path) -> tuple[Path, Path, dict[str, Any]]:
    """Write ``out`` (.onnx, metadata included) and its JSON sidecar atomically; returns (onnx, json, sidecar)."""
    import onnx

    out = Path(out)
    graph, Do, A, facts = build_graph(checkpoint, cfg)
    desc = description(cfg, Do, A, facts)
    example = torch.zeros(2, Do)
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation chatter about its own internals
        tmp_path = Path(tmp) / "policy.onnx"
        torch.onnx.export(
            graph,
            (example,),
            str(tmp_path),
            input_names=["obs"],
            output_names=["joint_targets", "action"],
            opset_version=OPSET,
            dynamo=True,
            dynamic_shapes={"obs": {0: torch.export.Dim("N")}},
            verbose=False,
            external_data=False,
        )
        proto = onnx.load(str(tmp_path))
    onnx.checker.check_model(proto)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(desc)
    data = proto.SerializeToString()
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, data)
    desc_file = {**desc, "onnx": out.name, "onnx_sha256": hashlib.sha256(data).hexdigest()}
    side = out.with_suffix(".json")
    atomic_write_text(side, json.dumps(desc_file, indent=2) + "\n")
    return out, side, desc_file


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``adp_policy`` JSON embedded in an exported ONNX file."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in meta:
        raise ExportError(f"'{path}': no '{METADATA_KEY}' metadata (not exported by `adp export`)")
    out: dict[str, Any] = json.loads(meta[METADATA_KEY])
    return out


def onnx_controller(
    path: str | Path, obs_dim: int, action_dim: int, action_scales: np.ndarray | None = None
) -> Callable[[np.ndarray], np.ndarray]:
    """obs [E, Do] -> the graph's ``action`` [E, A] through onnxruntime (``adp play --onnx``). With
    ``action_scales`` (the env's, rad per unit action) a graph exported for other scales is refused: its actions
    would drive the joints by the wrong amounts."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inp,) = sess.get_inputs()
    outs = [o.name for o in sess.get_outputs()]
    if "action" not in outs or inp.name != "obs":
        raise ExportError(
            f"'{path}': expected input 'obs' and output 'action' (an `adp export` file), got {inp.name} -> {outs}"
        )
    d_in = inp.shape[1]
    if isinstance(d_in, int) and d_in != obs_dim:
        meta = sess.get_modelmeta().custom_metadata_map
        frames = json.loads(meta[METADATA_KEY]).get("observation", {}).get("history") if METADATA_KEY in meta else None
        hint = f"; it was exported for env.obs_history = {frames}" if frames else ""
        raise ExportError(
            f"'{path}': graph takes obs of {d_in}, the env gives {obs_dim} "
            f"(check env.active_joints and env.obs_history{hint})"
        )
    a_out = next(o for o in sess.get_outputs() if o.name == "action").shape[1]
    if isinstance(a_out, int) and a_out != action_dim:
        raise ExportError(f"'{path}': graph gives {a_out} actions, the env takes {action_dim}")
    if action_scales is not None:
        meta = sess.get_modelmeta().custom_metadata_map
        if METADATA_KEY in meta:
            theirs = np.atleast_1d(np.asarray(json.loads(meta[METADATA_KEY]).get("action_scale"), np.float64))
            ours = np.asarray(action_scales, np.float64)
            if theirs.size not in (1, ours.size) or not np.allclose(np.broadcast_to(theirs, ours.shape), ours):
                raise ExportError(
                    f"'{path}': graph was exported for action scales {np.round(theirs, 3).tolist()}, the env uses "
                    f"{np.round(ours, 3).tolist()} (check env.action_scale and env.action_scale_mode)"
                )

    def act(obs: np.ndarray) -> np.ndarray:
        out = sess.run(["action"], {"obs": np.asarray(obs, np.float32)})[0]
        return np.asarray(out)

    return act
