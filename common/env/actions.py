"""From policy action to joint target: the per-joint action scale (one definition for the env and the export).

    q*_j = q_default,j + s_j a_j          (inactive joints hold q_default)

``uniform``: s_j = action_scale for every joint (legged_gym's convention).
``effort``:  s_j = action_scale * tau_max,j / kp_j, so a unit action asks for the same share of each motor's torque
limit: |a_j| = 1 / action_scale reaches tau_max,j from rest (mjlab's G1 convention). With the figures sheet's servos
(ankles kp 20, tau_max 50; knee kp 75, tau_max 139) a uniform 0.25 rad gives an ankle 5 N m per unit action, a tenth
of its limit: a recovering policy had to saturate the action clip to use its ankles (docs/learner.md (i)).
"""

from __future__ import annotations

import numpy as np

from common.config import ActionScaleMode


def joint_action_scales(mode: ActionScaleMode, action_scale: float, kp: np.ndarray, tau_max: np.ndarray) -> np.ndarray:
    """s [A] in rad per unit action for joints with nominal stiffness ``kp`` [A] (N m/rad) and torque limit
    ``tau_max`` [A] (N m)."""
    kp, tau_max = np.asarray(kp, np.float64), np.asarray(tau_max, np.float64)
    if kp.shape != tau_max.shape or kp.ndim != 1:
        raise ValueError(f"kp {kp.shape} and tau_max {tau_max.shape} must be the same 1-d shape")
    if mode == "uniform":
        return np.full(kp.shape, float(action_scale))
    if mode == "effort":
        if np.any(kp <= 0.0):
            raise ValueError("effort action scale needs kp > 0 on every driven joint")
        return float(action_scale) * tau_max / kp  # s_j = action_scale * tau_max,j / kp_j
    raise ValueError(f"action_scale_mode: unknown '{mode}' (uniform | effort)")


def model_action_scales(mode: ActionScaleMode, action_scale: float, model: object, actuators: np.ndarray) -> np.ndarray:
    """``joint_action_scales`` with the nominal servo figures of ``actuators`` [A] (ids) in a compiled MjModel:
    kp = actuator_gainprm[:, 0], tau_max = actuator_forcerange[:, 1] (what the env and the export both use)."""
    ids = np.asarray(actuators, np.int64)
    return joint_action_scales(
        mode,
        action_scale,
        kp=np.asarray(model.actuator_gainprm)[ids, 0],  # type: ignore[attr-defined]
        tau_max=np.asarray(model.actuator_forcerange)[ids, 1],  # type: ignore[attr-defined]
    )
