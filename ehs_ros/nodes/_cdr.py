"""Reading the few fields the nodes use straight from serialized (CDR) messages.

The nodes subscribe with ``raw=True`` and take the stamp and the first element of each
JointState array (or the FluidPressure value) with ``struct``, a small fraction of what rclpy
spends building the Python message, on the hot path of every lockstep step.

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
from collections.abc import Callable, Sequence
from typing import Any

_NS_PER_S = 1_000_000_000
_LE = (struct.Struct("<iI"), struct.Struct("<I"), struct.Struct("<d"))
_BE = (struct.Struct(">iI"), struct.Struct(">I"), struct.Struct(">d"))
_BASE = 4                                  # end of the encapsulation header
_LE_HEAD = struct.Struct("<iII")           # stamp sec, nanosec, frame_id length
_frame_ids: dict[bytes, str] = {}          # read_frame_id: raw bytes -> text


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
    if len(data) >= 16 and data[0] == 0 and data[1] == 1:      # little-endian: inline, names cached
        _, nanosec, length = _LE_HEAD.unpack_from(data, _BASE)
        end = _BASE + 12 + length
        if nanosec >= _NS_PER_S or end > len(data):
            return None
        if length == 0:
            return ""
        raw = data[_BASE + 12:end - 1]
        text = _frame_ids.get(raw)
        if text is None:
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                return None
            if len(_frame_ids) < _MAX_CACHED:
                _frame_ids[raw] = text
        return text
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
    NaN for an empty array; None if the buffer is not a valid JointState.

    A little-endian message with at most one element per array whose bytes but the stamp and
    the values are those of one read before (the same frame_id, names, counts, padding and
    length: a publisher's every message) is read with one ``struct`` call, a few times faster
    than the full parse: the same answer, as the parse depends on nothing else."""
    for unpack, regions, shape in _joint_fast.get(len(data), ()):
        for start, end, expected in regions:
            if data[start:end] != expected:
                break
        else:
            values = unpack(data)
            if values[1] >= _NS_PER_S:
                return None
            stamp_ns = values[0] * _NS_PER_S + values[1]
            if shape == 7:                         # position, velocity and effort
                return stamp_ns, values[2], values[3], values[4]
            if shape == 4:                         # effort only (a valve command)
                return stamp_ns, math.nan, math.nan, values[2]
            it = iter(values[2:])
            return stamp_ns, *(next(it) if shape & bit else math.nan for bit in (1, 2, 4))
    return _read_joint_state(data)


def _read_joint_state(data: bytes) -> tuple[int, float, float, float] | None:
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
        at: list[int | None] = []                  # offsets of the values (None: empty array)
        for _ in range(3):
            offset = _align(offset, 4)
            (count,) = u32.unpack_from(data, offset)
            offset += 4
            if count:
                offset = _align(offset, 8)
                first.append(f64.unpack_from(data, offset)[0])
                at.append(offset if count == 1 else -1)
                offset += 8 * count
            else:
                first.append(math.nan)
                at.append(None)
        if offset > size:
            return None
    except struct.error:
        return None
    if fmt is _LE and -1 not in at and len(_joint_fast.get(size, ())) < _LAYOUTS_PER_SIZE and \
            len(_joint_fast) < _MAX_CACHED:
        _learn_joint_state(data, at)
    return stamp_ns, first[0], first[1], first[2]


def read_valve_command(data: bytes) -> tuple[int, float, float | None] | None:
    """(stamp_ns, effort[0], effort[1]) of a serialized valve command (sensor_msgs/JointState:
    u [V] in effort[0], the pairing token in effort[1]; None for a message without a second
    effort value, NaN u for an empty effort); None if the buffer is not a valid JointState.

    A little-endian message whose bytes but the stamp and the two effort values are those of
    one read before (a publisher's every message) is read with one ``struct`` call."""
    for unpack, regions in _valve_fast.get(len(data), ()):
        for start, end, expected in regions:
            if data[start:end] != expected:
                break
        else:
            sec, nanosec, u, token = unpack(data)
            if nanosec >= _NS_PER_S:
                return None
            return sec * _NS_PER_S + nanosec, u, token
    fmt = _formats(data)
    if fmt is None:
        return None
    head = _header(data, fmt)
    if head is None:
        return None
    stamp_ns, offset = head
    _, u32, f64 = fmt
    try:
        offset = _align(offset, 4)
        (names,) = u32.unpack_from(data, offset)
        offset += 4
        for _ in range(names):
            offset = _align(offset, 4)
            (length,) = u32.unpack_from(data, offset)
            offset += 4 + length
        for _ in range(2):                       # position, velocity: skipped
            offset = _align(offset, 4)
            (count,) = u32.unpack_from(data, offset)
            offset += 4
            if count:
                offset = _align(offset, 8) + 8 * count
        offset = _align(offset, 4)
        (count,) = u32.unpack_from(data, offset)
        offset += 4
        if count:
            offset = _align(offset, 8)
        if offset + 8 * count > len(data):
            return None
        u = f64.unpack_from(data, offset)[0] if count else math.nan
        token = f64.unpack_from(data, offset + 8)[0] if count >= 2 else None
    except struct.error:
        return None
    if fmt is _LE and count == 2 and len(_valve_fast.get(len(data), ())) < _LAYOUTS_PER_SIZE and \
            len(_valve_fast) < _MAX_CACHED:
        regions = ((0, 2, data[0:2]), (12, offset, data[12:offset]), (offset + 16, len(data), data[offset + 16:]))
        unpack = struct.Struct(f"<4xiI{offset - 12}x2d").unpack_from
        _valve_fast.setdefault(len(data), []).append((unpack, regions))
    return stamp_ns, u, token


#: read_valve_command: len(data) -> layouts of that size: (unpack of stamp, u and token, the
#: (start, end, bytes) regions that must match)
_valve_fast: dict[int, list[tuple[Any, tuple[tuple[int, int, bytes], ...]]]] = {}


#: len(data) -> layouts of that size: (unpack of stamp and values, (start, end, bytes) regions
#: that must match, which arrays hold a value: bits 1 position, 2 velocity, 4 effort)
_joint_fast: dict[int, list[tuple[Any, tuple[tuple[int, int, bytes], ...], int]]] = {}
_LAYOUTS_PER_SIZE = 4       # e.g. the plant's joint_state and a valve command are both 84 bytes


def _learn_joint_state(data: bytes, at: list[int | None]) -> None:
    """Remember the layout of a little-endian JointState whose arrays hold one value (at byte
    offset ``at[i]``) or none (None): all its bytes but the stamp (4-11) and the values must
    match later (the encapsulation options, 2-3, are not read)."""
    fmt = ["<4xiI"]
    regions = [(0, 2, data[0:2])]
    start, shape = 12, 0
    for bit, offset in zip((1, 2, 4), at):
        if offset is None:
            continue
        fmt.append(f"{offset - start}xd")
        regions.append((start, offset, data[start:offset]))
        start = offset + 8
        shape |= bit
    regions.append((start, len(data), data[start:]))
    _joint_fast.setdefault(len(data), []).append((struct.Struct("".join(fmt)).unpack_from, tuple(regions), shape))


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


# ====================================================================== writing
# The per-step messages the composed loop hands to its in-process readers (ehs_ros.nodes.composed)
# are serialized here, byte for byte as rmw_fastrtps does (XCDR1 little-endian; tested against
# rclpy.serialization.serialize_message): one struct.pack per message, with a layout cached per
# message shape (frame_id, names and array lengths), several times faster than rclpy's.

_ENCAPSULATION = b"\x00\x01\x00\x00"


class _Layout:
    """Builds a little-endian struct format with the CDR alignment of each field (counted from
    the end of the encapsulation header) as explicit padding."""

    def __init__(self) -> None:
        self.fmt = ["<4s"]
        self.offset = 0                       # from the end of the encapsulation header

    def _align(self, size: int) -> None:
        pad = -self.offset % size
        if pad:
            self.fmt.append(f"{pad}x")
            self.offset += pad

    def u32(self, count: int = 1) -> None:    # also int32: the same size and alignment
        self._align(4)
        self.fmt.append("I" * count)
        self.offset += 4 * count

    def i32_u32(self) -> None:                 # builtin_interfaces/Time
        self._align(4)
        self.fmt.append("iI")
        self.offset += 8

    def string(self, encoded: bytes) -> None:  # uint32 length (NUL included), bytes, NUL
        self.u32()
        self.fmt.append(f"{len(encoded) + 1}s")
        self.offset += len(encoded) + 1

    def f64(self, count: int) -> None:
        if count:
            self._align(8)
            self.fmt.append(f"{count}d")
            self.offset += 8 * count

    def f64_sequence(self, count: int) -> None:
        self.u32()
        self.f64(count)

    def struct(self) -> struct.Struct:
        return struct.Struct("".join(self.fmt))


_joint_layouts: dict[tuple, tuple[struct.Struct, tuple]] = {}
_pressure_struct: dict[str, tuple[Any, int, bytes]] = {}
_array_layouts: dict[tuple, tuple[struct.Struct, tuple]] = {}
_CLOCK = struct.Struct("<4siI")
_MAX_CACHED = 256


def _time(stamp) -> tuple[int, int]:
    return stamp.sec, stamp.nanosec


def _joint_state_layout(frame: str, names: Sequence[str],
                        counts: Sequence[int]) -> tuple[struct.Struct, tuple]:
    """The packer of a sensor_msgs/JointState with this frame, these names and these
    (position, velocity, effort) lengths, and its fixed fields after the stamp (the frame's and
    the names' lengths and bytes)."""
    layout = _Layout()
    layout.i32_u32()
    frame_bytes = frame.encode("utf-8")
    layout.string(frame_bytes)
    layout.u32()
    parts: list[Any] = [len(frame_bytes) + 1, frame_bytes, len(names)]
    for name in names:
        encoded = name.encode("utf-8")
        layout.string(encoded)
        parts += [len(encoded) + 1, encoded]
    for count in counts:
        layout.f64_sequence(count)
    return layout.struct(), tuple(parts)


def serialize_joint_state(msg) -> bytes:
    """CDR bytes of a sensor_msgs/JointState message object."""
    try:        # the fields of a rosidl-generated message, without its property getters
        header, names, position, velocity, effort = msg._header, msg._name, msg._position, msg._velocity, \
            msg._effort
        frame, stamp = header._frame_id, header._stamp
        sec, nanosec = stamp._sec, stamp._nanosec
    except AttributeError:
        header, names, position, velocity, effort = msg.header, msg.name, msg.position, msg.velocity, msg.effort
        frame, stamp = header.frame_id, header.stamp
        sec, nanosec = stamp.sec, stamp.nanosec
    key = (frame, tuple(names), len(position), len(velocity), len(effort))
    entry = _joint_layouts.get(key)
    if entry is None:
        entry = _joint_state_layout(frame, names, key[2:])
        if len(_joint_layouts) < _MAX_CACHED:
            _joint_layouts[key] = entry
    packer, fixed = entry
    return packer.pack(_ENCAPSULATION, sec, nanosec, *fixed,
                       len(position), *position, len(velocity), *velocity, len(effort), *effort)


def serialize_fluid_pressure(msg) -> bytes:
    """CDR bytes of a sensor_msgs/FluidPressure message object."""
    try:        # the fields of a rosidl-generated message, without its property getters
        header, pressure, variance = msg._header, msg._fluid_pressure, msg._variance
        frame, stamp = header._frame_id, header._stamp
        sec, nanosec = stamp._sec, stamp._nanosec
    except AttributeError:
        header, pressure, variance = msg.header, msg.fluid_pressure, msg.variance
        frame, stamp = header.frame_id, header.stamp
        sec, nanosec = stamp.sec, stamp.nanosec
    entry = _pressure_struct.get(frame)
    if entry is None:
        frame_bytes = frame.encode("utf-8")
        layout = _Layout()
        layout.i32_u32()
        layout.string(frame_bytes)
        layout.f64(2)
        entry = (layout.struct().pack, len(frame_bytes) + 1, frame_bytes)
        if len(_pressure_struct) < _MAX_CACHED:
            _pressure_struct[frame] = entry
    pack, length, frame_bytes = entry
    return pack(_ENCAPSULATION, sec, nanosec, length, frame_bytes, pressure, variance)


def serialize_clock(msg) -> bytes:
    """CDR bytes of a rosgraph_msgs/Clock message object."""
    try:
        clock = msg._clock
        return _CLOCK.pack(_ENCAPSULATION, clock._sec, clock._nanosec)
    except AttributeError:
        clock = msg.clock
        return _CLOCK.pack(_ENCAPSULATION, clock.sec, clock.nanosec)


def serialize_float64_multi_array(msg) -> bytes:
    """CDR bytes of a std_msgs/Float64MultiArray message object."""
    layout_msg = msg.layout
    dims = layout_msg.dim
    data = msg.data
    key = (tuple((d.label, d.size, d.stride) for d in dims), layout_msg.data_offset, len(data))
    entry = _array_layouts.get(key)
    if entry is None:
        layout = _Layout()
        layout.u32()
        parts: list[Any] = [len(dims)]
        for label, size, stride in key[0]:
            encoded = label.encode("utf-8")
            layout.string(encoded)
            layout.u32(2)
            parts += [len(encoded) + 1, encoded, size, stride]
        layout.u32()
        parts.append(key[1])
        layout.f64_sequence(len(data))
        entry = (layout.struct(), tuple(parts))
        if len(_array_layouts) < _MAX_CACHED:
            _array_layouts[key] = entry
    packer, fixed = entry
    return packer.pack(_ENCAPSULATION, *fixed, len(data), *data)


# ------------------------------------------------------------------ writers of plain values
# The nodes' per-step messages have one shape each for a whole run (the same frame_id, names
# and array lengths): their bytes are written straight from the stamp and plain floats, with
# no message object in between (the same bytes as serialize_joint_state/_fluid_pressure/_clock
# of the message those values make; tests/test_nodes_cdr.py). What the nodes publish, in both
# layouts: rclpy publishes bytes as they are (publish_raw), the composed loop hands them on.

def joint_state_writer(frame_id: str, names: Sequence[str], position: int, velocity: int,
                       effort: int) -> Callable[..., bytes]:
    """``write(sec, nanosec, *values) -> bytes``: a sensor_msgs/JointState with this
    ``frame_id``, ``names`` and these array lengths; ``values`` are the position values, then
    the velocity values, then the effort values (floats)."""
    counts = (position, velocity, effort)
    packer, head = _joint_state_layout(frame_id, names, counts)
    pack = packer.pack
    if counts == (1, 1, 1):                 # the plant's joint_state
        def write_one_each(sec: int, nanosec: int, p: float, v: float, e: float) -> bytes:
            return pack(_ENCAPSULATION, sec, nanosec, *head, 1, p, 1, v, 1, e)

        return write_one_each
    if counts == (0, 0, 1):                 # an effort-only message
        def write_effort(sec: int, nanosec: int, e: float) -> bytes:
            return pack(_ENCAPSULATION, sec, nanosec, *head, 0, 0, 1, e)

        return write_effort
    if counts == (0, 0, 2):                 # the controller's valve command: u, pairing token
        def write_command(sec: int, nanosec: int, u: float, token: float) -> bytes:
            return pack(_ENCAPSULATION, sec, nanosec, *head, 0, 0, 2, u, token)

        return write_command
    total = sum(counts)

    def write(sec: int, nanosec: int, *values: float) -> bytes:
        if len(values) != total:
            raise ValueError(f"{len(values)} values for arrays of lengths {counts}")
        args: list[Any] = [_ENCAPSULATION, sec, nanosec, *head]
        start = 0
        for count in counts:
            args.append(count)
            args += values[start:start + count]
            start += count
        return pack(*args)

    return write


def fluid_pressure_writer(frame_id: str = "") -> Callable[[int, int, float], bytes]:
    """``write(sec, nanosec, fluid_pressure) -> bytes``: a sensor_msgs/FluidPressure with this
    ``frame_id`` and variance 0 (unknown)."""
    frame_bytes = frame_id.encode("utf-8")
    layout = _Layout()
    layout.i32_u32()
    layout.string(frame_bytes)
    layout.f64(2)
    pack = layout.struct().pack
    length = len(frame_bytes) + 1

    def write(sec: int, nanosec: int, pressure: float) -> bytes:
        return pack(_ENCAPSULATION, sec, nanosec, length, frame_bytes, pressure, 0.0)

    return write


def write_clock(sec: int, nanosec: int) -> bytes:
    """A rosgraph_msgs/Clock of this time."""
    return _CLOCK.pack(_ENCAPSULATION, sec, nanosec)
