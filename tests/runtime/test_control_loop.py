"""End to end: ZenohRuntime with real Zenoh sessions on tcp/127.0.0.1 (multicast off), a real virtual CAN bus
with the test playing the ODrives, a real ONNX policy; both key styles; malformed messages."""

from __future__ import annotations

import math
import threading
import time

import pytest
from helpers.loop_rig import goal_msg, odom_msg, scan_msg
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import action_index, default_metadata, write_policy
from helpers.ports import free_port
from helpers.runtime_rig import wait_until

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.node import ZenohRuntime
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport


class FakeSd:
    def __init__(self):
        self.sent = []

    def ready(self, status=""):
        self.sent.append("READY=1")

    def watchdog(self):
        self.sent.append("WATCHDOG=1")

    def stopping(self):
        self.sent.append("STOPPING=1")

    def watchdog_period_s(self):
        return 0.05


@pytest.mark.parametrize("key_style", ["bridge", "rmw_zenoh"])
def test_zenoh_runtime_end_to_end(tmp_path, key_style):
    meta = default_metadata()
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, prefer=action_index(meta, 0.4, 0.0)))
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [f"tcp/127.0.0.1:{port}"], []
    cfg.zenoh.key_style, cfg.zenoh.namespace, cfg.zenoh.domain_id = key_style, "robot1", 7
    cfg.can.channel = fresh_channel("e2e")
    cfg.control.status_period_s = 0.1
    # deadline behaviour is tested with injected times (test_safety); here a loaded CI machine must not
    # turn this functional test into a timing test
    cfg.control.budget_ms = 1000.0
    nodes = FakeODrives(cfg.can.channel)
    sd = FakeSd()
    rt = ZenohRuntime(policy, cfg, sd=sd)
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    peer = ZenohTransport([f"tcp/127.0.0.1:{port}"], key_style=key_style, namespace="robot1", domain_id=7)
    got_cmd: list = []
    got_status: list = []
    try:
        peer.open()
        peer.subscribe_latest("cmd_vel", m.TwistStamped, got_cmd.append)
        peer.subscribe_latest("hdlrm/status", m.String, lambda r: got_status.append(m.parse_status(r.msg)))
        scan_pub = peer.publisher("scan", m.LaserScan)
        odom_pub = peer.publisher("odom", m.Odometry)
        goal_pub = peer.publisher("goal_pose", m.PoseStamped)
        estop_pub = peer.publisher("estop", m.Bool)
        assert wait_until(lambda: "READY=1" in sd.sent)

        feeding = threading.Event()
        done = threading.Event()

        def feeder():  # a 30 Hz sensor, while `feeding` is set
            while not done.is_set():
                if feeding.is_set():
                    odom_pub.put(odom_msg())
                    scan_pub.put(scan_msg())
                time.sleep(1 / 30)

        feed_th = threading.Thread(target=feeder)
        feed_th.start()
        r = cfg.robot
        expected = 0.4 / (2 * math.pi * r.wheel_radius_m) * r.gear_ratio
        try:
            feeding.set()
            # a sample put before the peer has learnt of the runtime's subscriber is lost (zenoh delivers to the
            # routes it knows): the goal is put again until the runtime holds one (seen once in ~6 loaded runs)
            assert wait_until(lambda: (goal_pub.put(goal_msg(5.0, 0.0)), rt.loop.goal is not None)[1], 10.0)
            # the shipped default smooths: 0.1 m/s more per 0.1 s control period (1 m/s^2), so the first
            # commands ramp up and the policy's 0.4 m/s is reached a few periods later
            assert wait_until(lambda: (nodes.process(), nodes.axes[0].input_vel)[1], 10.0)
            assert 0 < nodes.axes[0].input_vel < expected
            at_speed = pytest.approx(expected, rel=1e-6)
            assert wait_until(lambda: (nodes.process(), nodes.axes[0].input_vel == at_speed)[1])
            assert nodes.axes[0].input_vel == pytest.approx(expected, rel=1e-6)
            assert nodes.axes[1].input_vel == pytest.approx(-expected, rel=1e-6)
            assert nodes.axes[0].state == od.AxisState.CLOSED_LOOP_CONTROL
            assert wait_until(lambda: any(r.msg.twist.linear.x == pytest.approx(0.4) for r in got_cmd))
            if key_style == "rmw_zenoh":
                assert got_cmd[-1].attachment is not None and got_cmd[-1].key.startswith("7/robot1/cmd_vel/")
            else:
                assert got_cmd[-1].key == "robot1/cmd_vel"

            # malformed payloads are counted and dropped; the loop keeps driving
            # (own publishers: one zenoh publisher must not be used from two threads at once)
            peer.publisher("scan", m.LaserScan).put_bytes(b"\x00\x01\x00\x00not a laser scan")
            peer.publisher("odom", m.Odometry).put_bytes(b"\x07")
            assert wait_until(
                lambda: (
                    got_status
                    and got_status[-1]["rejected"].get("scan_decode", 0) >= 1
                    and got_status[-1]["rejected"].get("odom_decode", 0) >= 1
                    and got_status[-1]["state"] == "driving"
                )
            )
            st = got_status[-1]
            assert st["last_action"]["v"] == pytest.approx(0.4)
            assert st["latency"]["cycles"] > 0 and st["latency"]["p99_ms"] is not None
            assert st["can"]["nodes"]["left"]["silent"]  # nobody sends heartbeats here: reported, not fatal
            nodes.process()
            assert nodes.axes[0].input_vel == pytest.approx(expected, rel=1e-6)

            # estop over Zenoh: Estop frames; released: re-armed and driving again
            estop_pub.put(m.Bool(True))
            assert wait_until(lambda: (nodes.process(), od.Cmd.ESTOP in nodes.cmds(0))[1])
            estop_pub.put(m.Bool(False))
            assert wait_until(lambda: (nodes.process(), od.Cmd.CLEAR_ERRORS in nodes.cmds(0))[1])
            assert wait_until(lambda: (nodes.process(), nodes.axes[0].input_vel)[1])
        finally:
            feeding.clear()
            done.set()
            feed_th.join()

        # dead sensor: no more scans -> the watchdog thread (not a next scan) commands zero
        assert wait_until(lambda: (nodes.process(), nodes.axes[0].input_vel == 0.0)[1], 5.0)
        assert wait_until(lambda: got_status[-1]["stop_reasons"] == ["stale_scan"])
        assert "WATCHDOG=1" in sd.sent
    finally:
        stop.set()
        th.join(10)
        peer.close()
    nodes.process()
    assert not th.is_alive()
    for n in (0, 1):  # shutdown: zero velocity, then IDLE
        assert nodes.cmds(n)[-2:] == [od.Cmd.SET_INPUT_VEL, od.Cmd.SET_AXIS_STATE]
        assert nodes.axes[n].input_vel == 0.0 and nodes.axes[n].state == od.AxisState.IDLE
    assert sd.sent[-1] == "STOPPING=1"
    nodes.close()


class _ScriptedScanSub:
    """Stands in for the scan subscription: hands out the given items, then raises ``end``."""

    superseded = 0

    def __init__(self, items, end: BaseException, on_end=None):
        self.items, self.end, self.on_end = list(items), end, on_end

    def recv(self, timeout=None):
        if self.items:
            return self.items.pop(0)
        if self.on_end is not None:
            self.on_end()
        raise self.end


class _Rcv:
    def __init__(self, msg):
        self.msg, self.arrival_ns, self.attachment = msg, time.monotonic_ns(), None


def test_scan_thread_survives_failing_cycles_and_stops_the_robot(tmp_path, caplog):
    """An exception in image intake or in a cycle is reported in one line and commands zero; the thread goes
    on with the next scan. A subscription that fails while not closing is logged, not silent."""
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx"))
    cfg = RuntimeConfig()
    cfg.can.channel = fresh_channel("scanth")
    nodes = FakeODrives(cfg.can.channel)
    from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors

    motors = DiffDriveMotors(cfg.robot, cfg.can, threaded_rx=False)
    rt = ZenohRuntime(policy, cfg, sd=FakeSd(), motors=motors)
    try:
        assert motors.start() and motors.command(0.4, 0.0)
        nodes.process()
        assert nodes.axes[0].input_vel != 0.0

        class BadImageSub:
            def try_take(self):
                raise RuntimeError("image decode exploded\nwith a second line")

        rt._image_subs = {"depth": BadImageSub()}
        seen = []

        def on_scan(msg, t=None, *, perf_arrival=None):
            seen.append(msg)

        rt.loop.on_scan = on_scan  # type: ignore[method-assign]
        rt._scan_sub = _ScriptedScanSub([_Rcv("s1")], RuntimeError("zenoh went away"))
        with caplog.at_level("ERROR", logger="hdlrm.runtime"):
            rt._scan_thread()  # returns: the subscription failed
        assert rt.loop.rejected["scan"] == 1 and seen == []
        assert rt.loop.rejected_kinds == {"scan/cycle_error": 1}  # the kind the loop's own cycle errors get
        assert rt.loop.last_rejection == "scan: cycle error: RuntimeError: image decode exploded with a second line"
        nodes.process()
        assert nodes.axes[0].input_vel == 0.0 and nodes.axes[1].input_vel == 0.0
        assert rt.loop.last.reasons == ["cycle_error"]  # a stop with its reason (and the smoother from rest)
        assert any("scan subscription failed" in r.getMessage() for r in caplog.records)

        # a good image intake and a good scan after a failing one still run; closing is not an error
        rt._image_subs = {}
        caplog.clear()
        rt._scan_sub = _ScriptedScanSub([_Rcv("s2"), _Rcv("s3")], RuntimeError("closed"), on_end=rt._stop.set)
        rt._scan_thread()
        assert seen == ["s2", "s3"]
        assert not any("scan subscription failed" in r.getMessage() for r in caplog.records)
    finally:
        motors.close()
        nodes.close()
