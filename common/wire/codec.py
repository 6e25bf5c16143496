"""The msgpack wire format: every message is ``{kind, v, body}``; numpy arrays travel as dtype + shape + raw bytes.

This module is the format only and knows no message type: ``pack(schema, body)`` validates ``body`` against the
``Schema`` it is given and packs it; ``unpack(data, schemas)`` unpacks with explicit size limits, looks the kind up
in the schemas it is given and validates again. The system's schemas and the by-kind ``encode`` / ``decode`` /
``validate`` live with them in ``common.wire.messages`` (which imports this module, never the other way round).
Every failure — malformed bytes, an oversized message, an unknown kind, a version this build does not speak, a
wrong dtype / shape, a NaN — raises one error type, ``WireError`` (``UnsupportedVersion`` for the version), whose
``.field`` names the offending field (dotted path, e.g. ``reward_terms.task/upright``). No pickle, no object dtypes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

# msgpack ext type carrying one numpy array: [u8 dtype code][u8 ndim][ndim x u64 LE dims][raw little-endian bytes]
ARRAY_EXT = 1
MAX_NDIM = 8
MAX_TREE_DEPTH = 8  # nesting of generic maps (params / manifests); deeper is almost surely a bug or an attack

_DTYPES: tuple[str, ...] = (
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "bool",
)
_CODE_OF = {name: i for i, name in enumerate(_DTYPES)}
ALLOWED_DTYPES = frozenset(_DTYPES)


class WireError(ValueError):
    """A message could not be encoded or decoded; ``field`` names the offending field ('' = whole message)."""

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.reason = message


class UnsupportedVersion(WireError):
    """A message of a schema version this build does not speak (a stale container or an old recording): its own
    class, so ``messages_rejected_total{error="UnsupportedVersion"}`` tells it apart from a malformed message."""


@dataclass(frozen=True)
class WireLimits:
    """Explicit msgpack unpack limits (bytes for buffer/str/bin/ext, element counts for array/map).

    ``max_objects`` bounds the maps, lists and numpy arrays of one whole message: msgpack's own limits are per
    container, and one byte is an empty list or map (~60 bytes as a Python object), so 64 MiB of them would
    unpack into ~4 GiB before any check could refuse them. A real message holds a few dozen (a dataset manifest
    about a hundred); it has no config key (``from_config`` keeps the default)."""

    max_message_bytes: int = 64 * 1024 * 1024
    max_str_len: int = 1024 * 1024
    max_bin_len: int = 64 * 1024 * 1024
    max_array_len: int = 1_000_000
    max_map_len: int = 100_000
    max_ext_len: int = 64 * 1024 * 1024
    max_objects: int = 100_000
    max_queue_bytes: int = 1024 * 1024 * 1024  # a subscriber's queue, in wire bytes (MessageSubscriber)

    @classmethod
    def from_config(cls, cfg: Any) -> WireLimits:
        """Build from a ``TransportConfig`` (fields of the same names; missing ones keep the defaults)."""
        names = (
            "max_message_bytes",
            "max_str_len",
            "max_bin_len",
            "max_array_len",
            "max_map_len",
            "max_ext_len",
            "max_objects",
            "max_queue_bytes",
        )
        return cls(**{n: int(getattr(cfg, n)) for n in names if hasattr(cfg, n)})


DEFAULT_LIMITS = WireLimits()


# ---------------------------------------------------------------------------------------------------------------
# Schemas

Dim = int | str | None  # exact size | symbolic name that must agree across fields | any size
FIELD_TYPES = ("array", "array_map", "int", "float", "bool", "str", "bytes", "float_map", "tree", "struct")


@dataclass(frozen=True)
class Field:
    """One field of a schema. Build with the helpers below (``array``, ``integer``, ...), not directly."""

    type: str
    dtypes: tuple[str, ...] = ()  # allowed dtypes of an array / array_map value
    shape: tuple[Dim, ...] | None = None  # None: any shape
    finite: bool = True  # arrays / floats: reject NaN and inf
    required: bool = True
    choices: tuple[str, ...] | None = None  # str fields: allowed values
    fields: Mapping[str, Field] | None = None  # struct: sub-fields
    doc: str = ""


def array(
    dtype: str | tuple[str, ...],
    shape: tuple[Dim, ...] | None,
    *,
    finite: bool = True,
    optional: bool = False,
    doc: str = "",
) -> Field:
    """A numpy array of one of ``dtype`` with a shape pattern (ints exact, names shared across fields, None any)."""
    dts = (dtype,) if isinstance(dtype, str) else tuple(dtype)
    return Field("array", dts, shape, finite and any(d.startswith("float") for d in dts), not optional, doc=doc)


def array_map(
    dtype: str | tuple[str, ...],
    shape: tuple[Dim, ...] | None = None,
    *,
    finite: bool = True,
    optional: bool = False,
    doc: str = "",
) -> Field:
    """A map name -> array; every value obeys the same dtype and shape pattern (e.g. reward terms [T, E])."""
    dts = (dtype,) if isinstance(dtype, str) else tuple(dtype)
    return Field("array_map", dts, shape, finite, not optional, doc=doc)


def integer(*, optional: bool = False, doc: str = "") -> Field:
    return Field("int", required=not optional, doc=doc)


def floating(*, finite: bool = True, optional: bool = False, doc: str = "") -> Field:
    return Field("float", finite=finite, required=not optional, doc=doc)


def boolean(*, optional: bool = False, doc: str = "") -> Field:
    return Field("bool", required=not optional, doc=doc)


def string(*, choices: tuple[str, ...] | None = None, optional: bool = False, doc: str = "") -> Field:
    return Field("str", required=not optional, choices=choices, doc=doc)


def binary(*, optional: bool = False, doc: str = "") -> Field:
    return Field("bytes", required=not optional, doc=doc)


def float_map(*, finite: bool = False, optional: bool = False, doc: str = "") -> Field:
    """A map str -> float (metrics, episode statistics); ints are accepted and widened."""
    return Field("float_map", finite=finite, required=not optional, doc=doc)


def tree(*, optional: bool = False, doc: str = "") -> Field:
    """A generic nested map of str -> int / float / str / bool / bytes / None / array / list / map."""
    return Field("tree", finite=False, required=not optional, doc=doc)


def struct_(fields: Mapping[str, Field], *, optional: bool = False, doc: str = "") -> Field:
    """A nested map with its own field specs (e.g. obs_norm {mean, var, count})."""
    return Field("struct", required=not optional, fields=dict(fields), doc=doc)


@dataclass(frozen=True)
class Schema:
    """A message type: its name, version and field specs. Unknown fields are rejected (they are bugs).

    ``check(body)``: the message's semantic validation beyond the field specs (sizes >= 1, signs, typed ``meta``,
    cross-field rules), run by ``validate`` after the fields pass, so by ``pack`` and ``unpack`` alike; it raises
    WireError naming the field. Defined beside the schema in ``common.wire.messages``."""

    name: str
    version: int
    fields: Mapping[str, Field]
    doc: str = ""
    check: Callable[[Mapping[str, Any]], None] | None = None

    def __post_init__(self) -> None:
        for name, f in self.fields.items():
            if f.type not in FIELD_TYPES:
                raise ValueError(f"schema {self.name!r} field {name!r}: unknown field type {f.type!r}")
            if f.dtypes and not set(f.dtypes) <= ALLOWED_DTYPES:
                raise ValueError(f"schema {self.name!r} field {name!r}: dtypes {f.dtypes} not in the whitelist")


# ---------------------------------------------------------------------------------------------------------------
# Arrays as msgpack ext


def _pack_array(a: np.ndarray, where: str) -> msgpack.ExtType:
    name = a.dtype.name
    if name not in _CODE_OF:
        raise WireError(f"dtype {a.dtype} is not allowed (allowed: {', '.join(_DTYPES)})", where)
    if a.ndim > MAX_NDIM:
        raise WireError(f"{a.ndim} dims exceed the maximum of {MAX_NDIM}", where)
    le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))  # the wire is little-endian
    header = struct.pack(f"<BB{a.ndim}Q", _CODE_OF[name], a.ndim, *a.shape)
    return msgpack.ExtType(ARRAY_EXT, b"".join([header, le.data]))  # one copy (header + tobytes() was two)


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise WireError(f"unknown msgpack ext type {code}")
    if len(data) < 2:
        raise WireError("truncated array header")
    dcode, ndim = data[0], data[1]
    if dcode >= len(_DTYPES):
        raise WireError(f"unknown dtype code {dcode}")
    if ndim > MAX_NDIM:
        raise WireError(f"array with {ndim} dims exceeds the maximum of {MAX_NDIM}")
    head = 2 + 8 * ndim
    if len(data) < head:
        raise WireError("truncated array shape")
    shape = struct.unpack_from(f"<{ndim}Q", data, 2)
    dt = np.dtype(_DTYPES[dcode]).newbyteorder("<")
    expected = math.prod(shape) * dt.itemsize  # Python ints: no overflow from a forged shape
    if expected != len(data) - head:
        raise WireError(f"array of shape {tuple(shape)} {dt.name} needs {expected} bytes, got {len(data) - head}")
    a = np.frombuffer(data, dtype=dt, offset=head).reshape(shape)
    if dt.name == "bool" and a.size and a.view(np.uint8).max() > 1:
        raise WireError("bool array holds bytes other than 0/1")
    return a.astype(dt.newbyteorder("="), copy=True)  # native order, writable (torch.from_numpy wants that)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _pack_array(obj, "")
    if isinstance(obj, np.generic):  # numpy scalars -> Python scalars (np.float32 is not a msgpack type)
        if obj.dtype.name not in _CODE_OF:
            raise WireError(f"numpy scalar of dtype {obj.dtype} is not allowed")
        return obj.item()
    raise WireError(f"type {type(obj).__name__} cannot go on the wire")


# ---------------------------------------------------------------------------------------------------------------
# Validation


class _Checker:
    """Validates a body against a schema; binds symbolic dims (e.g. 'T', 'E') across all fields of one message."""

    def __init__(self) -> None:
        self.dims: dict[str, tuple[int, str]] = {}  # name -> (size, field that fixed it)

    def shape(self, a: np.ndarray, pattern: tuple[Dim, ...] | None, where: str) -> None:
        if pattern is None:
            return
        if a.ndim != len(pattern):
            raise WireError(f"expected {len(pattern)} dims {_fmt(pattern)}, got shape {a.shape}", where)
        for i, (size, want) in enumerate(zip(a.shape, pattern, strict=True)):
            if isinstance(want, int) and size != want:
                raise WireError(f"dim {i} is {size}, expected {want} (pattern {_fmt(pattern)})", where)
            if isinstance(want, str):
                bound = self.dims.get(want)
                if bound is None:
                    self.dims[want] = (size, where)
                elif bound[0] != size:
                    raise WireError(f"dim {i} ('{want}') is {size}, but '{want}' = {bound[0]} from '{bound[1]}'", where)

    def array(self, v: Any, f: Field, where: str) -> None:
        if not isinstance(v, np.ndarray):
            raise WireError(f"expected an array, got {type(v).__name__}", where)
        if v.dtype.name not in f.dtypes:
            raise WireError(f"dtype {v.dtype.name}, expected {' or '.join(f.dtypes)}", where)
        self.shape(v, f.shape, where)
        if f.finite and v.dtype.kind == "f" and not np.isfinite(v).all():
            raise WireError(f"{int(np.size(v) - np.isfinite(v).sum())} non-finite values (NaN/inf)", where)

    def value(self, v: Any, f: Field, where: str) -> Any:
        t = f.type
        if t == "array":
            self.array(v, f, where)
        elif t == "array_map":
            m = _as_map(v, where)
            for k, a in m.items():
                self.array(a, f, f"{where}.{k}")
        elif t == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise WireError(f"expected int, got {type(v).__name__}", where)
            if not -(2**63) <= v < 2**64:  # msgpack's integer range
                raise WireError(f"integer {v} is outside the 64-bit range", where)
        elif t == "float":
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise WireError(f"expected float, got {type(v).__name__}", where)
            v = float(v)
            if f.finite and not math.isfinite(v):
                raise WireError(f"non-finite value {v}", where)
        elif t == "bool":
            if not isinstance(v, bool):
                raise WireError(f"expected bool, got {type(v).__name__}", where)
        elif t == "str":
            if not isinstance(v, str):
                raise WireError(f"expected str, got {type(v).__name__}", where)
            if f.choices is not None and v not in f.choices:
                raise WireError(f"{v!r} is not one of {list(f.choices)}", where)
        elif t == "bytes":
            if not isinstance(v, bytes):
                raise WireError(f"expected bytes, got {type(v).__name__}", where)
        elif t == "float_map":
            m = _as_map(v, where)
            out: dict[str, float] = {}
            for k, x in m.items():
                out[k] = self.value(x, Field("float", finite=f.finite), f"{where}.{k}")
            v = out
        elif t == "tree":
            _check_tree(v, where, 0)
        elif t == "struct":
            assert f.fields is not None
            v = self.fields(_as_map(v, where), f.fields, f"{where}.")
        return v

    def fields(self, body: Mapping[str, Any], spec: Mapping[str, Field], prefix: str = "") -> dict[str, Any]:
        for k in body:
            if k not in spec:
                raise WireError(f"unknown field (known: {sorted(spec)})", f"{prefix}{k}")
        out: dict[str, Any] = {}
        for name, f in spec.items():
            if name not in body or body[name] is None:
                if f.required:
                    raise WireError("required field is missing", f"{prefix}{name}")
                continue
            out[name] = self.value(body[name], f, f"{prefix}{name}")
        return out


def _fmt(pattern: tuple[Dim, ...]) -> str:
    return "[" + ", ".join("*" if d is None else str(d) for d in pattern) + "]"


def _as_map(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise WireError(f"expected a map, got {type(v).__name__}", where)
    for k in v:
        if not isinstance(k, str):
            raise WireError(f"map key {k!r} is not a str", where)
    return v


def _check_tree(v: Any, where: str, depth: int) -> None:
    if depth > MAX_TREE_DEPTH:
        raise WireError(f"nesting deeper than {MAX_TREE_DEPTH}", where)
    if isinstance(v, Mapping):
        for k, x in _as_map(v, where).items():
            _check_tree(x, f"{where}.{k}", depth + 1)
    elif isinstance(v, list | tuple):
        for i, x in enumerate(v):
            _check_tree(x, f"{where}[{i}]", depth + 1)
    elif isinstance(v, np.ndarray):
        if v.dtype.name not in ALLOWED_DTYPES:
            raise WireError(f"dtype {v.dtype} is not allowed", where)
    elif v is not None and not isinstance(v, bool | int | float | str | bytes | np.generic):
        raise WireError(f"type {type(v).__name__} is not allowed in a generic map", where)


def validate(sch: Schema, body: Mapping[str, Any]) -> dict[str, Any]:
    """Check ``body`` against ``sch``; returns it normalised (optional Nones dropped, floats widened)."""
    clean = _Checker().fields(_as_map(body, "body"), sch.fields)
    if sch.check is not None:
        sch.check(clean)
    return clean


# ---------------------------------------------------------------------------------------------------------------
# Encode / decode


@dataclass(frozen=True)
class Message:
    """A decoded, validated message."""

    kind: str
    version: int
    body: dict[str, Any] = field(default_factory=dict)


def pack(
    sch: Schema, body: Mapping[str, Any], *, limits: WireLimits | None = None, validate_body: bool = True
) -> bytes:
    """Validate ``body`` against ``sch`` and pack ``{kind, v, body}``; raises WireError naming the field.
    ``validate_body=False`` is for tests that forge invalid messages (the receiver validates anyway)."""
    lim = limits or DEFAULT_LIMITS
    clean = validate(sch, body) if validate_body else dict(body)
    try:
        data = msgpack.packb({"kind": sch.name, "v": sch.version, "body": clean}, default=_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:  # e.g. an int beyond 64 bits
        raise WireError(f"cannot pack: {e}") from e
    if len(data) > lim.max_message_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds max_message_bytes={lim.max_message_bytes}")
    return data


def unpack(
    data: bytes | bytearray | memoryview,
    schemas: Mapping[str, Schema],
    *,
    expect: str | tuple[str, ...] | None = None,
    limits: WireLimits | None = None,
) -> Message:
    """Unpack with explicit limits, look the kind up in ``schemas`` (name -> Schema) and validate; any failure
    raises WireError (never another exception type)."""
    lim = limits or DEFAULT_LIMITS
    if len(data) > lim.max_message_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds max_message_bytes={lim.max_message_bytes}")
    left = [lim.max_objects]

    def counted(obj: Any) -> Any:  # msgpack calls it as each map / list is complete: the budget stops a bomb early
        left[0] -= 1
        if left[0] < 0:
            raise WireError(f"more than max_objects={lim.max_objects} maps, lists and arrays in one message")
        return obj

    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            use_list=True,
            list_hook=counted,
            object_hook=counted,
            ext_hook=lambda code, raw: _unpack_array(code, counted(raw)),
            max_str_len=lim.max_str_len,
            max_bin_len=lim.max_bin_len,
            max_array_len=lim.max_array_len,
            max_map_len=lim.max_map_len,
            max_ext_len=lim.max_ext_len,
            timestamp=0,
        )
    except WireError:
        raise
    except Exception as e:  # msgpack raises many types (ExtraData, FormatError, StackError, UnicodeDecodeError...)
        raise WireError(f"malformed msgpack: {type(e).__name__}: {e}") from e
    if not isinstance(obj, dict) or set(obj) != {"kind", "v", "body"}:
        raise WireError("not an ADP message (expected a map with keys kind, v, body)")
    kind, version, body = obj["kind"], obj["v"], obj["body"]
    if not isinstance(kind, str):
        raise WireError("message kind is not a str", "kind")
    if expect is not None:
        wanted = (expect,) if isinstance(expect, str) else expect
        if kind not in wanted:
            raise WireError(f"got a {kind!r} message, expected {' or '.join(map(repr, wanted))}", "kind")
    sch = schemas.get(kind)
    if sch is None:
        raise WireError(f"unknown message kind {kind[:40]!r} (known: {sorted(schemas)})", "kind")
    if isinstance(version, bool) or not isinstance(version, int) or version != sch.version:
        raise UnsupportedVersion(
            f"{kind!r} version {version!r} is not supported (this build speaks v{sch.version})", "v"
        )
    try:
        clean = validate(sch, body)
    except WireError:
        raise
    except Exception as e:  # defensive: validation must never leak another exception type
        raise WireError(f"invalid body: {type(e).__name__}: {e}") from e
    return Message(kind, version, clean)


def schema_table(schemas: Iterable[Schema]) -> str:
    """``schemas`` as markdown tables, one per message (docs/transport.md is generated from this by ``adp docs``)."""

    def fmt(f: Field) -> str:
        if f.type in ("array", "array_map"):
            shape = "any shape" if f.shape is None else _fmt(f.shape)
            return ("map name → " if f.type == "array_map" else "") + f"{'/'.join(f.dtypes)} {shape}"
        if f.type == "str" and f.choices:
            return "str ∈ {" + ", ".join(f.choices) + "}"
        if f.type == "struct" and f.fields is not None:
            return "{" + ", ".join(f"{k}: {fmt(v)}" for k, v in f.fields.items()) + "}"
        return {"float_map": "map str → float", "tree": "generic map"}.get(f.type, f.type)

    out: list[str] = []
    for s in schemas:
        out += [
            f"### `{s.name}` v{s.version} — {s.doc}",
            "",
            "| field | type | required | meaning |",
            "|---|---|---|---|",
        ]
        for k, f in s.fields.items():
            meaning = f.doc.replace("|", "&#124;").replace("<", "&lt;")  # a table cell; '<x>' would be an HTML tag
            out.append(f"| `{k}` | {fmt(f)} | {'yes' if f.required else 'no'} | {meaning} |")
        out.append("")
    return "\n".join(out)
