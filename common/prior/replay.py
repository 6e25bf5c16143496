"""The policy-window replay buffer B_pi of ADP (paper Sec. III-D): a fixed-capacity ring, sampled uniformly."""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """Ring buffer of flattened policy windows [capacity, dim] (float32), oldest overwritten first.

    Sampling is uniform over the windows currently held, with replacement, from the buffer's own seeded
    generator so a run is reproducible.
    """

    def __init__(self, capacity: int, dim: int, *, seed: int = 0) -> None:
        if capacity < 1 or dim < 1:
            raise ValueError(f"replay buffer: capacity and dim must be >= 1, got {capacity}, {dim}")
        self.capacity = int(capacity)
        self.dim = int(dim)
        self._data = np.zeros((self.capacity, self.dim), dtype=np.float32)  # [C, D]
        self._next = 0  # slot the next window goes to
        self._size = 0
        self.total_added = 0  # every window ever added (drives the 'windows' update trigger)
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def add(self, windows: np.ndarray) -> None:
        """Append windows [B, dim] (or [B, K, F]); when B exceeds the capacity only the newest are kept."""
        w = np.asarray(windows, dtype=np.float32)
        w = w.reshape(w.shape[0], -1) if w.ndim >= 2 else w.reshape(1, -1)
        if w.shape[1] != self.dim:
            raise ValueError(f"replay buffer: windows have {w.shape[1]} values, expected {self.dim}")
        n = w.shape[0]
        self.total_added += n
        if n >= self.capacity:
            w = w[-self.capacity :]
            n = self.capacity
        idx = (self._next + np.arange(n)) % self.capacity  # wraps around the ring
        self._data[idx] = w
        self._next = int((self._next + n) % self.capacity)
        self._size = min(self.capacity, self._size + n)

    def sample(self, n: int) -> np.ndarray:
        """n windows [n, dim] drawn uniformly with replacement from those held."""
        if self._size == 0:
            raise ValueError("replay buffer: cannot sample from an empty buffer")
        idx = self._rng.integers(0, self._size, size=int(n))
        return self._data[idx].copy()

    def contents(self) -> np.ndarray:
        """All windows held [size, dim], oldest first (for checks and checkpoints)."""
        if self._size < self.capacity:
            return self._data[: self._size].copy()
        return np.concatenate([self._data[self._next :], self._data[: self._next]], axis=0)
