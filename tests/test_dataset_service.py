"""Dataset service over a real embedded zenoh router: windows, stats, manifest, and error replies that name the
problem while the service keeps serving."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.config import Config, load_config
from common.reference.dataset import DatasetError, ReferenceDataset
from common.wire.codec import WireError
from common.wire.messages import decode, encode
from common.wire.transport import (
    DATASET_QUERY,
    EmbeddedRouter,
    RemoteError,
    list_alive,
    loopback_endpoint,
    open_session,
    query_msg,
    wait_for_queryable,
    wait_until,
)
from services.dataset import service
from services.dataset.core import DatasetServiceCore
from services.runtime import ServiceRuntime


@pytest.fixture()
def router_cfg() -> Iterator[Config]:
    ep = loopback_endpoint()
    with EmbeddedRouter(ep):
        yield load_config(
            None, [f'transport.connect=["{ep}"]', "dataset.max_batch=1000", "discriminator.reference_chunk=1000"]
        )  # a trainer's chunk fits max_batch


def test_core_rejects_bad_requests_naming_the_field(quick_dataset: Path) -> None:
    core = DatasetServiceCore(ReferenceDataset(quick_dataset), max_batch=100)
    with pytest.raises(WireError, match="n: 101 is outside"):
        core.handle({"what": "windows", "n": 101})
    with pytest.raises(WireError, match="n: required"):
        core.handle({"what": "windows"})
    with pytest.raises(WireError, match="command_range: lo > hi"):
        core.handle({"what": "windows", "n": 3, "command_range": np.array([[1, 0], [0, 0], [0, 0]], float)})
    kind, body = core.handle({"what": "windows", "n": 5, "seed": 1})
    assert kind == "dataset_reply" and body["windows"].shape == (5, 176) and body["windows"].dtype == np.float32
    encode(kind, body)  # the reply is a valid dataset_reply


def test_service_round_trip_and_error_replies(router_cfg: Config, quick_dataset: Path) -> None:
    ds = ReferenceDataset(quick_dataset)
    rt = ServiceRuntime(router_cfg, role="dataset", instance_id="dataset-t")
    th = threading.Thread(target=service.run, args=(router_cfg, rt), kwargs={"dataset": ds}, daemon=True)
    th.start()
    client = open_session(router_cfg.transport)
    try:
        assert wait_until(lambda: ("dataset", "dataset-t") in list_alive(client, timeout=1.0), 20.0)
        assert wait_for_queryable(client, DATASET_QUERY, 20.0)

        def ask(body: dict) -> dict:
            msg = query_msg(client, DATASET_QUERY, "dataset_query", body, timeout=20.0, expect="dataset_reply")
            return dict(msg.body)

        man = ask({"what": "manifest"})
        assert man["dataset_id"] == ds.id and man["manifest"]["id"] == ds.id and man["manifest"]["K"] == 8
        assert man["manifest"]["layout"]["e"] == [19, 22]
        st = ask({"what": "stats"})
        np.testing.assert_array_equal(st["stats"]["std"], ds.stats.std)
        rep = ask({"what": "windows", "n": 64, "seed": 3})
        assert rep["windows"].shape == (64, 176) and rep["commands"].shape == (64, 3)
        # every served window is a row of the stored reference set
        stored = {w.tobytes() for w in ds.windows}
        assert all(w.tobytes() in stored for w in rep["windows"])
        # command range: only the running trajectory has v_x in [1, 3]
        rng = np.array([[1.0, 3.0], [-1.0, 1.0], [-1.0, 1.0]])
        rep = ask({"what": "windows", "n": 32, "command_range": rng})
        assert (rep["commands"][:, 0] >= 1.0).all()
        # errors: over the limit, empty range, unknown field -> bad_request naming it; service keeps serving
        with pytest.raises(RemoteError) as e:
            ask({"what": "windows", "n": 1001})
        assert "n" in str(e.value) and "1000" in str(e.value)
        with pytest.raises(RemoteError, match="holds no reference windows"):
            ask({"what": "windows", "n": 4, "command_range": np.array([[5.0, 6.0], [0, 0], [0, 0]])})
        # an unknown field, forged past the client's own validation: the server's error reply names it
        forged = encode("dataset_query", {"what": "windows", "n": 4, "nonsense": 1}, validate_body=False)
        replies = list(client.get(DATASET_QUERY, payload=forged, timeout=20.0))
        assert replies and replies[0].ok is not None
        err = decode(replies[0].ok.payload.to_bytes(), expect="error")
        assert err.body["error"] == "bad_request" and err.body["field"] == "nonsense"
        assert ask({"what": "windows", "n": 2})["windows"].shape == (2, 176)
        assert rt.metrics()["queries_bad_requests_total"] >= 2
    finally:
        rt.stop.set()
        th.join(timeout=10)
        client.close()
        rt.close()


def test_load_or_build_uses_the_cached_dataset(quick_dataset: Path, tmp_path: Path) -> None:
    (tmp_path / "quick").mkdir()
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        (tmp_path / "quick" / f).write_bytes((quick_dataset / f).read_bytes())
    ds = service.load_or_build(load_config(), tmp_path, quick=True)
    assert ds.id == ReferenceDataset(quick_dataset).id
    # another knot spacing is another build: its own cache directory, and the 0.02 s dataset copied there by
    # hand is refused by name, not served (same K, other time)
    fast = load_config(None, ["robot.control_dt=0.01", "dataset.dt=0.01"])
    other = service.dataset_path(fast, tmp_path, quick=True)
    assert other != tmp_path / "quick"
    other.mkdir()
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        (other / f).write_bytes((quick_dataset / f).read_bytes())
    with pytest.raises(ValueError, match=r"other values of dt than the config's"):
        service.load_or_build(fast, tmp_path, quick=True, build=False)
    # a manifest that is JSON but no object: the dataset's own clear error, not an AttributeError from the
    # format check in front of it
    (other / "manifest.json").write_text("[1, 2]")
    with pytest.raises(DatasetError):
        service.load_or_build(fast, tmp_path, quick=True, build=False)


def test_serve_dataset_on_a_corrupt_cached_dataset_exits_with_one_clear_line(
    quick_dataset: Path, tmp_path: Path
) -> None:
    """``adp serve dataset`` over a real router, its cached dataset's windows.npz cut in half: a non-zero exit and
    one message naming the file and the rebuild command, no traceback."""
    import subprocess
    import sys

    d = tmp_path / "quick"
    d.mkdir()
    for f in ("trajectories.npz", "windows.npz", "manifest.json"):
        (d / f).write_bytes((quick_dataset / f).read_bytes())
    data = (d / "windows.npz").read_bytes()
    (d / "windows.npz").write_bytes(data[: len(data) // 2])
    root = Path(__file__).resolve().parents[1]
    with EmbeddedRouter() as router:
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "cli.main",
                "serve",
                "dataset",
                "--quick",
                "--data-dir",
                str(tmp_path),
                "--connect",
                router.endpoint,
            ],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=root,
        )
    out = res.stdout + res.stderr
    assert res.returncode != 0, out
    assert str(d / "windows.npz") in out and f"adp dataset build --out {d}" in out, out
    assert "Traceback" not in out, out


@pytest.mark.parametrize("damage", ["truncated_npz", "empty_npz", "meta_not_an_object", "meta_without_hash"])
def test_a_corrupt_kinematic_sidecar_is_rebuilt_not_fatal(tmp_path: Path, damage: str) -> None:
    """The kinematic sidecar is a derived cache: one cut short on disk (a copy interrupted, a full disk), or with a
    mangled meta file, is a ValueError naming the file, so ``KinematicSidecar.start`` (the dataset service's start
    under AMP, through ``prepare``) rebuilds it, as it does a stale one, instead of the service dying on a
    BadZipFile / EOFError / KeyError."""
    import io
    import json

    from common.reference.kinematic_windows import (
        FORMAT,
        FORMAT_VERSION,
        META_FILE,
        WINDOWS_FILE,
        load_kinematic_windows,
    )
    from services.dataset.core import KinematicSidecar

    (tmp_path / "manifest.json").write_text(json.dumps({"id": "0123456789abcdef"}))
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "dataset_id": "0123456789abcdef", "K": 2}
    meta |= {"kin_dim": 76, "ik": {}, "robot": {}, "hash": "0" * 16}
    if damage == "meta_without_hash":
        del meta["hash"]
    buf = io.BytesIO()
    np.savez(buf, windows=np.zeros((64, 152), np.float32), command=np.zeros((64, 3), np.float32))
    npz = buf.getvalue()
    if damage == "truncated_npz":
        npz = npz[: len(npz) // 2]
    elif damage == "empty_npz":
        npz = b""
    (tmp_path / WINDOWS_FILE).write_bytes(npz)
    (tmp_path / META_FILE).write_text("[1, 2]" if damage == "meta_not_an_object" else json.dumps(meta))

    with pytest.raises(ValueError) as e:
        load_kinematic_windows(tmp_path)
    assert str(tmp_path / (META_FILE if damage.startswith("meta") else WINDOWS_FILE)) in str(e.value)

    rebuilt = threading.Event()
    sidecar = KinematicSidecar(tmp_path, build=lambda _d, _k: rebuilt.set())
    sidecar.start()  # must not raise: the build runs in the background
    assert rebuilt.wait(30.0)
