"""Actor / critic networks, the published weight format and the running normaliser."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.rl.networks import ActorPolicy, Critic, GaussianActor, RunningMeanStd


def test_running_mean_std_matches_numpy_over_concatenation() -> None:
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (1, 7, 50, 3)]
    rms = RunningMeanStd(4)
    for b in batches:
        rms.update(b)
    allx = np.concatenate(batches)
    np.testing.assert_allclose(rms.mean, allx.mean(0), rtol=1e-12)
    np.testing.assert_allclose(rms.var, allx.var(0), rtol=1e-12)
    assert rms.count == 61


def test_normalize_formula_clip_and_torch_agree() -> None:
    rms = RunningMeanStd(2, clip=5.0)
    rms.update(np.array([[0.0, 10.0], [2.0, 10.0]]))  # mean [1, 10], var [1, 0]
    x = np.array([[3.0, 10.0], [1.0, 10.5]], dtype=np.float32)
    # (3 - 1)/sqrt(1 + 1e-8) = 2.0; (10.5 - 10)/max(sqrt(1e-8), 1e-2) = 0.5/0.01 = 50 -> clipped to 5
    y = rms.normalize(x)
    np.testing.assert_allclose(y, [[2.0, 0.0], [0.0, 5.0]], atol=1e-6)
    np.testing.assert_allclose(rms.normalize_torch(torch.from_numpy(x)).numpy(), y, atol=1e-6)


def test_normaliser_std_is_floored_for_constant_inputs() -> None:
    rms = RunningMeanStd(3, clip=10.0)
    # mean [0, 0, 1]; var [0, 1e-6, 4]
    rms.update(np.array([[0.0, -1e-3, -1.0], [0.0, 1e-3, 3.0]]))
    np.testing.assert_allclose(rms.var, [0.0, 1e-6, 4.0], rtol=1e-12)
    # std = max(sqrt(var + 1e-8), 1e-2): [max(1e-4, 1e-2), max(sqrt(1.01e-6) = 1.005e-3, 1e-2), sqrt(4 + 1e-8)]
    #     = [0.01, 0.01, 2.0]
    np.testing.assert_allclose(rms.std(), [0.01, 0.01, 2.0], rtol=1e-8)
    x = np.array([[0.05, 0.003, 3.0]], dtype=np.float32)
    # [0.05/0.01, 0.003/0.01, (3 - 1)/2] = [5, 0.3, 1]; without the floor 0.05/1e-4 = 500 would clip to 10
    y = rms.normalize(x)
    np.testing.assert_allclose(y, [[5.0, 0.3, 1.0]], rtol=1e-6)
    yt = rms.normalize_torch(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(yt, y, rtol=1e-6)
    # the torch path is exactly "float32 (x - mean) / std, clamp" with std = float32(rms.std()): what an actor
    # that caches the statistics as tensors must compute to match the learner bit for bit
    mean32 = torch.as_tensor(rms.mean, dtype=torch.float32)
    std32 = torch.as_tensor(rms.std(), dtype=torch.float32)
    assert torch.equal(
        ((torch.from_numpy(x) - mean32) / std32).clamp(-10.0, 10.0), rms.normalize_torch(torch.from_numpy(x))
    )


def test_normaliser_state_round_trips_and_rejects_bad_fields() -> None:
    rms = RunningMeanStd(3)
    rms.update(np.arange(12.0).reshape(4, 3))
    back = RunningMeanStd.from_state(rms.state())
    np.testing.assert_array_equal(back.mean, rms.mean)
    np.testing.assert_array_equal(back.var, rms.var)
    assert back.count == rms.count
    t = RunningMeanStd.from_torch_state(rms.torch_state())
    np.testing.assert_array_equal(t.var, rms.var)
    with pytest.raises(ValueError, match="obs_norm.var"):
        RunningMeanStd.from_state({"mean": np.zeros(3), "var": np.full(3, -1.0), "count": 1.0})
    with pytest.raises(ValueError, match="'count'"):
        RunningMeanStd.from_state({"mean": np.zeros(3), "var": np.ones(3)})


def test_actor_and_critic_shapes_and_init_std() -> None:
    actor = GaussianActor(5, 15, (16, 8), "elu", math.log(0.5))
    critic = Critic(7, (16,), "elu")
    dist = actor.distribution(torch.zeros(4, 5))
    assert dist.mean.shape == (4, 15)
    torch.testing.assert_close(dist.stddev, torch.full((4, 15), 0.5))
    assert critic(torch.zeros(4, 7)).shape == (4,)
    with pytest.raises(ValueError, match="activation"):
        GaussianActor(5, 15, (16,), "gelu-ish", 0.0)


def test_numpy_params_round_trip_and_errors_name_param() -> None:
    a = GaussianActor(3, 2, (4,), "elu", 0.0)
    b = GaussianActor(3, 2, (4,), "elu", 0.3)
    b.load_numpy_params(a.numpy_params())
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    params = a.numpy_params()
    params["log_std"] = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match="'log_std'"):
        b.load_numpy_params(params)
    del params["log_std"]
    with pytest.raises(ValueError, match="missing \\['log_std'\\]"):
        b.load_numpy_params(params)


def test_actor_policy_log_probs_match_gaussian_formula() -> None:
    torch.manual_seed(0)
    actor = GaussianActor(3, 2, (4,), "tanh", math.log(0.7))
    norm = RunningMeanStd(3)
    norm.update(np.random.default_rng(1).normal(size=(20, 3)))
    weights = {"version": 4, "params": actor.numpy_params(), "obs_norm": norm.state()}
    pol = ActorPolicy.from_weights(weights, hidden=(4,), activation="tanh", obs_clip=10.0)
    obs = np.random.default_rng(2).normal(size=(6, 3)).astype(np.float32)
    a, lp = pol.act(obs, torch.Generator().manual_seed(3))
    mu = pol.mean_action(obs).astype(np.float64)
    # log N(a; mu, s) summed over dims = sum(-(a-mu)^2/(2 s^2) - ln s - 0.5 ln 2 pi)
    s = 0.7
    ref = (-((a - mu) ** 2) / (2 * s * s) - math.log(s) - 0.5 * math.log(2 * math.pi)).sum(-1)
    np.testing.assert_allclose(lp, ref, atol=1e-5)
    assert pol.version == 4 and a.shape == (6, 2) and lp.shape == (6,)
