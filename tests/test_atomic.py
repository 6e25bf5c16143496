"""Atomic writes: a crash mid-write leaves the old file and no temp; success leaves only the final file."""

from __future__ import annotations

import io
import stat
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pytest

from common.store.atomic import atomic_write_bytes, atomic_write_text, atomic_writer, npz_bytes


class WriterCrash(RuntimeError):
    pass


def test_success_leaves_only_the_final_file(tmp_path: Path) -> None:
    atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01\x02")
    atomic_write_text(tmp_path / "b.json", '{"x": "é"}')
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.json"]
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01\x02"
    assert (tmp_path / "b.json").read_text(encoding="utf-8") == '{"x": "é"}'
    # mkstemp creates 0600; the final file is readable by everyone, like a plain open() under umask 022
    assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == 0o644


def test_overwrite_replaces_content(tmp_path: Path) -> None:
    path = tmp_path / "f.txt"
    atomic_write_text(path, "old")
    atomic_write_text(path, "new, longer content")
    assert path.read_text() == "new, longer content"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_crash_mid_write_keeps_old_file_and_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "data.npz"
    atomic_write_bytes(path, b"old content")
    seen: list[Path] = []

    def half_writer(f: BinaryIO) -> None:  # a serialiser that dies part-way, like torch.save on a bad object
        f.write(b"new cont")
        f.flush()
        seen.extend(p for p in tmp_path.iterdir() if p.name != "data.npz")  # the temp exists mid-write
        raise WriterCrash("serialiser failed half-way")

    with pytest.raises(WriterCrash), atomic_writer(path) as f:
        half_writer(f)
    assert len(seen) == 1 and seen[0].name.startswith(".data.npz.") and seen[0].parent == tmp_path
    assert path.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["data.npz"]


def test_crash_before_any_file_existed_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(WriterCrash), atomic_writer(tmp_path / "new.bin") as f:
        f.write(b"x" * 10_000)
        raise WriterCrash("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_missing_directory_is_an_error_not_a_stray_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(tmp_path / "nope" / "f.bin", b"x")
    assert list(tmp_path.iterdir()) == []


def test_npz_bytes_round_trips_without_pickle() -> None:
    arrays = {
        "a/x": np.arange(6, dtype=np.float64).reshape(2, 3),
        "mode": np.array(["walk", "run"]),
        "i": np.array([1, 2], np.int32),
    }
    with np.load(io.BytesIO(npz_bytes(arrays)), allow_pickle=False) as z:
        assert sorted(z.files) == ["a/x", "i", "mode"]
        for k, a in arrays.items():
            assert z[k].dtype == a.dtype
            np.testing.assert_array_equal(z[k], a)


def test_npz_bytes_refuses_object_arrays_naming_the_key() -> None:
    with pytest.raises(TypeError, match="'bad'"):
        npz_bytes({"ok": np.zeros(2), "bad": np.array([{"a": 1}], dtype=object)})
