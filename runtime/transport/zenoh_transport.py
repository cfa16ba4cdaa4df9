"""Typed publish/subscribe of ROS 2 messages over Zenoh, in ``bridge`` or ``rmw_zenoh`` key style.

A :class:`ZenohTransport` owns one Zenoh session. Close it explicitly (``close()`` or ``with``): zenoh
callback threads are not daemons, so a session left open keeps the process alive.

Receiving never raises on bad data: a payload that does not decode is counted in
``transport.stats.decode_failures[topic]`` and dropped, so a malformed publisher cannot kill the loop
(a subscription with ``on_unreadable`` is told about it, as about an oversize one: the estop engages).
In rmw_zenoh style a sample whose key names another type or type hash, or that lacks a well-formed
attachment, is counted in ``transport.stats.wire_mismatches[topic]`` and dropped before decoding.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh

from hdlrm.runtime.contract.errors import ConfigError, TransportError, describe, one_line
from hdlrm.runtime.ros2.keys import (
    HUMBLE_TYPE_HASH,
    Attachment,
    AttachmentError,
    AttachmentSource,
    KeyStyle,
    entity_token,
    node_token,
    topic_key,
)
from hdlrm.runtime.ros2.messages import Message, MessageDecodeError
from hdlrm.runtime.transport.endpoints import endpoint_error

M = TypeVar("M", bound=Message)
log = logging.getLogger("hdlrm.runtime.transport.zenoh_transport")

#: How many handler error texts are kept (the count is kept in full): a handler that fails on every sample
#: at 30 Hz must not grow the process.
HANDLER_ERRORS_KEPT = 16

#: Default listener: an ephemeral port on loopback. Since Zenoh 1.9 peers only exchange data over direct
#: links (a clique; routers no longer broker between peers), so a peer that listens nowhere gets no data
#: from other peers that share its router. Port 0 keeps it loopback-only; gossip tells the others where.
DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:0",)


def make_zenoh_config(
    connect: Sequence[str] = (),
    listen: Sequence[str] = DEFAULT_LISTEN,
    multicast: bool = False,
    mode: str = "peer",
    config_file: str | None = None,
) -> zenoh.Config:
    """The one Zenoh config builder: explicit endpoints, multicast scouting off (unless ``multicast=True``).

    ``listen`` defaults to :data:`DEFAULT_LISTEN`; ``listen=[]`` means the session listens nowhere (fine
    for a direct link to a router or a listening peer; zenoh's own default would be every interface).
    ``config_file`` (json5, e.g. deploy/zenoh.json5 or deploy/zenoh-secure.json5: TLS, access control) is
    loaded first (:func:`load_zenoh_file`); explicit arguments override it, except that empty
    ``connect``/``listen`` leave the file's endpoints alone. A file that names no listen endpoints gets
    :data:`DEFAULT_LISTEN`, never zenoh's every-interface default. ``multicast=True`` is for code only:
    a file cannot turn multicast scouting on. Raises :class:`ConfigError` (one line).
    """
    for ep in (*connect, *listen):
        bad = endpoint_error(ep)
        if bad is not None:
            raise ConfigError(f"zenoh endpoint {bad}")
    conf = load_zenoh_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    if connect or not config_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not isinstance(json.loads(conf.get_json("listen/endpoints")), list):
        # not set in the file: zenoh would listen on tcp/[::]:0, i.e. on every interface
        conf.insert_json5("listen/endpoints", json.dumps(list(DEFAULT_LISTEN)))
    return conf


_RUST_SOURCE_SUFFIX = re.compile(r"\s+at /\S+\.rs:\d+\.?\s*$")


def load_zenoh_file(path: str) -> zenoh.Config:
    """A Zenoh json5 config file, checked: it must parse (zenoh rejects unknown keys) and must not turn
    multicast scouting on (the house rule: peers meet only through explicit endpoints). Left unset, it
    is turned off by :func:`make_zenoh_config`. Raises :class:`ConfigError` with a one-line message
    (zenoh's own text, less the path of its Rust source file)."""
    try:
        conf = zenoh.Config.from_file(path)
    except Exception as e:  # noqa: BLE001 - zenoh.ZError (parse error, missing file, unknown key)
        raise ConfigError(f"zenoh config {path}: {one_line(_RUST_SOURCE_SUFFIX.sub('', str(e)))}") from None
    if json.loads(conf.get_json("scouting/multicast/enabled")) is True:
        raise ConfigError(
            f"zenoh config {path} turns multicast scouting on; set scouting.multicast.enabled: false "
            "(peers must meet only through explicit endpoints)"
        )
    # a missing certificate or key would only fail when the session opens (exit 1, restarted forever)
    for key in _ZENOH_FILE_KEYS:
        named = json.loads(conf.get_json(key))
        if isinstance(named, str) and named and not os.access(named, os.R_OK):
            raise ConfigError(f"zenoh config {path}: {key.replace('/', '.')} '{named}' is missing or not readable")
    return conf


#: Zenoh config keys that name files the session reads at open time (TLS material, usrpwd dictionary).
_ZENOH_FILE_KEYS = tuple(f"transport/link/tls/{k}" for k in (
    "root_ca_certificate", "listen_private_key", "listen_certificate", "connect_private_key",
    "connect_certificate")) + ("transport/auth/usrpwd/dictionary_file",)


@dataclass
class Received(Generic[M]):
    """A decoded sample: the message, when it arrived (``time.monotonic_ns()``), its key and attachment,
    and who says they sent it (:func:`sample_source`)."""

    msg: M
    arrival_ns: int
    topic: str
    key: str
    attachment: Attachment | None = None
    #: "gid:<hex>" (rmw_zenoh attachment) / "zid:<hex>" (source_info, bridge style) / None. Identifies,
    #: does not authenticate: the sender writes both (docs/security.md).
    source: str | None = None


@dataclass(frozen=True)
class Unreadable:
    """A sample that reached a subscription and passed the wire checks, but could not be read: ``kind``
    "oversize" (over the subscription's payload cap, not copied) or "decode" (the payload does not decode).
    Handed to a subscription's ``on_unreadable`` hook after it was counted (the estop topic engages on it)."""

    topic: str
    kind: str
    reason: str
    arrival_ns: int
    source: str | None = None


def sample_source(sample: zenoh.Sample, attachment: Attachment | None) -> str | None:
    """The sender's claimed identity: the rmw_zenoh publisher GID from the attachment, else the Zenoh session
    id of the sample's ``source_info`` (set by this project's bridge-style publishers), else None."""
    if attachment is not None:
        gid: bytes = attachment.gid
        return "gid:" + gid.hex()
    info = sample.source_info
    if info is None:
        return None
    return f"zid:{info.source_id.zid}"


@dataclass
class TransportStats:
    """Per-topic counters (topic as given to subscribe/publisher). Updated from zenoh threads."""

    received: dict[str, int] = field(default_factory=dict)
    decode_failures: dict[str, int] = field(default_factory=dict)
    last_decode_error: dict[str, str] = field(default_factory=dict)
    published: dict[str, int] = field(default_factory=dict)
    #: rmw_zenoh style: samples dropped before decoding for a wrong DDS type name or RIHS01 type hash in
    #: the key, or a missing / malformed attachment (see :meth:`Subscription._check_rmw`)
    wire_mismatches: dict[str, int] = field(default_factory=dict)
    last_wire_mismatch: dict[str, str] = field(default_factory=dict)
    #: samples dropped before decoding (or copying) because the payload exceeded the subscription's cap
    oversize: dict[str, int] = field(default_factory=dict)
    last_oversize: dict[str, int] = field(default_factory=dict)  # its size in bytes
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def _inc(self, d: dict[str, int], topic: str) -> None:
        with self._lock:
            d[topic] = d.get(topic, 0) + 1

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {
                "received": dict(self.received),
                "decode_failures": dict(self.decode_failures),
                "last_decode_error": dict(self.last_decode_error),
                "published": dict(self.published),
                "wire_mismatches": dict(self.wire_mismatches),
                "last_wire_mismatch": dict(self.last_wire_mismatch),
                "oversize": dict(self.oversize),
                "last_oversize": dict(self.last_oversize),
            }


class SubscriptionClosed(TransportError):
    """recv() on a subscription (or transport) that has been closed."""


class _LatestSlot(Generic[M]):
    """One-element mailbox: put() replaces, take() empties; take(timeout) waits for a put."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Received[M] | None = None
        self._closed = False
        self.superseded = 0  # items replaced before anyone took them

    def put(self, item: Received[M]) -> None:
        with self._cond:
            if self._item is not None:
                self.superseded += 1
            self._item = item
            self._cond.notify_all()

    def take(self, timeout: float | None) -> Received[M] | None:
        with self._cond:
            if self._item is None and not self._closed and (timeout is None or timeout > 0):
                self._cond.wait_for(lambda: self._item is not None or self._closed, timeout)
            item, self._item = self._item, None
            if item is None and self._closed:
                raise SubscriptionClosed("subscription is closed")
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class Subscription(Generic[M]):
    """A typed subscription, in one of three modes.

    * ``ring`` (no handler, default): a ``zenoh.handlers.RingChannel(1)`` holds the newest *raw* sample;
      :meth:`try_take` / :meth:`recv` decode it. ``arrival_ns`` is when it was taken, and a malformed
      sample overwritten by a newer one before it is taken is never seen (so never counted).
    * ``slot`` (no handler, ``latest="slot"``): each sample is decoded on arrival in a zenoh callback
      thread (every malformed one is counted, ``arrival_ns`` is the true arrival time) and only the newest
      good one is kept; :meth:`try_take` / :meth:`recv` (with timeout) hand it out. Use this for the
      sample that triggers a control cycle and whose arrival starts the latency clock.
    * callback (handler given): each decoded sample is passed to the handler on a zenoh thread.
    """

    def __init__(self, transport: ZenohTransport, topic: str, msg_cls: type[M], key: str,
                 handler: Callable[[Received[M]], Any] | None, latest: str = "ring", *,
                 max_payload: int | None = None, decoder: Callable[[bytes], M] | None = None,
                 on_unreadable: Callable[[Unreadable], Any] | None = None):
        if latest not in ("ring", "slot"):
            raise ValueError(f"latest must be 'ring' or 'slot', got {latest!r}")
        self.topic, self.msg_cls, self.key = topic, msg_cls, key
        #: payloads larger than this (bytes) are dropped and counted before they are copied or decoded
        self.max_payload = max_payload
        self._decoder: Callable[[bytes], M] = decoder if decoder is not None else msg_cls.decode
        #: called (on the receiving thread) with every sample dropped as oversize or undecodable
        self._on_unreadable = on_unreadable
        self._t = transport
        self._handler = handler
        self._slot: _LatestSlot[M] | None = None
        sess = transport.session
        # Subscriber[Handler[Sample]] in ring mode (recv/try_recv, only called there), Subscriber[None] otherwise
        self._sub: zenoh.Subscriber[Any]
        if handler is None and latest == "ring":
            self.mode = "ring"
            self._sub = sess.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        else:
            self.mode = "callback" if handler is not None else "slot"
            if handler is None:
                self._slot = _LatestSlot()
                self._handler = self._slot.put
            self._sub = sess.declare_subscriber(key, self._on_sample)
        self._token = transport._announce("MS", topic, msg_cls)

    @property
    def superseded(self) -> int:
        """slot mode: good samples replaced by a newer one before being taken (skipped cycles)."""
        return 0 if self._slot is None else self._slot.superseded

    def _check_rmw(self, sample: zenoh.Sample) -> Attachment | str:
        """rmw_zenoh style: the sample's attachment, or why the sample is refused. The key's DDS type name
        must be ours and its type hash our RIHS01 hash: a sample of another definition would decode into
        garbage or be a spoof. The transport's ``accept_humble_hash`` (or ``publish_humble_hash``) also lets
        Humble's hash-less ``TypeHashNotSupported`` through (any *other* hash is still refused); ``any_hash``
        lets every hash through. rmw_zenoh_cpp attaches the sequence/timestamp/GID record to every sample
        (33 bytes; 77 in its first releases, see :class:`Attachment`), so a sample without one did not come
        from it."""
        key = str(sample.key_expr)
        parts = key.rsplit("/", 2)
        if len(parts) != 3 or parts[1] != self.msg_cls.DDS_TYPE:
            return f"type {parts[-2] if len(parts) == 3 else key!r}, expected {self.msg_cls.DDS_TYPE}"
        type_hash = parts[2]
        if type_hash != self.msg_cls.TYPE_HASH and not self._t.any_hash:
            if type_hash != HUMBLE_TYPE_HASH:
                return f"type hash {type_hash[:80]}, expected {self.msg_cls.TYPE_HASH}"
            if not self._t.accept_humble_hash:
                return (f"type hash {HUMBLE_TYPE_HASH} (a ROS 2 Humble publisher; refused unless "
                        f"zenoh.accept_humble_type_hash), expected {self.msg_cls.TYPE_HASH}")
        raw = sample.attachment
        if raw is None:
            return "no rmw_zenoh attachment"
        try:
            return Attachment.decode(raw.to_bytes())
        except AttachmentError as e:
            return f"malformed attachment: {e}"

    def _decode(self, sample: zenoh.Sample, arrival_ns: int) -> Received[M] | None:
        t = self._t
        att: Attachment | None = None
        if t.key_style == "rmw_zenoh":
            checked = self._check_rmw(sample)
            if isinstance(checked, str):
                t.stats._inc(t.stats.wire_mismatches, self.topic)
                t.stats.last_wire_mismatch[self.topic] = checked
                return None
            att = checked
        if self.max_payload is not None and (size := len(sample.payload)) > self.max_payload:
            with t.stats._lock:  # nothing copied, nothing decoded: a 50 MB sample costs a length check
                t.stats.oversize[self.topic] = t.stats.oversize.get(self.topic, 0) + 1
                t.stats.last_oversize[self.topic] = size
            self._unreadable(sample, att, arrival_ns, "oversize",
                             f"payload of {size} bytes over the {self.max_payload}-byte cap")
            return None
        payload = sample.payload.to_bytes()
        if t.tap is not None:  # recording: the raw CDR exactly as received, malformed samples included
            t.tap(self.topic, self.msg_cls, payload, arrival_ns, False)
        try:
            msg = self._decoder(payload)
        except MessageDecodeError as e:
            t.stats._inc(t.stats.decode_failures, self.topic)
            t.stats.last_decode_error[self.topic] = str(e)
            self._unreadable(sample, att, arrival_ns, "decode", str(e))
            return None
        # bridge style carries no attachment; a foreign one is ignored (the payload is still good)
        t.stats._inc(t.stats.received, self.topic)
        return Received(msg, arrival_ns, self.topic, str(sample.key_expr), att, sample_source(sample, att))

    def _unreadable(self, sample: zenoh.Sample, att: Attachment | None, arrival_ns: int, kind: str,
                    reason: str) -> None:
        if self._on_unreadable is None:
            return
        try:
            self._on_unreadable(Unreadable(self.topic, kind, reason, arrival_ns, sample_source(sample, att)))
        except Exception as e:  # noqa: BLE001 - as for handlers: never kill the zenoh thread
            self._t._handler_failed(self.topic, e)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic_ns()
        rcv = self._decode(sample, arrival)
        if rcv is not None and self._handler is not None:
            try:
                self._handler(rcv)
            except Exception as e:  # noqa: BLE001 - a handler bug must not silently kill the zenoh thread
                self._t._handler_failed(self.topic, e)

    def try_take(self) -> Received[M] | None:
        """The newest sample not yet taken (decoded), or None. Not for callback mode."""
        if self._slot is not None:
            return self._slot.take(0)
        if self.mode != "ring":
            raise RuntimeError("try_take() is for subscriptions without a handler")
        s = self._sub.try_recv()
        return None if s is None else self._decode(s, time.monotonic_ns())

    def recv(self, timeout: float | None = None) -> Received[M] | None:
        """Wait for the next sample. None: it did not decode (ring; counted) or ``timeout`` s passed.
        Raises :class:`SubscriptionClosed` (slot) or a zenoh error (ring) once closed."""
        if self._slot is not None:
            return self._slot.take(timeout)
        if self.mode != "ring":
            raise RuntimeError("recv() is for subscriptions without a handler")
        s: zenoh.Sample | None
        if timeout is None:
            s = self._sub.recv()
        else:  # RingChannel has no timed recv: poll
            end = time.monotonic() + timeout
            while (s := self._sub.try_recv()) is None:
                if time.monotonic() >= end:
                    return None
                time.sleep(0.0005)
        return self._decode(s, time.monotonic_ns())

    def undeclare(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._sub.undeclare()
        if self._slot is not None:
            self._slot.close()


class TypedPublisher(Generic[M]):
    """``put(msg)`` encodes to CDR and publishes; in rmw_zenoh style with the 33-byte attachment (which
    Humble >= 0.1.2 and Jazzy >= 0.2.4 subscribers read; their first releases read only the legacy one)."""

    def __init__(self, transport: ZenohTransport, topic: str, msg_cls: type[M], key: str, attach: bool):
        self.topic, self.msg_cls, self.key = topic, msg_cls, key
        self._t = transport
        self._pub = transport.session.declare_publisher(key)
        self.attachments: AttachmentSource | None = AttachmentSource() if attach else None
        # bridge style: name ourselves in source_info (rmw_zenoh style names the GID in the attachment),
        # so a receiver's estop authority can tell senders apart (identifies, does not authenticate)
        self._source_id = self._pub.id
        self._source_sn = 0
        self._token = transport._announce("MP", topic, msg_cls)

    def put(self, msg: M, timestamp_ns: int | None = None) -> None:
        """``timestamp_ns``: attachment source time (ns since the epoch), default now."""
        if not isinstance(msg, self.msg_cls):
            raise TypeError(f"publisher on '{self.topic}' takes {self.msg_cls.__name__}, got {type(msg).__name__}")
        self.put_bytes(msg.encode(), timestamp_ns)

    def put_bytes(self, payload: bytes, timestamp_ns: int | None = None) -> None:
        """Publish an already-encoded payload (tests use it to inject garbage)."""
        if self.attachments is not None:
            self._pub.put(payload, attachment=self.attachments.next(timestamp_ns).encode())
        else:
            self._source_sn += 1
            self._pub.put(payload, source_info=zenoh.SourceInfo(self._source_id, self._source_sn))
        self._t.stats._inc(self._t.stats.published, self.topic)
        if self._t.tap is not None:
            self._t.tap(self.topic, self.msg_cls, payload, time.monotonic_ns(), True)

    def undeclare(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        self._pub.undeclare()


class ZenohTransport:
    """One Zenoh session plus the key-style rules. Use as a context manager or call open()/close()."""

    def __init__(
        self,
        connect: Sequence[str] = (),
        listen: Sequence[str] = DEFAULT_LISTEN,
        *,
        key_style: KeyStyle = "bridge",
        namespace: str = "",
        domain_id: int = 0,
        multicast: bool = False,
        config: zenoh.Config | None = None,
        config_file: str | None = None,
        any_hash: bool = False,
        accept_humble_hash: bool = False,
        publish_humble_hash: bool = False,
        node_name: str = "hdlrm_runtime",
        announce: bool | None = None,
    ) -> None:
        """``any_hash``: rmw_zenoh style, accept any type hash in the key (e.g. Humble's
        ``TypeHashNotSupported``); off by default: only our RIHS01 hash and a well-formed attachment pass.
        ``accept_humble_hash``: rmw_zenoh style, accept Humble's literal ``TypeHashNotSupported`` as well as
        our RIHS01 hash, and still refuse (and count) any other RIHS01 hash, i.e. another message
        definition; the DDS type name and attachment checks are unchanged. Off by default.
        ``publish_humble_hash``: rmw_zenoh style, put Humble's ``TypeHashNotSupported`` instead of our RIHS01
        hash in the keys we publish to and in our liveliness tokens, so that ROS 2 Humble rmw_zenoh_cpp
        subscribers (which subscribe to the exact key, hash chunk included) receive our publications; Jazzy
        and later subscribers then do not. Implies ``accept_humble_hash`` (a Humble graph). Off by default.
        ``announce``: declare rmw_zenoh liveliness tokens (a node ``node_name`` and one per publisher /
        subscription) so ROS 2 graph tools list them; default: on in rmw_zenoh style, off in bridge style."""
        if key_style not in ("bridge", "rmw_zenoh"):
            raise ValueError(f"unknown key style {key_style!r} (expected bridge or rmw_zenoh)")
        self.key_style: KeyStyle = key_style
        self.namespace = namespace
        self.domain_id = int(domain_id)
        self.any_hash = any_hash
        self.publish_humble_hash = publish_humble_hash
        self.accept_humble_hash = accept_humble_hash or publish_humble_hash
        #: the type-hash chunk of our publication keys and liveliness tokens (None: each type's RIHS01 hash)
        self.outbound_type_hash: str | None = HUMBLE_TYPE_HASH if publish_humble_hash else None
        if config is None:
            config = make_zenoh_config(connect, listen, multicast, config_file=config_file or None)
        self._config = config
        self._session: zenoh.Session | None = None
        self._entities: list[Subscription[Any] | TypedPublisher[Any]] = []
        self.stats = TransportStats()
        #: the latest HANDLER_ERRORS_KEPT handler failures, "topic: Type: message" (one line each)
        self.handler_errors: deque[str] = deque(maxlen=HANDLER_ERRORS_KEPT)
        self.handler_error_count = 0
        self._error_lock = threading.Lock()
        self._failed_topics: set[str] = set()
        self.node_name = node_name
        self.announce = (key_style == "rmw_zenoh") if announce is None else announce
        self._node_token: Any = None
        self._next_entity_id = 1
        #: Recording hook (hdlrm.runtime.recording): ``tap(topic, msg_cls, cdr, monotonic_ns, outgoing)`` for
        #: every sample received (before decoding) and published. Must not block (it runs on zenoh threads).
        self.tap: Callable[[str, type[Message], bytes, int, bool], None] | None = None

    def _handler_failed(self, topic: str, e: Exception) -> None:
        # called on zenoh threads; the first failure of a topic is logged with its traceback
        with self._error_lock:
            self.handler_error_count += 1
            first = topic not in self._failed_topics
            self._failed_topics.add(topic)
            self.handler_errors.append(f"{topic}: {describe(e)}")
        if first:
            log.error("handler for '%s' failed (further failures are counted in status)", topic, exc_info=e)

    # --- lifecycle -------------------------------------------------------------------------------
    def open(self) -> ZenohTransport:
        if self._session is None:
            self._session = zenoh.open(self._config)
            if self.announce:
                key = node_token(self.domain_id, self.zid, 0, self.node_name, self.namespace)
                self._node_token = self._session.liveliness().declare_token(key)
        return self

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def _announce(self, kind: str, topic: str, msg_cls: type[Message]) -> Any:
        if not self.announce:
            return None
        eid, self._next_entity_id = self._next_entity_id, self._next_entity_id + 1
        key = entity_token(kind, self.domain_id, self.zid, 0, eid, self.node_name, topic, msg_cls,  # type: ignore[arg-type]
                           self.namespace, type_hash=self.outbound_type_hash)
        return self.session.liveliness().declare_token(key)

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent."""
        sess, self._session = self._session, None
        if sess is None:
            return
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._entities.clear()
        if self._node_token is not None:
            try:
                self._node_token.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
            self._node_token = None
        sess.close()

    def __enter__(self) -> ZenohTransport:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("ZenohTransport is not open")
        return self._session

    # --- keys ------------------------------------------------------------------------------------
    def pub_key(self, topic: str, msg_cls: type[Message]) -> str:
        return topic_key(topic, msg_cls, self.key_style, self.namespace, self.domain_id, self.outbound_type_hash)

    def sub_key(self, topic: str, msg_cls: type[Message]) -> str:
        """The publish key; in rmw_zenoh style with the type and hash chunks as ``*``, so that a sample of
        another type or hash still reaches the subscription and is counted (``stats.wire_mismatches``)
        instead of vanishing unseen. Only the expected type and hash are accepted (:meth:`Subscription._check_rmw`)."""
        key: str = topic_key(topic, msg_cls, self.key_style, self.namespace, self.domain_id)
        if self.key_style == "rmw_zenoh":
            key = key.rsplit("/", 2)[0] + "/*/*"
        return key

    # --- entities --------------------------------------------------------------------------------
    def subscribe_latest(
        self,
        topic: str,
        msg_cls: type[M],
        handler: Callable[[Received[M]], Any] | None = None,
        *,
        latest: str = "ring",
        max_payload: int | None = None,
        decoder: Callable[[bytes], M] | None = None,
        on_unreadable: Callable[[Unreadable], Any] | None = None,
    ) -> Subscription[M]:
        """Subscribe to ``topic``. No handler: only the newest sample is kept (sensors), in a
        RingChannel(1) (``latest="ring"``) or decoded on arrival into a one-slot mailbox
        (``latest="slot"``); take it with ``try_take()`` / ``recv(timeout)``. With a handler: each decoded
        sample is passed to it (zenoh thread) with its arrival time. Undecodable samples are counted in
        ``stats.decode_failures``, never passed on. See :class:`Subscription`.

        ``max_payload``: samples larger than this many bytes are dropped before they are copied or decoded
        (counted in ``stats.oversize``). ``decoder``: bytes -> message instead of ``msg_cls.decode`` (e.g.
        LaserScan.decode with the configured beam limit); it must raise only MessageDecodeError.
        ``on_unreadable``: called with an :class:`Unreadable` for every sample dropped as oversize or
        undecodable (after counting; rmw_zenoh wire mismatches are not passed on), for topics where an
        unreadable sample must be acted on rather than dropped (the estop)."""
        sub = Subscription(self, topic, msg_cls, self.sub_key(topic, msg_cls), handler, latest,
                           max_payload=max_payload, decoder=decoder, on_unreadable=on_unreadable)
        self._entities.append(sub)
        return sub

    def publisher(self, topic: str, msg_cls: type[M]) -> TypedPublisher[M]:
        pub = TypedPublisher(self, topic, msg_cls, self.pub_key(topic, msg_cls), self.key_style == "rmw_zenoh")
        self._entities.append(pub)
        return pub
