"""The one dynamics-feature extractor (paper Sec. III-C, eqs. 4, 6-8) shared by the SRBD reference and MuJoCo rollouts.

Per step ``z_t`` (eq. 4, 16 dims), command-conditioned ``xi_t`` (eq. 6, 22 dims), flattened K-step windows
``vec(Xi_t)`` (eq. 8), named feature groups for the ablations, the per-feature normaliser, and the AMP-style
kinematic feature layout. Pure numpy; every function takes arbitrary leading batch dimensions.

Frame timing (the one convention, used by both sides of the discriminator):
**frame t = state at t + forces/contacts/momentum rate over (t-1, t]**. That is, frame t holds the CoM velocity
v_t, the angular momentum L_t, the heading yaw_t and the command at instant t, together with the foot forces,
contact indicators and L-dot that drove the step t-1 -> t, so that inside a window
(v_t - v_{t-1}) / dt = g (f_L + f_R)_t / (m g) - g z_hat holds (eq. 2a; ``newton_residual``), and
L-dot_t = (L_t - L_{t-1}) / dt (eq. 2b). Every vector of frame t is rotated by yaw_t.
- Rollouts (``common/env/env.py``): v_t, L_t after the control step; f_t = the mean foot force over its
  substeps (impulse / dt), c_t from f_t, L-dot_t = (L_t - L_{t-1}) / dt.
- SRBD reference (``common/reference/dataset.py::reference_features``): knot k holds v_k, L_k and the force f_k applied
  over [k, k+1); frame k is v_k, L_k, yaw_k with f_{k-1}, c_{k-1} and sum_i (p^i - p)_{k-1} x f^i_{k-1}
  (= (L_k - L_{k-1}) / dt exactly under the Euler integration), so knot 0 gives no frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

FloatArray = np.ndarray

# ---------------------------------------------------------------------------------------------------------------
# Layout. Order is the wire order: never reorder, only append (a dataset stores the layout in its manifest).

Z_FIELDS: tuple[tuple[str, int], ...] = (
    ("v_com_h", 3),  # CoM linear velocity, heading frame, m/s
    ("L_com_h", 3),  # centroidal angular momentum, heading frame, kg m^2/s
    ("Ldot_xy_h", 2),  # planar angular momentum rate, heading frame, N m
    ("f_L_h", 3),  # left-foot contact force / (m g), heading frame
    ("f_R_h", 3),  # right-foot contact force / (m g), heading frame
    ("c_L", 1),  # left contact indicator in {0, 1}
    ("c_R", 1),  # right contact indicator in {0, 1}
)
XI_EXTRA_FIELDS: tuple[tuple[str, int], ...] = (
    ("v_cmd", 3),  # command [v_x, v_y, omega_z] (heading frame)
    ("e", 3),  # tracking error [v_x,h - v_x^cmd, v_y,h - v_y^cmd, omega_z - omega_z^cmd]
)


def _layout(fields: Sequence[tuple[str, int]]) -> dict[str, slice]:
    out: dict[str, slice] = {}
    start = 0
    for name, n in fields:
        out[name] = slice(start, start + n)
        start += n
    return out


Z_LAYOUT: dict[str, slice] = _layout(Z_FIELDS)
XI_LAYOUT: dict[str, slice] = _layout(Z_FIELDS + XI_EXTRA_FIELDS)
Z_DIM: int = sum(n for _, n in Z_FIELDS)  # 16
XI_DIM: int = Z_DIM + sum(n for _, n in XI_EXTRA_FIELDS)  # 22

# Named groups for the ablations (paper Sec. IV-C): group -> layout entries removed together.
FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "com_velocity": ("v_com_h",),
    "momentum": ("L_com_h", "Ldot_xy_h"),
    "contact_force": ("f_L_h", "f_R_h"),
    "contact_indicator": ("c_L", "c_R"),
    "command": ("v_cmd",),
    "tracking_error": ("e",),
}


def layout_to_json(layout: Mapping[str, slice]) -> dict[str, list[int]]:
    """``{name: [start, stop]}`` for manifests and wire messages."""
    return {k: [int(s.start), int(s.stop)] for k, s in layout.items()}


def layout_from_json(table: Mapping[str, Sequence[int]]) -> dict[str, slice]:
    """Inverse of ``layout_to_json``."""
    return {k: slice(int(v[0]), int(v[1])) for k, v in table.items()}


# ---------------------------------------------------------------------------------------------------------------
# Per-step features


def heading_rotate(vec_w: FloatArray, yaw: FloatArray | float) -> FloatArray:
    """World -> heading frame: rotate ``vec_w`` [..., 3] by -yaw about z (yaw [...] broadcasts)."""
    vec_w = np.asarray(vec_w, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = vec_w[..., 0], vec_w[..., 1]
    # R_z(-yaw) v = [c x + s y, -s x + c y, z]
    return np.stack([c * x + s * y, -s * x + c * y, np.broadcast_to(vec_w[..., 2], np.broadcast(x, c).shape)], -1)


def dynamics_features(
    *,
    v_com_w: FloatArray,
    L_com_w: FloatArray,
    Ldot_com_w: FloatArray,
    f_L_w: FloatArray,
    f_R_w: FloatArray,
    contact: FloatArray,
    yaw: FloatArray | float,
    mass: float,
    gravity: float,
) -> FloatArray:
    """Per-step dynamics feature z_t of eq. (4): world-frame inputs [..., 3] (contact [..., 2]) -> [..., 16].

    Pass the inputs of one frame under the module's timing convention: v, L, yaw at t; forces, contact, L-dot
    over (t-1, t].

    ``yaw`` is the heading: the base yaw for rollouts, the integrated commanded heading for the SRBD reference.
    Forces are divided by the robot weight m g; contact indicators are passed through as 0/1 floats.
    """
    weight = float(mass) * float(gravity)
    v_h = heading_rotate(v_com_w, yaw)  # [..., 3]
    L_h = heading_rotate(L_com_w, yaw)  # [..., 3]
    Ldot_h = heading_rotate(Ldot_com_w, yaw)[..., :2]  # [..., 2]
    fL_h = heading_rotate(f_L_w, yaw) / weight  # [..., 3]
    fR_h = heading_rotate(f_R_w, yaw) / weight  # [..., 3]
    c = np.asarray(contact, dtype=np.float64)
    if c.shape[-1] != 2:
        raise ValueError(f"contact must have last dim 2 (L, R), got shape {c.shape}")
    shape = np.broadcast_shapes(v_h.shape[:-1], c.shape[:-1])
    parts = [v_h, L_h, Ldot_h, fL_h, fR_h, c]
    return np.concatenate([np.broadcast_to(p, (*shape, p.shape[-1])) for p in parts], axis=-1)


def conditioned_features(z: FloatArray, v_cmd: FloatArray, yaw_rate: FloatArray | float) -> FloatArray:
    """Command-conditioned feature xi_t = [z_t, v_cmd, e_t] of eq. (6): z [..., 16], v_cmd [..., 3] -> [..., 22].

    e_t = [v_x,h - v_x^cmd, v_y,h - v_y^cmd, omega_z - omega_z^cmd] (eq. 7); ``yaw_rate`` is the measured omega_z
    (the base yaw rate for rollouts; the heading rate, i.e. omega_z^cmd, for the SRBD reference).
    """
    z = np.asarray(z, dtype=np.float64)
    v_cmd = np.asarray(v_cmd, dtype=np.float64)
    if z.shape[-1] != Z_DIM:
        raise ValueError(f"z must have last dim {Z_DIM}, got shape {z.shape}")
    if v_cmd.shape[-1] != 3:
        raise ValueError(f"v_cmd must have last dim 3, got shape {v_cmd.shape}")
    shape = np.broadcast_shapes(z.shape[:-1], v_cmd.shape[:-1], np.shape(yaw_rate))
    z = np.broadcast_to(z, (*shape, Z_DIM))
    v_cmd = np.broadcast_to(v_cmd, (*shape, 3))
    wz = np.broadcast_to(np.asarray(yaw_rate, dtype=np.float64), shape)
    v_h = z[..., Z_LAYOUT["v_com_h"]]
    e = np.stack([v_h[..., 0] - v_cmd[..., 0], v_h[..., 1] - v_cmd[..., 1], wz - v_cmd[..., 2]], axis=-1)
    return np.concatenate([z, v_cmd, e], axis=-1)


def newton_residual(z: FloatArray, yaw: FloatArray, dt: float, gravity: float) -> FloatArray:
    """Newton's law (eq. 2a) between consecutive frames, in units of g, world frame: z [..., T, >=16], yaw [..., T]
    -> [..., T-1, 3] = (v_t - v_{t-1}) / (dt g) - (f_L + f_R)_t / (m g) + z_hat, for t = 1..T-1.

    Zero (to solver tolerance) for the SRBD reference under the timing convention of this module; the articulated
    robot leaves a residual (other contacts, one-substep sensor lag, mass randomisation). Each frame is rotated
    back to the world with its own yaw, so turning trajectories work too.
    """
    z = np.asarray(z, dtype=np.float64)
    back = -np.asarray(yaw, dtype=np.float64)  # heading -> world: rotate by +yaw
    v_w = heading_rotate(z[..., Z_LAYOUT["v_com_h"]], back)  # [..., T, 3]
    f_w = heading_rotate(z[..., Z_LAYOUT["f_L_h"]] + z[..., Z_LAYOUT["f_R_h"]], back)  # [..., T, 3], units of m g
    acc_g = np.diff(v_w, axis=-2) / (float(dt) * float(gravity))  # [..., T-1, 3]
    return acc_g - f_w[..., 1:, :] + np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------------------------------
# Windows (eq. 8)


def windows_from_sequence(xi: FloatArray, K: int) -> FloatArray:
    """All K-step windows of one sequence: xi [T, F] -> [T-K+1, K*F], oldest frame first, row-major [K, F]."""
    xi = np.asarray(xi)
    if xi.ndim != 2:
        raise ValueError(f"xi must be [T, F], got shape {xi.shape}")
    T, F = xi.shape
    if K < 1 or T < K:
        raise ValueError(f"need 1 <= K <= T, got K={K}, T={T}")
    idx = np.arange(T - K + 1)[:, None] + np.arange(K)[None, :]  # [T-K+1, K]
    return xi[idx].reshape(T - K + 1, K * F)


class WindowBuffer:
    """Batched per-env window of the last K frames, for the actor (eq. 8).

    Fill policy: after ``reset(env_ids, xi_first)`` all K slots of those envs hold ``xi_first`` (the first frame
    is repeated, so the first K-1 windows of an episode are padded with the episode's first frame). With
    ``xi_first=None`` the envs are marked empty and the next ``push`` fills all K slots with the pushed frame.
    """

    def __init__(self, num_envs: int, K: int, F: int) -> None:
        if num_envs < 1 or K < 1 or F < 1:
            raise ValueError(f"num_envs, K, F must be >= 1, got {num_envs}, {K}, {F}")
        self.num_envs, self.K, self.F = num_envs, K, F
        self._buf = np.zeros((num_envs, K, F), dtype=np.float64)  # [E, K, F], oldest first
        self._empty = np.ones(num_envs, dtype=bool)

    def reset(self, env_ids: Sequence[int] | np.ndarray, xi_first: FloatArray | None = None) -> None:
        """Restart the windows of ``env_ids``; ``xi_first`` [len(env_ids), F] (or None: fill on next push)."""
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if xi_first is None:
            self._empty[ids] = True
            return
        x = np.asarray(xi_first, dtype=np.float64).reshape(len(ids), self.F)
        self._buf[ids] = x[:, None, :]
        self._empty[ids] = False

    def push(self, xi: FloatArray) -> FloatArray:
        """Append one frame per env, xi [E, F]; returns the current windows [E, K*F] (a copy)."""
        x = np.asarray(xi, dtype=np.float64)
        if x.shape != (self.num_envs, self.F):
            raise ValueError(f"xi must be [{self.num_envs}, {self.F}], got shape {x.shape}")
        self._buf[:, :-1] = self._buf[:, 1:].copy()
        self._buf[:, -1] = x
        if self._empty.any():
            self._buf[self._empty] = x[self._empty][:, None, :]
            self._empty[:] = False
        return self._buf.reshape(self.num_envs, self.K * self.F).copy()

    @property
    def windows(self) -> FloatArray:
        """The current windows [E, K*F] without pushing."""
        return self._buf.reshape(self.num_envs, self.K * self.F).copy()


# ---------------------------------------------------------------------------------------------------------------
# Ablation masks and normaliser


def feature_mask(F_layout: Mapping[str, slice], drop_groups: Sequence[str], K: int) -> np.ndarray:
    """Keep-mask bool [K*F] over a flattened window that drops the named groups in every frame.

    Groups are keys of ``FEATURE_GROUPS`` (or raw layout names). Apply it by column selection,
    ``windows[..., mask]``, so the discriminator input shrinks to ``mask.sum()`` dims (the ablations remove
    features rather than zeroing them). Apply the same mask to ``FeatureStats`` with ``stats.select(mask)``.
    """
    F = max(int(s.stop) for s in F_layout.values())
    keep = np.ones(F, dtype=bool)
    for g in drop_groups:
        names = FEATURE_GROUPS.get(g, (g,) if g in F_layout else None)
        if names is None:
            raise ValueError(f"unknown feature group '{g}' (known: {sorted(FEATURE_GROUPS)} or {list(F_layout)})")
        for n in names:
            if n not in F_layout:
                raise ValueError(f"feature group '{g}' needs layout entry '{n}', absent from the layout")
            keep[F_layout[n]] = False
    return np.tile(keep, K)  # [K*F], frame-major like the windows


@dataclass(frozen=True)
class FeatureStats:
    """Per-dimension normaliser of flattened windows: mean [D], std [D] (std floored, so binary dims are safe)."""

    mean: np.ndarray
    std: np.ndarray

    @staticmethod
    def from_windows(windows: FloatArray, std_floor: float = 1e-2) -> FeatureStats:
        """Statistics over the rows of ``windows`` [N, D]; std is clipped below at ``std_floor``."""
        w = np.asarray(windows, dtype=np.float64)
        if w.ndim != 2 or w.shape[0] < 1:
            raise ValueError(f"windows must be [N>=1, D], got shape {w.shape}")
        return FeatureStats(mean=w.mean(0), std=np.maximum(w.std(0), std_floor))

    def select(self, mask: np.ndarray) -> FeatureStats:
        """The statistics of the kept columns (see ``feature_mask``)."""
        return FeatureStats(mean=self.mean[mask], std=self.std[mask])

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @staticmethod
    def from_dict(table: Mapping[str, Any]) -> FeatureStats:
        return FeatureStats(mean=np.asarray(table["mean"], np.float64), std=np.asarray(table["std"], np.float64))


def normalize(windows: FloatArray, stats: FeatureStats) -> FloatArray:
    """Normalised windows bar-xi of eq. (8): (windows - mean) / std, [..., D]."""
    w = np.asarray(windows, dtype=np.float64)
    if w.shape[-1] != stats.mean.shape[-1]:
        raise ValueError(f"windows last dim {w.shape[-1]} != stats dim {stats.mean.shape[-1]}")
    return (w - stats.mean) / stats.std


# ---------------------------------------------------------------------------------------------------------------
# AMP-style kinematic features (the AMP baseline and the sensitivity analysis of Sec. IV-B)

KIN_FIELDS: tuple[tuple[str, int], ...] = (
    ("qpos_j", 29),  # joint positions, rad
    ("qvel_j", 29),  # joint velocities, rad/s
    ("ee_pos_b", 12),  # left foot, right foot, left hand, right hand positions in the base frame, m
    ("base_linvel_b", 3),  # base linear velocity, base frame, m/s
    ("base_angvel_b", 3),  # base angular velocity, base frame, rad/s
)
KIN_LAYOUT: dict[str, slice] = _layout(KIN_FIELDS)
KIN_DIM: int = sum(n for _, n in KIN_FIELDS)  # 76
# K of the AMP baseline's kinematic windows: AMP scores transitions (s_t, s_t+1). The one definition: the actors
# window their kinematic features with it, the sidecar is built with it by default, D refuses any other.
AMP_WINDOW = 2


def kinematic_features(
    *,
    qpos_j: FloatArray,
    qvel_j: FloatArray,
    ee_pos_b: FloatArray,
    base_linvel_b: FloatArray,
    base_angvel_b: FloatArray,
) -> FloatArray:
    """AMP kinematic feature [..., 76]: joints (29 + 29), end effectors [..., 4, 3] or [..., 12], base twist."""
    ee = np.asarray(ee_pos_b, dtype=np.float64)
    if ee.shape[-2:] == (4, 3):
        ee = ee.reshape(*ee.shape[:-2], 12)
    parts = [
        np.asarray(qpos_j, np.float64),
        np.asarray(qvel_j, np.float64),
        ee,
        np.asarray(base_linvel_b, np.float64),
        np.asarray(base_angvel_b, np.float64),
    ]
    for (name, n), p in zip(KIN_FIELDS, parts, strict=True):
        if p.shape[-1] != n:
            raise ValueError(f"{name} must have last dim {n}, got shape {p.shape}")
    shape = np.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return np.concatenate([np.broadcast_to(p, (*shape, p.shape[-1])) for p in parts], axis=-1)
