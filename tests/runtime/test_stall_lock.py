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
from helpers.loop_rig import make_rig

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
