"""PPO maths against hand-computed values; epochs x mini-batches; the non-finite guard."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest
import torch

from common.config import PPOConfig, Precision
from common.rl.networks import Critic, GaussianActor, cpu_has_native_bf16, gaussian_entropy, resolve_precision
from common.rl.ppo import (
    PPO,
    NonFiniteError,
    PPOBatch,
    adaptive_lr,
    explained_variance,
    gae,
    gaussian_kl,
    surrogate_loss,
    timeout_bootstrap,
    value_loss,
)

G = L = 0.5  # gamma = lambda = 0.5 keeps the arithmetic short: gamma * lambda = 0.25


def _t(rows: list[list[float]]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


def test_gae_no_done_hand_computed() -> None:
    # one env, r = [1, 1, 1], V = [0.5, 0.5, 0.5], V(s_3) = 1.0, no done
    # delta_2 = 1 + 0.5*1.0 - 0.5 = 1.0;  A_2 = 1.0
    # delta_1 = 1 + 0.5*0.5 - 0.5 = 0.75; A_1 = 0.75 + 0.25*1.0 = 1.0
    # delta_0 = 0.75;                     A_0 = 0.75 + 0.25*1.0 = 1.0;  R = A + V = 1.5
    r, v, d = _t([[1.0], [1.0], [1.0]]), _t([[0.5], [0.5], [0.5]]), _t([[0.0], [0.0], [0.0]])
    adv, ret = gae(r, v, torch.tensor([1.0], dtype=torch.float64), d, G, L)
    torch.testing.assert_close(adv, _t([[1.0], [1.0], [1.0]]))
    torch.testing.assert_close(ret, _t([[1.5], [1.5], [1.5]]))


def test_gae_fall_does_not_bootstrap() -> None:
    # fall after t=1: dones = [0, 1, 0]; same r, V, V(s_3) = 1.0
    # delta_2 = 1 + 0.5*1.0 - 0.5 = 1.0;          A_2 = 1.0
    # delta_1 = 1 + 0 - 0.5 = 0.5 (no bootstrap); A_1 = 0.5 (no carry of A_2)
    # delta_0 = 1 + 0.5*0.5 - 0.5 = 0.75;         A_0 = 0.75 + 0.25*0.5 = 0.875
    r, v, d = _t([[1.0], [1.0], [1.0]]), _t([[0.5], [0.5], [0.5]]), _t([[0.0], [1.0], [0.0]])
    timeouts = torch.zeros(3, 1, dtype=torch.bool)
    r2 = timeout_bootstrap(r, timeouts, _t([[9.0], [9.0], [9.0]]), G)  # no time-out: rewards unchanged
    torch.testing.assert_close(r2, r)
    adv, _ = gae(r2, v, torch.tensor([1.0], dtype=torch.float64), d, G, L)
    torch.testing.assert_close(adv, _t([[0.875], [0.5], [1.0]]))


def test_gae_timeout_bootstraps_final_value() -> None:
    # time-out after t=1 with V(s_final) = 2.0: r_1 <- 1 + 0.5*2.0 = 2.0
    # A_2 = 1.0; delta_1 = 2.0 - 0.5 = 1.5, A_1 = 1.5; A_0 = 0.75 + 0.25*1.5 = 1.125
    r, v, d = _t([[1.0], [1.0], [1.0]]), _t([[0.5], [0.5], [0.5]]), _t([[0.0], [1.0], [0.0]])
    timeouts = torch.tensor([[False], [True], [False]])
    r2 = timeout_bootstrap(r, timeouts, _t([[7.0], [2.0], [7.0]]), G)
    torch.testing.assert_close(r2, _t([[1.0], [2.0], [1.0]]))
    adv, ret = gae(r2, v, torch.tensor([1.0], dtype=torch.float64), d, G, L)
    torch.testing.assert_close(adv, _t([[1.125], [1.5], [1.0]]))
    torch.testing.assert_close(ret, adv + v)


def test_gae_envs_independent() -> None:
    # two envs side by side give the per-env results above
    r = _t([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    v = torch.full((3, 2), 0.5, dtype=torch.float64)
    d = _t([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    adv, _ = gae(r, v, torch.tensor([1.0, 1.0], dtype=torch.float64), d, G, L)
    torch.testing.assert_close(adv, _t([[1.0, 0.875], [1.0, 0.5], [1.0, 1.0]]))


def test_surrogate_clipping_hand_computed() -> None:
    # ratios [1.5, 0.5, 1.1], A = [1, 1, -2], eps = 0.2
    # s0: min(1.5*1, 1.2*1) = 1.2;  s1: min(0.5, 0.8) = 0.5;  s2: min(1.1*-2, 1.1*-2) = -2.2
    # loss = -(1.2 + 0.5 - 2.2)/3 = 0.5/3; clipped fraction: |0.5| > 0.2 twice, |0.1| not -> 2/3
    ratio = torch.tensor([1.5, 0.5, 1.1], dtype=torch.float64)
    loss, frac = surrogate_loss(
        ratio.log(), torch.zeros(3, dtype=torch.float64), torch.tensor([1.0, 1.0, -2.0], dtype=torch.float64), 0.2
    )
    assert float(loss) == pytest.approx(0.5 / 3)
    assert float(frac) == pytest.approx(2 / 3)


def test_value_loss_clipping_hand_computed() -> None:
    # V = [1, 0], V_old = [0.5, 0.5], R = [2, 0], c = 0.2
    # s0: (1-2)^2 = 1; clipped V = 0.5 + 0.2 = 0.7 -> (0.7-2)^2 = 1.69 -> max 1.69
    # s1: (0-0)^2 = 0; clipped V = 0.5 - 0.2 = 0.3 -> 0.09 -> max 0.09;  mean = 0.89
    v, v_old, ret = (torch.tensor(x, dtype=torch.float64) for x in ([1.0, 0.0], [0.5, 0.5], [2.0, 0.0]))
    assert float(value_loss(v, v_old, ret, 0.2)) == pytest.approx(0.89)
    assert float(value_loss(v, v_old, ret, 0.0)) == pytest.approx(0.5)  # unclipped: (1 + 0)/2


def test_gaussian_entropy_formula() -> None:
    # log sigma = [0, ln 2]: H = 2 * 0.5*(1 + ln 2 pi) + ln 2 = 2.8378771 + 0.6931472 = 3.5310243
    log_std = torch.tensor([0.0, math.log(2.0)], dtype=torch.float64)
    assert float(gaussian_entropy(log_std)) == pytest.approx(3.5310243, abs=1e-6)
    ref = torch.distributions.Normal(torch.zeros(2), log_std.exp()).entropy().sum()
    assert float(gaussian_entropy(log_std)) == pytest.approx(float(ref), abs=1e-6)


def test_gaussian_kl_hand_computed() -> None:
    # old N(0, 1), new N(1, 2): log 2 + (1 + 1)/(2*4) - 0.5 = 0.6931472 + 0.25 - 0.5 = 0.4431472
    kl = gaussian_kl(torch.zeros(1, 1), torch.ones(1, 1), torch.ones(1, 1), torch.full((1, 1), 2.0))
    assert float(kl[0]) == pytest.approx(0.4431472, abs=1e-6)


def test_adaptive_lr_rule() -> None:
    # target 0.01: kl > 0.02 -> lr/1.5; 0 < kl < 0.005 -> lr*1.5; otherwise unchanged; bounds apply
    assert adaptive_lr(1e-3, 0.03, 0.01, 1e-5, 1e-2) == pytest.approx(1e-3 / 1.5)
    assert adaptive_lr(1e-3, 0.004, 0.01, 1e-5, 1e-2) == pytest.approx(1.5e-3)
    assert adaptive_lr(1e-3, 0.01, 0.01, 1e-5, 1e-2) == 1e-3
    assert adaptive_lr(1e-3, 0.0, 0.01, 1e-5, 1e-2) == 1e-3  # kl = 0 (no change yet) leaves lr alone
    assert adaptive_lr(1.2e-5, 1.0, 0.01, 1e-5, 1e-2) == 1e-5  # 1.2e-5/1.5 = 8e-6 floored at 1e-5
    assert adaptive_lr(9e-3, 1e-4, 0.01, 1e-5, 1e-2) == 1e-2  # 9e-3*1.5 = 1.35e-2 capped at 1e-2


def _setup(**over: object) -> tuple[PPO, PPOBatch]:
    fields: dict[str, object] = {
        "actor_hidden": (8,),
        "critic_hidden": (8,),
        "num_epochs": 2,
        "num_minibatches": 3,
        "precision": "fp32",
    }
    cfg = dataclasses.replace(PPOConfig(), **{**fields, **over})  # type: ignore[arg-type]
    torch.manual_seed(0)
    actor, critic = GaussianActor(3, 2, cfg.actor_hidden, cfg.activation, 0.0), Critic(4, cfg.critic_hidden, "elu")
    n = 30
    obs, cobs, act = torch.randn(n, 3), torch.randn(n, 4), torch.randn(n, 2)
    with torch.no_grad():
        lp = actor.distribution(obs).log_prob(act).sum(-1)
        v = critic(cobs)
    batch = PPOBatch(obs, cobs, act, lp, v, torch.randn(n), v + torch.randn(n))
    return PPO(actor, critic, cfg, seed=0), batch


def _params(ppo: PPO) -> list[torch.Tensor]:
    return [p.detach().clone() for p in ppo.params]


def test_update_runs_epochs_times_minibatches_and_changes_params() -> None:
    ppo, batch = _setup()
    before = _params(ppo)
    m = ppo.update(batch)
    assert m["ppo/minibatch_updates"] == 2 * 3
    assert all(map(math.isfinite, m.values()))
    assert any(not torch.equal(a, b) for a, b in zip(before, ppo.params, strict=True))


def test_set_learning_rate_moves_the_actor_optimiser_only_and_refuses_nonsense() -> None:
    ppo, _ = _setup()
    critic_lr = [g["lr"] for g in ppo.critic_opt.param_groups]
    ppo.set_learning_rate(3e-4)
    assert ppo.learning_rate == 3e-4 and all(g["lr"] == 3e-4 for g in ppo.actor_opt.param_groups)
    assert [g["lr"] for g in ppo.critic_opt.param_groups] == critic_lr
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="learning rate"):
            ppo.set_learning_rate(bad)


def test_nan_loss_skips_update_params_unchanged_and_counts() -> None:
    ppo, batch = _setup(num_epochs=1, num_minibatches=1, max_nonfinite_in_row=3)
    batch.advantages[5] = float("nan")
    before, opt_before = _params(ppo), ppo.actor_opt.state_dict()["state"]
    m = ppo.update(batch)
    assert m["ppo/nonfinite_skipped"] == 1 and ppo.nonfinite_total == 1
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.params, strict=True))
    assert opt_before == {} and ppo.actor_opt.state_dict()["state"] == {}  # Adam never stepped
    assert ppo.critic_opt.state_dict()["state"] == {}
    ppo.update(batch)  # 2 in a row: still tolerated
    with pytest.raises(NonFiniteError, match="3 consecutive"):
        ppo.update(batch)


def test_nan_gradient_skips_update_and_good_update_resets_streak() -> None:
    ppo, batch = _setup(num_epochs=1, num_minibatches=1, max_nonfinite_in_row=2)
    handle = ppo.actor.log_std.register_hook(lambda g: g * float("nan"))  # finite loss, NaN gradient
    before = _params(ppo)
    m = ppo.update(batch)
    assert m["ppo/nonfinite_skipped"] == 1 and ppo.nonfinite_in_row == 1
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.params, strict=True))
    handle.remove()
    ppo.update(batch)
    assert ppo.nonfinite_in_row == 0 and ppo.nonfinite_total == 1


def test_state_dict_round_trip_continues_identically() -> None:
    ppo_a, batch = _setup()
    ppo_a.update(batch)
    buf = io.BytesIO()  # through bytes, as a checkpoint would: no tensor shared between the two optimisers
    torch.save(ppo_a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    ppo_b, _ = _setup()
    ppo_b.actor.load_state_dict(ppo_a.actor.state_dict())
    ppo_b.critic.load_state_dict(ppo_a.critic.state_dict())
    ppo_b.load_state_dict(state)
    ppo_a.update(batch)
    ppo_b.update(batch)
    assert all(torch.equal(a, b) for a, b in zip(ppo_a.params, ppo_b.params, strict=True))


def _default_size_batch(n: int = 3072, do: int = 62, dc: int = 90, a: int = 15) -> tuple[PPOConfig, PPOBatch]:
    cfg = PPOConfig()  # the default network sizes, epochs and mini-batches
    g = torch.Generator().manual_seed(0)
    obs, cobs = torch.randn(n, do, generator=g), torch.randn(n, dc, generator=g)
    act = 0.5 * torch.randn(n, a, generator=g)
    adv, ret = torch.randn(n, generator=g), torch.randn(n, generator=g)
    return cfg, PPOBatch(obs, cobs, act, torch.full((n,), -10.0), torch.zeros(n), adv, ret)


def _fresh(cfg: PPOConfig, do: int, dc: int, a: int, precision: Precision) -> PPO:
    torch.manual_seed(0)
    actor = GaussianActor(do, a, cfg.actor_hidden, cfg.activation, cfg.init_log_std)
    critic = Critic(dc, cfg.critic_hidden, cfg.activation)
    return PPO(actor, critic, dataclasses.replace(cfg, precision=precision, schedule="fixed"), seed=0)


def test_bf16_update_matches_fp32_update() -> None:
    """One bf16-autocast update and one fp32 update from the same parameters on the same batch give policies
    within KL 2e-3 of each other: a fifth of desired_kl (0.01), which each update itself moves the policy by.
    Measured here: KL(fp32 || bf16) ~ 1e-4 against the update's own KL ~ 0.02-0.05 at 2-5 epochs; at the default
    1 epoch (session 19) the update's KL is 0.015 (on an EPYC, where bf16 is emulated, KL(fp32 || bf16) was 5e-7)."""
    cfg, batch = _default_size_batch()
    runs = {}
    for precision in ("fp32", "bf16"):
        ppo = _fresh(cfg, 62, 90, 15, precision)
        m = ppo.update(batch)
        assert m["ppo/bf16"] == (precision == "bf16") and m["ppo/actor_steps"] >= 1
        with torch.no_grad():
            runs[precision] = (ppo.actor(batch.obs), ppo.actor.log_std.exp().expand(batch.size, 15), m)
    (mu_a, s_a, m_a), (mu_b, s_b, m_b) = runs["fp32"], runs["bf16"]
    kl = float(gaussian_kl(mu_a, s_a, mu_b, s_b).mean())
    assert kl < 2e-3, (kl, m_a["ppo/kl"], m_b["ppo/kl"])
    assert m_a["ppo/kl"] > 5 * kl  # the bf16 error is small against what one update does
    assert abs(m_a["ppo/value"] - m_b["ppo/value"]) < 0.05 * abs(m_a["ppo/value"]) + 1e-3


def test_auto_precision_skips_the_probe_on_a_cpu_without_native_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[bool] = []

    def probe(bf16: bool) -> float:
        calls.append(bf16)
        return 1.0 if bf16 else 3.0  # the probe would say bf16

    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.setattr(torch.cpu, name, lambda: False)
    assert not cpu_has_native_bf16()
    assert resolve_precision("auto", probe) is False and calls == []  # emulated bf16: fp32, nothing timed
    assert resolve_precision("bf16") is True  # an explicit setting is obeyed
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert cpu_has_native_bf16() and resolve_precision("auto", probe) is True and calls


def test_precision_rule_and_auto_probe_choice() -> None:
    # the rule itself, where the probe decides (a GPU: no CPU-feature gate)
    assert resolve_precision("fp32") is False and resolve_precision("bf16") is True
    assert resolve_precision("auto", lambda bf16: 1.0 if bf16 else 3.0, device_type="cuda") is True  # 3x faster: bf16
    assert (
        resolve_precision("auto", lambda bf16: 1.0 if bf16 else 1.1, device_type="cuda") is False
    )  # under 1.2x: not worth it
    # a load burst on the first bf16 timing (3 s instead of 1) does not decide: the rounds alternate, best kept
    calls: list[bool] = []

    def bursty(bf16: bool) -> float:
        calls.append(bf16)
        return (3.0 if len(calls) == 1 else 1.0) if bf16 else 2.0

    assert resolve_precision("auto", bursty, device_type="cuda") is True
    assert calls == [True, False] * 3
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16")


def test_explained_variance_hand_computed() -> None:
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])  # Var[R] = 5/3 (unbiased)
    assert explained_variance(r, r) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), r) == pytest.approx(0.0)  # the mean: nothing explained
    v = torch.tensor([1.0, 2.0, 3.0, 5.0])  # R - V = [0, 0, 0, -1]: Var = 0.25 -> 1 - 0.25 / (5/3) = 0.85
    assert explained_variance(v, r) == pytest.approx(0.85)


def test_adaptive_rule_acts_once_per_update_on_the_update_kl() -> None:
    """The lr moves once per update, by the KL the whole update caused (not per mini-batch on a running KL)."""
    ppo, batch = _setup(schedule="adaptive", learning_rate=1e-3, desired_kl=1e6, kl_early_stop=0.0)
    m = ppo.update(batch)  # KL far below desired / 2: one step up, x1.5
    assert m["ppo/learning_rate"] == pytest.approx(1e-3) and ppo.learning_rate == pytest.approx(1.5e-3)
    ppo, batch = _setup(schedule="adaptive", learning_rate=1e-3, desired_kl=1e-12, kl_early_stop=0.0, lr_min=1e-5)
    ppo.update(batch)  # far above 2 x desired: one step down, / 1.5 (not 6 steps down to lr_min)
    assert ppo.learning_rate == pytest.approx(1e-3 / 1.5)


def test_early_stop_freezes_the_actor_but_not_the_critic() -> None:
    ppo, batch = _setup(num_epochs=3, num_minibatches=2, learning_rate=1e-2, desired_kl=1e-9, kl_early_stop=1.0)
    actor0 = [p.detach().clone() for p in ppo.actor_params]
    critic0 = [p.detach().clone() for p in ppo.critic_params]
    m = ppo.update(batch)
    # the first mini-batch sees KL 0 (nothing moved yet) and steps; every later one sees KL > 1e-9 and stops
    assert m["ppo/early_stopped"] == 1.0 and m["ppo/actor_steps"] == 1.0 and m["ppo/minibatch_updates"] == 6.0
    assert any(not torch.equal(a, b) for a, b in zip(actor0, ppo.actor_params, strict=True))
    assert any(not torch.equal(a, b) for a, b in zip(critic0, ppo.critic_params, strict=True))
