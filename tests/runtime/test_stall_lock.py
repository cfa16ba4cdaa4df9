"""The post-stall hold is read and cleared under the loop's state lock, the lock under which the watchdog
tick records a new stall (``_note_activity``). Without it, a cycle could read the old gap, the tick record a
new one, and the cycle clear the new one: the hold after the second stall would be lost.

Deterministic: a thread plays the tick, holding ``_state_lock`` while it records a new gap; the cycle's
``_stalled`` check must wait for it and then see the new gap. (Unlocked, the check runs through at once,
reads the old gap and returns False; only a check thread starved for the whole 0.2 s hold could hide that,
and that would make the test pass, never fail spuriously.)"""

from __future__ import annotations

import threading

import pytest
from helpers.loop_rig import make_rig, scan_msg

from hdlrm.runtime.control.loop import _Odom


@pytest.fixture
def rig(tmp_path):
    r = make_rig(tmp_path)
    yield r
    r.close()


def test_stalled_waits_for_the_tick_and_sees_its_new_gap(rig):
    loop = rig.loop
    loop._gap_until = 5.0  # the first stall's hold: samples after t = 5 are fresh
    fresh = _Odom(0.0, 0.0, 0.0, 0.0, 0.0, t=10.0)
    holding, checked = threading.Event(), threading.Event()
    result: list[bool] = []

    def tick_records_a_second_stall() -> None:
        with loop._state_lock:
            holding.set()
            checked.wait(0.2)  # the check must not complete meanwhile
            loop._gap_until = 20.0  # as _note_activity does for a new gap

    def cycle_checks() -> None:
        result.append(loop._stalled(10.0, fresh))
        checked.set()

    tick = threading.Thread(target=tick_records_a_second_stall)
    tick.start()
    assert holding.wait(5)
    cycle = threading.Thread(target=cycle_checks)
    cycle.start()
    tick.join(5)
    cycle.join(5)
    assert result == [True], "the check ran without the state lock and cleared the hold"
    assert loop._gap_until == 20.0  # the second stall's hold survives
    # samples after the second gap clear it
    assert loop._stalled(21.0, _Odom(0.0, 0.0, 0.0, 0.0, 0.0, t=21.0)) is False and loop._gap_until is None


class _PausedMidCycle:
    """Wraps a policy: the first ``pauses`` inferences take ``pause_s`` (the process stopped mid-cycle)."""

    def __init__(self, inner, clock, pause_s: float, pauses: int = 1):
        self.inner, self.clock, self.pause_s, self.pauses = inner, clock, pause_s, pauses

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def act(self, obs):
        if self.pauses > 0:
            self.pauses -= 1
            self.clock.t += self.pause_s  # nothing else runs meanwhile: no tick, no other cycle
        return self.inner.act(obs)


def test_a_command_worked_out_before_a_pause_is_not_sent_after_it(tmp_path):
    """SIGSTOP can land inside a cycle, after its samples were judged fresh and before its command is sent.
    The command must not go out after the pause as if nothing happened: the cycle notices the gap itself
    and holds the robot (``stall``) until samples that arrived after the gap."""
    from helpers.loop_rig import goal_msg, odom_msg

    from hdlrm.runtime.config import RuntimeConfig

    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    r = make_rig(tmp_path, cfg)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        assert r.step(0.1).v == 0.4
        r.loop.policy = _PausedMidCycle(r.loop.policy, r.clock, 1.0)
        r.clock.t += 0.1
        r.loop.on_odom(odom_msg())
        res = r.loop.on_scan(scan_msg())  # its inference "takes" 1 s
        r.nodes.process()
        assert res.v_policy == 0.4 and "stall" in res.reasons and (res.v, res.omega) == (0.0, 0.0)
        assert r.wheel_vel() == (0.0, 0.0) and r.loop.stalls == 1
        # samples that arrived right after the pause, within a period of it being noticed: still held
        r.clock.t += 0.05
        assert "stall" in r.step(0.0).reasons
        r.clock.t += 0.1
        assert r.step(0.0).v == 0.4  # fresh ones drive again
    finally:
        r.close()


def test_the_driver_never_sends_a_velocity_decided_longer_ago_than_the_stale_period(tmp_path):
    """Defence in depth for a thread stopped inside a send (e.g. the watchdog tick's feed, which re-sends the
    target): a non-zero target older than the loop's stale period goes out as zero, however it is sent."""
    from helpers.loop_rig import goal_msg

    r = make_rig(tmp_path)
    try:
        motors = r.motors
        assert motors.max_target_age_s == r.loop.stale_s == pytest.approx(0.3)  # set by the loop
        r.loop.on_goal(goal_msg(5.0, 0.0))
        r.step(0.1)
        r.motors.feed()
        r.nodes.process()
        assert r.wheel_vel()[0] > 0
        r.clock.t += 0.31  # no cycle and no tick for longer than the stale period: then the feed runs first
        motors.feed()
        r.nodes.process()
        assert r.wheel_vel() == (0.0, 0.0) and motors.health()["stale_targets_zeroed"] == 1
        assert motors.target_rev_s[0] > 0  # the target itself is kept: a fresh command replaces it
        r.clock.t += 0.01
        r.loop.tick()  # the loop notices the gap and holds the robot
        assert "stall" in r.loop.last.reasons
        # a fresh decision goes out as it is (at its next rate-limit slot; feed refreshes do not make a target fresh)
        r.clock.t += 0.1
        motors.command(0.2, 0.0)
        r.nodes.process()
        assert r.wheel_vel()[0] > 0
    finally:
        r.close()
