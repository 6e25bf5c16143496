"""D_phi maths: ADP reward, LSGAN terms, gradient penalty (vs independent autograd), training separates."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch

from common.config import DiscriminatorConfig
from common.prior.discriminator import (
    Discriminator,
    DiscriminatorTrainer,
    adp_reward,
    gradient_penalty,
    lsgan_terms,
    mlp,
)
from common.prior.features import XI_LAYOUT, feature_mask


def small_cfg(**kw: object) -> DiscriminatorConfig:
    base = dict(
        hidden=(32, 32),
        lambda_gp=0.1,
        lr=3e-3,
        weight_decay=0.0,
        head_weight_decay=0.0,
        input_noise=0.0,
        precision="fp32",
        batch_size=128,
        input_clip=0.0,
    )
    base.update(kw)
    return dataclasses.replace(DiscriminatorConfig(), **base)  # type: ignore[arg-type]


def test_adp_reward_hand_computed() -> None:
    d = np.array([1.0, 0.0, -1.0, 3.0, 2.0, -2.0])
    # 1 - (D-1)^2/4: D=1 -> 1; D=0 -> 1-1/4=0.75; D=-1 -> 1-4/4=0; D=3 -> 1-4/4=0; D=2 -> 0.75; D=-2 -> max(0,1-9/4)=0
    np.testing.assert_allclose(adp_reward(d, 1.0), [1.0, 0.75, 0.0, 0.0, 0.75, 0.0], atol=1e-7)
    # c_D = 2, D = 0.5: 2 * (1 - 0.25 * 0.25) = 2 * 0.9375 = 1.875
    np.testing.assert_allclose(adp_reward(np.array([0.5]), 2.0), [1.875], atol=1e-6)


def test_lsgan_terms_hand_computed() -> None:
    ref, pi = lsgan_terms(torch.tensor([1.0, 0.0]), torch.tensor([-1.0, 1.0]))
    assert float(ref) == pytest.approx(0.25)  # 1/2 * mean([(1-1)^2, (0-1)^2]) = 1/2 * 1/2
    assert float(pi) == pytest.approx(1.0)  # 1/2 * mean([(-1+1)^2, (1+1)^2]) = 1/2 * 2


def linear_disc(std: float) -> Discriminator:
    """D(x) = 3 xbar_0 + 4 xbar_1 with xbar = x / std (mean 0): grad wrt xbar is w = [3, 4] exactly."""
    disc = Discriminator(np.zeros(2), np.full(2, std), hidden=(), input_clip=0.0, std_floor=0.0)
    lin = disc.net[0]
    assert isinstance(lin, torch.nn.Linear)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[3.0, 4.0]]))
        lin.bias.zero_()
    return disc


def test_full_loss_hand_computed_on_linear_net() -> None:
    cfg = small_cfg(hidden=(), lambda_gp=0.1)
    tr = DiscriminatorTrainer(cfg, np.zeros(2), np.ones(2))
    tr.disc = linear_disc(1.0)
    loss, m = tr.loss(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 1.0]]))
    # D(ref) = [0, 3] -> 1/2 mean([1, 4]) = 1.25;  D(pi) = [4] -> 1/2 * 25 = 12.5
    # ||grad||^2 = 3^2 + 4^2 = 25 -> lambda_gp * gp = 0.1 * 25 = 2.5;  total 1.25 + 12.5 + 2.5 = 16.25
    assert m["disc/loss_ref"] == pytest.approx(1.25)
    assert m["disc/loss_policy"] == pytest.approx(12.5)
    assert m["disc/grad_penalty"] == pytest.approx(25.0)
    assert float(loss.detach()) == pytest.approx(16.25)
    # accuracy: ref D > 0 for 1 of 2, pi D < 0 for 0 of 1 -> (0.5 + 0) / 2
    assert m["disc/accuracy"] == pytest.approx(0.25)
    assert m["disc/d_ref_mean"] == pytest.approx(1.5) and m["disc/d_policy_mean"] == pytest.approx(4.0)


def test_gradient_penalty_is_wrt_normalised_input() -> None:
    # With std = 2 the raw-input gradient would be w / 2 (||.||^2 = 6.25); the penalty uses the normalised input.
    disc = linear_disc(2.0)
    x = disc.normalise(torch.tensor([[1.0, -1.0], [2.0, 5.0]]))
    assert float(gradient_penalty(disc.net, x).detach()) == pytest.approx(25.0)


def test_d_body_is_the_shared_mlp_with_a_scalar_head_and_its_own_activation_set() -> None:
    from common.rl.networks import mlp as shared_mlp

    torch.manual_seed(5)
    net = mlp(5, (7, 6), "elu")
    torch.manual_seed(5)
    ref = shared_mlp(5, (7, 6), 1, "elu")  # same layers in the same order: same default init for a seed
    assert [type(m) for m in net] == [torch.nn.Linear, torch.nn.ELU, torch.nn.Linear, torch.nn.ELU, torch.nn.Linear]
    assert [tuple(p.shape) for p in net.parameters()] == [(7, 5), (7,), (6, 7), (6,), (1, 6), (1,)]
    for p, q in zip(net.parameters(), ref.parameters(), strict=True):
        assert torch.equal(p, q)
    with pytest.raises(ValueError, match="discriminator.activation"):
        mlp(5, (7,), "silu")  # accepted for actor/critic, not for D (config doc: elu, relu, tanh)


def test_gradient_penalty_matches_jacobian_on_tiny_mlp() -> None:
    torch.manual_seed(3)
    net = mlp(5, (7, 6), "elu").double()
    x = torch.randn(9, 5, dtype=torch.float64)
    expected = 0.0
    for b in range(x.shape[0]):  # independent path: per-sample Jacobian of the scalar output
        jac = torch.autograd.functional.jacobian(lambda v: net(v[None])[0, 0], x[b])  # [5]
        expected += float(jac.pow(2).sum()) / x.shape[0]
    assert float(gradient_penalty(net, x).detach()) == pytest.approx(expected, rel=1e-10)


def test_gradient_penalty_backprops_into_parameters() -> None:
    # d gp / d theta (double backward) against a central finite difference on one weight.
    torch.manual_seed(4)
    net = mlp(3, (4,), "tanh").double()
    x = torch.randn(6, 3, dtype=torch.float64)
    first = net[0]
    assert isinstance(first, torch.nn.Linear)
    gp = gradient_penalty(net, x)
    (g,) = torch.autograd.grad(gp, [first.weight])
    h = 1e-6
    with torch.no_grad():
        first.weight[1, 2] += h
        up = float(gradient_penalty(net, x).detach())
        first.weight[1, 2] -= 2 * h
        down = float(gradient_penalty(net, x).detach())
    assert float(g[1, 2]) == pytest.approx((up - down) / (2 * h), rel=1e-5)


def test_trainer_separates_two_distributions() -> None:
    rng = np.random.default_rng(0)
    dim = 16
    ref = rng.normal(0.5, 0.5, size=(4096, dim))
    pol = rng.normal(-0.5, 0.5, size=(4096, dim))
    stats = np.concatenate([ref, pol])
    tr = DiscriminatorTrainer(small_cfg(), stats.mean(0), stats.std(0), seed=0)
    first = tr.loss(ref[:512], pol[:512])[1]
    for _ in range(120):
        tr.update(ref[rng.integers(0, 4096, 128)], pol[rng.integers(0, 4096, 128)])
    test_ref = rng.normal(0.5, 0.5, size=(1024, dim))
    test_pol = rng.normal(-0.5, 0.5, size=(1024, dim))
    m = tr.loss(test_ref, test_pol)[1]
    assert m["disc/loss"] < 0.5 * first["disc/loss"]
    assert m["disc/d_ref_mean"] > 0.8 and m["disc/d_policy_mean"] < -0.8  # targets +1 / -1
    assert m["disc/accuracy"] > 0.98
    assert tr.reward(test_ref).mean() > tr.reward(test_pol).mean() + 0.5


def test_numpy_params_and_checkpoint_round_trip() -> None:
    rng = np.random.default_rng(1)
    mask = feature_mask(XI_LAYOUT, ["momentum"], 2)  # [44], drops 5 dims per frame
    tr = DiscriminatorTrainer(small_cfg(), rng.normal(size=44), rng.uniform(0.5, 2, 44), mask=mask)
    assert tr.disc.net[0].in_features == 44 - 2 * 5
    tr.update(rng.normal(size=(32, 44)), rng.normal(size=(32, 44)))
    w = rng.normal(size=(10, 44))
    clone = Discriminator.from_numpy(tr.disc.to_numpy(), activation="elu", input_clip=0.0)
    np.testing.assert_array_equal(clone.score(w), tr.score(w))
    buf = io.BytesIO()
    torch.save(tr.state_dict(), buf)
    buf.seek(0)
    tr2 = DiscriminatorTrainer(small_cfg(), np.zeros(44), np.ones(44), mask=mask, seed=9)
    tr2.load_state_dict(torch.load(buf, weights_only=True))
    np.testing.assert_array_equal(tr2.score(w), tr.score(w))
    assert tr2.updates == 1


def test_nonfinite_update_is_skipped_and_bad_shape_named() -> None:
    tr = DiscriminatorTrainer(small_cfg(), np.zeros(4), np.ones(4))
    before = [p.detach().clone() for p in tr.disc.parameters()]
    pol = np.ones((8, 4))
    pol[0, 0] = np.nan
    m = tr.update(np.zeros((8, 4)), pol)
    assert m["disc/skipped_nonfinite"] == 1.0 and tr.updates == 0
    for a, b in zip(before, tr.disc.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="windows: expected 4"):
        tr.score(np.zeros((2, 5)))


def test_bf16_trainer_and_scores_match_fp32() -> None:
    """The default D ([1024, 512]) in bf16 autocast against fp32 from the same init on the same batch: D values
    within 0.02 and the loss within 2 % (bf16 keeps 8 bits of mantissa; sums over 1024 units average the
    rounding). Measured here: |dD| <= 0.003 on 3 072 windows, scoring 3.8x and an update step 10x faster."""
    rng = np.random.default_rng(0)
    ref, pol = rng.normal(size=(512, 40)).astype(np.float32), rng.normal(1.0, 1.0, (512, 40)).astype(np.float32)
    out = {}
    for precision in ("fp32", "bf16"):
        cfg = dataclasses.replace(DiscriminatorConfig(), precision=precision, input_noise=0.0)
        tr = DiscriminatorTrainer(cfg, np.zeros(40), np.ones(40), seed=0)
        assert tr.bf16 == (precision == "bf16") and tr.disc.bf16 == tr.bf16
        loss, m = tr.loss(ref, pol)
        out[precision] = (float(loss.detach()), tr.score(pol))
        assert m["disc/bf16"] == float(precision == "bf16")
    (l32, s32), (l16, s16) = out["fp32"], out["bf16"]
    assert abs(l32 - l16) < 0.02 * abs(l32), (l32, l16)
    assert float(np.max(np.abs(s32 - s16))) < 0.02


def test_pooled_normaliser_is_the_running_mean_and_std_of_every_window_trained_on() -> None:
    rng = np.random.default_rng(3)
    a_ref, a_pol = rng.normal(0.0, 0.1, (64, 6)), rng.normal(2.0, 3.0, (32, 6))  # a policy with a wide spread
    b_ref, b_pol = rng.normal(0.0, 0.1, (64, 6)), rng.normal(1.0, 1.0, (48, 6))
    tr = DiscriminatorTrainer(small_cfg(std_floor=1e-2), np.zeros(6), np.full(6, 0.1), seed=0)
    tr.update(a_ref, a_pol)
    first = np.concatenate([a_ref, a_pol])
    np.testing.assert_allclose(tr.disc.mean.numpy(), first.mean(0), rtol=1e-5)
    np.testing.assert_allclose(tr.disc.std.numpy(), first.std(0), rtol=1e-5)
    tr.update(b_ref, b_pol)
    every = np.concatenate([a_ref, a_pol, b_ref, b_pol])  # the merge equals the statistics of all 208 windows
    np.testing.assert_allclose(tr.disc.mean.numpy(), every.mean(0), rtol=1e-5)
    np.testing.assert_allclose(tr.disc.std.numpy(), every.std(0), rtol=1e-5)
    tr.observe_normaliser(np.full((5, 6), 7.0))
    tr.observe_normaliser(np.full((5, 6), np.nan))  # non-finite rows are left out
    np.testing.assert_allclose(tr.disc.mean.numpy(), np.concatenate([every, np.full((5, 6), 7.0)]).mean(0), rtol=1e-5)
    published = Discriminator.from_numpy(tr.disc.to_numpy(), activation="elu", input_clip=0.0)  # replicas get it
    np.testing.assert_array_equal(published.mean.numpy(), tr.disc.mean.numpy())
    # a checkpoint carries the statistics: the restored trainer pools on exactly as the original
    buf = io.BytesIO()
    torch.save(tr.state_dict(), buf)
    buf.seek(0)
    tr2 = DiscriminatorTrainer(small_cfg(std_floor=1e-2), np.zeros(6), np.ones(6), seed=5)
    tr2.load_state_dict(torch.load(buf, weights_only=True))
    c = rng.normal(size=(16, 6))
    tr.observe_normaliser(c)
    tr2.observe_normaliser(c)
    np.testing.assert_allclose(tr2.disc.std.numpy(), tr.disc.std.numpy(), rtol=1e-6)
    # 'reference' keeps the dataset's statistics
    fixed = DiscriminatorTrainer(small_cfg(normaliser="reference"), np.zeros(6), np.full(6, 0.1), seed=0)
    fixed.update(a_ref, a_pol)
    np.testing.assert_array_equal(fixed.disc.mean.numpy(), np.zeros(6))
    np.testing.assert_allclose(fixed.disc.std.numpy(), 0.1)


def test_pooled_normaliser_keeps_r_d_alive_where_the_reference_one_saturates() -> None:
    """The session-4 finding in miniature: reference windows with a tiny spread in some dims, policy windows with a
    1000x wider one there (a walking robot's yaw momentum). Normalised by the reference, the policy lies far out and
    D drives its r^D to 0 within 100 steps; pooled, D still separates (AUC > 0.9) but r^D stays above 0.3 (measured:
    0.0 / AUC 1.0 against 0.69 / AUC 0.98, seed 0)."""
    rng = np.random.default_rng(0)
    sd_ref = np.r_[np.full(4, 0.3), np.full(4, 0.001)]
    sd_pol = np.r_[np.full(4, 0.3), np.full(4, 1.0)]
    ref = rng.normal(0.0, sd_ref, (4096, 8))
    pol = rng.normal(0.0, sd_pol, (4096, 8)) + np.r_[np.full(4, 0.2), np.zeros(4)]
    out = {}
    for kind in ("reference", "pooled"):
        cfg = dataclasses.replace(DiscriminatorConfig(), hidden=(32, 32), normaliser=kind, precision="fp32", lr=1e-3)
        tr = DiscriminatorTrainer(cfg, ref.mean(0), ref.std(0), seed=0)
        for _ in range(100):
            tr.update(ref[rng.integers(0, 4096, 256)], pol[rng.integers(0, 4096, 256)])
        out[kind] = (float(np.median(tr.reward(pol[:2000]))), tr.loss(ref[:1000], pol[:1000])[1]["disc/auc"])
    assert out["reference"][0] < 0.05, out
    assert out["pooled"][0] > 0.3 and out["pooled"][1] > 0.9, out
