"""Estop authority without TLS (defence in depth): anyone may latch an estop, only an allowed source may
release it -- ``same_source`` by default, or ids listed in ``[safety] estop_release_sources`` -- in both key
styles (rmw_zenoh: the attachment's publisher GID; bridge: the sample's source_info Zenoh id)."""

from __future__ import annotations

import pytest
from helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg
from helpers.runtime_rig import Feeder, start_runtime, wait_until
from helpers.secure import free_port

from hdlrm.runtime.config import RuntimeConfig, config_from_dict
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.control.estop_authority import EstopAuthority, ReleaseResult, ReleaseVerdict
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport

RELEASE_CMDS = {od.Cmd.CLEAR_ERRORS, od.Cmd.SET_AXIS_STATE}


CLEARED = ReleaseResult(ReleaseVerdict.CLEARED)


def test_authority_rules():
    a, b = "gid:" + "aa" * 16, "gid:" + "bb" * 16
    auth = EstopAuthority()
    auth.hold(a)
    refused = auth.release(b)
    assert refused == ReleaseResult(ReleaseVerdict.REFUSED, f"release ignored: from {b}, held by {a}, not allowed")
    assert refused.refused and not refused.cleared
    assert auth.release(None).refused  # an identified latch is not released by an unidentified sender
    released = auth.release(a)
    assert released == CLEARED and released.cleared and not released.refused and auth.holders == []
    auth.hold(None)
    assert auth.release(None) == CLEARED  # nothing to compare: documented in estop_authority
    listed = EstopAuthority(["zid:1234abcd"])
    listed.hold("zid:99")
    assert listed.release("zid:99").refused and listed.release("zid:1234abcd") == CLEARED
    assert EstopAuthority(["any"]).release("zid:5") == CLEARED


def test_two_holders_must_both_release_like_buttons_in_series():
    a, b = "zid:a1", "zid:b2"
    auth = EstopAuthority()
    auth.hold(a)
    auth.hold(b)
    partial = auth.release(a)
    assert partial == ReleaseResult(ReleaseVerdict.STILL_HELD, f"released by {a}; still held by {b}")
    assert not partial.cleared and not partial.refused  # a partial release is not a refusal
    assert auth.latched_by == b and auth.release(b) == CLEARED


@pytest.mark.parametrize("bad", [[], ["gid:12"], ["zid:XYZ"], ["samesource"], ["GID:" + "a" * 32]])
def test_config_rejects_bad_release_sources(bad):
    with pytest.raises(ConfigError, match="estop_release_sources"):
        config_from_dict({"safety": {"estop_release_sources": bad}})
    assert config_from_dict({}).safety.estop_release_sources == ["same_source"]


def test_loop_release_point_counts_refusals(tmp_path):
    rig = make_rig(tmp_path)
    try:
        loop = rig.loop
        assert loop.on_estop(m.Bool(True), source="gid:" + "01" * 16)
        assert not loop.on_estop(m.Bool(False), source="gid:" + "02" * 16)
        assert loop.estop_active and loop.rejected["estop"] == 1 and "held by gid:0101" in loop.last_rejection
        assert loop.rejected_kinds == {"estop/authority": 1}  # as status rejected_by_kind documents
        assert loop.on_estop(m.Bool(False), source="gid:" + "01" * 16)
        assert not loop.estop_active
        # a second `true` while latched, from another source: both must release
        loop.on_estop(m.Bool(True), source="zid:1")
        loop.on_estop(m.Bool(True), source="zid:2")
        assert not loop.on_estop(m.Bool(False), source="zid:1") and loop.estop_active
        assert loop.rejected["estop"] == 1  # a partial release is not a refusal
        assert loop.on_estop(m.Bool(False), source="zid:2") and not loop.estop_active
    finally:
        rig.close()


@pytest.mark.parametrize("key_style", ["bridge", "rmw_zenoh"])
def test_foreign_release_is_ignored_and_the_setter_releases(tmp_path, key_style):
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.key_style = [f"tcp/127.0.0.1:{port}"], [], key_style
    run = start_runtime(tmp_path, cfg)
    ep = [f"tcp/127.0.0.1:{port}"]
    sensor, operator, intruder = (ZenohTransport(ep, [], key_style=key_style) for _ in range(3))
    try:
        for t in (sensor, operator, intruder):
            t.open()
        statuses: list[dict] = []
        operator.subscribe_latest("hdlrm/status", m.String, lambda r: statuses.append(m.parse_status(r.msg)))
        scan_pub, odom_pub = sensor.publisher("scan", m.LaserScan), sensor.publisher("odom", m.Odometry)
        op_estop, op_goal = operator.publisher("estop", m.Bool), operator.publisher("goal_pose", m.PoseStamped)
        bad_estop = intruder.publisher("estop", m.Bool)
        with Feeder(lambda: (odom_pub.put(odom_msg()), scan_pub.put(scan_msg()))):
            op_goal.put(goal_msg(5.0, 0.0))
            assert wait_until(lambda: (run.process(), run.forward_rev_s() > 0.1)[1], 10.0)
            op_estop.put(m.Bool(True))
            assert wait_until(lambda: (run.process(), run.rt.loop.estop_active)[1])
            assert wait_until(lambda: statuses and statuses[-1]["estop_latched_by"])
            setter = statuses[-1]["estop_latched_by"]
            assert setter.startswith("gid:" if key_style == "rmw_zenoh" else "zid:")
            run.process()
            mark, marks = len(run.nodes.frames), run.log_marks()
            for _ in range(5):
                bad_estop.put(m.Bool(False))
            assert wait_until(lambda: run.rt.loop.rejected.get("estop", 0) >= 5)
            run.process()
            after = run.cmds_since(mark)
            assert run.rt.loop.estop_active
            assert not [c for c in after if c[1] in RELEASE_CMDS], after  # no Clear_Errors, no re-arm
            assert run.moving_commands_since(marks) == []
            assert all(ax.state != od.AxisState.CLOSED_LOOP_CONTROL for ax in run.nodes.axes.values())
            assert "not allowed" in run.rt.loop.last_rejection
            # the operator (who latched it) releases: re-armed and driving again
            op_estop.put(m.Bool(False))
            assert wait_until(lambda: (run.process(), not run.rt.loop.estop_active)[1])
            assert wait_until(lambda: (run.process(), run.forward_rev_s() > 0.1)[1], 5.0)
    finally:
        for t in (sensor, operator, intruder):
            t.close()
        run.close()


@pytest.mark.parametrize("key_style", ["bridge", "rmw_zenoh"])
def test_listed_supervisor_may_release_and_ids_do_not_authenticate(tmp_path, key_style):
    """A listed id releases what someone else latched; and -- as the docs say -- an id is only a claim:
    a sender that copies the listed id is let through too (only mTLS + access control stops that)."""
    port = free_port()
    ep = [f"tcp/127.0.0.1:{port}"]
    supervisor = ZenohTransport(ep, [], key_style=key_style)
    operator = ZenohTransport(ep, [], key_style=key_style)
    supervisor_pub = None
    run = None
    try:
        # the supervisor's id is known before the runtime starts (as it would be written into the config)
        supervisor.open()
        supervisor_pub = supervisor.publisher("estop", m.Bool)
        if key_style == "rmw_zenoh":
            sup_id = "gid:" + supervisor_pub.attachments.gid.hex()
        else:
            sup_id = f"zid:{supervisor.session.zid()}"
        cfg = RuntimeConfig()
        cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.key_style = ep, [], key_style
        cfg.safety.estop_release_sources = [sup_id]  # not same_source: the operator cannot release
        supervisor.close()
        run = start_runtime(tmp_path, cfg)
        operator.open()
        op_estop = operator.publisher("estop", m.Bool)
        op_estop.put(m.Bool(True))
        assert wait_until(lambda: run.rt.loop.estop_active)
        op_estop.put(m.Bool(False))
        assert wait_until(lambda: run.rt.loop.rejected.get("estop", 0) >= 1)
        assert run.rt.loop.estop_active
        # a forged claim of the supervisor's id: rmw_zenoh -- the GID copied into our own attachments;
        # bridge -- the forger takes the supervisor's Zenoh id as its own (zenoh accepts any `id` in config)
        if key_style == "rmw_zenoh":
            op_estop.attachments.gid = bytes.fromhex(sup_id[4:])
            op_estop.put(m.Bool(False))
        else:
            from hdlrm.runtime.transport.zenoh_transport import make_zenoh_config

            conf = make_zenoh_config(ep, [])
            conf.insert_json5("id", f'"{sup_id[4:]}"')
            forger = ZenohTransport(key_style=key_style, config=conf)
            with forger:
                forger.publisher("estop", m.Bool).put(m.Bool(False))
                assert wait_until(lambda: not run.rt.loop.estop_active)
            supervisor_pub = None
        assert wait_until(lambda: not run.rt.loop.estop_active)
    finally:
        operator.close()
        supervisor.close()
        if run is not None:
            run.close()
