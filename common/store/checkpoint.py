"""Atomic, self-validating training checkpoints (``ckpt_000123.pt``), loadable with weights_only=True only.

A checkpoint is written to a temp file in the same directory, fsynced, renamed into place and the directory
fsynced, so a crash never leaves a half-written file under a checkpoint name. The content carries a SHA-256 over
its tensors and primitives, so a truncated or bit-flipped file is rejected on load and the previous one is used.
Only tensors and primitive containers are stored (no pickled objects).
"""

from __future__ import annotations

import hashlib
import logging
import random
import re
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.store.atomic import atomic_write_text, atomic_writer, fsync_dir

FORMAT = "adp-checkpoint"
FORMAT_VERSION = 1
_NAME = re.compile(r"^ckpt_(\d+)\.pt$")
log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, truncated, of another format, or fails its digest."""


def checkpoint_name(iteration: int) -> str:
    return f"ckpt_{iteration:06d}.pt"


def _feed(h: Any, obj: Any) -> None:
    """Canonical byte stream of a tensor / primitive tree into hash ``h`` (dict keys sorted)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, Mapping):
        h.update(f"D{len(obj)}".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k)
            _feed(h, obj[k])
    elif isinstance(obj, list | tuple):
        h.update(f"L{len(obj)}".encode())
        for v in obj:
            _feed(h, v)
    elif isinstance(obj, float):
        h.update(b"F" + struct.pack("<d", obj))
    elif obj is None or isinstance(obj, bool | int | str):
        h.update(f"P{type(obj).__name__}:{obj!r}".encode())
    else:
        raise CheckpointError(f"checkpoint content: {type(obj).__name__} is not a tensor or primitive")


def digest(obj: Any) -> str:
    """SHA-256 hex digest of a tensor / primitive tree."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _nonfinite_path(obj: Any, path: str = "") -> str | None:
    """Path of the first floating tensor holding NaN/Inf, or None."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
            return path or "<root>"
        return None
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            found = _nonfinite_path(v, f"{path}.{k}" if path else str(k))
            if found:
                return found
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            found = _nonfinite_path(v, f"{path}[{i}]")
            if found:
                return found
    return None


def checkpoint_iteration(path: str | Path) -> int | None:
    """The iteration in a checkpoint file name (``ckpt_000123.pt`` -> 123), None for any other name."""
    m = _NAME.match(Path(path).name)
    return int(m.group(1)) if m else None


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Every checkpoint-named file in ``directory``, oldest (lowest iteration) first; [] if it does not exist."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(it, p) for p in d.iterdir() if (it := checkpoint_iteration(p)) is not None]
    return [p for _, p in sorted(found)]


def to_cpu(obj: Any) -> Any:
    """A copy of a tensor / primitive tree with every tensor on the CPU (what a checkpoint stores: a file written
    by a CUDA learner loads on a machine without a GPU even without ``map_location``)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, Mapping):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_cpu(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(to_cpu(v) for v in obj)
    return obj


def save_checkpoint(directory: str | Path, iteration: int, payload: Mapping[str, Any], *, keep_last: int) -> Path:
    """Atomically write ``payload`` as ``ckpt_<iteration>.pt`` and keep only the newest ``keep_last`` files.

    Raises CheckpointError (and writes nothing) if any floating tensor in ``payload`` is non-finite.
    """
    if keep_last < 1:
        raise ValueError("keep_last must be >= 1")
    bad = _nonfinite_path(payload)
    if bad:
        raise CheckpointError(f"refusing to checkpoint non-finite values at '{bad}'")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    payload = to_cpu(payload)  # device-independent file: tensors of a CUDA run are stored as CPU tensors
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "iteration": int(iteration),
        "digest": digest(payload),
        "payload": dict(payload),
    }
    final = d / checkpoint_name(iteration)
    with atomic_writer(final) as f:  # temp + fsync + rename + fsync dir; the temp goes on any error
        torch.save(record, f)
    for old in list_checkpoints(d)[:-keep_last]:
        old.unlink(missing_ok=True)
    return final


def load_checkpoint(path: str | Path, *, map_location: Any = "cpu") -> dict[str, Any]:
    """Load and validate one checkpoint; returns its payload (with 'iteration' added). CheckpointError if bad.

    ``map_location`` (default 'cpu') is where torch puts every stored tensor, whatever device wrote it: a file
    from a CUDA learner loads on a CPU-only actor or evaluator, and a CPU file on a GPU learner, whose
    ``load_state_dict`` then copies the values onto its own device. The digest is computed over CPU bytes, so
    it is the same on every device."""
    p = Path(path)
    try:
        record = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, wrong magic, disallowed global: all mean "not a checkpoint"
        raise CheckpointError(f"checkpoint '{p}': unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint '{p}': not an {FORMAT} file")
    if record.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint '{p}': format_version {record.get('format_version')} != {FORMAT_VERSION}")
    payload = record.get("payload")
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint '{p}': missing payload")
    iteration = record.get("iteration")
    if not isinstance(iteration, int) or isinstance(iteration, bool) or not 0 <= iteration < 2**63:
        raise CheckpointError(f"checkpoint '{p}': no iteration (a non-negative integer)")
    try:
        ok = digest(payload) == record.get("digest")
    except (RecursionError, TypeError, ValueError) as e:  # a payload nested past the stack, or of foreign types
        raise CheckpointError(f"checkpoint '{p}': payload cannot be digested ({type(e).__name__})") from e
    if not ok:
        raise CheckpointError(f"checkpoint '{p}': digest mismatch (corrupt file)")
    out = dict(payload)
    out["iteration"] = iteration
    return out


REJECTED_DIR = "rejected"


def reject_checkpoint(path: str | Path, reason: str) -> Path:
    """Move a checkpoint that failed to load into ``<its dir>/rejected/`` (atomic rename; an existing name there
    gets a ``.N`` suffix) and write ``<name>.reason.txt`` beside it. Returns the new path."""
    p = Path(path)
    dest_dir = p.parent / REJECTED_DIR
    dest_dir.mkdir(exist_ok=True)
    dest, n = dest_dir / p.name, 1
    while dest.exists():
        dest, n = dest_dir / f"{p.name}.{n}", n + 1
    p.rename(dest)  # same file system: atomic; the name leaves list_checkpoints (and rotation) at once
    atomic_write_text(dest.parent / f"{dest.name}.reason.txt", reason + "\n")
    fsync_dir(p.parent)
    return dest


def load_latest(directory: str | Path, *, quarantine: bool = True) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint in ``directory`` that loads and validates.

    Newer files that fail (truncated, not a checkpoint, a pickle under a checkpoint name, digest mismatch) are
    skipped with their reason logged and, with ``quarantine`` (the default), moved into ``directory/rejected/``:
    they then no longer count against ``keep_last`` and are not tried again. ``quarantine=False`` only reads."""
    for path in reversed(list_checkpoints(directory)):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as e:
            if not quarantine:
                log.warning("skipping checkpoint %s: %s", path, e)
                continue
            try:
                moved = reject_checkpoint(path, str(e))
            except OSError as move_error:  # e.g. a read-only run dir: still skip it
                log.warning("skipping checkpoint %s: %s (could not move it aside: %s)", path, e, move_error)
                continue
            log.warning("skipping checkpoint %s: %s; moved it to %s", path, e, moved)
    return None


# ---------------------------------------------------------------------------------------------------------------
# RNG states as tensors / primitives


def rng_state() -> dict[str, Any]:
    """Global torch, numpy (legacy) and python RNG states in a weights_only-loadable form."""
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]  # noqa: NPY002
    py_version, py_internal, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": int(py_version), "internal": list(py_internal), "gauss": py_gauss},
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore ``rng_state()`` output."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (the global state is exactly what we save)
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))
