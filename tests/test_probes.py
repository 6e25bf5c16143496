"""The pure pieces of the probe scripts under scripts/ (loaded by path: scripts/ is not a package)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_noise_scale_by_hand() -> None:
    probe = _script("gradient_noise_probe")
    # n = 1000, tr Sigma = 100, |G|^2 = 4: |G_n|^2 = 4 + 100 / 1000 = 4.1, S(b) = 4.1 + (1/b - 1/1000) 100
    sizes = [10, 100, 500]
    got = probe.noise_scale(1000, sizes, [4.1 + (1 / b - 1e-3) * 100 for b in sizes], 4.1)
    assert (got["trSigma"], got["G2"], got["B_simple"]) == pytest.approx((100.0, 4.0, 25.0))
    # a batch gradient no larger than its own noise (|G_n|^2 <= tr / n) resolves nothing: B_simple > n
    assert probe.noise_scale(1000, sizes, [0.1 + (1 / b - 1e-3) * 100 for b in sizes], 0.1)["B_simple"] == float("inf")


def test_noise_scale_recovers_a_known_gradient_distribution() -> None:
    """Per-sample 'gradients' x_i ~ N(G, s^2 I) in d dims, the loss mean(w . x_i) whose gradient is their mean:
    minibatch_grads + noise_scale give back |G|^2 and tr Sigma = d s^2 (an independent, known answer), and the
    mean of the mini-batch gradients is the whole batch's."""
    probe = _script("gradient_noise_probe")
    rng = np.random.default_rng(0)
    d, n, s = 20, 20_000, 3.0
    G = rng.normal(size=d)  # |G|^2 about 20: B_simple = d s^2 / |G|^2 about 9
    x = torch.from_numpy(G + s * rng.normal(size=(n, d)))
    w = torch.zeros(d, dtype=torch.float64, requires_grad=True)
    gen = torch.Generator().manual_seed(0)
    sizes = [8, 32, 125]
    runs = [probe.minibatch_grads([w], lambda idx: (x[idx] @ w).mean(), n, b, gen) for b in sizes]
    assert torch.allclose(runs[0][1][0], x.mean(0)) and torch.allclose(runs[2][1][0], x.mean(0))
    full_sq = float((x.mean(0) ** 2).sum())
    got = probe.noise_scale(n, sizes, [r[0] for r in runs], full_sq)
    truth = float(G @ G)
    assert got["G2"] == pytest.approx(truth, rel=0.1) and got["trSigma"] == pytest.approx(d * s * s, rel=0.1)
    assert got["B_simple"] == pytest.approx(d * s * s / truth, rel=0.2)


def test_curriculum_replay_joins_where_the_curriculum_would(tmp_path: Path) -> None:
    """A logged run whose chunk q is 0.3 for 100 chunks, then 0.6. After k chunks of 0.6 the 0.9 average is
    0.3 + 0.3 (1 - 0.9^k) (the 0.3 chunks' weights have converged: 0.9^100 = 3e-5), which reaches 0.5 at k = 11
    (0.9^11 = 0.314 <= 1/3; 0.4954 at k = 10): the chunk logged at 111 000 env steps. The replay stops at the
    run's own first join and before --until."""
    replay = _script("curriculum_replay")
    import gzip
    import json

    path = tmp_path / "metrics.jsonl.gz"
    with gzip.open(path, "wt") as f:
        for i in range(300):
            q = 0.3 if i < 100 else 0.6
            row = {"learner/env_steps_total": 1000.0 * (i + 1), "episode/tracking_quality": q}
            row |= {"episode/command_modes": 3.0 if i < 250 else 4.0, "episode/mode_steps_walk": 100.0}
            f.write(json.dumps(row) + "\n")
    data = replay.chunks(path, float("inf"))
    assert len(data) == 250  # up to the run's own join at chunk 250
    assert len(replay.chunks(path, 50_500.0)) == 50
    k = next(k for k in range(1, 100) if 0.3 + 0.3 * (1 - 0.9**k) >= 0.5)
    assert k == 11
    assert replay.replay(data, 0.5, 0.9, hold=50, active=3) == 1000.0 * (100 + k)
    assert replay.replay(data, 0.61, 0.9, hold=50, active=3) is None  # never above the bar
