"""The velocity smoother ramps from the last command the drive was actually given: a cycle whose command did
not go out (the axes not yet in closed loop, e.g. waiting for the ODrive watchdog's read-back with
can.require_hw_watchdog) restarts it from rest. Otherwise it ramps up while nothing moves and the first command
sent once the axes are armed jumps from standstill to cruise, past the acceleration limit."""

from __future__ import annotations

import pytest
from helpers.loop_rig import goal_msg, make_rig

from hdlrm.runtime.config import RuntimeConfig


def test_unsent_cycles_do_not_ramp_the_smoother(tmp_path):
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    cfg.can.require_hw_watchdog = "on"  # closed loop only after the watchdog read-back (feed() reads it)
    r = make_rig(tmp_path, cfg, smoother=None)
    try:
        assert not r.motors.armed
        r.loop.on_goal(goal_msg(5.0, 0.0))
        for _ in range(5):  # the policy drives, nothing is sent: the axes are not armed yet
            res = r.step(0.1)
            assert res.v_policy == 0.4 and res.reasons == [] and not res.sent
        r.motors.feed()  # the read-back arrives: closed loop
        r.nodes.process()
        assert r.motors.armed
        assert r.loop.status()["smoother"]["bypassed_stops"] == 0  # unsent commands are not stops
        res = r.step(0.1)
        assert res.sent and res.v == pytest.approx(0.1)  # one period's change from rest, not 0.4 at once
        assert r.step(0.1).v == pytest.approx(0.2)
    finally:
        r.close()
