"""The Dynamics Reward baseline (paper eq. 11): a cluster-based Gaussian matching reward, no discriminator.

r^DR = exp(-tau * sum_k w_k(v_cmd) * ||(Xi_pi - mu_k) / sigma_k||^2),
w_k(v_cmd) ∝ exp(-||(v_cmd - c_k) / sigma_cmd||^2), normalised so that sum_k w_k = 1.
Clusters are groups of reference windows sharing one command (one SRBD trajectory / grid point).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from common.prior.features import XI_DIM, XI_LAYOUT


def command_weights(v_cmd: np.ndarray, centers: np.ndarray, sigma_cmd: np.ndarray) -> np.ndarray:
    """w_k(v_cmd) of eq. 11: v_cmd [B, 3], centers c_k [C, 3], sigma_cmd [3] -> [B, C], rows sum to 1."""
    d = (np.asarray(v_cmd, np.float64)[:, None, :] - np.asarray(centers, np.float64)[None]) / np.asarray(sigma_cmd)
    logits = -np.sum(d * d, axis=-1)  # [B, C]: -||(v - c_k) / sigma_cmd||^2
    logits -= logits.max(axis=1, keepdims=True)  # softmax shift: far commands would underflow every exp to 0
    w = np.exp(logits)
    return w / w.sum(axis=1, keepdims=True)


def dynamics_reward(
    windows: np.ndarray,
    v_cmd: np.ndarray,
    *,
    mu: np.ndarray,
    sigma: np.ndarray,
    centers: np.ndarray,
    sigma_cmd: np.ndarray,
    tau: float,
) -> np.ndarray:
    """r^DR of eq. 11: windows [B, D], v_cmd [B, 3]; clusters mu, sigma [C, D], centers [C, 3] -> [B] in (0, 1]."""
    x = np.asarray(windows, np.float64)  # [B, D]
    inv_var = 1.0 / np.square(sigma)  # [C, D]
    # ||(x - mu_k) ⊘ sigma_k||^2 = x^2·(1/s^2) - 2 x·(mu/s^2) + mu^2·(1/s^2), as matrix products: the direct
    # [B, C, D] difference tensor is hundreds of MB for an actor batch against a full command grid.
    dist2 = (x * x) @ inv_var.T - 2.0 * x @ (mu * inv_var).T + np.sum(mu * mu * inv_var, axis=1)[None]  # [B, C]
    dist2 = np.maximum(dist2, 0.0)  # cancellation can leave tiny negatives
    w = command_weights(v_cmd, centers, sigma_cmd)  # [B, C]
    return np.exp(-tau * np.sum(w * dist2, axis=1)).astype(np.float32)


def commands_from_windows(windows: np.ndarray, K: int) -> np.ndarray:
    """The command v_cmd of the newest frame of xi-windows [B, K*22] -> [B, 3] (the layout of common.prior.features)."""
    w = np.asarray(windows).reshape(-1, K, XI_DIM)
    return w[:, -1, XI_LAYOUT["v_cmd"]]


@dataclass(frozen=True)
class DynamicsRewardModel:
    """Fitted clusters of eq. 11: mu, sigma [C, D], centers [C, 3], with sigma_cmd [3] and tau."""

    mu: np.ndarray
    sigma: np.ndarray
    centers: np.ndarray
    sigma_cmd: np.ndarray
    tau: float

    @staticmethod
    def fit(
        windows: np.ndarray,
        labels: np.ndarray,
        commands: np.ndarray,
        *,
        sigma_cmd: np.ndarray | tuple[float, ...],
        tau: float,
        sigma_floor: float = 1e-2,
    ) -> DynamicsRewardModel:
        """Per-cluster mean/std of reference windows [N, D] grouped by ``labels`` [N]; c_k = mean command [N, 3].

        sigma_k is floored: contact indicators are constant within a stance-only cluster, and a zero std
        would make any deviation infinitely costly.
        """
        w = np.asarray(windows, np.float64)
        lab = np.asarray(labels).reshape(-1)
        cmd = np.asarray(commands, np.float64).reshape(-1, 3)
        if not (w.shape[0] == lab.shape[0] == cmd.shape[0]):
            raise ValueError(f"fit: windows {w.shape[0]}, labels {lab.shape[0]}, commands {cmd.shape[0]} differ")
        ids = np.unique(lab)
        mu = np.stack([w[lab == k].mean(0) for k in ids])
        sigma = np.stack([np.maximum(w[lab == k].std(0), sigma_floor) for k in ids])
        centers = np.stack([cmd[lab == k].mean(0) for k in ids])
        return DynamicsRewardModel(mu, sigma, centers, np.asarray(sigma_cmd, np.float64), float(tau))

    @staticmethod
    def from_cluster_stats(
        stats: dict[str, np.ndarray], *, sigma_cmd: np.ndarray | tuple[float, ...], tau: float, rel_floor: float = 0.0
    ) -> DynamicsRewardModel:
        """From ``ReferenceDataset.cluster_stats()`` ({'centres' [C, 3], 'mean' [C, D], 'std' [C, D]}).

        ``rel_floor`` floors each sigma_k at that fraction of the pooled per-dimension std over all clusters:
        within one steady gait many dimensions are (nearly) constant (contacts while standing, the command), and
        a near-zero sigma_k makes eq. 11 underflow to 0 for every window, reference windows included.
        """
        mu = np.asarray(stats["mean"], np.float64)  # [C, D]
        sigma = np.asarray(stats["std"], np.float64)  # [C, D]
        if rel_floor > 0.0:
            pooled = np.sqrt(np.maximum(np.mean(sigma**2 + mu**2, 0) - np.mean(mu, 0) ** 2, 0.0))  # [D]
            sigma = np.maximum(sigma, rel_floor * pooled[None])
        return DynamicsRewardModel(
            mu, sigma, np.asarray(stats["centres"], np.float64), np.asarray(sigma_cmd, np.float64), float(tau)
        )

    @staticmethod
    def from_config(stats: dict[str, np.ndarray], cfg: Any) -> DynamicsRewardModel:
        """The baseline as configured (``DiscriminatorConfig``: dr_sigma_cmd, dr_tau, dr_sigma_rel_floor)."""
        return DynamicsRewardModel.from_cluster_stats(
            stats, sigma_cmd=cfg.dr_sigma_cmd, tau=cfg.dr_tau, rel_floor=cfg.dr_sigma_rel_floor
        )

    def reward(self, windows: np.ndarray, v_cmd: np.ndarray) -> np.ndarray:
        """r^DR [B] for windows [B, D] under commands [B, 3]."""
        return dynamics_reward(
            windows, v_cmd, mu=self.mu, sigma=self.sigma, centers=self.centers, sigma_cmd=self.sigma_cmd, tau=self.tau
        )

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Arrays for the wire or an npz file (no pickle)."""
        return {
            "mu": self.mu,
            "sigma": self.sigma,
            "centers": self.centers,
            "sigma_cmd": self.sigma_cmd,
            "tau": np.asarray(self.tau),
        }

    @staticmethod
    def from_numpy(p: dict[str, np.ndarray]) -> DynamicsRewardModel:
        return DynamicsRewardModel(
            np.asarray(p["mu"]),
            np.asarray(p["sigma"]),
            np.asarray(p["centers"]),
            np.asarray(p["sigma_cmd"]),
            float(p["tau"]),
        )
