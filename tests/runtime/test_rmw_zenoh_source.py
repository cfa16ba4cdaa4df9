"""Golden vectors from the rmw_zenoh_cpp source, Humble and Jazzy, and Humble interop on real Zenoh sessions.

Source read (docs/ros2.md "Checked against rmw_zenoh source"): the ROS buildfarm's release repository
ros2-gbp/rmw_zenoh-release, tag upstream/0.1.9 (Humble, commit d60045d71ca16efcc7b98ac9bd076426b9e8340e) and
tag upstream/0.2.10 (Jazzy, commit 70d155975adf9b2a1a920c02b247d9f2b6e6467f), plus upstream/0.1.0-0.1.1 and
0.2.0-0.2.3 for the older attachment layout. Paths below are inside rmw_zenoh_cpp/ of those tags.
"""

from __future__ import annotations

import logging
import threading

import pytest
import zenoh
import zenoh.ext
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import write_policy
from helpers.ports import free_port
from helpers.runtime_rig import wait_until

from hdlrm.runtime.config import RuntimeConfig, config_from_dict, load_config
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.ros2.keys import (
    ATTACHMENT_SIZE,
    HUMBLE_TYPE_HASH,
    LEGACY_ATTACHMENT_SIZE,
    Attachment,
    AttachmentError,
    entity_token,
    node_token,
    topic_key,
)
from hdlrm.runtime.transport.zenoh_transport import Received, ZenohTransport, make_zenoh_config

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # docs/design.md
TALKER_ZID = "8b20917502ee955ac4476e0266340d5c"  # the talker example in docs/design.md


# --- data keys ---------------------------------------------------------------------------------------


def test_data_keys_humble_and_jazzy() -> None:
    """docs/design.md of 0.1.9 line 130: ``<domain_id>/<fully_qualified_name>/<type_name>/TypeHashNotSupported``
    (src/detail/rmw_publisher_data.cpp:75 puts that literal in the TopicInfo); of 0.2.10: ``.../<type_hash>``
    with the examples ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...`` and ``0/robot1/chatter/...``."""
    assert topic_key("chatter", m.String, "rmw_zenoh") == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert topic_key("/chatter", m.String, "rmw_zenoh", "/robot1") == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert topic_key("chatter", m.String, "rmw_zenoh", type_hash=HUMBLE_TYPE_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
    )
    assert topic_key("chatter", m.String, "rmw_zenoh", "robot1", 2, type_hash=HUMBLE_TYPE_HASH) == (
        "2/robot1/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
    )
    # type names: _create_type_name (src/detail/type_support_common.cpp:31-49): "<pkg>::msg::" + "dds_::" + Name + "_"
    assert m.TwistStamped.DDS_TYPE == "geometry_msgs::msg::dds_::TwistStamped_"
    assert m.LaserScan.DDS_TYPE == "sensor_msgs::msg::dds_::LaserScan_"


# --- liveliness tokens -------------------------------------------------------------------------------


def parse_token_as_rmw_zenoh(key: str) -> dict[str, str]:
    """The checks rmw_zenoh_cpp's ``Entity::make(const std::string & keyexpr)`` (src/detail/liveliness_utils.cpp
    :484-567 in 0.1.9, unchanged in 0.2.10) and ``keyexpr_to_qos`` (:301-372) apply to a token it discovers;
    a token that fails any of them is dropped from its graph ("Received invalid liveliness token ...")."""
    parts = key.split("/")
    assert len(parts) >= 9 and all(parts), key  # KEYEXPR_INDEX_MIN + 1 parts, none empty
    assert parts[0] == "@ros2_lv" and parts[5] in {"NN", "MP", "MS", "SS", "SC"}
    int(parts[1])
    fields = dict(zip(("domain", "zid", "nid", "id", "kind", "enclave", "ns", "node"), parts[1:9], strict=True))
    if parts[5] == "NN":
        return fields
    assert len(parts) == 13, key  # KEYEXPR_INDEX_MAX + 1
    fields.update(topic=parts[9].replace("%", "/"), type=parts[10], hash=parts[11].replace("%", "/"))
    qos = parts[12].split(":")
    assert len(qos) >= 6
    assert [len(qos[i].split(",")) >= n for i, n in ((2, 2), (3, 2), (4, 2), (5, 3))] == [True] * 4
    for enum_field, allowed in ((qos[0], {"", "0", "1", "2", "3"}), (qos[1], {"", "0", "1", "2", "3"}),
                                (qos[2].split(",")[0], {"", "0", "1", "2", "3"}),
                                (qos[5].split(",")[0], {"", "0", "1", "3", "4"})):
        assert enum_field in allowed  # str_to_qos_* maps (Humble has no BEST_AVAILABLE)
    for number in [*qos[2].split(",")[1:], *qos[3].split(","), *qos[4].split(","), *qos[5].split(",")[1:]]:
        assert number == "" or number.isdigit()
    return fields


def test_liveliness_tokens_humble_and_jazzy() -> None:
    """docs/design.md examples (0.2.10; 0.1.9 has the same examples and says the hash chunk is
    TypeHashNotSupported, line 184): the talker's publisher, depth 7 -> QoS chunk ``::,7:,:,:,,``."""
    jazzy = entity_token("MP", 0, TALKER_ZID, 0, 10, "talker", "chatter", m.String, qos="::,7:,:,:,,")
    assert jazzy == (f"@ros2_lv/0/{TALKER_ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                     f"{STRING_HASH}/::,7:,:,:,,")
    humble = entity_token("MP", 0, TALKER_ZID, 0, 10, "talker", "chatter", m.String, qos="::,7:,:,:,,",
                          type_hash=HUMBLE_TYPE_HASH)
    assert humble == jazzy.replace(STRING_HASH, "TypeHashNotSupported")
    assert node_token(0, TALKER_ZID, 0, "talker") == f"@ros2_lv/0/{TALKER_ZID}/0/0/NN/%/%/talker"
    # what we announce passes rmw_zenoh's own token parser, namespaced or not, in both hash styles
    for ns in ("", "robot1", "/fleet/r2"):
        for h in (None, HUMBLE_TYPE_HASH):
            tok = entity_token("MS", 3, TALKER_ZID, 0, 4, "hdlrm_runtime", "hdlrm/status", m.String, ns, type_hash=h)
            f = parse_token_as_rmw_zenoh(tok)
            assert f["topic"] == "/" + "/".join(p for p in (ns.strip("/"), "hdlrm/status") if p)
            assert f["hash"] == (h or STRING_HASH) and f["ns"] == ("%" + ns.strip("/").replace("/", "%"))
        parse_token_as_rmw_zenoh(node_token(3, TALKER_ZID, 0, "hdlrm_runtime", ns))


# --- attachment --------------------------------------------------------------------------------------


def test_attachment_is_what_the_zenoh_ext_serializer_writes() -> None:
    """rmw_zenoh_cpp's AttachmentData::serialize_to_zbytes (src/detail/attachment_helpers.cpp:67-74 in
    0.1.9 and 0.2.10) runs zenoh-cpp's ext::Serializer over int64, int64, std::array<uint8_t, 16>; zenoh-cpp
    serializes a std::array as a sequence, i.e. exactly as zenoh-ext serializes bytes. zenoh-python's
    z_serialize is the same (Rust) serializer, so it is the reference here. docs/design.md ("Publishers"):
    8 bytes sequence number LE, 8 bytes timestamp LE, 1 byte GID length (always 16), 16 bytes GID."""
    gid = bytes(range(16))
    att = Attachment(1, 0x0102030405060708, gid)
    ref = zenoh.ext.z_serialize((zenoh.ext.Int64(1), zenoh.ext.Int64(0x0102030405060708), gid)).to_bytes()
    assert att.encode() == ref and len(ref) == ATTACHMENT_SIZE == 33
    assert ref.hex() == "0100000000000000" "0807060504030201" "10" "000102030405060708090a0b0c0d0e0f"
    assert Attachment.decode(ref) == att


def test_legacy_attachment_of_humble_010_011_and_jazzy_020_023_is_read() -> None:
    """Until upstream/0.1.1 (Humble) and 0.2.3 (Jazzy) serialize_to_zbytes wrote each field after its name:
    ``serialize(std::string("sequence_number")); serialize(sequence_number_); ... "source_timestamp" ...
    "source_gid" ...``; 0.1.2 and 0.2.4 dropped the names ("Change serialization format in
    attachment_helpers.cpp", backport of ros2/rmw_zenoh#601)."""
    gid = bytes(range(16, 32))
    ref = zenoh.ext.z_serialize(("sequence_number", zenoh.ext.Int64(7), "source_timestamp",
                                 zenoh.ext.Int64(-5), "source_gid", gid)).to_bytes()
    assert len(ref) == LEGACY_ATTACHMENT_SIZE == 77
    assert Attachment.decode(ref) == Attachment(7, -5, gid)
    assert Attachment(7, -5, gid).encode_legacy() == ref
    with pytest.raises(AttachmentError, match="field names"):
        Attachment.decode(ref.replace(b"source_gid", b"source_uid"))
    with pytest.raises(AttachmentError, match="gid length"):
        Attachment.decode(ref[:60] + b"\x08" + ref[61:])
    with pytest.raises(AttachmentError, match="77"):
        Attachment.decode(ref[:-1])


# --- CDR ---------------------------------------------------------------------------------------------


def test_cdr_payload_as_rmw_zenoh_writes_it() -> None:
    """src/detail/cdr.cpp: eprosima::fastcdr::Cdr(buffer, DEFAULT_ENDIAN, DDS_CDR); type_support.cpp
    serialize_ros_message: serialize_encapsulation() then the fields; publish() sends
    get_serialized_data_length() bytes, i.e. no padding after the last field. On a little-endian host:
    header 00 01 00 00, alignment counted from after the header. demo_nodes_cpp talker's first message:"""
    hello = bytes.fromhex("00010000" "0f000000") + b"Hello World: 1\x00"
    assert len(hello) == 23  # body of 19 bytes: not padded to a multiple of 4
    assert m.String("Hello World: 1").encode() == hello
    assert m.String.decode(hello).data == "Hello World: 1"
    assert m.Bool(True).encode() == b"\x00\x01\x00\x00\x01"
    assert m.Bool.decode(b"\x00\x01\x00\x00\x01").data is True


# --- on the wire: a Humble graph ---------------------------------------------------------------------


def test_default_publications_miss_a_humble_subscriber_publish_humble_hash_reaches_it() -> None:
    """A Humble rmw_zenoh_cpp subscription declares an (advanced) subscriber on its exact topic key
    (rmw_subscription_data.cpp:154, TopicInfo's key with TypeHashNotSupported): our RIHS01 keys never match
    it. With publish_humble_hash our key is its key, with the 33-byte attachment its callback requires
    (:199-209: no attachment -> dropped), and our tokens carry the Humble hash."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    humble_key = f"0/robot1/cmd_vel/{m.TwistStamped.DDS_TYPE}/TypeHashNotSupported"
    msg = m.TwistStamped(m.Header(m.Time(1, 2), "base_link"), m.Twist(m.Vector3(0.25), m.Vector3(z=0.5)))
    with zenoh.open(make_zenoh_config([], [ep])) as humble_node:
        got: list[tuple[bytes, bytes | None]] = []
        lock = threading.Lock()

        def on_sample(s: zenoh.Sample) -> None:
            with lock:
                got.append((s.payload.to_bytes(), None if s.attachment is None else s.attachment.to_bytes()))

        humble_node.declare_subscriber(humble_key, on_sample)
        tokens: set[str] = set()
        humble_node.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: tokens.add(str(s.key_expr)),
                                                    history=True)
        with ZenohTransport(connect=[ep], listen=[], key_style="rmw_zenoh", namespace="robot1") as jazzy_style:
            pub = jazzy_style.publisher("cmd_vel", m.TwistStamped)
            # a marker on the Humble key from the same session, after our put: one session, one link, so
            # once the marker is seen our publication would have been delivered already had it matched
            assert wait_until(lambda: (pub.put(msg), jazzy_style.session.put(humble_key, b"marker"),
                                       any(p == b"marker" for p, _ in got))[2])
            assert all(p == b"marker" for p, _ in got)  # the RIHS01-keyed publications never arrived
        got.clear()
        with ZenohTransport(connect=[ep], listen=[], key_style="rmw_zenoh", namespace="robot1",
                            publish_humble_hash=True) as humble_style:
            assert humble_style.accept_humble_hash  # implied: the graph is Humble
            pub = humble_style.publisher("cmd_vel", m.TwistStamped)
            humble_style.subscribe_latest("estop", m.Bool)
            assert pub.key == humble_key
            # markers of the first phase may still arrive after the clear (the machine under load): skip them
            ours = lambda: [(p, a) for p, a in got if p != b"marker"]  # noqa: E731
            assert wait_until(lambda: (pub.put(msg, timestamp_ns=42), bool(ours()))[1])
            payload, att = ours()[-1]
            assert payload == msg.encode() and att is not None
            decoded = Attachment.decode(att)
            assert len(att) == 33 and decoded.source_timestamp_ns == 42 and decoded.sequence_number >= 1
            zid = humble_style.zid
            want_mp = (f"@ros2_lv/0/{zid}/0/1/MP/%/%robot1/hdlrm_runtime/%robot1%cmd_vel/{m.TwistStamped.DDS_TYPE}/"
                       "TypeHashNotSupported/::,10:,:,:,,")
            want_ms = (f"@ros2_lv/0/{zid}/0/2/MS/%/%robot1/hdlrm_runtime/%robot1%estop/{m.Bool.DDS_TYPE}/"
                       "TypeHashNotSupported/::,10:,:,:,,")
            assert wait_until(lambda: {want_mp, want_ms} <= tokens)
            for tok in (want_mp, want_ms):
                parse_token_as_rmw_zenoh(tok)


@pytest.mark.parametrize("layout", ["compact", "legacy"])
def test_humble_publisher_samples_are_received_in_both_attachment_layouts(layout: str) -> None:
    """What a Humble talker puts (0.1.2+: 33-byte attachment; 0.1.0-0.1.1: the 77-byte one) reaches a
    runtime with publish_humble_hash (or accept_humble_hash) and decodes; the legacy layout from a Jazzy
    0.2.0-0.2.3 publisher (RIHS01 key) passes a default transport too."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    att = Attachment(3, 1_700_000_000_000_000_000, b"\x05" * 16)
    raw_att = att.encode() if layout == "compact" else att.encode_legacy()
    humble_key = f"0/estop/{m.Bool.DDS_TYPE}/TypeHashNotSupported"
    jazzy_key = f"0/estop/{m.Bool.DDS_TYPE}/{m.Bool.TYPE_HASH}"
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh", publish_humble_hash=True) as humble_rt, \
            zenoh.open(make_zenoh_config([ep], [])) as talker:
        got: list[Received[m.Bool]] = []
        humble_rt.subscribe_latest("estop", m.Bool, got.append)
        assert wait_until(lambda: (talker.put(humble_key, m.Bool(True).encode(), attachment=raw_att), bool(got))[1])
        assert got[-1].msg.data is True and got[-1].attachment == att and got[-1].key == humble_key
        assert got[-1].source == "gid:" + "05" * 16
        assert humble_rt.stats.snapshot()["wire_mismatches"] == {}
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(listen=[ep], key_style="rmw_zenoh") as default_rt, \
            zenoh.open(make_zenoh_config([ep], [])) as jazzy_talker:
        got2: list[Received[m.Bool]] = []
        default_rt.subscribe_latest("estop", m.Bool, got2.append)
        assert wait_until(lambda: (jazzy_talker.put(jazzy_key, m.Bool(True).encode(), attachment=raw_att),
                                   bool(got2))[1])
        assert got2[-1].attachment == att


def test_publish_humble_type_hash_config_defaults_false_and_reaches_the_runtime_publications(
        tmp_path, caplog: pytest.LogCaptureFixture) -> None:
    """zenoh.publish_humble_type_hash through RuntimeConfig -> ZenohRuntime: hdlrm/status goes out on the key a
    Humble `ros2 topic echo /hdlrm/status` subscribes to, and the ready line says the switch is on."""
    caplog.set_level(logging.INFO, logger="hdlrm.runtime")
    from hdlrm.runtime.node import ZenohRuntime
    from hdlrm.runtime.policies.onnx_q import OnnxPolicy

    assert RuntimeConfig().zenoh.publish_humble_type_hash is False
    assert load_config(None).zenoh.publish_humble_type_hash is False
    assert config_from_dict({"zenoh": {"publish_humble_type_hash": True}}).zenoh.publish_humble_type_hash is True
    port = free_port()
    cfg = RuntimeConfig()
    cfg.zenoh.listen, cfg.zenoh.connect = [f"tcp/127.0.0.1:{port}"], []
    cfg.zenoh.key_style = "rmw_zenoh"
    cfg.zenoh.publish_humble_type_hash = True
    cfg.can.channel = fresh_channel("humble_pub")
    cfg.control.status_period_s = 0.1
    nodes = FakeODrives(cfg.can.channel)
    rt = ZenohRuntime(OnnxPolicy(write_policy(tmp_path / "p.onnx")), cfg)
    stop = threading.Event()
    th = threading.Thread(target=rt.run, args=(stop,))
    th.start()
    statuses: list[tuple[str, bytes | None]] = []
    try:
        with zenoh.open(make_zenoh_config([f"tcp/127.0.0.1:{port}"], [])) as humble_echo:
            humble_echo.declare_subscriber(
                f"0/hdlrm/status/{m.String.DDS_TYPE}/TypeHashNotSupported",
                lambda s: statuses.append((m.String.decode(s.payload.to_bytes()).data,
                                           None if s.attachment is None else s.attachment.to_bytes())))
            assert wait_until(lambda: bool(statuses), 10.0)
            text, att = statuses[-1]
            assert text.startswith("{") and att is not None and len(att) == ATTACHMENT_SIZE

            def ready() -> list[str]:  # logged right after the threads start: may come after the first status
                return [r.getMessage() for r in list(caplog.records) if r.getMessage().startswith("runtime ready")]

            assert wait_until(lambda: bool(ready()), 10.0)
            assert "publish_humble_type_hash on (our keys carry TypeHashNotSupported" in ready()[0]
    finally:
        stop.set()
        th.join(10)
        nodes.close()
    assert not th.is_alive()
