"""Which torch device a role runs on (``ppo.device``, ``discriminator.device``, ``env.device``).

``auto`` is ``cuda`` when torch sees a GPU and ``cpu`` otherwise; ``cuda`` on a machine without one is an error
that names the config key (a silent CPU fallback would make a GPU run look slow instead of wrong). What crosses
a process boundary never depends on the device: published weights are CPU numpy arrays, checkpoints are loaded
with ``map_location`` (common/store/checkpoint.py).
"""

from __future__ import annotations

import torch

from common.config import DEVICES


class DeviceError(ValueError):
    """A device setting that cannot be honoured here (e.g. 'cuda' without a GPU); the message names the key."""


def resolve_device(name: str, key: str = "device") -> torch.device:
    """'auto' | 'cpu' | 'cuda' -> the torch.device to use; ``key`` names the config field in errors."""
    if name not in DEVICES:
        raise DeviceError(f"config key '{key}': {name!r} is not one of {list(DEVICES)}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError(
            f"config key '{key}': 'cuda' asked for, but torch sees no CUDA device here "
            f"(torch {torch.__version__}); use 'auto' or 'cpu'"
        )
    return torch.device(name)


def autocast_device_type(device: torch.device) -> str:
    """The ``device_type`` of ``torch.autocast`` for tensors on ``device`` ('cuda' or 'cpu')."""
    return "cuda" if device.type == "cuda" else "cpu"


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels on ``device`` (timings of CUDA work are meaningless without it); no-op on CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
