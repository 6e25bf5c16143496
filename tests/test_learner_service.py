"""The learner service over a real embedded router: a real G1 actor core (in the test, over zenoh) feeds chunks;
the learner updates, publishes increasing versions, writes metrics.jsonl and checkpoints, answers admin
commands, and resumes from its newest checkpoint."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.config import Config, load_config
from common.store.checkpoint import list_checkpoints, load_checkpoint
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from services.actor.core import ActorCore
from services.learner.core import policy_dims
from services.learner.service import run
from services.runtime import ServiceRuntime

WAIT = 120.0  # generous: the 2-core CI machine is shared
T, E = 8, 4


@pytest.fixture()
def router() -> Iterator[str]:
    with tp.EmbeddedRouter() as r:
        yield r.endpoint


def _base_overrides(endpoint: str) -> list[str]:
    return [
        f'transport.connect=["{endpoint}"]',
        "transport.query_timeout_s=5.0",
        "ppo.actor_hidden=[32, 32]",
        "ppo.critic_hidden=[32, 32]",
        "ppo.max_policy_lag=0",
        "ppo.checkpoint_every=2",
        "ppo.republish_s=0.5",
        "ppo.num_threads=1",
    ]


def _cfg(endpoint: str, iters: int) -> Config:
    return load_config(overrides=[*_base_overrides(endpoint), "ppo.method=vanilla", f"run.total_steps={iters * T * E}"])


class Learner:
    def __init__(self, cfg: Config, endpoint: str, run_dir: Path, resume: bool = False) -> None:
        self.rt = ServiceRuntime(cfg, role="learner", instance_id="learner-0", connect=[endpoint])
        self.thread = threading.Thread(
            target=run, args=(cfg, self.rt), kwargs={"run_dir": run_dir, "resume": resume}, daemon=True
        )
        self.thread.start()

    def join(self) -> None:
        self.thread.join(timeout=WAIT)
        assert not self.thread.is_alive()
        self.rt.close()


def _drive(cfg: Config, endpoint: str, actor: ActorCore, until_version: int) -> list[int]:
    """Act synchronously: wait for a newer policy, roll out T steps, put the chunk; returns versions seen."""
    side = tp.open_session(cfg.transport, connect=[endpoint])
    seen: list[int] = []
    try:
        with zw.MessageSubscriber(side, tp.POLICY_WEIGHTS, expect="policy_weights", maxsize=4) as weights:
            while not seen or seen[-1] < until_version:
                item = weights.get(timeout=WAIT)
                assert item is not None, f"no policy weights after {seen}"
                v = int(item.message.body["version"])
                if seen and v <= seen[-1]:
                    continue  # a periodic re-publish of a version we already acted on
                actor.load_weights(item.message.body)
                seen.append(v)
                if v < until_version:
                    tp.put_msg(side, tp.rollout_key(actor.actor_id), "rollout_chunk", actor.rollout(T))
    finally:
        side.close()
    return seen


def test_learner_service_trains_checkpoints_and_resumes(router: str, tmp_path: Path) -> None:
    cfg = _cfg(router, iters=3)
    assert policy_dims(cfg)[2] == 15
    actor = ActorCore(cfg, "actor-t", num_envs=E, seed=3)
    learner = Learner(cfg, router, tmp_path)
    seen = _drive(cfg, router, actor, until_version=3)
    learner.join()  # stops by itself: run.total_steps = 3 chunks of T*E steps
    assert seen == [0, 1, 2, 3]
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    for r in rows:
        assert r["method"] == "vanilla" and r["ppo/minibatch_updates"] > 0
        assert all(r[k] is not None for k in ("ppo/surrogate", "ppo/value", "ppo/kl", "reward/total"))
    ckpts = list_checkpoints(tmp_path / "checkpoints")
    assert [p.name for p in ckpts] == ["ckpt_000002.pt", "ckpt_000003.pt"]  # every 2 + the final one
    assert load_checkpoint(ckpts[-1])["method"] == "vanilla"

    # resume: the new learner starts at version 3 and goes on to 5 (total_steps counts from the checkpoint)
    cfg2 = _cfg(router, iters=5)
    learner2 = Learner(cfg2, router, tmp_path, resume=True)
    side = tp.open_session(cfg2.transport, connect=[router])
    try:
        with zw.MessageSubscriber(side, tp.POLICY_WEIGHTS, expect="policy_weights", maxsize=4) as weights:
            first = weights.get(timeout=WAIT)  # the loop is up (admin handlers registered) once it publishes
        assert first is not None and first.message.body["version"] == 3
        acks = tp.query_all(
            side,
            tp.admin_key("learner"),
            "admin",
            {"command": "checkpoint", "args": {"action": "list"}},
            timeout=10.0,
            expect="ack",
        )
        assert acks and acks[0].body["result"]["paths"][-1].endswith("ckpt_000003.pt")
    finally:
        side.close()
    seen2 = _drive(cfg2, router, actor, until_version=5)
    learner2.join()
    assert seen2[0] == 3 and seen2[-1] == 5
    assert list_checkpoints(tmp_path / "checkpoints")[-1].name == "ckpt_000005.pt"


def test_fresh_start_sets_old_checkpoints_aside_and_ends_a_torn_metrics_line(router: str, tmp_path: Path) -> None:
    """A previous run left ckpt_000007.pt and a torn last line of metrics.jsonl (a crash mid-write). A fresh
    (non-resume) learner moves the checkpoint into checkpoints/previous-*/ (rotation would delete the new run's
    lower-numbered files first, --resume would pick the old run) and starts its first row on a line of its own."""
    from common.store.checkpoint import save_checkpoint
    from services.learner.service import LearnerService

    cfg = _cfg(router, iters=1)
    save_checkpoint(tmp_path / "checkpoints", 7, {"method": "vanilla", "version": 7}, keep_last=5)
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 6}\n{"iteration": 7, "ti')
    rt = ServiceRuntime(cfg, role="learner", instance_id="learner-f", connect=[router])
    try:
        svc = LearnerService(cfg, rt, tmp_path, resume=False)
        assert list_checkpoints(tmp_path / "checkpoints") == []  # the new run starts with none of the old ones
        moved = list((tmp_path / "checkpoints").glob("previous-*/ckpt_000007.pt"))
        assert len(moved) == 1 and load_checkpoint(moved[0])["version"] == 7
        svc._log_metrics({"ppo/kl": 0.01})
        svc._log_metrics({"ppo/kl": 0.02})
        svc.save()
        assert [p.name for p in list_checkpoints(tmp_path / "checkpoints")] == ["ckpt_000000.pt"]
    finally:
        rt.close()
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert lines[:2] == ['{"iteration": 6}', '{"iteration": 7, "ti']  # the torn line stays, terminated
    rows = [json.loads(line) for line in lines[2:]]
    assert [r["ppo/kl"] for r in rows] == [0.01, 0.02] and rows[0]["incarnation"] == svc.core.incarnation


def test_resume_skips_a_corrupt_checkpoint_and_cuts_metrics_back(router: str, tmp_path: Path) -> None:
    """--resume with a truncated newest checkpoint (moved to checkpoints/rejected/) resumes from the one before,
    and metrics.jsonl loses the rows past the resumed iteration (the crashed run's) and its torn line."""
    from common.store.checkpoint import REJECTED_DIR, save_checkpoint
    from services.learner.core import learner_for_task
    from services.learner.service import LearnerService

    cfg = _cfg(router, iters=1)
    do, dc, da = policy_dims(cfg)
    core = learner_for_task(cfg)
    core.version = 2
    save_checkpoint(tmp_path / "checkpoints", 2, core.checkpoint_payload(config={}), keep_last=5)
    bad = save_checkpoint(tmp_path / "checkpoints", 4, core.checkpoint_payload(config={}), keep_last=5)
    bad.write_bytes(bad.read_bytes()[:200])
    rows = [json.dumps({"iteration": i, "x": i}) for i in (1, 2, 3, 4, 5)]
    rows.insert(2, '{"iteration": 1e999}')  # a mangled row: JSON reads inf, int(inf) raises OverflowError
    rows.insert(3, "[" * 100_000)  # nested past the stack: json raises RecursionError, which stopped the resume
    (tmp_path / "metrics.jsonl").write_text("\n".join(rows) + '\n{"iteration": 6, "x"')
    rt = ServiceRuntime(cfg, role="learner", instance_id="learner-r", connect=[router])
    try:
        svc = LearnerService(cfg, rt, tmp_path, resume=True)
        assert svc.core.version == 2
        assert [p.name for p in list_checkpoints(tmp_path / "checkpoints")] == ["ckpt_000002.pt"]
        assert (tmp_path / "checkpoints" / REJECTED_DIR / "ckpt_000004.pt").is_file()
        assert [json.loads(x)["iteration"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2]
        svc.core.version = 3
        svc._log_metrics({"x": 3.5})
    finally:
        rt.close()
    its = [json.loads(x)["iteration"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3]  # no iteration twice


def test_resume_of_a_checkpoint_without_curriculum_takes_the_levels_from_metrics(router: str, tmp_path: Path) -> None:
    """A run checkpointed before curriculum states were: --resume publishes the levels of the newest metrics row
    that has them (kept rows only: the row past the checkpoint is cut first), so its actors do not start at 0."""
    from common.store.checkpoint import save_checkpoint
    from services.learner.core import learner_for_task
    from services.learner.service import LearnerService

    cfg = _cfg(router, iters=1)
    core = learner_for_task(cfg)
    core.version, core.norm_history[3] = 3, core.obs_norm.copy()  # as after three updates
    payload = core.checkpoint_payload(config={})
    del payload["learner"]["curriculum"]  # as written before
    save_checkpoint(tmp_path / "checkpoints", 3, payload, keep_last=5)
    rows = [
        {"iteration": 1, "episode/curriculum_level": 0.2},
        {"iteration": 2, "episode/curriculum_level": 0.62, "episode/push_level": 0.15, "episode/command_modes": 2.0},
        {"iteration": 3, "ppo/kl": 0.01},
        {"iteration": 4, "episode/curriculum_level": 0.9},  # past the checkpoint: cut, not used
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    rt = ServiceRuntime(cfg, role="learner", instance_id="learner-c", connect=[router])
    try:
        svc = LearnerService(cfg, rt, tmp_path, resume=True)
        want = {"survival/level": 0.62, "push/level": 0.15, "command/active": 2.0}
        assert svc.core.curriculum == want and svc.core.export_weights()["curriculum"] == want
    finally:
        rt.close()


def test_auto_chunks_per_update_follows_the_live_actors(router: str, tmp_path: Path) -> None:
    # ppo.chunks_per_update = 0: the learner counts actors by their liveliness tokens (adp/alive/actor/*) and
    # gathers one chunk from each per update; a token leaving shrinks the batch at the next update
    cfg = load_config(
        overrides=[
            f'transport.connect=["{router}"]',
            "transport.query_timeout_s=5.0",
            "ppo.method=vanilla",
            "ppo.actor_hidden=[32, 32]",
            "ppo.critic_hidden=[32, 32]",
            "ppo.max_policy_lag=0",
            "ppo.checkpoint_every=0",
            "ppo.republish_s=0.5",
            "ppo.chunks_per_update=0",
            f"run.total_steps={3 * T * E}",
        ]
    )
    side = tp.open_session(cfg.transport, connect=[router])
    tokens = [tp.declare_alive(side, "actor", f"actor-{i}") for i in range(2)]
    learner = Learner(cfg, router, tmp_path)
    try:
        m = learner.rt.metrics
        assert tp.wait_until(lambda: m().get("chunks_per_update") == 2.0, WAIT), m()
        actors = [ActorCore(cfg, f"actor-{i}", num_envs=E, seed=i) for i in range(2)]
        with zw.MessageSubscriber(side, tp.POLICY_WEIGHTS, expect="policy_weights", maxsize=4) as weights:
            item = weights.get(timeout=WAIT)
            assert item is not None and item.message.body["version"] == 0
            for a in actors:
                a.load_weights(item.message.body)
            tp.put_msg(side, tp.rollout_key("actor-0"), "rollout_chunk", actors[0].rollout(T))
            assert tp.wait_until(lambda: m().get("chunks_accepted_total") == 1.0, WAIT), m()
            assert m()["version"] == 0.0  # one chunk of the two it needs: no update yet
            tp.put_msg(side, tp.rollout_key("actor-1"), "rollout_chunk", actors[1].rollout(T))
            assert tp.wait_until(lambda: m().get("version") == 1.0, WAIT), m()
            tokens.pop().undeclare()  # actor-1 leaves
            assert tp.wait_until(lambda: m().get("chunks_per_update") == 1.0, WAIT), m()
            while (item := weights.get(timeout=WAIT)) is not None and item.message.body["version"] < 1:
                pass
            assert item is not None
            actors[0].load_weights(item.message.body)
            tp.put_msg(side, tp.rollout_key("actor-0"), "rollout_chunk", actors[0].rollout(T))  # one is enough now
            learner.join()  # 3 chunks = run.total_steps: it stops by itself
        rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
        assert [r["learner/batch_chunks"] for r in rows] == [2.0, 1.0]
    finally:
        for t in tokens:
            t.undeclare()
        side.close()


def test_tensorboard_event_files_hold_the_metrics_jsonl_scalars(router: str, tmp_path: Path) -> None:
    """run.tensorboard = true: every scalar of every metrics.jsonl row is in the event file, at step = iteration."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = load_config(
        overrides=[
            f'transport.connect=["{router}"]',
            "transport.query_timeout_s=5.0",
            "ppo.method=vanilla",
            "ppo.actor_hidden=[32, 32]",
            "ppo.critic_hidden=[32, 32]",
            "ppo.max_policy_lag=0",
            "ppo.checkpoint_every=0",
            "ppo.republish_s=0.5",
            "ppo.num_threads=1",
            f"run.total_steps={2 * T * E}",
            "run.tensorboard=true",
        ]
    )
    actor = ActorCore(cfg, "actor-tb", num_envs=E, seed=5)
    learner = Learner(cfg, router, tmp_path)
    _drive(cfg, router, actor, until_version=2)
    learner.join()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    acc = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    skip = {"iteration", "time", "method", "incarnation"}  # row bookkeeping, not scalars of the update
    expected = {k for r in rows for k, v in r.items() if k not in skip and v is not None}
    assert "ppo/kl" in expected and "learner/env_steps_total" in expected
    assert expected == tags, (sorted(expected - tags), sorted(tags - expected))
    for r in rows:
        for k in expected & set(r):
            if r[k] is None:
                continue
            (ev,) = [e for e in acc.Scalars(k) if e.step == r["iteration"]]
            assert abs(ev.value - r[k]) <= 1e-6 * max(1.0, abs(r[k])), (k, ev.value, r[k])  # float32 in events


def test_tensorboard_off_by_default(router: str, tmp_path: Path) -> None:
    from services.learner.service import LearnerService

    cfg = _cfg(router, iters=1)
    assert cfg.run.tensorboard is False
    rt = ServiceRuntime(cfg, role="learner", instance_id="learner-n", connect=[router])
    try:
        svc = LearnerService(cfg, rt, tmp_path, resume=False)
        svc._log_metrics({"ppo/kl": 0.01})
    finally:
        rt.close()
    assert (tmp_path / "metrics.jsonl").is_file() and not (tmp_path / "tensorboard").exists()


def test_a_malformed_disc_trainer_ack_does_not_stop_the_learner_checkpointing(router: str, tmp_path: Path) -> None:
    """Under a method with a D the learner asks the trainer (adp/admin/disc_trainer) to checkpoint beside it and
    keeps a reference to its file. An ack whose ``result`` is not a map (the ack schema's generic tree lets a list
    through) or whose path is not a string is no reference: the learner's own checkpoint is still written, with
    ``discriminator_ref`` None, and the odd reply is counted, not an AttributeError that fails every save."""
    from services.learner.service import LearnerService

    cfg = load_config(overrides=[*_base_overrides(router), "ppo.method=adp"])
    results = iter([[1, 2], {"path": {"not": "a str"}}, {"path": str(tmp_path / "disc" / "ckpt_000000.pt")}])
    trainer = tp.open_session(cfg.transport, connect=[router])
    rt = ServiceRuntime(cfg, role="learner", instance_id="learner-d", connect=[router])
    try:
        with zw.MessageQueryable(
            trainer,
            list(tp.admin_listen_keys("disc_trainer", "disc-t")),
            lambda _req: ("ack", {"ok": True, "result": next(results)}),
            expect="admin",
        ):
            assert tp.wait_for_queryable(rt.session, tp.admin_key("disc_trainer"), WAIT)
            svc = LearnerService(cfg, rt, tmp_path, resume=False)
            refs = [load_checkpoint(svc.save())["discriminator_ref"] for _ in range(3)]
        assert refs == [None, None, str(tmp_path / "disc" / "ckpt_000000.pt")]
        assert rt.rejections.snapshot() == {("ack", "WireError"): 2.0}
    finally:
        rt.close()
        trainer.close()
