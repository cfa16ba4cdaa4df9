"""An estop sample that cannot be read engages the estop (fail safe): something arrived on the estop topic
and we cannot tell what it says. Release stays only by an exact std_msgs/Bool ``false`` from an allowed
source. Through the real ControlLoop on a python-can virtual bus, and end to end over Zenoh on loopback."""

from __future__ import annotations

import pytest
from helpers.hostile import ESTOP_FALSE, ESTOP_FALSE_TRAILING, ESTOP_TRUE
from helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg
from helpers.ports import free_port
from helpers.runtime_rig import Feeder, start_runtime, wait_until

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.transport.zenoh_transport import Unreadable, ZenohTransport

#: payloads that are not a std_msgs/Bool: garbage, empty, a boolean byte other than 0/1, an unknown
#: encapsulation, a truncated header, a String on the estop topic
UNDECODABLE = [b"\xff", b"", b"\x00\x01\x00\x00\x02", b"\x07\x07\x00\x00\x01", b"\x00\x01",
               m.String("stop").encode()]


def _driving(res) -> bool:
    return res.v > 0 and not res.reasons


@pytest.mark.parametrize("payload", UNDECODABLE, ids=lambda p: p.hex() or "empty")
def test_undecodable_estop_engages_and_is_counted(tmp_path, payload):
    rig = make_rig(tmp_path)
    try:
        rig.loop.on_goal(goal_msg(5.0, 0.0))
        assert _driving(rig.step())
        estops = rig.nodes.cmds(0).count(od.Cmd.ESTOP)
        assert rig.loop.on_estop(payload)  # acted on: engaged
        rig.nodes.process()
        assert rig.loop.estop_active
        assert rig.nodes.cmds(0).count(od.Cmd.ESTOP) == estops + 1  # from the callback, not the next cycle
        res = rig.step()
        assert res.v == 0.0 and res.omega == 0.0 and "estop" in res.reasons
        st = rig.loop.status()
        assert st["estop"] is True
        assert st["estop_unreadable"]["count"] == 1 and st["estop_unreadable"]["last"].startswith("decode: ")
        assert st["safety_stops"]["estop"] == 1
        assert "estop" not in st["rejected"]  # acted on, not dropped
    finally:
        rig.close()


def test_release_stays_exact_false_from_an_allowed_source(tmp_path):
    rig = make_rig(tmp_path)
    try:
        rig.loop.on_goal(goal_msg(5.0, 0.0))
        loop = rig.loop
        loop.on_estop(b"\xff", source="zid:a1")
        assert loop.estop_active and loop.estop_authority.holders == ["zid:a1"]
        # an undecodable sample never releases; a sloppy false does not; a false from another source does not
        assert loop.on_estop(ESTOP_FALSE_TRAILING, source="zid:a1") and loop.estop_active  # undecodable
        assert loop.on_estop(b"\x00\x01\x00\xff\x00", source="zid:a1") and loop.estop_active  # bad options
        # decodes as false (alignment padding), but is not the exact five bytes: refused, counted
        assert not loop.on_estop(ESTOP_FALSE + b"\x00\x00\x00", source="zid:a1") and loop.estop_active
        assert not loop.on_estop(ESTOP_FALSE, source="zid:b2") and loop.estop_active
        assert "not allowed" in loop.last_rejection
        assert not _driving(rig.step())
        assert loop.status()["estop_unreadable"]["count"] == 3
        # the holder's exact false releases; the robot drives again
        assert loop.on_estop(ESTOP_FALSE, source="zid:a1") and not loop.estop_active
        rig.step()
        assert _driving(rig.step())
        # an undecodable sample while latched by a `true` adds its sender as a holder (like a second `true`)
        loop.on_estop(ESTOP_TRUE, source="zid:a1")
        loop.on_estop(b"", source="zid:c3")
        assert not loop.on_estop(ESTOP_FALSE, source="zid:a1") and loop.estop_active
        assert loop.on_estop(ESTOP_FALSE, source="zid:c3") and not loop.estop_active
    finally:
        rig.close()


def test_a_wrong_message_type_engages(tmp_path):
    rig = make_rig(tmp_path)
    try:
        assert rig.loop.on_estop(m.String("false"))  # type: ignore[arg-type]
        assert rig.loop.estop_active and "expected Bool" in rig.loop.status()["estop_unreadable"]["last"]
    finally:
        rig.close()


def test_transport_hands_unreadable_samples_to_the_hook():
    port = free_port()
    a = ZenohTransport([], [f"tcp/127.0.0.1:{port}"])
    b = ZenohTransport([f"tcp/127.0.0.1:{port}"], [])
    got: list[m.Bool] = []
    unreadable: list[Unreadable] = []
    try:
        a.open()
        b.open()
        a.subscribe_latest("estop", m.Bool, lambda r: got.append(r.msg), max_payload=64,
                           on_unreadable=unreadable.append)
        other = a.subscribe_latest("odom", m.Odometry, lambda r: None)  # no hook: dropped as before
        pub, odom_pub = b.publisher("estop", m.Bool), b.publisher("odom", m.Odometry)
        assert wait_until(lambda: (pub.put(m.Bool(True)), bool(got))[1], 10.0)
        pub.put_bytes(b"\xff")
        pub.put_bytes(ESTOP_FALSE + b"\x00" * 100)  # over the 64-byte cap
        odom_pub.put_bytes(b"\xff")
        assert wait_until(lambda: len(unreadable) >= 2 and a.stats.decode_failures.get("odom", 0) >= 1)
        kinds = [(u.topic, u.kind) for u in unreadable]
        assert kinds == [("estop", "decode"), ("estop", "oversize")]
        assert "105 bytes over the 64-byte cap" in unreadable[1].reason
        assert all(u.source is not None and u.source.startswith("zid:") for u in unreadable)
        assert a.stats.decode_failures["estop"] == 1 and a.stats.oversize["estop"] == 1
        assert other.mode == "callback"
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("key_style", ["bridge", "rmw_zenoh"])
def test_runtime_engages_on_unreadable_estop_over_zenoh(tmp_path, key_style):
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.key_style = [f"tcp/127.0.0.1:{port}"], [], key_style
    run = start_runtime(tmp_path, cfg)
    ep = [f"tcp/127.0.0.1:{port}"]
    sensor, operator = ZenohTransport(ep, [], key_style=key_style), ZenohTransport(ep, [], key_style=key_style)
    try:
        sensor.open()
        operator.open()
        statuses: list[dict] = []
        operator.subscribe_latest("hdlrm/status", m.String, lambda r: statuses.append(m.parse_status(r.msg)))
        scan_pub, odom_pub = sensor.publisher("scan", m.LaserScan), sensor.publisher("odom", m.Odometry)
        estop_pub, goal_pub = operator.publisher("estop", m.Bool), operator.publisher("goal_pose", m.PoseStamped)
        with Feeder(lambda: (odom_pub.put(odom_msg()), scan_pub.put(scan_msg()))):
            # put again until held: a sample put before zenoh has the route to the runtime's subscriber is lost
            assert wait_until(lambda: (goal_pub.put(goal_msg(5.0, 0.0)), run.rt.loop.goal is not None)[1], 10.0)
            assert wait_until(lambda: (run.process(), run.forward_rev_s() > 0.1)[1], 10.0)
            estop_pub.put_bytes(b"\x00\x01\x00\x00\x02")  # not a boolean
            assert wait_until(lambda: (run.process(), run.rt.loop.estop_active)[1])
            run.process()
            assert any(c == (0, od.Cmd.ESTOP) for c in run.cmds_since(0))
            assert wait_until(lambda: statuses and statuses[-1]["estop_unreadable"]["count"] == 1)
            st = statuses[-1]
            assert st["estop"] is True and st["rejected"].get("estop_decode") == 1
            assert st["estop_latched_by"].startswith("gid:" if key_style == "rmw_zenoh" else "zid:")
            # the same sender's exact false releases; then an oversize sample (over max_estop_bytes) engages
            estop_pub.put(m.Bool(False))
            assert wait_until(lambda: (run.process(), not run.rt.loop.estop_active)[1])
            assert wait_until(lambda: (run.process(), run.forward_rev_s() > 0.1)[1], 5.0)
            estop_pub.put_bytes(ESTOP_FALSE + b"\x00" * cfg.inputs.max_estop_bytes)
            assert wait_until(lambda: (run.process(), run.rt.loop.estop_active)[1])
            assert wait_until(lambda: statuses and statuses[-1]["estop_unreadable"]["count"] == 2)
            assert statuses[-1]["estop_unreadable"]["last"].startswith("oversize: ")
            assert statuses[-1]["rejected"].get("estop_oversize") == 1
    finally:
        sensor.close()
        operator.close()
        run.close()


def test_replay_reads_an_undecodable_recorded_estop_as_an_engage():
    """hdlrm-replay looks for the recorded estop sample that put the loop into its recorded estop state: an
    undecodable one engaged, so it counts as an engage (it used to raise inside the search)."""
    from hdlrm.runtime.recording.replay import estop_engages

    assert estop_engages(ESTOP_TRUE) and not estop_engages(ESTOP_FALSE)
    assert not estop_engages(ESTOP_FALSE + b"\x00\x00\x00")  # a sloppy false: decodes as false (not a release)
    assert all(estop_engages(p) for p in UNDECODABLE)
