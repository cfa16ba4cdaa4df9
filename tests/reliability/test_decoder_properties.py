"""Property-based tests (hypothesis) for every wire decoder the runtime has.

For each decoder: any bytes give a value or the project's decode error (a :class:`DecodeError` with a
one-line message), never another exception; valid values round-trip. Decoders: every ROS 2 message class
(``messages.ALL_MESSAGES``, so a new message is covered without touching this file), the raw CDR reader, the
rmw_zenoh attachment, the ODrive CANSimple frames and the CAN-over-Zenoh frames.

Examples are derandomized (the same every run) and no example database is written, so the suite is
deterministic and leaves nothing behind; sizes are kept small so the whole file runs in seconds.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import typing
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hdlrm.runtime.contract.errors import DecodeError
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.ros2.cdr import CdrError, CdrReader, CdrWriter
from hdlrm.runtime.ros2.keys import ATTACHMENT_SIZE, Attachment, AttachmentError
from hdlrm.runtime.transport.zenoh_can_bus import decode_frame, encode_frame

FUZZ = settings(max_examples=80, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
ROUND_TRIP = settings(FUZZ, max_examples=40)

HEADERS = [b"\x00\x01\x00\x00", b"\x00\x00\x00\x00", b"\x00\x07\x00\x00", b"\x00\x06\x00\x00",
           b"\x00\x01\x00\x03", b"\x00\x01\x00\xff", b"\x01\x01\x00\x00"]


def _one_line(e: BaseException) -> None:
    assert str(e) and "\n" not in str(e), repr(e)


# --- strategies for any message class, from its dataclass fields ---------------------------------------

#: fields carried as float32 on the wire (a float64 value would not survive, or not even encode)
F32_FIELDS = {
    "LaserScan": {"angle_min", "angle_max", "angle_increment", "time_increment", "scan_time", "range_min",
                  "range_max"},
    "MapMetaData": {"resolution"},
}
#: integer fields by wire type (others: uint8-safe 0..255, encodable as any integer type)
INT_RANGES = {
    ("Time", "sec"): (-(2**31), 2**31 - 1),
    ("Time", "nanosec"): (0, 2**32 - 1),
    ("Image", "height"): (0, 2**32 - 1),
    ("Image", "width"): (0, 2**32 - 1),
    ("Image", "step"): (0, 2**32 - 1),
    ("MapMetaData", "width"): (0, 2**32 - 1),
    ("MapMetaData", "height"): (0, 2**32 - 1),
}
TEXT = st.text(alphabet=st.characters(exclude_categories=("Cs",)), max_size=12)


def _array_strategy(default: np.ndarray) -> st.SearchStrategy[np.ndarray]:
    dt = default.dtype
    if dt.kind == "f":
        elements = st.floats(width=dt.itemsize * 8, allow_nan=True, allow_infinity=True)
    else:
        info = np.iinfo(dt)
        elements = st.integers(int(info.min), int(info.max))
    shape = st.just(default.shape) if default.size else st.tuples(st.integers(0, 12))
    return hnp.arrays(dt, shape, elements=elements)


def _field_strategy(cls: type, name: str, tp: Any, default: Any) -> st.SearchStrategy[Any]:
    if isinstance(tp, type) and issubclass(tp, m.Message):
        return message_strategy(tp)
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        return st.lists(message_strategy(item), max_size=3)
    if tp is float:
        return st.floats(width=32 if name in F32_FIELDS.get(cls.__name__, ()) else 64)
    if tp is bool:
        return st.booleans()
    if tp is int:
        lo, hi = INT_RANGES.get((cls.__name__, name), (0, 255))
        return st.integers(lo, hi)
    if tp is str:
        return TEXT
    if tp is bytes:
        return st.binary(max_size=24)
    if tp is np.ndarray:
        return _array_strategy(default)
    raise AssertionError(f"{cls.__name__}.{name}: no strategy for {tp}")


_CACHE: dict[type, st.SearchStrategy[Any]] = {}


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    """Instances of a message dataclass with every field drawn (NaN / inf floats, empty and filled arrays)."""
    if cls not in _CACHE:
        hints = typing.get_type_hints(cls)
        default = cls()
        fields = {f.name: _field_strategy(cls, f.name, hints[f.name], getattr(default, f.name))
                  for f in dataclasses.fields(cls)}
        _CACHE[cls] = st.builds(cls, **fields)
    return _CACHE[cls]


def _decode(cls: type, data: bytes) -> Any:
    if cls is m.LaserScan:  # structural decoding only: layouts are checked separately
        return m.LaserScan.decode(data, max_beams=None, check_layout=False)
    return cls.decode(data)


MESSAGES = list(m.ALL_MESSAGES)


# --- ROS 2 messages ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.one_of(st.binary(max_size=200), st.tuples(st.sampled_from(HEADERS), st.binary(max_size=200)).map(
    lambda t: t[0] + t[1])))
def test_any_bytes_decode_or_raise_the_decode_error(cls: type, data: bytes) -> None:
    for decode in (cls.decode, lambda d: _decode(cls, d)):
        try:
            decode(data)
        except m.MessageDecodeError as e:
            _one_line(e)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
@ROUND_TRIP
@given(data=st.data())
def test_valid_messages_round_trip(cls: type, data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    try:
        wire = msg.encode()
    except (struct.error, OverflowError, ValueError):
        assume(False)  # not representable on the wire (e.g. an int too large for its field)
    back = _decode(cls, wire)
    assert type(back) is cls
    assert back.encode() == wire  # bit-exact, NaN payloads included
    assert _decode(cls, memoryview(wire)).encode() == wire


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.data())
def test_mutated_valid_messages_decode_or_raise_the_decode_error(cls: type, data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    try:
        wire = bytearray(msg.encode())
    except (struct.error, OverflowError, ValueError):
        assume(False)
    op = data.draw(st.sampled_from(["flip", "truncate", "insert", "count"]))
    if op == "flip":
        for _ in range(data.draw(st.integers(1, 4))):
            i = data.draw(st.integers(0, len(wire) - 1))
            wire[i] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "truncate":
        del wire[data.draw(st.integers(0, len(wire) - 1)):]
    elif op == "insert":
        i = data.draw(st.integers(0, len(wire)))
        wire[i:i] = data.draw(st.binary(min_size=1, max_size=8))
    else:  # overwrite an aligned 4-byte word with a huge count (sequence / string lengths)
        i = 4 + 4 * data.draw(st.integers(0, max(0, (len(wire) - 8) // 4)))
        wire[i:i + 4] = struct.pack("<I", data.draw(st.sampled_from([2**31, 2**32 - 1, 10**9, 500_000])))
    for decode in (cls.decode, lambda d: _decode(cls, d)):
        try:
            decode(bytes(wire))
        except m.MessageDecodeError as e:
            _one_line(e)


@FUZZ
@given(data=st.binary(max_size=64))
def test_non_bytes_input_is_a_decode_error(data: bytes) -> None:
    for bad in (data.decode("latin-1"), list(data), None, 3.5):
        with pytest.raises(m.MessageDecodeError):
            m.Odometry.decode(bad)  # type: ignore[arg-type]


# --- raw CDR -------------------------------------------------------------------------------------------

_OPS: dict[str, tuple[st.SearchStrategy[Any], Any, Any]] = {
    # name: (value strategy, write(w, v), read(r) -> v)
    "u8": (st.integers(0, 255), lambda w, v: w.u8(v), lambda r: r.u8()),
    "i8": (st.integers(-128, 127), lambda w, v: w.i8(v), lambda r: r.i8()),
    "bool": (st.booleans(), lambda w, v: w.boolean(v), lambda r: r.boolean()),
    "u16": (st.integers(0, 2**16 - 1), lambda w, v: w.u16(v), lambda r: r.u16()),
    "i32": (st.integers(-(2**31), 2**31 - 1), lambda w, v: w.i32(v), lambda r: r.i32()),
    "u64": (st.integers(0, 2**64 - 1), lambda w, v: w.u64(v), lambda r: r.u64()),
    "f32": (st.floats(width=32, allow_nan=False), lambda w, v: w.f32(v), lambda r: r.f32()),
    "f64": (st.floats(allow_nan=False), lambda w, v: w.f64(v), lambda r: r.f64()),
    "string": (TEXT.filter(lambda s: "\x00" not in s), lambda w, v: w.string(v), lambda r: r.string()),
    "octets": (st.binary(max_size=12), lambda w, v: w.octets(v), lambda r: r.octets()),
    "f4[]": (st.lists(st.floats(width=32, allow_nan=False), max_size=6), lambda w, v: w.array(np.array(v, "f4"), "f4"),
             lambda r: r.array("f4").tolist()),
    "f8[3]": (st.lists(st.floats(allow_nan=False), min_size=3, max_size=3),
              lambda w, v: w.array(np.array(v, "f8"), "f8", 3), lambda r: r.array("f8", 3).tolist()),
}


@ROUND_TRIP
@given(data=st.data())
def test_cdr_writer_reader_round_trip_any_field_sequence(data: st.DataObject) -> None:
    names = data.draw(st.lists(st.sampled_from(sorted(_OPS)), max_size=10))
    values = [data.draw(_OPS[n][0]) for n in names]
    w = CdrWriter()
    for n, v in zip(names, values, strict=True):
        _OPS[n][1](w, v)
    wire = w.getvalue()
    r = CdrReader(wire)
    back = [_OPS[n][2](r) for n in names]
    assert back == values
    assert r.remaining() == 0
    r.finish()


@FUZZ
@given(data=st.binary(max_size=120), names=st.lists(st.sampled_from(sorted(_OPS)), max_size=12))
def test_cdr_reader_on_any_bytes_raises_only_cdr_error(data: bytes, names: list[str]) -> None:
    try:
        r = CdrReader(data)
        for n in names:
            _OPS[n][2](r)
        r.finish()
    except CdrError as e:
        assert isinstance(e, DecodeError)
        _one_line(e)


# --- rmw_zenoh attachment --------------------------------------------------------------------------------


@FUZZ
@given(data=st.one_of(st.binary(max_size=64), st.binary(min_size=ATTACHMENT_SIZE, max_size=ATTACHMENT_SIZE)))
def test_attachment_any_bytes(data: bytes) -> None:
    try:
        a = Attachment.decode(data)
    except AttachmentError as e:
        _one_line(e)
    else:
        assert len(data) == ATTACHMENT_SIZE and a.encode() == data


@ROUND_TRIP
@given(seq=st.integers(-(2**63), 2**63 - 1), ts=st.integers(-(2**63), 2**63 - 1), gid=st.binary(min_size=16,
                                                                                            max_size=16))
def test_attachment_round_trip(seq: int, ts: int, gid: bytes) -> None:
    a = Attachment(seq, ts, gid)
    assert Attachment.decode(a.encode()) == a


# --- ODrive CANSimple ------------------------------------------------------------------------------------

FRAMES = st.builds(
    lambda arb, ext, rtr, data: can.Message(arbitration_id=arb if ext else arb & 0x7FF, is_extended_id=ext,
                                            is_remote_frame=rtr, data=b"" if rtr else data,
                                            dlc=8 if rtr else len(data), check=False),
    st.integers(0, 2**29 - 1), st.booleans(), st.booleans(), st.binary(max_size=8))
DECODERS = sorted({*od._DECODERS.values()}, key=lambda f: f.__name__)


@FUZZ
@given(frame=FRAMES)
def test_cansimple_any_frame_parses_or_raises_the_frame_error(frame: can.Message) -> None:
    try:
        od.parse(frame)
    except od.OdriveFrameError as e:
        _one_line(e)
    for decode in DECODERS:
        try:
            decode(frame)
        except od.OdriveFrameError as e:
            _one_line(e)


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


F32 = st.floats(width=32, allow_nan=False)


@ROUND_TRIP
@given(node=st.integers(0, od.NODE_ID_MAX), vel=F32, ff=F32, state=st.integers(0, 2**32 - 1),
       err=st.integers(0, 2**32 - 1), pos=F32, mode=st.integers(0, 2**32 - 1), imode=st.integers(0, 2**32 - 1),
       ep=st.integers(0, 2**16 - 1), value=st.binary(max_size=4))
def test_cansimple_round_trip(node: int, vel: float, ff: float, state: int, err: int, pos: float, mode: int,
                              imode: int, ep: int, value: bytes) -> None:
    def parsed(msg: can.Message) -> Any:
        n, _, payload = od.parse(msg)
        assert n == node
        return payload

    assert parsed(od.encode_set_input_vel(node, vel, ff)) == od.InputVel(_f32(vel), _f32(ff))
    assert parsed(od.encode_set_axis_state(node, state)) == state
    hb = od.Heartbeat(err, state & 0xFF, 0, True)
    assert parsed(od.encode_heartbeat(node, hb)) == hb
    est = od.EncoderEstimates(_f32(pos), _f32(vel))
    if math.isfinite(est.pos_rev) and math.isfinite(est.vel_rev_s):
        assert parsed(od.encode_encoder_estimates(node, est)) == est
    else:  # an infinite estimate is a malformed frame (it would leave the integrated odometry non-finite)
        with pytest.raises(od.OdriveFrameError):
            parsed(od.encode_encoder_estimates(node, est))
    cm = parsed(od.encode_set_controller_mode(node, mode, imode))
    assert (cm.control_mode, cm.input_mode) == (mode, imode)
    sdo = parsed(od.encode_txsdo(node, ep, value))
    assert (sdo.endpoint_id, sdo.value) == (ep, value)
    rx = parsed(od.encode_rxsdo_write(node, ep, "float", vel))
    assert (rx.opcode, rx.endpoint_id, struct.unpack("<f", rx.value)[0]) == (od.SdoOpcode.WRITE, ep, _f32(vel))


# --- CAN over Zenoh -------------------------------------------------------------------------------------


@FUZZ
@given(data=st.one_of(st.binary(max_size=100), st.binary(max_size=90).map(lambda b: b"\xca" + b)))
def test_can_over_zenoh_any_bytes(data: bytes) -> None:
    try:
        msg, _ = decode_frame(data)
    except DecodeError as e:
        assert isinstance(e, ValueError)  # what ZenohCanBus counts as malformed
        _one_line(e)
    else:
        assert len(msg.data) <= 64


@ROUND_TRIP
@given(arb=st.integers(0, 2**29 - 1), ext=st.booleans(), rtr=st.booleans(), fd=st.booleans(),
       data=st.binary(max_size=64), sender=st.integers(0, 2**32 - 1),
       ts=st.floats(min_value=1.0, max_value=2e9))
def test_can_over_zenoh_round_trip(arb: int, ext: bool, rtr: bool, fd: bool, data: bytes, sender: int,
                                   ts: float) -> None:
    if not fd:
        data = data[:8]
    if rtr:
        data = b""  # a remote frame carries no data (its DLC says how much it asks for)
    msg = can.Message(timestamp=ts, arbitration_id=arb if ext else arb & 0x7FF, is_extended_id=ext,
                      is_remote_frame=rtr, is_fd=fd, data=data, dlc=len(data), check=False)
    back, who = decode_frame(encode_frame(msg, sender))
    assert who == sender and back.timestamp == ts
    assert (back.arbitration_id, back.is_extended_id, back.is_remote_frame, back.is_fd, bytes(back.data), back.dlc) == (
        msg.arbitration_id, ext, rtr, fd, data, len(data))


def test_suite_covers_every_message_class() -> None:
    assert math.isfinite(len(MESSAGES)) and {c.__name__ for c in MESSAGES} >= {
        "Bool", "Odometry", "PoseStamped", "LaserScan", "Image", "String", "TwistStamped"}
