"""Typed publish/subscribe of ROS 2 messages over Zenoh, in ``bridge`` or ``rmw_zenoh`` key style.

A :class:`ZenohTransport` owns one Zenoh session. Close it explicitly (``close()`` or ``with``): zenoh
callback threads are not daemons, so a session left open keeps the process alive.

Receiving never raises on bad data: a payload that does not decode is counted in
``transport.stats.decode_failures[topic]`` and dropped, so a malformed publisher cannot kill the loop.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh

from .keys import (
    Attachment,
    AttachmentError,
    AttachmentSource,
    KeyStyle,
    entity_token,
    node_token,
    subscribe_key,
    topic_key,
)
from .messages import Message, MessageDecodeError

M = TypeVar("M", bound=Message)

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
    """A Zenoh config with explicit endpoints and multicast scouting off (unless ``multicast=True``).

    ``listen`` defaults to :data:`DEFAULT_LISTEN`; ``listen=[]`` means the session listens nowhere (fine
    for a direct link to a router or a listening peer; zenoh's own default would be every interface).
    ``config_file`` (json5, e.g. deploy/zenoh.json5) is loaded first; explicit arguments override it,
    except that empty ``connect``/``listen`` leave the file's endpoints alone.
    """
    for ep in (*connect, *listen):
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"zenoh endpoint {ep!r} is not of the form proto/address:port")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    if connect or not config_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


@dataclass
class Received(Generic[M]):
    """A decoded sample: the message, when it arrived (``time.monotonic_ns()``), its key and attachment."""

    msg: M
    arrival_ns: int
    topic: str
    key: str
    attachment: Attachment | None = None


@dataclass
class TransportStats:
    """Per-topic counters (topic as given to subscribe/publisher). Updated from zenoh threads."""

    received: dict[str, int] = field(default_factory=dict)
    decode_failures: dict[str, int] = field(default_factory=dict)
    last_decode_error: dict[str, str] = field(default_factory=dict)
    published: dict[str, int] = field(default_factory=dict)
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
            }


class Subscription(Generic[M]):
    """A typed subscription. In ring mode (no handler) call :meth:`try_take` / :meth:`recv`; in callback
    mode decoded messages go to the handler on a zenoh thread."""

    def __init__(self, transport: ZenohTransport, topic: str, msg_cls: type[M], key: str,
                 handler: Callable[[Received[M]], Any] | None):
        self.topic, self.msg_cls, self.key = topic, msg_cls, key
        self._t = transport
        self._handler = handler
        sess = transport.session
        if handler is None:
            self._sub = sess.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        else:
            self._sub = sess.declare_subscriber(key, self._on_sample)
        self._token = transport._announce("MS", topic, msg_cls)

    def _decode(self, sample: zenoh.Sample, arrival_ns: int) -> Received[M] | None:
        t = self._t
        try:
            msg = self.msg_cls.decode(sample.payload.to_bytes())
        except MessageDecodeError as e:
            t.stats._inc(t.stats.decode_failures, self.topic)
            t.stats.last_decode_error[self.topic] = str(e)
            return None
        att = None
        raw = sample.attachment
        if raw is not None:
            try:
                att = Attachment.decode(raw.to_bytes())
            except AttachmentError:
                att = None  # foreign attachment: the payload is still good
        t.stats._inc(t.stats.received, self.topic)
        return Received(msg, arrival_ns, self.topic, str(sample.key_expr), att)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic_ns()
        rcv = self._decode(sample, arrival)
        if rcv is not None and self._handler is not None:
            try:
                self._handler(rcv)
            except Exception as e:  # noqa: BLE001 - a handler bug must not silently kill the zenoh thread
                self._t.handler_errors.append(f"{self.topic}: {type(e).__name__}: {e}")

    def try_take(self) -> Received[M] | None:
        """Ring mode: the newest sample not yet taken (decoded), or None. Arrival time = now."""
        s = self._sub.try_recv()
        return None if s is None else self._decode(s, time.monotonic_ns())

    def recv(self) -> Received[M] | None:
        """Ring mode: block for the next sample; None if it does not decode (counted)."""
        s = self._sub.recv()
        return self._decode(s, time.monotonic_ns())

    def undeclare(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        self._sub.undeclare()


class TypedPublisher(Generic[M]):
    """``put(msg)`` encodes to CDR and publishes; in rmw_zenoh style with the 33-byte attachment."""

    def __init__(self, transport: ZenohTransport, topic: str, msg_cls: type[M], key: str, attach: bool):
        self.topic, self.msg_cls, self.key = topic, msg_cls, key
        self._t = transport
        self._pub = transport.session.declare_publisher(key)
        self.attachments: AttachmentSource | None = AttachmentSource() if attach else None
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
            self._pub.put(payload)
        self._t.stats._inc(self._t.stats.published, self.topic)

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
        any_hash: bool = True,
        node_name: str = "hdlrm_runtime",
        announce: bool | None = None,
    ) -> None:
        """``announce``: declare rmw_zenoh liveliness tokens (a node ``node_name`` and one per publisher /
        subscription) so ROS 2 graph tools list them; default: on in rmw_zenoh style, off in bridge style."""
        if key_style not in ("bridge", "rmw_zenoh"):
            raise ValueError(f"unknown key style {key_style!r} (expected bridge or rmw_zenoh)")
        self.key_style: KeyStyle = key_style
        self.namespace = namespace
        self.domain_id = int(domain_id)
        self.any_hash = any_hash
        if config is None:
            config = make_zenoh_config(connect, listen, multicast, config_file=config_file or None)
        self._config = config
        self._session: zenoh.Session | None = None
        self._entities: list[Subscription[Any] | TypedPublisher[Any]] = []
        self.stats = TransportStats()
        self.handler_errors: list[str] = []
        self.node_name = node_name
        self.announce = (key_style == "rmw_zenoh") if announce is None else announce
        self._node_token: Any = None
        self._next_entity_id = 1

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
                           self.namespace)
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
        return topic_key(topic, msg_cls, self.key_style, self.namespace, self.domain_id)

    def sub_key(self, topic: str, msg_cls: type[Message]) -> str:
        return subscribe_key(topic, msg_cls, self.key_style, self.namespace, self.domain_id, self.any_hash)

    # --- entities --------------------------------------------------------------------------------
    def subscribe_latest(
        self, topic: str, msg_cls: type[M], handler: Callable[[Received[M]], Any] | None = None
    ) -> Subscription[M]:
        """Subscribe to ``topic``. No handler: a RingChannel(1) keeps only the newest sample (sensors);
        take it with ``try_take()``. With a handler: each decoded sample is passed to it (zenoh thread)
        with its arrival time; undecodable samples are counted, not passed."""
        sub = Subscription(self, topic, msg_cls, self.sub_key(topic, msg_cls), handler)
        self._entities.append(sub)
        return sub

    def publisher(self, topic: str, msg_cls: type[M]) -> TypedPublisher[M]:
        pub = TypedPublisher(self, topic, msg_cls, self.pub_key(topic, msg_cls), self.key_style == "rmw_zenoh")
        self._entities.append(pub)
        return pub
