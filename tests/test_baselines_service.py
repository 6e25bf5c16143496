"""The paper's baselines through the distributed system, over a real embedded zenoh router (loopback, no
multicast): the dataset service serves the AMP kinematic windows (built on first use) and the Dynamics Reward
clusters; the discriminator trainer trains AMP's D on kinematic windows and a reward replica scores 152-dim
(K = 2 x 76) windows; a dynamics_reward actor gets its clusters over zenoh; ``adp experiment run`` trains a preset."""

from __future__ import annotations

import shutil
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import Config, load_config
from common.prior.dynamics_reward import DynamicsRewardModel, commands_from_windows
from common.prior.features import KIN_DIM, XI_DIM
from common.reference.dataset import ReferenceDataset
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import WireError
from common.wire.messages import decode, encode
from services.runtime import ServiceRuntime

WAIT = 120.0  # generous: the 2-core CI machine is shared
SMALL_D = [
    "discriminator.hidden=[32, 32]",
    "discriminator.lambda_gp=0.1",
    "discriminator.lr=3e-3",
    "discriminator.weight_decay=0.0",
    "discriminator.batch_size=128",
    "discriminator.reference_cache=2048",
    "discriminator.reference_chunk=1000",
    "discriminator.min_policy_windows=256",
    "discriminator.windows_per_update=256",
    "discriminator.updates_per_round=25",
    "discriminator.replay_capacity=4096",
]
SMALL_PPO = [
    "ppo.actor_hidden=[32, 32]",
    "ppo.critic_hidden=[32, 32]",
    "env.num_envs=2",
    "env.rollout_steps=4",
    "transport.query_timeout_s=10.0",
]


@pytest.fixture()
def router() -> Iterator[str]:
    with tp.EmbeddedRouter() as r:
        yield r.endpoint


@pytest.fixture()
def dataset_copy(quick_dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the session's quick dataset (the service writes the kinematic sidecar next to it)."""
    out = tmp_path / "ds"
    out.mkdir()
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        shutil.copy(quick_dataset / f, out / f)
    return out


def _cfg(endpoint: str, *overrides: str) -> Config:
    return load_config(overrides=[*overrides, f'transport.connect=["{endpoint}"]'])


class Services:
    """Service ``run`` functions in threads, each with its own ServiceRuntime; stopped in reverse order."""

    def __init__(self) -> None:
        self.items: list[tuple[ServiceRuntime, threading.Thread]] = []

    def start(self, cfg: Config, who: str, sid: str, fn: Callable[..., None], **kw: Any) -> ServiceRuntime:
        rt = ServiceRuntime(cfg, role=who, instance_id=sid)
        th = threading.Thread(target=fn, args=(cfg, rt), kwargs=kw, daemon=True, name=sid)
        th.start()
        self.items.append((rt, th))
        return rt

    def stop(self) -> None:
        for rt, th in reversed(self.items):
            rt.stop.set()
            th.join(timeout=WAIT)
            rt.close()


@pytest.fixture()
def services() -> Iterator[Services]:
    s = Services()
    yield s
    s.stop()


def _dataset(services: Services, cfg: Config, path: Path) -> ReferenceDataset:
    from services.dataset.service import run as run_dataset

    ds = ReferenceDataset(path)
    services.start(cfg, "dataset", "dataset-t", run_dataset, dataset=ds)
    return ds


def test_dataset_service_serves_kinematic_windows_and_clusters(
    router: str, dataset_copy: Path, services: Services
) -> None:
    from common.reference.kinematic_windows import load_kinematic_windows

    cfg = _cfg(router, "ppo.method=adp")  # not AMP: the sidecar is built lazily, on the first kinematic query
    assert not (dataset_copy / "kinematic_windows.json").exists()
    ds = _dataset(services, cfg, dataset_copy)
    client = tp.open_session(cfg.transport)
    try:
        assert tp.wait_for_queryable(client, tp.DATASET_QUERY, WAIT)

        def ask(body: dict[str, Any]) -> dict[str, Any]:
            return dict(
                tp.query_msg(client, tp.DATASET_QUERY, "dataset_query", body, timeout=WAIT, expect="dataset_reply").body
            )

        # first use: the build starts, the reply says 'unavailable' (retry), the service keeps serving D_dyn
        with pytest.raises(tp.RemoteError) as first:
            ask({"what": "manifest", "features": "kinematic"})
        assert first.value.error == "unavailable" and "being built" in first.value.remote_message
        assert ask({"what": "stats"})["stats"]["mean"].shape == (8 * XI_DIM,)

        def ready() -> bool:
            try:
                ask({"what": "manifest", "features": "kinematic"})
                return True
            except tp.RemoteError as e:
                assert e.error == "unavailable", e
                return False

        assert tp.wait_until(ready, WAIT, interval=0.2)
        kin_w, kin_stats, meta = load_kinematic_windows(dataset_copy)  # what the service built, read back
        man = ask({"what": "manifest", "features": "kinematic"})
        assert man["features"] == "kinematic" and man["dataset_id"] == ds.id == man["manifest"]["id"]
        assert man["manifest"]["K"] == 2 and man["manifest"]["window_dim"] == 2 * KIN_DIM == 152
        st = ask({"what": "stats", "features": "kinematic"})
        np.testing.assert_array_equal(st["stats"]["std"], kin_stats.std)
        rep = ask({"what": "windows", "features": "kinematic", "n": 50, "seed": 1})
        assert rep["windows"].shape == (50, 152) and rep["features"] == "kinematic"
        stored = {w.tobytes() for w in kin_w}
        assert all(w.tobytes() in stored for w in rep["windows"])
        # a command range selects the running trajectory's kinematic windows only (quick grid: v_x 1.5 m/s)
        rep = ask(
            {
                "what": "windows",
                "features": "kinematic",
                "n": 20,
                "command_range": np.array([[1.0, 3.0], [-1.0, 1.0], [-1.0, 1.0]]),
            }
        )
        assert (rep["commands"][:, 0] >= 1.0).all()
        # the Dynamics Reward clusters: one per trajectory, exactly ReferenceDataset.cluster_stats()
        cl = ask({"what": "clusters"})["clusters"]
        want = ds.cluster_stats()
        assert cl["mean"].shape == (len(ds.manifest["trajectories"]), 8 * XI_DIM)
        for k in ("centres", "mean", "std"):
            np.testing.assert_array_equal(cl[k], want[k])
        # bad 'features' values: a bad_request naming the field (forged past the client's own validation)
        forged = encode("dataset_query", {"what": "windows", "n": 4, "features": "joints"}, validate_body=False)
        replies = list(client.get(tp.DATASET_QUERY, payload=forged, timeout=WAIT))
        assert replies and replies[0].ok is not None
        err = decode(replies[0].ok.payload.to_bytes(), expect="error")
        assert err.body["error"] == "bad_request" and err.body["field"] == "features"
        assert "joints" in err.body["message"]
        with pytest.raises(WireError) as we:  # a rule of the dataset_query schema: refused before sending...
            ask({"what": "clusters", "features": "kinematic"})
        assert we.value.field == "features"
        forged = encode("dataset_query", {"what": "clusters", "features": "kinematic"}, validate_body=False)
        replies = list(client.get(tp.DATASET_QUERY, payload=forged, timeout=WAIT))  # ...and by the service
        assert replies and replies[0].ok is not None
        err = decode(replies[0].ok.payload.to_bytes(), expect="error")
        assert err.body["error"] == "bad_request" and err.body["field"] == "features"
        assert ask({"what": "windows", "n": 3})["windows"].shape == (3, 8 * XI_DIM)  # still serving
    finally:
        client.close()


def test_amp_trainer_trains_on_kinematic_windows_and_replica_scores_them(
    router: str, dataset_copy: Path, services: Services
) -> None:
    from common.reference.kinematic_windows import load_kinematic_windows
    from services.actor.core import ActorCore
    from services.discriminator.client import RewardClient
    from services.discriminator.service import run as run_disc

    cfg = _cfg(router, "ppo.method=amp", *SMALL_D, *SMALL_PPO)
    ds = _dataset(services, cfg, dataset_copy)  # AMP: the sidecar build starts at once
    trainer = services.start(cfg, "disc_trainer", "disc-trainer-t", run_disc, role="trainer")
    replica = services.start(cfg, "reward", "reward-t", run_disc, role="reward")
    side = tp.open_session(cfg.transport)
    pub = tp.declare_publisher(side, tp.windows_key("amp-actor-t"))
    client = RewardClient(side, cfg, client_id="test")
    try:
        assert tp.wait_for_subscribers(pub, WAIT), "the trainer never subscribed to the window stream"
        ref, stats, meta = load_kinematic_windows(dataset_copy)
        assert meta["dataset_id"] == ds.id and ref.shape[1] == 152
        # a real AMP actor's feature_windows carry its kinematic windows [N, 2*76]; the trainer takes them
        actor = ActorCore(cfg, "amp-actor-t", num_envs=2, seed=3)
        actor.init_policy(0)
        wm = actor.windows_message(actor.rollout(12, prior=False))  # valid from step K-1 = 7 (the dynamics K)
        actor.close()
        assert wm["windows"].shape[1] == 152 and len(wm["windows"]) > 0
        tp.publish(pub, "feature_windows", wm)
        assert tp.wait_until(lambda: trainer.metrics().get("policy_windows_total", 0) >= len(wm["windows"]), WAIT)
        # then policy-like windows: the reference shifted by 1.5 sigma with 1 sigma noise per dimension
        rng = np.random.default_rng(0)

        def policy_like(n: int) -> np.ndarray:
            base = ref[rng.integers(0, len(ref), n)]
            return (base + stats.std * (1.5 + rng.normal(size=base.shape))).astype(np.float32)

        seq = 1
        while trainer.metrics().get("version", 0) < 4:
            tp.publish(pub, "feature_windows", {"actor_id": "amp-actor-t", "seq": seq, "windows": policy_like(256)})
            seq += 1
            sent = float(seq)  # the real actor's message plus seq - 1 synthetic ones

            def taken(n: float = sent) -> bool:
                return trainer.metrics().get("policy_messages_total", 0.0) >= n

            assert tp.wait_until(taken, WAIT)
        v = int(trainer.metrics()["version"])
        assert tp.wait_until(lambda: replica.metrics().get("d_version", -1) >= v, WAIT)
        m = trainer.metrics()
        assert m["d_ref_mean"] > m["d_policy_mean"], m  # D separates the kinematic reference from the policy
        # the replica serves the AMP reward on 152-dim windows: reference-like score above policy-like
        r_ref, _d, dv = client.rewards(ref[rng.integers(0, len(ref), 256)])
        r_pol, _d, _v = client.rewards(policy_like(256))
        assert dv >= v and r_ref.mean() > r_pol.mean() + 0.1, (r_ref.mean(), r_pol.mean())
        assert 0.0 <= r_pol.min() and r_ref.max() <= cfg.discriminator.reward_scale
        # its input dim comes from the weights: dynamics windows (176) are refused, naming the field
        with pytest.raises(tp.RemoteError) as e:
            client.rewards(np.zeros((4, 8 * XI_DIM), np.float32))
        assert e.value.field == "windows" and "152" in str(e.value)
    finally:
        pub.undeclare()
        side.close()


def test_dynamics_reward_actor_gets_clusters_over_zenoh(router: str, quick_dataset: Path, services: Services) -> None:
    from services.actor.service import run as run_actor
    from services.learner.core import learner_for_task, policy_dims

    # no local dataset; a tiny tau keeps eq. 11 away from underflow for a random policy (the default 0.005 gives
    # exp(-0.005 * |z|^2) = 0 for its far out-of-distribution windows), so the comparison below is not 0 == 0
    cfg = _cfg(
        router, "ppo.method=dynamics_reward", *SMALL_PPO, "dataset.dir=/nonexistent", "discriminator.dr_tau=1e-7"
    )
    side = tp.open_session(cfg.transport)
    chunks = zw.MessageSubscriber(side, tp.ROLLOUT_ALL, expect="rollout_chunk", maxsize=16)
    actor = services.start(cfg, "actor", "actor-dr", run_actor)  # before the dataset service: it waits
    try:
        assert tp.wait_until(lambda: "actor-dr" in {t.name for t in threading.enumerate()}, WAIT)
        ds = _dataset(services, cfg, quick_dataset)
        do, dc, da = policy_dims(cfg)
        weights = learner_for_task(cfg).export_weights()
        body = None
        for _ in range(int(WAIT)):  # a put before the actor subscribed is lost: repeat until a chunk arrives
            tp.put_msg(side, tp.POLICY_WEIGHTS, "policy_weights", weights)
            # K = 8 > 4 steps: r^D is 0 on the padded windows of an episode's start; wait for all-real windows
            while (item := chunks.get(timeout=1.0)) is not None and not item.message.body["window_valid"].all():
                pass
            if item is not None:
                body = item.message.body
                break
        assert body is not None, "no rollout chunk with real windows from the dynamics_reward actor"
        r = body["reward_terms"]["prior/dynamics_reward"]  # [T, E]
        assert r.shape == (4, 2) and (r > 0.01).all() and (r <= 1).all() and r.std() > 0
        # eq. 11 recomputed from the dataset on disk equals what the actor computed from the served clusters
        model = DynamicsRewardModel.from_config(ds.cluster_stats(), cfg.discriminator)
        flat = body["windows"].reshape(-1, 8 * XI_DIM)
        want = model.reward(flat, commands_from_windows(flat, 8)).reshape(4, 2)
        np.testing.assert_allclose(r, want, rtol=1e-5)
        assert actor.metrics()["chunks_total"] >= 1
    finally:
        chunks.close()
        side.close()


# ---------------------------------------------------------------------------------------------------------------
# adp experiment


def test_dyn_distance_and_labels() -> None:
    from cli.experiment_cmd import dyn_distance, label_for, preset_path

    d = np.array([[9.0, 1.0, 2.0, 3.0], [9.0, 4.0, 4.0, 4.0], [9.0, 0.0, 0.0, 0.0]])
    # push at step 1, post window 2 steps: episode means (1+2)/2 = 1.5 and (4+4)/2 = 4; the third fell -> Z_pen 5
    # Dyn. Dist. = (1.5 + 4 + 5) / 3 = 3.5
    assert dyn_distance(d, np.array([False, False, True]), push_step=1, post_steps=2, penalty=5.0) == 3.5
    names = {
        p: label_for(load_config(preset_path(p)))
        for p in ("vanilla", "amp", "dynamics_reward", "adp_no_contact_indicator", "adp_k16")
    }
    assert names == {
        "vanilla": "Vanilla RL",
        "amp": "AMP",
        "dynamics_reward": "Dynamics Reward",
        "adp_no_contact_indicator": "ADP w/o Contact Indicator",
        "adp_k16": "ADP (K=16)",
    }
    assert load_config(preset_path("adp_k16")).dataset.window == 16


def test_experiment_run_and_eval_amp_preset(quick_dataset: Path, tmp_path: Path) -> None:
    import json
    import os
    import subprocess
    import sys

    data = tmp_path / "data" / "quick"  # the session's quick dataset, so the run builds only the AMP sidecar
    data.mkdir(parents=True)
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        shutil.copy(quick_dataset / f, data / f)
    small = [
        *SMALL_D,
        "ppo.actor_hidden=[32, 32]",
        "ppo.critic_hidden=[32, 32]",
        "env.num_envs=4",
        "env.rollout_steps=16",
        "ppo.num_epochs=1",
    ]
    sets = [a for s in small for a in ("--set", s)]
    repo = Path(__file__).resolve().parent.parent
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "experiment",
            "run",
            "amp",
            "--total-steps",
            "192",
            "--quick-dataset",
            "--data-dir",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "runs"),
            *sets,
        ],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    run_dir = tmp_path / "runs" / "amp"
    assert (run_dir / "summary.md").is_file() and list((run_dir / "checkpoints").glob("ckpt_*.pt"))
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows and all("reward/prior/amp" in r for r in rows)  # AMP's r^D reached the learner in every update
    assert rows[-1]["learner/env_steps_total"] >= 192
    assert (data / "kinematic_windows.json").is_file()  # built by the dataset service on first use
    # a second run of the same preset refuses to overwrite it
    again = subprocess.run(
        [sys.executable, "-m", "cli.main", "experiment", "run", "amp", "--out", str(tmp_path / "runs")],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 2 and "--resume" in again.stderr
    # evaluation on the newest checkpoint: one lateral cell, one trial, 1 s after the push (tiny)
    tiny = [
        "eval.trials=1",
        'eval.directions=["+y"]',
        "eval.dv_sweep=[3.0]",
        "eval.post_window_s=1.0",
        "eval.push_time_s=1.0",
        "eval.sens_pre_s=0.5",
    ]
    ev = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "experiment",
            "eval",
            str(run_dir),
            "--workers",
            "0",
            "--out",
            str(tmp_path / "eval"),
            *[a for s in tiny for a in ("--set", s)],
        ],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ev.returncode == 0, ev.stdout[-3000:] + ev.stderr[-3000:]
    md = (tmp_path / "eval" / "experiments.md").read_text()
    assert "Table I" in md and "| AMP |" in md
    res = json.loads((tmp_path / "eval" / "experiments.json").read_text())
    assert 0.0 <= res["AMP"]["success_rate"] <= 1.0
