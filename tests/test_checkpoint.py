"""Atomic checkpoints: round trip, corrupt / truncated newest skipped, keep-last-N, non-finite refused, RNG."""

from __future__ import annotations

import random
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.store import checkpoint as ck

# this file exercises the legacy global numpy RNG on purpose (it is what rng_state saves)
# ruff: noqa: NPY002


def _payload(scale: float = 1.0) -> dict[str, object]:
    return {
        "actor": {"w": torch.arange(6.0).reshape(2, 3) * scale},
        "method": "adp",
        "lr": 1e-3,
        "config": {"ppo": {"gamma": 0.99, "hidden": [8, 8]}},
        "rng": ck.rng_state(),
    }


def test_round_trip_weights_only(tmp_path: Path) -> None:
    path = ck.save_checkpoint(tmp_path, 123, _payload(), keep_last=3)
    assert path.name == "ckpt_000123.pt"
    out = ck.load_checkpoint(path)
    assert out["iteration"] == 123 and out["method"] == "adp" and out["lr"] == 1e-3
    torch.testing.assert_close(out["actor"]["w"], torch.arange(6.0).reshape(2, 3))
    assert out["config"] == {"ppo": {"gamma": 0.99, "hidden": [8, 8]}}
    # the file itself is a plain weights_only-loadable record
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == ck.FORMAT and len(raw["digest"]) == 64
    assert not list(tmp_path.glob(".ckpt_*.tmp"))  # no temp file left behind


def test_truncated_newest_is_skipped(tmp_path: Path) -> None:
    ck.save_checkpoint(tmp_path, 1, _payload(1.0), keep_last=5)
    newest = ck.save_checkpoint(tmp_path, 2, _payload(2.0), keep_last=5)
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # a half-written file under the final name
    with pytest.raises(ck.CheckpointError, match="unreadable"):
        ck.load_checkpoint(newest)
    found = ck.load_latest(tmp_path)
    assert found is not None and found[0].name == "ckpt_000001.pt" and found[1]["iteration"] == 1


def test_bit_flip_fails_digest_and_is_skipped(tmp_path: Path) -> None:
    ck.save_checkpoint(tmp_path, 1, _payload(1.0), keep_last=5)
    newest = ck.save_checkpoint(tmp_path, 2, _payload(2.0), keep_last=5)
    # rewrite the newest with a tensor changed but the old digest kept: what a silent corruption looks like
    raw = torch.load(newest, weights_only=True)
    raw["payload"]["actor"]["w"][0, 0] += 1.0
    torch.save(raw, newest)
    with pytest.raises(ck.CheckpointError, match="digest"):
        ck.load_checkpoint(newest)
    found = ck.load_latest(tmp_path)
    assert found is not None and found[1]["iteration"] == 1


def test_garbage_and_foreign_files_are_skipped(tmp_path: Path) -> None:
    ck.save_checkpoint(tmp_path, 5, _payload(), keep_last=5)
    (tmp_path / "ckpt_000009.pt").write_bytes(b"not a zip file at all")
    torch.save({"hello": torch.zeros(1)}, tmp_path / "ckpt_000008.pt")
    (tmp_path / ".ckpt_abc.tmp").write_bytes(b"leftover temp of a crashed write")
    found = ck.load_latest(tmp_path)
    assert found is not None and found[1]["iteration"] == 5
    assert ck.load_latest(tmp_path / "missing") is None


def test_crash_during_write_leaves_no_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ck.save_checkpoint(tmp_path, 1, _payload(), keep_last=5)

    def boom(obj: object, f: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(tmp_path, 2, _payload(), keep_last=5)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["ckpt_000001.pt"]
    assert not list(tmp_path.glob(".ckpt_*"))


def test_keep_last_n(tmp_path: Path) -> None:
    for it in (10, 20, 30, 40, 50):
        ck.save_checkpoint(tmp_path, it, _payload(), keep_last=2)
    assert [ck.checkpoint_iteration(p) for p in ck.list_checkpoints(tmp_path)] == [40, 50]


def test_non_finite_is_never_checkpointed(tmp_path: Path) -> None:
    bad = _payload()
    bad["critic"] = {"b": torch.tensor([0.0, float("nan")])}
    with pytest.raises(ck.CheckpointError, match="critic.b"):
        ck.save_checkpoint(tmp_path, 1, bad, keep_last=2)
    assert ck.list_checkpoints(tmp_path) == []


def test_non_tensor_objects_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ck.CheckpointError, match="ndarray"):
        ck.save_checkpoint(tmp_path, 1, {"x": np.zeros(2)}, keep_last=2)


def test_rng_state_round_trip_through_file(tmp_path: Path) -> None:
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.normal()  # the legacy generator now holds a cached second gaussian: it must survive too
    path = ck.save_checkpoint(tmp_path, 1, {"rng": ck.rng_state()}, keep_last=1)
    expect = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    ck.set_rng_state(ck.load_checkpoint(path)["rng"])
    got = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    assert torch.equal(expect[0], got[0])
    np.testing.assert_array_equal(expect[1], got[1])
    assert expect[2] == got[2]


# one of the rejected files is a pickle of protocol 4, which torch's weights-only loader warns about before refusing
@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_rejected_checkpoints_are_moved_aside_with_their_reason_and_do_not_count(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A truncated file, a plain pickle named like a checkpoint and a digest mismatch are skipped on resume,
    logged with their reason, moved into rejected/ (reason file beside each) and no longer count against
    keep_last: the next save keeps the good files."""
    import pickle  # only to forge the attack: a pickle under a checkpoint name (never loaded by us)

    good = ck.save_checkpoint(tmp_path, 1, _payload(1.0), keep_last=2)
    trunc = ck.save_checkpoint(tmp_path, 2, _payload(2.0), keep_last=5)
    trunc.write_bytes(trunc.read_bytes()[:100])
    (tmp_path / "ckpt_000003.pt").write_bytes(pickle.dumps({"format": ck.FORMAT}))
    flip = ck.save_checkpoint(tmp_path, 4, _payload(4.0), keep_last=5)
    raw = torch.load(flip, weights_only=True)
    raw["payload"]["lr"] = 0.5
    torch.save(raw, flip)
    with caplog.at_level("WARNING", logger="common.store.checkpoint"):
        found = ck.load_latest(tmp_path)
    assert found is not None and found[0] == good and found[1]["iteration"] == 1
    assert ck.list_checkpoints(tmp_path) == [good]
    rejected = tmp_path / ck.REJECTED_DIR
    reasons = {
        n: (rejected / f"{n}.reason.txt").read_text() for n in ("ckpt_000002.pt", "ckpt_000003.pt", "ckpt_000004.pt")
    }
    assert all((rejected / n).is_file() for n in reasons)
    assert "unreadable" in reasons["ckpt_000002.pt"] and "unreadable" in reasons["ckpt_000003.pt"]
    assert "digest mismatch" in reasons["ckpt_000004.pt"]
    for n, why in reasons.items():
        assert any(n in r.getMessage() and why.strip() in r.getMessage() for r in caplog.records), n
    # keep_last=2 counts only checkpoints in place: 1 and the new 5 stay
    ck.save_checkpoint(tmp_path, 5, _payload(5.0), keep_last=2)
    assert [ck.checkpoint_iteration(p) for p in ck.list_checkpoints(tmp_path)] == [1, 5]
    # a second rejection of the same name does not overwrite the first
    (tmp_path / "ckpt_000004.pt").write_bytes(b"junk")
    assert ck.reject_checkpoint(tmp_path / "ckpt_000004.pt", "again") == rejected / "ckpt_000004.pt.1"
    assert (rejected / "ckpt_000004.pt").read_bytes() != b"junk"
    assert ck.load_latest(tmp_path, quarantine=False) is not None


def test_a_record_without_an_iteration_or_with_a_payload_too_deep_to_digest_is_rejected(tmp_path: Path) -> None:
    """Both raised out of load_checkpoint (KeyError, RecursionError), so load_latest stopped at the bad newest
    file instead of falling back to the good one before it: a learner --resume died on every restart."""
    good = ck.save_checkpoint(tmp_path, 1, _payload(1.0), keep_last=5)
    deep: object = 0.0
    for _ in range(3000):  # past Python's recursion limit for the digest's walk (torch itself stores it fine)
        deep = [deep]
    for it, (iteration, payload) in enumerate([(None, _payload()), ("7", _payload()), (3, {"x": deep})], start=2):
        record = {"format": ck.FORMAT, "format_version": ck.FORMAT_VERSION, "digest": "0" * 64, "payload": payload}
        if iteration is not None:
            record["iteration"] = iteration
        limit = sys.getrecursionlimit()
        sys.setrecursionlimit(20_000)  # torch's pickler walks the nesting in Python too
        try:
            torch.save(record, tmp_path / ck.checkpoint_name(it))
        finally:
            sys.setrecursionlimit(limit)
        with pytest.raises(ck.CheckpointError, match="iteration|cannot be digested"):
            ck.load_checkpoint(tmp_path / ck.checkpoint_name(it))
    found = ck.load_latest(tmp_path)
    assert found is not None and found[0] == good and len(list((tmp_path / ck.REJECTED_DIR).glob("*.pt"))) == 3
