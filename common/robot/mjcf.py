"""Builds this project's G1 29-DoF MJCF from the figures copied into ``g1_29dof_figures.json``.

Inertials, body offsets, joint axes / ranges, armature, friction loss, torque limits and servo gains are the
sheet's numbers, unchanged. Collision is lean on purpose (the actor steps this model ~17 000 times a second):
only the two sole boxes and a pelvis sphere / torso capsule touch the floor, nothing touches the robot itself.
Limb capsules are visual only (contype = conaffinity = 0, massless: inertias come from the sheet).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from common.config import RobotConfig
from common.robot import names, pose

FIGURES_FILE = "g1_29dof_figures.json"

# Collision bits: the floor's contype meets the robot's conaffinity, robot contype (0) meets no one's
# conaffinity, so robot-robot pairs are filtered before the narrow phase.
_FLOOR_BITS = {"contype": "1", "conaffinity": "0"}
_ROBOT_BITS = {"contype": "0", "conaffinity": "1"}
_VISUAL_BITS = {"contype": "0", "conaffinity": "0", "group": "2", "mass": "0"}


@lru_cache(maxsize=1)
def figures() -> dict[str, Any]:
    """The figures sheet as copied into the package (units m, kg, kg m^2, rad, N m; quats w x y z)."""
    text = resources.files("common.robot").joinpath(FIGURES_FILE).read_text()
    data: dict[str, Any] = json.loads(text)
    return data


def joint_spec(joint: str) -> dict[str, Any]:
    """Axis, range, torque, armature, kp, kv of one actuated joint: its class's figures plus per-joint overrides."""
    fig = figures()
    for body in fig["bodies"]:
        j = body["joint"]
        if isinstance(j, dict) and j["name"] == joint:
            spec = dict(fig["joint_classes"][j["class"]])
            spec.update({k: v for k, v in j.items() if k not in ("name", "class")})
            spec["frictionloss"] = fig["joint_defaults"]["frictionloss"]
            if "range" not in spec:
                raise ValueError(f"figures sheet gives no range for joint '{joint}'")
            return spec
    raise names.RobotNameError(f"unknown joint name '{joint}' in the figures sheet")


def _fmt(values: Any) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def _sub(parent: ET.Element, tag: str, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, tag, {k: v for k, v in attrs.items()})


def _visual_capsule(body: ET.Element, to: np.ndarray, radius: float) -> None:
    if float(np.linalg.norm(to)) < 1e-3:
        return
    _sub(
        body,
        "geom",
        type="capsule",
        fromto=_fmt([0, 0, 0, *to]),
        size=repr(radius),
        rgba="0.6 0.6 0.65 1",
        **_VISUAL_BITS,
    )


def _add_body(
    parent: ET.Element, body: dict[str, Any], children: dict[str, list[dict[str, Any]]], *, visual: bool
) -> None:
    el = _sub(parent, "body", name=body["name"], pos=_fmt(body["pos"]))
    if "quat" in body:
        el.set("quat", _fmt(body["quat"]))
    inertial = body["inertial"]
    _sub(
        el,
        "inertial",
        pos=_fmt(inertial["pos"]),
        quat=_fmt(inertial["quat"]),
        mass=repr(float(inertial["mass"])),
        diaginertia=_fmt(inertial["diaginertia"]),
    )
    if body["joint"] == "free":
        _sub(el, "freejoint", name="floating_base")
    else:
        name = body["joint"]["name"]
        spec = joint_spec(name)
        _sub(
            el,
            "joint",
            name=name,
            type="hinge",
            axis=_fmt(spec["axis"]),
            range=_fmt(spec["range"]),
            limited="true",
            armature=repr(float(spec["armature"])),
            frictionloss=repr(float(spec["frictionloss"])),
        )
    _add_collision_and_sites(el, body["name"])
    kids = children.get(body["name"], [])
    if visual:
        for kid in kids:
            _visual_capsule(el, np.asarray(kid["pos"], dtype=float), 0.03)
        if not kids and body["name"].endswith("wrist_yaw_link"):
            _visual_capsule(el, np.array([0.09, 0.0, 0.0]), 0.03)  # the hand
    for kid in kids:
        _add_body(el, kid, children, visual=visual)


def _add_collision_and_sites(el: ET.Element, body: str) -> None:
    fig = figures()
    if body == names.PELVIS:
        # Sphere around the pelvis block: touches the floor only after a fall.
        _sub(
            el,
            "geom",
            name="pelvis_collision",
            type="sphere",
            size="0.07",
            pos="0 0 -0.05",
            rgba="0.2 0.2 0.8 0.3",
            **_ROBOT_BITS,
        )
        _sub(el, "site", name=names.IMU_PELVIS_SITE, pos=_fmt(fig["imu_pelvis_site"]["pos"]), size="0.01")
    elif body == names.TORSO:
        # Capsule from the waist to the head: its floor contact marks a fall.
        _sub(
            el,
            "geom",
            name="torso_collision",
            type="capsule",
            fromto="0 0 0.08 0 0 0.36",
            size="0.09",
            rgba="0.2 0.2 0.8 0.3",
            **_ROBOT_BITS,
        )
        _sub(el, "site", name=names.IMU_TORSO_SITE, pos=_fmt(fig["imu_torso_site"]["pos"]), size="0.01")
    elif body in names.FOOT_BODIES:
        side = 0 if body == names.FOOT_BODIES[0] else 1
        box = fig["foot_box"]
        _sub(
            el,
            "geom",
            name=names.FOOT_GEOMS[side],
            type="box",
            size=_fmt(box["half_size"]),
            pos=_fmt(box["pos"]),
            rgba="0.8 0.3 0.2 1",
            **_ROBOT_BITS,
        )
        _sub(el, "site", name=names.FOOT_SITES[side], pos=_fmt(fig["foot_site"]["pos"]), size="0.01")


def _add_sensors(root: ET.Element) -> None:
    s = names.Sensor
    sens = _sub(root, "sensor")
    site_p, site_t = names.IMU_PELVIS_SITE, names.IMU_TORSO_SITE
    _sub(sens, "framepos", name=s.PELVIS_POS, objtype="site", objname=site_p)
    _sub(sens, "framequat", name=s.PELVIS_QUAT, objtype="site", objname=site_p)
    _sub(sens, "gyro", name=s.PELVIS_GYRO, site=site_p)
    _sub(sens, "velocimeter", name=s.PELVIS_VELOCIMETER, site=site_p)
    _sub(sens, "framelinvel", name=s.PELVIS_LINVEL, objtype="site", objname=site_p)
    _sub(sens, "frameangvel", name=s.PELVIS_ANGVEL, objtype="site", objname=site_p)
    _sub(sens, "framequat", name=s.TORSO_QUAT, objtype="site", objname=site_t)
    _sub(sens, "gyro", name=s.TORSO_GYRO, site=site_t)
    _sub(sens, "subtreecom", name=s.COM_POS, body=names.PELVIS)
    _sub(sens, "subtreelinvel", name=s.COM_LINVEL, body=names.PELVIS)
    _sub(sens, "subtreeangmom", name=s.COM_ANGMOM, body=names.PELVIS)
    for site, pos, vel in zip(
        names.FOOT_SITES, (s.LEFT_FOOT_POS, s.RIGHT_FOOT_POS), (s.LEFT_FOOT_LINVEL, s.RIGHT_FOOT_LINVEL), strict=True
    ):
        _sub(sens, "framepos", name=pos, objtype="site", objname=site)
        _sub(sens, "framelinvel", name=vel, objtype="site", objname=site)
    # Net force of all foot-floor contacts in the world frame (reduce="netforce"); "found" = number of contacts.
    # geom1 = floor, geom2 = foot: the force is the one the floor exerts on the foot (+z when standing).
    for geom, sname in zip(names.FOOT_GEOMS, (s.LEFT_FOOT_FORCE, s.RIGHT_FOOT_FORCE), strict=True):
        _sub(
            sens,
            "contact",
            name=sname,
            geom1=names.FLOOR_GEOM,
            geom2=geom,
            num="1",
            data="found force",
            reduce="netforce",
        )
    for geom, sname in zip(names.TERMINATION_GEOMS, (s.PELVIS_CONTACT, s.TORSO_CONTACT), strict=True):
        _sub(sens, "contact", name=sname, geom1=names.FLOOR_GEOM, geom2=geom, num="1", data="found", reduce="mindist")


def build_g1_xml(cfg: RobotConfig) -> str:
    """The complete MJCF (robot, floor, actuators, sensors, 'stand' keyframe) as a string."""
    fig = figures()
    root = ET.Element("mujoco", model="adp_g1_29dof")
    _sub(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    opt = _sub(
        root,
        "option",
        timestep=repr(cfg.physics_dt),
        integrator=cfg.integrator,
        cone=cfg.cone,
        solver="Newton",
        iterations=str(cfg.solver_iterations),
        ls_iterations=str(cfg.ls_iterations),
    )
    _sub(opt, "flag", energy="disable")
    default = _sub(root, "default")
    _sub(default, "geom", condim="3", friction=_fmt([cfg.foot_friction, 0.005, 0.0001]))
    world = _sub(root, "worldbody")
    _sub(world, "light", pos="0 0 3", dir="0 0 -1", directional="true")
    _sub(world, "geom", name=names.FLOOR_GEOM, type="plane", size="0 0 0.05", rgba="0.5 0.55 0.5 1", **_FLOOR_BITS)

    children: dict[str, list[dict[str, Any]]] = {}
    for body in fig["bodies"]:
        children.setdefault(body["parent"], []).append(body)
    for body in children["world"]:
        _add_body(world, body, children, visual=cfg.visual_geoms)

    act = _sub(root, "actuator")
    for joint, actuator in zip(names.JOINT_NAMES, names.ACTUATOR_NAMES, strict=True):
        spec = joint_spec(joint)
        # Position servo tau = kp (q* - q) - kv qdot, clamped to +-torque (the motor's limit); the kv term is
        # integrated implicitly by implicitfast. ctrl is the joint target, limited to the joint's range.
        _sub(
            act,
            "position",
            name=actuator,
            joint=joint,
            kp=repr(float(spec["kp"])),
            kv=repr(float(spec["kv"])),
            ctrlrange=_fmt(spec["range"]),
            forcerange=_fmt([-spec["torque"], spec["torque"]]),
        )
    _add_sensors(root)

    qpos = [0.0, 0.0, pose.STANDING_BASE_HEIGHT, 1.0, 0.0, 0.0, 0.0, *pose.standing_joint_targets()]
    keyframe = _sub(root, "keyframe")
    _sub(keyframe, "key", name=names.STAND_KEYFRAME, qpos=_fmt(qpos), ctrl=_fmt(pose.standing_joint_targets()))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
