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
    # the robot's keys are deploy/robot.toml's (test_robot.py); runtime.toml only names the file
    expected = {k for k in _keys(dataclasses.asdict(RuntimeConfig())) if not k.startswith("robot.")}
    assert _keys(raw) == expected
    assert load_config(DEPLOY) == RuntimeConfig()


def test_no_file_and_empty_file_give_defaults(tmp_path):
    assert load_config(None) == RuntimeConfig()
    (tmp_path / "e.toml").write_text("")
    assert load_config(tmp_path / "e.toml") == RuntimeConfig()


def test_overrides_keep_nested_defaults():
    c = config_from_dict({"robot": {"left": {"direction": -1}}, "zenoh": {"connect": "tcp/127.0.0.1:9"}})
    assert (c.robot.left.node_id, c.robot.left.direction) == (0, -1)
    assert (c.robot.right.node_id, c.robot.right.direction) == (1, -1)
    assert c.zenoh.connect == ["tcp/127.0.0.1:9"]
    assert config_from_dict({"control": {"budget_ms": 5}}).control.budget_ms == 5.0


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"contrl": {}}, "unknown config key 'contrl' (did you mean 'control'?)"),
        ({"control": {"budget": 1}}, "unknown config key 'control.budget' (did you mean 'control.budget_ms'?)"),
        ({"robot": {"left": {"id": 3}}}, "key 'robot.left.id' (known in robot.left: direction, node_id)"),
        ({"drive": {"wheel_radius_m": 0.1}}, "unknown config key 'drive'"),
        ({"control": {"budget_ms": "ten"}}, "control.budget_ms must be a number"),
        ({"control": {"miss_limit": 2.5}}, "control.miss_limit must be an integer"),
        ({"odometry": {"publish_wheel_odom": 1}}, "must be true or false"),
        ({"zenoh": {"key_style": "dds"}}, "zenoh.key_style = 'dds'"),
        ({"odometry": {"source": "gps"}}, "odometry.source"),
        ({"robot": {"right": {"node_id": 0}}}, "robot: left.node_id and right.node_id are both 0"),
        ({"robot": {"left": {"node_id": 64}}}, "robot.left.node_id = 64 is outside its range [0, 63]"),
        ({"robot": {"left": {"direction": 2}}}, "robot.left.direction = 2 is not one of 1, -1"),
        ({"robot": {"wheel_radius_m": 0}}, "robot.wheel_radius_m = 0.0 is outside its range [0.005, 1]"),
        ({"robot": {"max_motor_rev_s": 20.0}}, "max_motor_rev_s 20 cannot reach the speed limits"),
        ({"robot_file": "/nonexistent/robot.toml"}, "config file not found: /nonexistent/robot.toml"),
        ({"control": {"status_period_s": 2.0}}, "control.status_period_s = 2.0 is outside its range [0.01, 1]"),
        ({"odometry": {"publish_wheel_odom": "false"}}, "must be true or false, got 'false'"),
        ({"zenoh": {"connect": ["localhost"]}}, "proto/address"),
        ({"robot": 3}, "[robot] must be a table"),
        ({"zenoh": {"config_file": "/nonexistent/zenoh.json5"}}, "does not exist"),
    ],
)
def test_bad_values(data, needle):
    with pytest.raises(ConfigError) as ei:
        config_from_dict(data)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def test_accept_humble_type_hash_defaults_false_parses_and_refuses_non_bools(tmp_path):
    assert RuntimeConfig().zenoh.accept_humble_type_hash is False
    assert load_config(DEPLOY).zenoh.accept_humble_type_hash is False
    assert config_from_dict({"zenoh": {"accept_humble_type_hash": True}}).zenoh.accept_humble_type_hash is True
    (tmp_path / "humble.toml").write_text('[zenoh]\nkey_style = "rmw_zenoh"\naccept_humble_type_hash = true\n')
    assert load_config(tmp_path / "humble.toml").zenoh.accept_humble_type_hash is True
    assert load_config(None, ["zenoh.accept_humble_type_hash=true"]).zenoh.accept_humble_type_hash is True
    for bad in ("true", 1, 0, "yes"):
        with pytest.raises(ConfigError) as ei:
            config_from_dict({"zenoh": {"accept_humble_type_hash": bad}})
        msg = str(ei.value)
        assert "zenoh.accept_humble_type_hash must be true or false" in msg and "\n" not in msg


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[control\nbudget_ms = 3\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text("[can]\nbitrat = 1\n")
    with pytest.raises(ConfigError, match=r"typo.toml: unknown config key 'can.bitrat' \(did you mean 'can.bitrate'"):
        load_config(tmp_path / "typo.toml")


# --- documented ranges (issue 9 item 9): the absurd values a hostile tester used are refused -------------


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"control": {"stale_periods": 1e9}}, "control.stale_periods = 1000000000.0 is outside its range [1, 10]"),
        ({"safety": {"clearance_m": 0}}, "safety.clearance_m = 0.0 is outside its range [0.05, 5]"),
        ({"robot": {"max_motor_rev_s": 1e6}}, "robot.max_motor_rev_s = 1000000.0 is outside its range [0.1, 100]"),
        ({"control": {"watchdog_feed_period_s": 3600}}, "control.watchdog_feed_period_s = 3600.0 is outside"),
        ({"control": {"budget_ms": 1e5}}, "control.budget_ms = 100000.0 is outside its range [0.1, 1000]"),
        ({"control": {"control_period_s": 1000}}, "control.control_period_s = 1000.0 is outside its range [0, 1]"),
        ({"control": {"control_period_s": 0.001}}, "0 (= from the model) or [0.01, 1]"),
        ({"safety": {"cone_half_angle_deg": 0}}, "safety.cone_half_angle_deg = 0.0 is outside its range [5, 180]"),
        ({"safety": {"estop_repeat_s": float("inf")}}, "safety.estop_repeat_s = inf is outside"),
        ({"control": {"goal_tolerance_m": float("nan")}}, "control.goal_tolerance_m = nan is outside"),
    ],
)
def test_out_of_range_values_name_key_and_range(data, needle):
    with pytest.raises(ConfigError) as ei:
        config_from_dict(data)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def test_ranges_also_hold_for_configs_built_in_code():
    cfg = RuntimeConfig()
    cfg.control.stale_periods = 0.5
    with pytest.raises(ConfigError, match=r"control.stale_periods = 0.5 is outside its range \[1, 10\]"):
        cfg.validate()


def _ranged_fields(obj, prefix=""):
    from hdlrm.runtime.contract.config_loader import field_range

    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _ranged_fields(v, f"{prefix}{f.name}.")
        elif field_range(f) is not None:
            yield prefix, f.name, field_range(f)


def test_deploy_toml_documents_the_range_of_every_ranged_key():
    text = DEPLOY.read_text()
    sections: dict[str, list[str]] = {}
    current = ""
    for line in text.splitlines():
        if line.startswith("["):
            current = line.strip("[] ")
        sections.setdefault(current, []).append(line)
    missing = []
    for prefix, name, _range in _ranged_fields(RuntimeConfig()):
        lines = [ln for ln in sections.get(prefix.rstrip("."), []) if ln.split("=")[0].strip() == name]
        if not lines:
            continue  # key presence is test_deploy_toml_lists_every_option_with_its_default's business
        if "range [" not in lines[0]:
            missing.append(f"{prefix}{name}")
    assert missing == []


def test_robot_file_is_relative_to_the_config_and_robot_keys_apply_on_top(tmp_path):
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "robot.toml").write_text(
        'name = "big"\nfootprint_radius_m = 0.35\nwheel_radius_m = 0.08\ntrack_width_m = 0.5\ngear_ratio = 1.0\n'
        "max_motor_rev_s = 20.0\n[left]\nnode_id = 4\n[right]\nnode_id = 5\n"
    )
    (tmp_path / "conf" / "runtime.toml").write_text('robot_file = "robot.toml"\n[robot]\nmax_linear_speed_m_s = 0.5\n')
    c = load_config(tmp_path / "conf" / "runtime.toml")
    r = c.robot
    assert (r.name, r.footprint_radius_m, r.wheel_radius_m) == ("big", 0.35, 0.08)
    assert (r.left.node_id, r.right.node_id, r.right.direction) == (4, 5, -1)
    assert r.max_linear_speed_m_s == 0.5 and r.max_angular_speed_rad_s == 1.5
    assert load_config(tmp_path / "conf" / "runtime.toml", ["robot.left.node_id=7"]).robot.left.node_id == 7


@pytest.mark.parametrize("override, message", [
    ("shield.moving_margin_scale=1.5", "moving_margin_scale"),
    ("shield.moving_margin_scale=-0.1", "moving_margin_scale"),
    ("shield.moving_margin_scale=nan", "moving_margin_scale"),
    ('shield.moving_rule="hope"', "moving_rule"),
])
def test_shield_people_settings_are_validated(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_shield_people_settings_parse() -> None:
    c = load_config(None, ['shield.moving_rule="hold_then_passive"', "shield.moving_margin_scale=0.5"])
    assert (c.shield.moving_rule, c.shield.moving_margin_scale) == ("hold_then_passive", 0.5)
    assert (RuntimeConfig().shield.moving_rule, RuntimeConfig().shield.moving_margin_scale) == ("hold", 1.0)
