"""Offscreen frames of the G1 with MuJoCo's own renderer (``mujoco.Renderer``), plus overlays.

The render model is built beside the simulation model, never instead of it: the same MJCF with the massless,
non-colliding limb capsules (``robot.visual_geoms``), a checker floor (motion is visible under a tracking camera),
a skybox and an offscreen buffer as large as the frame. It has the same qpos layout, so a frame is "set qpos,
forward kinematics, draw"; the physics the policy sees is exactly the trained / evaluated one.

Overlays are drawn into the 3-D scene as user geoms after ``update_scene`` (arrows via ``mjv_connector``): the
command (green) and the measured planar base velocity (blue) as arrows on the floor under the robot, and a push
(red) as an arrow ending at the pelvis along Δv for a short while after its instant. Text (time, command,
velocity, push, fall) goes onto the frame with Pillow.

Import this module only after ``services.play.gl.configure_gl()`` (it imports mujoco).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from common.config import RobotConfig
from common.robot import mjcf, names
from common.robot import model as robot_model

GREEN = np.array([0.1, 0.85, 0.2, 1.0], np.float32)
BLUE = np.array([0.15, 0.45, 1.0, 1.0], np.float32)
RED = np.array([0.95, 0.1, 0.1, 1.0], np.float32)
ARROW_M_PER_MPS = 0.6  # velocity arrows: 0.6 m on the floor per m/s
PUSH_M_PER_MPS = 0.25  # push arrow: 0.25 m per m/s of Δv
PUSH_SHOW_S = 0.5  # s: the push arrow stays this long after the push instant
ARROW_HEIGHT = 0.75  # m above the pelvis: where the command / velocity arrows start


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """``track``: a free camera whose look-at point follows the pelvis (x, y) each frame at a fixed world
    azimuth, so the robot stays centred and the floor moves; ``fixed``: the same camera looking at ``lookat``."""

    mode: str = "track"
    distance: float = 3.2
    azimuth: float = 160.0  # degrees, world frame: from ahead-right of a robot facing +x; lateral pushes cross
    elevation: float = -15.0  # the screen (at 135 they ran away from the camera and the arrow foreshortened)
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.7)

    def __post_init__(self) -> None:
        if self.mode not in ("track", "fixed"):
            raise ValueError(f"camera mode '{self.mode}': expected 'track' or 'fixed'")


@dataclasses.dataclass
class Overlay:
    """What a frame shows besides the robot. Velocities in the world frame [3]; ``push_dv`` is the Δv of the
    latest push and ``push_age_s`` the time since it (None: no push yet)."""

    time_s: float = 0.0
    label: str = ""
    command_h: np.ndarray | None = None  # [3] vx, vy (heading frame), wz: for the text
    command_w: np.ndarray | None = None  # [3] planar command in the world frame: the green arrow
    velocity_w: np.ndarray | None = None  # [3] measured base velocity, world frame: the blue arrow
    velocity_h: np.ndarray | None = None  # [3] measured base velocity in the heading frame: for the text
    push_dv: np.ndarray | None = None  # [3] world frame
    push_text: str = ""
    push_age_s: float | None = None
    fell_at_s: float | None = None


def render_xml(cfg: RobotConfig, width: int, height: int) -> str:
    """The project's G1 MJCF with limb capsules, a checker floor, a skybox and an offscreen buffer of the size."""
    root = ET.fromstring(mjcf.build_g1_xml(dataclasses.replace(cfg, visual_geoms=True)))
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth=str(width), offheight=str(height))
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5", specular="0.1 0.1 0.1")
    ET.SubElement(visual, "quality", shadowsize="1024")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset,
        "texture",
        name="skybox",
        type="skybox",
        builtin="gradient",
        rgb1="0.55 0.7 0.85",
        rgb2="0.1 0.12 0.15",
        width="256",
        height="256",
    )
    ET.SubElement(
        asset,
        "texture",
        name="grid",
        type="2d",
        builtin="checker",
        rgb1="0.32 0.36 0.32",
        rgb2="0.22 0.25 0.22",
        mark="edge",
        markrgb="0.6 0.6 0.6",
        width="512",
        height="512",
    )
    ET.SubElement(asset, "material", name="grid", texture="grid", texrepeat="1 1", texuniform="true", reflectance="0")
    for geom in root.iter("geom"):
        if geom.get("name") == names.FLOOR_GEOM:
            geom.set("material", "grid")
            geom.attrib.pop("rgba", None)
    return ET.tostring(root, encoding="unicode")


def render_model(cfg: RobotConfig, width: int, height: int) -> mujoco.MjModel:
    """Model to draw with; same qpos layout as ``robot_model.load_model(cfg)``."""
    if cfg.model == "g1":
        return mujoco.MjModel.from_xml_string(render_xml(cfg, width, height))
    m = robot_model.load_model(cfg)  # Menagerie: its own meshes; only the buffer size is ours
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    return m


def _arrow(scene: mujoco.MjvScene, start: np.ndarray, end: np.ndarray, rgba: np.ndarray, width: float) -> None:
    if scene.ngeom >= scene.maxgeom or float(np.linalg.norm(end - start)) < 1e-3:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1), rgba)
    mujoco.mjv_connector(
        g, mujoco.mjtGeom.mjGEOM_ARROW, width, np.asarray(start, np.float64), np.asarray(end, np.float64)
    )
    scene.ngeom += 1


class SceneRenderer:
    """Frames [H, W, 3] uint8 of one robot from qpos, with overlays; ``close()`` frees the GL context."""

    def __init__(
        self,
        cfg: RobotConfig,
        *,
        width: int = 640,
        height: int = 480,
        camera: CameraSpec | None = None,
        shadows: bool = False,
    ) -> None:
        self.width, self.height = int(width), int(height)
        self.shadows = bool(shadows)  # off by default: 2.4x the render time on llvmpipe (docs/play.md)
        self.camera = camera or CameraSpec()
        self.model = render_model(cfg, self.width, self.height)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.distance, self.cam.azimuth = self.camera.distance, self.camera.azimuth
        self.cam.elevation = self.camera.elevation
        self.cam.lookat[:] = self.camera.lookat
        self.pelvis = names.body_id(self.model, names.PELVIS)
        self._font: Any = None

    def set_qpos(self, qpos: np.ndarray) -> None:
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def base_pos(self) -> np.ndarray:
        return np.array(self.data.xpos[self.pelvis])

    def scene(self, qpos: np.ndarray, overlay: Overlay | None = None) -> mujoco.MjvScene:
        """Set the pose, place the camera, build the scene and add the overlay arrows (not yet drawn)."""
        self.set_qpos(qpos)
        if self.camera.mode == "track":
            p = self.base_pos()
            self.cam.lookat[:] = (p[0], p[1], self.camera.lookat[2])
        self.renderer.update_scene(self.data, camera=self.cam)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
        if overlay is not None:
            self._arrows(overlay)
        return self.renderer.scene

    def _arrows(self, ov: Overlay) -> None:
        scene = self.renderer.scene
        p = self.base_pos()
        above = np.array([p[0], p[1], p[2] + ARROW_HEIGHT])  # velocity arrows start above the head
        if ov.command_w is not None:
            c = np.array([ov.command_w[0], ov.command_w[1], 0.0])
            _arrow(scene, above, above + ARROW_M_PER_MPS * c, GREEN, 0.025)
        if ov.velocity_w is not None:
            v = np.array([ov.velocity_w[0], ov.velocity_w[1], 0.0])
            lo = above - [0, 0, 0.06]
            _arrow(scene, lo, lo + ARROW_M_PER_MPS * v, BLUE, 0.025)
        if ov.push_dv is not None and ov.push_age_s is not None and 0.0 <= ov.push_age_s <= PUSH_SHOW_S:
            dv = np.asarray(ov.push_dv, np.float64)
            n = float(np.linalg.norm(dv))
            if n > 1e-6:
                tip = p - 0.12 * dv / n  # stops just short of the pelvis
                _arrow(scene, tip - PUSH_M_PER_MPS * dv, tip, RED, 0.04)

    def frame(self, qpos: np.ndarray, overlay: Overlay | None = None) -> np.ndarray:
        """Render one frame [H, W, 3] uint8."""
        self.scene(qpos, overlay)
        img = np.array(self.renderer.render())  # [H, W, 3] uint8
        return self._text(img, overlay) if overlay is not None else img

    def _text(self, img: np.ndarray, ov: Overlay) -> np.ndarray:
        from PIL import Image, ImageDraw, ImageFont

        if self._font is None:
            size = max(10, self.height // 32)
            try:
                self._font = ImageFont.load_default(size=size)
            except TypeError:  # Pillow < 10.1: the fixed bitmap font
                self._font = ImageFont.load_default()
        lines = [f"{ov.label}  t = {ov.time_s:5.2f} s" if ov.label else f"t = {ov.time_s:5.2f} s"]
        if ov.command_h is not None:
            c = ov.command_h
            lines.append(f"command  vx {c[0]:+.2f}  vy {c[1]:+.2f} m/s  wz {c[2]:+.2f} rad/s  (green)")
        if ov.velocity_h is not None:
            v = ov.velocity_h
            lines.append(f"measured vx {v[0]:+.2f}  vy {v[1]:+.2f} m/s  wz {v[2]:+.2f} rad/s  (blue)")
        if ov.push_text:
            lines.append(ov.push_text)
        if ov.fell_at_s is not None:
            lines.append(f"FELL at t = {ov.fell_at_s:.2f} s")
        im = Image.fromarray(img)
        draw = ImageDraw.Draw(im)
        y = 4
        for i, line in enumerate(lines):
            colour = (255, 90, 90) if (i == len(lines) - 1 and ov.fell_at_s is not None) else (255, 255, 255)
            draw.text((6, y), line, fill=colour, font=self._font, stroke_width=2, stroke_fill=(0, 0, 0))
            y += int(self._font.size * 1.25) if hasattr(self._font, "size") else 12
        return np.asarray(im)

    def close(self) -> None:
        self.renderer.close()


def side_by_side(frames: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Panels [H, W_i, 3] next to each other with a dark ``gap`` px between them."""
    if len(frames) == 1:
        return frames[0]
    h = frames[0].shape[0]
    sep = np.full((h, gap, 3), 20, np.uint8)
    parts: list[np.ndarray] = []
    for i, f in enumerate(frames):
        if i:
            parts.append(sep)
        parts.append(f)
    return np.concatenate(parts, axis=1)
