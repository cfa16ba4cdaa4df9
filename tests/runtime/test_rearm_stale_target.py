"""A re-arm after an axis rebooted (reports IDLE while driving) re-sends the last target: it must age as the
target it is, not as a fresh decision, so a target older than max_target_age_s goes out as zero there too
(the stale-target rule covers every path that sends the target)."""

from __future__ import annotations

import pytest
from helpers.odrive_node import clocked_motors

from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.diff_drive import wheel_speeds


@pytest.fixture
def rig():
    with clocked_motors(RobotDescription()) as r:
        yield r


def _reboot_axis0_and_feed(motors, nodes, clock, after_s: float) -> None:
    nodes.send_heartbeat(0)  # CLOSED_LOOP: fine
    clock.t += 0.01
    motors.feed()
    nodes.process()
    nodes.axes[0].log.clear()
    nodes.axes[0].state = od.AxisState.IDLE  # the ODrive rebooted: IDLE, no error
    clock.t += after_s
    nodes.send_heartbeat(0)
    motors.feed()  # re-arms and re-sends the target
    nodes.process()
    assert nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL


def test_rearm_sends_a_stale_target_as_zero(rig):
    motors, nodes, clock = rig
    motors.max_target_age_s = 0.3
    motors.start()
    motors.command(0.3, 0.0)
    nodes.process()
    assert nodes.axes[0].input_vel > 0
    _reboot_axis0_and_feed(motors, nodes, clock, after_s=1.0)  # decided 1 s ago, older than 0.3 s
    assert nodes.axes[0].input_vel == 0.0 and nodes.axes[1].input_vel == 0.0
    assert motors.health()["stale_targets_zeroed"] >= 1


def test_rearm_resends_a_fresh_target(rig):
    motors, nodes, clock = rig
    motors.max_target_age_s = 5.0
    motors.start()
    motors.command(0.3, 0.0)
    nodes.process()
    _reboot_axis0_and_feed(motors, nodes, clock, after_s=1.0)  # 1 s old, within the 5 s limit: re-sent
    assert nodes.axes[0].input_vel == pytest.approx(wheel_speeds(0.3, 0.0, motors.drive)[0], rel=1e-6)
    assert motors.health()["stale_targets_zeroed"] == 0
