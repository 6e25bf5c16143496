"""Wire format: every registered message type round-trips; bad bytes raise only WireError naming the field."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common import methods
from common.config import TransportConfig
from common.env import curriculum
from common.wire import codec as wire
from common.wire import messages as msgs
from common.wire.codec import Field, Schema, UnsupportedVersion, WireError, WireLimits
from common.wire.messages import ADMIN_COMMANDS, ALL_KINDS, ERROR_KINDS, PRIOR_TERMS, decode, encode

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEYS = st.text(alphabet="abcdefghij_.", min_size=1, max_size=8)


# ---------------------------------------------------------------------------------------------------------------
# Strategies driven by the schema specs, so a schema added later is covered without touching this file


def _elements(dtype: str) -> st.SearchStrategy[Any]:
    if dtype.startswith("float"):
        return st.floats(-1e6, 1e6, allow_nan=False, width=32 if dtype == "float32" else 64)
    if dtype == "bool":
        return st.booleans()
    info = np.iinfo(dtype)
    return st.integers(int(info.min), int(info.max))


def _array(draw: st.DrawFn, f: Field, dims: dict[str, int]) -> np.ndarray:
    dtype = draw(st.sampled_from(f.dtypes))
    if f.shape is None:
        shape = tuple(draw(st.lists(st.integers(0, 3), max_size=3)))
    else:
        shape = tuple(
            d
            if isinstance(d, int)
            else dims.setdefault(d, draw(st.integers(1, 3)))
            if isinstance(d, str)
            else draw(st.integers(0, 3))
            for d in f.shape
        )
    return draw(hnp.arrays(np.dtype(dtype), shape, elements=_elements(dtype)))


_TREE = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=False)
    | st.text(max_size=8)
    | st.binary(max_size=8)
    | hnp.arrays(np.float32, (2,), elements=_elements("float32")),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(KEYS, kids, max_size=3),
    max_leaves=6,
)


def _value(draw: st.DrawFn, f: Field, dims: dict[str, int]) -> Any:
    t = f.type
    if t == "array":
        return _array(draw, f, dims)
    if t == "array_map":
        return {k: _array(draw, f, dims) for k in draw(st.lists(KEYS, max_size=3, unique=True))}
    if t == "int":  # versions, counters, sizes: the messages' own checks want them >= 0
        return draw(st.integers(0, 2**63 - 1))
    if t == "float":
        return draw(st.floats(allow_nan=False, allow_infinity=False))
    if t == "bool":
        return draw(st.booleans())
    if t == "str":
        return draw(st.sampled_from(f.choices)) if f.choices else draw(st.text(min_size=1, max_size=16))
    if t == "bytes":
        return draw(st.binary(max_size=32))
    if t == "float_map":
        return draw(st.dictionaries(KEYS, st.floats(allow_nan=False, allow_infinity=False), max_size=4))
    if t == "tree":
        return draw(st.dictionaries(KEYS, _TREE, max_size=3))
    assert t == "struct" and f.fields is not None
    return _body(draw, f.fields, dims)


def _body(draw: st.DrawFn, spec: Mapping[str, Field], dims: dict[str, int]) -> dict[str, Any]:
    return {n: _value(draw, f, dims) for n, f in spec.items() if f.required or draw(st.booleans())}


def _semantic(kind: str, b: dict[str, Any]) -> dict[str, Any]:
    """Make a schema-valid random body pass its message's semantic check (``Schema.check``, common/wire/messages.py),
    which these generic strategies know nothing of: symbolic sizes are >= 1 already; the rest is fixed here."""
    if kind == "rollout_chunk":
        b["timeouts"] = b["timeouts"] & b["dones"]
        b["reward_terms"] = {f"task/{k}": v for k, v in b["reward_terms"].items()} or {
            "task/x": np.zeros(b["dones"].shape, np.float32)
        }
    if kind in ("rollout_chunk", "policy_weights") and "curriculum" in b:  # keys of curriculum.STATE_BOUNDS
        keys = sorted(curriculum.STATE_BOUNDS)
        b["curriculum"] = {keys[i % len(keys)]: 1.0 for i in range(len(b["curriculum"]))}
    if kind in ("policy_weights", "disc_weights"):
        b["params"] = b["params"] or {"w": np.zeros(2, np.float32)}
    if kind == "policy_weights":
        b["obs_norm"]["var"] = np.abs(b["obs_norm"]["var"])
        b["obs_norm"]["count"] = abs(b["obs_norm"]["count"])
        if "action_std" in b:
            b["action_std"] = np.abs(b["action_std"]) + np.float32(0.5)
        if "done_seq" in b:
            b["done_seq"] = {k: float(abs(int(v))) for k, v in b["done_seq"].items()}
    if kind == "disc_weights" and "meta" in b:
        b["meta"] = {"activation": "elu", "input_clip": 10.0, "reward_scale": 1.0}
    if kind == "dataset_query" and "n" in b:
        b["n"] = max(1, b["n"])
    if kind == "dataset_query" and b["what"] == "windows":
        b.setdefault("n", 1)
    if kind == "dataset_query" and b["what"] == "clusters":
        b.pop("features", None)
    if kind == "dataset_query" and "command_range" in b:
        b["command_range"] = np.sort(b["command_range"], axis=1)
    return b


@st.composite
def messages(draw: st.DrawFn, kind: str | None = None) -> tuple[str, dict[str, Any]]:
    k = kind or draw(st.sampled_from(ALL_KINDS))
    return k, _semantic(k, _body(draw, msgs.schema(k).fields, {}))


def assert_same(a: Any, b: Any, where: str = "body") -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, Mapping):
        assert isinstance(b, Mapping) and set(a) == set(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b and type(a) is type(b) or isinstance(b, float) and a == b, where


# ---------------------------------------------------------------------------------------------------------------
# Round trips


def test_every_kind_is_registered_and_documented() -> None:
    assert tuple(msgs.REGISTRY) == ALL_KINDS and len(ALL_KINDS) == 13
    assert all(s.version >= 1 and s.doc and s.name == k for k, s in msgs.REGISTRY.items())


def test_no_registry_by_import_order_and_no_reexports() -> None:
    """The codec imports nothing of the schemas (it takes them explicitly), the by-kind lookup lives beside the
    registry literal, and no module re-exports another's names (issue 14, item 2)."""
    import subprocess
    import sys

    probe = (
        "import sys, common.wire.codec as c; assert 'common.wire.messages' not in sys.modules; "
        "assert not hasattr(c, 'encode') and not hasattr(c, 'schema')"
    )
    subprocess.run([sys.executable, "-c", probe], check=True)
    from common.wire import transport

    for name in ("Handler", "MessageQueryable", "MessageSubscriber", "Received", "Rejections"):
        assert not hasattr(transport, name), name
    for name in ("METHODS", "NAMES"):
        assert not hasattr(msgs, name), name


@pytest.mark.parametrize("kind", ALL_KINDS)
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_message_type_round_trips(kind: str, data: st.DataObject) -> None:
    _, body = data.draw(messages(kind))
    out = decode(encode(kind, body), expect=kind)
    assert out.kind == kind and out.version == msgs.schema(kind).version
    assert_same(body, out.body)
    for a in _arrays(out.body):
        assert a.flags.writeable and a.dtype.isnative  # ready for torch.from_numpy


def _arrays(x: Any) -> list[np.ndarray]:
    if isinstance(x, np.ndarray):
        return [x]
    if isinstance(x, Mapping):
        return [a for v in x.values() for a in _arrays(v)]
    if isinstance(x, list):
        return [a for v in x for a in _arrays(v)]
    return []


def test_array_layout_on_the_wire() -> None:
    a = np.arange(6, dtype=">f4").reshape(2, 3)  # big-endian input: the wire is little-endian
    ext = wire._pack_array(a, "x")
    assert ext.code == wire.ARRAY_EXT and len(ext.data) == 2 + 2 * 8 + 6 * 4  # code+ndim, 2 u64 dims, 24 bytes
    assert ext.data[:2] == bytes([0, 2]) and np.frombuffer(ext.data[18:], "<f4").tolist() == [0, 1, 2, 3, 4, 5]
    out = wire._unpack_array(ext.code, ext.data)
    assert out.dtype == np.float32 and out.shape == (2, 3) and np.array_equal(out, a)


# ---------------------------------------------------------------------------------------------------------------
# Hostile input


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_arbitrary_bytes_raise_only_wire_error(data: bytes) -> None:
    try:
        decode(data)
    except WireError:
        pass


@FAST
@given(messages(), st.data())
def test_corrupted_messages_raise_only_wire_error(msg: tuple[str, dict[str, Any]], data: st.DataObject) -> None:
    raw = bytearray(encode(*msg))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    for candidate in (bytes(raw), bytes(raw[:cut])):
        try:
            decode(candidate)
        except WireError:
            pass


@FAST
@given(_TREE)
def test_arbitrary_msgpack_objects_raise_only_wire_error(obj: Any) -> None:
    admin = {"kind": "admin", "v": msgs.ADMIN.version, "body": {"args": obj}}
    for envelope in (obj, {"kind": "status", "v": 1, "body": obj}, admin):
        try:
            raw = msgpack.packb(envelope, default=wire._default)
        except (TypeError, ValueError, OverflowError):
            continue
        try:
            decode(raw)
        except WireError:
            pass


def _chunk(T: int = 2, E: int = 3) -> dict[str, Any]:
    f = np.float32
    return {
        "actor_id": "a0",
        "seq": 0,
        "policy_version": 1,
        "obs": np.zeros((T, E, 4), f),
        "critic_obs": np.zeros((T, E, 6), f),
        "actions": np.zeros((T, E, 2), f),
        "log_probs": np.zeros((T, E), f),
        "reward_terms": {"task/upright": np.ones((T, E), f)},
        "dones": np.zeros((T, E), bool),
        "timeouts": np.zeros((T, E), bool),
        "windows": np.zeros((T, E, 5), f),
        "last_critic_obs": np.zeros((E, 6), f),
        "policy_incarnation": "7c4e" * 8,
    }


def _rejected(body: dict[str, Any], kind: str = "rollout_chunk") -> WireError:
    """Both ends reject it with the same field: the sender's encode and the receiver's decode of a forgery."""
    with pytest.raises(WireError) as at_send:
        encode(kind, body)
    with pytest.raises(WireError) as at_recv:
        decode(encode(kind, body, validate_body=False))
    assert at_send.value.field == at_recv.value.field
    return at_recv.value


@pytest.mark.parametrize("name", ["obs", "critic_obs", "actions", "log_probs", "windows", "last_critic_obs"])
def test_nan_is_rejected_naming_the_field(name: str) -> None:
    body = _chunk()
    body[name] = body[name].copy()
    body[name].flat[-1] = np.nan
    e = _rejected(body)
    assert e.field == name and "non-finite" in str(e)


def test_nested_nan_and_inf_name_the_nested_field() -> None:
    body = _chunk()
    body["reward_terms"] = {"task/upright": np.full((2, 3), np.inf, np.float32)}
    assert _rejected(body).field == "reward_terms.task/upright"
    pw = {
        "version": 1,
        "method": "adp",
        "params": {"w": np.ones(2, np.float32)},
        "obs_norm": {"mean": np.zeros(4), "var": np.array([1.0, np.nan, 1.0, 1.0]), "count": 5.0},
    }
    assert _rejected(pw, "policy_weights").field == "obs_norm.var"


def test_a_done_seq_that_is_not_a_chunk_counter_is_rejected() -> None:
    pw = {
        "version": 1,
        "method": "adp",
        "params": {"w": np.ones(2, np.float32)},
        "obs_norm": {"mean": np.zeros(4), "var": np.ones(4), "count": 5.0},
        "done_seq": {"actor-0": 3.0},
    }
    assert msgs.validate("policy_weights", pw)["done_seq"] == {"actor-0": 3.0}
    for bad in (-1.0, 2.5, math.inf):
        pw["done_seq"] = {"actor-0": bad}
        assert str(_rejected(pw, "policy_weights").field).startswith("done_seq")  # inf: the finite check, by key


def test_a_curriculum_state_out_of_its_bounds_is_rejected() -> None:
    """Known keys only, each finite and in its bounds, integer counts whole, survived <= decided: a bad state
    cannot set an actor's difficulty (policy_weights) or the learner's checkpointed one (rollout_chunk)."""
    pw = {
        "version": 1,
        "method": "adp",
        "params": {"w": np.ones(2, np.float32)},
        "obs_norm": {"mean": np.zeros(4), "var": np.ones(4), "count": 5.0},
        "curriculum": {"survival/level": 0.4, "push/survived": 3.0, "push/decided": 4.0, "command/active": 2.0},
    }
    assert msgs.validate("policy_weights", pw)["curriculum"]["survival/level"] == 0.4
    for bad in (
        {"survival/level": 1.5},
        {"push/level": -0.1},
        {"survival/level": math.nan},
        {"command/active": 1.5},
        {"command/active": 0.0},
        {"push/survived": 5.0, "push/decided": 4.0},
        {"level": 0.5},
    ):
        pw["curriculum"] = bad
        assert str(_rejected(pw, "policy_weights").field).startswith("curriculum"), bad


def test_wrong_shape_and_dtype_are_rejected_naming_the_field() -> None:
    body = _chunk()
    body["actions"] = np.zeros((3, 3, 2), np.float32)  # T = 3 here, but obs fixed T = 2
    e = _rejected(body)
    assert e.field == "actions" and "'T' = 2 from 'obs'" in str(e)
    body = _chunk()
    body["obs"] = body["obs"].astype(np.float64)
    assert _rejected(body).field == "obs"
    body = _chunk()
    body["dones"] = np.zeros((2, 3), np.uint8)
    assert _rejected(body).field == "dones"
    body = _chunk()
    body["last_critic_obs"] = np.zeros((3, 7), np.float32)  # Dc = 6 from critic_obs
    assert _rejected(body).field == "last_critic_obs"
    assert _rejected({"what": "stats", "command_range": np.zeros((3, 3))}, "dataset_query").field == "command_range"


def test_semantic_checks_of_the_messages_name_the_field() -> None:
    """Schema-valid but meaningless bodies (common/wire/messages.py ``Schema.check``): empty chunks, a chunk without an
    incarnation, negative counters, time-outs without an episode end, meta of the wrong types."""
    for T, E in ((0, 3), (2, 0)):
        e = _rejected(_chunk(T, E))
        assert e.field == "obs" and "must be >= 1" in str(e)
    assert _rejected({k: v for k, v in _chunk().items() if k != "policy_incarnation"}).field == "policy_incarnation"
    assert _rejected({**_chunk(), "policy_incarnation": ""}).field == "policy_incarnation"
    assert _rejected({**_chunk(), "policy_version": -1}).field == "policy_version"
    assert _rejected({**_chunk(), "reward_terms": {}}).field == "reward_terms"
    assert _rejected({**_chunk(), "timeouts": np.ones((2, 3), bool)}).field == "timeouts"
    disc = {"version": 1, "params": {"net.0.weight": np.ones((2, 3), np.float32)}, "dataset_id": "d"}
    assert _rejected({**disc, "meta": b"\x00"}, "disc_weights").field == "meta"
    assert _rejected({**disc, "meta": {"input_clip": "x"}}, "disc_weights").field == "meta.input_clip"
    assert _rejected({**disc, "meta": {"reward_scale": -1.0}}, "disc_weights").field == "meta.reward_scale"
    assert _rejected({**disc, "meta": {"activation": "gelu"}}, "disc_weights").field == "meta.activation"
    # a policy activation D_phi cannot build is refused on the wire, not when a replica adopts the weights
    assert _rejected({**disc, "meta": {"activation": "silu"}}, "disc_weights").field == "meta.activation"
    assert _rejected({**disc, "meta": {"hidden": [8]}}, "disc_weights").field == "meta"  # never sent: not accepted
    assert _rejected({**disc, "meta": {"bogus": 1}}, "disc_weights").field == "meta"
    pw = {
        "version": 1,
        "method": "adp",
        "params": {"w": np.ones(2, np.float32)},
        "obs_norm": {"mean": np.zeros(2), "var": np.array([1.0, -1.0]), "count": 5.0},
    }
    assert _rejected(pw, "policy_weights").field == "obs_norm.var"
    assert _rejected({"request_id": "r", "windows": np.zeros((0, 4), np.float32)}, "reward_request").field == "windows"
    assert _rejected({"what": "windows", "n": 0}, "dataset_query").field == "n"
    assert _rejected({"what": "windows"}, "dataset_query").field == "n"  # n is required for windows
    assert _rejected({"what": "clusters", "features": "kinematic"}, "dataset_query").field == "features"


def test_reward_term_names_are_checked_by_the_schema() -> None:
    """One way for every method's prior (issue 14): task/<name>, reg/<name> or one method's prior term (its
    reward_term in common/methods.py); one prior term at most."""
    f = np.ones((2, 3), np.float32)
    assert PRIOR_TERMS == tuple(m.reward_term for m in methods.TABLE if m.reward_term)
    for terms in ({"task/a": f, "reg/b": f}, *({"task/a": f, p: f} for p in PRIOR_TERMS)):
        encode("rollout_chunk", {**_chunk(), "reward_terms": terms})
    for bad in ("upright", "task/", "prior/gail", "reward/x"):
        assert _rejected({**_chunk(), "reward_terms": {"task/a": f, bad: f}}).field == f"reward_terms.{bad}"
    assert (
        _rejected({**_chunk(), "reward_terms": {"task/a": f, "prior/adp": f, "prior/amp": f}}).field == "reward_terms"
    )


def test_an_older_rollout_chunk_is_rejected_as_an_unsupported_version() -> None:
    """A v2 chunk (ADP's r^D in its own adp_reward field) is refused with its own error class, so the learner's
    ``messages_rejected_total{kind="rollout_chunk", error="UnsupportedVersion"}`` counts it apart."""
    v2 = msgpack.unpackb(encode("rollout_chunk", _chunk()), ext_hook=lambda c, d: msgpack.ExtType(c, d)) | {"v": 2}
    with pytest.raises(UnsupportedVersion, match="'rollout_chunk' version 2 is not supported .*v4") as ei:
        decode(msgpack.packb(v2))
    assert ei.value.field == "v" and isinstance(ei.value, WireError)


def test_structure_errors_name_the_field() -> None:
    body = _chunk()
    del body["windows"]
    assert _rejected(body).field == "windows"
    assert _rejected({**_chunk(), "extra": 1}).field == "extra"
    assert _rejected({**_chunk(), "seq": True}).field == "seq"  # a bool is not an int
    with pytest.raises(WireError) as ei:  # beyond msgpack's 64-bit integers (cannot even be forged)
        encode("rollout_chunk", {**_chunk(), "seq": 2**70})
    assert ei.value.field == "seq"
    assert _rejected({"what": "everything"}, "dataset_query").field == "what"
    for kind, field in (
        ("rollout_chunk", "values"),
        ("ack", "blob"),
        ("admin", "target"),
        ("admin", "request_id"),
        ("disc_weights_query", "min_version"),
        ("dataset_query", "request_id"),
    ):
        assert field not in msgs.schema(kind).fields, f"{kind}.{field}: never sent, removed (issue 14)"
    with pytest.raises(WireError, match="float16") as ei:
        encode(
            "policy_weights",
            {
                "version": 1,
                "method": "adp",
                "params": {"w": np.ones(2, np.float16)},
                "obs_norm": {"mean": np.zeros(1), "var": np.ones(1), "count": 1.0},
            },
        )
    assert ei.value.field == "params.w"
    for bad in (np.array(["a"], object), np.ones(2, np.complex64)):
        with pytest.raises(WireError):
            encode("admin", {"command": "pause", "args": {"x": bad}})


def test_envelope_errors() -> None:
    raw = encode("status", {"role": "r", "id": "i", "version": 0, "metrics": {}})
    with pytest.raises(WireError, match="expected 'reward_reply'") as ei:
        decode(raw, expect=("reward_reply", "error"))
    assert ei.value.field == "kind"
    v9 = msgpack.unpackb(raw) | {"v": 9}
    with pytest.raises(UnsupportedVersion, match="version 9") as ei:
        decode(msgpack.packb(v9))
    assert ei.value.field == "v"
    with pytest.raises(WireError, match="unknown message kind") as ei:
        decode(msgpack.packb({"kind": "nope", "v": 1, "body": {}}))
    assert ei.value.field == "kind"
    forged: dict[str, Any] = {
        "kind": "feature_windows",
        "v": 1,
        "body": {"actor_id": "a", "seq": 0, "windows": msgpack.ExtType(1, bytes([9, 2]) + bytes(16))},
    }  # bool (code 9), 0x0 dims
    with pytest.raises(WireError, match="dtype bool, expected float32") as ei:
        decode(msgpack.packb(forged))
    assert ei.value.field == "windows"
    forged["body"]["windows"] = msgpack.ExtType(1, bytes([0, 1]) + (10**6).to_bytes(8, "little") + bytes(8))
    with pytest.raises(WireError, match="needs 4000000 bytes"):  # a forged shape does not allocate
        decode(msgpack.packb(forged))
    forged["body"] = {
        "command": "pause",
        "args": {"b": msgpack.ExtType(1, bytes([9, 1]) + (2).to_bytes(8, "little") + bytes([1, 7]))},
    }
    forged["kind"], forged["v"] = "admin", msgs.ADMIN.version
    with pytest.raises(WireError, match="0/1"):
        decode(msgpack.packb(forged))


def test_limits_reject_oversized_messages() -> None:
    lim = WireLimits.from_config(TransportConfig(max_message_bytes=1000, max_str_len=10, max_map_len=4))
    assert lim.max_message_bytes == 1000 and lim.max_str_len == 10
    big = {"actor_id": "a", "seq": 0, "windows": np.zeros((100, 10), np.float32)}  # 4000 bytes of floats
    with pytest.raises(WireError, match="exceeds max_message_bytes=1000"):
        encode("feature_windows", big, limits=lim)
    with pytest.raises(WireError, match="exceeds max_message_bytes=1000"):
        decode(encode("feature_windows", big), limits=lim)
    with pytest.raises(WireError, match="malformed"):  # an 11-byte string against max_str_len = 10
        decode(encode("status", {"role": "x" * 11, "id": "i", "version": 0, "metrics": {}}), limits=lim)
    metrics = {f"m{i}": 1.0 for i in range(5)}  # a map of 5 entries against max_map_len = 4
    with pytest.raises(WireError, match="malformed"):
        decode(encode("status", {"role": "r", "id": "i", "version": 0, "metrics": metrics}), limits=lim)
    deep: Any = 1
    for _ in range(wire.MAX_TREE_DEPTH + 2):
        deep = {"d": deep}
    with pytest.raises(WireError, match="nesting") as ei:
        encode("admin", {"command": "stop", "args": deep})
    assert ei.value.field.startswith("args.d.d")


def test_a_bomb_of_nested_empty_containers_is_refused_before_it_is_built() -> None:
    """msgpack's own limits are per container: one byte (0x90, 0x80) is an empty list or map, ~60 bytes of Python
    object each, so a message of nothing but them unpacks ~60x its size (64 MiB: ~4 GiB and minutes of CPU in a
    subscriber callback), and an admin status query of them is even a valid message (a tree of depth 3). The
    number of maps, lists and arrays in one message is bounded (``WireLimits.max_objects``): WireError at once."""
    lim = WireLimits(max_objects=1000)
    empty_lists = b"\xdd" + (5000).to_bytes(4, "big") + b"\x90" * 5000  # a list of 5000 empty lists
    head = msgpack.packb({"kind": "admin", "v": msgs.ADMIN.version})[1:]  # the two entries, without the map header
    bomb = b"\x83" + head + msgpack.packb("body") + b"\x82" + msgpack.packb("command") + msgpack.packb("status")
    bomb += msgpack.packb("args") + b"\x81" + msgpack.packb("x") + empty_lists
    assert decode(bomb).body["args"]["x"] == [[]] * 5000  # within the default budget: a valid admin message
    with pytest.raises(WireError, match="max_objects=1000"):
        decode(bomb, limits=lim)
    maps = msgpack.packb({"kind": "admin", "v": msgs.ADMIN.version, "body": {"command": "status", "args": {}}})
    maps = maps[:-1] + b"\x81" + msgpack.packb("x") + b"\xdd" + (5000).to_bytes(4, "big") + b"\x80" * 5000
    with pytest.raises(WireError, match="max_objects=1000"):
        decode(maps, limits=lim)
    arrays = {"actor_id": "a", "seq": 0, "windows": np.zeros((2, 3), np.float32)}
    assert decode(encode("feature_windows", arrays), limits=WireLimits(max_objects=3)).kind == "feature_windows"
    with pytest.raises(WireError, match="max_objects=2"):  # numpy arrays count too: the envelope, body, windows
        decode(encode("feature_windows", arrays), limits=WireLimits(max_objects=2))
    assert WireLimits.from_config(TransportConfig()).max_objects == WireLimits().max_objects  # no config key


def test_the_codec_takes_the_schema_explicitly() -> None:
    """``codec.pack(schema, body)`` / ``codec.unpack(data, schemas)``: no registry inside the codec, so a schema
    (amended or a test's own) is used by passing it; the system's by-kind functions pass ``msgs.REGISTRY``."""
    s = Schema("test_probe", 1, {"x": wire.array("int32", ("N",))}, "probe")
    data = wire.pack(s, {"x": np.arange(3, dtype=np.int32)})
    assert wire.unpack(data, {s.name: s}).body["x"].tolist() == [0, 1, 2]
    with pytest.raises(WireError, match="unknown message kind 'test_probe'") as ei:
        decode(data)  # not a message of the system
    assert ei.value.field == "kind"
    s2 = Schema("test_probe", 2, {**s.fields, "y": wire.integer(optional=True)}, "probe v2")
    assert wire.unpack(wire.pack(s2, {"x": np.zeros(0, np.int32), "y": 4}), {s2.name: s2}).version == 2
    with pytest.raises(UnsupportedVersion):
        wire.unpack(data, {s2.name: s2})
    with pytest.raises(ValueError, match="whitelist"):
        Schema("test_bad", 1, {"x": wire.array("float16", None)})


# ---------------------------------------------------------------------------------------------------------------
# Hand-written round-trip cases: the bodies the services really send (tiny sizes). Every field of every schema
# and every choice of a choices field appears in at least one of them (checked below), so a new optional field
# gets an explicit case here, not only a 1-in-2 chance per hypothesis draw.


def _examples() -> list[tuple[str, str, dict[str, Any]]]:
    f4, f8 = np.float32, np.float64
    T, E, Do, Dc, A, W, Wk = 2, 3, 4, 6, 2, 44, 152  # W = K*22 with K = 2; Wk = 2 frames x 76 (AMP window)
    rng = np.random.default_rng(0)
    timed_out = np.zeros((T, E), bool)
    timed_out[1, 2] = True  # env 2 hit the episode time limit at step 1
    tco = np.zeros((T, E, Dc), f4)
    tco[1, 2] = rng.standard_normal(Dc)  # its s_final (the next step's critic obs is already the reset state)
    full_chunk = {
        **_chunk(T, E),
        "window_valid": np.ones((T, E), bool),
        "kin_windows": np.zeros((T, E, Wk), f4),
        "reward_terms": {
            "task/upright": np.ones((T, E), f4),
            "reg/torques": np.zeros((T, E), f4),
            "prior/adp": np.full((T, E), 0.5, f4),
        },
        "d_version": 3,
        "last_obs": np.zeros((E, Do), f4),
        "dones": timed_out.copy(),
        "timeouts": timed_out,
        "timeout_critic_obs": tco,
        "episode_stats": {"length": 512.0, "return": 41.5},
        "curriculum": {"survival/level": 0.3, "push/level": 0.12, "command/active": 2.0},
        "policy_incarnation": "9f1c" * 8,
    }
    norm = {"mean": np.zeros(Do), "var": np.ones(Do), "count": 1e4}
    C = 3  # reference trajectories = Dynamics Reward clusters
    out: list[tuple[str, str, dict[str, Any]]] = [
        ("chunk_required_only", "rollout_chunk", _chunk(T, E)),
        ("chunk_every_field", "rollout_chunk", full_chunk),
        (
            "windows_to_trainer",
            "feature_windows",
            {"actor_id": "actor-0", "seq": 4, "policy_version": 9, "windows": np.zeros((5, W), f4)},
        ),
        *[
            (
                f"weights_{m}",
                "policy_weights",
                {
                    "version": 9,
                    "method": m,
                    "params": {"mu.0.weight": np.ones((8, Do), f4)},
                    "obs_norm": norm,
                    "action_std": np.full(A, 0.3, f4),
                },
            )
            for m in methods.NAMES
        ],
        (
            "weights_restarted_learner",
            "policy_weights",  # a restarted learner: version 0 again, new incarnation
            {
                "version": 0,
                "method": "adp",
                "params": {"mu.0.weight": np.ones((8, Do), f4)},
                "obs_norm": norm,
                "incarnation": "0b7e" * 8,
            },
        ),
        (
            "weights_with_done_seq",
            "policy_weights",  # what each actor's chunks done at the learner are (services/actor/flow.py)
            {
                "version": 12,
                "method": "adp",
                "params": {"mu.0.weight": np.ones((8, Do), f4)},
                "obs_norm": norm,
                "incarnation": "0b7e" * 8,
                "done_seq": {"actor-0": 41.0, "actor-1": 38.0},
            },
        ),
        (
            "weights_with_curriculum",
            "policy_weights",  # the newest curriculum state the learner has: a fresh actor starts from it
            {
                "version": 12,
                "method": "adp",
                "params": {"mu.0.weight": np.ones((8, Do), f4)},
                "obs_norm": norm,
                "incarnation": "0b7e" * 8,
                "curriculum": {"survival/level": 0.62, "survival/falls": 3.1, "survival/steps": 25000.0},
            },
        ),
        (
            "disc_weights_with_meta",
            "disc_weights",
            {
                "version": 2,
                "params": {"net.0.weight": np.ones((4, W), f4)},
                "dataset_id": "ds-abc",
                "buffers": {"norm.mean": np.zeros(W, f8), "norm.std": np.ones(W, f4)},
                "meta": {"activation": "elu", "input_clip": 5.0, "reward_scale": 0.25},
                "incarnation": "5d2a" * 8,
            },
        ),
        ("disc_weights_query_empty", "disc_weights_query", {}),
        ("disc_weights_query_join", "disc_weights_query", {"replica_id": "reward-0"}),
        (
            "reward_request",
            "reward_request",
            {"request_id": "r1", "windows": np.zeros((5, W), f4), "actor_id": "actor-0"},
        ),
        (
            "reward_reply",
            "reward_reply",
            {
                "request_id": "r1",
                "rewards": np.zeros(5, f4),
                "d": np.ones(5, f4),
                "d_version": 2,
                "replica_id": "reward-0",
            },
        ),
        *[
            (f"error_{k}", "error", {"error": k, "field": "n", "message": "why", "request_kind": "dataset_query"})
            for k in ERROR_KINDS
        ],
        (
            "query_dynamics_windows",
            "dataset_query",
            {"what": "windows", "n": 16, "seed": 1, "command_range": np.array([[0.0, 1.0], [0.0, 0.0], [-0.5, 0.5]])},
        ),
        (
            "query_kinematic_windows",
            "dataset_query",
            {"what": "windows", "features": "kinematic", "n": 16, "command_range": np.zeros((3, 2), f4)},
        ),
        ("query_clusters", "dataset_query", {"what": "clusters"}),
        ("query_dynamics_stats", "dataset_query", {"what": "stats", "features": "dynamics"}),
        ("query_manifest", "dataset_query", {"what": "manifest"}),
        (
            "reply_clusters",
            "dataset_reply",
            {
                "what": "clusters",
                "dataset_id": "ds-abc",
                "clusters": {
                    "centres": rng.standard_normal((C, 3)),
                    "mean": rng.standard_normal((C, W)),
                    "std": np.ones((C, W), f4),
                },
            },
        ),
        (
            "reply_kinematic_windows",
            "dataset_reply",
            {
                "what": "windows",
                "dataset_id": "ds-abc",
                "features": "kinematic",
                "windows": np.zeros((4, Wk), f4),
                "commands": np.zeros((4, 3), f4),
            },
        ),
        (
            "reply_stats",
            "dataset_reply",
            {
                "what": "stats",
                "dataset_id": "ds-abc",
                "features": "dynamics",
                "stats": {"mean": np.zeros(W, f8), "std": np.ones(W, f4)},
            },
        ),
        (
            "reply_manifest",
            "dataset_reply",
            {
                "what": "manifest",
                "dataset_id": "ds-abc",
                "manifest": {"K": 2, "trajectories": [{"name": "walk", "command": [0.5, 0, 0]}]},
            },
        ),
        (
            "status_reply",
            "status",
            {"role": "actor", "id": "actor-0", "version": 9, "metrics": {"fps": 900.0}, "time": 1.7e9},
        ),
        *[(f"admin_{c}", "admin", {"command": c}) for c in ADMIN_COMMANDS],
        ("admin_scale", "admin", {"command": "scale", "args": {"role": "actor", "replicas": 2}}),
        (
            "ack_checkpoint",
            "ack",
            {
                "ok": True,
                "message": "learner-0: checkpoint done",
                "result": {"path": "runs/x/checkpoints/ckpt_000009.pt"},
            },
        ),
    ]
    return out


EXAMPLES = _examples()


@pytest.mark.parametrize(("name", "kind", "body"), EXAMPLES, ids=[e[0] for e in EXAMPLES])
def test_examples_round_trip(name: str, kind: str, body: dict[str, Any]) -> None:
    out = decode(encode(kind, body), expect=kind)
    assert out.kind == kind
    assert_same(body, out.body)


def test_examples_cover_every_field_and_choice() -> None:
    seen: dict[str, set[str]] = {}
    for _, kind, body in EXAMPLES:
        seen.setdefault(kind, set()).update(body)
        seen[kind].update(f"{k}={v}" for k, v in body.items() if isinstance(v, str))
    for kind in ALL_KINDS:
        for name, f in msgs.schema(kind).fields.items():
            assert name in seen.get(kind, set()), f"add a case with {kind}.{name} to EXAMPLES"
            for c in f.choices or ():
                assert f"{name}={c}" in seen[kind], f"add a case with {kind}.{name}={c!r} to EXAMPLES"


def test_new_optional_fields_are_validated() -> None:
    body = _chunk()
    body["timeout_critic_obs"] = np.zeros((2, 3, 7), np.float32)  # Dc = 6 from critic_obs
    assert _rejected(body).field == "timeout_critic_obs"
    body["timeout_critic_obs"] = np.full((2, 3, 6), np.nan, np.float32)
    assert _rejected(body).field == "timeout_critic_obs"
    assert _rejected({"what": "windows", "features": "joints"}, "dataset_query").field == "features"
    assert (
        _rejected(
            {"what": "clusters", "dataset_id": "d", "clusters": {"mean": np.ones(2, np.int32)}}, "dataset_reply"
        ).field
        == "clusters.mean"
    )
    assert _rejected({"command": "status", "args": {"x": 1}, "extra": 1}, "admin").field == "extra"
