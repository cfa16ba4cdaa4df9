"""rmw_zenoh style: only our RIHS01 type hash and a well-formed 33-byte attachment are accepted; everything
else is counted (transport stats and the runtime's status) and never reaches the control loop."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import write_policy
from helpers.runtime_rig import wait_until
from helpers.secure import free_port

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.node import ZenohRuntime
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.ros2.keys import Attachment
from hdlrm.runtime.transport.zenoh_transport import Received, ZenohTransport, make_zenoh_config

GOOD_ATT = Attachment(1, 0, b"\x02" * 16).encode()


def test_wrong_hash_type_or_attachment_is_counted_and_dropped():
    ep = f"tcp/127.0.0.1:{free_port()}"
    good_key = f"3/r1/estop/{m.Bool.DDS_TYPE}/{m.Bool.TYPE_HASH}"
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", namespace="r1", domain_id=3) as t, \
            zenoh.open(make_zenoh_config([ep], [])) as raw:
        got: list[Received[m.Bool]] = []
        t.subscribe_latest("estop", m.Bool, got.append)
        payload = m.Bool(True).encode()
        # the link is up once a good sample gets through
        assert wait_until(lambda: (raw.put(good_key, payload, attachment=GOOD_ATT), bool(got))[1])
        n_good = len(got)
        bad = [
            (f"3/r1/estop/{m.Bool.DDS_TYPE}/RIHS01_" + "0" * 64, GOOD_ATT),   # another definition's hash
            (f"3/r1/estop/{m.Bool.DDS_TYPE}/TypeHashNotSupported", GOOD_ATT),  # Humble
            (f"3/r1/estop/std_msgs::msg::dds_::String_/{m.Bool.TYPE_HASH}", GOOD_ATT),  # another type
            (good_key, None),                                                   # no attachment
            (good_key, b"\x00" * 7),                                            # too short
            (good_key, GOOD_ATT[:16] + b"\x08" + GOOD_ATT[17:]),                # gid length byte 8
        ]
        for key, att in bad:
            if att is None:
                raw.put(key, payload)
            else:
                raw.put(key, payload, attachment=att)
        raw.put(good_key, payload, attachment=GOOD_ATT)  # and one good one after them, for ordering
        assert wait_until(lambda: len(got) > n_good)
        time.sleep(0.2)
        snap = t.stats.snapshot()
        assert snap["wire_mismatches"] == {"estop": len(bad)}
        assert all(r.key == good_key and r.attachment is not None for r in got)
        assert "attachment" in snap["last_wire_mismatch"]["estop"]
        assert snap["decode_failures"] == {}  # refused before decoding


def test_runtime_status_shows_wire_mismatches_and_ignores_them(tmp_path):
    """A bogus-hash and an attachment-less estop `true` neither stop the robot nor vanish unseen."""
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx"))
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [f"tcp/127.0.0.1:{port}"], []
    cfg.zenoh.key_style = "rmw_zenoh"
    cfg.can.channel = fresh_channel("wire")
    cfg.control.status_period_s = 0.1
    nodes = FakeODrives(cfg.can.channel)
    rt = ZenohRuntime(policy, cfg)
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    statuses: list[dict] = []
    peer = ZenohTransport([f"tcp/127.0.0.1:{port}"], key_style="rmw_zenoh")
    try:
        peer.open()
        peer.subscribe_latest("hdlrm/status", m.String, lambda r: statuses.append(m.parse_status(r.msg)))
        assert wait_until(lambda: bool(statuses), 10.0)
        raw = peer.session
        bogus = f"0/estop/{m.Bool.DDS_TYPE}/RIHS01_" + "f" * 64
        exact = f"0/estop/{m.Bool.DDS_TYPE}/{m.Bool.TYPE_HASH}"

        def seen(n):
            return bool(statuses) and statuses[-1].get("wire_mismatches", {}).get("estop", 0) >= n

        assert wait_until(lambda: (raw.put(bogus, m.Bool(True).encode(), attachment=GOOD_ATT), seen(1))[1])
        assert wait_until(lambda: (raw.put(exact, m.Bool(True).encode()), seen(3))[1])  # no attachment
        st = statuses[-1]
        assert st["estop"] is False and rt.loop.estop_active is False
        assert st["rejected"].get("estop_wire", 0) >= 3
        assert st["last_wire_mismatch"]["estop"]
        # a well-formed one from our own publisher does latch (the check is not a blanket drop)
        pub = peer.publisher("estop", m.Bool)
        assert wait_until(lambda: (pub.put(m.Bool(True)), rt.loop.estop_active)[1])
    finally:
        peer.close()
        stop.set()
        th.join(10)
        nodes.close()
    assert not th.is_alive()


def settled_wire_mismatches(transport: ZenohTransport, quiet_s: float = 0.3, timeout_s: float = 5.0) -> int:
    """The transport's estop wire-mismatch count once it has not changed for quiet_s."""
    end = time.monotonic() + timeout_s
    last, since = -1, time.monotonic()
    while time.monotonic() < end:
        n = transport.stats.snapshot()["wire_mismatches"].get("estop", 0)
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
        time.sleep(0.02)
    return last


@pytest.mark.parametrize("accept_humble", [False, True])
def test_humble_estop_engages_only_with_accept_humble_type_hash(tmp_path, accept_humble):
    """zenoh.accept_humble_type_hash through RuntimeConfig -> ZenohRuntime: a ROS 2 Humble rmw_zenoh estop
    `true` (TypeHashNotSupported in the key, with the attachment) engages only with the switch on, and is
    counted as a wire mismatch only with it off; another RIHS01 hash never engages."""
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx"))
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [f"tcp/127.0.0.1:{port}"], []
    cfg.zenoh.key_style = "rmw_zenoh"
    cfg.zenoh.accept_humble_type_hash = accept_humble
    cfg.can.channel = fresh_channel("humble")
    cfg.control.status_period_s = 0.1
    nodes = FakeODrives(cfg.can.channel)
    rt = ZenohRuntime(policy, cfg)
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    statuses: list[dict] = []
    peer = ZenohTransport([f"tcp/127.0.0.1:{port}"], key_style="rmw_zenoh")
    try:
        peer.open()
        peer.subscribe_latest("hdlrm/status", m.String, lambda r: statuses.append(m.parse_status(r.msg)))
        assert wait_until(lambda: bool(statuses), 10.0)
        raw = peer.session
        other = f"0/estop/{m.Bool.DDS_TYPE}/RIHS01_" + "e" * 64
        humble = f"0/estop/{m.Bool.DDS_TYPE}/TypeHashNotSupported"

        def mismatches() -> int:
            return statuses[-1].get("wire_mismatches", {}).get("estop", 0)

        # another definition's hash: refused and counted with the switch on or off
        assert wait_until(lambda: (raw.put(other, m.Bool(True).encode(), attachment=GOOD_ATT), mismatches() >= 1)[1])
        assert rt.loop.estop_active is False
        n_other = settled_wire_mismatches(rt.transport)  # the retried puts still in flight have landed
        if accept_humble:
            assert wait_until(lambda: (raw.put(humble, m.Bool(True).encode(), attachment=GOOD_ATT),
                                       rt.loop.estop_active)[1])
            assert wait_until(lambda: statuses[-1]["estop"] is True)
            # the accepted Humble samples are not wire mismatches
            assert rt.transport.stats.snapshot()["wire_mismatches"]["estop"] == n_other
        else:
            assert wait_until(lambda: (raw.put(humble, m.Bool(True).encode(), attachment=GOOD_ATT),
                                       mismatches() > n_other)[1])
            assert "TypeHashNotSupported" in statuses[-1]["last_wire_mismatch"]["estop"]
            time.sleep(0.3)
            assert rt.loop.estop_active is False and statuses[-1]["estop"] is False
    finally:
        peer.close()
        stop.set()
        th.join(10)
        nodes.close()
    assert not th.is_alive()
