"""The CAN rate limit on cycle-driven Set_Input_Vel (runtime/drivers/odrive/diff_drive.py, "Rate limit").

It bounds bus traffic under a scan flood; it must never hold back a command that slows the robot down.
Judged per wheel against the setpoints last sent:

* a stop (both wheels zero) and a linear stop (v = 0, e.g. the collision guard turning in place, where the
  last command sent had v != 0) always go out at once;
* a brake (no wheel faster, none reversed, at least one slower) goes out at once, taking the next slot
  early; only a second brake inside the same slot (cycles faster than twice the command rate) waits;
* anything else (same speed, faster, a reversal) waits for its slot.

Watchdog refreshes re-send what is on the wire and take no slot, so a regular sensor at the control rate
is never delayed. All on a python-can virtual bus with a manual clock (deterministic).
"""

from __future__ import annotations

import pytest
from helpers.odrive_node import clocked_motors

from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.diff_drive import wheel_speeds

INTERVAL = 0.1  # a 10 Hz control rate
EARLY = 0.02  # well inside the slot (more than the 25 % tolerance early)


@pytest.fixture
def rig():
    with clocked_motors() as (motors, nodes, clock):
        motors.min_command_interval_s = INTERVAL
        motors.feed_tick_s = 0.02  # as the runtime's watchdog thread sets it
        motors.start()
        nodes.process()
        yield motors, nodes, clock


def _on_wire(motors, nodes) -> tuple[float | None, float | None]:
    nodes.process()
    return nodes.axes[motors.left.node_id].input_vel, nodes.axes[motors.right.node_id].input_vel


def _expect(motors, v: float, omega: float) -> tuple[float, float]:
    left, right = wheel_speeds(v, omega, motors.drive)
    return pytest.approx(left, rel=1e-6, abs=1e-6), pytest.approx(right, rel=1e-6, abs=1e-6)  # float32 on the wire


def _cruise(motors, nodes, clock, v: float, omega: float) -> None:
    """A command at an open slot (sent at once), then the clock a little inside the next slot."""
    clock.t += INTERVAL
    assert motors.command(v, omega)
    assert _on_wire(motors, nodes) == _expect(motors, v, omega)
    clock.t += EARLY


def test_collision_guard_stop_turning_in_place_goes_out_at_once(rig):
    """The review finding: v = 0 with omega != 0 waited up to one command interval."""
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.4, 0.5)
    deferred = motors.commands_deferred
    motors.command(0.0, 0.5)  # the guard: linear motion stops, the turn goes on
    assert _on_wire(motors, nodes) == _expect(motors, 0.0, 0.5)
    assert motors.commands_deferred == deferred


def test_linear_stop_with_a_faster_turn_goes_out_at_once(rig):
    """One wheel reverses and the turn speeds up, but the forward motion the guard stops must not wait."""
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.4, 0.0)
    motors.command(0.0, 0.3)
    assert _on_wire(motors, nodes) == _expect(motors, 0.0, 0.3)


def test_brake_goes_out_at_once(rig):
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.4, 0.2)
    motors.command(0.3, 0.1)  # both wheels slower, same direction
    assert _on_wire(motors, nodes) == _expect(motors, 0.3, 0.1)
    clock.t += EARLY
    motors.command(0.0, 0.0)  # and a stop right after it, inside the same slot
    assert _on_wire(motors, nodes) == (0.0, 0.0)


def test_speed_up_same_speed_and_reversal_wait_for_the_slot(rig):
    motors, nodes, clock = rig
    for v, omega in ((0.5, 0.0), (0.4, 0.1), (-0.1, 0.0)):  # faster; one wheel faster; both reversed
        _cruise(motors, nodes, clock, 0.4, 0.0)
        deferred = motors.commands_deferred
        motors.command(v, omega)
        assert _on_wire(motors, nodes) == _expect(motors, 0.4, 0.0), (v, omega)
        assert motors.commands_deferred == deferred + 1
        clock.t += INTERVAL
        motors.feed()  # the slot opens: the watchdog tick sends the deferred command
        assert _on_wire(motors, nodes) == _expect(motors, v, omega), (v, omega)


def test_turning_in_place_from_rest_is_not_a_stop(rig):
    """v = 0 is a linear stop only when the robot was moving linearly: from rest it is a speed-up."""
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.0, 0.2)
    motors.command(0.0, 0.6)
    assert _on_wire(motors, nodes) == _expect(motors, 0.0, 0.2)
    assert motors.commands_deferred == 1


def test_a_second_brake_in_the_same_slot_waits_but_a_stop_does_not(rig):
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.5, 0.2)
    motors.command(0.45, 0.2)  # takes the next slot early
    assert _on_wire(motors, nodes) == _expect(motors, 0.45, 0.2)
    clock.t += 0.001
    motors.command(0.4, 0.2)  # a second brake in the slot: waits (bounded traffic)
    assert _on_wire(motors, nodes) == _expect(motors, 0.45, 0.2)
    clock.t += 0.001
    motors.command(0.0, 0.2)  # the guard's linear stop never waits
    assert _on_wire(motors, nodes) == _expect(motors, 0.0, 0.2)
    clock.t += 0.001
    motors.command(0.0, 0.0)  # nor does a stop
    assert _on_wire(motors, nodes) == (0.0, 0.0)


def test_a_regular_command_stream_at_the_control_rate_is_never_deferred(rig):
    """The watchdog refresh between two cycles re-sends the setpoint; it must not take the next cycle's
    slot (it did: every 10 Hz cycle then waited for the following refresh)."""
    motors, nodes, clock = rig
    left_node = motors.left.node_id
    for k in range(20):  # 2 s of cycles 0.1 s apart, the watchdog ticking every 20 ms in between
        assert motors.command(0.2 + 0.01 * k, 0.0)
        assert _on_wire(motors, nodes)[0] == _expect(motors, 0.2 + 0.01 * k, 0.0)[0], k
        for _ in range(5):
            clock.t += 0.02
            motors.feed()
    assert motors.commands_deferred == 0
    refreshes = sum(1 for c, _ in nodes.axes[left_node].log if c == od.Cmd.SET_INPUT_VEL)
    assert refreshes > 20  # the watchdog refreshes did go out in between


def test_a_flood_of_small_brakes_stays_bounded(rig):
    """A deceleration ramp under a 1 kHz cycle flood (the smoother's steps shrink with the cycle time):
    each step is a brake, but at most one per slot jumps the rate limit."""
    motors, nodes, clock = rig
    _cruise(motors, nodes, clock, 0.8, 0.0)
    nodes.process()
    nodes.frames.clear()
    v = 0.8
    for i in range(700):  # 0.7 s
        clock.t += 1e-3
        v -= 1e-3  # 1 m/s² at 1 kHz
        motors.command(v, 0.0)
        if i % 20 == 0:
            motors.feed()
    nodes.process()
    per_axis = sum(1 for f in nodes.frames if f.arbitration_id == od.arbitration_id(motors.left.node_id,
                                                                                      od.Cmd.SET_INPUT_VEL))
    # per slot (7 or 8 in 0.7 s): the slot's send, at most one early brake, one watchdog refresh in the gap
    # before the next slot; an unbounded brake rule would put most of the 700 steps on the wire
    assert per_axis <= 24, per_axis
