"""ROS 2 topic names -> Zenoh key expressions, and the rmw_zenoh attachment.

Two styles (docs/wire-format.md has the full table):

* ``bridge`` -- as zenoh-bridge-ros2dds routes DDS topics: key = ``[ns/]topic`` without the leading
  '/', payload = CDR with its encapsulation header, no attachment.
* ``rmw_zenoh`` -- as rmw_zenoh_cpp (ROS 2 Jazzy): key =
  ``<domain_id>/[ns/]topic/<DDS type name>/<RIHS01 type hash>``, and every sample carries a 33-byte
  attachment (:class:`Attachment`). The transport subscribes with ``*`` in place of the type and hash so
  that a sample of another definition (or Humble's ``TypeHashNotSupported``) reaches it, and then refuses
  and counts it; see ``Subscription._check_rmw``. ``ZenohTransport(accept_humble_hash=True)`` (the
  runtime's ``zenoh.accept_humble_type_hash``) also accepts :data:`HUMBLE_TYPE_HASH`, and
  ``ZenohTransport(any_hash=True)`` accepts any hash. ``ZenohTransport(publish_humble_hash=True)`` (the
  runtime's ``zenoh.publish_humble_type_hash``) puts :data:`HUMBLE_TYPE_HASH` in our own publication keys
  and liveliness tokens, because a Humble subscriber subscribes to the exact key, hash chunk included.

Checked against the rmw_zenoh_cpp source (ros2-gbp/rmw_zenoh-release tags upstream/0.1.9 = Humble,
commit d60045d71ca16efcc7b98ac9bd076426b9e8340e, and upstream/0.2.10 = Jazzy, commit
70d155975adf9b2a1a920c02b247d9f2b6e6467f; docs/ros2.md "Checked against rmw_zenoh source" has the table):
the two branches build keys, tokens and attachments with the same code; only the hash chunk differs.
"""

from __future__ import annotations

import os
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

from hdlrm.runtime.contract.errors import DecodeError
from hdlrm.runtime.ros2.messages import Message

KeyStyle = Literal["bridge", "rmw_zenoh"]
KEY_STYLES: tuple[str, ...] = ("bridge", "rmw_zenoh")

#: The type-hash key chunk of ROS 2 Humble's rmw_zenoh_cpp: Humble predates REP 2011 type hashes, so its
#: keys carry this literal where Jazzy and later put ``RIHS01_<sha256>`` (rmw_zenoh_cpp 0.1.9,
#: src/detail/rmw_publisher_data.cpp:75 and rmw_subscription_data.cpp:78: ``const char * type_hash_c_str =
#: "TypeHashNotSupported";``, used for both the data key and the liveliness token).
HUMBLE_TYPE_HASH = "TypeHashNotSupported"

# ROS 2 name tokens: alphanumerics and '_', not starting with a digit (design.ros2.org topic names).
_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def qualified_topic(topic: str, namespace: str = "") -> str:
    """``("/scan", "robot1")`` -> ``"robot1/scan"``: namespace prefix, no leading/trailing '/'.

    Raises ValueError (one line) on names that are not valid ROS 2 names or would not be valid
    Zenoh key chunks (empty chunks, wildcards, '$', '#', '?', spaces, ...).
    """
    parts = [p for p in (namespace.strip("/"), topic.strip("/")) if p]
    name = "/".join(parts)
    if not topic.strip("/"):
        raise ValueError(f"empty topic name {topic!r}")
    for tok in name.split("/"):
        if not _TOKEN.match(tok):
            raise ValueError(f"invalid ROS topic name '{namespace}' + '{topic}': bad token {tok!r}")
    return name


def topic_key(
    topic: str,
    msg_cls: type[Message],
    style: KeyStyle = "bridge",
    namespace: str = "",
    domain_id: int = 0,
    type_hash: str | None = None,
) -> str:
    """Key expression a publisher of ``msg_cls`` on ``topic`` puts to. ``type_hash``: the hash chunk in
    rmw_zenoh style, default ``msg_cls.TYPE_HASH`` (Jazzy and later); :data:`HUMBLE_TYPE_HASH` for Humble.

    rmw_zenoh_cpp builds it in ``TopicInfo::TopicInfo`` (liveliness_utils.cpp:76-94, identical in 0.1.9 and
    0.2.10): ``to_string(domain_id) + "/" + strip_slashes(fq topic) + "/" + type + "/" + type_hash``."""
    name = qualified_topic(topic, namespace)
    if style == "bridge":
        return name
    if style == "rmw_zenoh":
        if not 0 <= int(domain_id) <= 232:
            raise ValueError(f"ROS_DOMAIN_ID {domain_id} is outside 0..232")
        chunk = msg_cls.TYPE_HASH if type_hash is None else type_hash
        return f"{int(domain_id)}/{name}/{msg_cls.DDS_TYPE}/{chunk}"
    raise ValueError(f"unknown key style {style!r} (expected one of {', '.join(KEY_STYLES)})")


def subscribe_key(
    topic: str,
    msg_cls: type[Message],
    style: KeyStyle = "bridge",
    namespace: str = "",
    domain_id: int = 0,
    any_hash: bool = True,
) -> str:
    """Key expression to subscribe to; in rmw_zenoh style the hash chunk is ``*`` unless ``any_hash=False``."""
    key = topic_key(topic, msg_cls, style, namespace, domain_id)
    if style == "rmw_zenoh" and any_hash:
        key = key.rsplit("/", 1)[0] + "/*"
    return key


# --- rmw_zenoh attachment ---------------------------------------------------------------------------

# rmw_zenoh_cpp writes the attachment with the zenoh-ext serializer (AttachmentData::serialize_to_zbytes,
# src/detail/attachment_helpers.cpp): int64 and int64 little-endian, then std::array<uint8_t, 16>, which
# zenoh-cpp serializes as a sequence: LEB128 length (one byte, 0x10) and the 16 bytes. Humble hard-codes 16
# (its RMW_GID_STORAGE_SIZE is 24), Jazzy uses RMW_GID_STORAGE_SIZE (16): the same 33 bytes on the wire.
# The first releases of each branch (Humble 0.1.0-0.1.1, Jazzy 0.2.0-0.2.3) wrote each field after its name
# as a zenoh-ext string (LEB128 length + UTF-8): the 77-byte "legacy" layout, accepted on input only.
_ATT = struct.Struct("<qqB16s")
ATTACHMENT_SIZE = _ATT.size  # 33
GID_SIZE = 16
_LEGACY_ATT = struct.Struct("<16sq17sq11sB16s")
_LEGACY_NAMES = (b"\x0fsequence_number", b"\x10source_timestamp", b"\x0asource_gid")
LEGACY_ATTACHMENT_SIZE = _LEGACY_ATT.size  # 77


class AttachmentError(DecodeError):
    """An attachment is neither rmw_zenoh layout (33 bytes, or the 77-byte legacy one). One-line message."""


@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh sample attachment: int64 LE sequence number, int64 LE source timestamp (ns since the UNIX
    epoch), uint8 GID length (16), 16-byte publisher GID. 33 bytes in all (Humble >= 0.1.2, Jazzy >= 0.2.4).
    :meth:`decode` also reads the 77-byte string-keyed layout of Humble 0.1.0-0.1.1 / Jazzy 0.2.0-0.2.3;
    :meth:`encode` writes only the 33-byte one (what current releases of both branches read)."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"gid must be {GID_SIZE} bytes, got {len(self.gid)}")
        return _ATT.pack(self.sequence_number, self.source_timestamp_ns, GID_SIZE, self.gid)

    def encode_legacy(self) -> bytes:
        """The 77-byte layout of rmw_zenoh_cpp Humble 0.1.0-0.1.1 / Jazzy 0.2.0-0.2.3 (tests use it)."""
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"gid must be {GID_SIZE} bytes, got {len(self.gid)}")
        seq_name, ts_name, gid_name = _LEGACY_NAMES
        return _LEGACY_ATT.pack(seq_name, self.sequence_number, ts_name, self.source_timestamp_ns, gid_name,
                                GID_SIZE, self.gid)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Attachment:
        mv = memoryview(data).cast("B")
        if mv.nbytes == LEGACY_ATTACHMENT_SIZE:
            return cls._decode_legacy(mv)
        if mv.nbytes != ATTACHMENT_SIZE:
            raise AttachmentError(
                f"attachment is {mv.nbytes} bytes, expected {ATTACHMENT_SIZE} (or {LEGACY_ATTACHMENT_SIZE}, legacy)"
            )
        seq, ts, n, gid = _ATT.unpack(mv)
        if n != GID_SIZE:
            raise AttachmentError(f"attachment gid length byte is {n}, expected {GID_SIZE}")
        return cls(seq, ts, gid)

    @classmethod
    def _decode_legacy(cls, mv: memoryview) -> Attachment:
        seq_name, seq, ts_name, ts, gid_name, n, gid = _LEGACY_ATT.unpack(mv)
        if (seq_name, ts_name, gid_name) != _LEGACY_NAMES:
            raise AttachmentError("77-byte attachment without the legacy sequence_number/source_timestamp/"
                                  "source_gid field names")
        if n != GID_SIZE:
            raise AttachmentError(f"legacy attachment gid length byte is {n}, expected {GID_SIZE}")
        return cls(seq, ts, gid)


@dataclass
class AttachmentSource:
    """Per-publisher attachment generator: a stable random GID and a sequence number from 1, as
    rmw_zenoh_cpp numbers its publications. Thread-safe."""

    gid: bytes = field(default_factory=lambda: os.urandom(GID_SIZE))
    next_sequence: int = 1
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def next(self, timestamp_ns: int | None = None) -> Attachment:
        with self._lock:
            seq = self.next_sequence
            self.next_sequence += 1
        return Attachment(seq, time.time_ns() if timestamp_ns is None else int(timestamp_ns), self.gid)


# --- rmw_zenoh liveliness tokens (graph discovery: `ros2 node list`, `ros2 topic info`) ---------------
# Format from rmw_zenoh_cpp liveliness_utils.cpp (Entity::Entity, identical in Humble 0.1.9 and Jazzy
# 0.2.10): '/' in names is mangled to '%', an empty namespace or enclave is '%' (rcl's "/" mangled), and the
# QoS chunk (qos_to_keyexpr) is reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,
# lifespan_ns:liveliness,lease_s,lease_ns where a field equal to rmw_zenoh's own default (qos.cpp: reliable,
# volatile, keep-last, depth 42, infinite durations, automatic) is left empty. A default rclcpp publisher
# (depth 10) is therefore "::,10:,:,:,,", which we announce too. (Humble 0.1.0-0.1.1 and Jazzy 0.2.0-0.2.2
# had transient-local as their default durability, so they read our empty durability as transient local;
# that only affects their QoS-compatibility events, not data.)

LIVELINESS_PREFIX = "@ros2_lv"
DEFAULT_QOS_KEY = "::,10:,:,:,,"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def _ns_fqn(namespace: str) -> str:
    ns = namespace.strip("/")
    return "/" + ns if ns else "/"


def node_token(domain_id: int, zid: str, node_id: int, node_name: str, namespace: str = "") -> str:
    """``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/%/<ns>/<node>``."""
    if not _TOKEN.match(node_name):
        raise ValueError(f"invalid ROS node name {node_name!r}")
    return f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{mangle(_ns_fqn(namespace))}/{node_name}"


def entity_token(
    kind: Literal["MP", "MS"],
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    node_name: str,
    topic: str,
    msg_cls: type[Message],
    namespace: str = "",
    qos: str = DEFAULT_QOS_KEY,
    type_hash: str | None = None,
) -> str:
    """Publisher (``MP``) or subscription (``MS``) token of ``topic`` for a node in ``namespace``;
    ``type_hash`` as in :func:`topic_key` (default ``msg_cls.TYPE_HASH``, :data:`HUMBLE_TYPE_HASH` on Humble)."""
    fqn = "/" + qualified_topic(topic, namespace)
    chunk = msg_cls.TYPE_HASH if type_hash is None else type_hash
    return (
        f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/%/{mangle(_ns_fqn(namespace))}/"
        f"{node_name}/{mangle(fqn)}/{msg_cls.DDS_TYPE}/{mangle(chunk)}/{qos}"
    )
