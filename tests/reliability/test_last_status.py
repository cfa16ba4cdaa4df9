"""The runtime's last hdlrm/status is the shutdown's own: a periodic status built just before the stop and put
just after it must not end the stream (a recorder, a monitor) saying "driving"."""

from __future__ import annotations

import threading
import time

from helpers.odrive_node import fresh_channel
from helpers.onnx_policy import write_policy

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.control.loop import Lifecycle
from hdlrm.runtime.node import ZenohRuntime
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m


class _Sd:
    def ready(self, status: str = "") -> None: ...
    def watchdog(self) -> None: ...
    def stopping(self) -> None: ...
    def watchdog_period_s(self) -> None:
        return None


def test_a_periodic_status_caught_by_the_stop_goes_out_before_the_last_one(tmp_path) -> None:
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx"))
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [], []
    cfg.can.channel = fresh_channel("laststatus")
    cfg.control.status_period_s = 0.05
    sent: list[str] = []
    armed, held, release = threading.Event(), threading.Event(), threading.Event()

    class Runtime(ZenohRuntime):
        def open(self) -> None:
            super().open()
            pub = self._status_pub
            assert pub is not None
            put = pub.put

            def slow_put(msg: m.String) -> None:
                # the watchdog thread's periodic status, built while driving, held just before it goes out
                if armed.is_set() and threading.current_thread().name == "hdlrm-watchdog" and not held.is_set():
                    held.set()
                    release.wait(5)  # until the test lets it go, after the stop began
                sent.append(m.parse_status(msg)["state"])
                put(msg)

            pub.put = slow_put  # type: ignore[method-assign]

    rt = Runtime(policy, cfg, sd=_Sd())
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    try:
        end = time.monotonic() + 20
        while rt.status_published < 2 and time.monotonic() < end:
            time.sleep(0.01)
        assert rt.status_published >= 2
        armed.set()
        assert held.wait(5)  # a periodic status is on its way out
        stop.set()  # the runtime closes: zero, IDLE, its last status
        end = time.monotonic() + 5
        while rt.loop.state != Lifecycle.SHUTDOWN and time.monotonic() < end:
            time.sleep(0.005)
        time.sleep(0.2)  # the last status, unless it waits for the one on its way, has gone out by now
        release.set()
    finally:
        stop.set()
        release.set()
        th.join(10)
    assert not th.is_alive()
    assert sent[-1] == "shutdown", sent[-3:]
    n = rt.status_published
    rt.publish_status()  # nothing after the last one
    assert rt.status_published == n and sent[-1] == "shutdown"
