"""The estop path nothing blocks: a ControlLoop with real threads (cycles back to back, the watchdog tick, a
zenoh-like estop caller) on a python-can virtual bus, under the issue's loads scaled to CI.

Checked: every estop puts Estop frames on the bus (none waits for a running cycle), no Set_Input_Vel follows
an Estop frame until the release, a blocked cycle cannot hold the estop or the watchdog tick back, and only an
exact std_msgs/Bool ``false`` releases. Latency numbers at full scale: bench/bench_hostile.py.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable

import can
import numpy as np
import pytest
from helpers.hostile import (
    ESTOP_FALSE,
    ESTOP_FALSE_BAD_OPTIONS,
    ESTOP_FALSE_TRAILING,
    ESTOP_TRUE,
    big_scan_bytes,
    goal_bytes,
    hostile_layout_bytes,
    odom_bytes,
    odom_with_big_strings,
    scan_bytes,
)
from helpers.odrive_node import fresh_channel
from helpers.onnx_policy import action_index, default_metadata, write_policy

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.control.estop import EstopBool
from hdlrm.runtime.control.loop import ControlLoop
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors
from hdlrm.runtime.policies.onnx_q import OnnxPolicy

#: Generous: catches an estop that waits behind a cycle (the 2 MB layout held the old loop 3.8 s), not a
#: speed target (p99 <= 20 ms is measured by bench/bench_hostile.py).
BLOCKED_S = 0.25


class Recorder:
    """Every frame on the channel, as sent (virtual bus: timestamp = sender's time.time())."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is not None:
                self.frames.append(msg)

    def first(self, cmd: int, after: float, timeout: float) -> float | None:
        end = time.time() + timeout
        while time.time() < end:
            for f in list(self.frames):
                if f.timestamp >= after and od.split_id(f.arbitration_id)[1] == cmd:
                    return f.timestamp
            time.sleep(0.0005)
        return None

    def close(self) -> None:
        self._stop.set()
        self._th.join(2)
        self.bus.shutdown()


class Live:
    """A running loop: policy that drives forward, a watchdog thread, optional load threads."""

    def __init__(self, tmp_path, estop_mode: str = "odrive"):
        meta = default_metadata()
        self.policy = OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, prefer=action_index(meta, 0.4, 0.0)))
        cfg = RuntimeConfig()
        cfg.can.channel = fresh_channel("estop")
        cfg.safety.estop_mode = estop_mode
        cfg.control.budget_ms = 1000.0  # loaded cycles miss deadlines by design; not what is measured here
        self.rec = Recorder(cfg.can.channel)
        self.motors = DiffDriveMotors(cfg.robot, cfg.can, feed_period_s=cfg.control.watchdog_feed_period_s)
        self.loop = ControlLoop(self.policy, cfg, self.motors)
        self.loop.start()
        self.loop.on_goal(goal_bytes(50.0, 0.0))
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._watchdog, daemon=True)]
        self.load_calls = 0

    def _watchdog(self) -> None:
        while not self.stop.wait(0.02):
            self.loop.tick()

    def add_load(self, fn: Callable[[], None]) -> None:
        def run() -> None:
            while not self.stop.is_set():
                fn()
                self.load_calls += 1

        self.threads.append(threading.Thread(target=run, daemon=True))

    def __enter__(self) -> Live:
        for th in self.threads:
            th.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for th in self.threads:
            th.join(10)
        self.loop.shutdown()
        self.motors.close()
        self.rec.close()

    def drive(self) -> None:
        """Odometry then a normal scan: one cycle that commands forward motion."""
        self.loop.on_odom(odom_bytes())
        self.loop.on_scan(SCAN)

    def estops(self, n: int, seed: int = 0) -> list[float]:
        """n engage/release rounds; returns estop call -> first Estop frame (s), checking that no
        Set_Input_Vel is sent between that frame and the release."""
        rng = random.Random(seed)
        lat = []
        for _ in range(n):
            time.sleep(rng.uniform(0.01, 0.03))
            t0 = time.time()
            self.loop.on_estop(ESTOP_TRUE)
            t_frame = self.rec.first(od.Cmd.ESTOP, t0, timeout=5.0)
            assert t_frame is not None, "no Estop frame within 5 s"
            lat.append(t_frame - t0)
            time.sleep(rng.uniform(0.005, 0.02))  # cycles keep finishing while the estop is latched
            t_release = time.time()
            assert self.loop.on_estop(ESTOP_FALSE)
            late = [f for f in list(self.rec.frames) if t_frame < f.timestamp < t_release
                    and od.split_id(f.arbitration_id)[1] == od.Cmd.SET_INPUT_VEL]
            assert not late, f"{len(late)} Set_Input_Vel frames after the Estop frame"
        return lat


SCAN = scan_bytes()


def _summary(lat: list[float]) -> str:
    a = np.asarray(lat) * 1e3
    return f"p50 {np.percentile(a, 50):.2f} ms p99 {np.percentile(a, 99):.2f} ms max {a.max():.2f} ms"


def _repeat(call: Callable[[bytes], object], payload: bytes) -> Callable[[], None]:
    return lambda: call(payload) and None


LOADS: dict[str, Callable[[Live], Callable[[], None]]] = {
    # cycles back to back: what the scan thread does under a 10 kHz flood (the slot keeps the newest)
    "scan_flood": lambda live: live.drive,
    # 5 MB valid scans (the bench: 10-50 MB)
    "big_scans": lambda live: _repeat(live.loop.on_scan, big_scan_bytes(5)),
    # the 2 MB hostile layout (500k beams, angle_increment 1e-9)
    "hostile_layout": lambda live: _repeat(live.loop.on_scan, hostile_layout_bytes()),
    # 1 MB strings in odometry, next to a normal scan flood
    "odom_strings": lambda live: _repeat(live.loop.on_odom, odom_with_big_strings(1.0)),
}


@pytest.mark.parametrize("load", sorted(LOADS))
def test_estop_goes_out_under_load(tmp_path, load):
    live = Live(tmp_path)
    live.add_load(LOADS[load](live))
    if load == "odom_strings":
        live.add_load(live.drive)
    with live:
        time.sleep(0.2)
        lat = live.estops(12, seed=hash(load) & 0xFFFF)
        calls = live.load_calls
    print(f"{load}: {calls} load calls, estop -> Estop frame {_summary(lat)}")
    assert calls > 0
    assert max(lat) < BLOCKED_S, _summary(lat)


class _BlockingGuard:
    """Stands in for the collision guard and blocks inside the cycle (as a stuck inference would)."""

    def __init__(self, inner, gate: threading.Event, entered: threading.Event):
        self.inner, self.gate, self.entered = inner, gate, entered

    def __getattr__(self, name):
        attr = getattr(self.inner, name)
        if not callable(attr):
            return attr

        def blocking(*a, **kw):
            self.entered.set()
            self.gate.wait(10)
            return attr(*a, **kw)

        return blocking


@pytest.mark.parametrize("mode", ["odrive", "zero"])
def test_blocked_cycle_cannot_hold_back_estop_or_send_after_it(tmp_path, mode):
    live = Live(tmp_path, estop_mode=mode)
    with live:
        live.drive()
        gate, entered = threading.Event(), threading.Event()
        live.loop.guard = _BlockingGuard(live.loop.guard, gate, entered)
        cycle = threading.Thread(target=live.drive)
        cycle.start()
        assert entered.wait(5), "the cycle did not start"
        n_status = live.loop.status()["scans"]  # status does not wait for the cycle either
        t0 = time.time()
        live.loop.on_estop(ESTOP_TRUE)  # returns while the cycle is still blocked
        assert cycle.is_alive()
        if mode == "odrive":
            t_stop = live.rec.first(od.Cmd.ESTOP, t0, timeout=2.0)
        else:
            t_stop = live.rec.first(od.Cmd.SET_INPUT_VEL, t0, timeout=2.0)
        assert t_stop is not None
        ticks_before = live.motors.frames_sent
        time.sleep(0.15)  # the watchdog tick keeps feeding / repeating estop frames meanwhile
        assert live.motors.frames_sent > ticks_before
        gate.set()  # the cycle finishes after the estop with its forward command
        cycle.join(5)
        time.sleep(0.1)
        vels = [od.decode_set_input_vel(f).vel_rev_s for f in list(live.rec.frames)
                if f.timestamp >= t_stop and od.split_id(f.arbitration_id)[1] == od.Cmd.SET_INPUT_VEL]
        assert all(v == 0.0 for v in vels), vels  # odrive mode: none at all; zero mode: only zeros
        if mode == "odrive":
            assert vels == []
    assert n_status >= 1


def test_only_an_exact_false_releases(tmp_path):
    live = Live(tmp_path)
    with live:
        live.loop.on_estop(ESTOP_TRUE)
        for bad in (ESTOP_FALSE_TRAILING, ESTOP_FALSE_BAD_OPTIONS, ESTOP_FALSE + b"\x00" * 1_000_000,
                    ESTOP_FALSE + b"\x00\x00\x00", b"\x00\x00\x00\x00\x00"):  # padding; big-endian header
            live.loop.on_estop(bad)  # refused, or (undecodable) engaged again: never released
            assert live.loop.estop_active
        st = live.loop.status()
        assert st["estop"] and st["rejected"]["estop"] >= 1 and st["estop_unreadable"]["count"] >= 3
        assert "release ignored" in st["last_rejection"]
        # the transport path: EstopBool remembers whether the payload was exact (alignment padding decodes
        # as a Bool but is not the exact five bytes)
        assert not EstopBool.decode(ESTOP_FALSE + b"\x00\x00\x00").strict_release
        assert not live.loop.on_estop(EstopBool.decode(ESTOP_FALSE + b"\x00\x00\x00"))
        assert live.loop.estop_active
        assert live.loop.on_estop(EstopBool.decode(ESTOP_FALSE))
        assert not live.loop.estop_active
        # the same false with its XTypes end padding declared (options 00 03 + three zero bytes), as
        # CycloneDDS / zenoh-bridge-ros2dds send it, releases too; undeclared or non-zero padding does not
        live.loop.on_estop(ESTOP_TRUE)
        live.loop.on_estop(b"\x00\x01\x00\x03\x00\x00\x00\x01")  # non-zero padding: undecodable, engages
        assert live.loop.estop_active
        assert live.loop.on_estop(EstopBool.decode(b"\x00\x01\x00\x03\x00\x00\x00\x00"))
        assert not live.loop.estop_active
        # a sloppy `true` still engages: stopping is always safe
        assert live.loop.on_estop(ESTOP_TRUE + b"\x00\x00\x00")
        assert live.loop.estop_active
