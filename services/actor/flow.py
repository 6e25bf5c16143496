"""The actor's flow control, without I/O: when to roll out a chunk, and what happened to each one.

The service loop (services/actor/service.py) asks and tells ``ChunkFlow`` at each iteration; it does the waiting,
the publishing and the logging. The rules (docs/actor.md, "Flow control"):

1. **Quota.** At most ``per_version`` chunks are sent with one policy (version, incarnation); chunks older than
   ``ppo.max_policy_lag`` versions are dropped by the learner anyway, so more only burns a core.
2. **Wait.** At its quota (or before any policy) the loop blocks up to ``WAIT_S`` on the weights queue; otherwise
   it only polls it. Still at the quota after that, it waits again (``waits_for_policy_total``).
3. **Republish reset.** A re-publish of the weights in use (same version *and* incarnation) received at the quota
   resets the count (``quota_resets_total``): the learner re-publishes only after ``ppo.republish_s`` without an
   update, i.e. while it waits for data the quota withholds. New weights (another version or incarnation) start a
   count of their own with their first chunk.
4. **Drops.** A chunk that gets no prior reward (no reward replica answered) or cannot be encoded is dropped and
   counted (``chunks_dropped_total``, by reason too); a dropped chunk does not use the quota.
"""

from __future__ import annotations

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
    """Quota, republish reset and drop counting of one actor (rules in the module docstring)."""

    def __init__(self, per_version: int) -> None:
        if per_version < 1:
            raise ValueError(f"chunks per policy version must be >= 1, got {per_version}")
        self.per_version = int(per_version)
        self.policy: Policy | None = None  # the policy of the chunks counted
        self.count = 0  # chunks sent with it since its first one or the last quota reset
        self.counters: dict[str, float] = {
            "chunks_sent_total": 0.0,
            "chunks_dropped_total": 0.0,
            "waits_for_policy_total": 0.0,
            "quota_resets_total": 0.0,
            **{f"chunks_dropped_{r}_total": 0.0 for r in DROP_REASONS},
        }

    @classmethod
    def from_config(cls, cfg: Config) -> ChunkFlow:
        """``env.chunks_per_version``, 0 meaning ``ppo.max_policy_lag + 1`` (nothing sent goes stale)."""
        return cls(cfg.env.chunks_per_version or cfg.ppo.max_policy_lag + 1)

    def at_quota(self, policy: Policy | None) -> bool:
        """Rule 1: ``policy`` (the one loaded; None: none yet) has sent its ``per_version`` chunks."""
        return policy is not None and policy == self.policy and self.count >= self.per_version

    def weights_timeout(self, policy: Policy | None) -> float:
        """Rule 2: seconds to block on the weights queue before deciding (0: just poll)."""
        return WAIT_S if policy is None or self.at_quota(policy) else 0.0

    def admit(self, was_at_quota: bool, policy: Policy | None, got: str) -> str:
        """After the loop adopted weights (``got``: 'new', 'same' = a re-publish of those in use, 'none'): may it
        roll out with ``policy`` (the one loaded now)? ROLL_OUT, AT_QUOTA (rules 2, 3) or NO_POLICY."""
        if was_at_quota and policy == self.policy:
            if got != "same":
                self.counters["waits_for_policy_total"] += 1
                return AT_QUOTA
            self.count = 0  # rule 3
            self.counters["quota_resets_total"] += 1
        return NO_POLICY if policy is None else ROLL_OUT

    def sent(self, policy: Policy) -> None:
        """A chunk rolled out with ``policy`` was published (rule 1 counts it)."""
        if policy != self.policy:
            self.policy, self.count = policy, 0
        self.count += 1
        self.counters["chunks_sent_total"] += 1

    def dropped(self, reason: str) -> None:
        """A chunk was not published (rule 4): one of ``DROP_REASONS``."""
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason '{reason}' (known: {DROP_REASONS})")
        self.counters["chunks_dropped_total"] += 1
        self.counters[f"chunks_dropped_{reason}_total"] += 1
