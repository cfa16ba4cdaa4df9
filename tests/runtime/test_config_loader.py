"""The shared strict TOML <-> dataclass loader: no coercion, key paths, suggestions, inheritance, overrides,
ranges, and a writer whose output reads back equal."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Literal

import pytest

from hdlrm.runtime.contract.config_loader import (
    apply_overrides,
    check_ranges,
    from_dict,
    load,
    load_toml,
    parse_override,
    ranged,
    to_toml,
)
from hdlrm.runtime.contract.errors import ConfigError


class Mode(enum.Enum):
    FAST = "fast"
    SAFE = "safe"


@dataclass
class Wheel:
    node_id: int = field(default=0, metadata={"range": (0, 63)})
    sign: Literal[1, -1] = 1


@dataclass
class Schema:
    enabled: bool = True
    count: int = 3
    gain: float = field(default=0.5, metadata={"range": (0.05, 5.0), "doc": "controller gain"})
    name: str = "x"
    style: Literal["bridge", "rmw_zenoh"] = "bridge"
    mode: Mode = Mode.SAFE
    span: tuple[float, float] = (1.0, 2.0)
    sizes: tuple[int, ...] = (16, 32)
    table: tuple[tuple[float, float], ...] = ((0.0, 1.0),)
    endpoints: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    weights: dict[str, float] = field(default_factory=lambda: {"a": 1.0})
    limits: tuple[float, float] = field(default=(0.1, 0.2), metadata={"range": (0.0, 1.0)})
    left: Wheel = field(default_factory=Wheel)
    right: Wheel = field(default_factory=lambda: Wheel(node_id=1, sign=-1))


def _err(data: dict) -> str:
    with pytest.raises(ConfigError) as ei:
        from_dict(Schema, data)
    msg = str(ei.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("text", ["false", "False", "no", "0", "true"])
def test_a_string_is_never_a_bool(text):
    # the string "false" was read as True by the old world loader (bool("false")); it is an error now
    assert "enabled must be true or false" in _err({"enabled": text})


def test_bool_is_not_int_and_int_is_not_bool():
    assert "count must be an integer, got True" in _err({"count": True})
    assert "enabled must be true or false, got 1" in _err({"enabled": 1})
    assert "gain must be a number, got False" in _err({"gain": False})


def test_float_for_int_is_an_error_not_truncated():
    assert "count must be an integer, got 2.5" in _err({"count": 2.5})
    assert "count must be an integer, got 3.0" in _err({"count": 3.0})
    assert "sizes[1] must be an integer, got 32.7" in _err({"sizes": [16, 32.7]})


def test_int_is_accepted_for_float():
    c = from_dict(Schema, {"gain": 2, "span": [1, 3]})
    assert c.gain == 2.0 and isinstance(c.gain, float)
    assert c.span == (1.0, 3.0) and all(isinstance(x, float) for x in c.span)


def test_unknown_key_names_its_full_path_and_suggests_the_closest():
    assert "unknown config key 'gian' (did you mean 'gain'?)" in _err({"gian": 1.0})
    assert "unknown config key 'left.node' (did you mean 'left.node_id'?)" in _err({"left": {"node": 3}})
    msg = _err({"zzz": 1})
    assert "unknown config key 'zzz'" in msg and "known in the top level:" in msg


def test_choices_tuples_tables():
    assert "style = 'dds' is not one of bridge, rmw_zenoh" in _err({"style": "dds"})
    assert "left.sign = 2 is not one of 1, -1" in _err({"left": {"sign": 2}})
    assert "mode = 'turbo' is not one of fast, safe" in _err({"mode": "turbo"})
    assert from_dict(Schema, {"mode": "fast"}).mode is Mode.FAST
    assert "span must be a list of 2 values, got 3" in _err({"span": [1, 2, 3]})
    assert "table[0][1] must be a number" in _err({"table": [[0.0, "x"]]})
    assert "[left] must be a table, got 3" in _err({"left": 3})
    assert "weights.a must be a number" in _err({"weights": {"a": "heavy"}})
    c = from_dict(Schema, {"table": [[0.2, -1.2], [0.4, 0]], "endpoints": "tcp/127.0.0.1:9"})
    assert c.table == ((0.2, -1.2), (0.4, 0.0)) and c.endpoints == ["tcp/127.0.0.1:9"]


def test_nested_tables_keep_the_parents_defaults():
    c = from_dict(Schema, {"right": {"sign": 1}})
    assert (c.left.node_id, c.right.node_id, c.right.sign) == (0, 1, 1)


def test_ranges_name_the_key_and_the_range():
    assert "gain = 9.0 is outside its range [0.05, 5]" in _err({"gain": 9.0})
    assert "gain = nan is outside its range" in _err({"gain": float("nan")})
    assert "left.node_id = 64 is outside its range [0, 63]" in _err({"left": {"node_id": 64}})
    assert "limits[1] = 1.5 is outside its range [0, 1]" in _err({"limits": [0.5, 1.5]})
    s = Schema(gain=0.01)
    with pytest.raises(ConfigError, match=r"gain = 0.01 is outside its range \[0.05, 5\]"):
        check_ranges(s)


def test_base_inheritance_merges_tables_and_detects_cycles(tmp_path):
    (tmp_path / "parent.toml").write_text('gain = 2.0\ncount = 7\n[left]\nnode_id = 5\nsign = -1\n')
    (tmp_path / "child.toml").write_text('base = "parent.toml"\ncount = 8\n[left]\nnode_id = 6\n')
    c = load(Schema, tmp_path / "child.toml")
    assert (c.gain, c.count, c.left.node_id, c.left.sign) == (2.0, 8, 6, -1)
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(ConfigError, match=r"cycle \(a.toml -> b.toml -> a.toml\)"):
        load_toml(tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text('base = "missing.toml"\n')
    with pytest.raises(ConfigError, match="config file not found"):
        load_toml(tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text('gian = 1.0\n')
    with pytest.raises(ConfigError, match=r"d.toml: unknown config key 'gian'"):
        load(Schema, tmp_path / "d.toml")


def test_overrides_use_dotted_keys_and_toml_values(tmp_path):
    assert parse_override("left.node_id=4") == ("left.node_id", 4)
    assert parse_override("name = hello") == ("name", "hello")  # a bare word is a string ...
    assert parse_override("enabled=false") == ("enabled", False)
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("gain")
    (tmp_path / "f.toml").write_text("gain = 2.0\n")
    c = load(Schema, tmp_path / "f.toml", ["gain=3", "left.node_id=4", "span=[0.5, 0.75]"])
    assert (c.gain, c.left.node_id, c.span) == (3.0, 4, (0.5, 0.75))
    with pytest.raises(ConfigError, match="enabled must be true or false, got 'False'"):  # ... and type-checked
        load(Schema, None, ["enabled=False"])
    with pytest.raises(ConfigError, match="did you mean 'left.node_id'"):
        load(Schema, None, ["left.nodeid=4"])
    with pytest.raises(ConfigError, match="'gain' is not a table"):
        apply_overrides({"gain": 1.0}, ["gain.x=1"])


def test_to_toml_reads_back_equal():
    c = from_dict(Schema, {"mode": "fast", "weights": {"a": 0.25, "b": 2}, "left": {"node_id": 9},
                           "table": [[0.2, -1.2]], "name": 'q"uote\\'})
    import tomllib

    assert from_dict(Schema, tomllib.loads(to_toml(c))) == c
    assert "[left]" in to_toml(c) and "weights = { a = 0.25, b = 2.0 }" in to_toml(c)


@dataclass
class _Ranged:
    gain: float = ranged(0.5, 0.05, 5.0, "controller gain")
    count: int = ranged(3, 1, None)


def test_ranged_is_the_one_field_helper_of_every_config():
    from dataclasses import fields

    from hdlrm.runtime import config as runtime_config
    from hdlrm.runtime.contract.robot import RobotDescription

    meta = {f.name: dict(f.metadata) for f in fields(_Ranged)}
    assert meta == {"gain": {"range": (0.05, 5.0), "doc": "controller gain"}, "count": {"range": (1, None)}}
    check_ranges(_Ranged(count=10**9))  # unbounded above
    with pytest.raises(ConfigError, match=r"count = 0 is outside its range \[1, inf\]"):
        from_dict(_Ranged, {"count": 0})
    # the runtime config and the robot description declare their ranges with it
    assert runtime_config._ranged is ranged
    wheel = {f.name: f for f in fields(RobotDescription)}["wheel_radius_m"]
    assert wheel.metadata == {"range": (0.005, 1.0), "doc": "driven wheel radius"}
