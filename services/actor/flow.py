"""The actor's flow control, without I/O: when to roll out a chunk, and what happened to each one.

The service loop (services/actor/service.py) asks and tells ``ChunkFlow`` at each iteration; it does the waiting,
the publishing and the logging. The rules (docs/actor.md, "Flow control"):

1. **Chunks in flight.** An actor keeps at most ``capacity`` chunks in flight (``env.chunks_per_version``, 0:
   ``ppo.max_policy_lag + 1``): sent, and not yet reported done by the learner. Each ``policy_weights`` carries
   ``done_seq``, per actor the highest seq of its chunks that no longer wait at the learner (used in an update,
   or dropped for any reason); the chunks up to it leave the count. So an actor never rolls out what the
   learner could only drop: when the learner is the bottleneck the actor waits, and the core it frees goes to
   the learner (a fresh quota per policy version, the rule before, left one chunk over per update on a 2-core
   machine whose PPO update took longer than a rollout: 41 % of the chunks went stale); when the actors are the
   bottleneck each update reports their chunks done and they never wait. Weights from another learner
   incarnation clear the count (that learner's queue is gone); weights without ``done_seq`` clear it at each new
   version (the old rule).
2. **Wait.** At capacity (or before any policy) the loop blocks up to ``WAIT_S`` on the weights queue; otherwise it
   only polls it. Still at capacity after that, it waits again (``waits_for_policy_total``).
3. **Republish reset.** A re-publish of the weights in use (same version *and* incarnation) received at capacity
   clears the count (``quota_resets_total``): the learner re-publishes only after ``ppo.republish_s`` without an
   update, i.e. while it waits for data the count withholds (chunks lost on the way, or more chunks per update
   than the live actors may have in flight).
4. **Drops.** A chunk that gets no prior reward (no reward replica answered) or cannot be encoded is dropped and
   counted (``chunks_dropped_total``, by reason too); it was never in flight.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

from common.config import Config

Policy = tuple[int, str]  # (version, incarnation) of policy weights
WAIT_S = 0.5  # how long one iteration blocks on the weights queue when it has nothing else to do

# what admit() tells the loop
ROLL_OUT, AT_QUOTA, NO_POLICY = "roll_out", "at_quota", "no_policy"
# why a chunk was not sent
DROP_REASONS = ("no_prior_reward", "unpublishable")


def weights_policy(body: Mapping[str, Any]) -> Policy:
    """(version, incarnation) of a ``policy_weights`` body (-1, '' where absent)."""
    return int(body.get("version", -1)), str(body.get("incarnation") or "")


def chunk_policy(body: Mapping[str, Any]) -> Policy:
    """(version, incarnation) a ``rollout_chunk`` body was rolled out with."""
    return int(body["policy_version"]), str(body.get("policy_incarnation") or "")


def is_republish(body: Mapping[str, Any], in_use: Policy | None) -> bool:
    """``body`` holds the weights in use: version and incarnation both match (a restarted learner counts its
    versions again, so a matching version alone is not enough)."""
    return in_use is not None and weights_policy(body) == in_use


class ChunkFlow:
    """Chunks in flight, republish reset and drop counting of one actor (rules in the module docstring)."""

    def __init__(self, per_version: int, actor_id: str = "") -> None:
        if per_version < 1:
            raise ValueError(f"chunks in flight per actor must be >= 1, got {per_version}")
        self.per_version = int(per_version)  # the capacity
        self.actor_id = actor_id
        self.pending: deque[int] = deque()  # seqs of the chunks sent and not yet reported done, oldest first
        self.seen: Policy | None = None  # the newest weights observed
        self.counters: dict[str, float] = {
            "chunks_sent_total": 0.0,
            "chunks_dropped_total": 0.0,
            "waits_for_policy_total": 0.0,
            "quota_resets_total": 0.0,
            **{f"chunks_dropped_{r}_total": 0.0 for r in DROP_REASONS},
        }

    @classmethod
    def from_config(cls, cfg: Config, actor_id: str = "") -> ChunkFlow:
        """Capacity ``env.chunks_per_version`` (0: ``ppo.max_policy_lag + 1``)."""
        return cls(cfg.env.chunks_per_version or cfg.ppo.max_policy_lag + 1, actor_id)

    @property
    def in_flight(self) -> int:
        return len(self.pending)

    def observe(self, body: Mapping[str, Any]) -> None:
        """Rule 1: a ``policy_weights`` body seen (adopted or not): its ``done_seq`` for this actor retires the
        chunks up to it; another incarnation's weights clear the count, and so does a new version without it."""
        policy = weights_policy(body)
        if self.seen is not None and policy[1] != self.seen[1]:
            self.pending.clear()  # another learner process: what the old one had queued is gone
        done = body.get("done_seq")
        if done is None:
            if policy != self.seen:
                self.pending.clear()
        elif (d := done.get(self.actor_id)) is not None:
            while self.pending and self.pending[0] <= d:
                self.pending.popleft()
        self.seen = policy

    def at_quota(self, policy: Policy | None) -> bool:
        """Rule 1: ``capacity`` chunks in flight (``policy``: the one loaded; None: none yet, never at capacity)."""
        return policy is not None and len(self.pending) >= self.per_version

    def weights_timeout(self, policy: Policy | None) -> float:
        """Rule 2: seconds to block on the weights queue before deciding (0: just poll)."""
        return WAIT_S if policy is None or self.at_quota(policy) else 0.0

    def admit(self, was_at_quota: bool, policy: Policy | None, got: str) -> str:
        """After the loop adopted weights (``got``: 'new', 'same' = a re-publish of those in use, 'none') and
        observed them: may it roll out with ``policy`` (the one loaded now)? ROLL_OUT, AT_QUOTA or NO_POLICY."""
        if policy is None:
            return NO_POLICY
        if self.at_quota(policy):
            if not (was_at_quota and got == "same"):
                self.counters["waits_for_policy_total"] += 1
                return AT_QUOTA
            self.pending.clear()  # rule 3
            self.counters["quota_resets_total"] += 1
        return ROLL_OUT

    def sent(self, seq: int) -> None:
        """The chunk with ``seq`` was published: it is in flight (rule 1)."""
        self.pending.append(int(seq))
        self.counters["chunks_sent_total"] += 1

    def dropped(self, reason: str) -> None:
        """A chunk was not published (rule 4): one of ``DROP_REASONS``."""
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason '{reason}' (known: {DROP_REASONS})")
        self.counters["chunks_dropped_total"] += 1
        self.counters[f"chunks_dropped_{reason}_total"] += 1
