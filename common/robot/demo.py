"""The G1 holding its standing pose under its PD servos: the project's main job until training exists.

Also the independent physics checks the tests use: total mass as an explicit sum over bodies, and the vertical
floor-on-feet force as an explicit sum of ``mj_contactForce`` over the contacts.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from common.config import RobotConfig
from common.robot import names
from common.robot.model import gravity, load_model, reset_standing, settle_standing, substeps, total_mass

if TYPE_CHECKING:
    import mujoco

MIN_BASE_HEIGHT = 0.7  # m; below this the robot counts as fallen (issue 2's criterion)


def foot_vertical_force(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Vertical force in N the floor exerts on the two soles: sum over contacts of the world-z component of
    ``mj_contactForce`` (contact frame -> world: f_world = frame^T f_contact)."""
    import mujoco

    feet = {names.geom_id(model, g) for g in names.FOOT_GEOMS}
    floor = names.geom_id(model, names.FLOOR_GEOM)
    wrench = np.zeros(6)
    fz = 0.0
    for i in range(data.ncon):
        c = data.contact[i]
        pair = {int(c.geom1), int(c.geom2)}
        if floor not in pair or not pair & feet:
            continue
        mujoco.mj_contactForce(model, data, i, wrench)  # wrench[:3] in the contact frame; rows of frame = axes
        f_world = np.asarray(c.frame).reshape(3, 3).T @ wrench[:3]
        # the contact normal points from geom1 to geom2: the force acts on geom2 along +normal
        fz += float(f_world[2]) if int(c.geom2) in feet else -float(f_world[2])
    return fz


def termination_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> int:
    """Number of contacts between the floor and the pelvis / torso collision geoms (a fall)."""
    bad = {names.geom_id(model, g) for g in names.TERMINATION_GEOMS}
    return sum(1 for i in range(data.ncon) if {int(data.contact[i].geom1), int(data.contact[i].geom2)} & bad)


def stand_demo(seconds: float = 5.0, cfg: RobotConfig | None = None) -> dict[str, float]:
    """Simulate the G1 holding its standing pose for ``seconds`` and summarise it.

    Starts from the PD servos' static equilibrium (``settle_standing``), holds the targets, steps the physics in
    control periods of ``substeps(cfg)`` steps. Returns final / minimum base height (m), the number of control
    steps with a pelvis/torso-floor contact, the foot vertical force over m g at the end, whether it stayed up,
    and the raw ``mj_step`` rate of this run.
    """
    import mujoco

    cfg = cfg if cfg is not None else RobotConfig()
    model = load_model(cfg)
    data = mujoco.MjData(model)
    reset_standing(model, data, settled=settle_standing(model))
    idx = names.RobotIndex.from_model(model)
    n_sub = substeps(cfg)
    n_ctrl = round(seconds / cfg.control_dt)
    min_height = float(data.qpos[idx.base_qpos + 2])
    torso_contact_steps = 0
    t0 = time.perf_counter()
    for _ in range(n_ctrl):
        mujoco.mj_step(model, data, nstep=n_sub)
        min_height = min(min_height, float(data.qpos[idx.base_qpos + 2]))
        torso_contact_steps += int(termination_contacts(model, data) > 0)
    wall = time.perf_counter() - t0
    mg = total_mass(model) * gravity(model)
    final_height = float(data.qpos[idx.base_qpos + 2])
    return {
        "sim_seconds": n_ctrl * cfg.control_dt,
        "final_base_height_m": final_height,
        "min_base_height_m": min_height,
        "torso_contact_steps": float(torso_contact_steps),
        "foot_force_over_mg": foot_vertical_force(model, data) / mg,
        "upright": float(min_height > MIN_BASE_HEIGHT and torso_contact_steps == 0),
        "mj_steps_per_s": n_ctrl * n_sub / wall if wall > 0 else float("nan"),
    }
