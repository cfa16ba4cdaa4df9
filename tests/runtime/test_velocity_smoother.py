"""The velocity smoother ([smoother], runtime/control/velocity_smoother.py): the commanded (v, omega) changes
by at most the robot's acceleration limits per control period; stops (estop, stale data, collision guard,
...) bypass it and go to zero at once. Unit tests of the stage, then through the real ControlLoop on a
python-can virtual bus with fake ODrives, in fake time."""

from __future__ import annotations

import math

import pytest
from helpers.loop_rig import goal_rig, motor_rev_s, odom_msg, rig_with_goal, scan_msg
from helpers.onnx_policy import action_index, default_metadata, write_policy

from hdlrm.runtime.config import RuntimeConfig, config_from_dict, load_config
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.control.velocity_smoother import VelocitySmoother
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.policies.onnx_q import OnnxPolicy

DEPLOY = "deploy/runtime.toml"


# --- the stage on its own ----------------------------------------------------------------------------------
def test_ramps_by_accel_times_dt_and_counts_limited_cycles():
    s = VelocitySmoother(1.0, 3.0, 0.1)
    outs = [s.command(0.8, 1.0, 0.1 * k) for k in range(1, 11)]
    assert [round(o.v, 9) for o in outs] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.8, 0.8]
    assert [round(o.omega, 9) for o in outs[:5]] == [0.3, 0.6, 0.9, 1.0, 1.0]
    assert [o.limited for o in outs] == [True] * 7 + [False] * 3
    assert s.limited_cycles == 7 and not s.last_limited


def test_step_is_rate_independent_and_capped_at_one_period():
    s = VelocitySmoother(1.0, 3.0, 0.1)
    s.command(0.8, 0.0, 0.0)  # 0.1 (first step: one period)
    assert s.command(0.8, 0.0, 1 / 30).v == pytest.approx(0.1 + 1 / 30)  # a 30 Hz scan: a third of a period's
    assert s.command(0.8, 0.0, 100.0).v == pytest.approx(0.2 + 1 / 30)  # a long pause allows one period only
    assert s.command(0.8, 0.0, 50.0).v == pytest.approx(0.2 + 1 / 30)  # clock backwards: no change


def test_stop_bypasses_and_the_next_command_ramps_from_rest():
    s = VelocitySmoother(1.0, 3.0, 0.1)
    for k in range(5):
        s.command(0.8, 1.0, 0.1 * k)
    s.stop(0.45)
    assert (s.v, s.omega) == (0.0, 0.0) and s.bypassed_stops == 1
    out = s.command(0.8, 1.0, 0.5)
    assert (out.v, out.omega) == pytest.approx((0.1, 0.3)) and out.limited
    s.stop(0.6)
    s.stop(0.7)  # already at rest: not a bypass
    assert s.bypassed_stops == 2


def test_linear_stop_zeroes_v_at_once_and_smooths_omega():
    s = VelocitySmoother(1.0, 3.0, 0.1)
    for k in range(5):
        s.command(0.5, 0.0, 0.1 * k)
    out = s.command(0.3, 1.0, 0.5, stop_linear=True)
    assert out.v == 0.0 and out.omega == pytest.approx(0.3)


def test_disabled_passes_commands_unchanged():
    s = VelocitySmoother(1.0, 3.0, 0.1, enabled=False)
    out = s.command(0.8, -1.5, 0.0)
    assert (out.v, out.omega, out.limited) == (0.8, -1.5, False) and s.limited_cycles == 0


def test_without_deceleration_limit_slowing_passes_but_reversing_does_not():
    s = VelocitySmoother(1.0, 3.0, 0.1, limit_deceleration=False)
    for k in range(6):
        s.command(0.5, 0.0, 0.1 * k)
    assert s.command(0.1, 0.0, 0.6).v == pytest.approx(0.1)  # at once
    assert s.command(-0.5, 0.0, 0.7).v == pytest.approx(0.0)  # reversing: one period's change
    assert s.command(-0.5, 0.0, 0.8).v == pytest.approx(-0.1)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_bad_limits_are_refused(bad):
    with pytest.raises(ValueError, match="positive"):
        VelocitySmoother(bad, 3.0, 0.1)


# --- configuration -----------------------------------------------------------------------------------------
def test_config_defaults_ranges_and_the_robot_as_ceiling():
    cfg = RuntimeConfig()
    assert cfg.smoother.enabled and cfg.smoother.limit_deceleration
    assert cfg.smoother.limits(cfg.robot) == (1.0, 3.0)  # 0 = the robot description's
    gentle = config_from_dict({"smoother": {"max_linear_accel_m_s2": 0.5}})
    assert gentle.smoother.limits(gentle.robot) == (0.5, 3.0)
    with pytest.raises(ConfigError, match=r"smoother.max_linear_accel_m_s2 = 2 exceeds the robot's"):
        config_from_dict({"smoother": {"max_linear_accel_m_s2": 2.0}})
    with pytest.raises(ConfigError, match=r"smoother.max_angular_accel_rad_s2.*range"):
        config_from_dict({"smoother": {"max_angular_accel_rad_s2": -1.0}})
    # a robot with higher limits allows more
    fast = config_from_dict({"robot": {"max_linear_accel_m_s2": 3.0}, "smoother": {"max_linear_accel_m_s2": 2.0}})
    assert fast.smoother.limits(fast.robot) == (2.0, 3.0)
    shipped = load_config(DEPLOY)
    assert shipped.smoother == RuntimeConfig().smoother


# --- in the control loop -----------------------------------------------------------------------------------
_rev_s = motor_rev_s


@pytest.fixture
def rig(tmp_path):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False  # the policy's choice as it is: these tests are about what follows it
    yield from rig_with_goal(tmp_path, cfg, smoother=None)  # as configured: on, the default


def _ramp_to_cruise(rig) -> None:
    for _ in range(4):
        rig.step(0.1)
    assert rig.loop.last.v == pytest.approx(0.4) and not rig.loop.last.smoothed


def test_the_loop_ramps_the_wheels_up_at_the_accel_limit(rig):
    vs, wheels = [], []
    for _ in range(6):
        res = rig.step(0.1)
        vs.append(res.v)
        wheels.append(rig.nodes.axes[0].input_vel)
        assert res.v_policy == 0.4 and res.reasons == []
    assert vs == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.4, 0.4])
    assert wheels == pytest.approx([_rev_s(v) for v in vs], rel=1e-6)  # what went out on the bus
    assert [c[0] for c in rig.cmd_vel[-6:]] == pytest.approx(vs)  # and on cmd_vel
    st = rig.loop.status()["smoother"]
    assert st["enabled"] and st["limited_cycles"] == 3 and st["limited"] is False
    assert st["max_linear_accel_m_s2"] == 1.0 and st["max_angular_accel_rad_s2"] == 3.0


def test_the_loop_reports_the_cycle_it_limited(rig):
    res = rig.step(0.1)
    assert res.smoothed and rig.loop.status()["smoother"]["limited"] is True


@pytest.mark.parametrize("mode", ["odrive", "zero"])
def test_estop_goes_to_zero_at_once(tmp_path, mode):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    cfg.safety.estop_mode = mode
    with goal_rig(tmp_path, cfg, smoother=None) as r:
        _ramp_to_cruise(r)
        marks = len(r.nodes.axes[0].log)
        r.loop.on_estop(b"\x00\x01\x00\x00\x01")
        r.nodes.process()
        after = [(c, p) for c, p in r.nodes.axes[0].log[marks:]]
        if mode == "odrive":
            assert after and after[0][0] == od.Cmd.ESTOP
        else:
            assert r.nodes.axes[0].input_vel == 0.0  # zero, not the ramp's 0.3
        assert not [p for c, p in after if c == od.Cmd.SET_INPUT_VEL and p.vel_rev_s != 0.0]
        res = r.step(0.1)
        assert (res.v, res.omega) == (0.0, 0.0) and not res.smoothed
        assert r.loop.status()["smoother"]["bypassed_stops"] == 1
        # released: ramps up again from rest, not from the 0.4 before the estop
        r.loop.on_estop(b"\x00\x01\x00\x00\x00")
        assert r.step(0.1).v == pytest.approx(0.1)


def test_stale_odometry_stops_at_once(rig):
    _ramp_to_cruise(rig)
    for _ in range(4):  # the scan keeps coming, odometry does not: stale after 3 periods
        rig.clock.t += 0.1
        res = rig.loop.on_scan(scan_msg())
    rig.nodes.process()
    assert res.reasons == ["stale_odom"] and (res.v, res.omega) == (0.0, 0.0)
    assert rig.nodes.axes[0].input_vel == 0.0


def test_dead_scanner_stops_at_once_from_the_watchdog_tick(rig):
    _ramp_to_cruise(rig)
    rig.advance(0.4)  # no scan for 0.4 s: the tick's stale-scan stop
    rig.nodes.process()
    assert rig.nodes.axes[0].input_vel == 0.0 and "stale_scan" in rig.loop.last.reasons
    res = rig.step(0.1)
    assert res.v == pytest.approx(0.1)  # from rest again


def test_collision_guard_zeroes_v_at_once(rig):
    _ramp_to_cruise(rig)
    res = rig.step(0.1, scan=scan_msg(obstacle=(0.0, 0.3)))
    assert res.reasons == ["collision_guard"] and res.v == 0.0  # not 0.3
    assert rig.nodes.axes[0].input_vel == 0.0


def test_guard_watches_the_direction_the_smoother_still_moves(tmp_path, rig):
    """The policy switches from 0.4 m/s forward to turning in place: the smoother slows over several
    periods, still moving forward. An obstacle ahead then blocks that motion at once, although the policy's
    own v = 0 has no cone to guard."""
    _ramp_to_cruise(rig)
    meta = default_metadata()
    turn = OnnxPolicy(write_policy(tmp_path / "turn.onnx", meta, prefer=action_index(meta, 0.0, 1.0)))
    rig.loop.policy = turn
    res = rig.step(0.1)
    assert res.v_policy == 0.0 and res.v == pytest.approx(0.3) and res.smoothed  # slowing, not stopped
    res = rig.step(0.1, scan=scan_msg(obstacle=(0.0, 0.3)))
    assert res.v_policy == 0.0 and res.reasons == ["collision_guard"] and res.v == 0.0
    assert res.omega == pytest.approx(0.6)  # the turn itself is still smoothed (0.3 rad/s per period)
    res = rig.step(0.1, scan=scan_msg(obstacle=(math.pi, 0.3)))  # behind: not the way it moves
    assert res.reasons == [] and res.v == 0.0


def test_disabled_sends_the_policy_command_at_once(tmp_path):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    cfg.smoother.enabled = False
    with goal_rig(tmp_path, cfg, smoother=None) as r:
        res = r.step(0.1)
        assert res.v == 0.4 and not res.smoothed
        assert r.loop.status()["smoother"] == {
            "enabled": False, "max_linear_accel_m_s2": 1.0, "max_angular_accel_rad_s2": 3.0,
            "limit_deceleration": True, "limited": False, "limited_cycles": 0, "bypassed_stops": 0}


def test_odometry_does_not_feed_the_smoother(rig):
    """Open loop: a measured velocity (here a wildly wrong one) does not change the ramp."""
    vs = [rig.step(0.1, odom=odom_msg(v=5.0)).v for _ in range(3)]
    assert vs == pytest.approx([0.1, 0.2, 0.3])
