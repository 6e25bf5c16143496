"""The discriminator's zenoh loops: ``role='trainer'`` (one) and ``role='reward'`` (replicas, scaled freely).

Trainer: dataset service -> reference cache (id checked) -> subscribes ``adp/windows/*`` into B_pi -> L_D rounds ->
puts versioned ``disc_weights`` on ``adp/disc/weights`` and answers ``disc_weights_query`` there (joining
replicas). Replica: newest weights -> answers ``reward_request`` on its own key and the shared key.
Both follow the service contract of docs/CONTRIBUTING.md: ``run(cfg, rt, role=...)`` blocks until ``rt.stop``.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rich.progress import Progress

from common import methods
from common.config import Config
from common.prior.features import AMP_WINDOW
from common.store.checkpoint import load_latest, save_checkpoint
from common.store.jsonl import JsonlLog
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import Message, WireLimits
from services.discriminator.core import (
    DatasetQuery,
    RewardCore,
    TrainerCore,
    fetch_reference,
    mask_from_manifest,
    window_mirror,
)
from services.runtime import ServiceRuntime, flat_metrics

log = logging.getLogger(__name__)
ROUNDS_FILE = "metrics.jsonl"  # in the trainer's checkpoint directory (<run dir>/disc/)


def run(
    cfg: Config, rt: ServiceRuntime, *, role: str = "reward", checkpoint_dir: str | Path | None = None, **_: Any
) -> None:
    """Run the trainer or a reward replica until ``rt.stop`` is set."""
    if role == "trainer":
        run_trainer(cfg, rt, checkpoint_dir=checkpoint_dir)
    elif role == "reward":
        run_reward(cfg, rt)
    else:
        raise ValueError(f"role: expected 'trainer' or 'reward', got {role!r}")


# ---------------------------------------------------------------------------------------------------------------
# Reward replica


def run_reward(cfg: Config, rt: ServiceRuntime) -> None:
    """Load the newest D weights, then answer reward queries; weights keep being swapped in while serving."""
    limits = WireLimits.from_config(cfg.transport)
    core = RewardCore(cfg.discriminator, rt.id)
    # maxsize 2, drop-oldest: only the newest weights matter
    weights = zw.MessageSubscriber(
        rt.session,
        tp.DISC_WEIGHTS,
        expect="disc_weights",
        maxsize=2,
        limits=limits,
        check=lambda m: core.check_weights(m.body),
        rejections=rt.rejections,
    )
    served: list[zw.MessageQueryable] = []
    rt.add_metrics(
        lambda: {
            **core.metrics(),
            **{f"weights_{k}": v for k, v in weights.stats().items()},
            **{f"queries_{k}": v for q in served for k, v in q.stats().items()},
        }
    )

    def adopt(body: Mapping[str, Any]) -> None:
        try:
            if core.load_weights(body):
                rt.version = core.version
                log.info("%s: D version %d", rt.id, core.version)
        except Exception as e:  # the handler boundary: counted by kind and class, logged rate-limited, go on
            rt.rejections.record("disc_weights", e)

    # Ask the trainer for what it has (it may have published before we subscribed), else wait for a put.
    while not rt.stop.is_set() and core.version < 0:
        try:
            msg = tp.query_msg(
                rt.session,
                tp.DISC_WEIGHTS,
                "disc_weights_query",
                {"replica_id": rt.id},
                timeout=2.0,
                expect="disc_weights",
                limits=limits,
            )
            adopt(msg.body)
        except (tp.TransportTimeout, tp.RemoteError) as e:
            log.debug("%s: no weights from the trainer yet: %s", rt.id, e)
        except Exception as e:  # a malformed reply (WireError) or anything else: count it, ask again
            rt.rejections.record("disc_weights", e)
        if core.version < 0 and (item := weights.get(timeout=1.0)) is not None:
            adopt(item.message.body)
    if rt.stop.is_set():
        weights.close()
        return

    latency = rt.histogram(
        "query_seconds",
        "time to score one reward request",
        buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0),
    )

    def handle(req: Message) -> tuple[str, Mapping[str, Any]]:
        with latency.time():
            return core.handle(req.body)  # BadWindows is a WireError: the queryable replies bad_request + counts

    # Declared only once weights are loaded: until then clients find no route here and try another replica.
    served.append(
        zw.MessageQueryable(
            rt.session,
            [tp.reward_key(rt.id), tp.REWARD_SHARED],
            handle,
            expect="reward_request",
            limits=limits,
            name=f"reward:{rt.id}",
            rejections=rt.rejections,
        )
    )
    try:
        while not rt.stop.is_set():
            item = weights.get(timeout=0.2)
            if item is not None:
                adopt(item.message.body)  # catches everything itself
    finally:
        served[0].close()
        weights.close()


# ---------------------------------------------------------------------------------------------------------------
# Trainer


def _dataset_query(cfg: Config, rt: ServiceRuntime, limits: WireLimits) -> DatasetQuery:
    def query(body: dict[str, Any]) -> Mapping[str, Any]:
        msg = tp.query_msg(
            rt.session,
            tp.DATASET_QUERY,
            "dataset_query",
            body,
            timeout=cfg.transport.query_timeout_s,
            expect="dataset_reply",
            limits=limits,
        )
        return msg.body

    return query


def _load_reference(cfg: Config, rt: ServiceRuntime, limits: WireLimits) -> TrainerCore | None:
    """Wait for the dataset service, fetch and cache the reference windows, build the core (None if stopped).

    The windows the method's prior scores (``methods.prior_input_for``; the actors ask the same): ADP's D_dyn
    windows, or AMP's kinematic windows of the same dataset, which the dataset service may still be building
    ('unavailable' replies are waited out like a missing service)."""
    dcfg = cfg.discriminator
    features = methods.prior_input_for(cfg) or "dynamics"  # drop_groups with kinematic: refused at config load
    query = _dataset_query(cfg, rt, limits)
    while not rt.stop.is_set():
        try:
            with Progress(transient=True) as bar:
                task = bar.add_task(f"{features} reference windows", total=dcfg.reference_cache)
                ref, stats, dataset_id, manifest = fetch_reference(
                    query,
                    n=dcfg.reference_cache,
                    chunk=dcfg.reference_chunk,
                    seed=cfg.run.seed,
                    progress=lambda got, _n, t=task: bar.update(t, completed=got),  # type: ignore[misc]
                    features=features,
                )
            break
        except tp.TransportTimeout as e:
            log.info("%s: waiting for the dataset service: %s", rt.id, e)
            rt.stop.wait(1.0)
        except tp.RemoteError as e:
            if e.error != "unavailable":
                raise
            log.info("%s: the dataset service is not ready: %s", rt.id, e.remote_message)
            rt.stop.wait(1.0)
    else:
        return None
    if features == "kinematic":
        if int(manifest.get("K", -1)) != AMP_WINDOW:
            raise ValueError(
                f"kinematic windows of dataset {dataset_id} have K={manifest.get('K')}, the actors "
                f"window kinematic features with K={AMP_WINDOW}: rebuild the sidecar with "
                f"`adp dataset-kin build DIR -K {AMP_WINDOW}`"
            )
        mask = None
    else:
        mask = mask_from_manifest(manifest, tuple(dcfg.drop_groups), ref.shape[1])
    log.info(
        "%s: %d %s reference windows of dim %d from dataset %s", rt.id, ref.shape[0], features, ref.shape[1], dataset_id
    )
    mirror = window_mirror(dcfg, features, manifest, mask, ref.shape[1], dataset_id)
    return TrainerCore(dcfg, ref, stats["mean"], stats["std"], dataset_id, mask=mask, seed=cfg.run.seed, mirror=mirror)


def run_trainer(cfg: Config, rt: ServiceRuntime, *, checkpoint_dir: str | Path | None = None) -> None:
    """Fill B_pi from the actors' window stream, train D on schedule, publish versioned weights."""
    limits = WireLimits.from_config(cfg.transport)
    # B_pi takes whatever feature_windows the actors send: under AMP their kinematic windows (ActorCore.
    # windows_message), checked against the reference's dimension (K*76) by TrainerCore.add_policy_windows.
    core = _load_reference(cfg, rt, limits)
    if core is None:
        return
    if checkpoint_dir is not None and (found := load_latest(checkpoint_dir)) is not None:
        core.load_state_dict(found[1])
        log.info("%s: resumed D version %d from %s", rt.id, core.version, found[0])
    rt.version = core.version
    latest: dict[str, Any] = {"body": core.weights_body()}
    timing = {"round_seconds_total": 0.0, "publish_bytes_total": 0.0}
    pub = tp.declare_publisher(rt.session, tp.DISC_WEIGHTS)

    def answer_weights(_req: Message) -> tuple[str, Mapping[str, Any]]:
        return "disc_weights", latest["body"]

    serve_weights = zw.MessageQueryable(
        rt.session,
        tp.DISC_WEIGHTS,
        answer_weights,
        expect="disc_weights_query",
        limits=limits,
        name=f"weights:{rt.id}",
        rejections=rt.rejections,
    )
    windows = zw.MessageSubscriber(
        rt.session,
        tp.WINDOWS_ALL,
        expect="feature_windows",
        maxsize=256,
        limits=limits,
        check=lambda m: core.check_policy_windows(m.body["windows"]),
        rejections=rt.rejections,
    )
    policy = (
        zw.MessageSubscriber(
            rt.session, tp.POLICY_WEIGHTS, expect="policy_weights", maxsize=4, limits=limits, rejections=rt.rejections
        )
        if cfg.discriminator.update_trigger == "iteration"
        else None
    )
    # one row per training round: D's loss terms, its outputs on both sides and the separation AUC (docs/
    # discriminator.md), next to its checkpoints; `adp up`'s report plots it
    rounds_log = JsonlLog(Path(checkpoint_dir) / ROUNDS_FILE) if checkpoint_dir is not None else None
    rt.add_metrics(
        lambda: {
            **flat_metrics(core.metrics(), "disc"),
            **timing,
            **{f"windows_{k}": v for k, v in windows.stats().items()},
        }
    )
    # The admin queryable runs on its own thread while this loop trains: a round and a state snapshot never
    # interleave (the snapshot is a deep copy, so the file is written outside the lock).
    lock = threading.Lock()
    ckpt_root = Path(checkpoint_dir or "runs/disc").resolve()

    def on_checkpoint(args: Mapping[str, Any]) -> dict[str, Any]:
        target = Path(str(args.get("dir", ckpt_root))).resolve()
        if not target.is_relative_to(ckpt_root):  # an admin query must not make us write anywhere on disk
            raise ValueError(f"args.dir: {target} is not under the trainer's checkpoint dir {ckpt_root}")
        with lock:
            state, version = copy.deepcopy(core.state_dict()), core.version
        return {"path": str(save_checkpoint(target, version, state, keep_last=3))}

    rt.on_admin("checkpoint", on_checkpoint)
    timing["publish_bytes_total"] += tp.publish(pub, "disc_weights", latest["body"], limits=limits)
    last_policy: list[Any] = ["", -1]  # (learner incarnation, version) of the last iteration counted

    def step() -> None:
        for item in windows.drain(64) or ([] if (x := windows.get(timeout=0.1)) is None else [x]):
            try:
                core.add_policy_windows(item.message.body["windows"])
            except Exception as e:  # the handler boundary (bad batches are refused in the callback already)
                rt.rejections.record("feature_windows", e, item.key)
        if policy is not None:
            for item in policy.drain():
                # a restarted learner (new incarnation) counts from 0 again: its first version is an iteration
                seen = (str(item.message.body.get("incarnation") or ""), int(item.message.body["version"]))
                if seen[0] != last_policy[0] or seen[1] > last_policy[1]:
                    last_policy[:] = seen
                    core.on_learner_iteration()
        if core.due():
            t0 = time.perf_counter()
            with lock:
                round_metrics = core.train_round()
                latest["body"] = core.weights_body()
            timing["round_seconds_total"] += time.perf_counter() - t0
            if rounds_log is not None:
                rounds_log.append({"version": core.version, "time": time.time(), **round_metrics})
            timing["publish_bytes_total"] += tp.publish(pub, "disc_weights", latest["body"], limits=limits)
            rt.version = core.version

    try:
        while not rt.stop.is_set():
            try:
                step()
            except Exception as e:  # the loop's boundary: count, log rate-limited, go on
                rt.rejections.record("disc_trainer_loop", e)
                rt.stop.wait(0.05)
    finally:
        for close in (windows.close, serve_weights.close, pub.undeclare, *(() if policy is None else (policy.close,))):
            close()
