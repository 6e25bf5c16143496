"""The learner's zenoh loop: rollout chunks in (``adp/rollout/*``), versioned policy weights out
(``adp/policy/weights``), checkpoints and ``metrics.jsonl`` in the run directory.

Thin by design: receive → ``LearnerCore`` → publish → count. Follows the service contract of docs/CONTRIBUTING.md:
``run(cfg, rt, run_dir=..., resume=...)`` blocks until ``rt.stop`` is set or ``run.total_steps`` is reached.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from common import methods
from common.config import Config, config_to_dict
from common.env.curriculum import state_from_stats
from common.rl.ppo import NonFiniteError
from common.store.atomic import atomic_write_bytes
from common.store.checkpoint import list_checkpoints, load_latest, save_checkpoint
from common.store.jsonl import JsonlLog
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import WireError, WireLimits
from services.learner.core import learner_for_task
from services.runtime import ServiceRuntime, flat_metrics

log = logging.getLogger(__name__)


TENSORBOARD_DIR = "tensorboard"


def tensorboard_writer(log_dir: Path) -> Any:
    """torch's SummaryWriter on ``log_dir`` (run.tensorboard); a clear error when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise RuntimeError(
            "run.tensorboard = true needs the tensorboard package: pip install 'adp[tensorboard]' "
            "(or pip install tensorboard)"
        ) from e
    log_dir.mkdir(parents=True, exist_ok=True)
    return SummaryWriter(log_dir=str(log_dir))


class LearnerService:
    """State of one learner process around its core (exposed for tests that drive it in a thread)."""

    def __init__(self, cfg: Config, rt: ServiceRuntime, run_dir: str | Path, resume: bool) -> None:
        self.cfg, self.rt = cfg, rt
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.limits = WireLimits.from_config(cfg.transport)
        self.core = learner_for_task(cfg)  # sized from the config, with the task's mirror maps
        if not resume:
            self._set_aside_previous_run()
        if resume:
            found = load_latest(self.ckpt_dir)
            if found is None:
                log.warning("%s: --resume but no loadable checkpoint in %s; starting fresh", rt.id, self.ckpt_dir)
            else:
                self.core.restore(found[1])
                log.info("%s: resumed version %d from %s", rt.id, self.core.version, found[0])
            self._cut_metrics(self.core.version)
            if found is not None and not self.core.curriculum:  # a checkpoint from before curriculum states
                self.core.curriculum = self._curriculum_from_metrics()
                log.info("%s: curriculum levels from metrics.jsonl: %s", rt.id, self.core.curriculum)
        self.paused = threading.Event()
        self.update_latency = rt.histogram(
            "update_duration_seconds",
            "time of one PPO update",
            buckets=(0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0),
        )
        self.lock = threading.Lock()  # admin handlers run on the queryable's thread
        self.last: dict[str, float] = {}
        self.metrics_log = JsonlLog(self.run_dir / "metrics.jsonl")
        self.published = {"publish_bytes_total": 0.0, "weights_published_total": 0.0, "checkpoints_total": 0.0}
        self.tensorboard = tensorboard_writer(self.run_dir / TENSORBOARD_DIR) if cfg.run.tensorboard else None

    # -- run-directory outputs --------------------------------------------------------------------------------
    def _set_aside_previous_run(self) -> None:
        """A fresh start in a run directory that holds another run's checkpoints moves them into
        ``checkpoints/previous-<timestamp>/``: rotation (keep_last) would otherwise delete this run's new files
        (their iterations are lower) and ``--resume`` would later pick the old run's newest."""
        old = list_checkpoints(self.ckpt_dir)
        if not old:
            return
        stamp = time.strftime("%Y%m%d-%H%M%S")
        dest = self.ckpt_dir / f"previous-{stamp}"
        n = 1
        while dest.exists():
            n += 1
            dest = self.ckpt_dir / f"previous-{stamp}-{n}"
        dest.mkdir(parents=True)
        for p in old:
            p.rename(dest / p.name)
        log.warning(
            "%s: fresh start (no --resume): moved %d checkpoints of a previous run to %s", self.rt.id, len(old), dest
        )

    def _cut_metrics(self, iteration: int) -> None:
        """On resume, ``metrics.jsonl`` loses every row past ``iteration`` (the crashed run's updates after its
        last checkpoint, which this process will redo) and any torn line, in one atomic rewrite: no iteration
        appears twice and a reader never sees a half-cut file."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file():
            return
        kept: list[bytes] = []
        cut = 0
        for line in path.read_bytes().splitlines():
            try:
                row = json.loads(line)
                keep = isinstance(row, dict) and int(row.get("iteration", 0)) <= iteration
            except (ValueError, TypeError, OverflowError, RecursionError):  # a torn line (crash mid-write), a
                keep = False  # non-numeric or infinite iteration (1e999 parses as inf), nesting past the stack
            if keep:
                kept.append(line)
            else:
                cut += 1
        if cut:
            atomic_write_bytes(path, b"".join(line + b"\n" for line in kept))
            log.warning(
                "%s: resumed at iteration %d: cut %d rows of %s past it (or torn)", self.rt.id, iteration, cut, path
            )

    def _curriculum_from_metrics(self) -> dict[str, float]:
        """The curriculum levels of the newest ``metrics.jsonl`` row that has any (``state_from_stats``); {} when
        none does or the file is missing. Torn or odd rows are skipped."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file():
            return {}
        for line in reversed(path.read_bytes().splitlines()):
            try:
                row = json.loads(line)
                state = state_from_stats(row) if isinstance(row, dict) else {}
            except (ValueError, TypeError, OverflowError, RecursionError):
                continue
            if state:
                return state
        return {}

    def save(self) -> Path:
        """Checkpoint now (the discriminator trainer checkpoints itself; we keep a reference to its file)."""
        # the discriminator trainer checkpoints itself beside us (methods with one: common/methods.py)
        ref = self._disc_checkpoint() if methods.spec(self.core.method).has_discriminator else None
        payload = self.core.checkpoint_payload(config=config_to_dict(self.cfg), discriminator_ref=ref)
        path = save_checkpoint(self.ckpt_dir, self.core.version, payload, keep_last=self.cfg.ppo.keep_checkpoints)
        self.published["checkpoints_total"] += 1
        log.info("%s: checkpoint %s", self.rt.id, path)
        return path

    def _disc_checkpoint(self) -> str | None:
        """Ask the discriminator trainer to checkpoint beside us: the path of its file, or None. An ack without a
        path (``result`` not a map, ``path`` not a non-empty str: the ack's generic tree lets both through) is
        counted and is no reference; the learner's own checkpoint never fails on the trainer's reply."""
        key = tp.admin_key("disc_trainer")
        try:
            acks = tp.query_all(
                self.rt.session,
                key,
                "admin",
                {"command": "checkpoint", "args": {"dir": str(self.run_dir / "disc")}},
                timeout=self.cfg.transport.query_timeout_s,
                expect="ack",
                limits=self.limits,
            )
        except (tp.TransportError, ValueError) as e:  # RemoteError, TransportTimeout, WireError (a bad reply)
            log.warning("%s: discriminator trainer did not checkpoint: %s", self.rt.id, e)
            return None
        paths: list[str] = []
        for a in acks:
            result = a.body.get("result")
            path = result.get("path") if isinstance(result, Mapping) else None
            if isinstance(path, str) and path:
                paths.append(path)
            else:
                why = f"the trainer's ack names no checkpoint path (result {str(result)[:80]})"
                self.rt.rejections.record("ack", WireError(why, "result.path"), key)
        return paths[0] if paths else None

    def _log_metrics(self, metrics: Mapping[str, float]) -> None:
        row = {
            "iteration": self.core.version,
            "time": time.time(),
            "method": self.core.method,
            "incarnation": self.core.incarnation,
            **metrics,
        }
        self.metrics_log.append(row)
        if self.tensorboard is not None:  # the same scalars, step = iteration (= policy version)
            for k, v in metrics.items():
                if isinstance(v, int | float) and math.isfinite(v):
                    self.tensorboard.add_scalar(k, float(v), global_step=self.core.version, walltime=row["time"])
            self.tensorboard.flush()  # a reader (TensorBoard, a test) sees every iteration, not every 2 minutes

    # -- admin --------------------------------------------------------------------------------------------------
    def on_checkpoint(self, args: Mapping[str, Any]) -> dict[str, Any]:
        action = args.get("action", "save")
        if action == "list":
            return {"paths": [str(p) for p in list_checkpoints(self.ckpt_dir)]}
        if action != "save":
            raise ValueError(f"args.action: expected 'save' or 'list', got {action!r}")
        with self.lock:
            return {"path": str(self.save())}

    def set_paused(self, paused: bool) -> dict[str, Any]:
        """Admin pause / resume: chunks keep being received (and aged out by the lag rule), no updates run."""
        if paused:
            self.paused.set()
        else:
            self.paused.clear()
        return {"paused": paused}

    def metrics(self) -> dict[str, float]:
        # no lock: a scrape must not wait for an update; ``last`` is swapped whole and counters are plain numbers
        out = {**flat_metrics(self.last, "learner"), **flat_metrics(self.core.metrics(), "learner"), **self.published}
        out["paused"] = float(self.paused.is_set())
        return out

    # -- loop ---------------------------------------------------------------------------------------------------
    def loop(self) -> None:
        cfg, rt, core = self.cfg, self.rt, self.core
        if cfg.ppo.num_threads > 0:
            torch.set_num_threads(cfg.ppo.num_threads)
        pub = tp.declare_publisher(rt.session, tp.POLICY_WEIGHTS)
        chunks = zw.MessageSubscriber(
            rt.session,
            tp.ROLLOUT_ALL,
            expect="rollout_chunk",
            maxsize=cfg.ppo.max_queue_chunks,
            limits=self.limits,
            check=lambda m: core.check_chunk(m.body),
            rejections=rt.rejections,
        )
        # the subscriber's counters (samples decoded, pushed out of its full queue, undecodable) are 'inbox_*':
        # as 'chunks_*' they hid the core's chunks_received_total (chunks that reached core.submit)
        rt.add_metrics(lambda: {**self.metrics(), **{f"inbox_{k}": v for k, v in chunks.stats().items()}})
        rt.on_admin("pause", lambda _a: self.set_paused(True))
        rt.on_admin("resume", lambda _a: self.set_paused(False))
        rt.on_admin("checkpoint", self.on_checkpoint)
        rt.version = core.version
        # ppo.chunks_per_update = 0 (auto): one chunk per live actor (liveliness adp/alive/actor/*), re-counted
        # before every update, so `adp scale actor N` or compose's --scale changes the batch at the next update
        actors = tp.AliveWatcher(rt.session, "actor") if cfg.ppo.chunks_per_update <= 0 else None
        live = {"actors_live": 0.0, "chunks_per_update": float(core.chunks_per_update)}
        rt.add_metrics(lambda: dict(live))
        log.info(
            "%s: device %s, chunks per update %s",
            rt.id,
            core.device,
            "auto (one per live actor)" if actors is not None else cfg.ppo.chunks_per_update,
        )
        last_pub = 0.0
        try:
            while not rt.stop.is_set():
                if actors is not None:
                    n_live = len(actors.alive())
                    if n_live and n_live != live["actors_live"]:
                        log.info("%s: %d live actors: %d chunks per update", rt.id, n_live, max(1, n_live))
                    live["actors_live"] = float(n_live)
                    core.set_chunks_per_update(n_live)
                    live["chunks_per_update"] = float(core.chunks_per_update)
                if time.monotonic() - last_pub > cfg.ppo.republish_s:  # joining actors need version v too
                    self._publish(pub)
                    last_pub = time.monotonic()
                items = chunks.drain(64) or ([] if (x := chunks.get(timeout=0.1)) is None else [x])
                with self.lock:
                    for item in items:
                        try:
                            core.submit(item.message.body)
                        except Exception as e:  # the handler boundary: counted by kind and class, go on
                            rt.rejections.record("rollout_chunk", e, item.key)
                    if self.paused.is_set() or not core.ready():
                        continue
                    try:
                        with self.update_latency.time():
                            metrics = core.update()
                    except NonFiniteError:  # parameters non-finite: nothing sane is left to train or publish
                        raise
                    except Exception as e:  # any other failure of one update: counted, the loop goes on
                        rt.rejections.record("learner_update", e)
                        continue
                    if metrics.get("learner/batch_skipped"):  # every PPO step non-finite: dropped, counted, go on
                        log.warning(
                            "%s: a batch had no finite PPO step; skipped (%d so far), version stays %d",
                            rt.id,
                            core.counters["batches_skipped_nonfinite"],
                            core.version,
                        )
                        continue
                    # an update whose chunks finished no episode has no episode/* keys: keep the last known
                    # ones so status and /metrics do not lose the return and length between episodes
                    episode = {k: v for k, v in self.last.items() if k.startswith("episode/")}
                    self.last = {**episode, **metrics}
                    rt.version = core.version
                try:
                    self._publish(pub)
                    last_pub = time.monotonic()
                    self._log_metrics(metrics)
                    every = cfg.ppo.checkpoint_every
                    if every > 0 and core.version % every == 0:
                        with self.lock:
                            self.save()
                except Exception as e:  # e.g. a full disk: counted and logged, training goes on
                    rt.rejections.record("learner_outputs", e)
                if core.counters["env_steps"] >= cfg.run.total_steps:
                    log.info("%s: %d env steps reached, stopping", rt.id, core.counters["env_steps"])
                    break
        finally:
            chunks.close()
            if actors is not None:
                actors.close()
            if self.tensorboard is not None:
                self.tensorboard.close()
            with self.lock:
                try:
                    self.save()
                except Exception:  # a failing final checkpoint must not hide why the loop ended
                    log.exception("%s: final checkpoint failed", rt.id)
            pub.undeclare()

    def _publish(self, pub: Any) -> None:
        with self.lock:
            body = self.core.export_weights()
        self.published["publish_bytes_total"] += tp.publish(pub, "policy_weights", body, limits=self.limits)
        self.published["weights_published_total"] += 1


def run(
    cfg: Config, rt: ServiceRuntime, *, run_dir: str | Path = "runs/default", resume: bool = False, **_: Any
) -> None:
    """Run the learner until ``rt.stop`` is set or ``run.total_steps`` env steps have been consumed."""
    LearnerService(cfg, rt, run_dir, resume).loop()
