"""Each safety rule of the control loop, on a real virtual CAN bus with the test playing the ODrives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.loop_rig import goal_msg, make_rig, odom_msg, rig_with_goal, scan_msg
from helpers.onnx_policy import default_metadata

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.control.safety import CollisionGuard, SafetyMonitor, apply_stops, is_stale
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.ros2.messages import Bool


@pytest.fixture
def rig(tmp_path):
    yield from rig_with_goal(tmp_path)


def _moving(res) -> bool:
    return res.v != 0.0 or res.omega != 0.0


def test_drives_when_everything_is_fresh(rig):
    res = rig.step()
    assert res.reasons == [] and (res.v, res.omega) == (0.4, 0.0) and res.sent
    left, right = rig.wheel_vel()
    robot = rig.loop.cfg.robot  # the shipped robot: wheel 0.05 m, gear ratio 10
    expected = 0.4 / (2 * math.pi * robot.wheel_radius_m) * robot.gear_ratio
    assert left == pytest.approx(expected, rel=1e-6) and right == pytest.approx(-left)
    assert rig.cmd_vel[-1][:2] == (0.4, 0.0)


def test_stale_scan_stops_via_watchdog(rig):
    assert _moving(rig.step())
    rig.clock.t += 0.25  # < 3 periods (0.3 s): still fine
    rig.loop.tick()
    assert rig.loop.last.v == 0.4
    rig.clock.t += 0.1
    rig.loop.tick()
    rig.nodes.process()
    assert rig.loop.last.reasons == ["stale_scan"] and rig.wheel_vel() == (0.0, 0.0)
    assert rig.loop.status()["safety_stops"]["stale_scan"] == 1
    assert _moving(rig.step())  # a fresh scan resumes


def test_no_scan_at_start_is_a_stop(tmp_path):
    r = make_rig(tmp_path)
    try:
        r.advance(0.5)
        assert r.loop.last.reasons == ["no_scan"]
    finally:
        r.close()


def test_stale_and_missing_odom(tmp_path):
    r = make_rig(tmp_path)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        r.clock.t += 0.03
        res = r.loop.on_scan(scan_msg())
        assert "no_odom" in res.reasons and not _moving(res)
        assert _moving(r.step())
        r.advance(0.31)
        res = r.loop.on_scan(scan_msg())  # odom last arrived 0.31 s ago
        assert res.reasons == ["stale_odom"] and not _moving(res)
    finally:
        r.close()


def test_no_goal_and_goal_reached(tmp_path):
    r = make_rig(tmp_path)
    try:
        assert r.step().reasons == ["no_goal"]
        r.loop.on_goal(goal_msg(1.0, 0.0))
        assert _moving(r.step(odom=odom_msg(x=0.0)))
        res = r.step(odom=odom_msg(x=0.8))  # 0.2 m away < tolerance 0.25
        assert res.reasons == ["goal_reached"] and not _moving(res)
        res = r.step(odom=odom_msg(x=0.5))  # latched: drifting away does not restart
        assert res.reasons == ["goal_reached"]
        r.loop.on_goal(goal_msg(3.0, 0.0))
        assert _moving(r.step(odom=odom_msg(x=0.5)))
    finally:
        r.close()


def test_estop_sends_estop_frames_until_released(rig):
    assert _moving(rig.step())
    rig.nodes.process()
    rig.loop.on_estop(Bool(True))
    rig.nodes.process()
    for n in (0, 1):
        assert rig.nodes.cmds(n)[-1] == od.Cmd.ESTOP
    res = rig.step()
    assert "estop" in res.reasons and not _moving(res)
    n_vel = rig.nodes.cmds(0).count(od.Cmd.SET_INPUT_VEL)
    estops = rig.nodes.cmds(0).count(od.Cmd.ESTOP)
    for _ in range(5):  # 0.25 s of watchdog ticks: Estop repeated every 0.1 s, no velocity commands
        rig.clock.t += 0.05
        rig.loop.tick()
    rig.nodes.process()
    assert rig.nodes.cmds(0).count(od.Cmd.ESTOP) >= estops + 2
    assert rig.nodes.cmds(0).count(od.Cmd.SET_INPUT_VEL) == n_vel
    rig.loop.on_estop(b"\x00\x01\x00\x00\x00")  # CDR std_msgs/Bool false
    rig.nodes.process()
    assert rig.nodes.cmds(0)[-4:] == [
        od.Cmd.CLEAR_ERRORS,
        od.Cmd.SET_CONTROLLER_MODE,
        od.Cmd.SET_INPUT_VEL,
        od.Cmd.SET_AXIS_STATE,
    ]
    assert _moving(rig.step())
    assert rig.loop.status()["safety_stops"]["estop"] == 1


def test_estop_zero_mode_keeps_axes_armed(tmp_path):
    cfg = RuntimeConfig()
    cfg.safety.estop_mode = "zero"
    r = make_rig(tmp_path, cfg)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        r.step()
        r.loop.on_estop(Bool(True))
        res = r.step()
        assert res.reasons == ["estop"] and r.wheel_vel() == (0.0, 0.0)
        assert od.Cmd.ESTOP not in r.nodes.cmds(0)
    finally:
        r.close()


def _guard_only() -> RuntimeConfig:
    """The collision guard on its own: the shield (on by default) would pick another action before the
    guard sees the policy's; the two together are tested in test_shield.py / test_control_loop.py."""
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    return cfg


def test_collision_guard_forward_keeps_rotation(tmp_path):
    r = make_rig(tmp_path, _guard_only(), prefer=(0.4, 1.0))
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        res = r.step(scan=scan_msg(obstacle=(0.0, 0.3)))
        assert res.reasons == ["collision_guard"] and (res.v, res.omega) == (0.0, 1.0)
        res = r.step(scan=scan_msg(obstacle=(math.pi, 0.2)))  # behind: irrelevant when driving forward
        assert res.reasons == [] and res.v == 0.4
        res = r.step(scan=scan_msg(obstacle=(math.radians(60), 0.2)))  # outside the 30-degree cone
        assert res.reasons == []
    finally:
        r.close()


def test_collision_guard_in_reverse(tmp_path):
    meta = default_metadata(actions=((0.0, 0.0), (-0.2, 0.0), (0.3, 0.0)))
    cfg = _guard_only()
    r = make_rig(tmp_path, cfg, prefer=(-0.2, 0.0), meta=meta)
    try:
        r.loop.on_goal(goal_msg(-5.0, 0.0))
        assert r.step(scan=scan_msg(obstacle=(0.0, 0.2))).v == -0.2  # obstacle ahead, backing away
        res = r.step(scan=scan_msg(obstacle=(math.pi, 0.2)))
        assert res.reasons == ["collision_guard"] and res.v == 0.0
        # a 270-degree LiDAR cannot see behind: reversing is refused as unseen
        front = scan_msg(n=540, angle_min=-0.75 * math.pi, span=1.5 * math.pi)
        assert r.step(scan=front).reasons == ["collision_guard"]
    finally:
        r.close()
    cfg2 = _guard_only()
    cfg2.safety.unseen_is_blocked = False
    r = make_rig(tmp_path, cfg2, prefer=(-0.2, 0.0), meta=meta)
    try:
        r.loop.on_goal(goal_msg(-5.0, 0.0))
        assert r.step(scan=scan_msg(n=540, angle_min=-0.75 * math.pi, span=1.5 * math.pi)).v == -0.2
    finally:
        r.close()


def test_laserscan_conventions_nan_inf_out_of_range(rig):
    """REP 117: +inf = no return (free up to range_max); -inf = closer than range_min (an obstacle);
    NaN and finite values outside [range_min, range_max] = invalid, never free space."""
    s = scan_msg()
    ang = s.angle_min + s.angle_increment * np.arange(len(s.ranges))
    ahead = np.abs(ang) < math.radians(10)
    s.ranges[ahead] = np.inf  # 'no return' ahead: free
    res = rig.step(scan=s)
    assert res.reasons == [] and res.v == 0.4
    assert rig.loop.status()["invalid_beams"] == 0
    for bad in (np.nan, 50.0, 0.05, -1.0):  # erroneous, beyond range_max, below range_min, negative
        s.ranges[ahead] = bad
        res = rig.step(scan=s)
        assert res.v == 0.0  # no forward motion toward what the sensor could not measure
        assert res.reasons == ["collision_guard"] or res.v_policy == 0.0  # (a shield may already slow down)
        assert rig.loop.status()["invalid_beams"] == int(ahead.sum())
    s.ranges[ahead] = -np.inf  # closer than the sensor can measure: an obstacle at range_min
    res = rig.step(scan=s)
    assert res.v == 0.0 and (res.reasons == ["collision_guard"] or res.v_policy == 0.0)
    assert rig.loop.status()["invalid_beams"] == 0
    # the policy input: the bins ahead read range_min (-inf) here; after invalid beams they held their last
    # valid reading while fresh (see test_input_validation.py)
    frame = rig.loop.history._frames[-1][1]
    assert frame.min() == pytest.approx(0.1 / 10.0) and frame.max() == pytest.approx(0.5)


def test_malformed_payloads_are_counted_and_dropped(rig):
    assert _moving(rig.step())
    for fn in (rig.loop.on_scan, rig.loop.on_odom, rig.loop.on_goal):
        fn(b"\x00\x01\x00\x00garbage")
        fn(b"")
    bad = scan_msg()
    bad.angle_increment = 0.0
    rig.loop.on_scan(bad)
    bad = scan_msg()
    bad.range_max = float("nan")
    rig.loop.on_scan(bad)
    bad = scan_msg()
    bad.ranges = np.zeros(0, np.float32)
    rig.loop.on_scan(bad)
    rig.loop.on_odom(odom_msg(x=float("nan")))
    st = rig.loop.status()
    assert st["rejected"] == {"scan": 5, "odom": 3, "goal": 2}
    assert rig.loop.last.v == 0.4  # dropped, not acted on
    assert _moving(rig.step())  # the loop is alive
    # the estop topic is the exception: what cannot be read there engages (tests/runtime/test_estop_unreadable.py)
    assert rig.loop.on_estop(b"\xff") and rig.loop.estop_active
    assert "estop" not in rig.loop.status()["rejected"] and not _moving(rig.step())


def test_foreign_scan_layouts_are_resampled_not_rejected(rig):
    for n, amin, span in ((1080, -0.75 * math.pi, 1.5 * math.pi), (90, 0.0, 2 * math.pi), (720, -math.pi, 2 * math.pi)):
        res = rig.step(scan=scan_msg(n=n, angle_min=amin, span=span))
        assert res.action >= 0 and res.reasons == []
    assert rig.loop.rejected == {}


def test_deadline_misses_stop_after_n_consecutive(tmp_path):
    r = make_rig(tmp_path)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        r.loop.perf_clock = lambda: 500.0  # frozen latency clock: each cycle's latency is exactly dt

        def late(dt=0.02):
            r.clock.t += 1 / 30
            r.loop.on_odom(odom_msg())
            res = r.loop.on_scan(scan_msg(), perf_arrival=500.0 - dt)  # arrived dt ago
            r.nodes.process()
            return res

        assert late().deadline_miss and late().v == 0.4  # 2 misses: still driving
        res = late()
        assert res.deadline_miss and res.reasons == ["deadline_misses"] and r.wheel_vel() == (0.0, 0.0)
        assert "deadline_misses" in late().reasons  # stays stopped while late
        res = late(0.0)  # on time: counted, the stop is lifted for the next cycle
        assert not res.deadline_miss and "deadline_misses" in res.reasons
        assert late(0.0).v == 0.4
        st = r.loop.status()["latency"]
        assert st["deadline_misses"] == 4 and st["consecutive_misses"] == 0
    finally:
        r.close()


def test_axis_error_stops_and_is_reported(rig):
    assert _moving(rig.step())
    rig.nodes.axes[0].error = od.AxisError.DRV_FAULT
    rig.nodes.send_heartbeat(0)
    rig.nodes.send_heartbeat(1)
    rig.loop.tick()
    res = rig.step()
    assert res.reasons == ["axis_error"] and not _moving(res)
    assert rig.loop.status()["can"]["nodes"]["left"]["axis_error"] == "DRV_FAULT"


def test_can_bus_loss_is_reported_and_survived(rig):
    assert _moving(rig.step())
    rig.motors.bus.shutdown()
    res = rig.step(dt=0.1)  # a control period later: the command is due at once (not rate-limited) and fails
    assert "can_bus_error" in rig.step().reasons and not res.sent
    assert not rig.loop.status()["can"]["bus_ok"]
    rig.clock.t += 0.2
    rig.loop.tick()  # reopen + re-arm
    assert rig.motors.bus_ok
    assert _moving(rig.step())


def test_shutdown_zero_then_idle(rig):
    rig.step()
    rig.nodes.process()
    rig.loop.shutdown()
    rig.nodes.process()
    for n in (0, 1):
        assert rig.nodes.cmds(n)[-2:] == [od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
        assert rig.nodes.axes[n].input_vel == 0.0 and rig.nodes.axes[n].state == od.AxisState.IDLE
    assert rig.loop.on_scan(scan_msg()).reasons == ["shutdown"]


def test_pure_rule_helpers():
    assert is_stale(10.0, None, 1.0) and is_stale(10.0, 8.9, 1.0) and not is_stale(10.0, 9.5, 1.0)
    assert apply_stops(0.4, 1.0, []) == (0.4, 1.0)
    assert apply_stops(0.4, 1.0, ["collision_guard"]) == (0.0, 1.0)
    assert apply_stops(0.4, 1.0, ["collision_guard", "stale_odom"]) == (0.0, 0.0)
    g = CollisionGuard(0.5, 30.0)
    ranges = np.full(360, np.inf, np.float32)
    assert not g.blocked(ranges, -math.pi, 2 * math.pi / 360, 0.3)
    ranges[180] = 0.4  # straight ahead
    assert g.blocked(ranges, -math.pi, 2 * math.pi / 360, 0.3) and not g.blocked(
        ranges, -math.pi, 2 * math.pi / 360, -0.3
    )
    assert not g.blocked(ranges, -math.pi, 2 * math.pi / 360, 0.0)
    mon = SafetyMonitor()
    mon.update(["a"], 1.0)
    mon.update(["a"], 2.0)
    mon.update([], 3.0)
    mon.update(["a", "b"], 4.0)
    assert mon.counts == {"a": 2, "b": 1}


def test_lidar_yaw_rotates_model_input_and_guard(tmp_path):
    cfg = _guard_only()
    cfg.safety.lidar_yaw_rad = math.pi  # LiDAR mounted backwards: its 0 rad looks behind the robot
    r = make_rig(tmp_path, cfg)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        res = r.step(scan=scan_msg(obstacle=(math.pi, 0.3)))  # sensor's "behind" = robot's front
        assert res.reasons == ["collision_guard"]
        frame = r.loop.history._frames[-1][1]
        centre = len(frame) // 2  # model bin at robot bearing 0
        assert frame[centre] == pytest.approx(0.3 / 10.0, rel=1e-5) and frame[0] == pytest.approx(0.5)
    finally:
        r.close()
