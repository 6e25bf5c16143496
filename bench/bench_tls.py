"""What mutual TLS + access control cost: put throughput of large messages and query round trips, plain TCP vs
TLS, through an embedded router on loopback (two client sessions in this process).

Each mode gets a fresh router: TCP without credentials, TLS with a fresh CA and the access-control rules (the
learner puts ``adp/policy/weights``, an actor subscribes; an actor queries ``adp/dataset/query``, the dataset
identity serves it). Prints MB/s, round trips/s and the TLS / TCP ratios.

    python bench/bench_tls.py [--mib 2] [--messages 200] [--queries 500]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from common.config import TransportConfig
from common.wire import transport as tp
from common.wire.security import make_credentials


def measure(creds: Path | None, size: int, messages: int, queries: int) -> tuple[float, float]:
    with tp.EmbeddedRouter(credentials_dir=creds) as router:
        cfg = TransportConfig(connect=(router.endpoint,), credentials_dir=str(creds or ""))
        learner, actor, dataset = (tp.open_session(cfg, identity=i) for i in ("learner", "actor", "dataset"))
        try:
            done, count = threading.Event(), [0]

            def on_sample(_s: zenoh.Sample) -> None:
                count[0] += 1
                if count[0] == messages:
                    done.set()

            sub = actor.declare_subscriber(tp.POLICY_WEIGHTS, on_sample)
            pub = tp.declare_publisher(learner, tp.POLICY_WEIGHTS)
            assert tp.wait_for_subscribers(pub, 10.0)
            payload = bytes(size)
            t0 = time.perf_counter()
            for _ in range(messages):
                pub.put(payload)
            assert done.wait(120.0), f"{count[0]}/{messages} messages arrived"
            mbps = messages * size / (time.perf_counter() - t0) / 1e6
            sub.undeclare()

            q = dataset.declare_queryable(tp.DATASET_QUERY, lambda q: q.reply(tp.DATASET_QUERY, b"ok"))
            assert tp.wait_for_queryable(actor, tp.DATASET_QUERY, 10.0)
            t0 = time.perf_counter()
            for _ in range(queries):
                replies = [r for r in actor.get(tp.DATASET_QUERY, payload=b"q", timeout=10.0) if r.ok is not None]
                assert replies
            rtps = queries / (time.perf_counter() - t0)
            q.undeclare()
            return mbps, rtps
        finally:
            for s in (learner, actor, dataset):
                s.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mib", type=float, default=2.0, help="message size in MiB (a rollout chunk is ~1.7 MB)")
    ap.add_argument("--messages", type=int, default=200)
    ap.add_argument("--queries", type=int, default=500)
    args = ap.parse_args()
    size = int(args.mib * 1024 * 1024)
    with tempfile.TemporaryDirectory() as tmp:
        creds = make_credentials(Path(tmp) / "creds")
        tcp = measure(None, size, args.messages, args.queries)
        tls = measure(creds, size, args.messages, args.queries)
    print(
        f"put {args.mib:g} MiB x {args.messages}: tcp {tcp[0]:,.0f} MB/s, tls {tls[0]:,.0f} MB/s, "
        f"ratio tls/tcp {tls[0] / tcp[0]:.2f}"
    )
    print(f"query round trips: tcp {tcp[1]:,.0f}/s, tls {tls[1]:,.0f}/s, ratio tls/tcp {tls[1] / tcp[1]:.2f}")


if __name__ == "__main__":
    main()
