"""rmw_zenoh style: only our RIHS01 type hash and a well-formed 33-byte attachment are accepted; everything
else is counted (transport stats and the runtime's status) and never reaches the control loop."""

from __future__ import annotations

import contextlib
import logging
import threading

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


@contextlib.contextmanager
def rmw_runtime(tmp_path, tag: str, **zenoh_settings):
    """A ZenohRuntime in rmw_zenoh key style on a fresh loopback port and CAN channel (fake ODrives), running
    in a thread, and a peer transport that collects its status: yields (runtime, peer, statuses). Closed,
    and the runtime thread joined, on exit."""
    policy = OnnxPolicy(write_policy(tmp_path / "p.onnx"))
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [f"tcp/127.0.0.1:{port}"], []
    cfg.zenoh.key_style = "rmw_zenoh"
    for key, value in zenoh_settings.items():
        setattr(cfg.zenoh, key, value)
    cfg.can.channel = fresh_channel(tag)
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
        yield rt, peer, statuses
    finally:
        peer.close()
        stop.set()
        th.join(10)
        nodes.close()
    assert not th.is_alive()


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
        # ordering marker (a sequence number of its own): one session's puts arrive in order and are checked
        # one at a time, so once it is in `got` every bad sample before it has been counted
        marker = Attachment(2, 0, b"\x02" * 16)
        raw.put(good_key, payload, attachment=marker.encode())
        assert wait_until(lambda: any(r.attachment == marker for r in got), 10.0)
        assert got[-1].attachment == marker
        snap = t.stats.snapshot()
        assert snap["wire_mismatches"] == {"estop": len(bad)}
        assert all(r.key == good_key and r.attachment is not None for r in got)
        assert "attachment" in snap["last_wire_mismatch"]["estop"]
        assert snap["decode_failures"] == {}  # refused before decoding


def test_runtime_status_shows_wire_mismatches_and_ignores_them(tmp_path):
    """A bogus-hash and an attachment-less estop `true` neither stop the robot nor vanish unseen."""
    with rmw_runtime(tmp_path, "wire") as (rt, peer, statuses):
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


@pytest.mark.parametrize("accept_humble", [False, True])
def test_humble_estop_engages_only_with_accept_humble_type_hash(tmp_path, caplog, accept_humble):
    """zenoh.accept_humble_type_hash through RuntimeConfig -> ZenohRuntime: a ROS 2 Humble rmw_zenoh estop
    `true` (TypeHashNotSupported in the key, with the attachment) engages only with the switch on, and is
    counted as a wire mismatch only with it off; another RIHS01 hash never engages; the ready line says when
    the switch is on."""
    caplog.set_level(logging.INFO, logger="hdlrm.runtime")
    with rmw_runtime(tmp_path, "humble", accept_humble_type_hash=accept_humble) as (rt, peer, statuses):
        raw = peer.session
        other = f"0/estop/{m.Bool.DDS_TYPE}/RIHS01_" + "e" * 64
        humble = f"0/estop/{m.Bool.DDS_TYPE}/TypeHashNotSupported"
        exact = f"0/estop/{m.Bool.DDS_TYPE}/{m.Bool.TYPE_HASH}"
        release = m.Bool(False).encode()  # a good estop `false`: no effect while the estop is released

        def mismatches() -> int:  # as the runtime's status shows it
            return statuses[-1].get("wire_mismatches", {}).get("estop", 0)

        def counted() -> tuple[int, int]:  # (accepted, refused) estop samples, from the runtime's transport
            snap = rt.transport.stats.snapshot()
            return snap["received"].get("estop", 0), snap["wire_mismatches"].get("estop", 0)

        # another definition's hash: refused and counted with the switch on or off (retried until the link is up)
        assert wait_until(lambda: (raw.put(other, m.Bool(True).encode(), attachment=GOOD_ATT),
                                   mismatches() >= 1)[1], 10.0)
        # ordering marker: Zenoh delivers one session's puts in order and the estop callback takes them one at
        # a time, so once the runtime has accepted this `false` (the first good estop sample), every retry put
        # before it has been counted; no "quiet for a while" guess that a stalled CI machine could outlast
        raw.put(exact, release, attachment=GOOD_ATT)
        assert wait_until(lambda: counted()[0] == 1, 10.0)
        n_other = counted()[1]
        assert n_other >= 1 and rt.loop.estop_active is False
        raw.put(humble, m.Bool(True).encode(), attachment=GOOD_ATT)  # one Humble estop `true` (the link is up)
        if accept_humble:
            assert wait_until(lambda: rt.loop.estop_active, 10.0)
            # accepted (counted as received before its callback engaged the estop), not a wire mismatch
            assert counted() == (2, n_other)
            assert wait_until(lambda: statuses[-1]["estop"] is True and mismatches() == n_other, 10.0)
        else:
            raw.put(exact, release, attachment=GOOD_ATT)  # ordering marker again, after the Humble sample
            assert wait_until(lambda: counted()[0] >= 2, 10.0)
            assert counted() == (2, n_other + 1)  # the Humble `true` refused and counted, the marker accepted
            assert rt.loop.estop_active is False
            assert wait_until(lambda: mismatches() == n_other + 1, 10.0)  # and the status shows it
            assert "TypeHashNotSupported" in statuses[-1]["last_wire_mismatch"]["estop"]
            assert statuses[-1]["estop"] is False
        # the ready line says the wire check is relaxed (logged just after the threads that publish status start)

        def ready() -> list[str]:
            return [r.getMessage() for r in list(caplog.records) if r.getMessage().startswith("runtime ready")]

        assert wait_until(ready, 10.0) and len(ready()) == 1
        assert ("accept_humble_type_hash on (inbound TypeHashNotSupported keys pass)" in ready()[0]) is accept_humble
