"""The controller's per-step diagnostics as a ``diagnostic_msgs/msg/DiagnosticArray``: codec.

One message per control step: ``header.stamp`` = the stamp of the sample the step answers
(the same as the ``valve_voltage`` command's), one ``DiagnosticStatus`` (level OK, name
``step``) whose ``values`` are one ``KeyValue`` per field of :data:`DIAGNOSTIC_FIELDS`, the
value written with Python's ``repr`` (the shortest string that reads back to the same float,
so nothing is lost; ``nan`` where a field does not apply); the controller's timing columns
``compute_s`` and ``period_s``, measured in whole nanoseconds, as their exact decimal number
of seconds (:func:`seconds_text`, e.g. ``0.000002345``: cheaper than a float's repr).

Why this type (docs/ros_loop.md, "Per-step diagnostics"): it is the one standard message whose fields
both tools plot *by name*. PlotJuggler's ROS parser turns a DiagnosticArray into series
``<topic>/<status name>/<key>`` (values parsed as numbers), e.g. ``/controller/diagnostics/
step/e_m``; Foxglove filters arrays of messages by a field, ``/controller/diagnostics.status[0]
.values[:]{key=="e_m"}.value``, and its Plot panel converts numeric strings. A JointState with
the field names (cheaper: binary doubles) is named in PlotJuggler only; in Foxglove its
parallel arrays plot by index. The former ``std_msgs/Float64MultiArray`` (comma-joined labels)
is named in neither; :mod:`ehs_ros.runs` still reads it from old bags.

Plain Python, no ROS: the controller publishes :meth:`StepDiagnosticsEncoder.encode`'s bytes
(XCDR1 little-endian, the layout rmw_fastrtps writes, padding zeroed) and readers decode them
with :func:`decode` (None for anything else: the caller falls back to a full deserializer).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

#: The fields of one step, in the order the controller fills them (SI units in the names).
DIAGNOSTIC_FIELDS = ("t_s", "e_m", "e_dot_m_per_s", "e_ddot_m_per_s2", "u_V", "y_d_m", "compute_s", "period_s",
                     "latency_s")
STATUS_NAME = "step"
TYPE_NAME = "diagnostic_msgs/msg/DiagnosticArray"
LEGACY_TYPE_NAME = "std_msgs/msg/Float64MultiArray"   # bags recorded before issue 9
NS_PER_S = 1_000_000_000
_ENCAPSULATION = b"\x00\x01\x00\x00"   # CDR little-endian
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_PADS = (b"\x00", b"\x00\x00\x00\x00", b"\x00\x00\x00", b"\x00\x00")   # NUL + padding, by len % 4


def _string(text: str) -> bytes:
    """A CDR string starting at an aligned offset, padded so that the next field is aligned."""
    raw = text.encode("utf-8")
    n = len(raw) + 1
    return _U32.pack(n) + raw + _PADS[n % 4]


class StepDiagnosticsEncoder:
    """Serializes one step's values (``values[i]`` is ``fields[i]``) into a DiagnosticArray.

    Everything but the stamp and the value strings is built once; per step :meth:`encode`
    formats each value (``float.__repr__``) and joins the parts (bench/bench_step_diagnostics.py
    measures it against the former Float64MultiArray and a JointState)."""

    def __init__(self, fields: Sequence[str] = DIAGNOSTIC_FIELDS, status_name: str = STATUS_NAME,
                 frame_id: str = "") -> None:
        self.fields = tuple(fields)
        # after the stamp (offset 8 from the encapsulation: aligned): frame_id, then status[]
        # with one DiagnosticStatus: level (byte), name, message, hardware_id, values[]
        head = _string(frame_id) + _U32.pack(1) + b"\x00\x00\x00\x00"   # level 0 (OK) + padding
        head += _string(status_name) + _string("") + _string("") + _U32.pack(len(self.fields))
        self._head = head
        self._keys = tuple(_string(name) for name in self.fields)
        self._key_text = tuple(key.decode("latin-1") for key in self._keys)

    def encode(self, stamp_ns: int, values: Sequence[float]) -> bytes:
        try:
            texts = list(map(_float_repr, values))          # numpy floats are floats too
        except TypeError:                                   # an int or another number
            texts = [repr(float(value)) for value in values]
        return self.encode_texts(stamp_ns, texts)

    def encode_texts(self, stamp_ns: int, texts: Sequence[str]) -> bytes:
        """:meth:`encode` of values already written as text (ASCII, each read back by
        ``float``: e.g. :func:`seconds_text` of a time measured in whole nanoseconds)."""
        if len(texts) != len(self._keys):
            raise ValueError(f"{len(texts)} values for {len(self._keys)} fields {self.fields}")
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        # The keys, length prefixes and paddings as latin-1 text (one code point a byte), the
        # values' texts (ASCII) between them: one str, encoded once.
        lengths, pads = _LENGTH_TEXT, _PAD_TEXT
        out: list[str] = []
        for key, text in zip(self._key_text, texts):
            n = len(text)
            out += (key, lengths[n], text, pads[n])
        return b"".join((_ENCAPSULATION, _STAMP.pack(sec, nanosec), self._head, "".join(out).encode("latin-1")))


def seconds_text(t_ns: int) -> str:
    """A whole number of nanoseconds as the exact decimal number of seconds (``2345`` ->
    ``'0.000002345'``; read back by ``float``, it is the double nearest to t_ns * 1e-9):
    cheaper than the repr of the float ``t_ns * 1e-9`` (the controller's timing columns)."""
    sec, nanosec = divmod(abs(t_ns), NS_PER_S)
    return f"{'-' if t_ns < 0 else ''}{sec}.{nanosec:09d}"


_float_repr = float.__repr__
_LENGTHS = tuple(_U32.pack(n + 1) for n in range(64))                   # length prefix of n chars
_PAD_AFTER = tuple(b"\x00" * (1 + (-(n + 1)) % 4) for n in range(64))    # NUL + padding after them
_LENGTH_TEXT = tuple(b.decode("latin-1") for b in _LENGTHS)
_PAD_TEXT = tuple(b.decode("latin-1") for b in _PAD_AFTER)


def _read_string(data: bytes, offset: int) -> tuple[str, int]:
    """(text, offset after it) of the CDR string at ``offset`` (aligned here)."""
    offset += -(offset - 4) % 4
    (n,) = _U32.unpack_from(data, offset)
    start = offset + 4
    end = start + n
    if n == 0 or end > len(data) or data[end - 1] != 0:
        raise ValueError("bad string")
    return data[start:end - 1].decode("utf-8"), end


def decode(data: bytes) -> tuple[int, dict[str, str]] | None:
    """(header stamp [ns], {key: value string} of the first status) of a serialized
    little-endian DiagnosticArray, or None if the buffer is not one."""
    if len(data) < 24 or data[:2] != b"\x00\x01":
        return None
    try:
        sec, nanosec = _STAMP.unpack_from(data, 4)
        if nanosec >= NS_PER_S:
            return None
        _, offset = _read_string(data, 12)                 # frame_id
        offset += -(offset - 4) % 4
        (count,) = _U32.unpack_from(data, offset)
        offset += 4
        values: dict[str, str] = {}
        if count:
            offset += 1                                    # level
            for _ in range(3):                             # name, message, hardware_id
                _, offset = _read_string(data, offset)
            offset += -(offset - 4) % 4
            (pairs,) = _U32.unpack_from(data, offset)
            offset += 4
            for _ in range(pairs):
                key, offset = _read_string(data, offset)
                value, offset = _read_string(data, offset)
                values[key] = value
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    return sec * NS_PER_S + nanosec, values


def to_float(text: str) -> float:
    """A value string as a float (NaN for one that does not parse)."""
    try:
        return float(text)
    except ValueError:
        return math.nan
