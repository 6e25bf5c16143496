"""The method table (common/methods.py, issue 14): its rows are consistent, and each property is what the
services actually do: the processes `adp up` starts, the dataset parts the dataset service prepares, the cores
`--actors auto` leaves, the labels of the paper's tables, the CLI help. The actor's and the learner's use of the
reward term are in tests/test_actor_core.py and tests/test_learner_core.py."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from common import methods
from common.config import ConfigError, load_config
from common.rl.reward import PRIOR_PREFIX
from common.wire.messages import POLICY_WEIGHTS, PRIOR_TERMS

ROOT = Path(__file__).resolve().parent.parent


def _cfg(method: str, *extra: str) -> Any:
    return load_config(overrides=[f"ppo.method={method}", *extra])


def test_four_methods_one_row_each_and_the_wire_and_config_take_them_from_the_table() -> None:
    assert methods.NAMES == ("vanilla", "adp", "amp", "dynamics_reward")
    assert POLICY_WEIGHTS.fields["method"].choices == methods.NAMES
    assert PRIOR_TERMS == ("prior/adp", "prior/amp", "prior/dynamics_reward")
    assert all(m.reward_term is None or m.reward_term.startswith(PRIOR_PREFIX) for m in methods.TABLE)
    with pytest.raises(ConfigError, match="ppo.method"):
        _cfg("gail")
    with pytest.raises(ValueError, match="ppo.method: 'gail' is not one of"):
        methods.spec("gail")


def test_rows_that_contradict_themselves_are_refused() -> None:
    adp = methods.spec("adp")
    kw = {
        k: getattr(adp, k)
        for k in ("name", "label", "prior", "prior_input", "processes", "dataset_parts", "reward_term")
    }
    for bad in (
        {"processes": ("dataset", "learner", "actor")},
        {"reward_term": "prior/amp"},
        {"prior": "none"},
        {"dataset_parts": ()},
        {"processes": ("disc_trainer", "reward", "learner")},
    ):
        with pytest.raises(ValueError, match="method 'adp'"):
            methods.Method(**{**kw, **bad})


@pytest.mark.parametrize("method", methods.NAMES)
def test_adp_up_starts_exactly_the_processes_of_the_table(method: str, tmp_path: Path) -> None:
    from services.stack.supervisor import EmbeddedStack

    stack = EmbeddedStack(
        _cfg(method), tmp_path / "run", endpoint="tcp/127.0.0.1:7447", actors=2, reward_replicas=2, secure=False
    )
    planned = [role for role, _sid, _args in stack.plan()]
    spec = methods.spec(method)
    assert "actor" not in planned and set(planned) | {"actor"} == set(
        spec.processes
    )  # the actors come from scale_actors
    assert planned.count("reward") == (2 if spec.has_discriminator else 0)
    assert [r for r in methods.ROLES if r in planned] == list(dict.fromkeys(planned))  # in the table's order


@pytest.mark.parametrize("method", methods.NAMES)
def test_actors_auto_leaves_a_core_to_the_discriminator_only_where_one_runs(method: str) -> None:
    from cli.up_cmd import auto_actors

    assert auto_actors(16, method, 64) == 16 - 1 - (1 if "disc_trainer" in methods.spec(method).processes else 0)


@pytest.mark.parametrize("method", methods.NAMES)
def test_the_dataset_service_prepares_the_parts_of_the_table(method: str, quick_dataset: Path) -> None:
    from common.reference.dataset import ReferenceDataset
    from services.dataset.core import DatasetServiceCore, KinematicSidecar

    class Sidecar(KinematicSidecar):  # records the start instead of building the IK sidecar
        started = False

        def start(self) -> None:
            self.started = True

    cfg = _cfg(method)
    parts = methods.dataset_parts_for(cfg)
    assert parts == methods.spec(method).dataset_parts
    sidecar = Sidecar(quick_dataset)
    core = DatasetServiceCore(ReferenceDataset(quick_dataset), max_batch=64, kinematic=sidecar)
    core.prepare(parts)
    assert sidecar.started == ("kinematic_windows" in parts)
    assert core.metrics()["clusters_ready"] == float("clusters" in parts)


def test_discriminator_input_kinematic_switches_only_an_adversarial_prior() -> None:
    kin = "discriminator.input=kinematic"
    assert [methods.prior_input_for(_cfg(m, kin)) for m in methods.NAMES] == [
        None,
        "kinematic",
        "kinematic",
        "dynamics",
    ]
    assert methods.dataset_parts_for(_cfg("adp", kin)) == ("kinematic_windows",)
    assert [methods.prior_input_for(_cfg(m)) for m in methods.NAMES] == [None, "dynamics", "kinematic", "dynamics"]


def test_paper_labels_and_ablation_rows_come_from_the_table() -> None:
    from cli.experiment_cmd import label_for, preset_path

    assert {m: label_for(load_config(preset_path(m))) for m in methods.NAMES} == {
        m.name: m.label for m in methods.TABLE
    }
    assert label_for(load_config(preset_path("adp_k4"))) == "ADP (K=4)"
    assert [m.name for m in methods.TABLE if m.ablations] == ["adp"]


def test_the_cli_help_lists_every_method() -> None:
    from typer.testing import CliRunner

    from cli.main import app

    out = CliRunner().invoke(app, ["up", "--help"], env={"COLUMNS": "400", "NO_COLOR": "1"}).output
    assert all(name in out for name in methods.NAMES), out


# A method name compared as a string: `method == "adp"`, `.method in ("adp", "amp")`, `!= 'vanilla'`, ...
_COMPARISON = re.compile(
    r"""method\w*\)?\s*(==|!=|(\bnot\s+)?\bin\b)\s*[^\n#]*?["'](vanilla|adp|amp|dynamics_reward)["']"""
)


def test_no_method_name_is_compared_outside_the_table() -> None:
    found = []
    for folder in ("common", "services", "cli", "bench", "scripts", "tests"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path in (ROOT / "common" / "methods.py", Path(__file__).resolve()):
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if _COMPARISON.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not found, "ask common/methods.py instead:\n" + "\n".join(found)
