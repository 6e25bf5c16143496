"""``RewardClient``: what actors / the learner call to get ADP rewards r^D from the live reward replicas.

Queries are spread by the client, round-robin over the replicas that liveliness reports alive, each on the
replica's own key (``transport.reward_key``). A replica that times out (each attempt gets its share of the
query timeout), is busy, fails or sends a malformed reply is skipped and the same batch goes to the next one, so
a replica leaving mid-run costs one retry, not an error; a replica joining is used from its first liveliness
token on. See docs/discriminator.md for why not zenoh's own query targeting.
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from typing import Any

import numpy as np
import zenoh

from common.wire import transport as tp
from common.wire.codec import WireError
from common.wire.messages import check_reward_reply_for
from common.wire.transport import RemoteError, TransportError, TransportTimeout

MIN_ATTEMPT_S = 0.5  # an attempt's own timeout is never shorter (loopback replies take ~ms, a busy one ~100 ms)


class RewardUnavailable(TransportError):
    """No live reward replica answered a batch (all tries failed or none is alive)."""


class RewardClient:
    """``RewardClient(session, cfg).rewards(windows) -> (r^D [N], D [N], d_version)``; ``cfg`` is the whole Config."""

    def __init__(self, session: zenoh.Session, cfg: Any, *, client_id: str = "", wait_s: float | None = None) -> None:
        self._session = session
        self._dcfg = cfg.discriminator
        self._timeout = float(cfg.transport.query_timeout_s)
        self._wait_s = self._timeout if wait_s is None else float(wait_s)  # how long to wait for a first replica
        self._id = client_id or uuid.uuid4().hex[:8]
        self._watcher = tp.AliveWatcher(session, "reward")
        self._shared = session.declare_querier(tp.REWARD_SHARED)  # only for its matching status (readiness)
        self._rr = itertools.count()
        self._lock = threading.Lock()
        self._seq = itertools.count()
        self.last_replica = ""
        self.counters: dict[str, float] = {
            "queries_total": 0.0,
            "windows_total": 0.0,
            "retries_total": 0.0,
            "failures_total": 0.0,
            "bad_replies_total": 0.0,
        }

    def replicas(self) -> list[str]:
        """Ids of the reward replicas alive now, sorted."""
        return sorted(i for _, i in self._watcher.alive())

    def wait_for_replicas(self, n: int = 1, timeout: float | None = None) -> bool:
        """Block until at least ``n`` replicas are alive."""
        return self._watcher.wait_for(lambda s: len(s) >= n, self._wait_s if timeout is None else timeout)

    def _order(self) -> list[str]:
        ids = self.replicas()
        if not ids and self.wait_for_replicas(1):
            ids = self.replicas()
        if not ids:
            return []
        with self._lock:
            start = next(self._rr) % len(ids)
        return ids[start:] + ids[:start]  # round-robin start, then the others as fall-backs

    def _ready(self) -> bool:
        """Some replica serves rewards (a replica declares its queryable only once it holds D weights)."""
        return bool(self._shared.matching_status.matching)  # type: ignore[attr-defined]

    def attempt_timeout(self) -> float:
        """One attempt's share of ``transport.query_timeout_s``: total / reward_retries (at least MIN_ATTEMPT_S),
        so a hung replica costs one share, not the whole budget the next replica needed."""
        retries = max(1, int(self._dcfg.reward_retries))
        return min(self._timeout, max(MIN_ATTEMPT_S, self._timeout / retries))

    def _one(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        deadline = time.monotonic() + self._timeout
        per_attempt = self.attempt_timeout()
        errors: list[str] = []
        order: list[str] = []
        attempt = 0
        while True:
            order = self._order()
            for rid in order[: max(1, int(self._dcfg.reward_retries))]:
                if attempt:
                    self.counters["retries_total"] += 1
                attempt += 1
                body = {"request_id": f"{self._id}-{next(self._seq)}", "windows": windows, "actor_id": self._id}
                try:
                    msg = tp.query_msg(
                        self._session,
                        tp.reward_key(rid),
                        "reward_request",
                        body,
                        timeout=max(0.1, min(per_attempt, deadline - time.monotonic())),
                        expect="reward_reply",
                    )
                except RemoteError as e:
                    if e.error == "bad_request":
                        raise  # the batch itself is wrong: another replica would say the same
                    errors.append(f"{rid}: {e}")
                    continue
                except TransportTimeout as e:  # gone, not ready yet, or too slow: try the next one
                    errors.append(f"{rid}: {e}")
                    continue
                except WireError as e:  # a malformed reply: that replica's bug (or version), not our batch
                    self.counters["bad_replies_total"] += 1
                    errors.append(f"{rid}: malformed reply: {e}")
                    continue
                b = msg.body
                try:
                    check_reward_reply_for(b, windows.shape[0])
                except WireError as e:  # a reply of another size: that replica's bug, not our batch
                    self.counters["bad_replies_total"] += 1
                    errors.append(f"{rid}: malformed reply: {e}")
                    continue
                self.last_replica = str(b["replica_id"])
                return b["rewards"], b["d"], int(b["d_version"])
            left = deadline - time.monotonic()
            if left <= 0:
                break
            # Nobody answered (replicas starting up, or one just left): wait for a ready replica, then go again.
            tp.wait_until(self._ready, left)
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))  # backoff: liveliness may lag the route
        self.counters["failures_total"] += 1
        alive = ", ".join(order) or "none alive"
        raise RewardUnavailable(f"no reward replica answered ({alive}): {'; '.join(errors[-4:]) or 'no replica'}")

    def rewards(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """r^D [N] (float32), D [N] and the (oldest) D version used, for raw windows [N, K*F] (or [N, K, F]).

        Batches above ``discriminator.max_reward_batch`` are split; each part may go to another replica.
        """
        w = np.asarray(windows, dtype=np.float32)
        w = w.reshape(w.shape[0], -1)
        self.counters["queries_total"] += 1
        self.counters["windows_total"] += float(w.shape[0])
        step = max(1, int(self._dcfg.max_reward_batch))
        if w.shape[0] <= step:
            return self._one(w)
        parts = [self._one(w[i : i + step]) for i in range(0, w.shape[0], step)]
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), min(p[2] for p in parts))

    def close(self) -> None:
        self._shared.undeclare()
        self._watcher.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
