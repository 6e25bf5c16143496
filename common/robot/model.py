"""Loading the robot (this project's G1 or Menagerie's) and resetting MjData to the standing pose.

Under its PD servos alone the G1 stands in an *unstable* equilibrium: the ankle servos give 2 x 20 N m/rad
against a toppling stiffness m g h ~ 33.3 * 9.81 * 0.67 ~ 220 N m/rad about the ankles, so any offset grows with
a time constant of ~0.3 s. ``settle_standing`` therefore solves for the static equilibrium (qacc = 0 with the
servo targets at the standing pose); started there, the robot stands still for many seconds, and a push topples
it -- which is what the policy has to learn to prevent.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, assert_never

import numpy as np

from common.config import ConfigError, DatasetConfig, RobotConfig, substeps_of
from common.robot import mjcf, names, pose

if TYPE_CHECKING:
    import mujoco

MENAGERIE_ROBOT = "unitree_g1"
MENAGERIE_HELP = (
    "robot model 'menagerie' needs the MuJoCo Menagerie Unitree G1: either `pip install mujoco-menagerie` (it "
    "downloads the model on first use), or clone https://github.com/google-deepmind/mujoco_menagerie and set "
    "robot.menagerie_dir to its unitree_g1 folder (e.g. --set robot.menagerie_dir=/path/mujoco_menagerie/unitree_g1)"
)


class RobotModelError(RuntimeError):
    """The requested robot model cannot be built or found; the message says how to fix it."""


def substeps(cfg: RobotConfig) -> int:
    """Physics steps per control step (control_dt / physics_dt, e.g. 0.02 / 0.005 = 4)."""
    # a loaded config passed this check already (check_config); a RobotConfig built in code has not
    n = substeps_of(cfg.control_dt, cfg.physics_dt)
    if n is None:
        raise RobotModelError(
            f"robot.control_dt ({cfg.control_dt}) must be a whole multiple of robot.physics_dt ({cfg.physics_dt})"
        )
    return n


# dataset.mass may differ from the model's nominal mass by at most this fraction (check_reference_constants)
MASS_TOLERANCE = 0.05


def total_mass(model: mujoco.MjModel) -> float:
    """The model's total mass in kg: the sum of its body masses (the world body has none). Of the nominal model
    (``load_model``) it is the robot's nominal mass, without domain-randomised link masses or payload."""
    return float(np.sum(model.body_mass))


def gravity(model: mujoco.MjModel) -> float:
    """The model's gravitational acceleration g in m/s^2 (MuJoCo's default 9.81: -opt.gravity[2])."""
    return -float(model.opt.gravity[2])


def check_reference_constants(model: mujoco.MjModel, cfg: DatasetConfig) -> None:
    """The SRBD reference's constants against the nominal robot model, or ConfigError naming the keys.

    ``dataset.mass`` (the TO's m) must be within ``MASS_TOLERANCE`` of ``total_mass(model)``: both sides divide
    forces by their own m g, but momentum is not normalised, so a reference of another mass would be told apart
    by D; 5 % is about the torso payload's randomisation (env.dr_payload = 2 kg of 33.3). ``dataset.gravity``
    must be the model's g."""
    m = total_mass(model)
    if abs(cfg.mass - m) > MASS_TOLERANCE * m:
        raise ConfigError(
            f"config key 'dataset.mass' ({cfg.mass} kg) and the mass of the 'robot.model' model "
            f"({m:.3f} kg) differ by more than {MASS_TOLERANCE:.0%}: set dataset.mass to the robot's "
            "mass (and rebuild the dataset)"
        )
    g = gravity(model)
    if abs(cfg.gravity - g) > 1e-6:
        raise ConfigError(f"config key 'dataset.gravity' ({cfg.gravity}) is not the robot model's gravity ({g})")


def load_model(cfg: RobotConfig) -> mujoco.MjModel:
    """The compiled robot + floor: model 'g1' (this project's MJCF) or 'menagerie' (Menagerie's scene.xml)."""
    import mujoco

    substeps(cfg)  # validate the timing early
    if cfg.model == "g1":
        return mujoco.MjModel.from_xml_string(mjcf.build_g1_xml(cfg))
    if cfg.model == "menagerie":
        spec = mujoco.MjSpec.from_file(str(_menagerie_scene(cfg)))
        as_position_servos(spec)
        spec.option.timestep = cfg.physics_dt
        return spec.compile()
    assert_never(cfg.model)  # robot.model is a RobotModel Literal, checked when the config is read


def as_position_servos(spec: mujoco.MjSpec) -> None:
    """Turn every actuator of the 29 joints into this project's position servo (the sheet's kp, kv, torque limit;
    ctrl = joint target within the joint range), so ctrl means the same on Menagerie's torque-motor G1."""
    import mujoco

    for act in spec.actuators:
        if act.target not in names.JOINT_NAMES:
            continue
        fig = mjcf.joint_spec(act.target)
        act.set_to_position(kp=float(fig["kp"]), kv=float(fig["kv"]))
        act.gear[:] = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange[:] = fig["range"]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange[:] = (-float(fig["torque"]), float(fig["torque"]))


def _menagerie_scene(cfg: RobotConfig) -> Path:
    if cfg.menagerie_dir:
        scene = Path(os.path.expanduser(cfg.menagerie_dir)) / "scene.xml"
        if not scene.is_file():
            raise RobotModelError(f"robot.menagerie_dir: no scene.xml under '{cfg.menagerie_dir}'. {MENAGERIE_HELP}")
        return scene
    try:
        import mujoco_menagerie  # type: ignore[import-not-found]
    except ImportError as e:
        raise RobotModelError(f"the mujoco-menagerie package is not installed. {MENAGERIE_HELP}") from e
    try:
        return Path(mujoco_menagerie.get(MENAGERIE_ROBOT).xml("scene"))
    except Exception as e:  # the package raises its own MenagerieError family on a failed download
        raise RobotModelError(f"mujoco-menagerie could not provide '{MENAGERIE_ROBOT}': {e}. {MENAGERIE_HELP}") from e


def settle_standing(model: mujoco.MjModel, *, tol: float = 1e-8, max_iter: int = 30) -> np.ndarray:
    """The static equilibrium qpos [nq] under the PD servos holding the standing pose (qvel = 0, qacc = 0).

    Newton's method on qacc(q) with a finite-difference Jacobian over the tangent space; the base x, y and yaw
    are held (no restoring force acts along them, the problem is singular there). Starts from the nominal pose at
    ``pose.standing_base_height``. Takes ~50 ms on one core.
    """
    import mujoco

    data = mujoco.MjData(model)
    idx = names.RobotIndex.from_model(model)
    ctrl = np.zeros(model.nu)
    ctrl[idx.actuator] = pose.standing_joint_targets()
    # Unknowns: every dof but the base's world x, y (free-joint dofs 0, 1) and local yaw (dof 5).
    free = [idx.base_dof + i for i in (0, 1, 5)]
    cols = np.array([i for i in range(model.nv) if i not in free])

    def qacc(q: np.ndarray) -> np.ndarray:
        data.qpos[:] = q
        data.qvel[:] = 0.0
        data.ctrl[:] = ctrl
        mujoco.mj_forward(model, data)
        return np.array(data.qacc)  # [nv]

    def moved(q: np.ndarray, dx: np.ndarray) -> np.ndarray:
        out = np.array(q)
        full = np.zeros(model.nv)
        full[cols] = dx
        mujoco.mj_integratePos(model, out, full, 1.0)
        return out

    q = pose.standing_qpos(model, pose.standing_base_height(model) - 0.002)  # 2 mm into the floor: contacts active
    r = qacc(q)
    eps = 1e-6
    for _ in range(max_iter):
        if np.abs(r).max() < tol:
            break
        jac = np.empty((model.nv, cols.size))  # [nv, nv - 3]
        for k in range(cols.size):
            e = np.zeros(cols.size)
            e[k] = eps
            jac[:, k] = (qacc(moved(q, e)) - r) / eps
        step = np.linalg.lstsq(jac, -r, rcond=1e-10)[0]
        scale = 1.0
        while scale > 1e-4:  # backtracking: accept the first step that lowers the residual
            q_new = moved(q, scale * step)
            r_new = qacc(q_new)
            if np.abs(r_new).max() < np.abs(r).max():
                break
            scale *= 0.5
        q, r = q_new, r_new
    if np.abs(r).max() > 1e-4:
        raise RobotModelError(f"standing equilibrium not found (max |qacc| = {np.abs(r).max():.3g})")
    return q


def reset_standing(model: mujoco.MjModel, data: mujoco.MjData, *, settled: np.ndarray | None = None) -> None:
    """Reset ``data`` to the standing pose: qpos = ``settled`` (from ``settle_standing``) if given, else the nominal
    pose with the soles on the floor; zero velocity; servo targets = the standing pose."""
    import mujoco

    mujoco.mj_resetData(model, data)
    idx = names.RobotIndex.from_model(model)
    data.qpos[:] = settled if settled is not None else pose.standing_qpos(model)
    data.ctrl[idx.actuator] = pose.standing_joint_targets()
    mujoco.mj_forward(model, data)
