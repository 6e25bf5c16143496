"""Config: defaults, TOML file, --set overrides, option Literals and cross-field checks at load, and errors that
name the key(s); every committed config file loads."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

import pytest

from common import config as config_mod
from common import methods
from common.config import (
    Config,
    ConfigError,
    DatasetConfig,
    PPOConfig,
    config_docs,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
    section_from_dict,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_frozen_and_documented() -> None:
    cfg = load_config()
    assert isinstance(cfg, Config)
    with pytest.raises(AttributeError):
        cfg.ppo.gamma = 0.5  # type: ignore[misc]
    rows = config_docs(cfg)
    assert rows, "config has fields"
    missing = [key for key, _, text in rows if not text.strip()]
    assert missing == [], f"fields without a one-line doc: {missing}"


def test_toml_file_then_set_overrides(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[ppo]\ngamma = 0.9\n[transport]\nconnect = ["tcp/10.0.0.1:7447"]\n')
    cfg = load_config(f, ["ppo.gamma=0.95", "env.num_envs=4"])
    assert cfg.ppo.gamma == 0.95  # --set wins over the file
    assert cfg.env.num_envs == 4
    assert cfg.transport.connect == ("tcp/10.0.0.1:7447",)  # list in TOML becomes a tuple


def test_int_widens_to_float_but_not_the_reverse() -> None:
    assert load_config(None, ["ppo.gamma=1"]).ppo.gamma == 1.0
    with pytest.raises(ConfigError, match="env.num_envs"):
        load_config(None, ["env.num_envs=1.5"])


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("ppo.nonexistent=1", "ppo.nonexistent"),
        ("nosuchsection.x=1", "nosuchsection"),
        ("ppo.gamma=abc", "ppo.gamma"),
        ("transport.multicast_scouting=1", "transport.multicast_scouting"),
        ("discriminator.hidden=[1, 'a']", "discriminator.hidden[1]"),
    ],
)
def test_bad_keys_and_types_name_the_key(override: str, needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert needle in str(e.value)


def test_bad_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    for dt in ("0", "-0.02", "inf", "nan"):  # a control period of 0 was a ZeroDivisionError traceback
        with pytest.raises(ConfigError, match="0 < physics_dt <= control_dt"):
            load_config(None, [f"robot.control_dt={dt}"])
    bad.write_bytes(b"[ppo]\ngamma = 0.99 # \xff\xfe\n")  # not UTF-8: was a UnicodeDecodeError traceback
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_parse_override_values() -> None:
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("a.b=hello") == (["a", "b"], "hello")  # bare string fallback
    with pytest.raises(ConfigError):
        parse_override("novalue")


def test_round_trip_through_dict_and_toml(tmp_path: Path) -> None:
    cfg = load_config(None, ["ppo.gamma=0.97", "dataset.window=4"])
    assert config_from_dict(config_to_dict(cfg)) == cfg
    f = tmp_path / "shown.toml"
    f.write_text(to_toml(cfg))
    assert load_config(f) == cfg  # what `adp config show` prints loads back to the same config


# --- option strings: Literal types, checked when the config is read ----------------------------------------------
def _literal_fields() -> dict[str, tuple[Any, ...]]:
    """'section.key' -> allowed values, for every Literal (or tuple-of-Literal) field of the config."""
    out: dict[str, tuple[Any, ...]] = {}
    for sec in dataclasses.fields(Config):
        cls = typing.get_type_hints(Config)[sec.name]
        for name, tp in typing.get_type_hints(cls).items():
            if typing.get_origin(tp) is tuple and typing.get_args(tp)[1:] == (Ellipsis,):
                tp = typing.get_args(tp)[0]
            if typing.get_origin(tp) is typing.Literal:
                out[f"{sec.name}.{name}"] = typing.get_args(tp)
    return out


LITERALS = _literal_fields()


def test_every_option_string_is_a_literal() -> None:
    """The option fields (their docs list the alternatives); a new one should be a Literal too."""
    assert set(LITERALS) == {
        "robot.model",
        "robot.integrator",
        "robot.cone",
        "env.active_joints",
        "env.action_scale_mode",
        "env.push_curriculum",
        "env.command_curriculum",
        "env.device",
        "env.curriculum",
        "discriminator.device",
        "discriminator.activation",
        "discriminator.input",
        "discriminator.normaliser",
        "discriminator.precision",
        "discriminator.update_trigger",
        "ppo.method",
        "ppo.device",
        "ppo.activation",
        "ppo.precision",
        "ppo.schedule",
        "transport.mode",
        "eval.directions",
        "eval.sens_direction",
    }


@pytest.mark.parametrize("key", sorted(LITERALS))
def test_literal_fields_take_their_options_and_refuse_anything_else(key: str) -> None:
    allowed = LITERALS[key]
    section, name = key.split(".")
    tuple_field = isinstance(getattr(getattr(Config(), section), name), tuple)
    for good in allowed:
        value = f"['{good}']" if tuple_field else f"'{good}'"
        extra = ["discriminator.drop_groups=[]"]
        got = getattr(getattr(load_config(None, [f"{key}={value}", *extra]), section), name)
        assert got == ((good,) if tuple_field else good)
    bad = "['nope']" if tuple_field else "'nope'"
    with pytest.raises(ConfigError) as e:
        load_config(None, [f"{key}={bad}"])
    msg = str(e.value)  # e.g. config key 'ppo.schedule': 'nope' is not one of ['adaptive', 'fixed']
    assert key in msg and "'nope'" in msg and str(list(allowed)) in msg
    table = config_to_dict(Config())  # the same from a run directory's (or a checkpoint's) config
    table[section][name] = ["x"] if tuple_field else "x"
    with pytest.raises(ConfigError, match=key):
        config_from_dict(table)


def test_literal_checks_apply_to_a_single_section_too() -> None:
    with pytest.raises(
        ConfigError, match=r"'ppo.method': 'ppo' is not one of \['vanilla', 'adp', 'amp', 'dynamics_reward'\]"
    ):
        section_from_dict(PPOConfig, {"method": "ppo"}, "ppo")
    assert section_from_dict(DatasetConfig, {"dt": 0.01}, "dataset").dt == 0.01  # no cross-field checks here


def test_the_runtime_tables_match_the_literals() -> None:
    """Code that maps an option to something (a module, a vector, a joint list) has exactly the Literal's keys."""
    from common.eval.protocol import DIRECTIONS
    from common.prior import discriminator
    from common.rl import networks
    from common.robot.names import JOINT_GROUPS

    assert set(networks.ACTIVATIONS) == set(LITERALS["ppo.activation"])
    assert discriminator.ACTIVATIONS == LITERALS["discriminator.activation"]
    assert set(discriminator.ACTIVATIONS) <= set(networks.ACTIVATIONS)
    assert set(methods.NAMES) == set(LITERALS["ppo.method"])
    assert networks.PRECISIONS == LITERALS["ppo.precision"] == LITERALS["discriminator.precision"]
    assert set(DIRECTIONS) == set(LITERALS["eval.directions"]) == set(LITERALS["eval.sens_direction"])
    assert set(JOINT_GROUPS) == set(LITERALS["env.active_joints"])
    assert config_mod.DEVICES == LITERALS["env.device"] == LITERALS["ppo.device"] == LITERALS["discriminator.device"]


# --- cross-field checks: the error names both keys ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "keys"),
    [
        (["dataset.dt=0.01"], ("dataset.dt", "robot.control_dt")),
        (["robot.control_dt=0.01"], ("dataset.dt", "robot.control_dt")),
        (["robot.control_dt=0.013", "dataset.dt=0.013"], ("robot.control_dt", "robot.physics_dt")),
        (["ppo.method=amp", "discriminator.drop_groups=['momentum']"], ("discriminator.drop_groups", "ppo.method")),
        (
            ["discriminator.input=kinematic", "discriminator.drop_groups=['momentum']"],
            ("discriminator.drop_groups", "discriminator.input"),
        ),
        (["discriminator.reference_chunk=70000"], ("discriminator.reference_chunk", "dataset.max_batch")),
        (
            ["discriminator.min_policy_windows=600000"],
            ("discriminator.min_policy_windows", "discriminator.replay_capacity"),
        ),
        (["env.episode_length_s=10.0"], ("env.curriculum_up_s", "env.episode_length_s")),
    ],
)
def test_cross_field_checks_name_both_keys(overrides: list[str], keys: tuple[str, str]) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(None, overrides)
    assert all(f"'{k}'" in str(e.value) for k in keys), str(e.value)


def test_consistent_changes_pass_the_cross_field_checks() -> None:
    cfg = load_config(None, ["robot.control_dt=0.01", "dataset.dt=0.01"])  # both keys: 100 Hz, 2 substeps
    assert cfg.dataset.dt == cfg.robot.control_dt == 0.01
    load_config(None, ["env.episode_length_s=10.0", "env.curriculum=off"])  # no curriculum, no cap to reach
    load_config(None, ["ppo.method=vanilla", "discriminator.input=kinematic", "discriminator.drop_groups=['momentum']"])
    load_config(None, ["discriminator.reference_chunk=1000", "dataset.max_batch=1000"])


def test_a_run_directory_config_is_cross_checked_when_read() -> None:
    table = config_to_dict(Config())
    table["dataset"]["dt"] = 0.04
    with pytest.raises(ConfigError, match="'dataset.dt'.*'robot.control_dt'"):
        config_from_dict(table)


# --- every committed config loads --------------------------------------------------------------------------------
COMMITTED = sorted([*ROOT.glob("results/*/config.toml"), *ROOT.glob("experiments/*.toml"), *ROOT.glob("deploy/*.toml")])


def test_there_are_committed_configs() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in COMMITTED}
    assert {"results/adp-noclock-seed0/config.toml", "experiments/adp.toml", "deploy/adp.toml"} <= names


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_committed_config_loads(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.dataset.dt == cfg.robot.control_dt
