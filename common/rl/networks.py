"""Asymmetric actor-critic networks and the running observation normaliser (paper Sec. III-A).

The actor is a diagonal-Gaussian MLP on the proprioceptive observation; the critic is an MLP on the privileged
critic observation (it also sees base linear velocity). ``RunningMeanStd`` is pure numpy so the learner can
publish its statistics with the weights and actors normalise exactly as the learner does.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from common.config import PRECISIONS


def cpu_has_native_bf16() -> bool:
    """Whether this CPU runs bf16 matmuls natively (AVX512-BF16 or AMX tiles). Without either, oneDNN emulates
    bf16 and autocast is several times *slower* than fp32 (4x for D's forward on a 2-core AVX2 EPYC), so there is
    nothing to probe. True where this torch build cannot tell (the probe then decides)."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if any(c is None for c in checks):
        return True
    return any(bool(c()) for c in checks if c is not None)


def resolve_precision(
    precision: str, probe: Callable[[bool], float] | None = None, rounds: int = 3, device_type: str = "cpu"
) -> bool:
    """True when a role should run its networks in bf16 autocast: 'bf16' yes, 'fp32' no, 'auto' when
    ``probe(bf16)`` (seconds of a representative step) says bf16 is at least 1.2x faster on this device.

    The two are timed in ``rounds`` alternating rounds and each keeps its best: a burst of load from a process
    starting beside it (an actor building its envs) lands on one round of one precision, not on the decision.
    With one block each, a bench run's learner once chose fp32 that way and ran at 0.73x (bench_e2e).
    On a CPU without native bf16 (``cpu_has_native_bf16``) 'auto' is fp32 without a probe: emulated bf16 made the
    discriminator trainer's probe (gradient penalty, double backward) take 100 s at every start on such a machine,
    while its reward replicas answered nothing."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: '{precision}' is not one of {list(PRECISIONS)}")
    if precision != "auto":
        return precision == "bf16"
    if probe is None or (device_type == "cpu" and not cpu_has_native_bf16()):
        return False
    best = {True: float("inf"), False: float("inf")}
    for _ in range(max(1, rounds)):
        for bf16 in (True, False):
            best[bf16] = min(best[bf16], probe(bf16))
    return best[True] * 1.2 < best[False]


def autocast(bf16: bool, device_type: str = "cpu") -> contextlib.AbstractContextManager[object]:
    """bf16 autocast when ``bf16`` (oneDNN / AMX on a CPU, tensor cores on a GPU: ``device_type`` 'cpu' or
    'cuda'), else nothing: matmuls in bf16, parameters fp32."""
    return torch.autocast(device_type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def time_best(fn: Callable[[], object], reps: int = 3) -> float:
    """Best-of-``reps`` wall seconds of ``fn()`` after one warm-up call (oneDNN builds its kernels on first use)."""
    fn()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "elu": nn.ELU,
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "selu": nn.SELU,
    "silu": nn.SiLU,
}
ACTIVATIONS: tuple[str, ...] = tuple(_ACTIVATIONS)  # = the config's PolicyActivation (tests/test_config.py)


def param_spec(module: nn.Module, prefix: str = "") -> dict[str, tuple[tuple[int, ...], str]]:
    """``{prefix + name: (shape, dtype)}`` of a module's state dict as the wire carries it (float32 numpy): what
    ``messages.check_params`` compares published weights against before anything is loaded."""
    return {f"{prefix}{k}": (tuple(int(d) for d in v.shape), "float32") for k, v in module.state_dict().items()}


def fixed_params(module: nn.Module) -> dict[str, np.ndarray]:
    """The persistent buffers of a module's state dict as float32 numpy (``GaussianActor.input_products``): part
    of the published weights, but not learned, so published weights must carry exactly these values."""
    names = {n for n, _ in module.named_buffers()}
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in module.state_dict().items() if k in names}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str) -> nn.Sequential:
    """A plain MLP: Linear-act-...-Linear (no activation on the output)."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation '{activation}' is not one of {sorted(_ACTIVATIONS)}")
    layers: list[nn.Module] = []
    last = in_dim
    for h in hidden:
        layers += [nn.Linear(last, int(h)), _ACTIVATIONS[activation]()]
        last = int(h)
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


class GaussianActor(nn.Module):
    """pi(a|o) = N(mu_theta(o), diag(sigma^2)) with a state-independent learned log-std per action.

    ``products`` [(i, j), ...] appends the products o_i * o_j of normalised inputs to the MLP's input
    (``observations.actor_products``: the yaw-rate command times the gait clock). Their first-layer weights start
    at 0, so the policy starts as the same function as without them, and the pairs travel in the state dict
    (buffer ``input_products``), so every loader rebuilds the same net from the weights alone (``actor_dims``).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        activation: str,
        init_log_std: float,
        products: Sequence[tuple[int, int]] = (),
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.products = tuple((int(i), int(j)) for i, j in products)
        if any(not (0 <= k < obs_dim) for pair in self.products for k in pair):
            raise ValueError(f"actor input products {self.products}: indices must lie in [0, {obs_dim})")
        self.mean_net = mlp(obs_dim + len(self.products), hidden, action_dim, activation)
        # a small last layer keeps the initial mean near the default pose, so early exploration comes from sigma
        last = self.mean_net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.uniform_(last.weight, -0.01, 0.01)
        nn.init.zeros_(last.bias)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))
        if self.products:
            with torch.no_grad():
                first_linear(self.mean_net).weight[:, obs_dim:] = 0.0
            # float32 like every published parameter (exact for indices below 2^24)
            self.register_buffer("input_products", torch.tensor(self.products, dtype=torch.float32))
            self.register_buffer("_pi", torch.tensor([i for i, _ in self.products]), persistent=False)
            self.register_buffer("_pj", torch.tensor([j for _, j in self.products]), persistent=False)

    input_products: torch.Tensor  # [P, 2] buffers, registered only with products
    _pi: torch.Tensor
    _pj: torch.Tensor

    def net_input(self, obs: torch.Tensor) -> torch.Tensor:
        """[N, Do] -> [N, Do + P]: the normalised observation, then o_i * o_j for each product pair."""
        if not self.products:
            return obs
        return torch.cat([obs, obs[..., self._pi] * obs[..., self._pj]], dim=-1)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """The action distribution for normalised observations ``obs`` [N, Do]."""
        mean = self.mean_net(self.net_input(obs))  # [N, A]
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action (the mean) [N, A]; what deployment and evaluation use."""
        out: torch.Tensor = self.mean_net(self.net_input(obs))
        return out

    def numpy_params(self) -> dict[str, np.ndarray]:
        """Parameters as float32 numpy arrays keyed by their state-dict name (the published weight format)."""
        return {k: v.detach().cpu().numpy().astype(np.float32, copy=True) for k, v in self.state_dict().items()}

    def load_numpy_params(self, params: Mapping[str, np.ndarray]) -> None:
        """Load ``numpy_params`` output; a missing, extra or mis-shaped entry raises naming the parameter."""
        own = self.state_dict()
        missing = sorted(set(own) - set(params))
        extra = sorted(set(params) - set(own))
        if missing or extra:
            raise ValueError(f"actor params: missing {missing}, unexpected {extra}")
        for k, v in own.items():
            if tuple(np.shape(params[k])) != tuple(v.shape):
                raise ValueError(f"actor param '{k}': shape {np.shape(params[k])} != expected {tuple(v.shape)}")
        if "input_products" in own and not np.array_equal(np.asarray(params["input_products"]), own["input_products"]):
            raise ValueError(f"actor param 'input_products': other product inputs than this net's {self.products}")
        self.load_state_dict({k: torch.as_tensor(np.asarray(params[k], dtype=np.float32)) for k in own})


class Critic(nn.Module):
    """V_psi(s) on the privileged critic observation [N, Dc] -> [N]."""

    def __init__(self, critic_obs_dim: int, hidden: Sequence[int], activation: str) -> None:
        super().__init__()
        self.critic_obs_dim = critic_obs_dim
        self.value_net = mlp(critic_obs_dim, hidden, 1, activation)

    def forward(self, critic_obs: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.value_net(critic_obs).squeeze(-1)
        return out


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian: H = sum_i (log sigma_i + 0.5 * (1 + ln 2 pi))."""
    return (log_std + 0.5 * (1.0 + math.log(2.0 * math.pi))).sum(-1)


# Smallest divisor of the normaliser (rsl_rl's EmpiricalNormalization uses the same 1e-2): a feature whose
# running std is below it is only centred, not blown up. Not configurable: actor and learner must agree.
STD_FLOOR = 1e-2


class RunningMeanStd:
    """Running mean and variance over a stream of batches (Chan et al.'s parallel update), in float64.

    ``normalize`` computes clip((x - mean) / std, -clip, clip) with std = max(sqrt(var + eps), STD_FLOOR). The
    state is three numpy arrays so it can be published on the wire and stored in a checkpoint as tensors.
    """

    def __init__(self, dim: int, *, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.dim = dim
        self.clip = float(clip)
        self.eps = float(eps)
        self.mean = np.zeros(dim, dtype=np.float64)
        self.var = np.ones(dim, dtype=np.float64)
        self.count = 0.0
        # columns whose statistics are known in advance (``pin``): index [P], mean [P], var [P]
        self.pinned: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def pin(self, index: np.ndarray, mean: np.ndarray, var: np.ndarray) -> None:
        """Fix the statistics of the columns ``index`` [P] to ``mean`` / ``var`` [P]: ``update`` leaves them there
        (common/env/obs_stats.py). They are part of ``state()``, so whoever normalises with it needs no pins."""
        idx = np.asarray(index, dtype=np.int64).reshape(-1)
        m = np.asarray(mean, dtype=np.float64).reshape(-1)
        v = np.asarray(var, dtype=np.float64).reshape(-1)
        if not (idx.shape == m.shape == v.shape):
            raise ValueError(f"obs_norm.pin: index {idx.shape}, mean {m.shape} and var {v.shape} must match")
        if idx.size and (idx.min() < 0 or idx.max() >= self.dim or np.unique(idx).size != idx.size):
            raise ValueError(f"obs_norm.pin: indices must be distinct and in [0, {self.dim})")
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(v)) and np.all(v >= 0.0)):
            raise ValueError("obs_norm.pin: mean and var must be finite, var >= 0")
        self.pinned = (idx, m, v)
        self._apply_pins()

    def _apply_pins(self) -> None:
        if self.pinned is not None:
            idx, m, v = self.pinned
            self.mean[idx], self.var[idx] = m, v

    def update(self, x: np.ndarray) -> None:
        """Fold in a batch ``x`` [N, D] (any leading shape is flattened); pinned columns keep their statistics."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        n = x.shape[0]
        if n == 0:
            return
        b_mean = x.mean(axis=0)
        b_var = x.var(axis=0)
        if self.count == 0.0:
            self.mean, self.var, self.count = b_mean, b_var, float(n)
            self._apply_pins()
            return
        total = self.count + n
        delta = b_mean - self.mean
        # M2 = M2_a + M2_b + delta^2 * n_a * n_b / (n_a + n_b)
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total
        self._apply_pins()

    def std(self) -> np.ndarray:
        """The divisor of every normalise path, float64 [D]: max(sqrt(var + eps), STD_FLOOR).

        The floor matters for inputs that were constant so far (a push-state critic input that is exactly 0 in
        the first update): with sqrt(eps) = 1e-4 the first real values would sit on the clip for many updates.
        Anything that normalises with these statistics (the actor's cached sampler too) must divide by this.
        """
        return np.maximum(np.sqrt(self.var + self.eps), STD_FLOOR)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Normalised float32 copy of ``x`` [..., D]."""
        y = (np.asarray(x, dtype=np.float64) - self.mean) / self.std()
        return np.clip(y, -self.clip, self.clip).astype(np.float32)

    def normalize_torch(self, x: torch.Tensor) -> torch.Tensor:
        """The same normalisation on a float32 tensor (stats cast to float32 once)."""
        mean = torch.as_tensor(self.mean, dtype=torch.float32, device=x.device)
        std = torch.as_tensor(self.std(), dtype=torch.float32, device=x.device)
        return ((x - mean) / std).clamp(-self.clip, self.clip)

    def state(self) -> dict[str, Any]:
        """Publishable state, the wire's ``obs_norm``: mean [D] float64, var [D] float64, count (float).

        clip and eps are not part of it: both sides take them from config (ppo.obs_clip) and the default eps.
        """
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": float(self.count)}

    @classmethod
    def from_state(cls, state: Mapping[str, Any], *, clip: float = 10.0, eps: float = 1e-8) -> RunningMeanStd:
        """Rebuild from ``state()`` output (numpy arrays or tensors); a bad field raises naming it."""
        for key in ("mean", "var", "count"):
            if key not in state:
                raise ValueError(f"obs_norm: missing field '{key}'")
        mean = np.asarray(state["mean"], dtype=np.float64).reshape(-1)
        var = np.asarray(state["var"], dtype=np.float64).reshape(-1)
        if mean.shape != var.shape:
            raise ValueError(f"obs_norm.var: shape {var.shape} != mean shape {mean.shape}")
        if not np.all(np.isfinite(mean)):
            raise ValueError("obs_norm.mean: non-finite values")
        if not (np.all(np.isfinite(var)) and np.all(var >= 0.0)):
            raise ValueError("obs_norm.var: must be finite and >= 0")
        out = cls(mean.shape[0], clip=clip, eps=eps)
        out.mean, out.var = mean.copy(), var.copy()
        out.count = float(np.asarray(state["count"]).reshape(-1)[0])
        return out

    def copy(self) -> RunningMeanStd:
        out = RunningMeanStd.from_state(self.state(), clip=self.clip, eps=self.eps)
        if self.pinned is not None:
            idx, m, v = self.pinned
            out.pinned = (idx.copy(), m.copy(), v.copy())
        return out

    def torch_state(self) -> dict[str, Any]:
        """Checkpoint form: tensors and floats only (torch.load(weights_only=True) can read it)."""
        return {
            "mean": torch.from_numpy(self.mean.copy()),
            "var": torch.from_numpy(self.var.copy()),
            "count": float(self.count),
            "clip": self.clip,
            "eps": self.eps,
        }

    @classmethod
    def from_torch_state(cls, state: Mapping[str, Any]) -> RunningMeanStd:
        return cls.from_state(
            {"mean": state["mean"].numpy(), "var": state["var"].numpy(), "count": state["count"]},
            clip=float(state["clip"]),
            eps=float(state["eps"]),
        )


def actor_dims(params: Mapping[str, Any]) -> tuple[int, int, tuple[tuple[int, int], ...]]:
    """(obs_dim, action_dim, products) of a ``GaussianActor`` from its state dict or numpy params: the first
    layer takes obs_dim + P inputs, P the rows of ``input_products`` (absent: none)."""
    if "mean_net.0.weight" not in params or "log_std" not in params:
        raise ValueError("actor params: need 'mean_net.0.weight' and 'log_std'")
    raw = params.get("input_products")
    pairs = np.zeros((0, 2)) if raw is None else np.asarray(raw.cpu() if hasattr(raw, "cpu") else raw, np.float64)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or not np.all(np.isfinite(pairs)) or np.any(pairs != np.round(pairs)):
        raise ValueError(f"actor params: 'input_products' must be [P, 2] integers, got shape {pairs.shape}")
    products = tuple((int(i), int(j)) for i, j in pairs)
    width = int(np.shape(params["mean_net.0.weight"])[1])
    return width - len(products), int(np.shape(params["log_std"])[0]), products


def first_linear(net: nn.Module) -> nn.Linear:
    """The input layer of an ``mlp`` (its first child); TypeError if it is not a Linear."""
    first = next(iter(net.children()))
    if not isinstance(first, nn.Linear):
        raise TypeError(f"expected a Linear first layer, got {type(first).__name__}")
    return first


@torch.no_grad()
def refit_first_layer(
    layer: nn.Linear, old: RunningMeanStd, new: RunningMeanStd, products: Sequence[tuple[int, int]] = ()
) -> None:
    """Re-express ``layer``, trained on inputs normalised by ``old``, for inputs normalised by ``new``, so that the
    network is the same function of the raw input wherever neither normalisation clips (in place):

        y_old = (x - m) / s = (s' / s) y_new + (m' - m) / s   =>   W' = W diag(s' / s),   b' = b + W (m' - m) / s

    An input that never varied (old std at the floor: var + eps <= STD_FLOOR^2) has only ever been its mean, so
    the old layer says nothing of other values and its weights are still those of the init: they are kept
    (scale 1), and the bias keeps the output at x = m: b' = b + W (m' - m) / s'. Scaling them by s' / s instead
    would multiply random weights by up to s' / 1e-2. A product input y_i y_j (``products``, after the D plain
    columns) expands exactly into a product, two plain and a constant term.

    Used when a checkpoint of running statistics resumes with pinned ones (``LearnerCore.load_state_dict``)."""
    s_old, s_new = old.std(), new.std()
    never = old.var + old.eps <= STD_FLOOR**2  # [D] constant so far
    ratio = np.where(never, 1.0, s_new / s_old)  # a
    offset = (new.mean - old.mean) / np.where(never, s_new, s_old)  # c: y_old = a y_new + c
    dev, dt = layer.weight.device, layer.weight.dtype
    D = old.dim
    W = layer.weight.detach().clone()
    a = torch.as_tensor(ratio, dtype=dt, device=dev)
    c = torch.as_tensor(offset, dtype=dt, device=dev)
    layer.bias.add_(W[:, :D] @ c)  # with the old W
    layer.weight[:, :D].mul_(a)
    # product inputs y_i y_j = a_i a_j y'_i y'_j + a_i c_j y'_i + a_j c_i y'_j + c_i c_j (GaussianActor products)
    for k, (i, j) in enumerate(products):
        w = W[:, D + k]
        layer.weight[:, D + k] = w * a[i] * a[j]
        layer.weight[:, i] += w * a[i] * c[j]
        layer.weight[:, j] += w * a[j] * c[i]
        layer.bias.add_(w * c[i] * c[j])


class ActorPolicy:
    """What an actor runs: the published weights + obs normaliser -> sampled actions and behaviour log-probs.

    Normalisation goes through ``RunningMeanStd.normalize_torch``, the same code the learner uses, so the
    behaviour log-probs the actor sends match the learner's evaluation of the same version bit for bit.
    """

    def __init__(self, actor: GaussianActor, obs_norm: RunningMeanStd, version: int, incarnation: str = "") -> None:
        self.actor, self.obs_norm, self.version = actor, obs_norm, version
        self.incarnation = incarnation  # of the learner process that published these weights ('' = unknown)

    @classmethod
    def from_weights(
        cls, weights: Mapping[str, Any], *, hidden: Sequence[int], activation: str, obs_clip: float
    ) -> ActorPolicy:
        """Build from a ``policy_weights`` body (``LearnerCore.export_weights``); dims come from the params."""
        params = weights["params"]
        obs_dim, action_dim, products = actor_dims(params)
        actor = GaussianActor(obs_dim, action_dim, hidden, activation, 0.0, products)
        actor.load_numpy_params(params)
        norm = RunningMeanStd.from_state(weights["obs_norm"], clip=obs_clip)
        if norm.dim != obs_dim:
            raise ValueError(f"obs_norm.mean: size {norm.dim} != actor obs size {obs_dim}")
        return cls(actor, norm, int(weights["version"]), str(weights.get("incarnation") or ""))

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Sample a ~ pi(.|o) for raw obs [E, Do]; returns (actions [E, A], log_probs [E]) as float32."""
        o = self.obs_norm.normalize_torch(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        dist = self.actor.distribution(o)
        noise = torch.randn(dist.mean.shape, generator=generator)
        a = dist.mean + dist.stddev * noise  # [E, A]
        return a.numpy(), dist.log_prob(a).sum(-1).numpy()

    @torch.no_grad()
    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action mu(o) [E, A] (evaluation, deployment)."""
        o = self.obs_norm.normalize_torch(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        out: np.ndarray = self.actor(o).numpy()
        return out
