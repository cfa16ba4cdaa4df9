"""The robot description: deploy/robot.toml is the shipped default, strict loading and consistency checks,
and the start-up refusal of a model the configured robot cannot run (exit 2, one line, no CAN frame)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import default_metadata, write_policy

from hdlrm.runtime import cli
from hdlrm.runtime.contract.config_loader import field_range
from hdlrm.runtime.contract.errors import ConfigError, ModelError
from hdlrm.runtime.contract.model_meta import PolicyMetadata
from hdlrm.runtime.contract.robot import RobotDescription, WheelMount, check_model_fits, load_robot, robot_from_dict
from hdlrm.runtime.policies.onnx_q import OnnxPolicy

ROOT = Path(__file__).resolve().parents[2]
ROBOT_TOML = ROOT / "deploy" / "robot.toml"


def test_deploy_robot_toml_is_the_shipped_default_and_documents_every_range():
    assert load_robot(ROBOT_TOML) == RobotDescription() == load_robot(None)
    raw = tomllib.loads(ROBOT_TOML.read_text())
    names = {f.name for f in dataclasses.fields(RobotDescription)}
    assert set(raw) == names  # every key shown
    lines = {ln.split("=")[0].strip(): ln for ln in ROBOT_TOML.read_text().splitlines() if "=" in ln}
    ranged = [f.name for f in dataclasses.fields(RobotDescription) if field_range(f)]
    undocumented = [name for name in ranged if "range [" not in lines[name]]
    assert undocumented == []


def test_the_bundled_robot_is_the_simulated_one():
    # the numbers the simulators always used (and the shipped policy was trained with)
    r = RobotDescription()
    assert (r.footprint_radius_m, r.wheel_radius_m, r.track_width_m, r.gear_ratio) == (0.2, 0.05, 0.3, 10.0)
    assert (r.v_max, r.omega_max, r.accel_max, r.alpha_max, r.mass) == (0.8, 1.5, 1.0, 3.0, 12.0)
    assert (r.left, r.right) == (WheelMount(0, 1), WheelMount(1, -1)) and r.max_motor_rev_s == 40.0


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"track_width_m": 0.5}, "stick out of the footprint"),
        ({"max_motor_rev_s": 30.0}, "max_motor_rev_s 30 cannot reach the speed limits"),
        ({"right": {"node_id": 0}}, "left.node_id and right.node_id are both 0"),
        ({"left": {"direction": 0}}, "left.direction = 0 is not one of 1, -1"),
        ({"mass_kg": "12"}, "mass_kg must be a number"),
        ({"gear_ratio": 0}, "gear_ratio = 0.0 is outside its range [0.01, 1000]"),
        ({"lidar_height_m": 0.1}, "lidar_height_m must be above the body"),
        ({"footprint": 0.2}, "unknown config key 'footprint' (did you mean 'footprint_radius_m'?)"),
    ],
)
def test_bad_descriptions_are_one_line_errors(data, needle):
    with pytest.raises(ConfigError) as ei:
        robot_from_dict(data)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def _meta(**kw) -> PolicyMetadata:
    return default_metadata(**kw)


def test_check_model_fits():
    robot = RobotDescription()
    check_model_fits(robot, _meta().actions, None, "m")  # no record: judged by its actions
    check_model_fits(robot, _meta().actions, {"footprint_radius_m": 0.2}, "m")
    check_model_fits(robot, _meta().actions, {"footprint_radius_m": 0.15}, "m")  # trained smaller: allowed
    with pytest.raises(ModelError, match=r"trained for a footprint of radius 0.3 m, larger than .* 0.2 m"):
        check_model_fits(robot, _meta().actions, {"footprint_radius_m": 0.3}, "m")
    with pytest.raises(ModelError, match=r"exceeds the robot's max_linear_speed_m_s 0.8"):
        check_model_fits(robot, ((0.0, 0.0), (1.0, 0.0)), None, "m")
    with pytest.raises(ModelError, match=r"exceeds the robot's max_angular_speed_rad_s 1.5"):
        check_model_fits(robot, ((0.0, -2.0),), None, "m")
    slow = dataclasses.replace(robot, max_linear_speed_m_s=0.3)
    with pytest.raises(ModelError, match="max_linear_speed_m_s 0.3"):
        check_model_fits(slow, _meta().actions, None, "m")


def test_shipped_policy_records_the_bundled_robot_and_fits():
    policy = OnnxPolicy(ROOT / "deploy" / "policy.onnx")
    assert policy.meta.robot == RobotDescription().model_record()  # trained on the bundled robot
    check_model_fits(RobotDescription(), policy.meta.actions, policy.meta.robot, "deploy/policy.onnx")


def test_a_model_without_a_robot_record_still_fits():
    meta = _meta()
    assert meta.robot is None and '"robot"' not in meta.to_json()
    check_model_fits(RobotDescription(), meta.actions, meta.robot, "m")


def test_robot_record_round_trips_in_the_metadata():
    meta = _meta(robot=RobotDescription().model_record())
    back = PolicyMetadata.from_json(meta.to_json())
    assert back.robot == RobotDescription().model_record()
    bad = meta.to_json().replace('"footprint_radius_m": 0.2', '"footprint_radius_m": -1')
    with pytest.raises(ModelError, match="robot.footprint_radius_m must be a positive number"):
        PolicyMetadata.from_json(bad)


@pytest.mark.parametrize(
    ("meta_kw", "needle"),
    [
        ({"robot": {**RobotDescription().model_record(), "footprint_radius_m": 0.35}}, "trained for a footprint"),
        ({"actions": ((0.0, 0.0), (1.2, 0.0))}, "exceeds the robot's max_linear_speed_m_s"),
    ],
)
def test_runtime_refuses_a_model_the_robot_cannot_run(tmp_path, capsys, meta_kw, needle):
    model = write_policy(tmp_path / "p.onnx", _meta(**meta_kw))
    ch = fresh_channel("robotfit")
    nodes = FakeODrives(ch)
    try:
        rc = cli.main(["--model", str(model), "--can-interface", "virtual", "--can-channel", ch])
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and err.count("\n") == 1
        assert nodes.process(timeout=0.1) == 0  # not one CAN frame
    finally:
        nodes.close()
