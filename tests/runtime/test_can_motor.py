"""DiffDriveMotors on a python-can virtual bus, with the test playing both ODrive nodes."""

from __future__ import annotations

import math
import time

import can
import pytest
from helpers.odrive_node import FakeODrives, clocked_motors, fresh_channel
from helpers.odrive_node import ManualClock as Clock

from hdlrm.runtime.config import CanConfig
from hdlrm.runtime.contract.robot import RobotDescription, WheelMount
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.diff_drive import LOG_FLUSH_PERIOD_S, DiffDriveMotors, body_velocity, wheel_speeds

#: The shipped robot (deploy/robot.toml): wheel 0.05 m, track 0.30 m, gear ratio 10.
ROBOT = RobotDescription()


@pytest.fixture
def rig():
    with clocked_motors(ROBOT) as r:
        yield r


def test_kinematics():
    d = RobotDescription(wheel_radius_m=0.1, track_width_m=0.5, gear_ratio=2.0, max_motor_rev_s=100.0)
    rev = 2.0 / (2 * math.pi * 0.1)  # motor rev/s per m/s
    left, right = wheel_speeds(1.0, 0.0, d)
    assert left == pytest.approx(rev) and right == pytest.approx(-rev)  # right motor mirrored (sign -1)
    left, right = wheel_speeds(0.0, 2.0, d)  # spin left: left wheel back, right wheel forward
    assert left == pytest.approx(-0.5 * rev) and right == pytest.approx(-0.5 * rev)
    assert body_velocity(*wheel_speeds(0.3, -0.7, d), d) == pytest.approx((0.3, -0.7))
    slow = RobotDescription(wheel_radius_m=0.1, track_width_m=0.5, gear_ratio=1.0, max_motor_rev_s=1.0)
    left, right = wheel_speeds(1.0, 1.0, slow)
    assert max(abs(left), abs(right)) == pytest.approx(1.0)
    v, w = body_velocity(left, right, slow)
    assert w / v == pytest.approx(1.0)  # curvature kept when clamped


def test_start_arms_velocity_control_and_commands(rig):
    motors, nodes, _ = rig
    assert motors.start()
    nodes.process()
    for n in (0, 1):
        assert nodes.cmds(n) == [od.Cmd.SET_CONTROLLER_MODE, od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
        assert nodes.axes[n].control_mode == od.ControlMode.VELOCITY_CONTROL
        assert nodes.axes[n].input_mode == od.InputMode.PASSTHROUGH
        assert nodes.axes[n].state == od.AxisState.CLOSED_LOOP_CONTROL
    raw = [(m.arbitration_id, bytes(m.data).hex()) for m in nodes.frames[:3]]
    assert raw == [(0x00B, "0200000001000000"), (0x00D, "0000000000000000"), (0x007, "08000000")]
    assert motors.command(0.5, 0.0)
    nodes.process()
    rev = 0.5 / (2 * math.pi * ROBOT.wheel_radius_m) * ROBOT.gear_ratio
    assert nodes.axes[0].input_vel == pytest.approx(rev, rel=1e-6)
    assert nodes.axes[1].input_vel == pytest.approx(-rev, rel=1e-6)


def test_vel_ramp_input_mode():
    ch = fresh_channel()
    nodes = FakeODrives(ch, (3, 4))
    drive = RobotDescription(left=WheelMount(node_id=3, direction=1), right=WheelMount(node_id=4, direction=-1))
    m = DiffDriveMotors(drive, CanConfig(channel=ch, input_mode="vel_ramp"), threaded_rx=False)
    try:
        m.start()
        nodes.process()
        assert nodes.axes[3].input_mode == od.InputMode.VEL_RAMP and nodes.axes[4].input_mode == od.InputMode.VEL_RAMP
    finally:
        m.close()
        nodes.close()


def test_feed_resends_unchanged_command_at_feed_rate(rig):
    motors, nodes, clock = rig
    motors.start()
    motors.command(0.2, 0.1)
    nodes.process()
    n0 = nodes.cmds(0).count(od.Cmd.SET_INPUT_VEL)
    clock.t += 0.02
    motors.feed()
    nodes.process()
    assert nodes.cmds(0).count(od.Cmd.SET_INPUT_VEL) == n0  # not yet due
    clock.t += 0.04
    motors.feed()
    nodes.process()
    assert nodes.cmds(0).count(od.Cmd.SET_INPUT_VEL) == n0 + 1
    assert nodes.axes[0].input_vel == pytest.approx(wheel_speeds(0.2, 0.1, motors.drive)[0], rel=1e-6)


def test_heartbeat_health_silent_nodes_and_axis_error(rig):
    motors, nodes, clock = rig
    motors.start()
    nodes.process()
    assert motors.silent_nodes() == ["left", "right"]  # nothing heard yet: reported, not fatal
    nodes.send_heartbeat(0)
    motors.feed()
    assert motors.silent_nodes() == ["right"]
    h = motors.health()
    assert h["nodes"]["left"]["axis_state"] == "CLOSED_LOOP_CONTROL" and h["nodes"]["right"]["silent"]
    assert motors.axis_fault() is None
    nodes.axes[1].error = od.AxisError.WATCHDOG_TIMER_EXPIRED
    nodes.send_heartbeat(1)
    clock.t += 0.01
    motors.feed()
    assert motors.axis_fault() == "right(node 1): WATCHDOG_TIMER_EXPIRED"
    clock.t += 1.0
    assert motors.silent_nodes() == ["left", "right"]
    # An operator clears the error: the next heartbeat is clean and the runtime re-arms the axes.
    nodes.axes[1].error = 0
    nodes.process()
    nodes.axes[1].log.clear()
    nodes.send_heartbeat(1)
    motors.feed()
    motors.feed()
    nodes.process()
    assert motors.axis_fault() is None
    assert od.Cmd.SET_AXIS_STATE in nodes.cmds(1)


def test_frames_of_other_node_ids_are_counted_in_health(rig):
    motors, nodes, clock = rig
    stranger = FakeODrives(motors.cfg.channel, (3,))  # an ODrive whose node_id the config does not name
    try:
        motors.start()
        stranger.send_heartbeat(3)
        motors.feed()
        h = motors.health()
        assert h["foreign_frames"] == 1 and h["nodes"]["left"]["silent"] and h["nodes"]["right"]["silent"]
    finally:
        stranger.close()


def test_encoder_estimates_give_wheel_odometry(rig):
    motors, nodes, clock = rig
    motors.start()
    assert motors.wheel_odometry() is None
    nodes.send_encoder(0, 0.0)
    nodes.send_encoder(1, 0.0)
    motors.feed()
    # one wheel revolution forward on both sides: left motor +gear_ratio rev, right motor (mirrored) -gear_ratio
    g = ROBOT.gear_ratio
    nodes.axes[0].pos_rev, nodes.axes[1].pos_rev = g, -g
    rev_s = 0.5 / (2 * math.pi * ROBOT.wheel_radius_m) * ROBOT.gear_ratio
    nodes.send_encoder(0, rev_s)
    nodes.send_encoder(1, -rev_s)
    clock.t += 1.0
    motors.feed()
    o = motors.wheel_odometry()
    assert o.x == pytest.approx(2 * math.pi * ROBOT.wheel_radius_m, rel=1e-5) and o.y == pytest.approx(0.0, abs=1e-9)
    assert o.v == pytest.approx(0.5, rel=1e-5) and o.omega == pytest.approx(0.0, abs=1e-6)
    assert o.t == clock.t


def test_a_non_finite_encoder_estimate_is_malformed_and_odometry_stays_finite(rig):
    """One nan off the bus used to be integrated into the pose, which then stayed nan (the loop stops on
    no_odom until a restart): it is counted as malformed and skipped, and the next pair integrates as usual."""
    motors, nodes, clock = rig
    motors.start()
    nodes.send_encoder(0, 0.0)
    nodes.send_encoder(1, 0.0)
    motors.feed()
    g = ROBOT.gear_ratio
    nodes.axes[0].pos_rev = math.nan
    nodes.send_encoder(0, 0.0)
    nodes.axes[1].pos_rev = -g
    nodes.send_encoder(1, math.inf)
    clock.t += 0.5
    motors.feed()
    o = motors.wheel_odometry()
    assert o is not None and all(math.isfinite(x) for x in (o.x, o.y, o.yaw, o.v, o.omega))
    assert motors.health()["nodes"]["left"]["malformed_frames"] == 1
    assert motors.health()["nodes"]["right"]["malformed_frames"] == 1
    nodes.axes[0].pos_rev, nodes.axes[1].pos_rev = g, -g  # one wheel revolution forward, as a valid pair
    nodes.send_encoder(0, 0.0)
    nodes.send_encoder(1, 0.0)
    clock.t += 0.5
    motors.feed()
    o = motors.wheel_odometry()
    assert o.x == pytest.approx(2 * math.pi * ROBOT.wheel_radius_m, rel=1e-5)


def test_encoder_polling_with_rtr():
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    m = DiffDriveMotors(ROBOT, CanConfig(channel=ch, poll_encoders=True), threaded_rx=False)
    try:
        m.start()
        m.feed()
        nodes.process()  # answers the RTR requests
        m.feed()
        assert m.wheel_odometry() is not None
        assert any(f.is_remote_frame and f.arbitration_id == 0x009 for f in nodes.frames)
    finally:
        m.close()
        nodes.close()


def test_estop_and_release(rig):
    motors, nodes, _ = rig
    motors.start()
    motors.command(0.5, 0.0)
    assert motors.estop()
    assert not motors.command(0.5, 0.0)  # disarmed: nothing sent
    nodes.process()
    for n in (0, 1):
        assert nodes.cmds(n)[-1] == od.Cmd.ESTOP
        assert nodes.axes[n].error & od.AxisError.ESTOP_REQUESTED
    estop_frames = [f for f in nodes.frames if f.arbitration_id in (0x002, 0x022)]
    assert [bytes(f.data) for f in estop_frames] == [b"", b""]
    assert motors.clear_estop()
    nodes.process()
    for n in (0, 1):
        assert nodes.cmds(n)[-4:] == [
            od.Cmd.CLEAR_ERRORS,
            od.Cmd.SET_CONTROLLER_MODE,
            od.Cmd.SET_INPUT_VEL,
            od.Cmd.SET_AXIS_STATE,
        ]
        assert nodes.axes[n].error == 0 and nodes.axes[n].state == od.AxisState.CLOSED_LOOP_CONTROL


def test_idle_sends_zero_then_idle(rig):
    motors, nodes, _ = rig
    motors.start()
    motors.command(0.4, 0.0)
    assert motors.idle()
    nodes.process()
    for n in (0, 1):
        assert nodes.cmds(n)[-2:] == [od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
        assert nodes.axes[n].input_vel == 0.0 and nodes.axes[n].state == od.AxisState.IDLE


def test_bus_error_stops_reports_and_reopens_with_backoff(rig):
    motors, nodes, clock = rig
    motors.start()
    nodes.process()
    motors.bus.shutdown()  # interface gone
    assert not motors.command(0.3, 0.0)
    h = motors.health()
    assert not h["bus_ok"] and "send failed" in h["bus_error"] and h["bus_errors"] == 1
    clock.t += 0.05
    motors.feed()
    assert not motors.bus_ok  # first backoff is 0.1 s
    clock.t += 0.06
    motors.feed()
    assert motors.bus_ok and motors.reopens == 1
    nodes.process()
    assert nodes.cmds(0)[-3:] == [od.Cmd.SET_CONTROLLER_MODE, od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
    assert motors.command(0.3, 0.0)


def test_reopen_backoff_doubles_until_the_bus_returns():
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    clock = Clock()
    fail = {"n": 3}

    def factory():
        if fail["n"] > 0:
            fail["n"] -= 1
            raise OSError(19, "No such device")
        return can.Bus(interface="virtual", channel=ch)

    m = DiffDriveMotors(ROBOT, CanConfig(channel=ch), clock=clock, threaded_rx=False, bus_factory=factory)
    try:
        assert not m.start()
        assert "No such device" in m.health()["bus_error"]
        delays = []
        while not m.bus_ok and len(delays) < 10:
            due = m.next_reopen_t
            delays.append(round(due - clock.t, 6))
            clock.t = due - 0.001
            m.feed()
            assert not m.bus_ok and m.next_reopen_t == due  # not before the backoff ends
            clock.t = due
            m.feed()
        assert delays == [0.1, 0.2, 0.4] and m.bus_ok and m.reopens == 3
        nodes.process()
        assert od.Cmd.SET_AXIS_STATE in nodes.cmds(0)
    finally:
        m.close()
        nodes.close()


def test_can_log_records_both_directions(tmp_path):
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    path = tmp_path / "can.log"
    m = DiffDriveMotors(ROBOT, CanConfig(channel=ch), threaded_rx=False, log_file=str(path))
    try:
        m.start()
        m.command(0.1, 0.0)
        nodes.send_heartbeat(0)
        m.feed()
    finally:
        m.close()
        nodes.close()
    lines = path.read_text().splitlines()
    assert all(line.startswith("(") for line in lines)
    frames = list(can.CanutilsLogReader(str(path)))
    ids = [f.arbitration_id for f in frames if f.arbitration_id & 0x1F != od.Cmd.RX_SDO]
    assert ids[:3] == [0x00B, 0x00D, 0x007]  # sent (the watchdog SDO frames in between: test_hw_watchdog.py)
    assert 0x001 in ids  # received heartbeat of node 0
    assert bytes(frames[0].data).hex() == "0200000001000000"


def test_can_log_is_flushed_while_running(tmp_path):
    """The candump log reaches the disk during the run (a crash must not take its last seconds with it)."""
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    path = tmp_path / "can.log"
    clock = [100.0]
    m = DiffDriveMotors(
        ROBOT, CanConfig(channel=ch), threaded_rx=False, log_file=str(path), clock=lambda: clock[0]
    )
    try:
        m.start()
        m.feed()
        n0 = len(path.read_text().splitlines())
        assert n0 >= 6  # the arming frames, on disk before close()
        m.command(0.1, 0.0)
        clock[0] += 0.1  # < LOG_FLUSH_PERIOD_S: stays buffered
        m.feed()
        clock[0] += LOG_FLUSH_PERIOD_S
        m.feed()
        frames = list(can.CanutilsLogReader(str(path)))
        assert len(frames) > n0 and frames[-1].arbitration_id in (0x00D, 0x02D)  # Set_Input_Vel, unclosed
    finally:
        m.close()
        nodes.close()


def test_threaded_rx_processes_heartbeats():
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    m = DiffDriveMotors(ROBOT, CanConfig(channel=ch), threaded_rx=True)
    try:
        m.start()
        nodes.send_heartbeat(0)
        nodes.send_heartbeat(1)
        deadline = time.monotonic() + 5.0
        while m.silent_nodes() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert m.silent_nodes() == []
    finally:
        m.close()
        nodes.close()


def test_rebooted_idle_axis_is_rearmed(rig):
    motors, nodes, clock = rig
    motors.start()
    motors.command(0.3, 0.0)
    nodes.process()
    nodes.send_heartbeat(0)  # CLOSED_LOOP: fine
    clock.t += 0.01
    motors.feed()
    nodes.process()
    nodes.axes[0].log.clear()
    nodes.axes[0].state = od.AxisState.IDLE  # the ODrive rebooted: IDLE, no error
    clock.t += 1.0
    nodes.send_heartbeat(0)
    motors.feed()
    nodes.process()
    assert nodes.cmds(0)[:3] == [od.Cmd.SET_CONTROLLER_MODE, od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
    assert nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL
    # zero on both axes, the old target is not re-sent (the caller resumes through its acceleration ramp,
    # tests/runtime/test_rearm_ramps_from_rest.py)
    assert nodes.axes[0].input_vel == 0.0 and nodes.axes[1].input_vel == 0.0
    # a heartbeat from before the re-arm does not trigger another one
    nodes.axes[0].log.clear()
    clock.t += 0.01
    motors.feed()
    nodes.process()
    assert od.Cmd.SET_AXIS_STATE not in nodes.cmds(0)


def test_receive_error_in_rx_thread_marks_bus_down_and_reopens():
    ch = fresh_channel()
    nodes = FakeODrives(ch)
    clock = Clock()
    m = DiffDriveMotors(ROBOT, CanConfig(channel=ch), clock=clock, threaded_rx=True)
    try:
        m.start()
        bus = m.bus
        bus.shutdown()  # the rx thread's recv now raises
        deadline = time.monotonic() + 5.0
        while m._rx_thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not m._rx_thread.is_alive()
        assert not m.command(0.1, 0.0) and not m.bus_ok and "receive failed" in m.bus_error
        clock.t = m.next_reopen_t
        m.feed()
        assert m.bus_ok and m.bus is not bus and m._rx_thread.is_alive()
        nodes.process()
        assert od.Cmd.SET_AXIS_STATE in nodes.cmds(0)
    finally:
        m.close()
        nodes.close()
