"""Total reward of the learner: r_t = w_G r^G_t + w_D r^D_t + w_R r^R_t (paper eq. 1).

Actors send named, already per-term-weighted reward terms, grouped by prefix:
``task/<name>`` (sum = r^G), ``reg/<name>`` (sum = r^R) and the prior reward ``prior/<method>`` (r^D: the ADP
reward of eq. 10 from the discriminator replicas, or the AMP style reward, or the dynamics reward of eq. 11).
The learner composes them with the top-level method weights.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common.config import METHODS as METHODS  # re-exported; the config's Method Literal defines them

TASK_PREFIX = "task/"
REG_PREFIX = "reg/"
PRIOR_PREFIX = "prior/"
# The fall penalty stays outside the only-positive clip (it is what makes falling cost something).
TERMINATION_TERM = "reg/termination"


def prior_term(method: str) -> str | None:
    """The reward-term name that carries r^D under ``method`` (None for 'vanilla')."""
    check_method(method)
    return None if method == "vanilla" else PRIOR_PREFIX + method


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"ppo.method: '{method}' is not one of {list(METHODS)}")


def effective_weights(method: str, w_G: float, w_D: float, w_R: float) -> tuple[float, float, float]:
    """(w_G, w_D, w_R) actually used: 'vanilla' forces w_D = 0 (trained only on task + regularisation)."""
    check_method(method)
    return w_G, (0.0 if method == "vanilla" else w_D), w_R


def compose_reward(
    terms: Mapping[str, np.ndarray], *, method: str, w_G: float, w_D: float, w_R: float, only_positive: bool = False
) -> tuple[np.ndarray, dict[str, float]]:
    """Eq. 1 over named terms, each [T, E]; returns (r [T, E] float32, metrics).

    ``only_positive`` (legged_gym's ``only_positive_rewards``): r = max(0, eq. 1 without the fall penalty) + the
    fall penalty. With per-step regularisation larger than the task reward, an unclipped sum is negative at every
    step and PPO learns to fall as early as possible; the clip keeps every step alive worth >= 0.

    Metrics: the per-step mean of every term ('reward/<name>'), of r^G, r^D, r^R and of the total.
    A term with an unknown prefix, a prior term of another method, a missing prior term (non-vanilla) or a
    shape mismatch raises ValueError naming the term; so does a total that overflows float32. Under 'vanilla' a prior term may be present; it is
    logged but weighted 0.
    """
    w_G, w_D, w_R = effective_weights(method, w_G, w_D, w_R)
    if not terms:
        raise ValueError("reward_terms: empty; at least one 'task/<name>' term is required")
    shape: tuple[int, ...] | None = None
    r_G: np.ndarray | None = None
    r_R: np.ndarray | None = None
    r_D: np.ndarray | None = None
    metrics: dict[str, float] = {}
    wanted = prior_term(method)
    for name, value in terms.items():
        arr = np.asarray(value, dtype=np.float64)
        if shape is None:
            shape = arr.shape
        elif arr.shape != shape:
            raise ValueError(f"reward_terms['{name}']: shape {arr.shape} != {shape} of the other terms")
        metrics[f"reward/{name}"] = float(arr.mean())
        if name.startswith(TASK_PREFIX):
            r_G = arr if r_G is None else r_G + arr
        elif name.startswith(REG_PREFIX):
            r_R = arr if r_R is None else r_R + arr
        elif name.startswith(PRIOR_PREFIX):
            if wanted is not None and name != wanted:
                raise ValueError(f"reward_terms['{name}']: prior term of another method; method '{method}' "
                                 f"expects '{wanted}'")
            r_D = arr
        else:
            raise ValueError(f"reward_terms['{name}']: name must start with '{TASK_PREFIX}', "
                             f"'{REG_PREFIX}' or '{PRIOR_PREFIX}'")
    assert shape is not None
    if wanted is not None and r_D is None:
        raise ValueError(f"reward_terms: method '{method}' needs the prior reward term '{wanted}'")
    zeros = np.zeros(shape)
    r_G = zeros if r_G is None else r_G
    r_R = zeros if r_R is None else r_R
    r_D = zeros if r_D is None else r_D
    total = w_G * r_G + w_D * r_D + w_R * r_R  # eq. 1
    if only_positive:
        fall = w_R * np.asarray(terms[TERMINATION_TERM], np.float64) if TERMINATION_TERM in terms else zeros
        total = np.maximum(total - fall, 0.0) + fall
        metrics["reward/clipped_fraction"] = float(np.mean(total - fall <= 0.0))
    f32_max = float(np.finfo(np.float32).max)
    if not np.all(np.isfinite(total)) or float(np.max(np.abs(total), initial=0.0)) > f32_max:
        # finite terms can still sum (or weight) past float32: the learner would train on inf
        raise ValueError(f"reward_terms: the total reward (eq. 1) overflows float32 (|r| > {f32_max:.3g}); "
                         "check the terms' magnitudes and w_G / w_D / w_R")
    metrics["reward/r_G"] = float(r_G.mean())
    metrics["reward/r_D"] = float(r_D.mean())
    metrics["reward/r_R"] = float(r_R.mean())
    metrics["reward/total"] = float(total.mean())
    return total.astype(np.float32), metrics
