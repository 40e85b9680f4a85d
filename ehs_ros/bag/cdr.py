"""Reading the header stamp out of serialized CDR without deserializing the message.

A ROS 2 message whose first field is ``std_msgs/Header`` serializes as: a 4-byte encapsulation
header (``00 01`` little-endian CDR, ``00 00`` big-endian), then ``stamp.sec`` (int32) and
``stamp.nanosec`` (uint32). Both are 4-byte aligned right after the encapsulation, so the
stamp is at bytes 4..12 of the buffer.
"""

from __future__ import annotations

import struct

_LE = struct.Struct("<iI")
_BE = struct.Struct(">iI")
_NS_PER_S = 1_000_000_000


def header_stamp_ns(data: bytes) -> int | None:
    """``header.stamp`` in nanoseconds, or None if the buffer is not CDR or the stamp < 0."""
    if len(data) < 12 or data[0] != 0:
        return None
    if data[1] == 1:
        sec, nsec = _LE.unpack_from(data, 4)
    elif data[1] == 0:
        sec, nsec = _BE.unpack_from(data, 4)
    else:
        return None
    if sec < 0 or nsec >= _NS_PER_S:
        return None
    return sec * _NS_PER_S + nsec
