"""The actor's zenoh loop: newest policy weights in, rollout chunks and feature windows out.

Follows the service contract (docs/CONTRIBUTING.md): ``run(cfg, rt)`` blocks until ``rt.stop`` (SIGTERM) is set;
the runtime holds the liveliness token ``adp/alive/actor/<id>`` and serves /metrics. Per chunk: adopt the newest
weights (bad ones are counted and the old policy kept), roll out T steps, put ``feature_windows`` to the
discriminator trainer and ask the reward replicas for r^D (adversarial priors: ADP, AMP; the method table
common/methods.py says which), and put ``rollout_chunk`` to the learner.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from common import methods
from common.config import Config
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import WireError, WireLimits
from services.actor.core import ActorCore, RewardFn
from services.actor.flow import NO_POLICY, ROLL_OUT, ChunkFlow, is_republish
from services.runtime import ServiceRuntime, flat_metrics

log = logging.getLogger(__name__)


def actor_seed(base: int, actor_id: str) -> int:
    """The seed of one actor's envs and sampler: ``env.seed`` mixed with its id, so compose replicas (same config,
    other ids) roll out different episodes, and a restarted actor with the same id repeats its own. sha256, not
    ``hash()``: Python salts str hashes per process. 31 bits: any RNG takes it."""
    digest = hashlib.sha256(f"{int(base)}:{actor_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFF_FFFF


class LatencyWindow:
    """The newest ``size`` latencies of one kind (seconds) and their quantiles, for status and /metrics: a
    Prometheus histogram only gives bucket counts, and ``bench/bench_scaling.py`` reads p50 / p99 from status."""

    def __init__(self, size: int = 512) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self._values.append(float(seconds))

    def metrics(self, prefix: str) -> dict[str, float]:
        """``<prefix>_p50_seconds``, ``<prefix>_p99_seconds`` (NaN before the first sample), ``<prefix>_samples``."""
        with self._lock:
            v = np.asarray(self._values, dtype=np.float64)
        p50, p99 = np.quantile(v, [0.5, 0.99]) if v.size else (float("nan"), float("nan"))
        return {
            f"{prefix}_p50_seconds": float(p50),
            f"{prefix}_p99_seconds": float(p99),
            f"{prefix}_samples": float(v.size),
        }


def timed(
    fn: Callable[[np.ndarray], Any], window: LatencyWindow, histogram: Any, skip_first: int = 1
) -> Callable[[np.ndarray], Any]:
    """``fn`` whose successful calls' wall time goes into ``window`` and ``histogram`` (the actor's side of a
    reward query: the round trip through the router, queueing at the replica and its scoring). The first
    ``skip_first`` calls are left out: the first query of a process waits until some replica holds D weights
    (start-up, not serving latency), and in a short benchmark it alone would be the p99."""
    calls = [0]

    def call(x: np.ndarray) -> Any:
        t0 = time.perf_counter()
        out = fn(x)
        dt = time.perf_counter() - t0
        calls[0] += 1
        if calls[0] > skip_first:
            window.add(dt)
            histogram.observe(dt)
        return out

    return call


def _adopt_newest(
    core: ActorCore, weights: zw.MessageSubscriber, rt: ServiceRuntime, timeout: float, flow: ChunkFlow
) -> str:
    """Load the newest weights waiting (older queued ones are skipped); counts and logs unusable ones. Every body
    received is shown to ``flow`` (the learner's report of this actor's chunks done), oldest first.

    Returns 'new' (weights loaded), 'same' (a re-publish of the weights in use: ``flow.is_republish``) or
    'none'."""
    items = weights.drain()
    if not items and (item := weights.get(timeout=timeout)) is not None:
        items = [item]
    for item in items:
        flow.observe(item.message.body)
    for item in reversed(items):  # newest first; fall back to an older one only if the newest is unusable
        if is_republish(item.message.body, core.policy_id):
            return "same"
        try:
            rt.version = core.load_weights(item.message.body)
            return "new"
        except Exception as e:  # the handler boundary: counted by kind and class, logged rate-limited, go on
            rt.rejections.record("policy_weights", e, item.key)
    return "none"


def run(cfg: Config, rt: ServiceRuntime, **_: Any) -> None:
    """Run this actor until ``rt.stop`` is set."""
    import torch

    torch.set_num_threads(1)  # one actor process per core: inference must not fight the physics threads
    limits = WireLimits.from_config(cfg.transport)
    reward_fn: RewardFn | None = None
    client = None
    reward_latency = LatencyWindow()
    method = methods.spec(cfg.ppo.method)
    if method.prior == "adversarial":  # r^D from the reward replicas
        from services.discriminator.client import RewardClient

        client = RewardClient(rt.session, cfg, client_id=rt.id)
        reward_hist = rt.histogram(
            "reward_query_seconds",
            "actor side of one chunk's reward query (round trip)",
            buckets=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
        )
        reward_fn = timed(client.rewards, reward_latency, reward_hist)
    dynamics_model = None
    if method.prior == "cluster":  # eq. 11 needs only the reference clusters: computed here, no D
        from common.prior.dynamics_reward import DynamicsRewardModel
        from services.dataset.client import fetch_clusters

        # From the dataset service (the actor has no dataset on its disk under compose); waits while it is not up.
        try:
            stats, dataset_id = fetch_clusters(rt.session, cfg, stop=rt.stop, wait_s=float("inf"), who=rt.id)
        except TimeoutError:  # only when stopped while waiting
            log.info("%s: stopped while waiting for the Dynamics Reward clusters", rt.id)
            return
        except ValueError as e:
            raise SystemExit(f"{rt.id}: the Dynamics Reward baseline cannot start: {e}") from e
        log.info("%s: Dynamics Reward clusters of dataset %s (%d clusters)", rt.id, dataset_id, len(stats["mean"]))
        dynamics_model = DynamicsRewardModel.from_config(stats, cfg.discriminator)
    seed = actor_seed(cfg.env.seed, rt.id)
    log.info("%s: seed %d (env.seed %d and the actor id)", rt.id, seed, cfg.env.seed)
    core = ActorCore(cfg, rt.id, seed=seed, reward_fn=reward_fn, dynamics_model=dynamics_model)
    weights = zw.MessageSubscriber(
        rt.session,
        tp.POLICY_WEIGHTS,
        expect="policy_weights",
        maxsize=2,
        limits=limits,
        check=lambda m: core.check_weights(m.body),
        rejections=rt.rejections,
    )
    chunks_pub = tp.declare_publisher(rt.session, tp.rollout_key(rt.id))
    windows_pub = tp.declare_publisher(rt.session, tp.windows_key(rt.id))
    paused = threading.Event()
    flow = ChunkFlow.from_config(cfg, rt.id)  # chunks in flight, republish reset, drops (services/actor/flow.py)
    io = {"chunk_bytes_total": 0.0, "window_bytes_total": 0.0, "pid": float(os.getpid())}

    def pause(_args: Any) -> dict[str, Any]:
        paused.set()
        return {"paused": True}

    def resume(_args: Any) -> dict[str, Any]:
        paused.clear()
        return {"paused": False}

    rt.on_admin("pause", pause)
    rt.on_admin("resume", resume)
    rt.add_metrics(
        lambda: {
            **flat_metrics(core.metrics(), "actor"),
            **flow.counters,
            **io,
            "paused": float(paused.is_set()),
            **{f"weights_{k}": v for k, v in weights.stats().items()},
            **({f"reward_client_{k}": v for k, v in client.counters.items()} if client is not None else {}),
            **(reward_latency.metrics("reward_latency") if client is not None else {}),
        }
    )
    rollout_latency = rt.histogram(
        "chunk_rollout_seconds",
        "time to roll out one chunk",
        buckets=(0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0),
    )
    t_wait = [time.monotonic()]

    def _step() -> None:
        """One iteration: adopt weights, roll out, send (``return`` = go round again). Decisions: ``flow``."""
        was_at_quota = flow.at_quota(core.policy_id)
        got = _adopt_newest(core, weights, rt, timeout=flow.weights_timeout(core.policy_id), flow=flow)
        verdict = flow.admit(was_at_quota, core.policy_id, got)
        if verdict == NO_POLICY:
            if time.monotonic() - t_wait[0] > cfg.env.weights_wait_s:
                log.warning("%s: still waiting for policy weights on %s", rt.id, tp.POLICY_WEIGHTS)
                t_wait[0] = time.monotonic()
            return
        if verdict != ROLL_OUT:
            return
        if paused.is_set():
            rt.stop.wait(0.1)
            return
        with rollout_latency.time():
            body = core.rollout(cfg.env.rollout_steps, prior=False)
        try:
            if method.has_discriminator:  # windows first: D trains on them even before it serves r^D
                wm = core.windows_message(body)
                if len(wm["windows"]):
                    io["window_bytes_total"] += tp.publish(windows_pub, "feature_windows", wm, limits=limits)
            try:
                core.add_prior_reward(body)
            except tp.TransportError as e:  # no live replica answered: drop the chunk, go on
                core.counters["reward_failures_total"] += 1
                flow.dropped("no_prior_reward")
                log.warning("%s: no prior reward for a chunk, dropped: %s", rt.id, e)
                return
            io["chunk_bytes_total"] += tp.publish(chunks_pub, "rollout_chunk", body, limits=limits)
            flow.sent(int(body["seq"]))
        except WireError as e:  # a bug on our side (shape, NaN): say which field, keep serving
            flow.dropped("unpublishable")
            log.error("%s: chunk not publishable: %s", rt.id, e)

    try:
        while not rt.stop.is_set():
            try:
                _step()
            except Exception as e:  # the loop's boundary: whatever one iteration hit, count it and go on
                rt.rejections.record("actor_loop", e)
                rt.stop.wait(0.05)  # a repeating failure must not spin the core
    finally:
        weights.close()
        for pub in (chunks_pub, windows_pub):
            pub.undeclare()
        core.close()
        log.info("%s: stopped after %d chunks", rt.id, int(core.counters["chunks_total"]))
