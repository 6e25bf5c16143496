"""Total reward of the learner: r_t = w_G r^G_t + w_D r^D_t + w_R r^R_t (paper eq. 1).

Actors send named reward terms, grouped by prefix: ``task/<name>`` (each already weighted by its ``env.<name>``
weight; sum = r^G), ``reg/<name>`` (weighted likewise; sum = r^R) and the prior reward under the method's
``reward_term`` (``prior/<method>``, common/methods.py: the ADP reward of eq. 10 from the discriminator replicas,
the AMP style reward, or the dynamics reward of eq. 11), not weighted by the actor. The learner composes them with
the top-level weights w_G, w_D, w_R, the same way for every method. The names and shapes of a chunk's terms are
rules of the ``rollout_chunk`` schema (common/wire/messages.py), checked when it is decoded.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common import methods

TASK_PREFIX = "task/"
REG_PREFIX = "reg/"
PRIOR_PREFIX = "prior/"
# The fall penalty stays outside the only-positive clip (it is what makes falling cost something).
TERMINATION_TERM = "reg/termination"


def prior_term(method: str) -> str | None:
    """The reward-term name that carries r^D under ``method`` (None without a prior): the table's."""
    return methods.spec(method).reward_term


def effective_weights(method: str, w_G: float, w_D: float, w_R: float) -> tuple[float, float, float]:
    """(w_G, w_D, w_R) actually used: a method without a prior forces w_D = 0 (task + regularisation only)."""
    return w_G, (0.0 if methods.spec(method).prior == "none" else w_D), w_R


def compose_reward(
    terms: Mapping[str, np.ndarray], *, method: str, w_G: float, w_D: float, w_R: float, only_positive: bool = False
) -> tuple[np.ndarray, dict[str, float]]:
    """Eq. 1 over named terms, each [T, E]; returns (r [T, E] float32, metrics).

    ``terms``: a decoded chunk's ``reward_terms`` (the schema guarantees at least one, all of one shape, every
    name ``task/``, ``reg/`` or one method's prior term). ``only_positive`` (legged_gym's
    ``only_positive_rewards``): r = max(0, eq. 1 without the fall penalty) + the fall penalty. With per-step
    regularisation larger than the task reward, an unclipped sum is negative at every step and PPO learns to fall
    as early as possible; the clip keeps every step alive worth >= 0.

    Metrics: the per-step mean of every term ('reward/<name>'), of r^G, r^D, r^R and of the total.
    Raises ValueError naming the term for a missing prior term of ``method``, the prior term of another method,
    a name of no group, or a total that overflows float32. Under a method without a prior a prior term may be
    present; it is logged (r_D) but weighted 0.
    """
    w_G, w_D, w_R = effective_weights(method, w_G, w_D, w_R)
    shape: tuple[int, ...] | None = None
    r_G: np.ndarray | None = None
    r_R: np.ndarray | None = None
    r_D: np.ndarray | None = None
    metrics: dict[str, float] = {}
    wanted = prior_term(method)
    for name, value in terms.items():
        arr = np.asarray(value, dtype=np.float64)
        shape = arr.shape
        metrics[f"reward/{name}"] = float(arr.mean())
        if name.startswith(TASK_PREFIX):
            r_G = arr if r_G is None else r_G + arr
        elif name.startswith(REG_PREFIX):
            r_R = arr if r_R is None else r_R + arr
        elif name.startswith(PRIOR_PREFIX):
            if wanted is not None and name != wanted:
                raise ValueError(
                    f"reward_terms['{name}']: prior term of another method; method '{method}' expects '{wanted}'"
                )
            r_D = arr
        else:
            raise ValueError(
                f"reward_terms['{name}']: name must start with '{TASK_PREFIX}', '{REG_PREFIX}' or '{PRIOR_PREFIX}'"
            )
    if shape is None:
        raise ValueError("reward_terms: no term")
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
        raise ValueError(
            f"reward_terms: the total reward (eq. 1) overflows float32 (|r| > {f32_max:.3g}); "
            "check the terms' magnitudes and w_G / w_D / w_R"
        )
    metrics["reward/r_G"] = float(r_G.mean())
    metrics["reward/r_D"] = float(r_D.mean())
    metrics["reward/r_R"] = float(r_R.mean())
    metrics["reward/total"] = float(total.mean())
    return total.astype(np.float32), metrics
