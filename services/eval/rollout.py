"""One evaluation chunk: E batched G1 envs walk under a fixed command, get one push each, and are recorded.

``run_chunk(job, progress)`` is what a worker process runs (services/eval/pool.py); it builds the env and the
controller and steps until every trial's window of ``Timing.total_steps`` control steps has passed. Trial t's
window starts ``push_offsets`` steps after the reset, so the pushes of a cell meet the gait at different phases.
Each env's Δv is applied in its heading frame just before window step ``push_step``. It returns per-trial traces
over the windows: fall step, planar velocity error, tilt (attitude error), roll and pitch rates, and on request
the dynamics features z_t and joint positions / velocities.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from common.config import Config, ConfigError, config_from_dict, fill_stored
from common.eval.protocol import DIRECTIONS, Timing, push_offsets

SCRIPTED = ("scripted:stand",)
Controller = Callable[[np.ndarray], np.ndarray]


class ControllerError(ValueError):
    """A checkpoint cannot be turned into a policy for this env (missing state, wrong dims)."""


def _find_policy_state(obj: Any, depth: int = 0) -> tuple[Mapping[str, Any], Mapping[str, Any]] | None:
    """(actor state dict, obs_norm torch state) anywhere in the first levels of a checkpoint payload."""
    if not isinstance(obj, Mapping) or depth > 3:
        return None
    actor, norm = obj.get("actor"), obj.get("obs_norm")
    if isinstance(actor, Mapping) and "log_std" in actor and isinstance(norm, Mapping) and "mean" in norm:
        # the normaliser the policy was published with (the learner's live one has moved on since)
        hist, version = obj.get("norm_history"), obj.get("version")
        if isinstance(hist, Mapping) and str(version) in hist:
            norm = hist[str(version)]
        return actor, norm
    for v in obj.values():
        found = _find_policy_state(v, depth + 1)
        if found is not None:
            return found
    return None


def check_action_space(path: str, trained: Config, cfg: Config) -> None:
    """Refuse to run a policy in an env that turns its actions into other joint targets than training did: the
    actions would drive the joints by the wrong amounts, silently (an effort-scaled policy on uniform scales);
    or that feeds it another number of stacked frames (env.obs_history)."""
    t, e = trained.env, cfg.env
    mine = (e.action_scale_mode, float(e.action_scale), e.active_joints, e.obs_history)
    theirs = (t.action_scale_mode, float(t.action_scale), t.active_joints, t.obs_history)
    if mine != theirs:
        raise ControllerError(
            f"checkpoint '{path}' was trained with env.action_scale_mode / action_scale / active_joints / "
            f"obs_history = {theirs}, this env has {mine}: pass the run's config (--config RUN/config.toml) or the "
            "same --set overrides"
        )


def load_policy_parts(path: str, cfg: Config, obs_dim: int, action_dim: int) -> tuple[Any, Any]:
    """(GaussianActor in eval mode, RunningMeanStd with the checkpoint's obs clip) of a learner checkpoint
    (torch.load(weights_only=True) via common.store.checkpoint).

    Hidden sizes come from the stored weights; the activation from ``ppo.activation`` (the same config that
    trained it). Observation and action sizes must match the env (e.g. the same ``env.active_joints``).
    """
    from common.rl.networks import GaussianActor, RunningMeanStd, actor_dims
    from common.store.checkpoint import load_checkpoint

    payload = load_checkpoint(path)
    found = _find_policy_state(payload)
    if isinstance(payload.get("config"), Mapping):  # the trained network's own activation / clip
        try:  # keys it predates: the values it trained with
            trained = config_from_dict(fill_stored(payload["config"]))
        except ConfigError as e:  # e.g. a key from newer code than this
            raise ControllerError(f"checkpoint '{path}': its stored config is not one this code reads: {e}") from e
        check_action_space(path, trained, cfg)
        cfg = trained
    if found is None:
        raise ControllerError(f"checkpoint '{path}': no actor state dict with an obs_norm beside it")
    actor_sd, norm_state = found
    layers = sorted(
        (int(m.group(1)), v) for k, v in actor_sd.items() if (m := re.fullmatch(r"mean_net\.(\d+)\.weight", k))
    )
    if not layers:
        raise ControllerError(f"checkpoint '{path}': actor has no mean_net linear layers")
    try:
        in_dim, _, products = actor_dims(actor_sd)
    except ValueError as e:
        raise ControllerError(f"checkpoint '{path}': {e}") from e
    out_dim = int(layers[-1][1].shape[0])
    if (in_dim, out_dim) != (obs_dim, action_dim):
        raise ControllerError(
            f"checkpoint '{path}': policy is obs {in_dim} -> action {out_dim}, env needs "
            f"{obs_dim} -> {action_dim} (check env.active_joints and env.obs_history)"
        )
    hidden = [int(w.shape[0]) for _, w in layers[:-1]]
    actor = GaussianActor(in_dim, out_dim, hidden, cfg.ppo.activation, 0.0, products)
    actor.load_state_dict(dict(actor_sd))
    actor.eval()
    norm = RunningMeanStd.from_torch_state(norm_state)
    norm.clip = float(cfg.ppo.obs_clip)
    return actor, norm


def load_policy(path: str, cfg: Config, obs_dim: int, action_dim: int) -> Controller:
    """The deterministic policy mu(o) of a learner checkpoint (``load_policy_parts``)."""
    import torch

    actor, norm = load_policy_parts(path, cfg, obs_dim, action_dim)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        o = norm.normalize_torch(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        out: np.ndarray = actor(o).numpy()
        return out

    return act


def make_controller(spec: str, cfg: Config, obs_dim: int, action_dim: int) -> tuple[Controller, np.ndarray]:
    """(controller, command [3]) for a checkpoint path or a scripted name.

    ``scripted:stand``: zero actions, i.e. the PD servos hold the default standing pose, with a zero command.
    """
    if spec == "scripted:stand":
        return (lambda obs: np.zeros((obs.shape[0], action_dim))), np.zeros(3)
    if spec.startswith("scripted:"):
        raise ControllerError(f"unknown scripted controller '{spec}' (known: {', '.join(SCRIPTED)})")
    return load_policy(spec, cfg, obs_dim, action_dim), np.asarray(cfg.eval.command, np.float64)


def eval_env_config(cfg: Config, timing: Timing) -> Config:
    """The env config of an evaluation: no training pushes, an episode longer than the trial (no time-outs)."""
    env = dataclasses.replace(
        cfg.env,
        push_dv_start=0.0,
        push_dv_end=0.0,
        episode_length_s=max(cfg.env.episode_length_s, (timing.total_steps + timing.spread_steps + 10) * timing.dt),
    )
    return dataclasses.replace(cfg, env=env)


def attitude_error(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Base tilt from upright in rad: the angle between body z and world z, cos(tilt) = cos(roll) cos(pitch)."""
    return np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))


def run_chunk(job: Mapping[str, Any], progress: Callable[[int], None]) -> dict[str, Any]:
    """Roll out one chunk (see module docstring); job = {cfg, controller, chunk, timing}."""
    from common.env.env import G1Env
    from common.env.frames import yaw_of
    from common.prior.features import KIN_LAYOUT

    timing = Timing(**job["timing"])
    cfg = eval_env_config(config_from_dict(job["cfg"]), timing)
    chunk = job["chunk"]
    dirs = np.array([DIRECTIONS[d] for d in chunk["direction"]], np.float64)  # [E, 2] heading frame
    dv = np.asarray(chunk["dv"], np.float64)  # [E]
    E, T, feats = len(dv), timing.total_steps, bool(chunk["features"])
    off = push_offsets(chunk["trial"], cfg.eval.trials, timing.spread_steps)  # [E] window start after reset
    env = G1Env(cfg, num_envs=E, seed=int(chunk["seed"]), randomise=cfg.eval.randomise, kinematic=feats)
    try:
        act, command = make_controller(str(job["controller"]), cfg, env.obs_dim, env.A)
        env.reset_envs(np.arange(E), np.tile(command, (E, 1)))
        obs, _ = env.observe()
        # unrecorded samples stay NaN: they exist only after a trial's fall, where the reduction masks anyway
        out = {k: np.full((E, T), np.nan, np.float32) for k in ("vel_err", "att_err", "roll_rate", "pitch_rate")}
        if feats:
            out["z"] = np.full((E, T, 16), np.nan, np.float32)
            out["qj"] = np.full((E, T, 58), np.nan, np.float32)
        fall_step = np.full(E, -1, np.int64)  # window step of the fall; 0 for a fall before the window began
        jsl = np.r_[
            np.arange(KIN_LAYOUT["qpos_j"].start, KIN_LAYOUT["qpos_j"].stop),
            np.arange(KIN_LAYOUT["qvel_j"].start, KIN_LAYOUT["qvel_j"].stop),
        ]
        rows, done = np.arange(E), 0  # done: trial steps reported to progress so far
        for k in range(T + int(off.max(initial=0))):
            j = k - off  # [E] each trial's window step
            due = np.flatnonzero(j == timing.push_step)
            if due.size:
                yaw = yaw_of(env.state[due, env.base_quat])  # [n]
                c, s = np.cos(yaw), np.sin(yaw)
                dx, dy = dirs[due, 0] * dv[due], dirs[due, 1] * dv[due]
                env.push(due, np.stack([c * dx - s * dy, s * dx + c * dy, np.zeros(due.size)], axis=1))
            res = env.step(act(obs))
            obs = res.obs
            live = (j >= 0) & (j < T)  # [E] trials inside their window at this step
            r, w = rows[live], j[live]
            d = env.diagnostics()
            err = d["base_linvel_h"][:, :2] - d["command"][:, :2]  # [E, 2] planar tracking error, heading frame
            out["vel_err"][r, w] = np.linalg.norm(err, axis=1)[live]
            out["att_err"][r, w] = attitude_error(d["roll"], d["pitch"])[live]
            out["roll_rate"][r, w] = d["base_angvel_b"][live, 0]
            out["pitch_rate"][r, w] = d["base_angvel_b"][live, 1]
            if feats:
                out["z"][r, w] = d["z"][live]
                out["qj"][r, w] = d["kin"][live][:, jsl]
            new = (fall_step < 0) & res.fell & (j < T)
            fall_step[new] = np.maximum(j[new], 0)
            if np.all((fall_step >= 0) | (j >= T - 1)):  # every trial fell or saw its window out
                break
            if k % 10 == 9:  # progress in recorded trial steps: E x T in all, however early the chunk ends
                n = int(np.clip(j + 1, 0, T).sum())
                progress(n - done)
                done = n
        progress(E * T - done)
    finally:
        env.close()
    return {"fall_step": fall_step, **out}
