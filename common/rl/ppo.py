"""PPO maths of the learner (Schulman et al. 2017; paper Sec. III-D trains actor and critic with PPO on eq. 1).

One function per equation: time-out bootstrap, GAE(gamma, lambda), clipped surrogate, clipped value loss,
diagonal-Gaussian KL and the adaptive-KL learning-rate rule; ``PPO`` runs epochs x mini-batches over a batch with
gradient-norm clipping and a non-finite guard (a NaN/Inf loss or gradient skips the step, parameters unchanged).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
from torch import nn

from common.config import PPOConfig
from common.devices import autocast_device_type, synchronize
from common.rl.networks import Critic, GaussianActor, autocast, gaussian_entropy, resolve_precision, time_best


class NonFiniteError(RuntimeError):
    """Training produced non-finite losses or gradients several updates in a row."""


def timeout_bootstrap(
    rewards: torch.Tensor, timeouts: torch.Tensor, timeout_values: torch.Tensor, gamma: float
) -> torch.Tensor:
    """r_t <- r_t + gamma * V(s_{t+1}^final) * timeout_t: a time-out is not a terminal state of the MDP.

    rewards, timeouts, timeout_values: [T, E]. ``timeout_values`` holds V of the state the episode was cut in
    (only read where ``timeouts`` is set). GAE then treats the step as done, so the bootstrap lives in the reward.
    """
    return rewards + gamma * timeout_values * timeouts.to(rewards.dtype)


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    last_values: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation; returns (advantages, returns), both [T, E].

    delta_t = r_t + gamma * V(s_{t+1}) * (1 - d_t) - V(s_t);  A_t = delta_t + gamma * lam * (1 - d_t) * A_{t+1};
    returns R_t = A_t + V(s_t). rewards, values, dones: [T, E]; last_values: [E] = V(s_T) after the chunk.
    dones are falls OR time-outs; time-outs must have been bootstrapped with ``timeout_bootstrap`` first.
    """
    T = rewards.shape[0]
    not_done = 1.0 - dones.to(rewards.dtype)  # [T, E]
    advantages = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_values)  # [E]
    next_value = last_values
    for t in reversed(range(T)):
        # TD error: r_t + gamma * V(s_{t+1}) - V(s_t), no bootstrap across an episode boundary
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        next_adv = delta + gamma * lam * not_done[t] * next_adv
        advantages[t] = next_adv
        next_value = values[t]
    return advantages, advantages + values


def surrogate_loss(
    log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """L^CLIP = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)], rho = exp(log pi - log pi_behaviour).

    All inputs [N]; returns (loss, fraction of samples whose ratio was clipped).
    """
    ratio = torch.exp(log_probs - old_log_probs)  # [N]
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    loss = -torch.min(unclipped, clipped).mean()
    clip_frac = ((ratio - 1.0).abs() > clip).to(ratio.dtype).mean()
    return loss, clip_frac


def value_loss(values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float) -> torch.Tensor:
    """L^V = E[max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)]; plain E[(V - R)^2] when c <= 0.

    values, old_values, returns: [N]. (No 1/2 factor, as in rsl_rl: value_loss_coef carries the scale.)
    """
    if clip <= 0.0:
        return (values - returns).pow(2).mean()
    clipped = old_values + torch.clamp(values - old_values, -clip, clip)
    return torch.max((values - returns).pow(2), (clipped - returns).pow(2)).mean()


def gaussian_kl(
    mu_old: torch.Tensor, sigma_old: torch.Tensor, mu_new: torch.Tensor, sigma_new: torch.Tensor
) -> torch.Tensor:
    """KL(N_old || N_new) of diagonal Gaussians, summed over action dims: [N, A] -> [N].

    KL = sum_i log(s_new/s_old) + (s_old^2 + (mu_old - mu_new)^2) / (2 s_new^2) - 1/2.
    """
    return (
        torch.log(sigma_new / sigma_old)
        + (sigma_old.pow(2) + (mu_old - mu_new).pow(2)) / (2.0 * sigma_new.pow(2))
        - 0.5
    ).sum(-1)


def adaptive_lr(lr: float, kl: float, desired_kl: float, lr_min: float, lr_max: float, factor: float = 1.5) -> float:
    """rsl_rl's KL rule: kl > 2 kl* -> lr / 1.5 (floored at lr_min); kl < kl*/2 -> lr * 1.5 (capped); else same.

    Applied once per update to the KL the whole update caused (see ``PPO.update``), not per mini-batch."""
    if kl > 2.0 * desired_kl:
        return max(lr_min, lr / factor)
    if 0.0 < kl < 0.5 * desired_kl:
        return min(lr_max, lr * factor)
    return lr


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """EV = 1 - Var[R - V] / Var[R]: 1 = the critic predicts the returns, 0 = no better than their mean."""
    var_r = float(returns.var())
    if not var_r > 0.0:
        return 0.0
    return 1.0 - float((returns - values).var()) / var_r


@dataclass
class PPOBatch:
    """One PPO batch, flattened over (time, env). Observations are already normalised."""

    obs: torch.Tensor  # [N, Do]
    critic_obs: torch.Tensor  # [N, Dc]
    actions: torch.Tensor  # [N, A]
    old_log_probs: torch.Tensor  # [N] behaviour log-probs from the actor that produced the chunk
    old_values: torch.Tensor  # [N] learner critic's values at batch build time
    advantages: torch.Tensor  # [N]
    returns: torch.Tensor  # [N]

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])


class PPO:
    """Epochs x mini-batches of clipped PPO over one batch.

    The actor and the critic have their own Adam and their own gradient-norm clip: the critic's learning rate is
    fixed (``critic_learning_rate``), the actor's follows the adaptive-KL rule once per update on the KL the whole
    update caused, and the actor stops stepping for the rest of an update once that KL passes
    ``kl_early_stop x desired_kl`` (the critic goes on). docs/learner.md says why (a per-mini-batch rule on a
    cumulative KL drove the shared lr to lr_min). Forward and backward passes may run in bf16 autocast
    (``precision``); parameters, Adam state, losses, log-probs and KL stay fp32.
    """

    def __init__(self, actor: GaussianActor, critic: Critic, cfg: PPOConfig, *, seed: int = 0) -> None:
        if cfg.num_minibatches < 1 or cfg.num_epochs < 1:
            raise ValueError("ppo.num_epochs and ppo.num_minibatches must be >= 1")
        self.actor, self.critic, self.cfg = actor, critic, cfg
        # the networks' device (ppo.device, chosen by the learner): batches must live there too; the mini-batch
        # generator stays on the CPU, so a run's permutations (and its checkpoint) do not depend on the device
        self.device = next(actor.parameters()).device
        self.actor_params: list[nn.Parameter] = list(actor.parameters())
        self.critic_params: list[nn.Parameter] = list(critic.parameters())
        self.params = self.actor_params + self.critic_params
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=cfg.learning_rate)
        critic_lr = cfg.critic_learning_rate if cfg.critic_learning_rate > 0.0 else cfg.learning_rate
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=critic_lr)
        self.learning_rate = cfg.learning_rate
        # None until the first update probes the CPU ('auto'); then fixed for the run (and saved with it)
        self.bf16: bool | None = None if cfg.precision == "auto" else resolve_precision(cfg.precision)
        # own generator: the mini-batch permutation must not depend on (or disturb) anyone else's RNG use
        self.generator = torch.Generator().manual_seed(seed)
        self.nonfinite_total = 0
        self.nonfinite_in_row = 0

    def _set_lr(self, lr: float) -> None:
        self.learning_rate = lr
        for group in self.actor_opt.param_groups:
            group["lr"] = lr

    def set_learning_rate(self, lr: float) -> None:
        """Set the actor's lr now (a probe from a checkpoint; the schedule moves it from here)."""
        if not (math.isfinite(lr) and lr > 0.0):
            raise ValueError(f"learning rate must be finite and > 0, got {lr}")
        self._set_lr(float(lr))

    def _skip(self, what: str) -> None:
        """Count a skipped step; raise after ``max_nonfinite_in_row`` in a row."""
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        self.nonfinite_total += 1
        self.nonfinite_in_row += 1
        if self.nonfinite_in_row >= self.cfg.max_nonfinite_in_row:
            raise NonFiniteError(
                f"PPO: {self.nonfinite_in_row} consecutive mini-batch updates had a non-finite {what}; "
                "stopping training (check rewards and observations, lower ppo.learning_rate)"
            )

    def _autocast(self) -> contextlib.AbstractContextManager[object]:
        return autocast(bool(self.bf16), autocast_device_type(self.device))  # oneDNN on a CPU, tensor cores on a GPU

    def _forward(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(action mean [N, A], value [N]) in fp32, the matrix products in bf16 under autocast."""
        with self._autocast():
            mean = self.actor(obs)  # mu(o), product inputs included
            values = self.critic(critic_obs)
        return mean.float(), values.float()

    def probe_precision(self, batch: PPOBatch, reps: int = 3) -> bool:
        """Time forward + backward of one mini-batch in fp32 and in bf16 (no parameter changes); True = bf16."""
        mb = max(1, batch.size // self.cfg.num_minibatches)
        obs, cobs = batch.obs[:mb], batch.critic_obs[:mb]

        def step() -> None:
            mean, values = self._forward(obs, cobs)
            (mean.square().mean() + values.square().mean()).backward()
            synchronize(self.device)

        def run(bf16: bool) -> float:
            saved, self.bf16 = self.bf16, bf16
            try:
                return time_best(step, reps)  # one warm-up pass first (oneDNN's or cuBLAS' kernels)
            finally:
                self.bf16 = saved
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)

        return resolve_precision("auto", run, device_type=autocast_device_type(self.device))

    def update(self, batch: PPOBatch) -> dict[str, float]:
        """Run the PPO epochs on ``batch``; returns mean losses, KL, entropy, lr and guard counters."""
        cfg = self.cfg
        if self.bf16 is None:
            self.bf16 = self.probe_precision(batch)
        adv = batch.advantages
        if cfg.normalize_advantage and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        with torch.no_grad():  # the policy before this update, for the KL that drives the lr schedule
            mu0 = self._forward(batch.obs, batch.critic_obs[:1])[0]
            sigma0 = self.actor.log_std.exp().expand_as(mu0)  # [N, A]
        n = batch.size
        mb = max(1, n // cfg.num_minibatches)
        sums = {
            "surrogate": 0.0,
            "value": 0.0,
            "entropy": 0.0,
            "kl": 0.0,
            "approx_kl_behaviour": 0.0,
            "clip_fraction": 0.0,
            "grad_norm": 0.0,
            "critic_grad_norm": 0.0,
        }
        steps = actor_steps = skipped = 0
        actor_on = True  # False once the update's KL passed the early-stop bound: the critic trains on
        stop_kl = cfg.kl_early_stop * cfg.desired_kl if cfg.kl_early_stop > 0.0 else float("inf")
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(n, generator=self.generator).to(self.device)
            for k in range(cfg.num_minibatches):
                idx = perm[k * mb : (k + 1) * mb] if k < cfg.num_minibatches - 1 else perm[k * mb :]
                if idx.numel() == 0:
                    continue
                mean, values = self._forward(batch.obs[idx], batch.critic_obs[idx])
                std = self.actor.log_std.exp().expand_as(mean)
                dist = torch.distributions.Normal(mean, std)
                log_probs = dist.log_prob(batch.actions[idx]).sum(-1)  # [B]
                entropy = gaussian_entropy(self.actor.log_std).expand(idx.numel()).mean()
                with torch.no_grad():
                    kl = gaussian_kl(mu0[idx], sigma0[idx], mean, std).mean()  # this update's drift so far
                    log_ratio = log_probs - batch.old_log_probs[idx]
                    # k3 estimator of KL(behaviour || current), uses only the behaviour log-probs
                    approx_kl = ((log_ratio.exp() - 1.0) - log_ratio).mean()
                if actor_on and float(kl) > stop_kl:
                    actor_on = False
                surr, clip_frac = surrogate_loss(log_probs, batch.old_log_probs[idx], adv[idx], cfg.clip_ratio)
                v_loss = value_loss(values, batch.old_values[idx], batch.returns[idx], cfg.value_clip)
                loss = cfg.value_loss_coef * v_loss
                if actor_on:
                    loss = loss + surr - cfg.entropy_coef * entropy
                if not torch.isfinite(loss):
                    skipped += 1
                    self._skip("loss")
                    continue
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = (
                    nn.utils.clip_grad_norm_(self.actor_params, cfg.max_grad_norm) if actor_on else torch.zeros(())
                )
                critic_norm = nn.utils.clip_grad_norm_(self.critic_params, cfg.max_grad_norm)
                if not (torch.isfinite(grad_norm) and torch.isfinite(critic_norm)):
                    skipped += 1
                    self._skip("gradient")
                    continue
                if actor_on:
                    self.actor_opt.step()
                    actor_steps += 1
                self.critic_opt.step()
                self.nonfinite_in_row = 0
                steps += 1
                for key, val in (
                    ("surrogate", surr),
                    ("value", v_loss),
                    ("entropy", entropy),
                    ("kl", kl),
                    ("approx_kl_behaviour", approx_kl),
                    ("clip_fraction", clip_frac),
                    ("grad_norm", grad_norm),
                    ("critic_grad_norm", critic_norm),
                ):
                    sums[key] += float(val.detach())
        out = {f"ppo/{k}": v / max(steps, 1) for k, v in sums.items()}
        with torch.no_grad():  # KL(pi_before || pi_after) over the whole batch: what the lr rule controls
            mu1 = self._forward(batch.obs, batch.critic_obs[:1])[0]
            update_kl = float(gaussian_kl(mu0, sigma0, mu1, self.actor.log_std.exp().expand_as(mu1)).mean())
        lr_used = self.learning_rate
        if cfg.schedule == "adaptive" and steps > 0 and math.isfinite(update_kl):
            self._set_lr(adaptive_lr(self.learning_rate, update_kl, cfg.desired_kl, cfg.lr_min, cfg.lr_max))
        out["ppo/kl"] = update_kl
        out["ppo/learning_rate"] = lr_used
        out["ppo/next_learning_rate"] = self.learning_rate
        out["ppo/critic_learning_rate"] = float(self.critic_opt.param_groups[0]["lr"])
        out["ppo/explained_variance"] = explained_variance(batch.old_values, batch.returns)
        out["ppo/actor_steps"] = float(actor_steps)
        out["ppo/early_stopped"] = float(not actor_on)
        out["ppo/bf16"] = float(bool(self.bf16))
        out["ppo/action_std"] = float(self.actor.log_std.detach().exp().mean())
        out["ppo/minibatch_updates"] = float(steps)
        out["ppo/nonfinite_skipped"] = float(skipped)
        out["ppo/nonfinite_skipped_total"] = float(self.nonfinite_total)
        return out

    def state_dict(self) -> dict[str, object]:
        """Optimisers, lr, precision, generator and guard counters as tensors / primitives (weights_only)."""
        return {
            "optimizer": self.actor_opt.state_dict(),
            "critic_optimizer": self.critic_opt.state_dict(),
            "learning_rate": self.learning_rate,
            "bf16": -1 if self.bf16 is None else int(self.bf16),
            "generator": self.generator.get_state(),
            "nonfinite_total": self.nonfinite_total,
            "nonfinite_in_row": self.nonfinite_in_row,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.actor_opt.load_state_dict(state["optimizer"])  # type: ignore[arg-type]
        self.critic_opt.load_state_dict(state["critic_optimizer"])  # type: ignore[arg-type]
        self._set_lr(float(state["learning_rate"]))  # type: ignore[arg-type]
        bf16 = int(state.get("bf16", -1))  # type: ignore[call-overload]
        if self.cfg.precision == "auto" and bf16 >= 0:
            self.bf16 = bool(bf16)  # the run keeps the precision its first update chose
        gen = state["generator"]
        assert isinstance(gen, torch.Tensor)
        self.generator.set_state(gen)
        self.nonfinite_total = int(state["nonfinite_total"])  # type: ignore[call-overload]
        self.nonfinite_in_row = int(state["nonfinite_in_row"])  # type: ignore[call-overload]
