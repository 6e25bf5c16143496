"""Dynamics Reward baseline (paper eq. 11) against hand-computed values and a direct computation."""

from __future__ import annotations

import numpy as np
import pytest

from common.prior.dynamics_reward import (
    DynamicsRewardModel,
    command_weights,
    commands_from_windows,
    dynamics_reward,
)
from common.prior.features import XI_DIM, XI_LAYOUT


def test_single_cluster_hand_computed() -> None:
    # ||([1, 1] - 0) / 1||^2 = 2; tau = 0.5 -> exp(-1) = 0.367879
    r = dynamics_reward(
        np.array([[1.0, 1.0]]),
        np.zeros((1, 3)),
        mu=np.zeros((1, 2)),
        sigma=np.ones((1, 2)),
        centers=np.zeros((1, 3)),
        sigma_cmd=np.ones(3),
        tau=0.5,
    )
    assert float(r[0]) == pytest.approx(np.exp(-1.0), rel=1e-6)
    # sigma = 2 halves each deviation: ||[1, 1] / 2||^2 = 0.5 -> exp(-0.25)
    r = dynamics_reward(
        np.array([[1.0, 1.0]]),
        np.zeros((1, 3)),
        mu=np.zeros((1, 2)),
        sigma=np.full((1, 2), 2.0),
        centers=np.zeros((1, 3)),
        sigma_cmd=np.ones(3),
        tau=0.5,
    )
    assert float(r[0]) == pytest.approx(np.exp(-0.25), rel=1e-6)


def test_two_clusters_command_weights_hand_computed() -> None:
    centers = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    w = command_weights(np.zeros((1, 3)), centers, np.ones(3))
    # logits [0, -1] -> w = [1, e^-1] / (1 + e^-1) = [0.731059, 0.268941]
    np.testing.assert_allclose(w[0], [0.731059, 0.268941], atol=1e-6)
    mu = np.array([[0.0, 0.0], [2.0, 0.0]])
    r = dynamics_reward(
        np.zeros((1, 2)), np.zeros((1, 3)), mu=mu, sigma=np.ones((2, 2)), centers=centers, sigma_cmd=np.ones(3), tau=1.0
    )
    # distances [0, 4]; sum_k w_k d_k = 0.268941 * 4 = 1.075766 -> exp(-1.075766) = 0.341037
    assert float(r[0]) == pytest.approx(0.341037, abs=1e-6)


def test_matches_direct_difference_computation() -> None:
    rng = np.random.default_rng(0)
    B, C, D = 17, 5, 11
    x, mu = rng.normal(size=(B, D)), rng.normal(size=(C, D))
    sigma, centers = rng.uniform(0.3, 2.0, size=(C, D)), rng.normal(size=(C, 3))
    v, s_cmd = rng.normal(size=(B, 3)), np.array([0.5, 0.4, 0.8])
    r = dynamics_reward(x, v, mu=mu, sigma=sigma, centers=centers, sigma_cmd=s_cmd, tau=0.05)
    logits = -(((v[:, None] - centers[None]) / s_cmd) ** 2).sum(-1)  # [B, C]
    w = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    d2 = (((x[:, None] - mu[None]) / sigma[None]) ** 2).sum(-1)  # [B, C]
    np.testing.assert_allclose(r, np.exp(-0.05 * (w * d2).sum(1)), rtol=1e-5)


def test_fit_groups_by_label_and_rewards_matching_cluster() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(0.0, 1.0, size=(500, 4))
    b = rng.normal(3.0, 1.0, size=(500, 4))
    b[:, 3] = 1.0  # constant in its cluster (a contact indicator): std floored, not zero
    cmds = np.concatenate([np.tile([0.0, 0, 0], (500, 1)), np.tile([1.0, 0, 0], (500, 1))])
    model = DynamicsRewardModel.fit(
        np.concatenate([a, b]), np.repeat([0, 1], 500), cmds, sigma_cmd=(0.2, 0.2, 0.2), tau=0.1, sigma_floor=0.05
    )
    np.testing.assert_allclose(model.centers, [[0, 0, 0], [1, 0, 0]])
    assert model.sigma[1, 3] == pytest.approx(0.05)
    # under command 0 a window from cluster 0 scores higher than one from cluster 1, and vice versa
    x = np.array([[0.0, 0, 0, 0], [3.0, 3, 3, 1]])
    r0 = model.reward(x, np.zeros((2, 3)))
    r1 = model.reward(x, np.tile([1.0, 0, 0], (2, 1)))
    assert r0[0] > r0[1] and r1[1] > r1[0]
    clone = DynamicsRewardModel.from_numpy(model.to_numpy())
    np.testing.assert_array_equal(clone.reward(x, np.zeros((2, 3))), r0)
    # the dataset's per-trajectory cluster statistics give the same model
    same = DynamicsRewardModel.from_cluster_stats(
        {"centres": model.centers, "mean": model.mu, "std": model.sigma}, sigma_cmd=(0.2, 0.2, 0.2), tau=0.1
    )
    np.testing.assert_array_equal(same.reward(x, np.zeros((2, 3))), r0)


def test_commands_from_windows_reads_newest_frame() -> None:
    w = np.zeros((2, 3, XI_DIM))
    w[:, -1, XI_LAYOUT["v_cmd"]] = [[0.5, 0.1, -0.2], [1.0, 0.0, 0.3]]
    np.testing.assert_allclose(commands_from_windows(w.reshape(2, -1), 3), [[0.5, 0.1, -0.2], [1.0, 0.0, 0.3]])


def test_relative_sigma_floor_uses_the_pooled_std() -> None:
    # two clusters, one dimension: means 0 and 2, stds 0 (constant) and 1
    # pooled var = mean(sigma^2 + mu^2) - mean(mu)^2 = (0 + 0 + 1 + 4) / 2 - 1^2 = 1.5 -> pooled std 1.2247
    stats = {"centres": np.zeros((2, 3)), "mean": np.array([[0.0], [2.0]]), "std": np.array([[0.0], [1.0]])}
    m = DynamicsRewardModel.from_cluster_stats(stats, sigma_cmd=(1.0, 1.0, 1.0), tau=1.0, rel_floor=0.5)
    np.testing.assert_allclose(m.sigma, [[0.5 * np.sqrt(1.5)], [1.0]])  # 0.6124 floors the constant cluster only
    unfloored = DynamicsRewardModel.from_cluster_stats(stats, sigma_cmd=(1.0, 1.0, 1.0), tau=1.0)
    np.testing.assert_array_equal(unfloored.sigma, stats["std"])


def test_configured_baseline_rewards_reference_windows(quick_dataset: object) -> None:
    """With the configured floor and temperature, reference windows score well above 0 under eq. 11 (without the
    floor, near-constant dimensions made every window -- reference ones included -- underflow to 0)."""
    from pathlib import Path

    from common.config import load_config
    from common.reference.dataset import ReferenceDataset

    cfg = load_config()
    ds = ReferenceDataset(Path(str(quick_dataset)))
    model = DynamicsRewardModel.from_config(ds.cluster_stats(), cfg.discriminator)
    ref = ds.windows
    r = model.reward(ref, commands_from_windows(ref, ds.K))
    assert float(np.median(r)) > 0.2, np.quantile(r, [0.1, 0.5, 0.9])


def test_served_clusters_are_checked_field_by_field() -> None:
    """A clusters reply that would fail every chunk of a Dynamics Reward actor (a centres row missing, a std of
    another shape, a NaN, a negative std) is refused at fetch time, naming the field."""
    from services.dataset.client import check_clusters

    good = {"centres": np.zeros((2, 3)), "mean": np.zeros((2, 4)), "std": np.array([[0.0, 1, 1, 1], [1, 1, 1, 1]])}
    check_clusters(good)  # a zero std is allowed: the model floors it
    bad = [
        ({"centres": np.zeros((1, 3))}, "centres has shape"),
        ({"std": np.ones((2, 3))}, "std has shape"),
        ({"mean": np.array([[0.0, np.nan, 0, 0], [0, 0, 0, 0]])}, "mean holds non-finite"),
        ({"std": -np.ones((2, 4))}, "std holds negative"),
        ({"mean": np.zeros((0, 4)), "std": np.zeros((0, 4)), "centres": np.zeros((0, 3))}, "no cluster"),
    ]
    for change, match in bad:
        with pytest.raises(ValueError, match=match):
            check_clusters({**good, **change})
