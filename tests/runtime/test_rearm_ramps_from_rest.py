"""After the drive re-arms while the robot drives (an axis rebooted and reports IDLE, can.rearm_idle_axes; axis
errors cleared with safety.stop_on_axis_error off), the setpoints are zero (arm() sends zero): the robot must
resume through the velocity smoother's acceleration limit, never jump from zero to cruise. The driver used to
re-send the last target right after the re-arm, and the loop's smoother, which ramps from its own last
command, still believed the robot was at cruise. Now the re-arm holds zero and withholds the first velocity
command after it (decided from the pre-re-arm ramp); the loop, told the command did not go out, restarts the
smoother from rest. An estop release already ramped from rest (the estop is a stop): checked here too."""

from __future__ import annotations

import pytest
from helpers.loop_rig import goal_rig, motor_rev_s, rig_with_goal

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.drivers.odrive import cansimple as od

STEP = 0.1  # the shipped policy's control period; the bundled robot's 1 m/s^2 gives 0.1 m/s per step


_rev_s = motor_rev_s


@pytest.fixture
def rig(tmp_path):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False  # the policy's 0.4 m/s as it is
    yield from rig_with_goal(tmp_path, cfg, smoother=None)  # the smoother as configured: on


def _cruise(rig, steps: int = 12) -> None:
    """Ramp up and drive on for > can.rearm_idle_after_s (1 s): a re-arm is allowed again."""
    for _ in range(steps):
        rig.step(STEP)
    assert rig.loop.last.v == pytest.approx(0.4) and rig.loop.last.sent


def _setpoints(rig, node: int, since: int) -> list[float]:
    return [p.vel_rev_s for c, p in rig.nodes.axes[node].log[since:] if c == od.Cmd.SET_INPUT_VEL]


def _assert_ramps_from_rest(setpoints: list[float]) -> None:
    """From the re-arm's zero, each setpoint changes by at most one step's acceleration (float32 on the wire)."""
    assert setpoints and setpoints[0] == 0.0
    limit = _rev_s(0.1) * (1 + 1e-5)
    for a, b in zip(setpoints, setpoints[1:], strict=False):
        assert abs(b - a) <= limit, setpoints


def test_rebooted_axis_rearm_resumes_through_the_smoother(rig):
    _cruise(rig)
    marks = {n: len(rig.nodes.axes[n].log) for n in (0, 1)}
    rig.nodes.axes[0].state = od.AxisState.IDLE  # the ODrive rebooted while driving: IDLE, no error
    rig.nodes.send_heartbeat(0)
    rig.clock.t += 0.02
    rig.loop.tick()  # the watchdog thread's feed(): re-arms
    rig.nodes.process()
    assert rig.nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL
    assert rig.wheel_vel() == (0.0, 0.0)  # the re-arm holds zero, no re-send of the old target
    first = rig.step(STEP)  # decided from the pre-re-arm ramp (0.4): withheld, the smoother restarts
    assert not first.sent and rig.wheel_vel() == (0.0, 0.0)
    vs = [rig.step(STEP).v for _ in range(5)]
    assert vs == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.4])
    for n in (0, 1):
        _assert_ramps_from_rest(_setpoints(rig, n, marks[n]))
    assert rig.wheel_vel()[0] == pytest.approx(_rev_s(0.4), rel=1e-6)


def test_rearm_between_smoothing_and_send_withholds_that_command(rig):
    """The re-arm runs on the watchdog thread: it can land after a cycle smoothed its command (from cruise)
    and before the cycle sends it. That command must not go out either."""
    _cruise(rig)
    motors = rig.motors
    marks = {n: len(rig.nodes.axes[n].log) for n in (0, 1)}
    real_command = motors.command

    def rearm_then_command(v: float, omega: float, **kw: bool) -> bool:
        rig.nodes.axes[0].state = od.AxisState.IDLE
        rig.nodes.send_heartbeat(0)
        motors.feed()  # the re-arm, between the cycle's smoothing and its send
        assert rig.nodes.process() and rig.nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL
        return real_command(v, omega, **kw)

    motors.command = rearm_then_command  # type: ignore[method-assign]
    try:
        res = rig.step(STEP)
    finally:
        motors.command = real_command  # type: ignore[method-assign]
    assert res.v == pytest.approx(0.4) and not res.sent and rig.wheel_vel() == (0.0, 0.0)
    assert rig.step(STEP).v == pytest.approx(0.1)
    for n in (0, 1):
        _assert_ramps_from_rest(_setpoints(rig, n, marks[n]))


def test_cleared_axis_error_rearm_resumes_through_the_smoother(tmp_path):
    """safety.stop_on_axis_error = false: the loop keeps commanding through an axis error; the re-arm after
    the error is cleared must not jump to the ramp the smoother kept building meanwhile."""
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    cfg.safety.stop_on_axis_error = False
    with goal_rig(tmp_path, cfg, smoother=None) as r:
        _cruise(r, steps=6)
        marks = {n: len(r.nodes.axes[n].log) for n in (0, 1)}
        r.nodes.axes[0].error = od.AxisError.WATCHDOG_TIMER_EXPIRED  # the axis faults (IDLE with an error)
        r.nodes.axes[0].state = od.AxisState.IDLE
        r.nodes.send_heartbeat(0)
        r.step(STEP)
        r.step(STEP)
        r.nodes.axes[0].error = 0  # an operator clears it
        r.nodes.send_heartbeat(0)
        r.clock.t += 0.02
        r.loop.tick()  # the driver sees the error cleared: re-arms
        r.nodes.process()
        assert r.nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL and r.wheel_vel() == (0.0, 0.0)
        r.step(STEP)
        vs = [r.step(STEP).v for _ in range(4)]
        assert vs == pytest.approx([0.1, 0.2, 0.3, 0.4])
        for n in (0, 1):
            # the error phase's setpoints (still 0.4 on the wire) precede the re-arm's zero
            sp = _setpoints(r, n, marks[n])
            _assert_ramps_from_rest(sp[sp.index(0.0):])


@pytest.mark.parametrize("mode", ["odrive", "zero"])
def test_estop_release_ramps_from_rest(tmp_path, mode):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    cfg.safety.estop_mode = mode
    with goal_rig(tmp_path, cfg, smoother=None) as r:
        _cruise(r, steps=5)
        r.loop.on_estop(b"\x00\x01\x00\x00\x01")
        r.step(STEP)
        r.nodes.process()
        marks = {n: len(r.nodes.axes[n].log) for n in (0, 1)}
        r.loop.on_estop(b"\x00\x01\x00\x00\x00")  # released: Clear_Errors + re-arm, or the hold dropped
        r.nodes.process()
        vs = [r.step(STEP).v for _ in range(5)]
        assert vs == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.4])
        for n in (0, 1):
            sp = _setpoints(r, n, marks[n])
            _assert_ramps_from_rest([0.0, *sp] if mode == "zero" else sp)
