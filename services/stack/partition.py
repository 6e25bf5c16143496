"""Multi-host partition (issue 12, item 9); ``scripts/partition.sh`` and ``tests/test_partition.py`` drive it.

Two network namespaces joined by a veth pair stand in for two hosts, each with its own zenoh router (router B
connects to router A across the veth): host A runs the dataset, the discriminator trainer and the learner; host
B the actors and a reward replica. Once training runs, the veth is set down for ``cut_s`` seconds and up again.
Training must continue with no process restarted. The figures: chunks the actors sent, chunks lost (sent, never
received by the learner: exact after the actors are paused and the run has quiesced), dropped by reason at the
learner from the cut onwards, and chunks accepted after the link came back (resumed).

Needs root (CAP_NET_ADMIN, ``ip netns``). The orchestrator stays in the root namespace and talks to each side
through a probe process inside that namespace (JSON lines over its stdin / stdout).

Secured like a real deployment: one CA and certificate set in ``<work>/credentials`` (``make_credentials``), every
link is mutual TLS and both routers enforce ``common.wire.security.PERMISSIONS`` on their clients. Each router listens
with ``router.pem``; router B connects to router A presenting ``relay.pem`` (a client certificate), and the link
between them may relay every message on ``adp/**`` (``access_control(peer_routers=...)``: A accepts ``relay`` as a
peer router, B accepts A's ``router`` certificate). Services present their role's certificate, the probes
``admin``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from common.config import load_config, to_toml
from common.store.atomic import atomic_write_text
from common.wire.security import IDENTITIES, RELAY, make_credentials
from services.stack.chaos import learner_balance, log
from services.stack.presets import SMALL_TRAINING

SUBNET = "10.201.7"
PORT = 7447


def netns_available() -> str:
    """'' when network namespaces can be made here, else the reason they cannot."""
    if os.geteuid() != 0:
        return "needs root (CAP_NET_ADMIN) for ip netns"
    name = f"adp-probe-{os.getpid()}"
    try:
        r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        return "the ip command (iproute2) is not installed"
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)
    return ""


def sh(*argv: str) -> None:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip()}")


class Hosts:
    """Namespaces A and B with veth a <-> b, addresses SUBNET.1 / SUBNET.2, loopback up in both."""

    def __init__(self) -> None:
        tag = str(os.getpid())
        self.a, self.b = f"adp-a-{tag}", f"adp-b-{tag}"
        self.veth_a, self.veth_b = f"adpa{tag}"[:15], f"adpb{tag}"[:15]
        self.addr_a, self.addr_b = f"{SUBNET}.1", f"{SUBNET}.2"

    def up(self) -> Hosts:
        sh("ip", "netns", "add", self.a)
        sh("ip", "netns", "add", self.b)
        sh("ip", "link", "add", self.veth_a, "type", "veth", "peer", "name", self.veth_b)
        sh("ip", "link", "set", self.veth_a, "netns", self.a)
        sh("ip", "link", "set", self.veth_b, "netns", self.b)
        for ns, dev, addr in ((self.a, self.veth_a, self.addr_a), (self.b, self.veth_b, self.addr_b)):
            sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            sh("ip", "-n", ns, "link", "set", dev, "up")
        return self

    def cut(self) -> None:
        sh("ip", "-n", self.a, "link", "set", self.veth_a, "down")

    def restore(self) -> None:
        sh("ip", "-n", self.a, "link", "set", self.veth_a, "up")

    def down(self) -> None:
        for ns in (self.a, self.b):  # deleting a namespace deletes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


class Probe:
    """A process inside one namespace with a client session to that side's router; answers JSON requests."""

    def __init__(self, ns: str, endpoint: str, config: Path, log_file: IO[bytes]) -> None:
        self.proc = subprocess.Popen(
            [
                "ip",
                "netns",
                "exec",
                ns,
                sys.executable,
                "-m",
                "services.stack.partition",
                "probe",
                "--connect",
                endpoint,
                "--config",
                str(config),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log_file,
            text=True,
        )
        self._lock = threading.Lock()

    def ask(self, **request: Any) -> Any:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        with self._lock:
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"probe exited ({self.proc.poll()})")
        reply = json.loads(line)
        if "error" in reply:
            raise RuntimeError(f"probe: {reply['error']}")
        return reply["result"]

    def statuses(self, role: str | None = None) -> dict[str, dict[str, Any]]:
        return dict(self.ask(op="status", role=role))

    def close(self) -> None:
        if self.proc.poll() is None and self.proc.stdin is not None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def _probe_main(connect: str, config: Path) -> int:
    """The probe: one request per stdin line, one JSON reply per stdout line, until stdin closes. It presents the
    ``admin`` certificate of the run's credentials (``transport.credentials_dir`` of ``config``)."""
    from common.wire import transport as tp

    cfg = load_config(config, [f'transport.connect=["{connect}"]'])
    session = None
    for _ in range(600):
        try:
            session = tp.open_session(cfg.transport, mode="client", connect=[connect], identity="admin")
            break
        except tp.TransportError:
            time.sleep(0.1)  # the router of this side is starting
    if session is None:
        return 3
    for line in sys.stdin:
        req = json.loads(line)
        try:
            if req["op"] == "status":
                replies = tp.query_all(
                    session, tp.admin_key(req.get("role")), "admin", {"command": "status"}, timeout=3.0, expect="status"
                )
                result: Any = {
                    m.body["id"]: {"role": m.body["role"], "version": m.body["version"], "metrics": m.body["metrics"]}
                    for m in replies
                }
            elif req["op"] == "admin":
                acks = tp.query_all(
                    session,
                    tp.admin_key(req["role"]),
                    "admin",
                    {"command": req["command"], "args": {}},
                    timeout=10.0,
                    expect="ack",
                )
                result = len(acks)
            else:
                raise ValueError(f"unknown op {req['op']!r}")
            out = {"result": result}
        except Exception as e:  # reported to the orchestrator, the probe keeps serving
            out = {"error": f"{type(e).__name__}: {e}"}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
    session.close()
    return 0


def _router_main(listen: list[str], connect: list[str], credentials: Path, peers: list[str]) -> int:
    """A standalone zenoh router (what each host of a deployment runs), until SIGTERM: tls/ endpoints only,
    client certificates of the CA in ``credentials`` required, ``PERMISSIONS`` enforced on its clients; links to
    and from the routers named in ``peers`` relay everything. Connecting to another router, it presents
    ``relay.pem``."""
    import zenoh

    from common.wire import transport as tp
    from common.wire.security import access_control, require_tls, router_tls_section

    require_tls([*listen, *connect], "partition router endpoints")
    conf = tp.zenoh_config(
        "router",
        listen=listen,
        connect=connect,
        tls=router_tls_section(credentials, relay=bool(connect)),
        access_control=access_control(peer_routers=peers),
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(conf)
    stop.wait()
    session.close()
    return 0


@dataclass
class PartitionFigures:
    cut_s: float
    sent: int = 0
    lost: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    resumed: int = 0
    accepted_during_cut: int = 0
    version_at_cut: int = 0
    version_at_restore: int = 0
    version_end: int = 0
    resume_after_s: float = 0.0
    restarted: list[str] = field(default_factory=list)
    learner: dict[str, int] = field(default_factory=dict)

    def problems(self) -> list[str]:
        out = []
        if self.restarted:
            out.append(f"processes ended or restarted: {self.restarted}")
        if self.version_end <= self.version_at_restore:
            out.append(
                f"training did not continue after the link came back ({self.version_at_restore} -> {self.version_end})"
            )
        if self.resumed <= 0:
            out.append("no chunk accepted after the link came back")
        for k in ("unbalanced_inbox", "unbalanced_received", "unbalanced_accepted"):
            if self.learner.get(k):
                out.append(f"learner {k} = {self.learner[k]}")
        if self.lost < 0:
            out.append(f"the learner received {-self.lost} more chunks than the actors sent")
        return out


DROP_KEYS = (
    "dropped_stale_at_arrival",
    "dropped_incarnation",
    "dropped_expired",
    "dropped_queue_full",
    "dropped_nonfinite",
    "dropped_failed_update",
    "rejected",
    "inbox_dropped_full",
    "inbox_undecodable",
)


def run_partition(
    data_dir: Path, work: Path, *, cut_s: float = 10.0, actors: int = 2, sets: Sequence[str] = ()
) -> PartitionFigures:
    """Set the hosts up, train, cut the link for ``cut_s`` s, restore it, measure (module docstring)."""
    work.mkdir(parents=True, exist_ok=True)
    hosts = Hosts()
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: list[IO[bytes]] = []
    probes: list[Probe] = []
    fig = PartitionFigures(cut_s=cut_s)
    local = f"tls/127.0.0.1:{PORT}"
    # one CA for both hosts; the router certificate names every address clients and router B use for a router
    creds = make_credentials(
        work / "credentials",
        identities=(*IDENTITIES, RELAY),
        hosts=("localhost", "127.0.0.1", hosts.addr_a),
        days=2,
        write_ca_key=False,
    )
    cfg = load_config(
        None,
        [
            *SMALL_TRAINING,
            f'transport.connect=["{local}"]',
            f'transport.credentials_dir="{creds}"',
            "run.total_steps=1000000000",
            "ppo.checkpoint_every=0",
            *sets,
        ],
    )
    config = work / "config.toml"
    atomic_write_text(config, to_toml(cfg))

    def start(name: str, ns: str, argv: list[str]) -> None:
        f = open(work / f"{name}.log", "ab")  # noqa: SIM115 - closed at the end
        logs.append(f)
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        procs[name] = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, *argv], stdout=f, stderr=subprocess.STDOUT, env=env
        )

    def serve(name: str, ns: str, *args: str) -> None:
        start(
            name,
            ns,
            [
                "-m",
                "cli.main",
                "serve",
                *args,
                "--connect",
                local,
                "--id",
                name,
                "--config",
                str(config),
                "--metrics-port",
                "0",
            ],
        )

    try:
        hosts.up()
        log(f"namespaces {hosts.a} ({hosts.addr_a}) and {hosts.b} ({hosts.addr_b}) joined by a veth pair")
        router = ["-m", "services.stack.partition", "router", "--credentials", str(creds)]
        # A accepts B's relay certificate as a peer router; B, which connects, sees A's router certificate
        start(
            "router-a", hosts.a, [*router, "--listen", local, "--listen", f"tls/{hosts.addr_a}:{PORT}", "--peer", RELAY]
        )
        start(
            "router-b",
            hosts.b,
            [*router, "--listen", local, "--connect", f"tls/{hosts.addr_a}:{PORT}", "--peer", "router"],
        )
        probe_log = open(work / "probes.log", "ab")  # noqa: SIM115
        logs.append(probe_log)
        pa, pb = Probe(hosts.a, local, config, probe_log), Probe(hosts.b, local, config, probe_log)
        probes += [pa, pb]
        pa.statuses(), pb.statuses()  # each probe answers once its session to its side's router is open
        serve("dataset-0", hosts.a, "dataset", "--data-dir", str(data_dir), "--quick")
        serve("disc-trainer-0", hosts.a, "discriminator", "--role", "trainer", "--checkpoint-dir", str(work / "disc"))
        serve("learner-0", hosts.a, "learner", "--run-dir", str(work / "run"))
        serve("reward-0", hosts.b, "discriminator", "--role", "reward")
        for i in range(actors):
            serve(f"actor-{i}", hosts.b, "actor")

        def learner() -> dict[str, Any]:
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited ({p.returncode}); see {work / (name + '.log')}")
            return pa.statuses("learner").get("learner-0") or {"version": -1, "metrics": {}}

        def wait_version(v: int, timeout: float) -> bool:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if learner()["version"] >= v:
                    return True
                time.sleep(0.25)
            return False

        if not wait_version(3, 600.0):
            raise TimeoutError("training never started across the two routers")
        at_cut = learner()
        fig.version_at_cut = int(at_cut["version"])
        log(f"training across the link (learner version {fig.version_at_cut}); cutting it for {cut_s:.0f} s")
        hosts.cut()
        time.sleep(cut_s)  # the length of the partition itself: the experiment, not a wait for an event
        at_restore = learner()
        hosts.restore()
        t_restore = time.monotonic()
        fig.version_at_restore = int(at_restore["version"])
        fig.accepted_during_cut = int(
            at_restore["metrics"].get("chunks_accepted_total", 0) - at_cut["metrics"].get("chunks_accepted_total", 0)
        )
        log(f"link restored (learner version {fig.version_at_restore}); waiting for training to go on")
        if not wait_version(fig.version_at_restore + 3, 180.0):
            raise TimeoutError("training did not continue after the link came back")
        fig.resume_after_s = time.monotonic() - t_restore

        def paused() -> bool:
            try:
                pb.ask(op="admin", role="actor", command="pause")
            except RuntimeError:
                return False
            st = pb.statuses("actor")
            return len(st) == actors and all(s["metrics"].get("paused") == 1.0 for s in st.values())

        deadline = time.monotonic() + 120.0
        while not paused():
            if time.monotonic() > deadline:
                raise TimeoutError("the actors could not be paused")
            time.sleep(0.5)
        last: Any = None
        deadline = time.monotonic() + 120.0
        while True:  # quiesce: the actors' sent counters and the learner's counters alike in two polls
            st_b, end = pb.statuses("actor"), learner()
            now = (
                sorted((k, v["metrics"].get("chunks_sent_total")) for k, v in st_b.items()),
                sorted((k, v) for k, v in end["metrics"].items() if k.startswith(("chunks_", "inbox_"))),
            )
            if now == last and end["metrics"].get("inbox_queue_len") == 0:
                break
            if time.monotonic() > deadline:
                raise TimeoutError("the run did not quiesce")
            last = now
            time.sleep(1.5)
        fig.version_end = int(end["version"])
        fig.sent = int(sum(v["metrics"].get("chunks_sent_total", 0) for v in st_b.values()))
        fig.learner = b = learner_balance(end["metrics"])
        fig.lost = fig.sent - b["inbox_total"]
        before = learner_balance(at_cut["metrics"])
        fig.dropped = {k: b[k] - before[k] for k in DROP_KEYS}
        fig.resumed = int(
            end["metrics"].get("chunks_accepted_total", 0) - at_restore["metrics"].get("chunks_accepted_total", 0)
        )
        # no process restarted: every one we started still runs, and each service has been up since before the cut
        fig.restarted = [n for n, p in procs.items() if p.poll() is not None]
        ups = {**pa.statuses(), **pb.statuses()}
        elapsed = time.monotonic() - t_restore + cut_s
        fig.restarted += [sid for sid, s in ups.items() if s["metrics"].get("uptime_seconds", 0) < elapsed]
        pb.ask(op="admin", role="actor", command="resume")
    finally:
        for probe in probes:
            probe.close()
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # ip netns exec execs the command: the signal reaches it
        for name, proc in procs.items():
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                log(f"{name} did not stop: killing it")
                proc.kill()
                proc.wait()
        for f in logs:
            f.close()
        hosts.down()
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Two-host partition test of ADP (docs/operations.md, Partition).")
    sub = p.add_subparsers(dest="cmd")
    r = sub.add_parser("router", help="(internal) a standalone zenoh router")
    r.add_argument("--listen", action="append", default=[])
    r.add_argument("--connect", action="append", default=[])
    r.add_argument("--credentials", type=Path, required=True, help="ca.pem, router.pem/.key, relay.pem/.key")
    r.add_argument("--peer", action="append", default=[], help="identity of a peer router's link (relay, router)")
    q = sub.add_parser("probe", help="(internal) JSON-lines status / admin client")
    q.add_argument("--connect", required=True)
    q.add_argument("--config", type=Path, required=True, help="config.toml naming the credentials")
    p.add_argument("--cut", type=float, default=10.0, help="seconds the link stays down")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--data-dir", type=Path, default=Path("datasets"))
    p.add_argument("--work", type=Path, default=Path("runs/partition"))
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    a = p.parse_args(argv)
    if a.cmd == "router":
        return _router_main(a.listen, a.connect, a.credentials, a.peer)
    if a.cmd == "probe":
        return _probe_main(a.connect, a.config)
    if why := netns_available():
        print(f"partition: skipped: {why}")
        return 77  # the automake / meson "skipped" code
    fig = run_partition(a.data_dir.resolve(), a.work.resolve(), cut_s=a.cut, actors=a.actors, sets=a.sets)
    problems = fig.problems()
    d = fig.dropped
    print(
        f"\n== partition: link down {fig.cut_s:.0f} s; learner version {fig.version_at_cut} at the cut, "
        f"{fig.version_at_restore} at the restore, {fig.version_end} at the end (training went on "
        f"{fig.resume_after_s:.1f} s after the restore)"
    )
    print(
        f"   chunks sent {fig.sent}, lost {fig.lost} (sent, never received), accepted during the cut "
        f"{fig.accepted_during_cut}, resumed {fig.resumed} (accepted after the restore)"
    )
    print("   dropped from the cut on: " + ", ".join(f"{k} {v}" for k, v in d.items()))
    print(f"   processes restarted: {fig.restarted or 'none'}")
    if a.json is not None:
        atomic_write_text(a.json, json.dumps({**asdict(fig), "problems": problems}, indent=2))
    for pr in problems:
        print(f"PROBLEM: {pr}")
    print("partition: OK" if not problems else f"partition: {len(problems)} problem(s)")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
