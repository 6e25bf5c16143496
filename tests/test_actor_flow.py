"""The actor's flow control (services/actor/flow.py): chunks in flight, republish reset and drops, by hand-worked
sequences of what the service loop sees, and event-driven timelines of actors and a learner."""

from __future__ import annotations

import math
from typing import Any

import pytest

from common.config import load_config
from services.actor.flow import (
    AT_QUOTA,
    NO_POLICY,
    ROLL_OUT,
    WAIT_S,
    ChunkFlow,
    chunk_policy,
    is_republish,
    weights_policy,
)

V0, V1 = (0, "learner-a"), (1, "learner-a")
RESTARTED = (0, "learner-b")  # a restarted learner counts from version 0 again


def _w(policy: tuple[int, str], done: dict[str, float] | None = None) -> dict[str, Any]:
    """A policy_weights body as the flow reads it (``done``: its done_seq; None: a learner that sends none)."""
    body: dict[str, Any] = {"version": policy[0], "incarnation": policy[1]}
    if done is not None:
        body["done_seq"] = done
    return body


def _iteration(flow: ChunkFlow, policy: tuple[int, str] | None, got: str, seq: int | None = None) -> str:
    """One loop iteration after the weights were observed: ``seq`` is sent when it may roll out."""
    verdict = flow.admit(flow.at_quota(policy), policy, got)
    if verdict == ROLL_OUT and seq is not None:
        flow.sent(seq)
    return verdict


def test_chunks_in_flight_then_wait_until_the_learner_reports_them_done() -> None:
    flow = ChunkFlow(2, "a")
    assert flow.weights_timeout(None) == WAIT_S  # nothing loaded yet: block on the weights queue
    assert _iteration(flow, None, "none") == NO_POLICY
    flow.observe(_w(V0, {}))
    assert _iteration(flow, V0, "new", seq=0) == ROLL_OUT
    assert flow.weights_timeout(V0) == 0.0  # room left: only poll
    assert _iteration(flow, V0, "none", seq=1) == ROLL_OUT
    assert flow.at_quota(V0) and flow.in_flight == 2 and flow.weights_timeout(V0) == WAIT_S
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert flow.counters["waits_for_policy_total"] == 2 and flow.counters["chunks_sent_total"] == 2
    # a newer version that used one of them: one more may go, not a whole new quota
    flow.observe(_w(V1, {"a": 0.0, "other-actor": 7.0}))
    assert flow.in_flight == 1
    assert _iteration(flow, V1, "new", seq=2) == ROLL_OUT
    assert flow.at_quota(V1)
    flow.observe(_w((2, "learner-a"), {"a": 2.0}))  # both done (one used, one dropped: the same to the actor)
    assert flow.in_flight == 0 and flow.counters["quota_resets_total"] == 0
    flow.observe(_w((3, "learner-a"), {"other-actor": 9.0}))  # nothing of ours: the count stays
    assert flow.in_flight == 0


def test_republish_of_the_weights_in_use_resets_the_count() -> None:
    flow = ChunkFlow(1, "a")
    flow.observe(_w(V0, {}))
    assert _iteration(flow, V0, "new", seq=0) == ROLL_OUT
    assert _iteration(flow, V0, "none") == AT_QUOTA
    flow.observe(_w(V0, {}))
    assert _iteration(flow, V0, "same", seq=1) == ROLL_OUT  # the learner re-published v0 while waiting: go on
    assert flow.counters["quota_resets_total"] == 1 and flow.in_flight == 1
    assert _iteration(flow, V0, "none") == AT_QUOTA
    # a re-publish with room left resets nothing (the learner's routine re-publish for joining actors)
    flow2 = ChunkFlow(3, "a")
    flow2.observe(_w(V0, {}))
    _iteration(flow2, V0, "new", seq=0)
    assert _iteration(flow2, V0, "same", seq=1) == ROLL_OUT and flow2.in_flight == 2
    assert flow2.counters["quota_resets_total"] == 0


def test_another_incarnation_clears_the_count_and_so_does_a_new_version_without_done_seq() -> None:
    flow = ChunkFlow(2, "a")
    flow.observe(_w(V0, {}))
    flow.sent(0)
    flow.sent(1)
    flow.observe(_w(RESTARTED, {}))  # the old learner's queue is gone with it
    assert flow.in_flight == 0
    old = ChunkFlow(2, "a")  # a learner that reports nothing: the per-version rule of before
    old.observe(_w(V0))
    old.sent(0)
    old.sent(1)
    old.observe(_w(V0))
    assert old.in_flight == 2  # a re-publish of the same version is no news
    old.observe(_w(V1))
    assert old.in_flight == 0
    assert is_republish({"version": 0, "incarnation": "learner-a"}, V0)
    assert not is_republish({"version": 0, "incarnation": "learner-b"}, V0)
    assert not is_republish({"version": 1, "incarnation": "learner-a"}, V0)
    assert not is_republish({"version": -1}, None)  # nothing is in use before the first weights
    assert weights_policy({"version": 3}) == (3, "")
    assert chunk_policy({"policy_version": 2, "policy_incarnation": "x"}) == (2, "x")
    assert chunk_policy({"policy_version": 2}) == (2, "")


def test_drops_are_counted_by_reason_and_are_never_in_flight() -> None:
    flow = ChunkFlow(1, "a")
    flow.observe(_w(V0, {}))
    assert _iteration(flow, V0, "new") == ROLL_OUT
    flow.dropped("no_prior_reward")  # no reward replica answered
    assert not flow.at_quota(V0)  # the dropped chunk was never sent: roll out again
    assert _iteration(flow, V0, "none") == ROLL_OUT
    flow.dropped("unpublishable")
    assert _iteration(flow, V0, "none", seq=2) == ROLL_OUT
    c = flow.counters
    assert (
        c["chunks_dropped_total"],
        c["chunks_dropped_no_prior_reward_total"],
        c["chunks_dropped_unpublishable_total"],
        c["chunks_sent_total"],
    ) == (2, 1, 1, 1)
    assert flow.at_quota(V0)
    with pytest.raises(ValueError, match="unknown drop reason"):
        flow.dropped("lost")


def test_capacity_from_config() -> None:
    assert ChunkFlow.from_config(load_config(overrides=["ppo.max_policy_lag=2"])).per_version == 3
    assert ChunkFlow.from_config(load_config(overrides=["env.chunks_per_version=5"])).per_version == 5
    assert ChunkFlow.from_config(load_config(), "actor-7").actor_id == "actor-7"
    with pytest.raises(ValueError):
        ChunkFlow(0)


def _simulate(rollout_s: list[float], update_s: float, horizon_s: float = 200.0) -> dict[str, Any]:
    """Event-driven timeline of actors (this flow, capacity 2 = max lag 1 + 1; ``math.inf``: a live actor that
    never sends) and a learner with the service's rules: FIFO queue, one chunk per live actor per update, chunks
    more than 1 version old dropped, ``done_seq`` published with each new version. No republish, so no reset:
    whatever progress is made, the count alone allows it."""
    n = len(rollout_s)
    flows = [ChunkFlow(2, f"a{i}") for i in range(n)]
    seq = [0] * n
    busy: list[float | None] = [None] * n  # end of the rollout in progress
    made_with = [0] * n  # the version each actor's rollout in progress uses
    waited, wait_from = [0.0] * n, [0.0] * n
    version = 0
    queue: list[tuple[int, int, int]] = []  # (actor, seq, version)
    done: dict[str, float] = {}
    used = 0
    stale = [0] * n
    learner_busy: float | None = None
    popped: list[tuple[int, int, int]] = []
    learner_idle, idle_from = 0.0, 0.0

    def finish(i: int, s: int) -> None:
        done[f"a{i}"] = float(max(s, done.get(f"a{i}", -1.0)))

    t = 0.0
    for f in flows:
        f.observe({"version": 0, "incarnation": "L", "done_seq": {}})
    while t < horizon_s:
        for i in range(n):  # idle actors roll out if they may
            if busy[i] is None and not flows[i].at_quota((version, "L")):
                waited[i] += t - wait_from[i]
                busy[i], made_with[i] = t + rollout_s[i], version
        if learner_busy is None and len(queue) >= n:
            learner_idle += t - idle_from
            popped, queue = queue[:n], queue[n:]
            learner_busy = t + update_s
        t = min(x for x in [*busy, learner_busy] if x is not None and math.isfinite(x))
        for i in range(n):
            if busy[i] == t:  # a chunk arrives
                flows[i].sent(seq[i])
                if version - made_with[i] > 1:
                    stale[i] += 1
                    finish(i, seq[i])
                else:
                    queue.append((i, seq[i], made_with[i]))
                seq[i] += 1
                busy[i], wait_from[i] = None, t
        if learner_busy == t:  # an update ends: publish v+1 with what is done, age out the queue
            version, learner_busy, idle_from = version + 1, None, t
            used += len(popped)
            for i, s, _ in popped:
                finish(i, s)
            for i, s, _v in [c for c in queue if version - c[2] > 1]:
                stale[i] += 1
                finish(i, s)
            queue = [c for c in queue if version - c[2] <= 1]
            for f in flows:
                f.observe({"version": version, "incarnation": "L", "done_seq": dict(done)})
    return {"sent": seq, "used": used, "stale": stale, "waited": waited, "learner_idle": learner_idle}


def test_a_slow_learner_gets_no_stale_chunks_and_a_fast_one_no_waiting_actor() -> None:
    # learner-bound (update 1.6 s, rollout 0.9 s: the fp32 learner of a 2-core AVX2 machine): the actor waits
    # instead of producing chunks that would age out (a fresh quota per version made 44 % of them stale here)
    slow = _simulate([0.9], update_s=1.6)
    assert slow["stale"] == [0] and slow["waited"][0] > 0.0
    assert slow["learner_idle"] < 1.0  # only the first rollout: one update after another
    # actor-bound (update 0.45 s, rollout 0.65 s): each update reports the chunk done, the actor never waits
    fast = _simulate([0.65], update_s=0.45)
    assert fast["waited"] == [0.0] and fast["stale"] == [0]
    assert fast["sent"][0] >= 200.0 / 0.65 - 1


def test_actors_of_unequal_speed_and_a_silent_live_actor_do_not_stall_the_learner() -> None:
    # one actor 3x faster than the other, two chunks per update: the fast one is not held to the slow one's pace
    # (a credit of one per version would), and none of its chunks goes stale; it waits for the report of its
    # chunks done, which comes with the next version; the slow one's rollout spans two versions, so at max lag 1
    # some of its chunks are too old whatever the flow rule
    mixed = _simulate([0.5, 1.5], update_s=0.4)
    assert mixed["stale"][0] == 0
    assert mixed["sent"][0] >= 2 * mixed["sent"][1]  # 294 against 133 (its own pace: 400 against 133)
    # a live actor that sends nothing (paused, or still building its envs) while the learner wants one chunk
    # per live actor: the other actor's two chunks in flight fill the batch, no republish needed
    silent = _simulate([0.5, math.inf], update_s=0.3)
    assert silent["stale"] == [0, 0]
    assert silent["used"] >= 0.7 * (200.0 / 0.5)  # 308 of its 400 at full pace: it waits out each update
