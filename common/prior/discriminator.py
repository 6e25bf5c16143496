"""The least-squares dynamics discriminator D_phi of ADP (paper Sec. III-D) and its reward.

``Discriminator`` is the model a reward replica needs (normaliser + MLP, inference, numpy params);
``DiscriminatorTrainer`` owns its optimiser and implements the loss L_D of eq. (9) (LSGAN + gradient penalty).
The same classes are the AMP baseline's discriminator when fed kinematic-feature windows instead of dynamics
windows: only the input dimension and the normaliser statistics differ.
"""

from __future__ import annotations

import typing
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from common.config import DiscActivation, DiscriminatorConfig
from common.devices import autocast_device_type, resolve_device, synchronize
from common.rl.networks import autocast, resolve_precision, time_best
from common.rl.networks import mlp as _mlp

# discriminator.activation accepts these (a subset of common.rl.networks' table); checked again in ``mlp``, as
# the activation of published weights arrives on the wire
ACTIVATIONS: tuple[str, ...] = typing.get_args(DiscActivation)


def adp_reward(d: np.ndarray, c_d: float) -> np.ndarray:
    """ADP reward, paper eq. (10): r^D = c_D * max(0, 1 - 1/4 (D(Xi_pi) - 1)^2)."""
    d = np.asarray(d, dtype=np.float64)
    return (c_d * np.maximum(0.0, 1.0 - 0.25 * (d - 1.0) ** 2)).astype(np.float32)


def lsgan_terms(d_ref: torch.Tensor, d_pi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two classification terms of L_D: 1/2 E_ref[(D - 1)^2] and 1/2 E_pi[(D + 1)^2]."""
    return 0.5 * (d_ref - 1.0).pow(2).mean(), 0.5 * (d_pi + 1.0).pow(2).mean()


def gradient_penalty(net: nn.Module, x_ref: torch.Tensor) -> torch.Tensor:
    """E_ref[||grad_Xi D(Xi_ref)||^2], the gradient taken w.r.t. the *normalised* input the MLP sees.

    ``x_ref`` is the normalised (and masked) reference batch [B, n]; the graph is kept so the penalty can be
    back-propagated into phi (double backward).
    """
    with torch.enable_grad():  # also valid when called for metrics under no_grad
        x = x_ref.detach().requires_grad_(True)  # [B, n]
        d = net(x).squeeze(-1)  # [B]
        (grad,) = torch.autograd.grad(d.sum(), x, create_graph=True)  # rows independent: d(sum)/dx_b = dD_b/dx_b
        return grad.pow(2).sum(dim=-1).mean()


def mlp(in_dim: int, hidden: tuple[int, ...], activation: str) -> nn.Sequential:
    """D_phi body: common.rl.networks.mlp with a scalar linear head (no output squashing: the LSGAN targets are +-1).

    PyTorch's default Linear init, as the actor/critic hidden layers (D has no re-initialised last layer).
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"discriminator.activation: unknown '{activation}' (known: {sorted(ACTIVATIONS)})")
    return _mlp(in_dim, hidden, 1, activation)


class Discriminator(nn.Module):
    """Normaliser (dataset statistics, per flattened window dim) -> feature mask -> MLP -> D in R.

    Input: raw flattened windows vec(Xi) [B, K*F] (or [B, K, F], flattened here).
    """

    mean: torch.Tensor  # [K*F] buffers, registered in __init__
    std: torch.Tensor
    keep: torch.Tensor  # [n] indices of the kept window dims

    def __init__(
        self,
        mean: np.ndarray,
        std: np.ndarray,
        *,
        hidden: tuple[int, ...],
        activation: str = "elu",
        mask: np.ndarray | None = None,
        std_floor: float = 1e-2,
        input_clip: float = 10.0,
    ) -> None:
        super().__init__()
        mean = np.asarray(mean, dtype=np.float32).reshape(-1)
        std = np.asarray(std, dtype=np.float32).reshape(-1)
        if mean.shape != std.shape:
            raise ValueError(f"normaliser: mean shape {mean.shape} != std shape {std.shape}")
        keep = np.ones(mean.shape[0], dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        if keep.shape != mean.shape:
            raise ValueError(f"feature mask: shape {keep.shape} != window dim {mean.shape}")
        if not keep.any():
            raise ValueError("feature mask: keeps no feature")
        self.window_dim = int(mean.shape[0])
        self.activation = activation
        self.input_clip = float(input_clip)
        # A feature that is (near) constant in the reference would otherwise blow policy inputs up by 1/std.
        self.register_buffer("mean", torch.from_numpy(mean))
        self.register_buffer("std", torch.from_numpy(np.maximum(std, np.float32(std_floor))))
        self.register_buffer("keep", torch.from_numpy(np.flatnonzero(keep).astype(np.int64)))
        self.net = mlp(int(keep.sum()), tuple(hidden), activation)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """Raw windows [B, K*F] -> the normalised, masked, clipped input Xi_bar [B, n] that D_phi sees."""
        x = x.reshape(x.shape[0], -1)
        if x.shape[1] != self.window_dim:
            raise ValueError(f"windows: expected {self.window_dim} values per window, got {x.shape[1]}")
        z = (x - self.mean) / self.std  # [B, K*F]
        z = z.index_select(1, self.keep)  # [B, n]
        if self.input_clip > 0:
            z = z.clamp(-self.input_clip, self.input_clip)
        return z

    bf16 = False  # the MLP in bf16 autocast (set by the owner from its precision option; outputs are fp32)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """D_phi(Xi) for raw windows [B, K*F] -> [B]."""
        z = self.normalise(x)
        with autocast(self.bf16, autocast_device_type(z.device)):
            d = self.net(z)
        return d.float().squeeze(-1)

    @property
    def device(self) -> torch.device:
        """Where D's parameters and buffers are (``discriminator.device``)."""
        return self.mean.device

    @torch.no_grad()
    def score(self, windows: np.ndarray) -> np.ndarray:
        """D values [B] (float32, on the CPU) for a numpy batch of raw windows (moved to D's device)."""
        x = torch.as_tensor(np.asarray(windows, dtype=np.float32)).to(self.device)
        return self(x).cpu().numpy().astype(np.float32)

    def reward(self, windows: np.ndarray, c_d: float) -> np.ndarray:
        """r^D [B] for raw windows (paper eq. 10)."""
        return adp_reward(self.score(windows), c_d)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Weights ('net.*') and normaliser ('mean', 'std', 'keep_mask' as 0/1) as float32 arrays (no pickle)."""
        out = {f"net.{k}": v.detach().cpu().numpy().astype(np.float32) for k, v in self.net.state_dict().items()}
        keep_mask = np.zeros(self.window_dim, dtype=np.float32)
        keep_mask[self.keep.cpu().numpy()] = 1.0
        out.update(mean=self.mean.cpu().numpy().copy(), std=self.std.cpu().numpy().copy(), keep_mask=keep_mask)
        return out

    @classmethod
    def from_numpy(
        cls, params: Mapping[str, np.ndarray], *, activation: str = "elu", input_clip: float = 10.0
    ) -> Discriminator:
        """Rebuild from ``to_numpy`` output; hidden sizes are read off the weight shapes."""
        for name in ("mean", "std", "keep_mask"):
            if name not in params:
                raise ValueError(f"discriminator params: missing '{name}'")
        names = sorted(
            (k for k in params if k.startswith("net.") and k.endswith(".weight")), key=lambda k: int(k.split(".")[1])
        )
        if not names:
            raise ValueError("discriminator params: no 'net.<i>.weight' layers")
        hidden = tuple(int(params[k].shape[0]) for k in names[:-1])
        keep = np.asarray(params["keep_mask"]) > 0.5
        # std_floor=0: the published std is already floored by the trainer.
        disc = cls(
            params["mean"],
            params["std"],
            hidden=hidden,
            activation=activation,
            mask=keep,
            std_floor=0.0,
            input_clip=input_clip,
        )
        state = {
            k[len("net.") :]: torch.from_numpy(np.asarray(v, dtype=np.float32).copy())
            for k, v in params.items()
            if k.startswith("net.")
        }
        try:
            disc.net.load_state_dict(state)
        except RuntimeError as e:  # wrong or missing layer shapes
            raise ValueError(f"discriminator params: {e}") from e
        return disc


def separation_auc(d_ref: torch.Tensor, d_pi: torch.Tensor) -> float:
    """ROC AUC of D telling reference from policy windows: P(D(ref) > D(pi)) + 1/2 P(D(ref) = D(pi)).

    0.5: D cannot tell them apart; 1: every reference window scores above every policy window."""
    if d_ref.numel() == 0 or d_pi.numel() == 0:
        return float("nan")
    diff = d_ref.reshape(-1, 1) - d_pi.reshape(1, -1)  # [B, B']
    return float((diff > 0).float().mean() + 0.5 * (diff == 0).float().mean())


class DiscriminatorTrainer:
    """D_phi with its own Adam optimiser; ``loss``/``update`` implement L_D, ``reward`` the ADP reward."""

    def __init__(
        self,
        cfg: DiscriminatorConfig,
        mean: np.ndarray,
        std: np.ndarray,
        *,
        mask: np.ndarray | None = None,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        self.cfg = cfg
        # discriminator.device unless given: D, its Adam state and every batch live there
        self.device = torch.device(device) if device is not None else resolve_device(cfg.device, "discriminator.device")
        torch.manual_seed(seed)  # deterministic initial phi for a given seed (drawn on the CPU: any device)
        self.disc = Discriminator(
            mean,
            std,
            hidden=tuple(cfg.hidden),
            activation=cfg.activation,
            mask=mask,
            std_floor=cfg.std_floor,
            input_clip=cfg.input_clip,
        ).to(self.device)
        # AMP practice: a light L2 on the trunk and a strong one on the output layer (logit regularisation), so D
        # cannot saturate its outputs on the easily told apart windows of an early policy
        params = list(self.disc.net.parameters())
        head = list(self.disc.net[-1].parameters())
        head_ids = {id(p) for p in head}
        trunk = [p for p in params if id(p) not in head_ids]
        self.optimizer = torch.optim.Adam(
            [
                {"params": trunk, "weight_decay": cfg.weight_decay},
                {"params": head, "weight_decay": cfg.head_weight_decay},
            ],
            lr=cfg.lr,
        )
        self.noise_generator = torch.Generator().manual_seed(seed + 1)
        self.updates = 0
        # 'pooled': running count / mean / M2 (float64) of every raw window D trains on, both sides (Welford)
        self.pooled = cfg.normaliser == "pooled"
        self.norm_count = 0.0
        self.norm_mean = np.zeros(self.disc.window_dim)
        self.norm_m2 = np.zeros(self.disc.window_dim)
        # bf16 autocast for the forward passes and the gradient penalty's double backward (AMX: ~10x here),
        # decided once by a timing probe under 'auto'; parameters, Adam state and the loss stay fp32
        self.bf16 = resolve_precision(
            cfg.precision,
            self._probe if cfg.precision == "auto" else None,
            device_type=autocast_device_type(self.device),
        )
        self.disc.bf16 = self.bf16

    def _probe(self, bf16: bool) -> float:
        """Seconds of one L_D forward + backward (with the gradient penalty) at the configured batch size."""
        n = int(self.disc.keep.numel())
        x = torch.randn(2 * max(1, self.cfg.batch_size), n, generator=torch.Generator().manual_seed(0)).to(self.device)

        def step() -> None:
            with autocast(bf16, autocast_device_type(self.device)):
                d = self.disc.net(x).float().square().mean() + gradient_penalty(self.disc.net, x).float()
            d.backward()
            self.optimizer.zero_grad(set_to_none=True)
            synchronize(self.device)

        return time_best(step)

    def loss(
        self, ref: torch.Tensor | np.ndarray, policy: torch.Tensor | np.ndarray
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """L_D (paper eq. 9) on raw reference [B, K*F] and policy [B', K*F] windows, with its metrics."""
        dev = self.device
        x_ref = self.disc.normalise(torch.as_tensor(np.asarray(ref, dtype=np.float32)).to(dev))  # [B, n]
        x_pi = self.disc.normalise(torch.as_tensor(np.asarray(policy, dtype=np.float32)).to(dev))  # [B', n]
        if self.cfg.input_noise > 0.0 and self.disc.training:  # instance noise (normalised units), training only
            # drawn on the CPU generator, then moved: the same noise (and run) on every device
            x_ref = x_ref + self.cfg.input_noise * torch.randn(x_ref.shape, generator=self.noise_generator).to(dev)
            x_pi = x_pi + self.cfg.input_noise * torch.randn(x_pi.shape, generator=self.noise_generator).to(dev)
        with autocast(self.bf16, autocast_device_type(dev)):
            d_ref = self.disc.net(x_ref).float().squeeze(-1)  # [B]
            d_pi = self.disc.net(x_pi).float().squeeze(-1)  # [B']
            gp = gradient_penalty(self.disc.net, x_ref).float()
        loss_ref, loss_pi = lsgan_terms(d_ref, d_pi)
        total = loss_ref + loss_pi + self.cfg.lambda_gp * gp  # L_D = 1/2 E(D-1)^2 + 1/2 E(D+1)^2 + lambda E||grad||^2
        with torch.no_grad():
            acc = 0.5 * ((d_ref > 0).float().mean() + (d_pi < 0).float().mean())
            r_pi = adp_reward(d_pi.detach().cpu().numpy(), self.cfg.reward_scale)
            r_ref = adp_reward(d_ref.detach().cpu().numpy(), self.cfg.reward_scale)
        metrics = {
            "disc/loss": float(total.detach()),
            "disc/loss_ref": float(loss_ref.detach()),
            "disc/loss_policy": float(loss_pi.detach()),
            "disc/grad_penalty": float(gp.detach()),
            "disc/loss_gp": float(self.cfg.lambda_gp * gp.detach()),
            "disc/d_ref_mean": float(d_ref.detach().mean()),
            "disc/d_policy_mean": float(d_pi.detach().mean()),
            "disc/accuracy": float(acc),
            "disc/auc": separation_auc(d_ref.detach(), d_pi.detach()),
            "disc/bf16": float(self.bf16),
            "disc/reward_policy_mean": float(r_pi.mean()),
            "disc/reward_ref_mean": float(r_ref.mean()),
        }
        return total, metrics

    def observe_normaliser(self, windows: np.ndarray) -> None:
        """Fold raw windows [B, K*F] into the pooled statistics (Chan et al.'s parallel merge) and set D's
        normaliser buffers to them: mean, and std = sqrt(M2 / n) floored at ``std_floor``. Non-finite rows
        are left out."""
        x = np.asarray(windows, dtype=np.float64).reshape(len(windows), -1)
        x = x[np.all(np.isfinite(x), axis=1)]
        if len(x) == 0:
            return
        nb, mb = float(len(x)), x.mean(axis=0)
        m2b = np.sum(np.square(x - mb), axis=0)
        n = self.norm_count + nb
        delta = mb - self.norm_mean
        self.norm_mean = self.norm_mean + delta * (nb / n)
        self.norm_m2 = self.norm_m2 + m2b + np.square(delta) * (self.norm_count * nb / n)
        self.norm_count = n
        std = np.maximum(np.sqrt(self.norm_m2 / n), self.cfg.std_floor)
        with torch.no_grad():
            self.disc.mean.copy_(torch.as_tensor(self.norm_mean, dtype=torch.float32))
            self.disc.std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def update(self, ref: torch.Tensor | np.ndarray, policy: torch.Tensor | np.ndarray) -> dict[str, float]:
        """One optimiser step on L_D; a non-finite loss or gradient skips the step (parameters unchanged).
        With the pooled normaliser both batches join its statistics first."""
        self.disc.train()
        if self.pooled:
            self.observe_normaliser(np.concatenate([np.asarray(ref), np.asarray(policy)]))
        total, metrics = self.loss(ref, policy)
        self.optimizer.zero_grad(set_to_none=True)
        if not torch.isfinite(total):
            metrics["disc/skipped_nonfinite"] = 1.0
            return metrics
        total.backward()
        max_norm = self.cfg.max_grad_norm if self.cfg.max_grad_norm > 0 else float("inf")  # inf: measure only
        norm = torch.nn.utils.clip_grad_norm_(self.disc.parameters(), max_norm)
        if not torch.isfinite(norm):
            self.optimizer.zero_grad(set_to_none=True)
            metrics["disc/skipped_nonfinite"] = 1.0
            return metrics
        self.optimizer.step()
        self.updates += 1
        metrics["disc/grad_norm"] = float(norm)
        metrics["disc/skipped_nonfinite"] = 0.0
        return metrics

    def score(self, windows: np.ndarray) -> np.ndarray:
        """D values [B] for raw windows."""
        self.disc.eval()
        return self.disc.score(windows)

    def reward(self, windows: np.ndarray) -> np.ndarray:
        """r^D [B] = c_D max(0, 1 - (D - 1)^2 / 4) for raw windows, c_D from config."""
        return adp_reward(self.score(windows), self.cfg.reward_scale)

    def state_dict(self) -> dict[str, Any]:
        """Model, optimiser, update count and the pooled normaliser's statistics, for a ``torch.save`` checkpoint
        (load with weights_only=True)."""
        return {
            "disc": self.disc.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "normaliser": {
                "count": self.norm_count,
                "mean": torch.from_numpy(self.norm_mean.copy()),
                "m2": torch.from_numpy(self.norm_m2.copy()),
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from ``state_dict`` output. A checkpoint without pooled statistics (older, or of a reference
        normaliser) keeps its stored normaliser buffers; pooling then starts afresh from the next batches."""
        self.disc.load_state_dict(state["disc"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        norm = state.get("normaliser")
        if norm is not None and int(norm["mean"].numel()) == self.disc.window_dim:
            self.norm_count = float(norm["count"])
            self.norm_mean = norm["mean"].double().numpy().copy()
            self.norm_m2 = norm["m2"].double().numpy().copy()
