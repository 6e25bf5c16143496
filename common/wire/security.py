"""Transport security: mutual TLS (one client certificate per role) and zenoh access control (who may put,
subscribe, query, serve and declare liveliness tokens on which key).

Zenoh's own mechanisms do the work; this module only writes their configuration:

- ``transport/link/tls`` with ``enable_mtls``: the router accepts only TLS links from clients whose certificate
  is signed by the deployment's CA; a client without one, or with one from another CA, is refused in the TLS
  handshake. The router's certificate is checked by name (``verify_name_on_connect``).
- ``access_control`` with ``default_permission: deny``: one subject per role, matched by the certificate's common
  name (``adp-<identity>``); each role's policy allows exactly the message types and key expressions of
  ``PERMISSIONS``. Anything not listed (including every operation of a certificate whose name is no role) is
  dropped by the router.

Credentials live in one directory: ``ca.pem`` plus ``<identity>.pem`` / ``<identity>.key`` for each identity a
host needs (``make_credentials`` writes them, atomically, keys 0600). See docs/transport.md ("Security").
"""

from __future__ import annotations

import datetime
import ipaddress
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.store.atomic import atomic_writer

CN_PREFIX = "adp-"
# Who presents a certificate. Service roles are identities of their own; the operator's tools (adp status /
# pause / scale / checkpoint, the `adp up` supervisor and its progress display) present `admin`; `monitor` is a
# read-only observer of the rollout stream (the chaos tool's tap: it can neither publish nor command anything).
SERVICE_IDENTITIES = ("dataset", "actor", "learner", "disc_trainer", "reward")
IDENTITIES = ("router", "admin", "monitor", *SERVICE_IDENTITIES)
# The client certificate a router presents when it connects to another router (a deployment with one router per
# host, e.g. services/stack/partition.py). Not in IDENTITIES and not in PERMISSIONS: only a router whose config
# names it as a peer (``access_control(peer_routers=...)``) accepts it, and there it may relay everything.
RELAY = "relay"
ADMIN_ROLES = ("stack", "cli")  # liveliness / admin-key roles the admin identity may use

# Operation -> (router-ingress messages from the holder, router-egress messages to the holder). The flows are
# from the router's point of view: a put *from* a client is ingress on its link, the copy handed to a
# subscriber is egress on the subscriber's link. The egress declarations let publishers / queriers see that a
# route exists (matching status: ``wait_for_subscribers`` / ``wait_for_queryable``).
OPERATIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "put": (("put",), ("declare_subscriber",)),
    "subscribe": (("declare_subscriber",), ("put",)),
    "query": (("query",), ("reply", "declare_queryable")),
    "serve": (("declare_queryable", "reply"), ("query",)),
    "token": (("liveliness_token",), ()),
    "watch": (("declare_liveliness_subscriber", "liveliness_query"), ("liveliness_token", "reply")),
}


def _service_common(role: str) -> list[tuple[str, tuple[str, ...]]]:
    """What every service's runtime does: serve its status / admin keys, hold its liveliness token."""
    return [
        ("serve", (f"adp/status/{role}/*", "adp/admin/all", f"adp/admin/{role}", f"adp/admin/{role}/*")),
        ("token", (f"adp/alive/{role}/*",)),
    ]


# identity -> [(operation, key expressions)]. The one table of who may do what (docs/transport.md mirrors it;
# tests/test_security.py checks the router enforces it with a hand-written matrix).
PERMISSIONS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "actor": [
        ("put", ("adp/rollout/*", "adp/windows/*")),
        ("subscribe", ("adp/policy/weights",)),
        ("query", ("adp/disc/reward", "adp/disc/reward/*", "adp/dataset/query")),
        ("watch", ("adp/alive/reward/*",)),  # the reward client spreads queries over live replicas
        *_service_common("actor"),
    ],
    "learner": [
        ("subscribe", ("adp/rollout/*",)),
        ("put", ("adp/policy/weights",)),
        ("query", ("adp/admin/disc_trainer",)),  # asks the trainer to checkpoint with it
        ("watch", ("adp/alive/actor/*",)),  # ppo.chunks_per_update = 0: one chunk per live actor
        *_service_common("learner"),
    ],
    "disc_trainer": [
        ("subscribe", ("adp/windows/*", "adp/policy/weights")),
        ("put", ("adp/disc/weights",)),
        ("serve", ("adp/disc/weights",)),  # a joining replica asks for the newest weights
        ("query", ("adp/dataset/query",)),
        *_service_common("disc_trainer"),
    ],
    "reward": [
        ("subscribe", ("adp/disc/weights",)),
        ("query", ("adp/disc/weights",)),
        ("serve", ("adp/disc/reward", "adp/disc/reward/*")),
        *_service_common("reward"),
    ],
    "dataset": [
        ("serve", ("adp/dataset/query",)),
        *_service_common("dataset"),
    ],
    "admin": [
        ("query", ("adp/admin/**", "adp/status/**")),
        ("watch", ("adp/alive/**",)),
        # the `adp up` supervisor answers `adp scale` on its own admin keys and holds the token alive/stack/stack-0
        ("serve", ("adp/admin/all", "adp/admin/stack", "adp/admin/stack/*")),
        ("token", ("adp/alive/stack/*", "adp/alive/cli/*")),
    ],
    # read-only: receives the actors' rollout chunks (a second subscriber next to the learner's, as the chaos
    # tool's tap); no put, query, serve or token, so it cannot change or command anything
    "monitor": [
        ("subscribe", ("adp/rollout/*",)),
    ],
}

# Every message type a zenoh router forwards, both flows: what a link between two routers of one deployment
# carries (each router enforces PERMISSIONS on its own clients; the link relays their traffic).
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def identity_for_role(role: str) -> str:
    """The certificate a process of this liveliness role presents (``stack`` and ``cli`` are the operator's)."""
    if role in SERVICE_IDENTITIES:
        return role
    if role in ADMIN_ROLES or role == "admin":
        return "admin"
    raise ValueError(f"role {role!r} has no identity (known: {', '.join((*SERVICE_IDENTITIES, *ADMIN_ROLES))})")


def common_name(identity: str) -> str:
    return f"{CN_PREFIX}{identity}"


# ---------------------------------------------------------------------------------------------------------------
# Zenoh configuration


def access_control(
    permissions: Mapping[str, Sequence[tuple[str, Sequence[str]]]] = PERMISSIONS, *, peer_routers: Sequence[str] = ()
) -> dict[str, Any]:
    """zenoh's ``access_control`` section: deny by default, one subject (certificate common name) and one
    policy per identity, one rule per (identity, operation, flow).

    ``peer_routers``: identities of the *other routers* of a multi-router deployment, whose links relay every
    message on ``adp/**`` both ways (``ALL_MESSAGES``). A link's identity is the certificate the other end
    presented: ``relay`` where another router connected to this one, ``router`` (a serverAuth-only certificate,
    so no client can present it) where this router connected to another. Empty (the default, one router):
    no certificate may relay."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for peer in peer_routers:
        if peer in permissions:
            raise ValueError(f"peer router identity {peer!r} is a client role of PERMISSIONS")
        subjects.append({"id": f"peer-{peer}", "cert_common_names": [common_name(peer)]})
        rid = f"peer-{peer}-relay"
        rules.append(
            {
                "id": rid,
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(ALL_MESSAGES),
                "key_exprs": ["adp/**"],
            }
        )
        policies.append({"id": f"peer-{peer}-policy", "subjects": [f"peer-{peer}"], "rules": [rid]})
    for identity, grants in permissions.items():
        subjects.append({"id": identity, "cert_common_names": [common_name(identity)]})
        rule_ids: list[str] = []
        for i, (op, keys) in enumerate(grants):
            ingress, egress = OPERATIONS[op]
            for flow, messages in (("ingress", ingress), ("egress", egress)):
                if not messages:
                    continue
                rid = f"{identity}-{i}-{op}-{flow}"
                rules.append(
                    {
                        "id": rid,
                        "permission": "allow",
                        "flows": [flow],
                        "messages": list(messages),
                        "key_exprs": list(keys),
                    }
                )
                rule_ids.append(rid)
        policies.append({"id": f"{identity}-policy", "subjects": [identity], "rules": rule_ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class Credentials:
    """Where one identity's files are: ``<dir>/ca.pem``, ``<dir>/<identity>.pem``, ``<dir>/<identity>.key``."""

    directory: Path
    identity: str

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def cert(self) -> Path:
        return self.directory / f"{self.identity}.pem"

    @property
    def key(self) -> Path:
        return self.directory / f"{self.identity}.key"

    def check(self) -> Credentials:
        """Raise ``FileNotFoundError`` naming every missing file (and how to make them)."""
        missing = [str(p) for p in (self.ca, self.cert, self.key) if not p.is_file()]
        if missing:
            raise FileNotFoundError(
                f"credentials of '{self.identity}' incomplete, missing: {', '.join(missing)} "
                "(make them with `adp certs init DIR`)"
            )
        return self


def tls_section(creds: Credentials, *, listen: bool) -> dict[str, Any]:
    """``transport/link/tls`` for a client (``listen=False``) or the router (``listen=True``)."""
    creds.check()
    if listen:
        return {
            "root_ca_certificate": str(creds.ca),
            "listen_private_key": str(creds.key),
            "listen_certificate": str(creds.cert),
            "enable_mtls": True,
        }
    return {
        "root_ca_certificate": str(creds.ca),
        "connect_private_key": str(creds.key),
        "connect_certificate": str(creds.cert),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def router_tls_section(directory: str | Path, *, relay: bool = False) -> dict[str, Any]:
    """``transport/link/tls`` of a router: it listens with ``router.pem`` and requires client certificates; with
    ``relay`` it also connects to other routers presenting ``relay.pem`` and checks their name (a router that
    accepts it must list ``relay`` in ``access_control(peer_routers=...)``)."""
    d = Path(directory)
    conf = tls_section(Credentials(d, "router"), listen=True)
    if relay:
        link = tls_section(Credentials(d, RELAY), listen=False)
        conf |= {k: v for k, v in link.items() if k.startswith("connect_") or k == "verify_name_on_connect"}
    return conf


def require_tls(endpoints: Iterable[str], what: str) -> None:
    """With credentials every endpoint must be ``tls/...``: a plain ``tcp/`` one would bypass authentication."""
    plain = [e for e in endpoints if not str(e).startswith("tls/")]
    if plain:
        raise ValueError(f"{what}: transport.credentials_dir is set, so endpoints must be tls/HOST:PORT, not {plain}")


def router_config_json5(cert_dir: str, listen: Sequence[str], *, rest_http: str | None = "127.0.0.1:8000") -> str:
    """The ``zenohd`` config of a standalone router (compose, multi-host): TLS listen endpoints with client
    certificates, the access-control rules, multicast scouting off, and (if asked) the REST plugin bound to a
    local address only: it is a local face of the router that access control does not cover."""
    require_tls(listen, "router listen endpoints")
    creds = Credentials(Path(cert_dir), "router")
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(creds.ca),
                    "listen_private_key": str(creds.key),
                    "listen_certificate": str(creds.cert),
                    "enable_mtls": True,
                }
            }
        },
        "access_control": access_control(),
    }
    if rest_http is not None:
        conf["plugins"] = {"rest": {"http_port": rest_http}}
    header = (
        "// Generated by `python -m common.wire.security` from common/wire/security.py (PERMISSIONS); "
        "do not edit by hand.\n"
        f"// Certificates are read from {cert_dir} (ca.pem, router.pem, router.key).\n"
    )
    return header + json.dumps(conf, indent=2) + "\n"


# ---------------------------------------------------------------------------------------------------------------
# Certificates (the `cryptography` package: ECDSA P-256, SHA-256)


def _write(path: Path, data: bytes, mode: int) -> None:
    with atomic_writer(path, mode=mode) as f:
        f.write(data)


def _sans(hosts: Sequence[str]) -> list[Any]:
    from cryptography import x509

    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )


def _validity(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    if days < 1:
        raise ValueError(f"days: expected >= 1, got {days}")
    now = datetime.datetime.now(datetime.UTC)
    return now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)  # 5 min: clock skew


def _issue(directory: Path, name: str, ca_cert: Any, ca_key: Any, *, cn: str, hosts: Sequence[str], days: int) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    start, end = _validity(days)
    key = ec.generate_private_key(ec.SECP256R1())
    usage = ExtendedKeyUsageOID.SERVER_AUTH if name == "router" else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if name == "router":  # clients check the router's name (verify_name_on_connect)
        builder = builder.add_extension(x509.SubjectAlternativeName(_sans(hosts)), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    _write(directory / f"{name}.key", _pem_key(key), 0o600)
    _write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)


def make_credentials(
    directory: str | Path,
    *,
    identities: Sequence[str] = IDENTITIES,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = 365,
    write_ca_key: bool = True,
) -> Path:
    """A fresh CA and one certificate per identity in ``directory`` (created 0700). ``hosts`` (names or IP
    addresses clients use to reach the router) go into the router certificate's subjectAltName. Private keys
    are written 0600; the CA key only if ``write_ca_key`` (keep it offline: no process needs it at run time,
    only ``issue_certificate`` for a later certificate)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    unknown = [i for i in identities if i not in (*IDENTITIES, RELAY)]
    if unknown:
        raise ValueError(f"unknown identities {unknown} (known: {', '.join((*IDENTITIES, RELAY))})")
    start, end = _validity(days)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{CN_PREFIX}ca")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    for identity in identities:
        _issue(out, identity, ca, ca_key, cn=common_name(identity), hosts=hosts, days=days)
    if write_ca_key:
        _write(out / "ca.key", _pem_key(ca_key), 0o600)
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM), 0o644)  # last: its presence = complete
    return out


def issue_certificate(
    directory: str | Path,
    name: str,
    *,
    cn: str | None = None,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = 365,
) -> Credentials:
    """One more certificate ``<name>.pem`` / ``.key`` signed by the CA in ``directory`` (needs its ``ca.key``):
    a replacement, a router certificate for other host names, or (tests) a name that is no role."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    d = Path(directory)
    ca_cert = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), password=None)
    _issue(d, name, ca_cert, ca_key, cn=cn or common_name(name), hosts=hosts, days=days)
    return Credentials(d, name)


def main() -> None:
    """Regenerate deploy/zenoh/router.json5 (the compose router's config) from PERMISSIONS."""
    root = Path(__file__).resolve().parents[2]  # common/wire/security.py -> the repository root
    path = root / "deploy" / "zenoh" / "router.json5"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(path) as f:
        f.write(router_config_json5(COMPOSE_CERT_DIR, COMPOSE_LISTEN).encode())
    print(path)


COMPOSE_CERT_DIR = "/run/secrets"  # where compose mounts the secrets of a service
COMPOSE_LISTEN = ("tls/0.0.0.0:7447",)

if __name__ == "__main__":  # pragma: no cover
    main()
