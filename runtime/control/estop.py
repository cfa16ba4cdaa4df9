"""The estop topic's message rules: engage on anything that says ``true``, release only on an exact ``false``.

A released estop lets the robot drive again, so the release must be unambiguous: a std_msgs/Bool ``false``
is exactly five bytes, the little-endian CDR encapsulation header ``00 01 00 00`` and one zero byte, or the
same ``false`` with its XTypes end padding declared (``00 01 00 03`` + four zero bytes;
docs/wire-format.md). Trailing bytes, a non-zero options field (``00 01 00 ff``) or a big-endian header are
not a release: they are counted as rejected on ``estop`` and the estop stays latched. A ``true`` that
decodes engages even if the payload is otherwise sloppy (stopping is always safe), and so does a payload
that does not decode at all (``ControlLoop.on_estop_unreadable``: we cannot tell what it says).
"""

from __future__ import annotations

from dataclasses import dataclass

from hdlrm.runtime.ros2 import messages as m

#: The payloads that release a latched estop: a plain CDR ``false``, and the same ``false`` as DDS
#: implementations that pad the body to 4 bytes send it (CycloneDDS, hence zenoh-bridge-ros2dds): options
#: ``00 03`` announce exactly the three zero padding bytes that follow (XTypes 7.4.3.4). Nothing else.
STRICT_FALSE = b"\x00\x01\x00\x00\x00"
PADDED_FALSE = b"\x00\x01\x00\x03\x00\x00\x00\x00"
RELEASE_PAYLOADS = frozenset({STRICT_FALSE, PADDED_FALSE})


def is_strict_release(payload: bytes | bytearray | memoryview) -> bool:
    return bytes(payload) in RELEASE_PAYLOADS


@dataclass(eq=False)
class EstopBool(m.Bool):
    """std_msgs/Bool as decoded from the estop topic, remembering whether the payload was an exact
    ``false`` (same ROS type and type hash as Bool, so the same key; the transport decodes it on arrival)."""

    strict_release: bool = False

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> EstopBool:
        b = m.Bool.decode(data)
        return cls(b.data, (not b.data) and is_strict_release(data))
