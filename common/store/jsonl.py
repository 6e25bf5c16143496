"""Append-only JSON-lines logs (``metrics.jsonl``): one object a line, non-finite numbers as null.

A crash mid-write leaves a torn last line; the first append of a process ends it with a newline, so the torn
line stays unparseable on its own (readers skip it) instead of swallowing the next row.
"""

from __future__ import annotations

import gzip
import json
import logging
import math
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def finite_or_none(row: Mapping[str, Any]) -> dict[str, Any]:
    """``row`` with every non-finite float replaced by None (JSON has no NaN / Inf)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


class JsonlLog:
    """Appends rows to ``path`` (created with its directory on the first append)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._tail_checked = False

    def append(self, row: Mapping[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "ab") as f:
            if not self._tail_checked:
                self._tail_checked = True
                if f.tell() > 0:
                    with open(self.path, "rb") as r:
                        r.seek(-1, 2)
                        if r.read(1) != b"\n":
                            f.write(b"\n")
                            log.warning("%s ended in a torn line; terminated it", self.path)
            f.write((json.dumps(finite_or_none(row)) + "\n").encode())


def read_rows(path: str | Path) -> Iterator[dict[str, Any]]:
    """The parseable object rows of ``path`` in order (torn or foreign lines skipped); a ``.gz`` path (a committed
    run's log) is read through gzip. A compressed file cut short (or not gzip at all) yields the rows before the
    cut, with a warning."""
    opener = gzip.open if str(path).endswith(".gz") else open
    n = 0
    with opener(path, "rt", encoding="utf-8", errors="replace") as f:
        try:
            for line in f:
                try:
                    row = json.loads(line)
                except (ValueError, RecursionError):
                    continue
                if isinstance(row, dict):
                    n += 1
                    yield row
        except (EOFError, OSError, zlib.error) as e:  # a truncated or foreign .gz
            log.warning("%s: unreadable after %d rows (%s: %s); keeping those", path, n, type(e).__name__, e)
