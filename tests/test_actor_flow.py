"""The actor's flow control (services/actor/flow.py): quota, republish reset and drops, by hand-worked sequences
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


def test_quota_per_version_then_wait() -> None:
    flow = ChunkFlow(2)
    assert flow.weights_timeout(None) == WAIT_S  # nothing loaded yet: block on the weights queue
    assert _iteration(flow, None, "none") == NO_POLICY
    assert _iteration(flow, None, "new", after=V0) == ROLL_OUT  # first weights: go
    assert flow.weights_timeout(V0) == 0.0  # under the quota: only poll
    assert _iteration(flow, V0, "none") == ROLL_OUT
    assert flow.at_quota(V0) and flow.weights_timeout(V0) == WAIT_S  # 2 chunks with v0
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert flow.counters["waits_for_policy_total"] == 2 and flow.counters["chunks_sent_total"] == 2
    # a newer version: its own quota from its first chunk
    assert _iteration(flow, V0, "new", after=V1) == ROLL_OUT
    assert flow.policy == V1 and flow.count == 1 and not flow.at_quota(V1)
    assert flow.counters["quota_resets_total"] == 0


def test_republish_of_the_weights_in_use_resets_the_quota() -> None:
    flow = ChunkFlow(1)
    assert _iteration(flow, None, "new", after=V0) == ROLL_OUT
    assert _iteration(flow, V0, "none") == AT_QUOTA
    assert _iteration(flow, V0, "same") == ROLL_OUT  # the learner re-published v0 while waiting: one more round
    assert flow.counters["quota_resets_total"] == 1 and flow.count == 1
    assert _iteration(flow, V0, "none") == AT_QUOTA
    # a re-publish below the quota resets nothing (the learner's routine re-publish for joining actors)
    flow2 = ChunkFlow(3)
    _iteration(flow2, None, "new", after=V0)
    assert _iteration(flow2, V0, "same") == ROLL_OUT and flow2.count == 2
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
    with pytest.raises(ValueError):
        ChunkFlow(0)
