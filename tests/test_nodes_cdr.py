"""The nodes' raw CDR readers agree with rclpy's own serializer for any JointState and
FluidPressure (names, frame ids and array lengths included), and refuse junk."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("rclpy")

from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import FluidPressure, JointState  # noqa: E402

from ehs_ros.nodes._cdr import read_fluid_pressure, read_frame_id, read_joint_state  # noqa: E402

text = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=0x24F), max_size=12)
floats = st.floats(allow_nan=False, width=64)
arrays = st.lists(floats, max_size=4)
secs = st.integers(min_value=-2**31, max_value=2**31 - 1)
nanosecs = st.integers(min_value=0, max_value=999_999_999)


def _first(values: list[float]) -> float:
    return values[0] if values else math.nan


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


@given(secs, nanosecs, text, st.lists(text, max_size=3), arrays, arrays, arrays)
def test_read_joint_state_matches_the_serializer(sec, nanosec, frame_id, names, position, velocity, effort):
    msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    data = serialize_message(msg)
    assert read_frame_id(data) == frame_id
    got = read_joint_state(data)
    assert got is not None
    assert got[0] == sec * 1_000_000_000 + nanosec
    for value, expected in zip(got[1:], (position, velocity, effort)):
        assert _same(value, _first(expected))


@given(secs, nanosecs, text, floats, floats)
def test_read_fluid_pressure_matches_the_serializer(sec, nanosec, frame_id, pressure, variance):
    msg = FluidPressure(fluid_pressure=pressure, variance=variance)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    assert read_fluid_pressure(serialize_message(msg)) == (sec * 1_000_000_000 + nanosec, pressure)


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00", b"\x01" * 40, b"\x00\x01\x00\x00" + b"\xff" * 40])
def test_junk_is_refused(data):
    assert read_joint_state(data) is None
    assert read_fluid_pressure(data) is None


@given(st.integers(min_value=1, max_value=80))
def test_truncated_messages_are_refused(cut):
    msg = JointState(name=["cylinder"], position=[1.0], velocity=[2.0], effort=[3.0])
    data = serialize_message(msg)
    assert read_joint_state(data[:max(0, len(data) - cut)]) is None


# ---------------------------------------------------------------- the writers (composed loop)
from rclpy.serialization import deserialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from ehs_ros.nodes._cdr import (serialize_clock, serialize_float64_multi_array,  # noqa: E402
                                serialize_fluid_pressure, serialize_joint_state)


def _same_bytes_but_padding(ours: bytes, theirs: bytes) -> None:
    """rmw leaves CDR padding bytes uninitialized and may add trailing bytes: the encoded
    fields must be where rclpy puts them, the padding is ours to zero."""
    assert ours[:4] == theirs[:4] and len(ours) <= len(theirs)


@given(secs, nanosecs, text, st.lists(text, max_size=3), arrays, arrays, arrays)
def test_the_joint_state_writer_gives_what_rclpy_reads_back(sec, nanosec, frame_id, names, position, velocity,
                                                            effort):
    msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    data = serialize_joint_state(msg)
    assert deserialize_message(data, JointState) == msg
    _same_bytes_but_padding(data, serialize_message(msg))
    assert read_joint_state(data) == read_joint_state(serialize_message(msg)) or \
        all(_same(a, b) for a, b in zip(read_joint_state(data), read_joint_state(serialize_message(msg))))
    assert read_frame_id(data) == frame_id


@given(secs, nanosecs, text, floats, floats)
def test_the_fluid_pressure_writer_gives_what_rclpy_reads_back(sec, nanosec, frame_id, pressure, variance):
    msg = FluidPressure(fluid_pressure=pressure, variance=variance)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    data = serialize_fluid_pressure(msg)
    assert deserialize_message(data, FluidPressure) == msg
    _same_bytes_but_padding(data, serialize_message(msg))


@given(secs, nanosecs)
def test_the_clock_writer_gives_what_rclpy_reads_back(sec, nanosec):
    msg = Clock()
    msg.clock.sec = sec
    msg.clock.nanosec = nanosec
    data = serialize_clock(msg)
    assert deserialize_message(data, Clock) == msg
    assert data == serialize_message(msg)[:len(data)]


@given(st.lists(st.tuples(text, st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)), max_size=3),
       st.integers(0, 2**32 - 1), st.lists(floats, max_size=12))
def test_the_float64_multi_array_writer_gives_what_rclpy_reads_back(dims, data_offset, values):
    msg = Float64MultiArray(data=values)
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    msg.layout.data_offset = data_offset
    data = serialize_float64_multi_array(msg)
    assert deserialize_message(data, Float64MultiArray) == msg
    _same_bytes_but_padding(data, serialize_message(msg))


def test_a_layout_read_before_is_read_fast_with_the_same_answers():
    """read_joint_state remembers the layout of a little-endian one-value JointState: later
    messages of that layout (other stamps and values) give what the full parse gives, and
    anything else of the same length (another frame_id, names, counts or endianness, a bad
    nanosec, padding) is parsed in full."""
    from ehs_ros.nodes import _cdr

    def joint(sec, nanosec, frame, names, position, velocity, effort):
        msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nanosec, frame
        return serialize_message(msg)

    _cdr._joint_fast.clear()
    first = joint(1, 2, "/controller#1", ["servo_valve"], [0.5], [1.5], [2.5])
    assert read_joint_state(first) == (1_000_000_002, 0.5, 1.5, 2.5)
    assert len(_cdr._joint_fast[len(first)]) == 1
    cases = [joint(7, 999_999_999, "/controller#1", ["servo_valve"], [-3.0], [math.inf], [1e-300]),
             joint(-5, 0, "/controller#1", ["servo_valve"], [0.0], [0.0], [-0.0]),
             joint(7, 8, "/controller#2", ["servo_valve"], [1.0], [2.0], [3.0]),      # another frame_id
             joint(7, 8, "/controller#1", ["servo_valvf"], [1.0], [2.0], [3.0])]      # other names
    bad_nanosec = bytearray(cases[0])
    bad_nanosec[8:12] = (1_000_000_000).to_bytes(4, "little")
    big_endian = bytearray(first)
    big_endian[1] = 0
    dirty_padding = bytearray(first)
    dirty_padding[-12] = 0xFF                       # a byte the parse skips: read in full
    for data in cases + [bytes(bad_nanosec), bytes(big_endian), bytes(dirty_padding)]:
        assert len(data) == len(first)
        expected = _cdr._read_joint_state(data)
        got = read_joint_state(data)
        assert got == expected or all(_same(a, b) for a, b in zip(got, expected))
    assert read_joint_state(bytes(bad_nanosec)) is None
    assert read_joint_state(cases[2])[1:] == (1.0, 2.0, 3.0)
    # the remembered layout is the first one's: the fast path still answers for it
    assert read_joint_state(joint(3, 4, "/controller#1", ["servo_valve"], [9.0], [8.0], [7.0])) == \
        (3_000_000_004, 9.0, 8.0, 7.0)


def test_a_valve_command_layout_effort_only_is_read_fast_too():
    from ehs_ros.nodes import _cdr

    def valve(sec, nanosec, frame, effort, position=()):
        msg = JointState(name=["servo_valve"], position=list(position), effort=effort)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nanosec, frame
        return serialize_message(msg)

    _cdr._joint_fast.clear()
    first = valve(0, 1_000_000, "/controller#a1", [0.25])
    got = read_joint_state(first)
    assert got[0] == 1_000_000 and math.isnan(got[1]) and math.isnan(got[2]) and got[3] == 0.25
    assert [layout[2] for layout in _cdr._joint_fast[len(first)]] == [4]     # learned: effort only
    # a plant's joint_state of the same length (84 bytes) is remembered beside it
    joint = JointState(name=["cylinder"], position=[1.0], velocity=[2.0], effort=[3.0])
    joint_data = serialize_message(joint)
    assert len(joint_data) == len(first) and read_joint_state(joint_data) == (0, 1.0, 2.0, 3.0)
    assert [layout[2] for layout in _cdr._joint_fast[len(first)]] == [4, 7]
    assert read_joint_state(joint_data) == (0, 1.0, 2.0, 3.0) and read_joint_state(first)[3] == 0.25
    again = valve(12, 3, "/controller#a1", [-10.0])
    assert read_joint_state(again)[0] == 12_000_000_003 and read_joint_state(again)[3] == -10.0
    other = valve(12, 3, "/controller#a2", [-10.0])                  # same length, other identity
    assert read_joint_state(other)[3] == -10.0 and read_frame_id(other) == "/controller#a2"
    shorter_frame = valve(12, 3, "/controller#", [1.0], position=[])  # another length: full parse
    assert read_joint_state(shorter_frame)[3] == 1.0
    empty = valve(1, 2, "/controller#a1", [])                       # no value at all: NaN, full parse
    assert all(math.isnan(v) for v in read_joint_state(empty)[1:])


# ---------------------------------------------------------------- writers of plain values (the nodes' hot path)
from ehs_ros.nodes._cdr import fluid_pressure_writer, joint_state_writer, write_clock  # noqa: E402


@given(secs, nanosecs, text, st.lists(text, max_size=3), arrays, arrays, arrays)
def test_a_joint_state_writer_gives_the_bytes_of_the_message_of_its_values(sec, nanosec, frame_id, names, position,
                                                                           velocity, effort):
    msg = JointState(name=names, position=position, velocity=velocity, effort=effort)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    write = joint_state_writer(frame_id, names, len(position), len(velocity), len(effort))
    data = write(sec, nanosec, *position, *velocity, *effort)
    assert data == serialize_joint_state(msg)
    assert deserialize_message(data, JointState) == msg


@pytest.mark.parametrize("shape", [(1, 1, 1), (0, 0, 1)])     # the plant's and the controller's (own code paths)
@given(secs, nanosecs, text, st.lists(floats, min_size=3, max_size=3))
def test_the_nodes_joint_state_shapes_are_written_exactly(shape, sec, nanosec, frame_id, values):
    names = ["cylinder"] if shape == (1, 1, 1) else ["servo_valve"]
    arrays = [values[i:i + 1] if n else [] for i, n in enumerate(shape)]
    msg = JointState(name=names, position=arrays[0], velocity=arrays[1], effort=arrays[2])
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    data = joint_state_writer(frame_id, names, *shape)(sec, nanosec, *[v for a in arrays for v in a])
    assert data == serialize_joint_state(msg)
    assert deserialize_message(data, JointState) == msg
    assert read_frame_id(data) == frame_id


def test_a_joint_state_writer_refuses_a_wrong_number_of_values():
    with pytest.raises(ValueError, match="3 values for arrays of lengths"):
        joint_state_writer("", ["a", "b"], 2, 2, 0)(0, 0, 1.0, 2.0, 3.0)


@given(secs, nanosecs, text, floats)
def test_a_fluid_pressure_writer_gives_the_bytes_of_the_message_of_its_value(sec, nanosec, frame_id, pressure):
    msg = FluidPressure(fluid_pressure=pressure, variance=0.0)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.header.frame_id = frame_id
    data = fluid_pressure_writer(frame_id)(sec, nanosec, pressure)
    assert data == serialize_fluid_pressure(msg)
    assert deserialize_message(data, FluidPressure) == msg


@given(secs, nanosecs)
def test_write_clock_gives_the_bytes_of_the_clock_message(sec, nanosec):
    msg = Clock()
    msg.clock.sec = sec
    msg.clock.nanosec = nanosec
    assert write_clock(sec, nanosec) == serialize_clock(msg)
