"""A ZenohRuntime running in a thread against FakeODrives on a virtual CAN bus, with a real ONNX policy that
prefers driving straight ahead at 0.4 m/s (for end-to-end tests that watch what reaches the motors)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.node import ZenohRuntime
from hdlrm.runtime.policies.onnx_q import OnnxPolicy

from .odrive_node import FakeODrives, fresh_channel
from .onnx_policy import action_index, default_metadata, write_policy


def wait_until(pred: Callable[[], object], timeout: float = 5.0, step: float = 0.005) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


class FakeSd:
    def __init__(self) -> None:
        self.sent: list[str] = []

    def ready(self, status: str = "") -> None:
        self.sent.append("READY=1")

    def watchdog(self) -> None:
        self.sent.append("WATCHDOG=1")

    def stopping(self) -> None:
        self.sent.append("STOPPING=1")

    def watchdog_period_s(self) -> float:
        return 0.05


@dataclass
class RunningRuntime:
    rt: ZenohRuntime
    nodes: FakeODrives
    thread: threading.Thread
    stop: threading.Event
    sd: FakeSd
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def process(self) -> int:
        with self._lock:
            return self.nodes.process()

    def cmds_since(self, n_frames: int) -> list[tuple[int, int]]:
        """(node, cmd) of every CAN frame after the first ``n_frames`` (call process() first)."""
        return [od.parse(f)[:2] for f in self.nodes.frames[n_frames:]]

    def log_marks(self) -> dict[int, int]:
        return {n: len(ax.log) for n, ax in self.nodes.axes.items()}

    def moving_commands_since(self, marks: dict[int, int]) -> list[tuple[int, float]]:
        """(node, rev/s) of every non-zero Set_Input_Vel after ``marks`` (call process() first)."""
        return [(n, p.vel_rev_s) for n, ax in self.nodes.axes.items() for c, p in ax.log[marks[n]:]
                if c == od.Cmd.SET_INPUT_VEL and p.vel_rev_s != 0.0]

    def linear_commands_since(self, marks: dict[int, int]) -> list[float]:
        """Left minus right of each Set_Input_Vel pair after ``marks`` (> 0: forward, 0: turning in place)."""
        vel = {n: [p.vel_rev_s for c, p in ax.log[marks[n]:] if c == od.Cmd.SET_INPUT_VEL]
               for n, ax in self.nodes.axes.items()}
        return [a - b for a, b in zip(vel[0], vel[1], strict=False)]

    def forward_rev_s(self) -> float:
        """Left minus right wheel command (the right motor is mirrored): > 0 = driving forward."""
        a, b = self.nodes.axes[0].input_vel or 0.0, self.nodes.axes[1].input_vel or 0.0
        return a - b

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        self.nodes.close()
        assert not self.thread.is_alive(), "runtime did not stop"


def start_runtime(tmp_path, cfg: RuntimeConfig, smoother: bool | None = False) -> RunningRuntime:
    """``smoother``: off by default (the tests watch for the policy's 0.4 m/s at once); None = as ``cfg`` says."""
    if smoother is not None:
        cfg.smoother.enabled = smoother
    meta = default_metadata()
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, prefer=action_index(meta, 0.4, 0.0)))
    cfg.can.channel = fresh_channel("sec")
    cfg.control.status_period_s = 0.1
    cfg.control.budget_ms = 1000.0  # functional tests, not timing tests
    nodes = FakeODrives(cfg.can.channel)
    sd = FakeSd()
    rt = ZenohRuntime(policy, cfg, sd=sd)
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,), name="test-runtime")
    th.start()
    running = RunningRuntime(rt, nodes, th, stop, sd)
    if not wait_until(lambda: "READY=1" in sd.sent or not th.is_alive(), 15.0) or not th.is_alive():
        running.close()
        raise AssertionError("runtime did not become ready")
    return running


class Feeder:
    """Publishes odom + scan from ``make()`` at ``hz`` on its own thread while running."""

    def __init__(self, put: Callable[[], None], hz: float = 30.0):
        self._put, self._dt = put, 1.0 / hz
        self._done = threading.Event()
        self._th = threading.Thread(target=self._run, name="test-feeder")

    def _run(self) -> None:
        while not self._done.is_set():
            try:
                self._put()
            except Exception:  # noqa: BLE001 - the session is closing
                return
            time.sleep(self._dt)

    def __enter__(self) -> Feeder:
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._th.join(5)
