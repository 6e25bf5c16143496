"""Structured message fuzzing (issue 12): hypothesis strategies per schema that take a VALID message and mutate
one field in type, shape, size, sign, finiteness or dtype (or delete it, or add an unknown one), plus raw bytes,
bit flips and truncations of the valid encoding. Used by tests/test_fuzz.py (in process and over a router).

A mutation is drawn by hypothesis as (path, op, seed); ``apply`` builds the mutated body with numpy, so a draw
is cheap and a failing example shrinks to one field and one operation.
"""

from __future__ import annotations

import copy
import random
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
from hypothesis import strategies as st

from common.wire.codec import WireError
from common.wire.messages import encode

FIELD_OPS = ("type", "shape", "size", "sign", "finite", "dtype", "delete", "extra")
RAW_OPS = ("raw", "bitflip", "truncate")
Path = tuple[str, ...]
Mutation = tuple[Path, str, int]


def leaf_paths(body: Mapping[str, Any], prefix: Path = ()) -> list[Path]:
    """Every field and every nested map entry (params.<name>, obs_norm.var, meta.input_clip, ...)."""
    out: list[Path] = []
    for k, v in body.items():
        out.append((*prefix, k))
        if isinstance(v, Mapping):
            out += leaf_paths(v, (*prefix, k))
    return out


def mutations(body: Mapping[str, Any]) -> st.SearchStrategy[Mutation]:
    """The hypothesis strategy of one mutation of ``body`` (a valid message body of one schema)."""
    paths = leaf_paths(body)
    field = st.tuples(st.sampled_from(paths), st.sampled_from(FIELD_OPS), st.integers(0, 2**16))
    raw = st.tuples(st.just(()), st.sampled_from(RAW_OPS), st.integers(0, 2**16))
    return st.one_of(field, field, field, raw)  # 3:1 structured vs raw


def _other_type(v: Any, rng: random.Random) -> Any:
    pool: list[Any] = [
        "x",
        7,
        -3,
        1.5,
        True,
        b"\x00\x01",
        [1, 2],
        {"a": 1},
        np.zeros(2, np.float32),
        np.zeros((2, 2), np.int32),
    ]
    pool = [p for p in pool if type(p) is not type(v)]
    return copy.deepcopy(rng.choice(pool))


def _mutate_value(v: Any, op: str, rng: random.Random) -> Any:
    if op == "type":
        return _other_type(v, rng)
    if isinstance(v, np.ndarray):
        if op == "shape":
            choices: list[Callable[[np.ndarray], np.ndarray]] = [
                lambda a: a.reshape(-1),
                lambda a: a[..., None],
                lambda a: a.T.copy(),
                lambda a: np.asarray(a.flat[0]),
            ]
            if v.ndim >= 2:
                choices.append(lambda a: a.reshape(a.shape[0], -1)[:, :1].copy())
            return rng.choice(choices)(v) if v.size else v[..., None]
        if op == "size":
            if v.ndim == 0:
                return v.reshape(1)
            axis = rng.randrange(v.ndim)
            if rng.random() < 0.5:
                return np.take(v, [], axis=axis)  # a zero-size dim
            return np.concatenate([v, np.take(v, [0], axis=axis) if v.shape[axis] else v], axis=axis)
        if op == "sign":
            return -np.abs(v) - 1 if v.dtype.kind in "fi" else ~v if v.dtype == bool else v
        if op == "finite":
            if v.dtype.kind != "f" or not v.size:
                return _other_type(v, rng)
            out = v.copy()
            out.flat[rng.randrange(v.size)] = rng.choice([np.nan, np.inf, -np.inf])
            return out
        if op == "dtype":
            target = rng.choice([np.float64, np.float32, np.int32, np.uint8, np.bool_, np.float16])
            return v.astype(target) if np.dtype(target) != v.dtype else v.astype(np.int64)
    if isinstance(v, bool):
        return not v if op == "sign" else _other_type(v, rng)
    if isinstance(v, int):
        return {"sign": -v - 1, "size": rng.choice([2**63 - 1, 2**64 + 5, -(2**63)]), "finite": float("nan")}.get(
            op, _other_type(v, rng)
        )
    if isinstance(v, float):
        return {
            "sign": -abs(v) - 1.0,
            "size": 1e308 * rng.choice([1, -1]),
            "finite": rng.choice([float("nan"), float("inf")]),
        }.get(op, _other_type(v, rng))
    if isinstance(v, str):
        return {"size": rng.choice(["", "x" * 300]), "sign": "-" + v}.get(op, _other_type(v, rng))
    if isinstance(v, Mapping):
        if op == "size":
            return {}
        return _other_type(v, rng)
    return _other_type(v, rng)


def apply(kind: str, body: Mapping[str, Any], m: Mutation) -> bytes:
    """The wire bytes of ``body`` mutated by ``m`` (never validated on the way out: the receiver must)."""
    path, op, seed = m
    rng = random.Random(seed)
    if op in RAW_OPS:
        valid = encode(kind, body)
        if op == "raw":
            return rng.randbytes(rng.randrange(0, 512))
        if op == "truncate":
            return valid[: rng.randrange(0, len(valid))]
        data = bytearray(valid)
        for _ in range(rng.randrange(1, 8)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        return bytes(data)
    out: dict[str, Any] = dict(body)  # copy only the maps on the path: the leaf is replaced, never changed in place
    parent: dict[str, Any] = out
    for k in path[:-1]:
        parent[k] = dict(parent[k])
        parent = parent[k]
    leaf = path[-1]
    if op == "delete":
        del parent[leaf]
    elif op == "extra":
        parent[f"{leaf}_unknown{seed % 7}"] = parent[leaf]
    else:
        parent[leaf] = _mutate_value(parent[leaf], op, rng)
    try:
        return encode(kind, out, validate_body=False)
    except WireError:  # not even packable (an int beyond 64 bits): what a forger would send instead
        return encode(kind, body)[: 1 + seed % 32]


def batches(body: Mapping[str, Any], size: int) -> st.SearchStrategy[list[Mutation]]:
    return st.lists(mutations(body), min_size=size, max_size=size)


def iter_bytes(kind: str, body: Mapping[str, Any], batch: list[Mutation]) -> Iterator[bytes]:
    for m in batch:
        yield apply(kind, body, m)
