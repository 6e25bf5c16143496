"""``adp play``: roll a policy out in the G1 env and render it offscreen, alone or beside another under the same
pushes; and the representative lateral push of ``adp eval push --video``.

A *panel* is one controller in its own ``G1Env`` (common/env) stepped exactly as an evaluation chunk is
(services/eval/rollout.run_chunk): reset every env with the fixed command, observe, then per control step apply
the pushes due (Δv in the robot's heading frame at that instant, ``G1Env.push``), step, read the diagnostics.
One env index of the panel is drawn. Side-by-side panels use the same seed, so both policies meet the same
randomised robot, reset noise and pushes (common random numbers, as in ``adp eval``).

Frames: the state at t = 0 and after every ``stride`` control steps, stride = 1 / (fps · control_dt), so a clip
of D seconds has round(D / dt) // stride + 1 frames. A panel whose robot falls (the env's terminations, as in
evaluation) freezes on its terminal pose with "FELL at t" while the others go on.

Import after ``services.play.gl.configure_gl()``.
"""

from __future__ import annotations

import dataclasses
import re
import time
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import ActionScaleMode, Config, JointGroup
from common.eval.protocol import DIRECTIONS
from services.play.render import CameraSpec, Overlay, SceneRenderer, side_by_side

Progress = Callable[[int], None]
FrameSink = Callable[[np.ndarray], None]
_PUSH = re.compile(r"^\s*([+-][xy])\s*:\s*([0-9.]+)\s*@\s*([0-9.]+)\s*$")


class PlayError(ValueError):
    """Bad play options (push syntax, fps, sizes); the message names the option."""


@dataclasses.dataclass(frozen=True)
class Push:
    """A scheduled push: Δv (m/s) along a heading-frame direction ('+x' forward, '+y' the robot's left) at t."""

    direction: str
    dv: float
    time_s: float

    @classmethod
    def parse(cls, text: str) -> Push:
        """'DIR:DV@T', e.g. '+y:3.0@2.0' = 3 m/s to the robot's left at t = 2 s."""
        m = _PUSH.match(text)
        if not m:
            raise PlayError(
                f"--push '{text}': expected DIR:DV@T with DIR one of {', '.join(DIRECTIONS)}, "
                f"e.g. '+y:3.0@2.0' (3 m/s to the left at 2 s)"
            )
        return cls(m.group(1), float(m.group(2)), float(m.group(3)))


@dataclasses.dataclass(frozen=True)
class PlayOptions:
    duration_s: float = 6.0
    fps: float = 25.0
    width: int = 640  # per panel
    height: int = 480
    command: tuple[float, float, float] | None = None  # None: eval.command (zero for scripted:stand)
    pushes: tuple[Push, ...] = ()
    camera: CameraSpec = dataclasses.field(default_factory=CameraSpec)
    shadows: bool = False
    randomise: bool | None = None  # None: eval.randomise
    seed: int | None = None  # None: eval.seed


@dataclasses.dataclass
class PlayResult:
    frames: int
    steps: int
    fell_at_s: list[float | None]  # per panel: time of the fall since the reset (the clip's clock)
    fall_step: list[int]  # per panel, -1 if it stood; eval_trial: in the trial's window, as run_chunk's fall_step
    render_s: float  # wall time spent rendering frames
    wall_s: float

    @property
    def render_fps(self) -> float:
        return self.frames / self.render_s if self.render_s > 0 else float("nan")


def frame_stride(fps: float, dt: float) -> int:
    """Control steps per frame; fps must divide the control rate 1/dt."""
    stride = int(round(1.0 / (fps * dt)))
    if stride < 1 or abs(stride * fps * dt - 1.0) > 1e-6:
        rate = 1.0 / dt
        ok = [f"{rate / s:g}" for s in range(1, 11) if abs(rate / s - round(rate / s)) < 1e-9]
        raise PlayError(f"--fps {fps:g} does not divide the control rate {rate:g} Hz (try {', '.join(ok)})")
    return stride


def play_config(cfg: Config, duration_s: float) -> Config:
    """Evaluation's env settings: no training pushes, an episode longer than the clip (no time-outs)."""
    env = dataclasses.replace(
        cfg.env, push_dv_start=0.0, push_dv_end=0.0, episode_length_s=max(cfg.env.episode_length_s, duration_s + 1.0)
    )
    return dataclasses.replace(cfg, env=env)


def onnx_config(cfg: Config, path: str) -> Config:
    """``cfg`` with the env settings an exported graph was built for, read from its ``adp_policy`` metadata: the
    stacked frames (env.obs_history), the driven joints (env.active_joints) and the action-scale rule
    (env.action_scale_mode), so ``adp play --onnx`` needs no run config for them. A file that cannot be read or has
    no metadata, or joints that match no named group, keeps ``cfg``'s values; ``onnx_controller`` then checks the
    sizes."""
    from common.robot import names
    from services.export.core import read_metadata

    try:
        meta = read_metadata(path)
    except Exception:  # no metadata or not an ONNX file: onnx_controller gives the reason when it loads the graph
        return cfg
    env = cfg.env
    history = meta.get("observation", {}).get("history")
    if isinstance(history, int) and not isinstance(history, bool) and 1 <= history <= 50:
        env = dataclasses.replace(env, obs_history=history)
    joints = meta.get("active_joints")
    if isinstance(joints, list):
        group = next((g for g, js in names.JOINT_GROUPS.items() if list(js) == joints), None)
        if group in typing.get_args(JointGroup):
            env = dataclasses.replace(env, active_joints=typing.cast(JointGroup, group))
    mode = meta.get("action_scale_mode")
    if mode in typing.get_args(ActionScaleMode):
        env = dataclasses.replace(env, action_scale_mode=typing.cast(ActionScaleMode, mode))
    return dataclasses.replace(cfg, env=env)


def label_of(spec: str) -> str:
    if spec.endswith(".onnx"):
        return Path(spec).name
    from services.eval.core import label_of as eval_label

    return eval_label(spec)


def controller(
    spec: str, cfg: Config, obs_dim: int, action_dim: int
) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
    """(obs [E, Do] -> actions [E, A], default command [3]) for a checkpoint, scripted:stand or an .onnx file."""
    if spec.endswith(".onnx"):
        from services.export.core import action_scales, onnx_controller

        act = onnx_controller(spec, obs_dim, action_dim, action_scales(cfg))
        return act, np.asarray(cfg.eval.command, np.float64)
    from services.eval.rollout import make_controller

    return make_controller(spec, cfg, obs_dim, action_dim)


class Panel:
    """One controller in its own batched env; env ``index`` is the one drawn."""

    def __init__(
        self,
        cfg: Config,
        spec: str,
        *,
        num_envs: int,
        seed: int,
        index: int,
        randomise: bool,
        command: Sequence[float] | None,
        renderer: SceneRenderer,
        label: str,
        kinematic: bool = False,
    ) -> None:
        from common.env.env import G1Env

        self.cfg, self.spec, self.index, self.label = cfg, spec, int(index), label
        self.env = G1Env(cfg, num_envs=num_envs, seed=seed, randomise=randomise, kinematic=kinematic)
        E = self.env.E
        self.act, default_cmd = controller(spec, cfg, self.env.obs_dim, self.env.A)
        self.command = np.asarray(default_cmd if command is None else command, np.float64).reshape(3)
        self.env.reset_envs(np.arange(E), np.tile(self.command, (E, 1)))
        self.obs, _ = self.env.observe()
        self.renderer = renderer
        env = self.env
        self.qpos = np.array(env.state[self.index, env.qpos_sl])
        self.vel_w = np.zeros(3)
        self.vel_h = np.zeros(3)
        self.step_count = 0
        self.fall_step = -1
        self.push_dv_w: np.ndarray | None = None
        self.push_step = -1
        self.push_text = ""
        self._frozen: np.ndarray | None = None

    @property
    def fell(self) -> bool:
        return self.fall_step >= 0

    def push(self, dv_h: np.ndarray, text: str = "") -> None:
        """Δv [E, 2] in each env's heading frame at this instant (exactly as services/eval/rollout.py)."""
        from common.env.frames import yaw_of

        env, E = self.env, self.env.E
        dv_h = np.asarray(dv_h, np.float64).reshape(E, 2)
        yaw = yaw_of(env.state[:, env.base_quat])  # [E]
        c, s = np.cos(yaw), np.sin(yaw)
        dv_w = np.stack([c * dv_h[:, 0] - s * dv_h[:, 1], s * dv_h[:, 0] + c * dv_h[:, 1], np.zeros(E)], axis=1)
        env.push(np.arange(E), dv_w)
        if np.any(dv_h[self.index] != 0.0):  # a push of other envs of the batch only is not drawn
            self.push_dv_w, self.push_step, self.push_text = dv_w[self.index], self.step_count, text

    def step(self) -> None:
        if self.fell:
            return
        env, i = self.env, self.index
        res = env.step(self.act(self.obs))
        self.obs = res.obs
        self.step_count += 1
        terminal = env.state_out[i, -1]  # the state at the end of the step, before any auto-reset
        self.qpos = np.array(terminal[env.qpos_sl])
        self.vel_w = np.array(terminal[env.base_linvel])
        d = env.diagnostics()
        self.vel_h = np.array([d["base_linvel_h"][i, 0], d["base_linvel_h"][i, 1], d["yaw_rate"][i]])
        if res.fell[i]:
            self.fall_step = self.step_count - 1  # run_chunk's convention: the index k of the step that fell

    def overlay(self) -> Overlay:
        from common.env.frames import yaw_of

        dt = self.env.dt
        yaw = float(yaw_of(self.qpos[None, self.env.idx.base_qpos + 3 : self.env.idx.base_qpos + 7])[0])
        c, s = np.cos(yaw), np.sin(yaw)
        cw = np.array([c * self.command[0] - s * self.command[1], s * self.command[0] + c * self.command[1], 0.0])
        age = None if self.push_step < 0 else (self.step_count - self.push_step) * dt
        return Overlay(
            time_s=self.step_count * dt,
            label=self.label,
            command_h=self.command,
            command_w=cw,
            velocity_w=self.vel_w,
            velocity_h=self.vel_h,
            push_dv=self.push_dv_w,
            push_age_s=age,
            push_text=self.push_text,
            fell_at_s=(self.fall_step + 1) * dt if self.fell else None,
        )

    def frame(self) -> np.ndarray:
        if self.fell and self._frozen is not None:  # nothing moves any more: the terminal frame again
            return self._frozen
        img = self.renderer.frame(self.qpos, self.overlay())
        if self.fell:
            self._frozen = img
        return img

    def close(self) -> None:
        self.env.close()


def _run(
    panels: Sequence[Panel],
    steps: int,
    stride: int,
    pushes: Mapping[int, tuple[np.ndarray, str]],
    sink: FrameSink,
    progress: Progress | None,
) -> tuple[int, float]:
    """Step every panel ``steps`` times with the pushes due, sending a side-by-side frame every ``stride`` steps."""
    render_s, frames = 0.0, 0

    def emit() -> None:
        nonlocal render_s, frames
        t = time.perf_counter()
        sink(side_by_side([p.frame() for p in panels]))
        render_s += time.perf_counter() - t
        frames += 1

    emit()
    for k in range(steps):
        for p in panels:
            if k in pushes and not p.fell:
                p.push(*pushes[k])
            p.step()
        if (k + 1) % stride == 0:
            emit()
        if progress is not None:
            progress(1)
    return frames, render_s


def play(
    cfg: Config,
    specs: Sequence[str],
    opts: PlayOptions,
    sink: FrameSink,
    *,
    labels: Sequence[str] | None = None,
    progress: Progress | None = None,
) -> PlayResult:
    """Render ``specs`` (one, or several side by side) under ``opts``; frames go to ``sink``."""
    t0 = time.perf_counter()
    cfg = play_config(cfg, opts.duration_s)
    dt = cfg.robot.control_dt
    stride = frame_stride(opts.fps, dt)
    steps = int(round(opts.duration_s / dt))
    if steps < 1:
        raise PlayError(f"--duration {opts.duration_s}: shorter than one control step ({dt} s)")
    if opts.width < 16 or opts.height < 16 or opts.width % 2 or opts.height % 2:
        raise PlayError(f"--size {opts.width}x{opts.height}: width and height must be even and >= 16")
    pushes: dict[int, tuple[np.ndarray, str]] = {}
    for p in opts.pushes:
        k = int(round(p.time_s / dt))
        if not 0 <= k < steps:
            raise PlayError(f"--push at {p.time_s} s is outside the clip (0..{opts.duration_s} s)")
        if k in pushes:
            raise PlayError(f"--push: two pushes at the same control step ({p.time_s} s)")
        dx, dy = DIRECTIONS[p.direction]
        pushes[k] = (np.array([[dx * p.dv, dy * p.dv]]), f"push {p.direction} {p.dv:.1f} m/s at {p.time_s:.2f} s (red)")
    names = list(labels) if labels else [label_of(s) for s in specs]
    seed = cfg.eval.seed if opts.seed is None else int(opts.seed)
    randomise = cfg.eval.randomise if opts.randomise is None else bool(opts.randomise)
    panels: list[Panel] = []
    renderers: list[SceneRenderer] = []
    try:
        for spec, name in zip(specs, names, strict=True):
            r = SceneRenderer(cfg.robot, width=opts.width, height=opts.height, camera=opts.camera, shadows=opts.shadows)
            renderers.append(r)
            panels.append(
                Panel(
                    onnx_config(cfg, spec) if spec.endswith(".onnx") else cfg,
                    spec,
                    num_envs=1,
                    seed=seed,
                    index=0,
                    randomise=randomise,
                    command=opts.command,
                    renderer=r,
                    label=name,
                )
            )
        frames, render_s = _run(panels, steps, stride, pushes, sink, progress)
    finally:
        for panel in panels:
            panel.close()
        for r in renderers:
            r.close()
    dt_ = cfg.robot.control_dt
    return PlayResult(
        frames=frames,
        steps=steps,
        fell_at_s=[(p.fall_step + 1) * dt_ if p.fell else None for p in panels],
        fall_step=[p.fall_step for p in panels],
        render_s=render_s,
        wall_s=time.perf_counter() - t0,
    )


# -----------------------------------------------------------------------------------------------------------------
# adp eval push --video: the representative lateral push


def representative_trial(cfg: Config) -> tuple[dict[str, Any], int]:
    """(chunk, env index) of trial 0 of the (eval.sens_direction, eval.dv_unified) cell in the push plan."""
    from common.eval.protocol import plan_chunks

    for chunk in plan_chunks(cfg.eval, envs_per_chunk=cfg.eval.envs_per_worker):
        for i, (d, dv) in enumerate(zip(chunk["direction"], chunk["dv"], strict=True)):
            if d == cfg.eval.sens_direction and float(dv) == float(cfg.eval.dv_unified):
                return chunk, i
    raise PlayError(
        f"eval plan has no {cfg.eval.sens_direction} push of {cfg.eval.dv_unified} m/s "
        f"(eval.directions / eval.dv_unified)"
    )


def eval_trial_steps(cfg: Config) -> int:
    """Control steps of ``eval_trial``'s clip: from the reset to the end of the representative trial's window
    (its window starts ``push_offsets`` steps after the reset)."""
    from common.eval.protocol import Timing, push_offsets

    timing = Timing.from_config(cfg.eval, cfg.robot.control_dt)
    chunk, index = representative_trial(cfg)
    return int(push_offsets(chunk["trial"], cfg.eval.trials, timing.spread_steps)[index]) + timing.total_steps


def eval_trial(
    cfg: Config,
    spec: str,
    sink: FrameSink,
    *,
    label: str = "",
    fps: float = 25.0,
    width: int = 640,
    height: int = 480,
    camera: CameraSpec | None = None,
    progress: Progress | None = None,
) -> PlayResult:
    """Render trial 0 of the lateral unified cell *as the evaluation ran it*: the same chunk (seed, batch of envs,
    every env's push) through the same steps, drawing only that trial's env. Its fall step equals the one in the
    evaluation's results for that trial."""
    from common.eval.protocol import Timing, push_offsets
    from services.eval.rollout import eval_env_config

    t0 = time.perf_counter()
    timing = Timing.from_config(cfg.eval, cfg.robot.control_dt)
    ecfg = eval_env_config(cfg, timing)
    chunk, index = representative_trial(cfg)
    dirs = np.array([DIRECTIONS[d] for d in chunk["direction"]], np.float64)  # [E, 2]
    dv = np.asarray(chunk["dv"], np.float64)
    off = push_offsets(chunk["trial"], cfg.eval.trials, timing.spread_steps)  # [E] as run_chunk: window starts
    at = (timing.push_step + off[index]) * timing.dt
    text = f"push {cfg.eval.sens_direction} {cfg.eval.dv_unified:.1f} m/s at {at:.2f} s (red)"
    pushes = {  # every env of the chunk at its own step, as in the evaluation
        timing.push_step + int(o): (np.where((off == o)[:, None], dirs * dv[:, None], 0.0), text) for o in set(off)
    }
    steps = int(off[index]) + timing.total_steps
    stride = frame_stride(fps, timing.dt)
    r = SceneRenderer(cfg.robot, width=width, height=height, camera=camera)
    panel = None
    try:
        panel = Panel(
            ecfg,
            spec,
            num_envs=len(dv),
            seed=int(chunk["seed"]),
            index=index,
            randomise=ecfg.eval.randomise,
            command=None,
            renderer=r,
            label=label or label_of(spec),
            kinematic=bool(chunk["features"]),
        )
        frames, render_s = _run([panel], steps, stride, pushes, sink, progress)
    finally:
        if panel is not None:
            panel.close()
        r.close()
    return PlayResult(
        frames=frames,
        steps=steps,
        fell_at_s=[(panel.fall_step + 1) * timing.dt if panel.fell else None],
        # in the trial's window, as run_chunk's fall_step (0: a fall before the window began)
        fall_step=[max(panel.fall_step - int(off[index]), 0) if panel.fell else -1],
        render_s=render_s,
        wall_s=time.perf_counter() - t0,
    )
