"""No message kills a process (issue 12): structured fuzzing of every message a service consumes.

1. In process (most of the count): valid messages with one field mutated (tests/fuzz_messages.py) plus raw
   bytes go through the REAL handler path of each consumer (decode -> the consumer's check -> its core:
   ``LearnerCore.submit``, ``ActorCore.load_weights``, ``RewardCore.load_weights`` / ``handle``,
   ``TrainerCore.add_policy_windows``, ``DatasetServiceCore.handle``). The only exceptions allowed out are the
   declared rejections (WireError / ValueError): an IndexError or AttributeError is a validation gap.
2. Over a real router: the ``adp up`` stack (ADP: dataset, disc trainer, reward replica, learner, actor as
   ``adp serve`` processes) gets messages that must be rejected on every key and queryable it serves. Every
   process stays alive, every rejection shows in ``adp_<role>_messages_rejected_total{kind}`` scraped over HTTP,
   and the learner's version moves on during and after the fuzz.
"""

from __future__ import annotations

import time
import urllib.request
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fuzz_messages import Mutation, apply, batches
from hypothesis import HealthCheck, given, settings
from prometheus_client.parser import text_string_to_metric_families

from common.config import Config, load_config
from common.env import observations
from common.prior import features
from common.prior.discriminator import Discriminator
from common.reference.dataset import ReferenceDataset
from common.rl.networks import GaussianActor, fixed_params, param_spec
from common.wire import messages as msgs
from common.wire import transport as tp
from common.wire.codec import WireError
from common.wire.messages import decode, encode
from services.actor.core import ActorCore
from services.dataset.core import DatasetServiceCore
from services.discriminator.core import RewardCore, TrainerCore, check_windows, weights_body
from services.learner.core import learner_for_task, policy_dims
from services.stack.supervisor import EmbeddedStack

W = 8 * features.XI_DIM  # the quick dataset's window (K = 8)
SMALL = [
    "ppo.method=adp",
    "env.num_envs=4",
    "env.rollout_steps=8",
    "ppo.actor_hidden=[32, 32]",
    "ppo.critic_hidden=[32, 32]",
    "ppo.num_epochs=1",
    "ppo.num_minibatches=1",
    "discriminator.hidden=[32, 32]",
    "discriminator.windows_per_update=64",
    "discriminator.min_policy_windows=32",
    "discriminator.batch_size=32",
    "discriminator.reference_cache=256",
    "ppo.checkpoint_every=0",
    "ppo.num_threads=1",
]
BATCH = 20  # mutations drawn per hypothesis example
VARIANTS = 5  # messages per drawn mutation: seeds s..s+4 pick other values (type, element, axis); draws are the cost
IN_PROCESS_EXAMPLES = 150  # x BATCH x VARIANTS x 7 kinds = 105,000 messages
ROUTER_PER_KIND = 250  # must-reject messages per key / queryable over the router
WAIT = 240.0


def _cfg(extra: list[str] | None = None) -> Config:
    return load_config(overrides=[*SMALL, *(extra or [])])


def _bases(cfg: Config, incarnation: str) -> dict[str, dict[str, Any]]:
    """One valid body of each consumed message, with the stack's sizes."""
    do, dc, da = policy_dims(cfg)
    T, E, f = 2, 2, np.float32
    rng = np.random.default_rng(0)
    chunk = {
        "actor_id": "fuzz",
        "seq": 0,
        "policy_version": 0,
        "policy_incarnation": incarnation,
        "obs": rng.standard_normal((T, E, do)).astype(f),
        "critic_obs": np.zeros((T, E, dc), f),
        "actions": np.zeros((T, E, da), f),
        "log_probs": np.full((T, E), -1.0, f),
        "reward_terms": {"task/x": np.ones((T, E), f), "prior/adp": np.full((T, E), 0.5, f)},
        "dones": np.array([[False, True], [False, False]]),
        "timeouts": np.zeros((T, E), bool),
        "windows": np.zeros((T, E, W), f),
        "d_version": 2,
        "last_critic_obs": np.zeros((E, dc), f),
        "episode_stats": {"return": 1.0},
    }
    core = learner_for_task(cfg, incarnation=incarnation)
    disc = Discriminator(np.zeros(W), np.ones(W), hidden=tuple(cfg.discriminator.hidden))
    return {
        "rollout_chunk": chunk,
        "policy_weights": core.export_weights(),
        "disc_weights": weights_body(disc, version=5, dataset_id="fuzz-ds", reward_scale=1.0, incarnation="d" * 32),
        "feature_windows": {"actor_id": "fuzz", "seq": 1, "policy_version": 0, "windows": np.zeros((3, W), f)},
        "reward_request": {"request_id": "fuzz-1", "windows": np.zeros((3, W), f), "actor_id": "fuzz"},
        "dataset_query": {"what": "windows", "n": 4, "seed": 1},
        "disc_weights_query": {"replica_id": "fuzz"},
        "admin": {"command": "status", "args": {"x": 1}},
    }


# ---------------------------------------------------------------------------------------------------------------
# 1. In process: the real handler path of each consumer


def _handlers(cfg: Config, quick_dataset: Path, incarnation: str) -> dict[str, Callable[[bytes], None]]:
    do, dc, da = policy_dims(cfg)
    learner = learner_for_task(cfg, incarnation=incarnation)
    actor = ActorCore(cfg, "fuzz-actor", num_envs=1)
    replica = RewardCore(cfg.discriminator, "fuzz-replica")
    replica.load_weights(_bases(cfg, incarnation)["disc_weights"])
    ref = np.random.default_rng(1).standard_normal((64, W)).astype(np.float32)
    trainer = TrainerCore(cfg.discriminator, ref, np.zeros(W), np.ones(W), "fuzz-ds")
    dataset = DatasetServiceCore(ReferenceDataset(quick_dataset), max_batch=cfg.dataset.max_batch)

    def chunk(data: bytes) -> None:
        body = decode(data, expect="rollout_chunk").body
        learner.check_chunk(body)
        learner.submit(body)
        learner.queue.clear()

    def pw(data: bytes) -> None:
        body = decode(data, expect="policy_weights").body
        actor.check_weights(body)
        actor.load_weights(body)

    def dw(data: bytes) -> None:
        body = decode(data, expect="disc_weights").body
        replica.check_weights(body)
        replica.load_weights(body)

    def fw(data: bytes) -> None:
        body = decode(data, expect="feature_windows").body
        trainer.check_policy_windows(body["windows"])
        trainer.add_policy_windows(body["windows"])

    return {
        "rollout_chunk": chunk,
        "policy_weights": pw,
        "disc_weights": dw,
        "feature_windows": fw,
        "reward_request": lambda d: None if replica.handle(decode(d, expect="reward_request").body) else None,
        "dataset_query": lambda d: None if dataset.handle(decode(d, expect="dataset_query").body) else None,
        "disc_weights_query": lambda d: None if decode(d, expect="disc_weights_query") else None,
    }


def _fuzzer(
    kind: str, body: dict[str, Any], handle: Callable[[bytes], None], sent: Counter[str], rejected: Counter[str]
) -> Callable[[], None]:
    @settings(
        max_examples=IN_PROCESS_EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(batch=batches(body, BATCH))
    def run(batch: list[Mutation]) -> None:
        for path, op, seed in batch:
            for m in [(path, op, seed + j) for j in range(VARIANTS)]:
                data = apply(kind, body, m)
                sent[kind] += 1
                try:
                    handle(data)
                except (WireError, ValueError):  # the declared rejections (ChunkError, BadWindows are these)
                    rejected[kind] += 1
                    continue
                assert m[1] not in ("raw", "truncate"), f"{kind}: {m} was accepted"

    return run


def test_in_process_fuzz_only_declared_rejections_escape(quick_dataset: Path) -> None:
    cfg = _cfg()
    inc = "f" * 32
    bases = _bases(cfg, inc)
    handlers = _handlers(cfg, quick_dataset, inc)
    sent: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    t0 = time.perf_counter()
    for kind, handle in handlers.items():
        body = bases[kind]
        handle(encode(kind, body))  # the base itself is accepted

        _fuzzer(kind, body, handle, sent, rejected)()
    dt = time.perf_counter() - t0
    total = sum(sent.values())
    print(f"\nin-process fuzz: {total} messages in {dt:.1f} s; rejected by kind: {dict(rejected)}; sent: {dict(sent)}")
    assert total >= 100_000
    assert all(rejected[k] > 0.3 * sent[k] for k in sent), (dict(rejected), dict(sent))


def test_known_killers_are_rejected_not_raised() -> None:
    """The three messages that killed processes before issue 12, now plain rejections naming the field."""
    cfg = _cfg()
    inc = "e" * 32
    bases = _bases(cfg, inc)
    do, _, da = policy_dims(cfg)
    products = observations.actor_products(cfg.ppo.command_clock_inputs, da)
    actor_spec = param_spec(GaussianActor(do, da, cfg.ppo.actor_hidden, cfg.ppo.activation, 0.0, products))
    pw = dict(bases["policy_weights"])
    pw["params"] = {**pw["params"], "mean_net.0.weight": pw["params"]["mean_net.0.weight"].reshape(-1)}
    with pytest.raises(WireError) as e1:
        msgs.check_policy_weights_for(pw, actor_spec, policy_dims(cfg)[0])
    assert e1.value.field == "params.mean_net.0.weight"
    replica = RewardCore(cfg.discriminator, "r")
    with pytest.raises(WireError) as e2:
        replica.load_weights({**bases["disc_weights"], "meta": b"\x00"})
    assert e2.value.field == "meta" and replica.version == -1
    do, dc, da = policy_dims(cfg)
    learner = learner_for_task(cfg, incarnation=inc)
    c = bases["rollout_chunk"]
    for T, E in ((0, 2), (2, 0)):
        empty = {
            k: (v[:T, :E] if isinstance(v, np.ndarray) and v.ndim >= 2 and k != "last_critic_obs" else v)
            for k, v in c.items()
        }
        empty["last_critic_obs"] = c["last_critic_obs"][:E]
        empty["reward_terms"] = {k: v[:T, :E] for k, v in c["reward_terms"].items()}
        with pytest.raises(ValueError, match="must be >= 1"):
            learner.submit(empty)
    assert learner.counters["chunks_rejected"] == 2 and not learner.queue


# ---------------------------------------------------------------------------------------------------------------
# 2. Over a real router: the stack's processes


def _status(session: Any, role: str) -> dict[str, Any]:
    replies = tp.query_all(session, tp.admin_key(role), "admin", {"command": "status"}, timeout=10.0, expect="status")
    return {m.body["id"]: m.body for m in replies}


def _rejections(port: int) -> dict[str, float]:
    """kind -> adp_*_messages_rejected_total summed over error classes, from a real HTTP scrape."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name.endswith("_messages_rejected_total"):
                out[s.labels["kind"]] = out.get(s.labels["kind"], 0.0) + s.value
    return out


def _must_reject(cfg: Config, quick_dataset: Path) -> dict[str, Callable[[bytes], bool]]:
    """Oracles with the services' own checks and sizes: True if the consumer rejects these bytes."""
    do, dc, da = policy_dims(cfg)
    learner = learner_for_task(cfg)
    template = GaussianActor(
        do,
        da,
        cfg.ppo.actor_hidden,
        cfg.ppo.activation,
        0.0,
        observations.actor_products(cfg.ppo.command_clock_inputs, da),
    )
    actor_spec, fixed = param_spec(template), fixed_params(template)
    replica = RewardCore(cfg.discriminator, "oracle")
    dataset = DatasetServiceCore(ReferenceDataset(quick_dataset), max_batch=cfg.dataset.max_batch)
    dcfg = cfg.discriminator
    checks: dict[str, Callable[[Any], object]] = {
        "rollout_chunk": lambda b: learner.check_chunk(b),
        "policy_weights": lambda b: msgs.check_policy_weights_for(b, actor_spec, do, fixed),
        "disc_weights": lambda b: replica.check_weights(b),
        "feature_windows": lambda b: check_windows(b["windows"], dim=W, max_batch=max(dcfg.replay_capacity, 1)),
        "reward_request": lambda b: check_windows(b["windows"], dim=W, max_batch=dcfg.max_reward_batch),
        "dataset_query": lambda b: dataset.handle(b),
        "disc_weights_query": lambda b: None,
        "admin": lambda b: None,
    }

    def oracle(kind: str) -> Callable[[bytes], bool]:
        def rejects(data: bytes) -> bool:
            try:
                checks[kind](decode(data, expect=kind).body)
            except (WireError, ValueError):
                return True
            return False

        return rejects

    return {k: oracle(k) for k in checks}


def _draw(kind: str, body: dict[str, Any], n: int, rejects: Callable[[bytes], bool]) -> list[bytes]:
    """``n`` mutated encodings the consumer must reject (hypothesis draws, filtered by the oracle)."""
    out: list[bytes] = []

    # hypothesis runs every example it is given: ask for about 2n candidates (most mutations are rejected)
    @settings(
        max_examples=max(4, 2 * n // 50),
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(batch=batches(body, 50))
    def draw(batch: list[Mutation]) -> None:
        for m in batch:
            if len(out) < n and (data := apply(kind, body, m)) and rejects(data):
                out.append(data)

    draw()
    assert len(out) == n, (kind, len(out))
    return out


def test_router_fuzz_every_process_survives_counts_and_trains(quick_dataset: Path, tmp_path: Path) -> None:
    data_dir = tmp_path / "datasets"
    data_dir.mkdir()
    (data_dir / "quick").symlink_to(quick_dataset, target_is_directory=True)
    endpoint = tp.loopback_endpoint(tp.free_port())
    cfg = _cfg(["run.total_steps=100000000", f'transport.connect=["{endpoint}"]'])
    t_start = time.perf_counter()
    with EmbeddedStack(
        cfg, tmp_path / "run", endpoint=endpoint, actors=1, data_dir=data_dir, quick_dataset=True
    ) as stack:
        s = stack.session
        assert tp.wait_until(lambda: any(b["version"] >= 1 for b in _status(s, "learner").values()), WAIT), (
            f"no PPO update: {stack.exited()}"
        )
        roles = ("learner", "actor", "reward", "disc_trainer", "dataset")
        ports = {r: int(next(iter(_status(s, r).values()))["metrics"]["metrics_port"]) for r in roles}
        before = {r: _rejections(p) for r, p in ports.items()}
        v0 = next(iter(_status(s, "learner").values()))["version"]
        bases = _bases(cfg, "a" * 32)  # the chunks' incarnation does not matter: only rejected ones are sent
        oracles = _must_reject(cfg, quick_dataset)
        t_fuzz = time.perf_counter()
        puts = {
            "rollout_chunk": (tp.rollout_key("fuzz"), "learner"),
            "policy_weights": (tp.POLICY_WEIGHTS, "actor"),
            "disc_weights": (tp.DISC_WEIGHTS, "reward"),
            "feature_windows": (tp.windows_key("fuzz"), "disc_trainer"),
        }
        queries = {
            "reward_request": (tp.REWARD_SHARED, "reward"),
            "dataset_query": (tp.DATASET_QUERY, "dataset"),
            "disc_weights_query": (tp.DISC_WEIGHTS, "disc_trainer"),
            "admin": (tp.admin_key("learner"), "learner"),
        }
        # under the stack's access control each kind comes from the role allowed to send it: the fuzz is an
        # authenticated peer gone wrong (a stranger is refused at the router: tests/test_security.py)
        sender = {
            "rollout_chunk": "actor",
            "feature_windows": "actor",
            "reward_request": "actor",
            "dataset_query": "actor",
            "policy_weights": "learner",
            "disc_weights": "disc_trainer",
            "disc_weights_query": "reward",
            "admin": "admin",
        }
        sessions = {
            ident: tp.open_session(stack.cfg.transport, mode="client", connect=[stack.endpoint], identity=ident)
            for ident in set(sender.values())
        }
        sent: Counter[tuple[str, str]] = Counter()
        for kind, (key, role) in puts.items():
            pub = tp.declare_publisher(sessions[sender[kind]], key)
            for data in _draw(kind, bases[kind], ROUTER_PER_KIND, oracles[kind]):
                pub.put(data)
                sent[(role, kind)] += 1
            pub.undeclare()
        for kind, (key, role) in queries.items():
            for data in _draw(kind, bases[kind], ROUTER_PER_KIND, oracles[kind]):
                replies = list(sessions[sender[kind]].get(key, payload=data, timeout=20.0))
                assert replies and all(r.ok is not None for r in replies), kind
                assert all(r.ok is not None and decode(r.ok.payload.to_bytes()).kind == "error" for r in replies), kind
                sent[(role, kind)] += 1
        fuzz_s = time.perf_counter() - t_fuzz
        for sess in sessions.values():
            sess.close()

        def counted() -> dict[tuple[str, str], float]:
            now = {r: _rejections(p) for r, p in ports.items()}
            return {(r, k): now[r].get(k, 0.0) - before[r].get(k, 0.0) for (r, k) in sent}

        assert tp.wait_until(lambda: counted() == {k: float(v) for k, v in sent.items()}, 60.0, interval=0.5), (
            counted(),
            dict(sent),
        )
        v1 = next(iter(_status(s, "learner").values()))["version"]
        assert tp.wait_until(lambda: next(iter(_status(s, "learner").values()))["version"] >= v1 + 2, WAIT)
        assert stack.exited() == {}, stack.exited()  # every process is alive
        for role in roles:
            assert _status(s, role), role  # and answers
        total = time.perf_counter() - t_start
    print(
        f"\nrouter fuzz: {sum(sent.values())} must-reject messages in {fuzz_s:.1f} s (test {total:.0f} s); "
        f"counted by kind: {dict(sent)}; learner version {v0} -> {v1} during, >= {v1 + 2} after"
    )
    assert v1 > v0, "no training during the fuzz"
