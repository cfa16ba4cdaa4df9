"""The recorder on its own and on the robot path: ROS 2 definitions, rotation, failures that must not reach the
robot (unwritable path, full disk, full queue), ZenohRuntime with [record], SIGTERM closing the file."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")

from helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg  # noqa: E402
from helpers.odrive_node import FakeODrives, fresh_channel  # noqa: E402
from helpers.onnx_policy import action_index, default_metadata, write_policy  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from hdlrm.runtime.config import RuntimeConfig  # noqa: E402
from hdlrm.runtime.recording.mcap_file import mcap_sink_factory, read_file, read_recording, recording_files  # noqa: E402
from hdlrm.runtime.recording.recorder import Recorder  # noqa: E402
from hdlrm.runtime.recording.replay import replay  # noqa: E402
from hdlrm.runtime.ros2 import messages as m  # noqa: E402
from hdlrm.runtime.ros2.msg_definitions import definition  # noqa: E402


def _decoder(ros_type: str):
    schema = Schema(id=1, name=ros_type, encoding="ros2msg", data=definition(ros_type).encode())
    return DecoderFactory().decoder_for("cdr", schema)


def _image() -> m.Image:
    return m.Image.from_array(np.arange(12, dtype=np.uint8).reshape(2, 2, 3), "rgb8", m.Header(m.Time(3, 4), "cam"))


SAMPLES = [
    scan_msg(n=16, r=2.5),
    odom_msg(1.5, -2.0, 0.3, 0.4, -0.1),
    goal_msg(4.0, 5.0),
    m.Bool(True),
    m.String('{"a": 1}'),
    m.twist_stamped(0.3, -0.7, 12.25, "base_link"),
    _image(),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda x: type(x).__name__)
def test_every_runtime_message_decodes_with_mcap_ros2_from_our_definition(msg):
    ros = _decoder(msg.ROS_TYPE)(msg.encode())
    if isinstance(msg, m.LaserScan):
        assert list(ros.ranges) == pytest.approx(list(msg.ranges)) and ros.range_max == pytest.approx(msg.range_max)
        assert ros.header.frame_id == msg.header.frame_id
    elif isinstance(msg, m.Odometry):
        p, q = ros.pose.pose, msg.pose.pose
        assert (p.position.x, p.position.y, p.orientation.z, p.orientation.w) == (
            q.position.x, q.position.y, q.orientation.z, q.orientation.w)
        assert ros.twist.twist.angular.z == msg.twist.twist.angular.z and len(ros.pose.covariance) == 36
        assert ros.child_frame_id == msg.child_frame_id
    elif isinstance(msg, m.PoseStamped):
        assert (ros.pose.position.x, ros.pose.position.y) == (4.0, 5.0)
    elif isinstance(msg, (m.Bool, m.String)):
        assert ros.data == msg.data
    elif isinstance(msg, m.TwistStamped):
        assert (ros.twist.linear.x, ros.twist.angular.z) == (0.3, -0.7)
        assert (ros.header.stamp.sec, ros.header.stamp.nanosec, ros.header.frame_id) == (12, 250_000_000, "base_link")
    elif isinstance(msg, m.Image):
        assert (ros.height, ros.width, ros.encoding, ros.step) == (2, 2, "rgb8", 6)
        assert bytes(ros.data) == bytes(range(12))


def test_the_definition_text_is_rosbag2_layout():
    text = definition("geometry_msgs/msg/PoseStamped")
    assert text.startswith("std_msgs/Header header\ngeometry_msgs/Pose pose\n")
    assert "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n" in text
    with pytest.raises(KeyError):
        definition("sensor_msgs/msg/PointCloud2")


def _scans(n: int, dt_ns: int = 33_333_333):
    rng = np.random.default_rng(0)
    for i in range(n):
        s = scan_msg(n=360)
        s.ranges = rng.uniform(0.5, 8.0, 360).astype(np.float32)  # incompressible enough to grow the file
        yield i * dt_ns + 10**9, s.encode()


def test_rotation_by_size_gives_complete_files_in_order(tmp_path):
    path = tmp_path / "run.mcap"
    sent = list(_scans(300))
    with Recorder(path, mcap_sink_factory(chunk_size=16 * 1024), max_bytes=100_000) as rec:
        for t, data in sent:
            rec.sample("scan", m.LaserScan, data, t)
    st = rec.status()
    assert st["state"] == "closed" and st["messages"] == 300 and st["dropped"] == 0
    files = recording_files(path)
    assert len(files) == st["files"] >= 3 and [f.name for f in files[:2]] == ["run_0.mcap", "run_1.mcap"]
    assert all(f.stat().st_size < 100_000 + 40_000 for f in files)
    parts = list(read_recording([path]))
    assert not any(p.truncated for p in parts)
    assert [p.metadata["file_index"] for p in parts] == [str(i) for i in range(len(parts))]
    got = [(x.log_time_ns - rec.epoch_offset_ns, x.data) for p in parts for x in p.messages]
    assert got == sent


def test_rotation_by_time(tmp_path):
    path = tmp_path / "t.mcap"
    with Recorder(path, mcap_sink_factory(), split_s=1.0, epoch_offset_ns=0) as rec:
        for t, data in _scans(60, dt_ns=50_000_000):  # 3 s at 20 Hz
            rec.sample("scan", m.LaserScan, data, t)
    parts = list(read_recording([path]))
    assert [len(p.messages) for p in parts] == [20, 20, 20]
    assert all(p.messages[-1].log_time_ns - p.messages[0].log_time_ns < 10**9 for p in parts)


def _record_run(path, marker, keep, **kw):
    """One runtime start: a recording with ``keep_previous`` whose metadata names the run."""
    with Recorder(path, mcap_sink_factory(), keep_previous=keep, metadata={"run": marker}, **kw) as rec:
        for t, data in _scans(5):
            rec.sample("scan", m.LaserScan, data, t)
    assert rec.status()["state"] == "closed", rec.status()
    return rec


def _runs_of(folder):
    return sorted(p.metadata["run"] for f in sorted(folder.glob("*.mcap")) for p in read_recording([f]))


def test_a_restart_sets_the_previous_recording_aside_and_keeps_the_newest_runs(tmp_path):
    path = tmp_path / "run.mcap"
    for i in range(4):
        rec = _record_run(path, f"r{i}", keep=2)
        os.utime(path, (1_800_000_000 + i, 1_800_000_000 + i))  # distinct, ordered modification times
    # the latest run at path, the two before it set aside, the oldest deleted
    assert [p.metadata["run"] for p in read_recording([path])] == ["r3"]
    prev = sorted(tmp_path.glob("run.prev-*.mcap"))
    assert [p.name for p in prev] == ["run.prev-20270115T080001.000000Z.mcap", "run.prev-20270115T080002.000000Z.mcap"]
    assert [[x.metadata["run"] for x in read_recording([f])] for f in prev] == [["r1"], ["r2"]]
    assert rec.set_aside == [str(tmp_path / "run.prev-20270115T080002.000000Z.mcap")]
    assert _runs_of(tmp_path) == ["r1", "r2", "r3"]


def test_split_files_of_a_previous_run_are_set_aside_together(tmp_path):
    path = tmp_path / "run.mcap"
    _record_run(path, "a", keep=5, split_s=1e-9)  # every message opens a new file: run_0 ... run_4
    (tmp_path / "run_notes.mcap").write_bytes(b"not ours")  # no index: not part of the recording
    (tmp_path / "other.mcap").write_bytes(b"another recording")
    _record_run(path, "b", keep=5)  # this run does not rotate
    aside = sorted(tmp_path.glob("run.prev-*"))
    assert len(aside) == 5 and all(f.name.split("_")[-1][:-5].isdigit() for f in aside)
    base = aside[0].with_name(aside[0].name.rsplit("_", 1)[0] + ".mcap")  # not a file: its split files are
    assert {x.metadata["run"] for x in read_recording([base])} == {"a"}  # (they still replay from the base name)
    assert not list(tmp_path.glob("run_[0-9]*.mcap"))
    assert (tmp_path / "run_notes.mcap").read_bytes() == b"not ours"
    assert (tmp_path / "other.mcap").read_bytes() == b"another recording"


def test_keep_previous_zero_overwrites_and_leaves_runs_set_aside_before(tmp_path):
    path = tmp_path / "run.mcap"
    _record_run(path, "a", keep=2)
    _record_run(path, "b", keep=2)  # a set aside
    _record_run(path, "c", keep=0, split_s=1e-9)  # b deleted; c in split files
    _record_run(path, "d", keep=0)  # c's split files deleted, not left beside d
    assert _runs_of(tmp_path) == ["a", "d"]
    assert not list(tmp_path.glob("run_[0-9]*.mcap"))


def test_a_previous_run_that_cannot_be_set_aside_fails_the_recording_not_the_robot(tmp_path, monkeypatch):
    path = tmp_path / "run.mcap"
    _record_run(path, "a", keep=3)

    def refuse(self, target):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "rename", refuse)  # (as a read-only log folder does; root is not bound by modes)
    rec = Recorder(path, mcap_sink_factory(), keep_previous=3).start()
    rec.sample("scan", m.LaserScan, next(iter(_scans(1)))[1], 0)
    rec.close()
    st = rec.status()
    assert st["state"] == "failed" and "Permission denied" in st["error"]
    assert [x.metadata["run"] for x in read_recording([path])] == ["a"]  # not overwritten


def test_the_runtime_config_keeps_previous_runs_and_the_datasets_do_not(tmp_path):
    from hdlrm.runtime.recording.setup import recorder_for

    cfg = RuntimeConfig()
    assert cfg.record.keep_previous == 5
    assert recorder_for(cfg, None, sink_factory=mcap_sink_factory()).keep_previous == 5
    assert recorder_for(cfg, None, sink_factory=mcap_sink_factory(), keep_previous=0).keep_previous == 0


def test_an_unwritable_path_stops_the_recording_not_the_robot(tmp_path):
    (tmp_path / "a_file").write_text("")
    rig = make_rig(tmp_path)
    rec = Recorder(tmp_path / "a_file" / "x.mcap", mcap_sink_factory()).attach(rig.loop, rig.motors).start()
    try:
        rig.loop.on_goal(goal_msg(5.0, 0.0))
        results = [rig.step() for _ in range(20)]
        assert all(r.action >= 0 and r.sent for r in results)
        assert rig.wheel_vel()[0]  # the wheels were commanded
        deadline = time.monotonic() + 5
        while rec.status()["state"] != "failed" and time.monotonic() < deadline:
            time.sleep(0.01)
        st = rec.status()
        assert st["state"] == "failed" and "NotADirectoryError" in st["error"]
        rig.step()  # taps after the failure are no-ops
    finally:
        rec.close()
        rig.close()
    assert rec.status()["state"] == "failed"


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_a_full_disk_stops_the_recording_with_a_flag(tmp_path):
    rec = Recorder(Path("/dev/full"), mcap_sink_factory(chunk_size=4096)).start()
    for t, data in _scans(200):
        rec.sample("scan", m.LaserScan, data, t)
    deadline = time.monotonic() + 5
    while rec.status()["state"] != "failed" and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.close()
    st = rec.status()
    assert st["state"] == "failed" and "No space left" in st["error"]


class _SlowSink:
    """A sink that blocks until released (a stalled disk)."""

    def __init__(self, release: threading.Event):
        self.release, self.n = release, 0

    def write(self, channel, log_time_ns, data):
        self.release.wait()
        self.n += 1

    def size(self):
        return 0

    def close(self):
        pass


def test_a_stalled_writer_drops_and_counts_instead_of_blocking(tmp_path):
    release = threading.Event()
    sink = _SlowSink(release)
    rec = Recorder(tmp_path / "x.mcap", lambda p, meta: sink, queue_items=10).start()
    t0 = time.perf_counter()
    for t, data in _scans(100):
        rec.sample("scan", m.LaserScan, data, t)
    assert time.perf_counter() - t0 < 1.0  # functional, not a speed target: nothing waited on the sink
    st = rec.status()
    assert 89 <= st["dropped"] <= 90 and st["queued"] <= 10
    release.set()
    rec.close()
    assert sink.n == 100 - st["dropped"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_zenoh_runtime_records_inputs_outputs_decisions_and_can(tmp_path):
    from hdlrm.runtime.node import ZenohRuntime
    from hdlrm.runtime.policies.onnx_q import OnnxPolicy
    from hdlrm.runtime.transport.zenoh_transport import ZenohTransport

    meta = default_metadata()
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, prefer=action_index(meta, 0.4, 0.0)))
    port = _free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.namespace = [f"tcp/127.0.0.1:{port}"], [], "robot1"
    cfg.can.channel = fresh_channel("rec")
    cfg.can.log_file = str(tmp_path / "can.log")
    cfg.control.status_period_s = 0.1
    cfg.control.budget_ms = 1000.0
    cfg.record.path = str(tmp_path / "robot.mcap")
    cfg.record.split_s = 0.5  # rotated on the robot path; replay and the CAN check span the split files
    nodes = FakeODrives(cfg.can.channel)

    class Sd:
        def ready(self, s=""): pass
        def watchdog(self): pass
        def stopping(self): pass
        def watchdog_period_s(self): return None

    rt = ZenohRuntime(policy, cfg, sd=Sd())
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    peer = ZenohTransport([f"tcp/127.0.0.1:{port}"], namespace="robot1")
    statuses: list = []
    try:
        peer.open()
        peer.subscribe_latest("hdlrm/status", m.String, lambda r: statuses.append(m.parse_status(r.msg)))
        scan_pub, odom_pub = peer.publisher("scan", m.LaserScan), peer.publisher("odom", m.Odometry)
        goal_pub = peer.publisher("goal_pose", m.PoseStamped)
        for i in range(40):
            if i % 10 == 0:  # again now and then: the first may go out before the peers are matched
                goal_pub.put(goal_msg(5.0, 0.0))
            odom_pub.put(odom_msg(x=0.01 * i))
            scan_pub.put(scan_msg())
            nodes.process()
            time.sleep(1 / 30)
        deadline = time.monotonic() + 5
        while not (statuses and statuses[-1].get("recording", {}).get("messages", 0) > 100):
            assert time.monotonic() < deadline, statuses[-1:] if statuses else "no status"
            time.sleep(0.02)
        assert statuses[-1]["recording"]["state"] == "recording"
    finally:
        stop.set()
        th.join(10)
        peer.close()
        nodes.close()
    assert rt.recorder.status()["state"] == "closed"
    parts = list(read_recording([cfg.record.path]))
    assert len(parts) >= 2 and not any(p.truncated for p in parts)
    assert [Path(p.path).name for p in parts[:2]] == ["robot_0.mcap", "robot_1.mcap"]
    assert rt.recorder.status()["files"] == len(parts)
    rec = parts[0]
    rec.messages = [x for p in parts for x in p.messages]
    topics = {x.topic for x in rec.messages}
    assert topics >= {"/robot1/scan", "/robot1/odom", "/robot1/goal_pose", "/robot1/cmd_vel", "/robot1/hdlrm/status",
                      "/hdlrm/decision", "/hdlrm/can"}
    last_status = [x for x in rec.messages if x.topic == "/robot1/hdlrm/status"][-1]
    assert m.parse_status(last_status.data)["state"] == "shutdown"  # the stop's own status made it in
    can_frames = [x.json() for x in rec.messages if x.topic == "/hdlrm/can"]
    import can as pycan

    with pycan.CanutilsLogReader(cfg.can.log_file) as r:
        logged = sorted((f"{x.timestamp:f}", x.arbitration_id, bytes(x.data).hex()) for x in r)
    assert sorted((f"{f['timestamp']:f}", f["id"], f["data"]) for f in can_frames) == logged
    decisions = [x.json() for x in rec.messages if x.topic == "/hdlrm/decision"]
    assert any(d["smoothed"] for d in decisions)  # the default [smoother] ramped the start up
    report = replay([cfg.record.path])
    assert report["model"]["same"] and report["compared"] >= 20 and report["agreement"] == 1.0


def test_sigterm_closes_the_recording_cleanly(tmp_path):
    port = _free_port()
    meta = default_metadata()
    model = write_policy(tmp_path / "p.onnx", meta)
    cfg = tmp_path / "rt.toml"
    cfg.write_text(f'[zenoh]\nconnect = []\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                   f'[can]\ninterface = "virtual"\nchannel = "sigterm-{os.getpid()}"\n')
    out = tmp_path / "run.mcap"
    p = subprocess.Popen([sys.executable, "-m", "hdlrm.runtime.cli", "--model", str(model), "--config", str(cfg),
                          "--record", str(out), "-v"], stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while not any("runtime ready" in ln for ln in lines):
            assert p.poll() is None and time.monotonic() < deadline, "".join(lines)
            time.sleep(0.05)
        time.sleep(1.2)  # a few status messages
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) == 0
    finally:
        if p.poll() is None:
            p.kill()
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # a footer and a summary: the file was finished
    assert summary is not None and summary.statistics.message_count > 0
    rec = read_file(out)
    assert not rec.truncated and any(x.topic == "/hdlrm/status" for x in rec.messages)
    assert json.loads(rec.metadata["config"])["record"]["path"] == str(out)


def _message_classes():
    import inspect

    return [c for c in vars(m).values() if inspect.isclass(c) and issubclass(c, m.Message) and c is not m.Message]


@pytest.mark.parametrize("cls", _message_classes(), ids=lambda c: c.ROS_TYPE)
def test_every_message_class_has_a_definition_mcap_ros2_decodes(cls):
    """A type added to messages.py (plan, map, tf, ...) is recorded with a decodable schema, or this fails."""
    ros = _decoder(cls.ROS_TYPE)(cls().encode())
    assert type(ros).__name__ == cls.ROS_TYPE.rsplit("/", 1)[1]


def test_replay_reproduces_estop_goal_changes_bad_scans_and_stale_odometry(tmp_path):
    """A loop driven by hand in fake time, every input recorded as the transport would; the replay must agree
    on every cycle, including estop stops, a goal change (history reset), a corrupt scan and stale odometry."""
    rig = make_rig(tmp_path)
    cfg = rig.loop.cfg
    cfg.record.path = str(tmp_path / "hand.mcap")
    from hdlrm.runtime.recording.setup import recorder_for

    rec = recorder_for(cfg, rig.loop.policy, clock_ns=lambda: round(rig.clock.t * 1e9)).attach(rig.loop, rig.motors)
    rec.start()

    def feed(role, msg_or_bytes, handler, *args):
        data = msg_or_bytes if isinstance(msg_or_bytes, bytes) else msg_or_bytes.encode()
        rec.sample(getattr(cfg.topics, role), {"scan": m.LaserScan, "odom": m.Odometry, "goal": m.PoseStamped,
                                               "estop": m.Bool}[role], data, round(rig.clock.t * 1e9))
        return handler(data, *args, rig.clock.t) if args else handler(data, rig.clock.t)

    rng = np.random.default_rng(3)
    try:
        for i in range(120):
            rig.clock.t += 1 / 30
            if i in (0, 60):
                feed("goal", goal_msg(5.0 if i == 0 else -3.0, 2.0), rig.loop.on_goal)
            if i == 30:
                feed("estop", m.Bool(True), rig.loop.on_estop)
            if i == 40:
                feed("estop", m.Bool(False), rig.loop.on_estop)
            if not 80 <= i < 90:  # odometry goes quiet: stale_odom stops
                feed("odom", odom_msg(x=0.01 * i, yaw=0.02 * i, v=0.3), rig.loop.on_odom)
            scan = scan_msg(obstacle=(float(rng.uniform(-3, 3)), float(rng.uniform(0.2, 4.0))))
            feed("scan", b"\x00\x01\x00\x00garbage" if i == 100 else scan.encode(), rig.loop.on_scan)
            rig.nodes.process()
    finally:
        rec.close()
        rig.close()
    decisions = [x.json() for x in read_file(cfg.record.path).messages if x.topic == "/hdlrm/decision"]
    reasons = {r for d in decisions for r in d["reasons"]}
    assert {"estop", "stale_odom", "bad_scan"} <= reasons
    r = replay([cfg.record.path])
    assert r["compared"] == 120 and r["agreement"] == 1.0, r["first_divergence"]
