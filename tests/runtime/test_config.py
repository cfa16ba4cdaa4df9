"""Runtime config: TOML with documented defaults, unknown keys and bad values rejected with one line."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from hdlrm.runtime.config import ConfigError, RuntimeConfig, config_from_dict, load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "runtime.toml"


def _keys(d: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in d.items():
        out |= _keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
    return out


def test_deploy_toml_lists_every_option_with_its_default():
    raw = tomllib.loads(DEPLOY.read_text())
    assert _keys(raw) == _keys(dataclasses.asdict(RuntimeConfig()))
    assert load_config(DEPLOY) == RuntimeConfig()


def test_no_file_and_empty_file_give_defaults(tmp_path):
    assert load_config(None) == RuntimeConfig()
    (tmp_path / "e.toml").write_text("")
    assert load_config(tmp_path / "e.toml") == RuntimeConfig()


def test_overrides_keep_nested_defaults():
    c = config_from_dict({"drive": {"left": {"sign": -1}}, "zenoh": {"connect": "tcp/127.0.0.1:9"}})
    assert (c.drive.left.node_id, c.drive.left.sign) == (0, -1)
    assert (c.drive.right.node_id, c.drive.right.sign) == (1, -1)
    assert c.zenoh.connect == ["tcp/127.0.0.1:9"]
    assert config_from_dict({"control": {"budget_ms": 5}}).control.budget_ms == 5.0


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"contrl": {}}, "unknown config key 'contrl' in the top level"),
        ({"control": {"budget": 1}}, "unknown config key 'budget' in [control]"),
        ({"drive": {"left": {"id": 3}}}, "unknown config key 'id' in [drive.left]"),
        ({"control": {"budget_ms": "ten"}}, "control.budget_ms must be a number"),
        ({"control": {"miss_limit": 2.5}}, "control.miss_limit must be an integer"),
        ({"odometry": {"publish_wheel_odom": 1}}, "must be true or false"),
        ({"zenoh": {"key_style": "dds"}}, "zenoh.key_style = 'dds'"),
        ({"odometry": {"source": "gps"}}, "odometry.source"),
        ({"drive": {"right": {"node_id": 0}}}, "both 0"),
        ({"drive": {"left": {"node_id": 64}}}, "outside 0..63"),
        ({"drive": {"left": {"sign": 2}}}, "must be 1 or -1"),
        ({"drive": {"wheel_radius_m": 0}}, "drive.wheel_radius_m must be a positive"),
        ({"control": {"status_period_s": 2.0}}, "less than 1 Hz"),
        ({"zenoh": {"connect": ["localhost"]}}, "proto/address"),
        ({"drive": 3}, "[drive] must be a table"),
        ({"zenoh": {"config_file": "/nonexistent/zenoh.json5"}}, "does not exist"),
    ],
)
def test_bad_values(data, needle):
    with pytest.raises(ConfigError) as ei:
        config_from_dict(data)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[control\nbudget_ms = 3\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text("[can]\nbitrat = 1\n")
    with pytest.raises(ConfigError, match=r"typo.toml: unknown config key 'bitrat'"):
        load_config(tmp_path / "typo.toml")
