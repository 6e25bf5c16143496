"""ADP reward serving: throughput (windows/s) and p50/p99 latency per batch size, in-process vs over zenoh.

Both paths run in this process on one torch thread (``torch.set_num_threads(1)``): the in-process baseline calls
``RewardCore.rewards`` directly; the zenoh path sends ``reward_request`` queries through an embedded router on
loopback to a reward replica (``services.discriminator.service.run``, its own session, on a thread) via
``RewardClient``. The ratio is the price of the network hop (encode, two zenoh hops, decode, queue).

    python bench/bench_reward.py [--batches 1 64 1024 8192] [--seconds 2] [--hidden 1024 512]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import threading
import time
from collections.abc import Callable

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from common.config import DatasetConfig, load_config
from common.prior.features import XI_DIM
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from services.discriminator.client import RewardClient
from services.discriminator.core import RewardCore, TrainerCore
from services.discriminator.service import run
from services.runtime import ServiceRuntime


def measure_pair(
    a: Callable[[], object], b: Callable[[], object], seconds: float, min_iters: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """Latencies (s) of ``a`` and ``b`` called alternately for about ``seconds``: interleaving makes both paths
    see the same background load (the machine is shared), so their ratio is fair even when absolute figures drift."""
    for _ in range(3):  # warm-up: allocator, zenoh routes
        a(), b()
    la: list[float] = []
    lb: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(la) < min_iters:
        for fn, out in ((a, la), (b, lb)):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return np.asarray(la), np.asarray(lb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 8192])
    ap.add_argument("--seconds", type=float, default=2.0, help="measuring time per batch size and path")
    ap.add_argument("--hidden", type=int, nargs="+", default=[1024, 512])
    ap.add_argument("--window", type=int, default=DatasetConfig().window, help="K; windows have K * 22 values")
    args = ap.parse_args()
    torch.set_num_threads(1)
    console = Console()
    W = args.window * XI_DIM
    router = tp.EmbeddedRouter().start()
    cfg = load_config(overrides=[f'transport.connect=["{router.endpoint}"]'])
    cfg = dataclasses.replace(
        cfg,
        discriminator=dataclasses.replace(
            cfg.discriminator, hidden=tuple(args.hidden), max_reward_batch=max(args.batches)
        ),
    )
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(1024, W)).astype(np.float32)
    body = TrainerCore(cfg.discriminator, ref, ref.mean(0), ref.std(0), "bench").weights_body()

    local = RewardCore(cfg.discriminator, "local")
    local.load_weights(body)
    side = tp.open_session(cfg.transport)
    # stands in for the trainer: answers the replica's disc_weights_query with the same weights
    weights_q = zw.MessageQueryable(
        side, tp.DISC_WEIGHTS, lambda _m: ("disc_weights", body), expect="disc_weights_query"
    )
    rt = ServiceRuntime(cfg, role="reward", instance_id="bench-replica", connect=[router.endpoint])
    thread = threading.Thread(target=run, args=(cfg, rt), kwargs={"role": "reward"}, daemon=True)
    thread.start()
    client = RewardClient(side, cfg, client_id="bench")
    if not client.wait_for_replicas(1, 30.0):
        raise SystemExit("the reward replica did not come up")

    table = Table(title=f"ADP reward serving, D hidden {args.hidden}, window {W}, 1 torch thread")
    for col in (
        "batch",
        "in-proc win/s",
        "in-proc p50 ms",
        "in-proc p99 ms",
        "zenoh win/s",
        "zenoh p50 ms",
        "zenoh p99 ms",
        "zenoh/in-proc throughput",
    ):
        table.add_column(col, justify="right")
    try:
        for B in args.batches:
            w = rng.normal(size=(B, W)).astype(np.float32)
            np.testing.assert_allclose(client.rewards(w)[0], local.rewards(w)[0], rtol=1e-5, atol=1e-6)
            ll, lz = measure_pair(
                functools.partial(local.rewards, w), functools.partial(client.rewards, w), 2 * args.seconds
            )
            (p50_l, p99_l), (p50_z, p99_z) = np.percentile(ll, [50, 99]), np.percentile(lz, [50, 99])
            tl, tz = B / ll.mean(), B / lz.mean()  # windows/s over back-to-back calls
            table.add_row(
                str(B),
                f"{tl:,.0f}",
                f"{1e3 * p50_l:.3f}",
                f"{1e3 * p99_l:.3f}",
                f"{tz:,.0f}",
                f"{1e3 * p50_z:.3f}",
                f"{1e3 * p99_z:.3f}",
                f"{tz / tl:.2f}",
            )
            console.print(f"batch {B}: in-process {tl:,.0f} win/s, zenoh {tz:,.0f} win/s, ratio {tz / tl:.2f}")
    finally:
        console.print(table)
        client.close()
        rt.stop.set()
        thread.join(timeout=10)
        rt.close()
        weights_q.close()
        side.close()
        router.close()


if __name__ == "__main__":
    main()
