"""The actor service over a real embedded zenoh router (loopback, no multicast): liveliness token, weights in,
chunks out with the weights' version, bad weights counted while it keeps serving, clean stop; and the
``adp serve actor`` process shutting down cleanly on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, load_config
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from services.actor.core import ActorCore
from services.actor.service import actor_seed, run
from services.discriminator.core import weights_body
from services.discriminator.service import run as run_discriminator
from services.learner.core import learner_for_task, policy_dims
from services.runtime import ServiceRuntime

WAIT = 120.0  # generous: the 2-core CI machine is shared
OVERRIDES = [
    "ppo.method=vanilla",
    "ppo.actor_hidden=[32, 32]",
    "ppo.critic_hidden=[32, 32]",
    "env.num_envs=2",
    "env.rollout_steps=4",
    "transport.query_timeout_s=5.0",
]


@pytest.fixture()
def router() -> Iterator[str]:
    with tp.EmbeddedRouter() as r:
        yield r.endpoint


def _cfg(endpoint: str) -> Config:
    return load_config(overrides=[*OVERRIDES, f'transport.connect=["{endpoint}"]'])


def _weights(cfg: Config) -> dict:
    obs_dim, critic_dim, action_dim = policy_dims(cfg)
    core = learner_for_task(cfg)
    return core.export_weights()


def _next_chunk(side: object, pub_key: str, weights: dict, chunks: zw.MessageSubscriber) -> dict:
    """Put ``weights`` until a chunk arrives (a put before the actor subscribed is lost, so repeat)."""
    deadline = WAIT
    while deadline > 0:
        tp.put_msg(side, pub_key, "policy_weights", weights)  # type: ignore[arg-type]
        item = chunks.get(timeout=1.0)
        if item is not None:
            return item.message.body
        deadline -= 1.0
    raise AssertionError("no rollout chunk from the actor")


def test_actor_service_streams_chunks_and_stops_cleanly(router: str) -> None:
    cfg = _cfg(router)
    side = tp.open_session(cfg.transport, connect=[router])
    watcher = tp.AliveWatcher(side, "actor")
    chunks = zw.MessageSubscriber(side, tp.ROLLOUT_ALL, expect="rollout_chunk", maxsize=16)
    rt = ServiceRuntime(cfg, role="actor", instance_id="actor-t0", connect=[router])
    thread = threading.Thread(target=run, args=(cfg, rt), daemon=True)
    thread.start()
    try:
        assert watcher.wait_for(lambda s: ("actor", "actor-t0") in s, WAIT)
        w = _weights(cfg)
        body = _next_chunk(side, tp.POLICY_WEIGHTS, w, chunks)
        assert body["actor_id"] == "actor-t0" and body["policy_version"] == w["version"]
        assert body["obs"].shape[:2] == (4, 2)
        # unusable weights (wrong obs size) are counted; the actor keeps streaming with its policy
        bad = dict(
            w,
            version=w["version"] + 1,
            params={**w["params"], "mean_net.0.weight": w["params"]["mean_net.0.weight"][:, :-1]},
        )
        tp.put_msg(side, tp.POLICY_WEIGHTS, "policy_weights", bad)
        assert tp.wait_until(lambda: rt.metrics().get("weights_rejected_total", 0.0) >= 1.0, WAIT)
        later = chunks.get(timeout=WAIT)
        assert later is not None and later.message.body["policy_version"] == w["version"]
        assert later.message.body["seq"] > body["seq"]
        assert rt.metrics()["chunks_total"] >= 2
    finally:
        rt.stop.set()  # what SIGTERM does (ServiceRuntime.install_signal_handlers)
        thread.join(timeout=WAIT)
        alive = thread.is_alive()
        rt.close()
    assert not alive
    assert watcher.wait_for(lambda s: ("actor", "actor-t0") not in s, WAIT)  # token gone
    chunks.close()
    watcher.close()
    side.close()


def test_actor_seed_is_stable_and_differs_per_actor() -> None:
    import hashlib

    # the first 4 bytes of sha256("0:actor-a"), little-endian, top bit cleared; computed independently here
    expected = int.from_bytes(hashlib.sha256(b"0:actor-a").digest()[:4], "little") % 2**31
    assert actor_seed(0, "actor-a") == expected == actor_seed(0, "actor-a")
    seeds = {actor_seed(0, f"actor-{i}") for i in range(8)} | {actor_seed(1, "actor-a")}
    assert len(seeds) == 9 and all(0 <= s < 2**31 for s in seeds)
    # two replicas of one compose service (same config, other ids) act differently from the first step on
    cfg = load_config(overrides=OVERRIDES)
    acts = []
    for aid in ("actor-a", "actor-b"):
        core = ActorCore(cfg, aid, seed=actor_seed(cfg.env.seed, aid))
        core.init_policy(0)  # the same policy for both
        acts.append(core.rollout(2)["actions"])
        core.close()
    assert not np.allclose(acts[0], acts[1])


def _chunk_where(side: object, weights: dict, chunks: zw.MessageSubscriber, pred: object) -> dict:
    """Put ``weights`` about once a second until a chunk satisfying ``pred`` arrives (earlier ones skipped)."""
    for _ in range(int(WAIT)):
        tp.put_msg(side, tp.POLICY_WEIGHTS, "policy_weights", weights)  # type: ignore[arg-type]
        item = chunks.get(timeout=1.0)
        while item is not None:
            if pred(item.message.body):  # type: ignore[operator]
                return item.message.body
            item = chunks.get(timeout=0.0)
    raise AssertionError("no matching rollout chunk from the actor")


def test_actor_adopts_a_restarted_learner_whatever_its_version(router: str) -> None:
    """A learner restarted from scratch publishes version 0 again under a new incarnation: the actor that acted
    with the old learner's version 0 loads it (same version, other weights) and tags its chunks with it."""
    cfg = _cfg(router)
    side = tp.open_session(cfg.transport, connect=[router])
    chunks = zw.MessageSubscriber(side, tp.ROLLOUT_ALL, expect="rollout_chunk", maxsize=16)
    rt = ServiceRuntime(cfg, role="actor", instance_id="actor-r0", connect=[router])
    thread = threading.Thread(target=run, args=(cfg, rt), daemon=True)
    thread.start()
    try:
        old, new = _weights(cfg), _weights(cfg)
        assert old["incarnation"] != new["incarnation"] and old["version"] == new["version"] == 0
        got = _chunk_where(side, old, chunks, lambda b: True)
        assert got["policy_incarnation"] == old["incarnation"]
        got = _chunk_where(side, new, chunks, lambda b: b["policy_incarnation"] == new["incarnation"])
        assert got["policy_version"] == 0
    finally:
        rt.stop.set()
        thread.join(timeout=WAIT)
        alive = thread.is_alive()
        rt.close()
        chunks.close()
        side.close()
    assert not alive


def test_actor_quota_below_the_learners_batch_still_makes_progress(router: str, tmp_path: Path) -> None:
    """One actor allowed 1 chunk per policy version, a learner needing 3 chunks per update: the learner's idle
    re-publish of its weights resets the actor's quota, so versions keep coming (it used to deadlock at 0)."""
    from services.learner.service import run as run_learner

    cfg = load_config(
        overrides=[
            *OVERRIDES,
            f'transport.connect=["{router}"]',
            "env.chunks_per_version=1",
            "ppo.chunks_per_update=3",
            "ppo.max_policy_lag=0",
            "ppo.republish_s=0.2",
            "ppo.checkpoint_every=0",
            "ppo.num_threads=1",
        ]
    )
    rts = [
        ServiceRuntime(cfg, role="learner", instance_id="learner-q", connect=[router]),
        ServiceRuntime(cfg, role="actor", instance_id="actor-q", connect=[router]),
    ]
    threads = [
        threading.Thread(target=run_learner, args=(cfg, rts[0]), kwargs={"run_dir": tmp_path}, daemon=True),
        threading.Thread(target=run, args=(cfg, rts[1]), daemon=True),
    ]
    for t in threads:
        t.start()
    try:
        assert tp.wait_until(lambda: rts[0].version >= 2, WAIT), rts[1].metrics()  # 2 updates = 6 chunks
        m = rts[1].metrics()
        assert m["quota_resets_total"] >= 4  # 6 chunks, only 2 of them (one per version) without a reset
    finally:
        for rt in rts:
            rt.stop.set()
        for t in threads:
            t.join(timeout=WAIT)
        for rt in rts:
            rt.close()


def test_adp_serve_actor_exits_on_sigterm(router: str) -> None:
    cfg = _cfg(router)
    side = tp.open_session(cfg.transport, connect=[router])
    watcher = tp.AliveWatcher(side, "actor")
    args = [sys.executable, "-m", "cli.main", "serve", "actor", "--connect", router, "--id", "actor-p0"]
    for o in OVERRIDES:
        args += ["--set", o]
    proc = subprocess.Popen(
        args,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        assert watcher.wait_for(lambda s: ("actor", "actor-p0") in s, WAIT), "actor never declared its token"
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=WAIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, out
    assert "stopped after" in out
    assert watcher.wait_for(lambda s: ("actor", "actor-p0") not in s, WAIT)
    watcher.close()
    side.close()


def test_adp_actor_asks_a_reward_replica_and_streams_windows(router: str) -> None:
    """ADP end to end: a real reward replica (service thread) holding D weights; the actor's chunk carries the
    replica's r^D and D version, and its full windows reach the trainer's key."""
    from common.prior.discriminator import Discriminator
    from common.prior.features import XI_DIM

    # fp32: under 'auto' the replica's start-up probe may pick bf16 on a busy CPU, 4e-4 off the fp32 recomputation
    cfg = load_config(
        overrides=[
            *OVERRIDES,
            "ppo.method=adp",
            "discriminator.hidden=[16]",
            "discriminator.precision=fp32",
            f'transport.connect=["{router}"]',
        ]
    )
    W = cfg.dataset.window * XI_DIM
    torch.manual_seed(0)
    disc = Discriminator(np.zeros(W), np.ones(W), hidden=(16,))
    dw = weights_body(disc, version=3, dataset_id="ds-test", reward_scale=1.0)
    side = tp.open_session(cfg.transport, connect=[router])
    chunks = zw.MessageSubscriber(side, tp.ROLLOUT_ALL, expect="rollout_chunk", maxsize=16)
    windows = zw.MessageSubscriber(side, tp.WINDOWS_ALL, expect="feature_windows", maxsize=16)
    rts = [
        ServiceRuntime(cfg, role="reward", instance_id="rep-0", connect=[router]),
        ServiceRuntime(cfg, role="actor", instance_id="actor-adp", connect=[router]),
    ]
    threads = [
        threading.Thread(target=run_discriminator, args=(cfg, rts[0]), kwargs={"role": "reward"}, daemon=True),
        threading.Thread(target=run, args=(cfg, rts[1]), daemon=True),
    ]
    for t in threads:
        t.start()
    try:
        w = _weights(cfg)
        got = None
        for _ in range(int(WAIT)):
            tp.put_msg(side, tp.DISC_WEIGHTS, "disc_weights", dw)
            tp.put_msg(side, tp.POLICY_WEIGHTS, "policy_weights", w)
            item = chunks.get(timeout=1.0)
            while item is not None and not item.message.body["window_valid"].any():
                item = chunks.get(timeout=1.0)  # K = 8 > 4 steps: the first chunks hold only padded windows
            if item is not None:
                got = item.message.body
                break
        assert got is not None, "no ADP chunk with a real window"
        assert got["d_version"] == 3 and got["reward_terms"]["prior/adp"].shape == (4, 2)
        win = got["windows"].reshape(8, -1)
        d = disc.score(win)
        expected = np.where(got["window_valid"].reshape(-1), np.maximum(0.0, 1 - (d - 1) ** 2 / 4), 0.0)
        np.testing.assert_allclose(got["reward_terms"]["prior/adp"].reshape(-1), expected, atol=1e-5)
        fw = windows.get(timeout=WAIT)
        assert fw is not None and fw.message.body["actor_id"] == "actor-adp"
        assert fw.message.body["windows"].shape[1] == W
    finally:
        for rt in rts:
            rt.stop.set()
        for t in threads:
            t.join(timeout=WAIT)
        for rt in rts:
            rt.close()
        chunks.close()
        windows.close()
        side.close()
