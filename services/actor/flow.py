"""The actor's flow control, without I/O: when to roll out a chunk, and what happened to each one.

The service loop (services/actor/service.py) asks and tells ``ChunkFlow`` at each iteration; it does the waiting,
the publishing and the logging. The rules (docs/actor.md, "Flow control"):

1. **Credit.** Each chunk sent costs one credit; an actor out of credit does not roll out. The credit is capped
   at ``capacity`` (``env.chunks_per_version``, 0: ``ppo.max_policy_lag + 1``). Weights of a newer version of the
   same learner add ``refill`` credits per version they advance (the learner takes one chunk per actor per
   update under ``ppo.chunks_per_update = 0``); weights of another learner incarnation restore the full capacity.
   So an actor keeps at most ``capacity`` chunks ahead of what the learner has used: when the learner is the
   bottleneck the actor waits instead of rolling out chunks that would turn stale in the learner's queue (they
   burned 41 % of the physics on a 2-core machine whose PPO update took longer than a rollout), and the core
   it frees goes to the learner. When the actors are the bottleneck every chunk is followed by a new version, so
   the credit never runs out and rollouts overlap the updates as before.
2. **Wait.** Out of credit (or before any policy) the loop blocks up to ``WAIT_S`` on the weights queue; otherwise
   it only polls it. Still out of credit after that, it waits again (``waits_for_policy_total``).
3. **Republish reset.** A re-publish of the weights in use (same version *and* incarnation) received out of credit
   restores the full capacity (``quota_resets_total``): the learner re-publishes only after ``ppo.republish_s``
   without an update, i.e. while it waits for data the credit withholds.
4. **Drops.** A chunk that gets no prior reward (no reward replica answered) or cannot be encoded is dropped and
   counted (``chunks_dropped_total``, by reason too); a dropped chunk costs no credit.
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
    """Credit, republish reset and drop counting of one actor (rules in the module docstring)."""

    def __init__(self, per_version: int, refill: int = 1) -> None:
        if per_version < 1 or refill < 1:
            raise ValueError(f"chunk credit capacity and refill must be >= 1, got {per_version} and {refill}")
        self.per_version = int(per_version)  # the capacity
        self.refill = int(refill)
        self.policy: Policy | None = None  # the policy of the last chunk sent
        self.credit = self.per_version  # chunks that may still be sent with it
        self.counters: dict[str, float] = {
            "chunks_sent_total": 0.0,
            "chunks_dropped_total": 0.0,
            "waits_for_policy_total": 0.0,
            "quota_resets_total": 0.0,
            **{f"chunks_dropped_{r}_total": 0.0 for r in DROP_REASONS},
        }

    @classmethod
    def from_config(cls, cfg: Config) -> ChunkFlow:
        """Capacity ``env.chunks_per_version`` (0: ``ppo.max_policy_lag + 1``); refill per version: an explicit
        ``ppo.chunks_per_update`` (what one update takes, all from this actor if it is the only one), else 1."""
        return cls(cfg.env.chunks_per_version or cfg.ppo.max_policy_lag + 1, max(1, cfg.ppo.chunks_per_update))

    def credit_for(self, policy: Policy) -> int:
        """Rule 1: the credit rolling out with ``policy`` would have."""
        if self.policy is None or policy == self.policy:
            return self.credit
        if policy[1] == self.policy[1] and policy[0] > self.policy[0]:  # newer version, same learner
            return min(self.per_version, self.credit + self.refill * (policy[0] - self.policy[0]))
        return self.per_version  # another incarnation (or an older version: a learner restarted from a checkpoint)

    def at_quota(self, policy: Policy | None) -> bool:
        """Rule 1: ``policy`` (the one loaded; None: none yet) has no credit left."""
        return policy is not None and self.credit_for(policy) < 1

    def weights_timeout(self, policy: Policy | None) -> float:
        """Rule 2: seconds to block on the weights queue before deciding (0: just poll)."""
        return WAIT_S if policy is None or self.at_quota(policy) else 0.0

    def admit(self, was_at_quota: bool, policy: Policy | None, got: str) -> str:
        """After the loop adopted weights (``got``: 'new', 'same' = a re-publish of those in use, 'none'): may it
        roll out with ``policy`` (the one loaded now)? ROLL_OUT, AT_QUOTA (rules 2, 3) or NO_POLICY."""
        if policy is not None and self.at_quota(policy):
            if not (was_at_quota and got == "same"):
                self.counters["waits_for_policy_total"] += 1
                return AT_QUOTA
            self.credit = self.per_version  # rule 3
            self.counters["quota_resets_total"] += 1
        return NO_POLICY if policy is None else ROLL_OUT

    def sent(self, policy: Policy) -> None:
        """A chunk rolled out with ``policy`` was published (rule 1 charges it)."""
        self.credit = self.credit_for(policy) - 1
        self.policy = policy
        self.counters["chunks_sent_total"] += 1

    def dropped(self, reason: str) -> None:
        """A chunk was not published (rule 4): one of ``DROP_REASONS``."""
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason '{reason}' (known: {DROP_REASONS})")
        self.counters["chunks_dropped_total"] += 1
        self.counters[f"chunks_dropped_{reason}_total"] += 1
