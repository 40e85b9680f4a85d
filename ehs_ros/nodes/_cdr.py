"""Reading the few fields the nodes use straight from serialized (CDR) messages.

The nodes subscribe with ``raw=True`` and take the stamp and the first element of each
JointState array (or the FluidPressure value) with ``struct``: 0.2 us instead of the 10 us
rclpy spends building the Python message, on the hot path of every lockstep step.

Layout (XCDR1, as rmw_fastrtps serializes): a 4-byte encapsulation header (``00 01``
little-endian, ``00 00`` big-endian), then the fields, each aligned to its own size counted
from the end of that header. ``std_msgs/Header`` is int32 sec, uint32 nanosec, string
frame_id (uint32 length including the NUL, bytes); JointState continues with string[] name,
float64[] position, velocity, effort (uint32 count, then the values aligned to 8);
FluidPressure with float64 fluid_pressure, float64 variance.

A buffer that does not parse gives None: the caller ignores it (and can log it).
"""

from __future__ import annotations

import math
import struct

_NS_PER_S = 1_000_000_000
_LE = (struct.Struct("<iI"), struct.Struct("<I"), struct.Struct("<d"))
_BE = (struct.Struct(">iI"), struct.Struct(">I"), struct.Struct(">d"))
_BASE = 4                                  # end of the encapsulation header


def _formats(data: bytes):
    if len(data) < 16 or data[0] != 0:
        return None
    if data[1] == 1:
        return _LE
    if data[1] == 0:
        return _BE
    return None


def _align(offset: int, size: int) -> int:
    rel = offset - _BASE
    return offset + (-rel % size)


def _header(data: bytes, fmt) -> tuple[int, int] | None:
    """(stamp_ns, offset after the header) or None."""
    stamp, u32, _ = fmt
    sec, nanosec = stamp.unpack_from(data, _BASE)
    if nanosec >= _NS_PER_S:
        return None
    (length,) = u32.unpack_from(data, _BASE + 8)
    end = _BASE + 12 + length
    if end > len(data):
        return None
    return sec * _NS_PER_S + nanosec, end


def read_frame_id(data: bytes) -> str | None:
    """header.frame_id of a serialized message with a std_msgs/Header first (e.g. the
    controller identity of a valve command), or None if the buffer does not parse."""
    fmt = _formats(data)
    if fmt is None:
        return None
    head = _header(data, fmt)
    if head is None:
        return None
    length = head[1] - (_BASE + 12)
    if length == 0:
        return ""
    raw = data[_BASE + 12:head[1] - 1]          # without the terminating NUL
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return None


def read_joint_state(data: bytes) -> tuple[int, float, float, float] | None:
    """(stamp_ns, position[0], velocity[0], effort[0]) of a serialized sensor_msgs/JointState;
    NaN for an empty array; None if the buffer is not a valid JointState."""
    fmt = _formats(data)
    if fmt is None:
        return None
    head = _header(data, fmt)
    if head is None:
        return None
    stamp_ns, offset = head
    _, u32, f64 = fmt
    size = len(data)
    try:
        offset = _align(offset, 4)
        (names,) = u32.unpack_from(data, offset)
        offset += 4
        for _ in range(names):
            offset = _align(offset, 4)
            (length,) = u32.unpack_from(data, offset)
            offset += 4 + length
        first = []
        for _ in range(3):
            offset = _align(offset, 4)
            (count,) = u32.unpack_from(data, offset)
            offset += 4
            if count:
                offset = _align(offset, 8)
                first.append(f64.unpack_from(data, offset)[0])
                offset += 8 * count
            else:
                first.append(math.nan)
        if offset > size:
            return None
    except struct.error:
        return None
    return stamp_ns, first[0], first[1], first[2]


def read_fluid_pressure(data: bytes) -> tuple[int, float] | None:
    """(stamp_ns, fluid_pressure) of a serialized sensor_msgs/FluidPressure, or None."""
    fmt = _formats(data)
    if fmt is None:
        return None
    head = _header(data, fmt)
    if head is None:
        return None
    stamp_ns, offset = head
    offset = _align(offset, 8)
    if offset + 16 > len(data):
        return None
    return stamp_ns, fmt[2].unpack_from(data, offset)[0]
