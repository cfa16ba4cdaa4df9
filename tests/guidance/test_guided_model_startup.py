"""A model trained on sub-goals with guidance switched off: the runtime says so once at start-up (it still
drives: an operator may want goal-direct driving), and says nothing for a goal-direct model."""

from __future__ import annotations

import dataclasses

import pytest
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import default_metadata, write_policy
from helpers.runtime_rig import FakeSd

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors
from hdlrm.runtime.node import ZenohRuntime
from hdlrm.runtime.policies.onnx_q import OnnxPolicy


@pytest.mark.parametrize(("goal_source", "mode", "warned"), [
    ("map", "off", True), ("goal_direct", "off", False), ("map", "auto", False),
])
def test_sub_goal_model_without_guidance_is_reported(tmp_path, caplog, goal_source, mode, warned):
    meta = dataclasses.replace(default_metadata(), goal_source=goal_source)
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx", meta))
    assert policy.meta.goal_source == goal_source
    cfg = RuntimeConfig()
    cfg.guidance.mode = mode
    cfg.can.channel = fresh_channel("guided")
    nodes = FakeODrives(cfg.can.channel)
    motors = DiffDriveMotors(cfg.robot, cfg.can, threaded_rx=False)
    try:
        with caplog.at_level("WARNING", logger="hdlrm.runtime"):
            ZenohRuntime(policy, cfg, sd=FakeSd(), motors=motors)
        hits = [r for r in caplog.records if "trained on sub-goals" in r.getMessage()]
        assert len(hits) == (1 if warned else 0)
    finally:
        motors.close()
        nodes.close()
