"""Network-free core of the discriminator roles: the D trainer (B_pi + cached D_dyn -> L_D updates -> versioned
weights) and a reward replica (latest weights -> r^D for batches of windows). ``service.py`` wraps them in zenoh.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from common.config import DiscriminatorConfig
from common.devices import autocast_device_type, resolve_device, synchronize
from common.env import symmetry
from common.env.symmetry import SignedPermutation
from common.prior.discriminator import Discriminator, DiscriminatorTrainer, adp_reward
from common.prior.features import XI_LAYOUT, feature_mask, layout_from_json
from common.prior.replay import ReplayBuffer
from common.rl.networks import mlp, param_spec, resolve_precision, time_best
from common.wire import messages as msgs
from common.wire.codec import WireError

# problem -> counter name; the error reply names the problem and the offending field
BAD_PROBLEMS = ("window_size", "batch_size", "non_finite", "shape")


class BadWindows(WireError):
    """A batch of windows is unusable; ``problem`` is one of BAD_PROBLEMS, ``field`` the request field."""

    def __init__(self, message: str, problem: str, field: str = "windows") -> None:
        super().__init__(message, field)
        self.problem = problem


class NotReady(RuntimeError):
    """A replica has no discriminator weights yet."""


def check_windows(windows: Any, *, dim: int, max_batch: int, field: str = "windows") -> np.ndarray:
    """Validate a batch of flattened windows -> float32 [N, dim]; raises BadWindows naming the problem."""
    w = np.asarray(windows)
    if w.ndim != 2:
        raise BadWindows(f"expected a [N, {dim}] array of flattened windows, got shape {w.shape}", "shape", field)
    if w.shape[1] != dim:
        raise BadWindows(
            f"window size {w.shape[1]} does not match the discriminator's {dim} (K*F)", "window_size", field
        )
    if not 1 <= w.shape[0] <= max_batch:
        raise BadWindows(
            f"batch of {w.shape[0]} windows is outside 1..{max_batch} (max_reward_batch)", "batch_size", field
        )
    bad = int(np.size(w) - np.count_nonzero(np.isfinite(w)))
    if bad:
        raise BadWindows(f"{bad} non-finite values (NaN/Inf)", "non_finite", field)
    return w.astype(np.float32, copy=False)


class _Counters:
    def __init__(self, *names: str) -> None:
        self.c: dict[str, float] = dict.fromkeys(names, 0.0)

    def inc(self, name: str, by: float = 1.0) -> None:
        self.c[name] = self.c.get(name, 0.0) + by


def weights_body(
    disc: Discriminator, *, version: int, dataset_id: str, reward_scale: float, incarnation: str | None = None
) -> dict[str, Any]:
    """A ``disc_weights`` message body: net params, normaliser buffers, and what a replica needs to rebuild D
    (``incarnation``: the trainer process, whose versions restart with it)."""
    arrays = disc.to_numpy()
    params = {k: v for k, v in arrays.items() if k.startswith("net.")}
    buffers = {k: v for k, v in arrays.items() if not k.startswith("net.")}
    meta = {"activation": disc.activation, "input_clip": disc.input_clip, "reward_scale": float(reward_scale)}
    body = {"version": int(version), "params": params, "buffers": buffers, "dataset_id": dataset_id, "meta": meta}
    if incarnation:
        body["incarnation"] = incarnation
    return body


class RewardCore:
    """One reward replica: holds the newest D weights it has seen and scores batches of windows."""

    def __init__(self, cfg: DiscriminatorConfig, replica_id: str) -> None:
        self.cfg = cfg
        self.replica_id = replica_id
        self.device = resolve_device(cfg.device, "discriminator.device")  # weights arrive as numpy: moved here
        # (D, version, c_D) swapped in one assignment: the weights thread replaces it while queries read it.
        self._model: tuple[Discriminator, int, float] | None = None
        self.dataset_id = ""
        self.incarnation = ""  # of the trainer whose weights are in use
        self.counters = _Counters(
            "requests_total",
            "windows_total",
            "not_ready_total",
            "weights_loaded_total",
            "weights_stale_total",
            "weights_bad_total",
            *(f"bad_{p}_total" for p in BAD_PROBLEMS),
        )
        self._last_reward_mean = float("nan")
        self._busy_s = 0.0
        self._spec1: msgs.ParamSpec | None = None
        self._bf16: bool | None = None if cfg.precision == "auto" else resolve_precision(cfg.precision)

    def _net_spec(self, n_inputs: int) -> msgs.ParamSpec:
        """Names, shapes and dtypes of this replica's D MLP (config hidden) for ``n_inputs`` kept window dims.

        Built once from a 1-input template (only the first layer's input size depends on n): a forged huge n
        must not make us allocate its network."""
        if self._spec1 is None:
            with torch.random.fork_rng(devices=[]):
                self._spec1 = param_spec(mlp(1, tuple(self.cfg.hidden), 1, self.cfg.activation), prefix="net.")
        first = next(iter(self._spec1))  # 'net.0.weight' [h0, in]
        shape, dtype = self._spec1[first]
        return {**self._spec1, first: ((shape[0], int(n_inputs)), dtype)}

    def check_weights(self, body: Mapping[str, Any]) -> None:
        """Raise WireError (counted) unless a decoded ``disc_weights`` body fits this replica's D
        (``messages.check_disc_weights_for``); run in the subscriber callback, before anything is adopted."""
        try:
            msgs.check_disc_weights_for(body, self._net_spec)
        except WireError:
            self.counters.inc("weights_bad_total")
            raise

    @property
    def version(self) -> int:
        """Version of the weights in use (-1: none yet)."""
        model = self._model
        return -1 if model is None else model[1]

    def load_weights(self, body: Mapping[str, Any]) -> bool:
        """Adopt a ``disc_weights`` body if it is newer than the current one; False if stale.

        Weights of another trainer incarnation (a restart counts versions from 0 or its checkpoint again) are
        adopted whatever their version; body without an incarnation compare by version only."""
        version = int(body["version"])
        incarnation = str(body.get("incarnation") or "")
        new_trainer = bool(incarnation) and incarnation != self.incarnation
        if version <= self.version and not new_trainer:
            self.counters.inc("weights_stale_total")
            return False
        try:
            body = msgs.validate("disc_weights", body)  # idempotent after decode; bodies from tests get it too
            self.check_weights(body)
            meta = body.get("meta") or {}
            arrays = {**body["params"], **(body.get("buffers") or {})}
            disc = Discriminator.from_numpy(
                arrays,
                activation=str(meta.get("activation", self.cfg.activation)),
                input_clip=float(meta.get("input_clip", self.cfg.input_clip)),
            )
        except WireError:
            raise  # counted by check_weights / the schema
        except ValueError:
            self.counters.inc("weights_bad_total")
            raise
        disc.to(self.device).eval()
        if self._bf16 is None:  # 'auto': time scoring a typical chunk of windows both ways, once
            x = torch.zeros(3072, disc.window_dim, device=self.device)

            def probe(bf16: bool) -> float:
                disc.bf16 = bf16

                def score() -> None:
                    with torch.no_grad():
                        disc(x)
                    synchronize(self.device)

                return time_best(score)

            self._bf16 = resolve_precision("auto", probe, device_type=autocast_device_type(self.device))
        disc.bf16 = self._bf16
        self._model = (disc, version, float(meta.get("reward_scale", self.cfg.reward_scale)))
        self.dataset_id = str(body["dataset_id"])
        self.incarnation = incarnation or self.incarnation
        self.counters.inc("weights_loaded_total")
        return True

    def rewards(self, windows: Any) -> tuple[np.ndarray, np.ndarray, int]:
        """(r^D [N], D [N], D version) for raw windows [N, K*F]; raises NotReady or BadWindows."""
        model = self._model
        if model is None:
            self.counters.inc("not_ready_total")
            raise NotReady(f"reward replica {self.replica_id} has no discriminator weights yet")
        disc, version, c_d = model
        try:
            w = check_windows(windows, dim=disc.window_dim, max_batch=self.cfg.max_reward_batch)
        except BadWindows as e:
            self.counters.inc(f"bad_{e.problem}_total")
            raise
        t0 = time.perf_counter()
        d = disc.score(w)  # [N]
        r = adp_reward(d, c_d)  # [N], eq. 10
        self._busy_s += time.perf_counter() - t0
        self.counters.inc("requests_total")
        self.counters.inc("windows_total", float(w.shape[0]))
        self._last_reward_mean = float(r.mean())
        return r, d, version

    def handle(self, body: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
        """A ``reward_request`` body -> (reply kind, reply body); bad windows raise BadWindows (a bad_request)."""
        try:
            r, d, version = self.rewards(body["windows"])
        except NotReady as e:
            return "error", {"error": "unavailable", "message": str(e), "request_kind": "reward_request"}
        return "reward_reply", {
            "request_id": body["request_id"],
            "rewards": r,
            "d": d,
            "d_version": version,
            "replica_id": self.replica_id,
        }

    def metrics(self) -> dict[str, float]:
        return {
            **self.counters.c,
            "d_version": float(self.version),
            "reward_mean_last": self._last_reward_mean,
            "busy_seconds_total": self._busy_s,
        }


class TrainerCore:
    """The single D trainer: policy windows -> B_pi; cached reference windows; L_D rounds; versioned weights.

    Version 0 is the initial (untrained) D, published at start so replicas can answer before the first round;
    every training round adds one.
    """

    def __init__(
        self,
        cfg: DiscriminatorConfig,
        reference: np.ndarray,
        mean: np.ndarray,
        std: np.ndarray,
        dataset_id: str,
        *,
        mask: np.ndarray | None = None,
        seed: int = 0,
        mirror: SignedPermutation | None = None,
    ) -> None:
        """``mirror``: the windows' left-right map; given (``discriminator.symmetry_augment``), every D batch also
        holds the mirror of each of its reference and policy windows."""
        ref = np.asarray(reference, dtype=np.float32)
        if ref.ndim != 2 or ref.shape[0] < 1 or ref.shape[1] != np.asarray(mean).reshape(-1).shape[0]:
            raise ValueError(
                f"reference windows: shape {ref.shape} does not match the normaliser dim "
                f"{np.asarray(mean).reshape(-1).shape[0]}"
            )
        if mirror is not None and mirror.dim != ref.shape[1]:
            raise ValueError(f"window mirror of dim {mirror.dim} for reference windows of dim {ref.shape[1]}")
        self.mirror = mirror
        self.cfg = cfg
        self.reference = ref  # [N_ref, K*F] cached D_dyn sample
        self.dataset_id = dataset_id
        self.trainer = DiscriminatorTrainer(cfg, mean, std, mask=mask, seed=seed)
        self.replay = ReplayBuffer(cfg.replay_capacity, ref.shape[1], seed=seed + 1)
        self._rng = np.random.default_rng(seed + 2)
        self.version = 0
        self.incarnation = uuid.uuid4().hex  # this trainer process: replicas adopt a new one whatever its version
        self._trained_at = 0  # replay.total_added at the last round
        self._iterations_pending = 0
        self.counters = _Counters(
            "policy_windows_total",
            "policy_messages_total",
            "rounds_total",
            "skipped_updates_total",
            *(f"bad_{p}_total" for p in BAD_PROBLEMS),
        )
        self.last: dict[str, float] = {}

    @property
    def window_dim(self) -> int:
        return int(self.reference.shape[1])

    def check_policy_windows(self, windows: Any) -> None:
        """Raise BadWindows (counted) unless ``windows`` is a usable batch for B_pi (run in the callback)."""
        try:
            check_windows(windows, dim=self.window_dim, max_batch=max(self.cfg.replay_capacity, 1))
        except BadWindows as e:
            self.counters.inc(f"bad_{e.problem}_total")
            raise

    def add_policy_windows(self, windows: Any) -> int:
        """Append a batch of policy windows [N, K*F] to B_pi; bad batches raise BadWindows and are counted."""
        try:
            w = check_windows(windows, dim=self.window_dim, max_batch=max(self.cfg.replay_capacity, 1))
        except BadWindows as e:
            self.counters.inc(f"bad_{e.problem}_total")
            raise
        self.replay.add(w)
        self.counters.inc("policy_messages_total")
        self.counters.inc("policy_windows_total", float(w.shape[0]))
        return int(w.shape[0])

    def on_learner_iteration(self) -> None:
        """The learner finished a PPO iteration ('iteration' trigger)."""
        self._iterations_pending += 1

    def due(self) -> bool:
        """Whether a training round should run now (enough data and the configured trigger fired)."""
        if len(self.replay) < max(1, self.cfg.min_policy_windows):
            return False
        if self.cfg.update_trigger == "iteration":
            return self._iterations_pending > 0
        return self.replay.total_added - self._trained_at >= self.cfg.windows_per_update  # 'windows'

    def train_round(self) -> dict[str, float]:
        """``updates_per_round`` L_D steps on fresh (ref, policy) batches; metrics averaged over the round."""
        sums: dict[str, float] = {}
        steps = max(1, self.cfg.updates_per_round)
        for _ in range(steps):
            ref = self.reference[self._rng.integers(0, self.reference.shape[0], self.cfg.batch_size)]
            pol = self.replay.sample(self.cfg.batch_size)
            if self.mirror is not None:  # symmetry augmentation: both sides' mirrors join the batch
                ref, pol = np.concatenate([ref, self.mirror(ref)]), np.concatenate([pol, self.mirror(pol)])
            m = self.trainer.update(ref, pol)
            self.counters.inc("skipped_updates_total", m.get("disc/skipped_nonfinite", 0.0))
            for k, v in m.items():
                sums[k] = sums.get(k, 0.0) + v
        self._trained_at = self.replay.total_added
        self._iterations_pending = 0
        self.version += 1
        self.counters.inc("rounds_total")
        self.last = {k: v / steps for k, v in sums.items()}
        return dict(self.last)

    def maybe_train(self) -> dict[str, float] | None:
        """Run a round if one is due; the round's metrics, or None."""
        return self.train_round() if self.due() else None

    def weights_body(self) -> dict[str, Any]:
        return weights_body(
            self.trainer.disc,
            version=self.version,
            dataset_id=self.dataset_id,
            reward_scale=self.cfg.reward_scale,
            incarnation=self.incarnation,
        )

    def metrics(self) -> dict[str, float]:
        return {
            **self.last,
            **{f"disc/{k}": v for k, v in self.counters.c.items()},
            "disc/version": float(self.version),
            "disc/replay_size": float(len(self.replay)),
        }

    def state_dict(self) -> dict[str, Any]:
        """Trainer (D, optimiser) and version, for an atomic torch checkpoint (B_pi is not kept: it refills)."""
        return {"trainer": self.trainer.state_dict(), "version": self.version, "dataset_id": self.dataset_id}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state["dataset_id"] != self.dataset_id:
            raise ValueError(
                f"checkpoint was trained on dataset {state['dataset_id']!r}, this trainer has {self.dataset_id!r}"
            )
        self.trainer.load_state_dict(state["trainer"])
        self.version = int(state["version"])


def window_mirror(
    cfg: DiscriminatorConfig,
    features: str,
    manifest: Mapping[str, Any],
    mask: np.ndarray | None,
    dim: int,
    dataset_id: str = "",
) -> SignedPermutation | None:
    """The left-right map of D's windows under ``discriminator.symmetry_augment`` (None when off). ValueError when
    the dataset's feature layout is not the one the maps are built on, or the ablation mask keeps a feature whose
    mirror it drops (e.g. ``drop_groups = ['f_L_h']``: real windows would keep the left foot, mirrored ones the
    right)."""
    if not cfg.symmetry_augment:
        return None
    if features != "kinematic" and manifest_layout(manifest) != XI_LAYOUT:
        raise ValueError(
            f"discriminator.symmetry_augment: dataset {dataset_id} has a feature layout the mirror maps do not "
            "know (common/env/symmetry.py is built on common.prior.features.XI_LAYOUT)"
        )
    mirror = symmetry.window(dim, kinematic=features == "kinematic")
    if mask is not None and not np.array_equal(mask[mirror.perm], mask):
        raise ValueError(
            f"discriminator.symmetry_augment with drop_groups {list(cfg.drop_groups)}: the mask keeps a feature "
            "whose mirror it drops; drop both sides (groups, not single feet)"
        )
    return mirror


def manifest_layout(manifest: Mapping[str, Any]) -> dict[str, slice]:
    """The per-step feature layout a dataset manifest declares (the service's ``layout``, a file's ``xi_layout``),
    or the xi layout of ``common.prior.features`` when it carries none."""
    table = manifest.get("layout") or manifest.get("xi_layout") or manifest.get("feature_layout")
    return layout_from_json(table) if table else XI_LAYOUT


def mask_from_manifest(manifest: Mapping[str, Any], drop_groups: tuple[str, ...], dim: int) -> np.ndarray | None:
    """Keep-mask [dim] dropping ``drop_groups`` (the ablations), from the manifest's K and feature layout.

    Falls back to the xi layout of ``common.prior.features`` when the manifest carries none.
    """
    if not drop_groups:
        return None
    layout = manifest_layout(manifest)
    F = max(int(sl.stop) for sl in layout.values())
    K = int(manifest.get("K") or manifest.get("window") or dim // F)
    if K * F != dim:
        raise ValueError(f"manifest layout: K={K} x F={F} != window dim {dim}")
    return feature_mask(layout, list(drop_groups), K)


DatasetQuery = Callable[[dict[str, Any]], Mapping[str, Any]]


def fetch_reference(
    query: DatasetQuery,
    *,
    n: int,
    chunk: int,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    features: str = "dynamics",
) -> tuple[np.ndarray, dict[str, np.ndarray], str, Mapping[str, Any]]:
    """Fill the reference cache from the dataset service: manifest, stats, then ``n`` windows in chunks.

    ``query(dataset_query body) -> dataset_reply body``. Every reply's dataset id must equal the manifest's
    (a dataset service restarted on another dataset mid-fetch would otherwise mix two D_dyn).
    ``features='kinematic'`` asks for the AMP baseline's kinematic windows (same checks; every reply must say
    it holds kinematic windows). Returns (windows [n, W] float32, stats {'mean', 'std'}, dataset_id, manifest).
    """
    extra: dict[str, Any] = {} if features == "dynamics" else {"features": features}

    def ask(body: dict[str, Any]) -> Mapping[str, Any]:
        rep = query({**body, **extra})
        if str(rep.get("features") or "dynamics") != features:
            raise ValueError(f"asked for {features} windows, the dataset service sent {rep.get('features')!r}")
        return rep

    man = ask({"what": "manifest"})
    dataset_id = str(man["dataset_id"])
    table = man.get("manifest") or {}
    manifest_id = str(table.get("id", table.get("dataset_id", dataset_id)))
    if manifest_id != dataset_id:
        raise ValueError(f"dataset manifest id {manifest_id!r} != reply dataset_id {dataset_id!r}")
    st = ask({"what": "stats"})
    if str(st["dataset_id"]) != dataset_id:
        raise ValueError(f"stats come from dataset {st['dataset_id']!r}, manifest says {dataset_id!r}")
    stats = {k: np.asarray(v, dtype=np.float64) for k, v in (st.get("stats") or {}).items()}
    if "mean" not in stats or "std" not in stats:
        raise ValueError(f"dataset stats reply lacks 'mean'/'std' (has {sorted(stats)})")
    parts: list[np.ndarray] = []
    got = 0
    while got < n:
        k = min(chunk, n - got)
        rep = ask({"what": "windows", "n": k, "seed": seed + len(parts)})
        if str(rep["dataset_id"]) != dataset_id:
            raise ValueError(f"windows come from dataset {rep['dataset_id']!r}, manifest says {dataset_id!r}")
        w = np.asarray(rep["windows"], dtype=np.float32)
        if w.ndim != 2 or w.shape[1] != stats["mean"].shape[0] or w.shape[0] == 0:
            raise ValueError(f"reference windows of shape {w.shape} do not match stats dim {stats['mean'].shape[0]}")
        parts.append(w)
        got += w.shape[0]
        if progress is not None:
            progress(got, n)
    return np.concatenate(parts)[:n], stats, dataset_id, man.get("manifest") or {}
