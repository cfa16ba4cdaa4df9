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
  ``ZenohTransport(any_hash=True)`` accepts any hash.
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
#: keys carry this literal where Jazzy and later put ``RIHS01_<sha256>``.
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
) -> str:
    """Key expression a publisher of ``msg_cls`` on ``topic`` puts to."""
    name = qualified_topic(topic, namespace)
    if style == "bridge":
        return name
    if style == "rmw_zenoh":
        if not 0 <= int(domain_id) <= 232:
            raise ValueError(f"ROS_DOMAIN_ID {domain_id} is outside 0..232")
        return f"{int(domain_id)}/{name}/{msg_cls.DDS_TYPE}/{msg_cls.TYPE_HASH}"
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

_ATT = struct.Struct("<qqB16s")
ATTACHMENT_SIZE = _ATT.size  # 33
GID_SIZE = 16


class AttachmentError(DecodeError):
    """An attachment is not the 33-byte rmw_zenoh layout. The message is one line."""


@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh >= 0.2.4 sample attachment: int64 LE sequence number, int64 LE source timestamp (ns since
    the UNIX epoch), uint8 GID length (16), 16-byte publisher GID. 33 bytes in all."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"gid must be {GID_SIZE} bytes, got {len(self.gid)}")
        return _ATT.pack(self.sequence_number, self.source_timestamp_ns, GID_SIZE, self.gid)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Attachment:
        mv = memoryview(data).cast("B")
        if mv.nbytes != ATTACHMENT_SIZE:
            raise AttachmentError(f"attachment is {mv.nbytes} bytes, expected {ATTACHMENT_SIZE}")
        seq, ts, n, gid = _ATT.unpack(mv)
        if n != GID_SIZE:
            raise AttachmentError(f"attachment gid length byte is {n}, expected {GID_SIZE}")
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
# Format from rmw_zenoh_cpp liveliness_utils.cpp (Entity::Entity): '/' in names is mangled to '%', an
# empty namespace or enclave is '%', and the QoS chunk is reliability:durability:history,depth:deadline:
# lifespan:liveliness with empty = rmw default; rmw_zenoh's own nodes show the depth explicitly, e.g.
# "::,10:,:,:,," for a default rclcpp publisher (reliable, volatile, keep-last 10), which we announce too.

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
) -> str:
    """Publisher (``MP``) or subscription (``MS``) token of ``topic`` for a node in ``namespace``."""
    fqn = "/" + qualified_topic(topic, namespace)
    return (
        f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/%/{mangle(_ns_fqn(namespace))}/"
        f"{node_name}/{mangle(fqn)}/{msg_cls.DDS_TYPE}/{msg_cls.TYPE_HASH}/{qos}"
    )
