"""The learner algorithm in one process: rollout chunks in, PPO updates, versioned policy weights out.

No network here (the zenoh loop lives in ``service.py``): ``submit`` validates a ``rollout_chunk`` body, drops
chunks older than ``max_policy_lag`` versions and bounds the queue; ``update`` builds the batch (paper eq. 1
reward, time-out bootstrap, GAE), runs PPO, updates the normalisers and bumps the version; ``export_weights`` is
the ``policy_weights`` body. See docs/learner.md for the data-flow decisions.
"""

from __future__ import annotations

import copy
import logging
import math
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from common import methods
from common.config import Config, PPOConfig, RewardConfig
from common.devices import resolve_device
from common.env import obs_stats, observations
from common.env.curriculum import check_state as check_curriculum_state
from common.env.obs_stats import KnownStats
from common.env.symmetry import PolicyMirror
from common.rl.networks import Critic, GaussianActor, RunningMeanStd, first_linear, refit_first_layer
from common.rl.ppo import PPO, NonFiniteError, PPOBatch, gae, timeout_bootstrap
from common.rl.reward import compose_reward
from common.robot.names import joint_group
from common.store.checkpoint import rng_state, set_rng_state
from common.wire import messages as msgs
from common.wire.codec import WireError

log = logging.getLogger(__name__)


class ChunkError(ValueError):
    """A rollout chunk is malformed; ``field`` names the offending field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"rollout_chunk.{field}: {message}")
        self.field = field


MAX_TRACKED_ACTORS = 1024  # actors whose done_seq is published (the most recently heard from)


def _keep_newest(d: dict[str, int]) -> dict[str, int]:
    """``d`` (insertion-ordered, the newest last after a re-insert) cut to its newest MAX_TRACKED_ACTORS."""
    if len(d) <= MAX_TRACKED_ACTORS:
        return d
    return dict(list(d.items())[-MAX_TRACKED_ACTORS:])


@dataclass
class Chunk:
    """A validated rollout chunk (numpy, float32 / bool)."""

    policy_version: int
    obs: np.ndarray  # [T, E, Do] raw
    critic_obs: np.ndarray  # [T, E, Dc] raw
    actions: np.ndarray  # [T, E, A]
    log_probs: np.ndarray  # [T, E] behaviour log pi_old(a|o)
    rewards: np.ndarray  # [T, E] eq. 1 total
    reward_metrics: dict[str, float]
    dones: np.ndarray  # [T, E] fall OR time-out
    timeouts: np.ndarray  # [T, E]
    last_critic_obs: np.ndarray  # [E, Dc]
    timeout_critic_obs: np.ndarray | None  # [T, E, Dc] s_final where timeouts, optional
    episode_stats: dict[str, float]
    actor_id: str = ""  # who sent it, and its per-actor counter (the actors' flow control: ``done_seq``)
    seq: int = -1
    curriculum: dict[str, float] | None = None  # the actor's curriculum state after this chunk

    @property
    def steps(self) -> int:
        return int(self.dones.size)


class LearnerCore:
    """Asymmetric actor-critic PPO learner over versioned rollout chunks (paper Sec. III-A, III-D)."""

    def __init__(
        self,
        ppo: PPOConfig,
        reward: RewardConfig,
        *,
        obs_dim: int,
        critic_obs_dim: int,
        action_dim: int,
        seed: int = 0,
        incarnation: str | None = None,
        mirror: PolicyMirror | None = None,
        known: tuple[KnownStats, KnownStats] | None = None,
        actor_products: Sequence[tuple[int, int]] = (),
    ) -> None:
        """``mirror``: the left-right maps of the G1 task; with it the learner reports the policy's asymmetry
        (``ppo/mirror_error``) and, under ``ppo.symmetry_augment``, trains on the mirrored samples too.
        ``known``: the (actor, critic) columns whose statistics the task fixes (``ppo.obs_norm_known``,
        common/env/obs_stats.py), pinned in the normalisers, also after ``load_state_dict``.
        ``actor_products``: the policy's product inputs (``observations.actor_products``, ``GaussianActor``)."""
        methods.spec(ppo.method)  # ValueError naming ppo.method for an unknown one
        # Versions restart at 0 (or at a checkpoint's) when the learner restarts: the incarnation tells the
        # actors that weights of a lower or equal version are new, and tells us which chunks another run made.
        self.incarnation = incarnation or uuid.uuid4().hex
        self.cfg, self.reward_cfg, self.method = ppo, reward, ppo.method
        self.dims = (obs_dim, critic_obs_dim, action_dim)
        if mirror is not None and (mirror.obs.dim, mirror.critic_obs.dim, mirror.actions.dim) != self.dims:
            raise ValueError(
                f"learner: mirror dims {mirror.obs.dim, mirror.critic_obs.dim, mirror.actions.dim} != {self.dims}"
            )
        if ppo.symmetry_augment and mirror is None:
            raise ValueError("ppo.symmetry_augment needs the task's mirror maps (LearnerCore(mirror=...))")
        self.mirror = mirror
        self.augment = bool(ppo.symmetry_augment)
        # ppo.device: networks, optimisers and batches live there; the init is drawn on the CPU first, so a seed
        # gives the same initial policy on every device
        self.device = resolve_device(ppo.device, "ppo.device")
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the process' global RNG
            torch.manual_seed(seed)
            self.actor = GaussianActor(
                obs_dim, action_dim, ppo.actor_hidden, ppo.activation, ppo.init_log_std, actor_products
            )
            self.critic = Critic(critic_obs_dim, ppo.critic_hidden, ppo.activation)
        self.actor.to(self.device)
        self.critic.to(self.device)
        # chunks per update: ppo.chunks_per_update, or (0 = auto) what the service sets from the live actors
        self.chunks_per_update = ppo.chunks_per_update if ppo.chunks_per_update > 0 else 1
        self.ppo = PPO(self.actor, self.critic, ppo, seed=seed + 1)
        self.obs_norm = RunningMeanStd(obs_dim, clip=ppo.obs_clip)
        self.critic_norm = RunningMeanStd(critic_obs_dim, clip=ppo.obs_clip)
        self.known = known
        self._pin_known()
        self.version = 0
        # the actor normaliser each recent version was published with: chunk obs are normalised with the stats
        # of the version that produced them, so the ratio pi/pi_old compares the same inputs
        self.norm_history: dict[int, RunningMeanStd] = {0: self.obs_norm.copy()}
        self.queue: deque[Chunk] = deque()
        # per actor: the highest seq of its chunks that no longer wait here (used, or dropped for any reason),
        # published with the weights so that each actor keeps at most its capacity of chunks in flight
        # (services/actor/flow.py); the most recently heard-from MAX_TRACKED_ACTORS are kept
        self.done_seq: dict[str, int] = {}
        # the newest curriculum state an accepted chunk carried (or the checkpoint's): checkpointed and published
        # with the weights, so actors that start fresh (a resume, a restarted replica) go on from it
        self.curriculum: dict[str, float] = {}
        self.counters = {
            k: 0
            for k in (
                "chunks_received",
                "chunks_accepted",
                "chunks_dropped_stale",
                "chunks_dropped_incarnation",
                "chunks_dropped_nonfinite",
                "batches_skipped_nonfinite",
                "chunks_used",
                "chunks_expired",
                "chunks_dropped_queue_full",
                "chunks_rejected",
                "chunks_dropped_failed_update",
                "env_steps",
                "updates",
            )
        }
        # Every received chunk ends exactly one way: rejected, dropped at arrival (stale, of which incarnation),
        # or accepted; an accepted one is used in an update, expires in the queue (too old: also counted in
        # dropped_stale), is pushed out of a full queue, dropped with a non-finite batch or with an update that
        # raised (dropped_failed_update), is still queued, or is in the update running now (``in_update``: the
        # service's scrape does not wait for an update, so it can see chunks already taken off the queue and not
        # yet counted as used).
        self.in_update = 0
        self._last_update_end = time.monotonic()

    # ---- input ---------------------------------------------------------------------------------------------

    def parse_chunk(self, body: Mapping[str, Any]) -> Chunk:
        """Validate a ``rollout_chunk`` body into a Chunk; ChunkError names the bad field.

        The checks are the message's own (``wire.validate``: schema + ``messages._check_rollout_chunk``) and
        ``messages.check_rollout_chunk_for`` (this network's sizes, the ``max_abs_*`` bounds): nothing is
        re-checked here. Safe to call from a subscriber callback (reads only immutable settings)."""
        c = self.cfg
        try:
            b = msgs.validate("rollout_chunk", body)
            msgs.check_rollout_chunk_for(
                b,
                obs_dim=self.dims[0],
                critic_obs_dim=self.dims[1],
                action_dim=self.dims[2],
                max_abs_obs=c.max_abs_obs,
                max_abs_log_prob=c.max_abs_log_prob,
                max_abs_reward=c.max_abs_reward,
            )
        except WireError as e:
            raise ChunkError(e.field or "body", e.reason) from e
        try:  # every method's r^D is a term of reward_terms (common/methods.py: reward_term)
            rewards, reward_metrics = compose_reward(
                b["reward_terms"],
                method=self.method,
                w_G=self.reward_cfg.w_G,
                w_D=self.reward_cfg.w_D,
                w_R=self.reward_cfg.w_R,
                only_positive=self.reward_cfg.only_positive,
            )
        except ValueError as e:
            raise ChunkError("reward_terms", str(e)) from e
        stats = {str(k): float(v) for k, v in (b.get("episode_stats") or {}).items() if math.isfinite(float(v))}
        return Chunk(
            int(b["policy_version"]),
            b["obs"],
            b["critic_obs"],
            b["actions"],
            b["log_probs"],
            rewards,
            reward_metrics,
            b["dones"],
            b["timeouts"],
            b["last_critic_obs"],
            b.get("timeout_critic_obs"),
            stats,
            str(b["actor_id"]),
            int(b["seq"]),
            {str(k): float(v) for k, v in b["curriculum"].items()} if b.get("curriculum") else None,
        )

    def check_chunk(self, body: Mapping[str, Any]) -> None:
        """Raise ChunkError (counted as received and rejected) unless ``parse_chunk`` takes the body: the service
        runs it in the subscriber callback, so a malformed chunk never takes a queue slot from a good one."""
        try:
            self.parse_chunk(body)
        except ChunkError:
            self.counters["chunks_received"] += 1
            self.counters["chunks_rejected"] += 1
            raise

    def submit(self, body: Mapping[str, Any]) -> bool:
        """Queue a chunk; False if dropped as stale. Raises ChunkError (counted) for a malformed chunk.

        A full queue drops its oldest chunk (counted): under on-policy PPO the newest data is the most useful.
        """
        self.counters["chunks_received"] += 1
        try:
            chunk = self.parse_chunk(body)
        except ChunkError:
            self.counters["chunks_rejected"] += 1
            raise
        if chunk.seq <= self.done_seq.get(chunk.actor_id, -1):
            # an actor's chunks arrive in order, each once: a seq already done means it restarted and counts anew
            self.done_seq.pop(chunk.actor_id)
        if body["policy_incarnation"] != self.incarnation:
            # acted with weights of another learner process (before a restart): its version numbers are not ours
            self.counters["chunks_dropped_stale"] += 1
            self.counters["chunks_dropped_incarnation"] += 1
            self._done(chunk)
            return False
        if chunk.policy_version > self.version:
            self.counters["chunks_rejected"] += 1
            self._done(chunk)
            raise ChunkError("policy_version", f"{chunk.policy_version} is ahead of the learner ({self.version})")
        if self.version - chunk.policy_version > self.cfg.max_policy_lag:
            self.counters["chunks_dropped_stale"] += 1
            self._done(chunk)
            return False
        if len(self.queue) >= self.cfg.max_queue_chunks:
            self._done(self.queue.popleft())
            self.counters["chunks_dropped_queue_full"] += 1
        self.queue.append(chunk)
        self.counters["chunks_accepted"] += 1
        if chunk.curriculum:
            self.curriculum = dict(chunk.curriculum)
        return True

    def _done(self, chunk: Chunk) -> None:
        """``chunk`` waits here no longer (used or dropped): its actor may send another (``done_seq``)."""
        if chunk.actor_id:
            seq = max(chunk.seq, self.done_seq.pop(chunk.actor_id, -1))  # re-inserted: the newest come last
            self.done_seq[chunk.actor_id] = seq
            self.done_seq = _keep_newest(self.done_seq)

    def _purge_stale(self) -> None:
        keep: deque[Chunk] = deque()
        for c in self.queue:
            if self.version - c.policy_version <= self.cfg.max_policy_lag:
                keep.append(c)
            else:
                self._done(c)
                self.counters["chunks_dropped_stale"] += 1
                self.counters["chunks_expired"] += 1
        self.queue = keep

    def ready(self) -> bool:
        """Enough fresh chunks queued for one update."""
        return len(self.queue) >= self.chunks_per_update

    def set_chunks_per_update(self, n: int) -> None:
        """Under ``ppo.chunks_per_update = 0`` (auto) the service calls this with the number of live actors, so
        one update gathers one chunk per actor; an explicit setting > 0 is kept whatever ``n`` is."""
        if self.cfg.chunks_per_update <= 0:
            self.chunks_per_update = max(1, int(n))

    # ---- update --------------------------------------------------------------------------------------------

    @torch.no_grad()
    def _chunk_batch(self, c: Chunk) -> dict[str, torch.Tensor]:
        """Normalise, evaluate the critic, bootstrap time-outs and run GAE for one chunk; flattened [T*E, ...]."""
        gamma, lam = self.cfg.gamma, self.cfg.lam

        def dev(x: np.ndarray) -> torch.Tensor:  # the chunk's arrays onto ppo.device (a copy on a GPU)
            return torch.from_numpy(x).to(self.device)

        obs = self.norm_history[c.policy_version].normalize_torch(dev(c.obs))  # [T, E, Do]
        cobs = self.critic_norm.normalize_torch(dev(c.critic_obs))  # [T, E, Dc]
        values = self.critic(cobs)  # [T, E]
        last_values = self.critic(self.critic_norm.normalize_torch(dev(c.last_critic_obs)))  # [E]
        if c.timeout_critic_obs is not None:
            timeout_values = self.critic(self.critic_norm.normalize_torch(dev(c.timeout_critic_obs)))
        else:  # rsl_rl's approximation: V(s_t) of the last state before the cut stands in for V(s_final)
            timeout_values = values
        timeouts = dev(c.timeouts)
        rewards = timeout_bootstrap(dev(c.rewards), timeouts, timeout_values, gamma)
        adv, ret = gae(rewards, values, last_values, dev(c.dones), gamma, lam)
        n = c.steps
        out = {
            "obs": obs.reshape(n, -1),
            "critic_obs": cobs.reshape(n, -1),
            "actions": dev(c.actions).reshape(n, -1),
            "old_log_probs": dev(c.log_probs).reshape(n),
            "old_values": values.reshape(n),
            "advantages": adv.reshape(n),
            "returns": ret.reshape(n),
        }
        if self.augment and self.mirror is not None:
            # symmetry augmentation (rsl_rl's): the mirrored samples, normalised by the same statistics, keep
            # the originals' advantages, returns and behaviour log-probs -- the mirrored behaviour policy gives
            # the mirrored action the same probability, and the reward is mirror-invariant. The value-clip anchor
            # is the critic's own value of the mirrored state (the clip bounds how far V moves at that input).
            mo = self.norm_history[c.policy_version].normalize_torch(dev(self.mirror.obs(c.obs)))
            mc = self.critic_norm.normalize_torch(dev(self.mirror.critic_obs(c.critic_obs)))
            mirrored = {"obs": mo.reshape(n, -1), "critic_obs": mc.reshape(n, -1)}
            mirrored["actions"] = dev(self.mirror.actions(c.actions)).reshape(n, -1)
            mirrored["old_values"] = self.critic(mc).reshape(n)
            out = {k: torch.cat([v, mirrored.get(k, v)]) for k, v in out.items()}
        return out

    @torch.no_grad()
    def mirror_error(self, obs: np.ndarray) -> float:
        """Mean |mu(M o) - M_a mu(o)| over raw observations [N, Do] (normalised as the current policy does):
        0 for a left-right symmetric policy. Reported with or without augmentation, to compare runs."""
        if self.mirror is None:
            return float("nan")

        def mean(o: np.ndarray) -> np.ndarray:
            return self.actor(self.obs_norm.normalize_torch(torch.from_numpy(o).to(self.device))).cpu().numpy()

        return float(np.abs(mean(self.mirror.obs(obs)) - self.mirror.actions(mean(obs))).mean())

    def update(self) -> dict[str, float]:
        """One PPO update on the next ``chunks_per_update`` chunks; returns the iteration's metrics.

        A batch whose every PPO step is non-finite is skipped and counted (metrics carry 'learner/batch_skipped'
        = 1 and the version stays); only parameters turning non-finite raise NonFiniteError."""
        if not self.ready():
            raise RuntimeError(f"learner: {len(self.queue)} chunks queued, {self.chunks_per_update} needed")
        t0 = time.monotonic()
        chunks = [self.queue.popleft() for _ in range(self.chunks_per_update)]
        self.in_update = len(chunks)
        for c in chunks:  # used (or, with a non-finite batch, dropped): either way they wait no longer
            self._done(c)
        try:
            return self._update(chunks, t0)
        except BaseException:  # the service counts the failure and goes on: the chunks end here, counted
            if self.in_update:
                self.counters["chunks_dropped_failed_update"] += len(chunks)
            raise
        finally:
            self.in_update = 0

    def _update(self, chunks: list[Chunk], t0: float) -> dict[str, float]:
        parts = [self._chunk_batch(c) for c in chunks]
        batch = PPOBatch(**{k: torch.cat([p[k] for p in parts]) for k in parts[0]})
        before = self._snapshot()
        try:
            metrics = self.ppo.update(batch)
            failed = metrics["ppo/minibatch_updates"] == 0  # every mini-batch step was non-finite
        except NonFiniteError:  # max_nonfinite_in_row skipped steps in this batch
            failed = True
        self._check_finite_params()  # non-finite parameters are fatal: nothing sane is left to publish
        if failed:
            return self._skip_batch(before, chunks)
        # normalisers move only between versions: the next version is published with the updated stats
        for c in chunks:
            o, co = c.obs.reshape(-1, c.obs.shape[-1]), c.critic_obs.reshape(-1, c.critic_obs.shape[-1])
            if self.augment and self.mirror is not None:  # symmetric statistics: M normalise = normalise M
                o, co = np.concatenate([o, self.mirror.obs(o)]), np.concatenate([co, self.mirror.critic_obs(co)])
            self.obs_norm.update(o)
            self.critic_norm.update(co)
        lags = [self.version - c.policy_version for c in chunks]
        self.version += 1
        self.norm_history[self.version] = self.obs_norm.copy()
        for v in [v for v in self.norm_history if v < self.version - self.cfg.max_policy_lag]:
            del self.norm_history[v]
        self._purge_stale()
        steps = sum(c.steps for c in chunks)
        self.counters["chunks_used"] += len(chunks)
        self.in_update = 0  # next to the counter it moves into, so a scrape between the two is all but impossible
        self.counters["env_steps"] += steps
        self.counters["updates"] += 1
        now = time.monotonic()
        metrics.update(self._batch_metrics(chunks, steps, lags))
        if self.mirror is not None:
            sample = chunks[0].obs.reshape(-1, chunks[0].obs.shape[-1])[:: max(1, chunks[0].steps // 512)]
            metrics["ppo/mirror_error"] = self.mirror_error(sample)
        metrics["ppo/symmetry_augment"] = float(self.augment)
        metrics["ppo/samples"] = float(batch.size)  # env steps, twice that with the mirrors
        metrics["perf/update_seconds"] = now - t0
        metrics["perf/env_steps_per_s"] = steps / max(now - self._last_update_end, 1e-9)
        self._last_update_end = now
        return metrics

    def _snapshot(self) -> dict[str, Any]:
        """Parameters, optimiser and lr before an update (small MLPs: a copy costs far less than the update)."""
        return {
            "actor": copy.deepcopy(self.actor.state_dict()),
            "critic": copy.deepcopy(self.critic.state_dict()),
            "ppo": copy.deepcopy(self.ppo.state_dict()),
        }

    def _skip_batch(self, before: Mapping[str, Any], chunks: list[Chunk]) -> dict[str, float]:
        """A batch with no finite PPO step is dropped, counted, and leaves the learner as it was (steps applied
        before the guard fired are undone, the normalisers and version do not move); training goes on."""
        self.actor.load_state_dict(before["actor"])
        self.critic.load_state_dict(before["critic"])
        counters = (self.ppo.nonfinite_total, self.ppo.nonfinite_in_row)
        self.ppo.load_state_dict(before["ppo"])
        self.ppo.nonfinite_total, self.ppo.nonfinite_in_row = counters
        self.ppo.nonfinite_in_row = 0  # the guard counts within a batch now; the next batch starts afresh
        self.counters["batches_skipped_nonfinite"] += 1
        self.counters["chunks_dropped_nonfinite"] += len(chunks)
        self.in_update = 0
        self._purge_stale()
        out = {f"learner/{k}_total": float(v) for k, v in self.counters.items()}
        out |= {
            "learner/batch_skipped": 1.0,
            "learner/version": float(self.version),
            "learner/queue_depth": float(len(self.queue)),
            "ppo/nonfinite_skipped_total": float(self.ppo.nonfinite_total),
        }
        return out

    def _batch_metrics(self, chunks: list[Chunk], steps: int, lags: list[int]) -> dict[str, float]:
        out: dict[str, float] = {}
        for key in chunks[0].reward_metrics:
            out[key] = float(np.mean([c.reward_metrics.get(key, 0.0) for c in chunks]))
        for key in sorted({k for c in chunks for k in c.episode_stats}):
            vals = [c.episode_stats[key] for c in chunks if key in c.episode_stats]
            out[f"episode/{key}"] = float(np.mean(vals))
        for lag in range(self.cfg.max_policy_lag + 1):
            out[f"policy_lag/{lag}"] = float(sum(1 for x in lags if x == lag))
        out["learner/batch_steps"] = float(steps)
        out["learner/batch_chunks"] = float(len(chunks))
        out["learner/fall_rate"] = float(np.mean([np.mean(c.dones & ~c.timeouts) for c in chunks]))
        out["learner/version"] = float(self.version)
        out["learner/queue_depth"] = float(len(self.queue))
        out[f"method/{self.method}"] = 1.0
        for k, v in self.counters.items():
            out[f"learner/{k}_total"] = float(v)
        return out

    def metrics(self) -> dict[str, float]:
        """Counters, queue depth and the chunks of a running update (the service's scrape, which does not wait
        for an update: the balance of the counters holds mid-update too)."""
        out = {f"learner/{k}_total": float(v) for k, v in self.counters.items()}
        out["learner/queue_depth"] = float(len(self.queue))
        out["learner/chunks_in_update"] = float(self.in_update)
        out["learner/version"] = float(self.version)
        out["ppo/nonfinite_skipped_total"] = float(self.ppo.nonfinite_total)
        return out

    def _check_finite_params(self) -> None:
        for name, p in list(self.actor.named_parameters()) + list(self.critic.named_parameters()):
            if not bool(torch.isfinite(p).all()):
                raise NonFiniteError(f"learner: parameter '{name}' became non-finite; not publishing it")

    # ---- output --------------------------------------------------------------------------------------------

    def export_weights(self) -> dict[str, Any]:
        """The ``policy_weights`` body: version, method, actor params (float32 numpy), obs_norm, action_std."""
        self._check_finite_params()
        return {
            "version": self.version,
            "method": self.method,
            "params": self.actor.numpy_params(),
            "obs_norm": self.norm_history[self.version].state(),
            "action_std": self.actor.log_std.detach().exp().cpu().numpy().astype(np.float32),
            "incarnation": self.incarnation,
            "done_seq": {a: float(q) for a, q in self.done_seq.items()},
        } | ({"curriculum": dict(self.curriculum)} if self.curriculum else {})

    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly (tensors / primitives only); the queue is not saved (stale on resume)."""
        return {
            "method": self.method,
            "version": self.version,
            "dims": list(self.dims),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "ppo": self.ppo.state_dict(),
            "obs_norm": self.obs_norm.torch_state(),
            "critic_norm": self.critic_norm.torch_state(),
            "norm_history": {str(v): n.torch_state() for v, n in self.norm_history.items()},
            "counters": dict(self.counters),
            "curriculum": dict(self.curriculum),
        }

    def _pin_known(self) -> None:
        if self.known is not None:
            actor, critic = self.known
            self.obs_norm.pin(actor.index, actor.mean, actor.var)
            self.critic_norm.pin(critic.index, critic.mean, critic.var)

    def _with_product_inputs(self, state: Mapping[str, Any]) -> Mapping[str, Any]:
        """A checkpoint whose actor predates this learner's product inputs (``ppo.command_clock_inputs`` switched
        on at a resume): its first layer and that layer's Adam moments get zero columns for them, so the policy is
        the same function and the new weights start at 0 as in a fresh net. Anything else passes unchanged."""
        products = self.actor.products
        sd = state["actor"]
        if not products or "input_products" in sd:
            return state
        w = sd["mean_net.0.weight"]
        if w.shape[1] != self.dims[0]:
            return state  # not this case: load_state_dict reports the mismatch
        P = len(products)
        actor = {**sd, "mean_net.0.weight": torch.cat([w, w.new_zeros(w.shape[0], P)], dim=1)}
        actor["input_products"] = self.actor.input_products.detach().cpu().clone()
        ppo_state = copy.deepcopy(state["ppo"])
        at = [name for name, _ in self.actor.named_parameters()].index("mean_net.0.weight")  # its Adam index
        moments = ppo_state["optimizer"]["state"].get(at, {})
        for k in ("exp_avg", "exp_avg_sq"):
            if k in moments and tuple(moments[k].shape) == tuple(w.shape):
                moments[k] = torch.cat([moments[k], moments[k].new_zeros(w.shape[0], P)], dim=1)
        log.info("learner: checkpoint actor widened by %d product inputs (zero weights)", P)
        return {**state, "actor": actor, "ppo": ppo_state}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state["method"] != self.method:
            raise ValueError(f"checkpoint method '{state['method']}' != configured ppo.method '{self.method}'")
        if tuple(state["dims"]) != self.dims:
            raise ValueError(f"checkpoint dims {tuple(state['dims'])} != (obs, critic_obs, action) {self.dims}")
        self.version = int(state["version"])
        state = self._with_product_inputs(state)
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.ppo.load_state_dict(state["ppo"])
        self.obs_norm = RunningMeanStd.from_torch_state(state["obs_norm"])
        self.critic_norm = RunningMeanStd.from_torch_state(state["critic_norm"])
        self.norm_history = {int(v): RunningMeanStd.from_torch_state(n) for v, n in state["norm_history"].items()}
        loaded = (self.obs_norm.copy(), self.critic_norm.copy())
        self._pin_known()  # a checkpoint of running statistics (an older run) goes on with the known ones
        changed = [
            name
            for name, before, now in (("actor", loaded[0], self.obs_norm), ("critic", loaded[1], self.critic_norm))
            if not (np.array_equal(before.mean, now.mean) and np.array_equal(before.var, now.var))
        ]
        if changed:  # the same policy and value function of the raw inputs under the new statistics
            refit_first_layer(first_linear(self.actor.mean_net), loaded[0], self.obs_norm, self.actor.products)
            refit_first_layer(first_linear(self.critic.value_net), loaded[1], self.critic_norm)
            log.info("learner: checkpoint statistics re-pinned (%s); first layers refit", ", ".join(changed))
        if self.version in self.norm_history:
            self.norm_history[self.version] = self.obs_norm.copy()  # what the next weights are published with
        self.counters.update({k: int(v) for k, v in state["counters"].items()})
        curriculum = {str(k): float(v) for k, v in (state.get("curriculum") or {}).items()}  # older: none
        if (why := check_curriculum_state(curriculum)) is not None:  # e.g. bounds narrowed since it was written
            log.warning("learner: checkpointed curriculum state dropped (%s)", why)
            curriculum = {}
        self.curriculum = curriculum
        self.queue.clear()

    def checkpoint_payload(
        self,
        *,
        config: Mapping[str, Any],
        discriminator_state: Mapping[str, Any] | None = None,
        discriminator_ref: str | None = None,
    ) -> dict[str, Any]:
        """Content of a learner checkpoint (``common.store.checkpoint.save_checkpoint``; the file name holds the
        iteration = version): learner state, process RNG states, method, the config dict and either the
        discriminator trainer's state dict or a reference (path / id) to its own atomic checkpoint."""
        return {
            "method": self.method,
            "version": self.version,
            "learner": self.state_dict(),
            "rng": rng_state(),
            "config": dict(config),
            "discriminator_state": dict(discriminator_state) if discriminator_state is not None else None,
            "discriminator_ref": discriminator_ref,
        }

    def restore(self, payload: Mapping[str, Any], *, restore_rng: bool = True) -> None:
        """Resume from ``checkpoint_payload`` output (as returned by ``load_checkpoint`` / ``load_latest``)."""
        if payload.get("method") != self.method:
            raise ValueError(f"checkpoint method '{payload.get('method')}' != configured ppo.method '{self.method}'")
        self.load_state_dict(payload["learner"])
        if restore_rng:
            set_rng_state(payload["rng"])


def policy_dims(cfg: Config) -> tuple[int, int, int]:
    """(policy obs, critic obs, action) sizes of the G1 task for ``env.active_joints`` and ``env.obs_history``."""
    a = len(joint_group(cfg.env.active_joints))
    return observations.policy_obs_dim(a, cfg.env.obs_history), observations.critic_obs_dim(a), a


def task_mirror(cfg: Config) -> PolicyMirror:
    """The G1 task's left-right maps for ``env.active_joints`` and ``env.obs_history`` (ValueError when the joint
    group is not closed under the mirror)."""
    return PolicyMirror.for_joints(joint_group(cfg.env.active_joints), cfg.env.obs_history)


def learner_for_task(
    cfg: Config, *, seed: int | None = None, incarnation: str | None = None, mirror: bool = True
) -> LearnerCore:
    """A LearnerCore sized for the G1 task of ``cfg`` (``policy_dims``), with its mirror maps (``task_mirror``) so
    that ``ppo.symmetry_augment`` works and ``ppo/mirror_error`` is reported; ``seed`` defaults to run.seed.
    ``mirror=False`` leaves the maps out (the learner then refuses ``ppo.symmetry_augment``). Maps that cannot be
    built are an error under augmentation; without it they only cost the metric (a warning)."""
    do, dc, da = policy_dims(cfg)
    maps: PolicyMirror | None = None
    if mirror:
        try:  # every joint group is mirror-closed today
            maps = task_mirror(cfg)
        except ValueError as e:
            if cfg.ppo.symmetry_augment:
                raise
            log.warning("no mirror maps for env.active_joints (%s); ppo/mirror_error not reported", e)
    return LearnerCore(
        cfg.ppo,
        cfg.reward,
        obs_dim=do,
        critic_obs_dim=dc,
        action_dim=da,
        seed=cfg.run.seed if seed is None else seed,
        incarnation=incarnation,
        mirror=maps,
        known=obs_stats.known_stats(cfg, da) if cfg.ppo.obs_norm_known else None,
        actor_products=observations.actor_products(cfg.ppo.command_clock_inputs, da),
    )
