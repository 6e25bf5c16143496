"""Atomic file writes: a reader (or a crash) never sees half a file under its final name.

The one recipe used for every file the project writes: a temp file in the same directory (so the rename never
crosses file systems), flush + fsync, ``os.replace`` onto the final name, fsync the directory (so the rename
itself survives a power cut). On any error the temp file is removed and the old file, if any, is left untouched.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import numpy as np

TMP_SUFFIX = ".tmp"


def fsync_dir(directory: str | Path) -> None:
    """fsync a directory so a rename inside it is durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. platforms without O_RDONLY on directories: the rename is still atomic
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_writer(path: str | Path, *, mode: int = 0o644) -> Iterator[BinaryIO]:
    """Binary file to stream into (``torch.save(obj, f)``); it becomes ``path`` only if the block completes.

    ``mode``: permissions of the final file (mkstemp creates 0600; outputs are for everyone to read).
    """
    final = Path(path)
    fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.", suffix=TMP_SUFFIX)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(final.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync, rename, fsync directory)."""
    with atomic_writer(path) as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """``atomic_write_bytes`` of UTF-8 ``text``."""
    atomic_write_bytes(path, text.encode("utf-8"))


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Uncompressed ``.npz`` of plain arrays, in memory (loads with ``np.load(..., allow_pickle=False)``).

    Object arrays are refused here, at write time, rather than producing a file only a pickle can read.
    """
    for k, a in arrays.items():
        if np.asarray(a).dtype.hasobject:
            raise TypeError(f"array '{k}' has dtype object: it would need pickle to load")
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()
