"""The actor's flow control (services/actor/flow.py): credit, republish reset and drops, by hand-worked sequences
of what the service loop sees."""

from __future__ import annotations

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


def _iteration(
    flow: ChunkFlow, policy: tuple[int, str] | None, got: str, after: tuple[int, str] | None = None, send: bool = True
) -> str:
    """One loop iteration: ``policy`` loaded before the adoption, ``after`` (default: the same) after it."""
    was = flow.at_quota(policy)
    now = policy if after is None else after
    verdict = flow.admit(was, now, got)
    if verdict == ROLL_OUT and send and now is not None:
        flow.sent(now)
    return verdict


def test_credit_per_chunk_then_wait() -> None:
    flow = ChunkFlow(2)
    assert flow.weights_timeout(None) == WAIT_S  # nothing loaded yet: block on the weights queue
    assert _iteration(flow, None, "none") == NO_POLICY
    assert _iteration(flow, None, "new", after=V0) == ROLL_OUT  # first weights: go
    assert flow.weights_timeout(V0) == 0.0  # credit left: only poll
    assert _iteration(flow, V0, "none") == ROLL_OUT
    assert flow.at_quota(V0) and flow.weights_timeout(V0) == WAIT_S  # 2 chunks with v0: no credit
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert flow.counters["waits_for_policy_total"] == 2 and flow.counters["chunks_sent_total"] == 2
    # one version newer: one credit (the learner used one chunk), not a whole new quota
    assert flow.credit_for(V1) == 1
    assert _iteration(flow, V0, "new", after=V1) == ROLL_OUT
    assert flow.policy == V1 and flow.credit == 0 and flow.at_quota(V1)
    assert _iteration(flow, V1, "none") == AT_QUOTA
    # three versions newer: refilled up to the capacity, no further
    assert flow.credit_for((4, "learner-a")) == 2
    assert flow.counters["quota_resets_total"] == 0


def test_refill_per_version_and_capacity() -> None:
    flow = ChunkFlow(3, refill=2)
    _iteration(flow, None, "new", after=V0)
    _iteration(flow, V0, "none")
    _iteration(flow, V0, "none")
    assert flow.credit == 0
    assert flow.credit_for(V1) == 2 and flow.credit_for((2, "learner-a")) == 3
    assert flow.credit_for(RESTARTED) == 3  # another learner: its versions are not comparable, full capacity
    with pytest.raises(ValueError):
        ChunkFlow(2, refill=0)


def _simulate(rollout_s: float, update_s: float, horizon_s: float = 200.0) -> dict[str, float]:
    """Event-driven timeline of one actor (this flow, capacity 2 = max lag 1 + 1) and a learner with the service's
    rules (FIFO queue, one chunk per update, chunks more than 1 version old dropped): chunks sent, used, stale and
    the actor's time spent waiting for weights."""
    flow, version = ChunkFlow(2), 0
    queue: list[int] = []  # policy versions of the chunks waiting
    used = stale = 0
    waited = wait_from = 0.0
    actor_done: float | None = rollout_s  # first rollout with v0 (published at t = 0)
    actor_policy = (0, "L")
    learner_done: float | None = None  # end of the update in progress
    t = 0.0
    while t < horizon_s:
        t = min(x for x in (actor_done, learner_done) if x is not None)
        if learner_done is not None and t == learner_done:  # an update ends: publish v+1, age out the queue
            version, learner_done = version + 1, None
            stale += sum(1 for v in queue if version - v > 1)
            queue = [v for v in queue if version - v <= 1]
        if actor_done is not None and t == actor_done:  # a chunk arrives
            flow.sent(actor_policy)
            queue.append(actor_policy[0])
            actor_done = None
            wait_from = t
        if actor_done is None:  # the actor adopts the newest weights and rolls out if it has credit
            policy = (version, "L")
            if not flow.at_quota(policy):
                waited += t - wait_from
                actor_done, actor_policy = t + rollout_s, policy
        if learner_done is None and queue:
            queue.pop(0)
            used += 1
            learner_done = t + update_s
    return {"sent": flow.counters["chunks_sent_total"], "used": used, "stale": stale, "waited": waited}


def test_a_slow_learner_gets_no_stale_chunks_and_a_fast_one_no_waiting_actor() -> None:
    # learner-bound (update 1.6 s, rollout 0.9 s: the fp32 learner of a 2-core AVX2 machine): the actor waits
    # instead of producing chunks that would age out; everything it sends is used
    slow = _simulate(rollout_s=0.9, update_s=1.6)
    assert slow["stale"] == 0 and slow["waited"] > 0.0
    assert slow["sent"] - slow["used"] <= 2  # at most the capacity still in flight at the horizon
    assert slow["used"] >= 200.0 / 1.6 - 2  # the learner never starves: one update after another
    # actor-bound (update 0.45 s, rollout 0.65 s): each chunk brings a new version, the actor never waits
    fast = _simulate(rollout_s=0.65, update_s=0.45)
    assert fast["waited"] == 0.0 and fast["stale"] == 0
    assert fast["sent"] >= 200.0 / 0.65 - 1


def test_republish_of_the_weights_in_use_resets_the_quota() -> None:
    flow = ChunkFlow(1)
    assert _iteration(flow, None, "new", after=V0) == ROLL_OUT
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert _iteration(flow, V0, "same") == ROLL_OUT  # the learner re-published v0 while waiting: one more round
    assert flow.counters["quota_resets_total"] == 1 and flow.credit == 0
    assert _iteration(flow, V0, "none") == AT_QUOTA
    # a re-publish with credit left resets nothing (the learner's routine re-publish for joining actors)
    flow2 = ChunkFlow(3)
    _iteration(flow2, None, "new", after=V0)
    assert _iteration(flow2, V0, "same") == ROLL_OUT and flow2.credit == 1
    assert flow2.counters["quota_resets_total"] == 0


def test_a_restarted_learner_at_the_same_version_is_new_weights() -> None:
    flow = ChunkFlow(1)
    _iteration(flow, None, "new", after=V0)
    assert flow.at_quota(V0) and not flow.at_quota(RESTARTED)
    assert _iteration(flow, V0, "new", after=RESTARTED) == ROLL_OUT
    assert flow.policy == RESTARTED and flow.counters["quota_resets_total"] == 0
    assert is_republish({"version": 0, "incarnation": "learner-a"}, V0)
    assert not is_republish({"version": 0, "incarnation": "learner-b"}, V0)
    assert not is_republish({"version": 1, "incarnation": "learner-a"}, V0)
    assert not is_republish({"version": -1}, None)  # nothing is in use before the first weights
    assert weights_policy({"version": 3}) == (3, "")
    assert chunk_policy({"policy_version": 2, "policy_incarnation": "x"}) == (2, "x")
    assert chunk_policy({"policy_version": 2}) == (2, "")


def test_drops_are_counted_by_reason_and_use_no_quota() -> None:
    flow = ChunkFlow(1)
    assert _iteration(flow, None, "new", after=V0, send=False) == ROLL_OUT
    flow.dropped("no_prior_reward")  # no reward replica answered
    assert not flow.at_quota(V0)  # the dropped chunk did not count: roll out again
    assert _iteration(flow, V0, "none", send=False) == ROLL_OUT
    flow.dropped("unpublishable")
    assert _iteration(flow, V0, "none") == ROLL_OUT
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


def test_quota_from_config() -> None:
    assert ChunkFlow.from_config(load_config(overrides=["ppo.max_policy_lag=2"])).per_version == 3
    assert ChunkFlow.from_config(load_config(overrides=["env.chunks_per_version=5"])).per_version == 5
    assert ChunkFlow.from_config(load_config()).refill == 1  # auto batch: one chunk per actor per update
    assert ChunkFlow.from_config(load_config(overrides=["ppo.chunks_per_update=3"])).refill == 3
    with pytest.raises(ValueError):
        ChunkFlow(0)
