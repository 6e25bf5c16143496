"""compose.yaml, Prometheus and Grafana provisioning, validated with real parsers (no Docker engine runs here).

Compose interpolates ``${VAR:-default}`` before it validates; ``interpolate`` does the same so that the
compose-spec parser sees what Docker would.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import pytest
import typer
import yaml
from compose_spec import PyOptions

from cli.main import app
from common.config import load_config

ROOT = Path(__file__).resolve().parents[1]
ADP_SERVICES = ("dataset", "discriminator-trainer", "discriminator", "learner", "actor")
# compose service -> the identity (certificate) it presents
IDENTITY = {
    "dataset": "dataset",
    "discriminator-trainer": "disc_trainer",
    "discriminator": "reward",
    "learner": "learner",
    "actor": "actor",
    "router": "router",
}
# the variables compose requires (credentials from `adp certs init`, the Grafana admin password)
REQUIRED = {"ADP_CREDENTIALS": "/srv/adp/credentials", "GRAFANA_ADMIN_PASSWORD": "s3cret"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:-|:\?)([^}]*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    def sub(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        value = env.get(name)
        if op == ":?" and not value:
            raise ValueError(f"required variable {name}: {arg}")
        return value if value else (arg or "")

    return _VAR.sub(sub, text)


def _overlay(base: Any, extra: Any) -> Any:
    """Compose's merge of an override file: maps merge, sequences (ports, networks) add up."""
    if isinstance(base, dict) and isinstance(extra, dict):
        return {k: _overlay(base[k], v) if k in base else v for k, v in extra.items()} | {
            k: v for k, v in base.items() if k not in extra
        }
    if isinstance(base, list) and isinstance(extra, list):
        return base + [x for x in extra if x not in base]
    return extra


def load_compose(env: dict[str, str] | None = None, overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """compose.yaml (plus override files, as ``docker compose -f compose.yaml -f X``), interpolated and validated."""
    full_env = {**REQUIRED, **(env or {})}
    text = interpolate((ROOT / "compose.yaml").read_text(), full_env)
    if overrides:
        doc = yaml.safe_load(text)
        for name in overrides:
            doc = _overlay(doc, yaml.safe_load(interpolate((ROOT / name).read_text(), full_env)))
        text = yaml.safe_dump(doc, sort_keys=False)
    compose = PyOptions(apply_merge=True).from_yaml(text)
    compose.validate()
    compose.to_spec()  # the full Compose Specification model (pydantic) accepts it too
    return compose.to_dict()


def cli_commands(group: Any, prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """Every command path of the typer app (typer ships its own click, so groups are found by duck typing)."""
    out: set[tuple[str, ...]] = set()
    for name, cmd in group.commands.items():
        out.add((*prefix, name))
        if hasattr(cmd, "commands"):
            out |= cli_commands(cmd, (*prefix, name))
    return out


def test_compose_file_is_valid_compose_spec() -> None:
    spec = load_compose()
    assert set(spec["services"]) >= {"router", *ADP_SERVICES, "prometheus", "grafana"}


def test_every_service_command_exists_in_the_cli() -> None:
    group: Any = typer.main.get_command(app)
    commands = cli_commands(group)
    spec = load_compose()
    for name in ADP_SERVICES:
        argv = spec["services"][name]["command"]
        path = tuple(a for a in argv if not a.startswith("-"))[:2]
        assert path in commands, f"compose service {name}: `adp {' '.join(path)}` is not a CLI command"
        sub = group.commands[path[0]]
        options = {o for p in sub.commands[path[1]].params for o in getattr(p, "opts", [])}
        for a in argv:
            if a.startswith("--"):
                assert a in options, f"compose service {name}: option {a} unknown to `adp {' '.join(path)}`"


def test_health_dependencies_volumes_and_scaling() -> None:
    spec = load_compose({"ACTOR_REPLICAS": "8", "DISC_REPLICAS": "3"})
    services = spec["services"]
    for name, svc in services.items():
        assert "healthcheck" in svc, f"{name} has no healthcheck"
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert dep in services
            assert cond["condition"] == "service_healthy", f"{name} -> {dep} does not wait for health"
    assert services["actor"]["deploy"]["replicas"] == 8
    assert services["discriminator"]["deploy"]["replicas"] == 3
    assert load_compose()["services"]["actor"]["deploy"]["replicas"] == 2  # the default
    assert "learner" in services["actor"]["depends_on"]
    mounts = " ".join(str(v) for n in ("dataset", "learner") for v in services[n]["volumes"])
    assert "/data/datasets" in mounts and "/data/runs" in mounts
    router_cmd = services["router"]["command"]
    assert router_cmd == ["-c", "/etc/zenoh/router.json5"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    for name in ADP_SERVICES:
        cmd = services[name]["command"]
        assert cmd[cmd.index("--connect") + 1] == "tls/router:7447", f"{name} does not use the explicit endpoint"


def _volume_targets(svc: dict[str, Any]) -> list[str]:
    """Container paths of a service's named-volume / bind mounts (short ``src:dst[:ro]`` or long syntax)."""
    out = []
    for v in svc.get("volumes") or []:
        out.append(v["target"] if isinstance(v, dict) else str(v).split(":")[1])
    return out


def _seconds(duration: Any) -> float:
    """A compose duration ('1s', '1m30s', '500ms' or a number of seconds) in seconds."""
    if isinstance(duration, int | float):
        return float(duration)
    units = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    parts = re.findall(r"([0-9.]+)(h|ms|us|m|s)", str(duration))
    assert parts and "".join(n + u for n, u in parts) == str(duration), f"not a compose duration: {duration!r}"
    return sum(float(n) * units[u] for n, u in parts)


def test_restart_policies_match_adp_up() -> None:
    services = load_compose()["services"]
    learner = services["learner"]
    cmd = learner["command"]
    assert "--resume" in cmd, "a restarted learner would start again from version 0"
    run_dir = cmd[cmd.index("--run-dir") + 1]
    assert any(run_dir.startswith(t.rstrip("/") + "/") for t in _volume_targets(learner)), "run dir not on a volume"
    # as under `adp up` (services/stack/supervisor.py): a dead learner ends the run, it is not restarted
    assert learner["restart"] == "no"
    # crashed actors and reward replicas come back a bounded number of times (stack.max_restarts)
    from common.config import StackConfig

    sc = StackConfig()
    for name in ("discriminator", "actor"):
        assert services[name]["restart"] == "on-failure", name
        policy = services[name]["deploy"]["restart_policy"]
        assert policy["condition"] == "on-failure", name
        assert policy["max_attempts"] == sc.max_restarts, name
        assert _seconds(policy["delay"]) == sc.restart_backoff_s, name
        assert _seconds(policy["window"]) == sc.restart_reset_s, name
    # the router, the dataset and the trainer have no notion of "done": they come back after a daemon restart
    for name in ("router", "dataset", "discriminator-trainer"):
        assert services[name]["restart"] == "unless-stopped", name


def test_trainer_checkpoints_into_the_learners_run_dir_on_a_shared_volume() -> None:
    services = load_compose()["services"]
    trainer, learner = services["discriminator-trainer"], services["learner"]
    cmd = trainer["command"]
    assert "--checkpoint-dir" in cmd
    ckpt = cmd[cmd.index("--checkpoint-dir") + 1]
    # the learner asks the trainer to save into <run-dir>/disc and keeps that path in its checkpoint
    lcmd = learner["command"]
    assert ckpt == lcmd[lcmd.index("--run-dir") + 1].rstrip("/") + "/disc"
    targets = [t for t in _volume_targets(trainer) if ckpt.startswith(t.rstrip("/") + "/")]
    assert targets, f"discriminator-trainer: {ckpt} is not under a mounted volume"

    def source(svc: dict[str, Any], target: str) -> str:
        for v in svc["volumes"]:
            if isinstance(v, dict) and v["target"] == target:
                return str(v["source"])
            if isinstance(v, str) and v.split(":")[1] == target:
                return v.split(":")[0]
        raise AssertionError(target)

    assert source(trainer, targets[0]) == source(learner, targets[0]) == "runs"  # one named volume, both see it
    assert "runs" in load_compose()["volumes"]


def test_required_variable_syntax_is_enforced() -> None:
    with pytest.raises(ValueError, match="NEEDED"):
        interpolate("x: ${NEEDED:?set it}", {})
    assert interpolate("x: ${A:-1} ${B}", {"B": "2"}) == "x: 1 2"


def test_prometheus_discovers_every_replica_by_dns() -> None:
    prom = yaml.safe_load((ROOT / "deploy/prometheus/prometheus.yml").read_text())
    names: set[str] = set()
    for job in prom["scrape_configs"]:
        assert "static_configs" not in job, f"{job['job_name']} uses a static target"
        for sd in job["dns_sd_configs"]:
            assert sd["type"] == "A" and sd["port"] == 9100
            names |= set(sd["names"])
    assert names >= set(ADP_SERVICES)


def test_grafana_provisioning_and_dashboard() -> None:
    ds = yaml.safe_load((ROOT / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text())
    uid = ds["datasources"][0]["uid"]
    assert ds["datasources"][0]["url"] == "http://prometheus:9090"
    prov = yaml.safe_load((ROOT / "deploy/grafana/provisioning/dashboards/adp.yml").read_text())
    assert prov["providers"][0]["options"]["path"] == "/var/lib/grafana/dashboards"
    dashboards = sorted((ROOT / "deploy/grafana/dashboards").glob("*.json"))
    assert dashboards
    for path in dashboards:
        board = json.loads(path.read_text())
        titles = [p["title"] for p in board["panels"]]
        assert len(titles) == len(set(titles))
        for panel in board["panels"]:
            if panel.get("type") == "row":
                continue
            assert panel["datasource"]["uid"] == uid, panel["title"]
            for target in panel["targets"]:
                assert "adp_" in target["expr"] or 'job=~"adp-' in target["expr"], (panel["title"], target["expr"])


def test_dockerfile_installs_cpu_torch_and_uses_the_cli() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "torch==2.13.0" in text and "whl/cpu" in text
    assert 'ENTRYPOINT ["adp"]' in text
    assert os.path.exists(ROOT / ".dockerignore")


def _json5(path: Path) -> dict[str, Any]:
    """The generated router config: JSON with a leading // comment header."""
    return dict(json.loads("\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//"))))


@pytest.mark.parametrize("var", sorted(REQUIRED))
def test_compose_refuses_to_start_without_credentials_or_the_grafana_password(var: str) -> None:
    text = (ROOT / "compose.yaml").read_text()
    with pytest.raises(ValueError, match=var):
        interpolate(text, {k: v for k, v in REQUIRED.items() if k != var})


def test_every_service_mounts_only_its_own_credentials_and_the_router_requires_tls() -> None:
    spec = load_compose()
    services, secrets = spec["services"], spec["secrets"]
    for name, identity in IDENTITY.items():
        mounted = {m["target"]: secrets[m["source"]]["file"] for m in services[name]["secrets"]}
        creds = REQUIRED["ADP_CREDENTIALS"]
        assert mounted == {
            "ca.pem": f"{creds}/ca.pem",
            f"{identity}.pem": f"{creds}/{identity}.pem",
            f"{identity}.key": f"{creds}/{identity}.key",
        }, name
    assert not any(f.endswith("ca.key") for f in (s["file"] for s in secrets.values())), "the CA key is mounted"
    router = _json5(ROOT / "deploy/zenoh/router.json5")
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    tls = router["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "/run/secrets/ca.pem"
    assert router["access_control"]["enabled"] and router["access_control"]["default_permission"] == "deny"
    assert router["scouting"]["multicast"]["enabled"] is False
    assert router["plugins"]["rest"]["http_port"] == "127.0.0.1:8000"  # the healthcheck's, container-local
    assert "127.0.0.1:8000" in str(services["router"]["healthcheck"]["test"])
    adp_cfg = load_config(ROOT / "deploy/adp.toml")
    assert adp_cfg.transport.credentials_dir == "/run/secrets" and adp_cfg.transport.connect == ("tls/router:7447",)


def test_router_and_metrics_stay_on_the_internal_network() -> None:
    spec = load_compose()
    services, networks = spec["services"], spec["networks"]
    assert networks["internal"]["internal"] is True
    for name, svc in services.items():
        nets = svc["networks"]
        assert "internal" in nets, name
        if name != "grafana":
            assert list(nets) == ["internal"], f"{name} is on {list(nets)}"
            assert not svc.get("ports"), f"{name} publishes {svc.get('ports')}"
    ports = services["grafana"]["ports"]
    assert len(ports) == 1 and ports[0]["target"] == 3000 and ports[0]["host_ip"] == "127.0.0.1"
    assert load_compose({"GRAFANA_BIND": "0.0.0.0"})["services"]["grafana"]["ports"][0]["host_ip"] == "0.0.0.0"
    assert load_config(ROOT / "deploy/adp.toml").run.metrics_host == "0.0.0.0"  # scraped over `internal`
    assert load_config(None).run.metrics_host == "127.0.0.1"  # adp up / adp serve default: loopback


def test_publishing_the_router_is_an_opt_in_override() -> None:
    assert not load_compose()["services"]["router"].get("ports")  # without the override: nothing published
    over = load_compose(overrides=("compose.expose-router.yaml",))["services"]["router"]
    (port,) = over["ports"]
    assert port["target"] == 7447 and str(port["published"]) == "7447" and port["host_ip"] == "0.0.0.0"
    assert set(over["networks"]) == {"internal", "edge"}
    assert over["command"] == ["-c", "/etc/zenoh/router.json5"]  # the same TLS + access-control config
    bound = load_compose({"ROUTER_BIND": "10.0.0.5"}, overrides=("compose.expose-router.yaml",))
    assert bound["services"]["router"]["ports"][0]["host_ip"] == "10.0.0.5"


def test_grafana_requires_a_password_and_has_no_anonymous_access() -> None:
    env = load_compose()["services"]["grafana"]["environment"]
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "false"
    assert env["GF_SECURITY_ADMIN_PASSWORD"] == REQUIRED["GRAFANA_ADMIN_PASSWORD"]
    assert "GRAFANA_ADMIN_PASSWORD:?" in (ROOT / "compose.yaml").read_text()
