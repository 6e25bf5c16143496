"""AMP baseline reference (paper Sec. IV, Experiments): SRBD TO trajectories -> whole-body G1 motion by IK -> AMP
kinematic features (``features.kinematic_features``, 76 dims) -> K-step windows with their normaliser.

Per frame, damped least squares IK (warm-started from the previous frame) minimises
  sum_i w_i ||e_i - J_i dq||^2 + w_post ||dq_j - (q_stand - q)_j||^2 + lambda ||dq||^2
over the 35 tangent dofs (free base + 29 hinges), tasks i: whole-body CoM position (the SRBD p_com, height shifted
to the G1's, see ``com_targets``), both sole sites on the SRBD footholds (smooth swing between them), sole and
pelvis orientation (roll = pitch = 0, yaw = heading). Joints are clipped to their ranges after every step.
Velocities are central finite differences over the control step. The dataset sidecar of windows (build / load), which
imports this module: ``common.reference.kinematic_windows``. Decisions: docs/amp.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.config import DatasetConfig
from common.prior.features import kinematic_features
from common.robot import names, pose

if TYPE_CHECKING:
    import mujoco

HAND_BODIES: tuple[str, str] = ("left_wrist_yaw_link", "right_wrist_yaw_link")  # no hand sites: body origins
EE_ORDER: tuple[str, ...] = (*names.FOOT_SITES, *HAND_BODIES)  # order of the 4 x 3 ee_pos_b block


@dataclass(frozen=True)
class IKParams:
    """Task weights and solver settings of the per-frame DLS IK (units: m for positions, rad for rotations)."""

    w_com: float = 1.0
    w_foot: float = 1.0
    w_foot_rot: float = 0.1
    w_pelvis_rot: float = 0.1
    w_post_legs: float = 1e-4  # legs must move far from the stand: weak pull
    w_post_upper: float = 1e-2  # waist and arms stay near the standing pose
    damping: float = 1e-5
    max_iter: int = 30
    first_iter: int = 300  # the first frame starts from the stand, not from a neighbour
    step_tol: float = 1e-7  # stop when ||dq|| falls below this
    swing_height: float = 0.08  # m, apex of the re-shaped swing between two known footholds
    swing_ease: float = 0.0  # horizontal swing profile: 0 = constant speed (the SRBD's), 1 = smoothstep
    dt: float = DatasetConfig().dt  # s, the SRBD knot spacing (the build takes the dataset manifest's)


# ---------------------------------------------------------------------------------------------------------------
# Targets


def heading_yaw(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    """The SRBD heading [T]: the stored integrated commanded yaw, else omega_z^cmd * t (srbd.nominal_path)."""
    if "yaw" in traj:
        return np.asarray(traj["yaw"], np.float64)
    return float(np.asarray(traj["command"])[2]) * np.asarray(traj["t"], np.float64)


def _intervals(c: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) ranges where the binary signal c [T] is 1."""
    edges = np.diff(np.r_[0, (c > 0.5).astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def foot_targets(
    p_foot: np.ndarray, contact: np.ndarray, yaw: np.ndarray, swing_height: float, ease: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Sole-site position [T, 3] and yaw [T] targets of one foot.

    Stance frames keep the SRBD foothold. Each swing runs from one foothold to the next: horizontally at the
    SRBD's constant speed (``ease`` blends in a smoothstep; measured worse for fast gaits, see docs/amp.md),
    height h sin^2(pi s) (zero vertical speed at lift-off and touch-down), s = (k - a + 1) / (n + 1) as in
    srbd.footholds. A swing cut by a trajectory end has an unknown foothold on its open side: it is
    extrapolated by one stride (the difference of the foot's two nearest footholds) with the length of the
    foot's interior swings (the gait is periodic). Foot yaw is held at the mean heading of each stance and
    blended like the horizontal path.
    """
    p = np.array(p_foot, np.float64)  # [T, 3]
    fy = np.array(yaw, np.float64)  # [T]
    T = len(p)
    stances = _intervals(np.asarray(contact))
    holds = [(p[a].copy(), float(np.mean(yaw[a:b]))) for a, b in stances]
    for (a, b), (_, y) in zip(stances, holds, strict=True):
        fy[a:b] = y
    swings = [(stances[j][1], stances[j + 1][0], holds[j], holds[j + 1]) for j in range(len(stances) - 1)]
    if len(stances) >= 2 and swings:
        n_sw = max(b - a for a, b, _, _ in swings)
        (p0, y0), (p1, y1) = holds[0], holds[1]
        if stances[0][0] > 0:  # open swing before the first stance
            swings.append((stances[0][0] - n_sw, stances[0][0], (2 * p0 - p1, 2 * y0 - y1), holds[0]))
        (p0, y0), (p1, y1) = holds[-2], holds[-1]
        if stances[-1][1] < T:  # open swing after the last stance
            a = stances[-1][1]
            swings.append((a, a + n_sw, holds[-1], (2 * p1 - p0, 2 * y1 - y0)))
    for a, b, (p0, y0), (p1, y1) in swings:
        k = np.arange(max(a, 0), min(b, T))
        s = (k - a + 1) / (b - a + 1)  # [n] in (0, 1)
        sm = (1 - ease) * s + ease * (3 * s**2 - 2 * s**3)
        p[k, :2] = p0[:2] + (p1[:2] - p0[:2]) * sm[:, None]
        p[k, 2] = p0[2] + (p1[2] - p0[2]) * sm + swing_height * np.sin(np.pi * s) ** 2
        fy[k] = y0 + (y1 - y0) * sm
    return p, fy


def standing_com_height(model: mujoco.MjModel) -> float:
    """Whole-body CoM height of the G1 in the standing pose with the soles on the floor (~0.684 m)."""
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = pose.standing_qpos(model, pose.standing_base_height(model))
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    return float(data.subtree_com[names.body_id(model, names.PELVIS)][2])


def com_targets(p_com: np.ndarray, srbd_height: float, robot_height: float) -> np.ndarray:
    """CoM target [T, 3]: the SRBD p_com with its nominal height h swapped for the G1's standing CoM height.

    The SRBD template's h (0.70 m) is at the straight-leg reach of the G1 (0.696 m), so tracking it literally
    would lock the knees; the vertical excursion about h (bounce, running flight) is kept unchanged.
    """
    out = np.array(p_com, np.float64)
    out[:, 2] += robot_height - srbd_height
    return out


# ---------------------------------------------------------------------------------------------------------------
# IK


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """World-frame rotation vector [3] taking r to r_target: log(r_target r^T)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, (r_target @ r.T).reshape(-1))
    if q[0] < 0:
        q = -q
    n = float(np.linalg.norm(q[1:]))
    return q[1:] * (2.0 if n < 1e-12 else 2.0 * np.arctan2(n, q[0]) / n)


class WholeBodyIK:
    """DLS IK of one model; keeps MjData and Jacobian buffers between frames (warm start = the last solution)."""

    def __init__(self, model: mujoco.MjModel, params: IKParams) -> None:
        import mujoco

        self.m, self.p = model, params
        self.d = mujoco.MjData(model)
        self.idx = names.RobotIndex.from_model(model)
        self.sites = np.array([names.site_id(model, s) for s in names.FOOT_SITES])
        jid = np.array([names.joint_id(model, j) for j in names.JOINT_NAMES])
        self.lo, self.hi = model.jnt_range[jid, 0].copy(), model.jnt_range[jid, 1].copy()  # [29]
        self.limited = model.jnt_limited[jid].astype(bool)
        self.q_stand = pose.standing_joint_targets()  # [29]
        legs = np.isin(np.arange(29), self.idx.group("legs"))
        self.w_post = np.where(legs, params.w_post_legs, params.w_post_upper)  # [29]
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def forward(self, q: np.ndarray) -> None:
        import mujoco

        self.d.qpos[:] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)

    def _clip(self, q: np.ndarray) -> None:
        j = self.idx.qpos[self.limited]
        q[j] = np.clip(q[j], self.lo[self.limited], self.hi[self.limited])

    def _limited_step(self, H: np.ndarray, g: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Solve H dq = g with hinges at a range bound that the step would push further out held fixed
        (a small active set: plain clipping makes the solver fight the bound and stall)."""
        free = np.ones(len(g), dtype=bool)
        qj = q[self.idx.qpos]
        at_lo = self.limited & (qj <= self.lo + 1e-9)
        at_hi = self.limited & (qj >= self.hi - 1e-9)
        dq = np.zeros_like(g)
        for _ in range(4):
            dq[:] = 0.0
            dq[free] = np.linalg.solve(H[np.ix_(free, free)], g[free])
            dj = dq[self.idx.dof]
            push = (at_lo & (dj < 0)) | (at_hi & (dj > 0))
            push &= free[self.idx.dof]
            if not push.any():
                break
            free[self.idx.dof[push]] = False
        return dq

    def errors(
        self,
        com: np.ndarray,
        feet: np.ndarray,
        foot_yaw: np.ndarray,
        yaw: float,
    ) -> dict[str, np.ndarray]:
        """Task errors at the current ``forward`` state: com [3], feet [2, 3], foot_rot [2, 3], pelvis_rot [3]."""
        d = self.d
        return {
            "com": com - d.subtree_com[self.idx.pelvis],
            "feet": feet - d.site_xpos[self.sites],
            "foot_rot": np.stack(
                [rot_error(_rz(float(foot_yaw[i])), d.site_xmat[s].reshape(3, 3)) for i, s in enumerate(self.sites)]
            ),
            "pelvis_rot": rot_error(_rz(yaw), d.xmat[self.idx.pelvis].reshape(3, 3)),
        }

    def solve(
        self, q0: np.ndarray, com: np.ndarray, feet: np.ndarray, foot_yaw: np.ndarray, yaw: float, max_iter: int
    ) -> tuple[np.ndarray, int]:
        """Iterate DLS steps from q0 [nq]; returns (q [nq], iterations used)."""
        import mujoco

        m, d, p, nv = self.m, self.d, self.p, self.m.nv
        q = np.array(q0, np.float64)
        jdof = self.idx.dof  # [29]
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
            self.forward(q)
            e = self.errors(com, feet, foot_yaw, yaw)
            H = p.damping * np.eye(nv)
            g = np.zeros(nv)
            mujoco.mj_jacSubtreeCom(m, d, self._jp, self.idx.pelvis)
            H += p.w_com * self._jp.T @ self._jp
            g += p.w_com * self._jp.T @ e["com"]
            for i, s in enumerate(self.sites):
                mujoco.mj_jacSite(m, d, self._jp, self._jr, int(s))
                H += p.w_foot * self._jp.T @ self._jp + p.w_foot_rot * self._jr.T @ self._jr
                g += p.w_foot * self._jp.T @ e["feet"][i] + p.w_foot_rot * self._jr.T @ e["foot_rot"][i]
            mujoco.mj_jacBody(m, d, None, self._jr, self.idx.pelvis)
            H += p.w_pelvis_rot * self._jr.T @ self._jr
            g += p.w_pelvis_rot * self._jr.T @ e["pelvis_rot"]
            H[jdof, jdof] += self.w_post  # posture: pull the hinges towards the stand
            g[jdof] += self.w_post * (self.q_stand - q[self.idx.qpos])
            dq = self._limited_step(H, g, q)  # [nv]
            mujoco.mj_integratePos(m, q, dq, 1.0)
            self._clip(q)
            if float(np.linalg.norm(dq)) < p.step_tol:
                break
        return q, it


def initial_qpos(model: mujoco.MjModel, com: np.ndarray, yaw: float) -> np.ndarray:
    """The standing qpos [nq], yawed to the heading and shifted so that its CoM sits over ``com``'s x, y."""
    import mujoco

    q = pose.standing_qpos(model, pose.standing_base_height(model))
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    b = names.RobotIndex.from_model(model).base_qpos
    off = data.subtree_com[names.body_id(model, names.PELVIS)] - q[b : b + 3]  # CoM relative to the base, yaw 0
    q[b : b + 2] = com[:2] - (_rz(yaw) @ off)[:2]
    q[b + 3 : b + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    return q


# ---------------------------------------------------------------------------------------------------------------
# One trajectory


def finite_difference_qvel(model: mujoco.MjModel, qpos: np.ndarray, dt: float) -> np.ndarray:
    """qvel [T, nv] of a qpos sequence [T, nq]: central differences (one-sided at the ends), MuJoCo's convention
    (free joint: world linear velocity, body-frame angular velocity)."""
    import mujoco

    T = len(qpos)
    if T < 2:
        raise ValueError(f"need at least 2 frames for finite differences, got {T}")
    qvel = np.zeros((T, model.nv))
    for t in range(T):
        a, b = max(t - 1, 0), min(t + 1, T - 1)
        mujoco.mj_differentiatePos(model, qvel[t], (b - a) * dt, qpos[a], qpos[b])
    return qvel


def frame_features(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """AMP features [T, 76] of states (qpos [T, nq], qvel [T, nv]), computed as the actor's env does
    (common/env/env.py ``_kinematic_features``): sole sites and wrist_yaw bodies in the base frame,
    base linear velocity rotated into the base frame, base angular velocity as MuJoCo stores it (body frame)."""
    import mujoco

    idx = names.RobotIndex.from_model(model)
    d = mujoco.MjData(model)
    sites = [names.site_id(model, s) for s in names.FOOT_SITES]
    hands = [names.body_id(model, b) for b in HAND_BODIES]
    T = len(qpos)
    ee_b = np.zeros((T, 4, 3))
    rot = np.zeros((T, 3, 3))
    b = idx.base_qpos
    for t in range(T):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, d)
        r = d.xmat[idx.pelvis].reshape(3, 3)
        ee_w = np.concatenate([d.site_xpos[sites], d.xpos[hands]])  # [4, 3]
        ee_b[t] = (ee_w - qpos[t, b : b + 3]) @ r  # R^T (p - p_base), row-wise
        rot[t] = r
    lin_b = np.einsum("tji,tj->ti", rot, qvel[:, idx.base_dof : idx.base_dof + 3])  # R^T v_world
    return kinematic_features(
        qpos_j=qpos[:, idx.qpos],
        qvel_j=qvel[:, idx.dof],
        ee_pos_b=ee_b,
        base_linvel_b=lin_b,
        base_angvel_b=qvel[:, idx.base_dof + 3 : idx.base_dof + 6],
    )


def track(
    model: mujoco.MjModel,
    traj: Mapping[str, np.ndarray],
    robot_com_height: float,
    params: IKParams = IKParams(),
    srbd_com_height: float = DatasetConfig().com_height,
) -> dict[str, np.ndarray]:
    """One IK pass over a trajectory with a fixed G1 CoM height (see ``kinematic_reference``)."""
    p_com = np.asarray(traj["p_com"], np.float64)
    contact = np.asarray(traj["contact"], np.float64)
    T = len(p_com)
    yaw = heading_yaw(traj)
    com = com_targets(p_com, srbd_com_height, robot_com_height)  # [T, 3]
    feet = np.zeros((T, 2, 3))
    foot_yaw = np.zeros((T, 2))
    for i, key in enumerate(("p_L", "p_R")):
        feet[:, i], foot_yaw[:, i] = foot_targets(
            np.asarray(traj[key]), contact[:, i], yaw, params.swing_height, params.swing_ease
        )
    ik = WholeBodyIK(model, params)
    qpos = np.zeros((T, model.nq))
    out = {
        k: np.zeros(s)
        for k, s in (
            ("com_err", T),
            ("foot_err", (T, 2)),
            ("foot_rot_err", (T, 2)),
            ("pelvis_rot_err", T),
            ("iterations", T),
        )
    }
    q = initial_qpos(model, com[0], float(yaw[0]))
    for t in range(T):
        q, it = ik.solve(
            q, com[t], feet[t], foot_yaw[t], float(yaw[t]), params.first_iter if t == 0 else params.max_iter
        )
        ik.forward(q)
        e = ik.errors(com[t], feet[t], foot_yaw[t], float(yaw[t]))
        qpos[t] = q
        out["com_err"][t] = np.linalg.norm(e["com"])
        out["foot_err"][t] = np.linalg.norm(e["feet"], axis=1)
        out["foot_rot_err"][t] = np.linalg.norm(e["foot_rot"], axis=1)
        out["pelvis_rot_err"][t] = np.linalg.norm(e["pelvis_rot"])
        out["iterations"][t] = it
    qvel = finite_difference_qvel(model, qpos, params.dt)
    return {
        "qpos": qpos,
        "qvel": qvel,
        "features": frame_features(model, qpos, qvel),
        "com_target": com,
        "foot_target": feet,
        "foot_yaw": foot_yaw,
        "yaw": yaw,
        "robot_com_height": np.asarray(robot_com_height),
        **out,
    }


def worst_residual(ref: Mapping[str, np.ndarray]) -> float:
    return float(max(np.max(ref["com_err"]), np.max(ref["foot_err"])))


def kinematic_reference(
    model: mujoco.MjModel,
    traj: Mapping[str, np.ndarray],
    *,
    params: IKParams = IKParams(),
    srbd_com_height: float = DatasetConfig().com_height,
    robot_com_height: float | None = None,
    com_drops: tuple[float, ...] = (0.0, 0.02, 0.04, 0.06, 0.08, 0.10),
    accept_tol: float = 0.01,
) -> dict[str, np.ndarray]:
    """Whole-body G1 motion of one SRBD trajectory (raw arrays t, p_com, p_L, p_R, contact, command[, yaw]).

    The G1 CoM height h_G1 that replaces the SRBD's h: ``robot_com_height`` if given, else the standing CoM
    height lowered by the first of ``com_drops`` whose CoM and foot residuals all stay below ``accept_tol``
    (fast gaits need bent knees to reach their footholds), else the drop with the smallest worst residual.
    Returns qpos [T, nq], qvel [T, nv], features [T, 76] (``features.KIN_LAYOUT``), the targets (com_target
    [T, 3], foot_target [T, 2, 3], foot_yaw [T, 2], yaw [T]), robot_com_height [], the residual norms after the
    last step (com_err [T], foot_err [T, 2] in m; foot_rot_err [T, 2], pelvis_rot_err [T] in rad), iterations [T].
    """
    if robot_com_height is not None:
        return track(model, traj, float(robot_com_height), params, srbd_com_height)
    h0 = standing_com_height(model)
    best: dict[str, np.ndarray] | None = None
    for drop in com_drops:
        ref = track(model, traj, h0 - drop, params, srbd_com_height)
        if best is None or worst_residual(ref) < worst_residual(best):
            best = ref
        if worst_residual(ref) < accept_tol:
            return ref
    assert best is not None, "com_drops must not be empty"
    return best


def residual_summary(ref: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Max / mean / p95 of the IK residuals of one or more (concatenated) trajectories, in m and rad."""
    out: dict[str, float] = {}
    for k in ("com_err", "foot_err", "foot_rot_err", "pelvis_rot_err"):
        v = np.asarray(ref[k]).reshape(-1)
        out.update({f"{k}_max": float(v.max()), f"{k}_mean": float(v.mean()), f"{k}_p95": float(np.percentile(v, 95))})
    return out
