"""An unreadable estop sample engages without waiting for the loop's state lock: the Estop frames go out
under the motors' send lock only, as for a readable ``true`` (ControlLoop.on_estop's rule). The state lock
is held by the watchdog tick, status and the input callbacks; counting the sample first made the engage
wait behind whichever of them held it.

Deterministic: a thread holds ``_state_lock`` (as a tick or a status request would) while another delivers
an undecodable estop sample; the axes must be estopped before the lock is released."""

from __future__ import annotations

import threading
import time

import pytest
from helpers.loop_rig import goal_msg, make_rig


@pytest.fixture
def rig(tmp_path):
    r = make_rig(tmp_path)
    yield r
    r.close()


@pytest.mark.parametrize("deliver", ["decode", "oversize"])
def test_unreadable_estop_engages_while_the_state_lock_is_held(rig, deliver):
    loop = rig.loop
    loop.on_goal(goal_msg(5.0, 0.0))
    rig.step()
    holding = threading.Event()
    engaged_while_held: list[bool] = []

    def lock_holder() -> None:
        with loop._state_lock:
            holding.set()
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not (loop.estop_active and rig.motors.estopped):
                time.sleep(0.001)
            engaged_while_held.append(loop.estop_active and rig.motors.estopped)

    holder = threading.Thread(target=lock_holder)
    holder.start()
    assert holding.wait(5)
    if deliver == "decode":
        sender = threading.Thread(target=loop.on_estop, args=(b"\xff",))
    else:
        sender = threading.Thread(target=loop.on_estop_unreadable, args=("oversize: 9999 bytes",))
    sender.start()
    holder.join(5)
    sender.join(5)
    assert not sender.is_alive()
    assert engaged_while_held == [True], "the unreadable estop waited for the state lock"
    assert loop.estop_unreadable == 1 and loop.status()["estop"] is True
