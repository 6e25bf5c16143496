"""Replay buffer B_pi: ring order, capacity, uniform seeded sampling, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from common.prior.replay import ReplayBuffer


def rows(a: int, b: int, dim: int = 3) -> np.ndarray:
    return np.repeat(np.arange(a, b, dtype=np.float32)[:, None], dim, axis=1)  # row i holds value i


def test_ring_overwrites_oldest_first() -> None:
    buf = ReplayBuffer(5, 3)
    buf.add(rows(0, 3))
    assert len(buf) == 3
    np.testing.assert_array_equal(buf.contents()[:, 0], [0, 1, 2])
    buf.add(rows(3, 7))  # 7 windows into 5 slots: 0 and 1 are overwritten
    assert len(buf) == 5 and buf.total_added == 7
    np.testing.assert_array_equal(buf.contents()[:, 0], [2, 3, 4, 5, 6])


def test_batch_larger_than_capacity_keeps_newest_and_accepts_kf_shape() -> None:
    buf = ReplayBuffer(4, 6)
    buf.add(np.arange(10 * 6, dtype=np.float32).reshape(10, 2, 3))  # [B, K, F] is flattened to [B, 6]
    np.testing.assert_array_equal(buf.contents()[:, 0], [36, 42, 48, 54])  # rows 6..9, first value 6*row
    assert buf.total_added == 10


def test_sampling_uniform_seeded_and_only_from_held() -> None:
    a, b = ReplayBuffer(100, 3, seed=7), ReplayBuffer(100, 3, seed=7)
    for buf in (a, b):
        buf.add(rows(0, 10))
    s = a.sample(20_000)
    np.testing.assert_array_equal(s, b.sample(20_000))  # same seed, same draws
    assert set(np.unique(s[:, 0]).tolist()) == set(range(10))  # never the 90 empty slots
    counts = np.bincount(s[:, 0].astype(int), minlength=10)
    # uniform: expected 2000 each, binomial std sqrt(20000 * 0.1 * 0.9) = 42.4; 5 sigma = 212
    assert np.all(np.abs(counts - 2000) < 212)


def test_bad_input_named() -> None:
    buf = ReplayBuffer(4, 3)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    with pytest.raises(ValueError, match="expected 3"):
        buf.add(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, 3)
