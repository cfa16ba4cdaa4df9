"""Real Zenoh sessions on tcp/127.0.0.1 (multicast scouting off) in both key styles."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh
from helpers.ports import free_port
from helpers.runtime_rig import wait_until

from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.ros2.keys import Attachment
from hdlrm.runtime.transport.zenoh_transport import Received, ZenohTransport, make_zenoh_config


def settle(value: Callable[[], int], quiet_s: float = 0.3, timeout: float = 5.0) -> None:
    """Wait until value() has not changed for quiet_s (lets samples still in flight arrive)."""
    end = time.monotonic() + timeout
    last, since = value(), time.monotonic()
    while time.monotonic() < end and time.monotonic() - since < quiet_s:
        time.sleep(0.02)
        if (v := value()) != last:
            last, since = v, time.monotonic()


def scan(i: int) -> m.LaserScan:
    return m.LaserScan(m.Header(m.Time(i, 0), "laser"), -1.0, 1.0, 0.5, 0.0, 0.0, 0.25, 10.0,
                       np.full(5, float(i), np.float32))


@pytest.fixture(params=["bridge", "rmw_zenoh"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohTransport(listen=[ep], key_style=request.param, namespace="bot")
    b = ZenohTransport(connect=[ep], key_style=request.param, namespace="bot")
    try:
        a.open()
        b.open()
        yield a, b
    finally:
        b.close()
        a.close()


def test_config_is_explicit_and_multicast_off() -> None:
    cfg = make_zenoh_config(["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7448"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(make_zenoh_config().get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(make_zenoh_config(listen=[]).get_json("listen/endpoints")) == []
    assert json.loads(make_zenoh_config(multicast=True).get_json("scouting/multicast/enabled")) is True
    with pytest.raises(ValueError, match="endpoint"):
        make_zenoh_config(["127.0.0.1:7447"])


def test_deploy_config_file_loads() -> None:
    cfg = make_zenoh_config(listen=[], config_file="deploy/zenoh.json5")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    cfg = make_zenoh_config(connect=["tcp/127.0.0.1:9000"], config_file="deploy/zenoh.json5")
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9000"]


def test_callback_pub_sub_counts_garbage(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    got: list[Received[m.LaserScan]] = []
    lock = threading.Lock()

    def on_scan(r: Received[m.LaserScan]) -> None:
        with lock:
            got.append(r)

    a.subscribe_latest("scan", m.LaserScan, on_scan)
    pub = b.publisher("scan", m.LaserScan)
    # zenoh declarations propagate asynchronously: publish until the first sample gets through
    assert wait_until(lambda: (pub.put(scan(0)), bool(got))[1])
    n0 = len(got)
    pub.put_bytes(b"\x00\x01\x00\x00garbage")
    pub.put_bytes(b"")
    before = time.monotonic_ns()
    pub.put(scan(7))
    assert wait_until(lambda: a.stats.decode_failures.get("scan", 0) == 2 and got[-1].msg.header.stamp.sec == 7)
    assert len(got) > n0
    last = got[-1]
    assert last.msg == scan(7)
    assert last.arrival_ns >= before
    assert last.topic == "scan"
    assert "truncated" in a.stats.last_decode_error["scan"] or "header" in a.stats.last_decode_error["scan"]
    if a.key_style == "bridge":
        assert last.key == "bot/scan" and last.attachment is None
    else:
        assert last.key == f"0/bot/scan/{m.LaserScan.DDS_TYPE}/{m.LaserScan.TYPE_HASH}"
        assert isinstance(last.attachment, Attachment)
        assert last.attachment.gid == pub.attachments.gid  # type: ignore[union-attr]
        seqs = [r.attachment.sequence_number for r in got]  # type: ignore[union-attr]
        assert seqs == sorted(seqs) and seqs[-1] == pub.attachments.next_sequence - 1  # type: ignore[union-attr]
    assert not a.handler_errors


def test_ring_channel_keeps_latest(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    ring = a.subscribe_latest("odom", m.Odometry)
    pub = b.publisher("odom", m.Odometry)
    assert wait_until(lambda: (pub.put(m.Odometry(child_frame_id="probe")), a.stats.received.get("odom", 0) > 0
                             or ring.try_take() is not None)[1])
    while ring.try_take() is not None:
        pass
    sent = b.stats.published["odom"]
    for i in range(10):
        pub.put(m.Odometry(child_frame_id=f"n{i}"))
    # after the last publication has arrived, only it remains in the ring
    marker = b.publisher("odom_marker", m.Bool)
    seen = []
    a.subscribe_latest("odom_marker", m.Bool, seen.append)
    assert wait_until(lambda: (marker.put(m.Bool(True)), bool(seen))[1])
    assert b.stats.published["odom"] == sent + 10
    r = ring.try_take()
    assert r is not None and r.msg.child_frame_id == "n9"
    assert ring.try_take() is None


def test_raw_wire_bytes_and_attachment(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    """A plain zenoh subscriber sees exactly msg.encode() (and the 33-byte attachment in rmw style)."""
    a, b = pair
    raw: list[tuple[str, bytes, bytes | None]] = []
    key = "bot/cmd_vel" if a.key_style == "bridge" else "0/bot/cmd_vel/**"
    a.session.declare_subscriber(
        key, lambda s: raw.append((str(s.key_expr), s.payload.to_bytes(),
                                   None if s.attachment is None else s.attachment.to_bytes()))
    )
    pub = b.publisher("cmd_vel", m.TwistStamped)
    msg = m.TwistStamped(m.Header(m.Time(1, 2), "base_link"), m.Twist(m.Vector3(0.25), m.Vector3(z=0.5)))
    assert wait_until(lambda: (pub.put(msg, timestamp_ns=42), bool(raw))[1])
    k, payload, att = raw[-1]
    assert payload == msg.encode()
    if a.key_style == "bridge":
        assert k == "bot/cmd_vel" and att is None
    else:
        assert k == "0/bot/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/" + m.TwistStamped.TYPE_HASH
        assert att is not None and len(att) == 33 and att[8:16] == (42).to_bytes(8, "little") and att[16] == 16


def test_rmw_subscriber_accepts_other_type_hash_only_with_any_hash() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    att = Attachment(1, 0, b"\x01" * 16).encode()
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", domain_id=5, any_hash=True) as a, \
            zenoh.open(make_zenoh_config([ep], [])) as raw:
        got: list[Received[m.Bool]] = []
        a.subscribe_latest("estop", m.Bool, got.append)
        key = "5/estop/std_msgs::msg::dds_::Bool_/TypeHashNotSupported"
        assert wait_until(lambda: (raw.put(key, m.Bool(True).encode(), attachment=att), bool(got))[1])
        assert got[-1].msg.data is True and got[-1].attachment is not None
        n = len(got)
        raw.put("6/estop/std_msgs::msg::dds_::Bool_/" + m.Bool.TYPE_HASH, m.Bool(False).encode(),
                attachment=att)  # other domain
        raw.put(key, m.Bool(True).encode(), attachment=att)
        assert wait_until(lambda: len(got) > n)
        assert all(r.msg.data is True for r in got)


@pytest.mark.parametrize("accept_humble", [False, True])
def test_rmw_subscriber_accepts_humble_type_hash_only_with_accept_humble_hash(accept_humble: bool) -> None:
    """Humble's literal TypeHashNotSupported passes only with accept_humble_hash, and then still needs the
    attachment; a different RIHS01 hash (another definition of the type) is refused and counted either way."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    att = Attachment(1, 0, b"\x01" * 16).encode()
    good = f"5/estop/{m.Bool.DDS_TYPE}/{m.Bool.TYPE_HASH}"
    humble = f"5/estop/{m.Bool.DDS_TYPE}/TypeHashNotSupported"
    other = f"5/estop/{m.Bool.DDS_TYPE}/RIHS01_" + "0" * 64
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", domain_id=5, accept_humble_hash=accept_humble) as a, \
            zenoh.open(make_zenoh_config([ep], [])) as raw:
        got: list[Received[m.Bool]] = []
        a.subscribe_latest("estop", m.Bool, got.append)
        # the link is up once a good sample (false) gets through
        assert wait_until(lambda: (raw.put(good, m.Bool(False).encode(), attachment=att), bool(got))[1])
        true = m.Bool(True).encode()
        raw.put(humble, true)  # Humble hash, no attachment: refused either way
        raw.put(other, true, attachment=att)  # another definition's hash: refused either way
        raw.put(humble, true, attachment=att)  # a well-formed Humble sample
        raw.put(good, true, attachment=att)  # marker: the only good `true`, put after the three above
        # one session, one link: Zenoh delivers these in order and the subscriber's callback runs them one
        # at a time, so once the marker is in `got` the three before it have been checked and counted (no
        # "quiet for a while" guess that a stalled CI machine could outlast)
        assert wait_until(lambda: any(r.key == good and r.msg.data for r in got), timeout=10.0)
        assert got[-1].key == good and got[-1].msg.data is True  # the marker came last
        snap = a.stats.snapshot()
        from_humble = [r for r in got if r.key == humble]
        assert {r.key for r in got} <= {good, humble}
        assert snap["decode_failures"] == {}
        if accept_humble:
            assert len(from_humble) == 1 and from_humble[0].msg.data is True
            assert from_humble[0].attachment == Attachment.decode(att)
            assert snap["wire_mismatches"] == {"estop": 2}  # no attachment, other hash
            assert "RIHS01_" + "0" * 64 in snap["last_wire_mismatch"]["estop"]
        else:
            assert from_humble == []
            assert snap["wire_mismatches"] == {"estop": 3}
            last = snap["last_wire_mismatch"]["estop"]
            assert "TypeHashNotSupported" in last and "accept_humble_type_hash" in last


def test_namespaces_isolate() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep], namespace="r1") as a, ZenohTransport(connect=[ep], namespace="r2") as b, \
            ZenohTransport(connect=[ep], namespace="r1") as c:
        got: list[Received[m.Bool]] = []
        a.subscribe_latest("estop", m.Bool, got.append)
        other, same = b.publisher("estop", m.Bool), c.publisher("estop", m.Bool)
        assert wait_until(lambda: (other.put(m.Bool(False)), same.put(m.Bool(True)), bool(got))[2])
        assert all(r.msg.data is True for r in got)


def test_publisher_type_check_and_closed_transport() -> None:
    t = ZenohTransport(listen=[])
    with pytest.raises(RuntimeError, match="not open"):
        t.publisher("scan", m.LaserScan)
    with t:
        pub = t.publisher("scan", m.LaserScan)
        with pytest.raises(TypeError, match="LaserScan"):
            pub.put(m.Bool(True))  # type: ignore[arg-type]
    t.close()  # idempotent
    with pytest.raises(ValueError, match="key style"):
        ZenohTransport(key_style="dds")  # type: ignore[arg-type]


def test_handler_exception_is_recorded_not_fatal() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep]) as a, ZenohTransport(connect=[ep]) as b:
        calls: list[int] = []

        def bad(r: Received[m.Bool]) -> None:
            calls.append(1)
            raise RuntimeError("boom")

        a.subscribe_latest("estop", m.Bool, bad)
        pub = b.publisher("estop", m.Bool)
        assert wait_until(lambda: (pub.put(m.Bool(True)), len(calls) >= 2)[1])
        assert a.handler_errors and "boom" in a.handler_errors[0]


def test_handler_errors_are_bounded_one_line_and_logged_once_per_topic(caplog) -> None:
    """A handler failing on every sample (30 Hz for hours) must not grow the process or flood the log."""
    from hdlrm.runtime.transport.zenoh_transport import HANDLER_ERRORS_KEPT

    t = ZenohTransport()  # never opened: the bookkeeping needs no session
    with caplog.at_level("ERROR", logger="hdlrm.runtime.transport.zenoh_transport"):
        for i in range(3 * HANDLER_ERRORS_KEPT):
            t._handler_failed("odom", RuntimeError(f"boom {i}\nsecond line"))
        t._handler_failed("goal", KeyError("x"))
    assert t.handler_error_count == 3 * HANDLER_ERRORS_KEPT + 1
    assert len(t.handler_errors) == HANDLER_ERRORS_KEPT
    assert t.handler_errors[-2] == f"odom: RuntimeError: boom {3 * HANDLER_ERRORS_KEPT - 1} second line"
    assert t.handler_errors[-1] == "goal: KeyError: 'x'"
    assert [r.getMessage().split("'")[1] for r in caplog.records] == ["odom", "goal"]


def test_publish_scan_tool_reaches_a_subscriber() -> None:
    """tools/publish_scan.py (the script docs/wire-format.md tells users to run) feeds a subscriber."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "publish_scan.py"
    spec = importlib.util.spec_from_file_location("publish_scan", path)
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", namespace="r") as t:
        scans: list[Received[m.LaserScan]] = []
        goals: list[Received[m.PoseStamped]] = []
        t.subscribe_latest("scan", m.LaserScan, scans.append)
        t.subscribe_latest("goal_pose", m.PoseStamped, goals.append)
        args = ["--connect", ep, "--key-style", "rmw_zenoh", "--namespace", "r", "--wall", "1.5",
                "--goal", "3", "1", "--count", "5", "--rate", "50"]
        assert tool.main(args) == 0
        assert wait_until(lambda: len(scans) == 5 and len(goals) == 5)
        s = scans[-1].msg
        assert s.ranges.size == 720 and math.isclose(float(s.ranges.min()), 1.5, rel_tol=1e-6)
        assert (goals[-1].msg.pose.position.x, goals[-1].msg.pose.position.y) == (3.0, 1.0)
        assert scans[-1].attachment is not None


def test_rmw_style_announces_liveliness_tokens() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", namespace="robot1") as t, \
            zenoh.open(make_zenoh_config([ep], [])) as graph:
        seen: set[str] = set()
        lock = threading.Lock()

        def on_token(s: zenoh.Sample) -> None:
            with lock:
                (seen.add if s.kind == zenoh.SampleKind.PUT else seen.discard)(str(s.key_expr))

        graph.liveliness().declare_subscriber("@ros2_lv/0/**", on_token, history=True)
        sub = t.subscribe_latest("scan", m.LaserScan)
        t.publisher("cmd_vel", m.TwistStamped)
        zid = t.zid
        want = {
            f"@ros2_lv/0/{zid}/0/0/NN/%/%robot1/hdlrm_runtime",
            f"@ros2_lv/0/{zid}/0/1/MS/%/%robot1/hdlrm_runtime/%robot1%scan/{m.LaserScan.DDS_TYPE}/"
            f"{m.LaserScan.TYPE_HASH}/::,10:,:,:,,",
            f"@ros2_lv/0/{zid}/0/2/MP/%/%robot1/hdlrm_runtime/%robot1%cmd_vel/{m.TwistStamped.DDS_TYPE}/"
            f"{m.TwistStamped.TYPE_HASH}/::,10:,:,:,,",
        }
        assert wait_until(lambda: want <= seen)
        sub.undeclare()  # undeclaring the subscription withdraws its token
        assert wait_until(lambda: not any("/MS/" in k for k in seen))
    with ZenohTransport(listen=[]) as bridge_style:
        assert not bridge_style.announce


@pytest.mark.parametrize("style", ["bridge", "rmw_zenoh"])
def test_two_peers_behind_a_router(style: str) -> None:
    """The deployed topology: a router on 7447-like port, runtime and sensor publisher both connect to it.
    With the default loopback listener the peers find each other by gossip and data flows."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(make_zenoh_config([], [ep], mode="router"))
    try:
        with ZenohTransport(connect=[ep], key_style=style) as rt, \
                ZenohTransport(connect=[ep], key_style=style) as sensors:
            got: list[Received[m.LaserScan]] = []
            rt.subscribe_latest("scan", m.LaserScan, got.append)
            pub = sensors.publisher("scan", m.LaserScan)
            assert wait_until(lambda: (pub.put(scan(1)), bool(got))[1], timeout=10.0)
            assert got[-1].msg == scan(1)
    finally:
        router.close()


def test_slot_mode_counts_every_malformed_sample_and_keeps_latest(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    slot = a.subscribe_latest("scan", m.LaserScan, latest="slot")
    assert slot.mode == "slot"
    pub = b.publisher("scan", m.LaserScan)
    assert wait_until(lambda: (pub.put(scan(0)), slot.try_take() is not None)[1])
    settle(lambda: a.stats.received.get("scan", 0))  # let in-flight probes land
    while slot.try_take() is not None:
        pass
    base, r0 = slot.superseded, a.stats.received["scan"]
    # garbage immediately followed by good samples: with a RingChannel the garbage could be overwritten
    # unseen; decoding on arrival counts it
    before = time.monotonic_ns()
    pub.put_bytes(b"\x00\x01\x00\x00junk")
    for i in range(1, 6):
        pub.put(scan(i))
    assert wait_until(lambda: a.stats.received["scan"] == r0 + 5)
    assert a.stats.decode_failures.get("scan", 0) == 1
    assert slot.superseded >= base + 4  # the five good ones arrived untaken: four were replaced
    r = slot.recv(timeout=5.0)
    assert r is not None and r.msg == scan(5) and r.arrival_ns >= before
    assert slot.try_take() is None
    assert slot.recv(timeout=0.05) is None  # nothing new: times out with None


def test_slot_recv_blocks_until_a_sample_and_raises_when_closed() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep]) as a, ZenohTransport(connect=[ep]) as b:
        slot = a.subscribe_latest("estop", m.Bool, latest="slot")
        ring = a.subscribe_latest("estop", m.Bool)
        pub = b.publisher("estop", m.Bool)
        assert wait_until(lambda: (pub.put(m.Bool(False)), slot.try_take() is not None)[1])
        settle(lambda: a.stats.received.get("estop", 0))
        while slot.try_take() is not None or ring.try_take() is not None:
            pass
        stop = threading.Event()

        def keep_publishing() -> None:
            while not stop.is_set():
                pub.put(m.Bool(True))
                time.sleep(0.01)

        th = threading.Thread(target=keep_publishing)
        th.start()
        try:
            r = slot.recv()  # no timeout: returns once a sample is there
            assert r is not None and r.msg.data is True
            rr = ring.recv(timeout=5.0)
            assert rr is not None and isinstance(rr.msg, m.Bool)
        finally:
            stop.set()
            th.join()
        slot.undeclare()
        from hdlrm.runtime.transport.zenoh_transport import SubscriptionClosed

        with pytest.raises(SubscriptionClosed):
            slot.recv(timeout=1.0)
        cb = a.subscribe_latest("estop", m.Bool, lambda r: None)
        with pytest.raises(RuntimeError, match="handler"):
            cb.try_take()
        with pytest.raises(ValueError, match="latest"):
            a.subscribe_latest("estop", m.Bool, latest="fifo")
