"""Config: defaults, TOML file, --set overrides, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import (
    Config,
    ConfigError,
    config_docs,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
    to_toml,
)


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
