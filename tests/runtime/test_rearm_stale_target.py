"""A re-arm after an axis rebooted (reports IDLE while driving) leaves both setpoints at zero: the last target is
not re-sent (it used to be, past the caller's acceleration ramp; an old one aged as a stale target). The
caller's next velocity, decided from its ramp before the re-arm, is withheld, so it ramps up again from rest
(the control loop's side: tests/runtime/test_rearm_ramps_from_rest.py)."""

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
    motors.feed()  # re-arms
    nodes.process()
    assert nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL


@pytest.mark.parametrize("max_target_age_s", [0.3, 5.0])  # the old target stale, or still fresh
def test_rearm_holds_zero_instead_of_the_old_target(rig, max_target_age_s):
    motors, nodes, clock = rig
    motors.max_target_age_s = max_target_age_s
    motors.start()
    motors.command(0.3, 0.0)
    nodes.process()
    assert nodes.axes[0].input_vel > 0
    _reboot_axis0_and_feed(motors, nodes, clock, after_s=1.0)
    assert nodes.axes[0].input_vel == 0.0 and nodes.axes[1].input_vel == 0.0
    for _ in range(3):  # the watchdog refreshes re-send the zero
        clock.t += 0.06
        motors.feed()
    nodes.process()
    assert nodes.axes[0].input_vel == 0.0 and nodes.axes[1].input_vel == 0.0
    assert motors.health()["stale_targets_zeroed"] == 0  # nothing old was about to go out


def test_first_command_after_a_rearm_is_withheld_the_next_goes_out(rig):
    motors, nodes, clock = rig
    motors.start()
    motors.command(0.3, 0.0)
    _reboot_axis0_and_feed(motors, nodes, clock, after_s=1.0)
    clock.t += 0.05
    assert not motors.command(0.3, 0.0)  # decided from the ramp before the re-arm
    nodes.process()
    assert nodes.axes[0].input_vel == 0.0 and motors.health()["rearm_commands_withheld"] == 1
    clock.t += 0.06
    motors.feed()  # a refresh keeps the zero (the withheld target is not kept either)
    nodes.process()
    assert nodes.axes[0].input_vel == 0.0
    clock.t += 0.04
    assert motors.command(0.1, 0.0)  # the caller ramps from rest: this one goes
    nodes.process()
    assert nodes.axes[0].input_vel == pytest.approx(wheel_speeds(0.1, 0.0, motors.drive)[0], rel=1e-6)
    assert motors.health()["rearm_commands_withheld"] == 1


def test_rearm_of_a_stopped_caller_or_after_its_estop_withholds_nothing(rig):
    """Only a re-arm under a moving caller can meet a command from a stale ramp; a caller that stopped (its
    last command zero, or its own estop) already starts from rest."""
    motors, nodes, clock = rig
    motors.start()
    motors.command(0.3, 0.0)
    clock.t += 0.1
    motors.command(0.0, 0.0)
    _reboot_axis0_and_feed(motors, nodes, clock, after_s=1.0)
    clock.t += 0.1
    assert motors.command(0.1, 0.0)
    motors.estop()
    assert motors.clear_estop()  # Clear_Errors + arm()
    clock.t += 0.1
    assert motors.command(0.1, 0.0)
    nodes.process()
    assert nodes.axes[0].input_vel == pytest.approx(wheel_speeds(0.1, 0.0, motors.drive)[0], rel=1e-6)
    assert motors.health()["rearm_commands_withheld"] == 0
