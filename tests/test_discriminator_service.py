"""Discriminator roles: the cores in-process, then trainer + two reward replicas over a real embedded router."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import zenoh

from common.config import Config, DiscriminatorConfig, load_config
from common.env import symmetry
from common.prior.discriminator import separation_auc
from common.prior.features import XI_DIM, XI_LAYOUT
from common.store.checkpoint import load_checkpoint
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import Message
from common.wire.messages import encode
from common.wire.transport import RemoteError
from services.discriminator.client import RewardClient
from services.discriminator.core import (
    BadWindows,
    RewardCore,
    TrainerCore,
    fetch_reference,
    mask_from_manifest,
    weights_body,
    window_mirror,
)
from services.discriminator.service import run
from services.runtime import ServiceRuntime

K, W = 2, 2 * XI_DIM  # tiny windows: K = 2 frames of xi (44 values)
WAIT = 60.0  # generous: the 2-core CI machine is shared


def small(**kw: Any) -> DiscriminatorConfig:
    base: dict[str, Any] = dict(
        hidden=(32, 32),
        lambda_gp=0.1,
        lr=3e-3,
        weight_decay=0.0,
        batch_size=128,
        input_clip=0.0,
        replay_capacity=4096,
        min_policy_windows=256,
        windows_per_update=256,
        updates_per_round=25,
        reference_cache=2048,
        reference_chunk=1000,
        precision="fp32",
    )  # auto probes per process: trainer and replica could differ
    base.update(kw)
    return dataclasses.replace(DiscriminatorConfig(), **base)


def ref_like(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.normal(0.5, 0.5, size=(n, W)).astype(np.float32)


def policy_like(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.normal(-0.5, 0.5, size=(n, W)).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# In-process cores


def test_trainer_core_trains_on_window_trigger_and_replica_serves_its_weights() -> None:
    rng = np.random.default_rng(0)
    ref = ref_like(rng, 2048)
    core = TrainerCore(small(), ref, ref.mean(0), ref.std(0), "ds-1")
    assert core.version == 0 and not core.due()
    core.add_policy_windows(policy_like(rng, 200))
    assert not core.due()  # 200 < min_policy_windows = 256
    core.add_policy_windows(policy_like(rng, 100))
    assert core.due()  # 300 new windows >= windows_per_update = 256
    for _ in range(6):
        m = core.train_round()
        core.add_policy_windows(policy_like(rng, 256))
    assert core.version == 6 and m["disc/d_ref_mean"] > 0.5 and m["disc/d_policy_mean"] < -0.5
    replica = RewardCore(small(), "r0")
    assert replica.load_weights(core.weights_body())
    assert not replica.load_weights(weights_body(core.trainer.disc, version=3, dataset_id="ds-1", reward_scale=1.0))
    probe = ref_like(rng, 256)
    r_ref, d_ref, v = replica.rewards(probe)
    r_pol, _, _ = replica.rewards(policy_like(rng, 256))
    assert v == 6 and r_ref.mean() > r_pol.mean() + 0.3
    np.testing.assert_array_equal(d_ref, core.trainer.score(probe))  # the replica scores exactly as the trainer


def test_symmetry_augmentation_gives_d_both_sides_of_the_mirror() -> None:
    """Reference windows all drift one way (v_y > 0 in every step), the policy's are their exact mirrors: without
    augmentation D tells them apart at once (AUC -> 1); with ``discriminator.symmetry_augment`` both batches hold
    the same mirror-closed distribution and D cannot (AUC stays near 0.5)."""
    dim = 8 * XI_DIM
    mirror = symmetry.window(dim)
    vy = np.zeros(dim, np.float32)
    vy[[k * XI_DIM + XI_LAYOUT["v_com_h"].start + 1 for k in range(8)]] = 1.0
    aucs = {}
    for augment in (False, True):
        rng = np.random.default_rng(5)
        ref = (rng.normal(0.0, 0.5, size=(2048, dim)) + vy).astype(np.float32)
        core = TrainerCore(small(), ref, ref.mean(0), ref.std(0), "ds", mirror=mirror if augment else None, seed=1)
        for _ in range(4):
            core.add_policy_windows(mirror((rng.normal(0.0, 0.5, size=(256, dim)) + vy).astype(np.float32)))
            core.train_round()
        # held-out windows of each side (D may memorise some of the finite training sets, not fresh draws)
        fresh = (rng.normal(0.0, 0.5, size=(2, 1024, dim)) + vy).astype(np.float32)
        d_ref, d_pol = core.trainer.score(fresh[0]), core.trainer.score(mirror(fresh[1]))
        aucs[augment] = separation_auc(torch.from_numpy(d_ref), torch.from_numpy(d_pol))
    print("held-out AUC without / with augmentation:", aucs)
    assert aucs[False] > 0.95 and abs(aucs[True] - 0.5) < 0.1, aucs
    with pytest.raises(ValueError, match="mirror"):
        TrainerCore(small(), ref, ref.mean(0), ref.std(0), "ds", mirror=symmetry.window(2 * XI_DIM))


def test_window_mirror_refuses_a_one_sided_mask_and_a_foreign_layout() -> None:
    dim = 8 * XI_DIM
    on = small(symmetry_augment=True)
    assert window_mirror(small(symmetry_augment=False), "dynamics", {}, None, dim) is None  # off
    assert window_mirror(on, "dynamics", {}, None, dim) is not None
    both = mask_from_manifest({}, ("contact_force",), dim)  # both feet: mirror-closed
    assert window_mirror(dataclasses.replace(on, drop_groups=("contact_force",)), "dynamics", {}, both, dim)
    left = mask_from_manifest({}, ("f_L_h",), dim)
    with pytest.raises(ValueError, match="drop both sides"):
        window_mirror(dataclasses.replace(on, drop_groups=("f_L_h",)), "dynamics", {}, left, dim)
    foreign = {"xi_layout": {"v_com_h": [0, 3], "c_L": [3, 4]}}
    with pytest.raises(ValueError, match="feature layout"):
        window_mirror(on, "dynamics", foreign, None, dim)
    assert window_mirror(on, "kinematic", {}, None, 2 * 76) is not None


def test_replica_adopts_a_restarted_trainer_whatever_its_version() -> None:
    """Versions restart with the trainer process: its new incarnation's v0 replaces the old one's v5."""
    rng = np.random.default_rng(3)
    ref = ref_like(rng, 256)
    old, new = (TrainerCore(small(), ref, ref.mean(0), ref.std(0), "ds") for _ in range(2))
    assert old.incarnation != new.incarnation
    old.version = 5
    replica = RewardCore(small(), "r0")
    assert replica.load_weights(old.weights_body()) and replica.version == 5
    assert not replica.load_weights({**old.weights_body(), "version": 4})  # same trainer, older: stale
    assert replica.load_weights(new.weights_body())  # restarted trainer, version 0: adopted
    assert (replica.version, replica.incarnation) == (0, new.incarnation)
    assert replica.metrics()["weights_stale_total"] == 1


def test_iteration_trigger() -> None:
    rng = np.random.default_rng(1)
    ref = ref_like(rng, 512)
    core = TrainerCore(small(update_trigger="iteration"), ref, ref.mean(0), ref.std(0), "ds")
    core.add_policy_windows(policy_like(rng, 1000))
    assert not core.due()  # no learner iteration yet, however many windows arrive
    core.on_learner_iteration()
    assert core.due()
    core.train_round()
    assert not core.due()


def test_bad_windows_named_and_counted() -> None:
    replica = RewardCore(small(max_reward_batch=8), "r0")
    kind, body = replica.handle({"request_id": "a", "windows": np.zeros((2, W), np.float32)})
    assert kind == "error" and body["error"] == "unavailable"  # no weights yet
    ref = ref_like(np.random.default_rng(2), 64)
    replica.load_weights(TrainerCore(small(), ref, ref.mean(0), ref.std(0), "ds").weights_body())
    nan = np.zeros((2, W), np.float32)
    nan[1, 3] = np.inf
    for windows, problem in [
        (np.zeros((2, W + 1)), "window_size"),
        (np.zeros((9, W)), "batch_size"),
        (nan, "non_finite"),
        (np.zeros(W), "shape"),
    ]:
        with pytest.raises(BadWindows, match="windows") as e:
            replica.handle({"request_id": "a", "windows": windows})
        assert e.value.problem == problem and e.value.field == "windows"
    m = replica.metrics()
    assert (m["bad_window_size_total"], m["bad_batch_size_total"], m["bad_non_finite_total"]) == (1, 1, 1)
    kind, body = replica.handle({"request_id": "b", "windows": np.zeros((8, W), np.float32)})
    assert kind == "reward_reply" and body["rewards"].shape == (8,) and body["replica_id"] == "r0"


def test_fetch_reference_checks_dataset_id_and_mask_from_manifest() -> None:
    rng = np.random.default_rng(3)

    def dataset(ids: dict[str, str]) -> Any:
        def query(body: dict[str, Any]) -> dict[str, Any]:
            what = body["what"]
            out: dict[str, Any] = {"what": what, "dataset_id": ids.get(what, "ds-A")}
            if what == "manifest":
                out["manifest"] = {"id": "ds-A", "K": K}
            elif what == "stats":
                out["stats"] = {"mean": np.zeros(W), "std": np.ones(W)}
            else:
                out["windows"] = ref_like(rng, body["n"])
            return out

        return query

    seen: list[int] = []
    w, stats, did, man = fetch_reference(dataset({}), n=2500, chunk=1000, progress=lambda g, n: seen.append(g))
    assert w.shape == (2500, W) and did == "ds-A" and seen == [1000, 2000, 2500]
    with pytest.raises(ValueError, match="ds-B"):
        fetch_reference(dataset({"windows": "ds-B"}), n=10, chunk=10)
    mask = mask_from_manifest(man, ("contact_indicator",), W)
    assert mask is not None and mask.sum() == W - 2 * K  # c_L, c_R dropped in each of the K frames
    assert not mask[XI_LAYOUT["c_L"].start] and not mask[XI_DIM + XI_LAYOUT["c_R"].start]


# ---------------------------------------------------------------------------------------------------------------
# Over the real embedded router


@pytest.fixture()
def router() -> Iterator[str]:
    with tp.EmbeddedRouter() as r:
        yield r.endpoint


def net_cfg(endpoint: str) -> Config:
    cfg = load_config(overrides=[f'transport.connect=["{endpoint}"]', "transport.query_timeout_s=5.0"])
    return dataclasses.replace(cfg, discriminator=small())


class Service:
    """One service (its own session through the router) running ``run`` on a thread."""

    def __init__(self, cfg: Config, role: str, rt_role: str, sid: str, endpoint: str, **options: Any) -> None:
        self.rt = ServiceRuntime(cfg, role=rt_role, instance_id=sid, connect=[endpoint])
        self.thread = threading.Thread(target=run, args=(cfg, self.rt), kwargs={"role": role, **options}, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.rt.stop.set()
        self.thread.join(timeout=WAIT)
        assert not self.thread.is_alive()
        self.rt.close()


def serve_dataset(session: zenoh.Session) -> zw.MessageQueryable:
    """A stand-in for the dataset service's queryable (same schema): reference-like windows."""
    rng = np.random.default_rng(5)

    def handle(req: Message) -> tuple[str, dict[str, Any]]:
        what = req.body["what"]
        out: dict[str, Any] = {"what": what, "dataset_id": "ds-test"}
        if what == "manifest":
            out["manifest"] = {"id": "ds-test", "K": K}
        elif what == "stats":
            out["stats"] = {"mean": np.full(W, 0.5), "std": np.full(W, 0.5)}
        else:
            out["windows"] = ref_like(rng, int(req.body["n"]))
        return "dataset_reply", out

    return zw.MessageQueryable(session, tp.DATASET_QUERY, handle, expect="dataset_query")


def test_trainer_and_two_replicas_over_router(router: str, tmp_path: Path) -> None:
    cfg = net_cfg(router)
    side = tp.open_session(cfg.transport)  # the test's own session: dataset stand-in, actor and reward client
    services: list[Service] = []
    try:
        dataset = serve_dataset(side)
        services.append(Service(cfg, "trainer", "disc_trainer", "trainer-0", router, checkpoint_dir=tmp_path / "disc"))
        replicas = {sid: Service(cfg, "reward", "reward", sid, router) for sid in ("rep-a", "rep-b")}
        services += replicas.values()
        client = RewardClient(side, cfg, client_id="test")
        assert client.wait_for_replicas(2, WAIT)
        rng = np.random.default_rng(6)

        def query_until(pred: Any, what: str) -> tuple[np.ndarray, int, set[str]]:
            seen: set[str] = set()
            deadline = threading.Event()
            timer = threading.Timer(WAIT, deadline.set)
            timer.start()
            try:
                while not deadline.is_set():
                    r, d, v = client.rewards(ref_like(rng, 64))
                    seen.add(client.last_replica)
                    assert r.shape == d.shape == (64,) and np.all((r >= 0) & (r <= 1))
                    if pred(v, seen):
                        return r, v, seen
                    # an actor's window stream keeps the trainer going
                    tp.put_msg(
                        side,
                        tp.windows_key("actor-0"),
                        "feature_windows",
                        {"actor_id": "actor-0", "seq": 0, "windows": policy_like(rng, 256)},
                    )
            finally:
                timer.cancel()
            raise AssertionError(f"timed out waiting for {what}")

        # both replicas answer (round-robin over liveliness), and the trainer's D versions reach them
        _, v, seen = query_until(lambda v, s: s == {"rep-a", "rep-b"}, "both replicas to answer")
        _, v, _ = query_until(lambda v, s: v >= 4, "D version 4")

        # on-demand checkpoints while windows keep the trainer training (admin thread vs. its loop, one lock);
        # only under its checkpoint dir
        for i in range(3):
            tp.put_msg(
                side,
                tp.windows_key("actor-0"),
                "feature_windows",
                {"actor_id": "actor-0", "seq": i, "windows": policy_like(rng, 256)},
            )
            acks = tp.query_all(
                side,
                tp.admin_key("disc_trainer"),
                "admin",
                {"command": "checkpoint", "args": {"dir": str(tmp_path / "disc" / "on-demand")}},
                timeout=WAIT,
                expect="ack",
            )
            saved = load_checkpoint(acks[0].body["result"]["path"])  # digest checked: written whole
            assert saved["version"] == saved["iteration"] >= 4 and saved["dataset_id"] == "ds-test"
        for bad_dir in (tmp_path / "elsewhere", tmp_path / "disc" / ".." / "escape"):
            with pytest.raises(RemoteError, match="args.dir") as err:
                tp.query_all(
                    side,
                    tp.admin_key("disc_trainer"),
                    "admin",
                    {"command": "checkpoint", "args": {"dir": str(bad_dir)}},
                    timeout=WAIT,
                    expect="ack",
                )
            assert err.value.error == "bad_request"
        assert not (tmp_path / "elsewhere").exists() and not (tmp_path / "escape").exists()
        r_ref, _, _ = client.rewards(ref_like(rng, 256))
        r_pol, _, _ = client.rewards(policy_like(rng, 256))
        assert r_ref.mean() > r_pol.mean() + 0.2, (r_ref.mean(), r_pol.mean())

        # bad input: an error reply naming the problem, counted; the replica keeps serving
        for windows, text in [
            (np.zeros((4, W + 3), np.float32), "window size"),
            (np.zeros((cfg.discriminator.max_reward_batch + 1, W), np.float32), "outside"),
        ]:
            with pytest.raises(RemoteError, match=text) as e:
                tp.query_msg(
                    side,
                    tp.reward_key("rep-a"),
                    "reward_request",
                    {"request_id": "x", "windows": windows},
                    timeout=WAIT,
                    expect="reward_reply",
                )
            assert e.value.error == "bad_request" and e.value.field == "windows"
        nan = np.zeros((4, W), np.float32)
        nan[0, 0] = np.nan
        raw = encode("reward_request", {"request_id": "x", "windows": nan}, validate_body=False)  # forged on purpose
        reply = next(iter(side.get(tp.reward_key("rep-a"), payload=raw, timeout=WAIT)))
        with pytest.raises(RemoteError, match="non-finite"):
            tp._reply_message("k", reply, ("reward_reply",), None)
        m = replicas["rep-a"].rt.metrics()
        assert m["bad_window_size_total"] == 1 and m["bad_batch_size_total"] == 1
        assert m["queries_bad_requests_total"] >= 3
        r, _, _ = client.rewards(ref_like(rng, 8))  # still serving

        # stop one replica mid-run: every later query is answered by the other, with no error surfacing
        replicas["rep-b"].stop()
        services.remove(replicas["rep-b"])
        answered = set()
        for _ in range(8):
            r, _, _ = client.rewards(ref_like(rng, 32))
            answered.add(client.last_replica)
        assert answered == {"rep-a"}

        # a replica joining later is used without restarting anything
        services.append(Service(cfg, "reward", "reward", "rep-c", router))
        _, _, seen = query_until(lambda v, s: "rep-c" in s, "the new replica to answer")
        tm = services[0].rt.metrics()
        assert tm["version"] >= 4 and tm["policy_windows_total"] > 0 and "loss_ref" in tm
        client.close()
        dataset.close()
    finally:
        for s in services:
            s.stop()
        side.close()


def test_trainer_on_the_real_dataset_service(router: str, quick_dataset: Path) -> None:
    from common.reference.dataset import ReferenceDataset
    from services.dataset.service import run as run_dataset

    ds = ReferenceDataset(quick_dataset)
    cfg = net_cfg(router)
    cfg = dataclasses.replace(cfg, discriminator=small(drop_groups=("contact_indicator",), reference_cache=3000))
    side = tp.open_session(cfg.transport)
    rt_ds = ServiceRuntime(cfg, role="dataset", instance_id="dataset-0", connect=[router])
    t_ds = threading.Thread(target=run_dataset, args=(cfg, rt_ds), kwargs={"dataset": ds}, daemon=True)
    t_ds.start()
    services: list[Service] = []
    try:
        services.append(Service(cfg, "trainer", "disc_trainer", "trainer-0", router))
        services.append(Service(cfg, "reward", "reward", "rep-a", router))
        client = RewardClient(side, cfg, client_id="test")
        assert client.wait_for_replicas(1, WAIT)
        assert tp.wait_for_queryable(side, tp.reward_key("rep-a"), WAIT)  # the replica holds weights
        w = ds.sample(np.random.default_rng(0), 100)[0].astype(np.float32)
        r, d, v = client.rewards(w)
        assert r.shape == (100,) and v >= 0
        weights = tp.query_msg(side, tp.DISC_WEIGHTS, "disc_weights_query", {}, timeout=WAIT, expect="disc_weights")
        assert weights.body["dataset_id"] == ds.id  # trained against the dataset the manifest names
        # the ablation mask came from the real manifest layout: c_L, c_R dropped in each of the K frames
        assert weights.body["buffers"]["keep_mask"].sum() == ds.K * (XI_DIM - 2)
        assert services[0].rt.metrics()["replay_size"] == 0  # no actor yet: D waits, rewards still flow
        client.close()
    finally:
        for s in services:
            s.stop()
        rt_ds.stop.set()
        t_ds.join(timeout=WAIT)
        rt_ds.close()
        side.close()


def test_client_skips_a_hung_and_a_malformed_replica_within_its_budget(router: str) -> None:
    """Three live replica keys: one holds every query without ever answering (a real zenoh queryable), one
    answers garbage bytes, one is a real RewardCore. Every batch still gets its rewards, each within the total
    query timeout, because an attempt gets only total / reward_retries of it (old: the hung replica took all)."""
    cfg = load_config(
        overrides=[f'transport.connect=["{router}"]', "transport.query_timeout_s=4.0", "discriminator.reward_retries=3"]
    )
    cfg = dataclasses.replace(cfg, discriminator=dataclasses.replace(small(), reward_retries=3))
    replicas = tp.open_session(cfg.transport)
    side = tp.open_session(cfg.transport)
    held: list[zenoh.Query] = []  # kept alive: a dropped query object would end the query at once
    rng = np.random.default_rng(7)
    ref = ref_like(rng, 256)
    core = RewardCore(cfg.discriminator, "rep-ok")
    core.load_weights(TrainerCore(cfg.discriminator, ref, ref.mean(0), ref.std(0), "ds").weights_body())
    served = [
        replicas.declare_queryable(tp.reward_key("rep-hung"), held.append),
        replicas.declare_queryable(
            tp.reward_key("rep-bad"), lambda q: q.reply(tp.reward_key("rep-bad"), b"\x93not-a-message")
        ),
    ]
    good = zw.MessageQueryable(
        replicas, tp.reward_key("rep-ok"), lambda req: core.handle(req.body), expect="reward_request"
    )
    tokens = [tp.declare_alive(replicas, "reward", rid) for rid in ("rep-hung", "rep-bad", "rep-ok")]
    client = RewardClient(side, cfg, client_id="t")
    try:
        assert client.wait_for_replicas(3, WAIT)
        assert client.attempt_timeout() == pytest.approx(4.0 / 3)
        for _ in range(3):  # round-robin: each of the three keys comes first once
            t0 = time.monotonic()
            r, _, v = client.rewards(ref_like(rng, 16))
            elapsed = time.monotonic() - t0
            assert r.shape == (16,) and v == 0 and client.last_replica == "rep-ok"
            assert elapsed < 3.0, elapsed  # at most one hung attempt (1.33 s); the whole budget was 4 s
        assert held, "the hung replica never saw a query"
        assert client.counters["bad_replies_total"] >= 1 and client.counters["failures_total"] == 0
    finally:
        client.close()
        for t in tokens:
            t.undeclare()
        good.close()
        for q in served:
            q.undeclare()
        held.clear()
        side.close()
        replicas.close()
