"""The Modbus TCP client side of the modbus backend (:mod:`ehs_ros.backends.modbus`): one
connection (:class:`ModbusLink`) and the reply decoder of a read block (:class:`BlockDecoder`).

ROS-free. Why not pymodbus's ``ModbusTcpClient``: at 500 Hz the backend makes two
transactions per control tick, and the library's path for one (request object, transaction
manager with its retry loop and re-connect check, a ``select`` before each ``recv``, the
framer's buffer search, a response object, debug-log calls) costs several times the CPU of a
request packed with one ``struct`` call and its reply checked and unpacked from one buffer
(docs/lab/2026-12-15-code-timings.md); and every
microsecond the client runs per tick it holds the interpreter lock and a CPU that the loop
thread may need (``bench/bench_modbus.py``). The backend uses only functions 3 and 4 (read
holding / input registers), 16 (write multiple registers) and 23 (read/write multiple
registers), so the framing here is that small part of the Modbus TCP specification
(MBAP header: transaction id, protocol id 0, length, unit id; then the PDU). pymodbus stays
the tests' reference: ``tests/test_modbus_link.py`` checks these frames against pymodbus's own
framer and PDU encoders and reads replies they encode; ``tests/test_modbus_codec.py`` holds
:class:`BlockDecoder` equal to the register map's ``Field.decode``; ``tests/test_modbus_backend.py``
runs the backend against the virtual bench over TCP.

One request in flight per connection (its reply read before the next request): a reply with
another transaction id, protocol id, unit id, function code or length than its request's is
a :class:`ProtocolError`, an exception reply a :class:`DeviceException`, no complete reply
within ``timeout_s`` a ``TimeoutError``, a connection closed or reset a ``ConnectionError``:
the backend treats each as a connection loss (closes both connections, reconnects). A link
once closed stays closed (it never reconnects by itself: the backend makes a new one).
"""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Mapping, Sequence

from .register_map import TYPES, Block, Field

#: Function codes, by register table, of a read.
READ_FUNCTION = {"holding": 3, "input": 4}
WRITE_MULTIPLE = 16
READ_WRITE_MULTIPLE = 23
#: Modbus exception codes (the specification's names).
EXCEPTION_NAMES = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                   4: "server device failure", 5: "acknowledge", 6: "server device busy",
                   8: "memory parity error", 10: "gateway path unavailable",
                   11: "gateway target device failed to respond"}

_MBAP = struct.Struct(">HHHB")                  # transaction id, protocol id, length, unit id
_READ = struct.Struct(">HHHBBHH")               # MBAP, function, start, count
_WRITE_REPLY = struct.Struct(">HH")             # start, count (after the function code)
MBAP_SIZE = 7
MAX_ADU = 260


class ProtocolError(ConnectionError):
    """A reply that does not answer its request (the connection is out of step)."""


class DeviceException(ConnectionError):
    """The device answered a request with a Modbus exception."""

    def __init__(self, function: int, code: int):
        self.function, self.code = function, code
        super().__init__(f"device answered function {function} with exception {code} "
                         f"({EXCEPTION_NAMES.get(code, 'unknown')})")


def read_request(tid: int, unit: int, function: int, start: int, count: int) -> bytes:
    """The frame of a read (function 3 or 4) of ``count`` registers from ``start``."""
    return _READ.pack(tid, 0, 6, unit, function, start, count)


def write_request(tid: int, unit: int, address: int, values: Sequence[int]) -> bytes:
    """The frame of a write of ``values`` (registers) from ``address`` (function 16)."""
    n = len(values)
    return struct.pack(f">HHHBBHHB{n}H", tid, 0, 7 + 2 * n, unit, WRITE_MULTIPLE, address, n, 2 * n, *values)


def read_write_request(tid: int, unit: int, read_start: int, read_count: int, write_start: int,
                       values: Sequence[int]) -> bytes:
    """The frame of function 23: write ``values`` from ``write_start``, then read ``read_count``
    registers from ``read_start`` (holding registers)."""
    n = len(values)
    return struct.pack(f">HHHBBHHHHB{n}H", tid, 0, 11 + 2 * n, unit, READ_WRITE_MULTIPLE, read_start, read_count,
                       write_start, n, 2 * n, *values)


class ModbusLink:
    """One Modbus TCP connection: blocking socket with TCP_NODELAY (each request is sent at
    once) and kernel-side receive/send time-outs (``SO_RCVTIMEO``/``SO_SNDTIMEO``: one system
    call per ``recv``, no ``select`` before it). Not thread-safe: one thread at a time makes
    requests on it (the backend's threads each have their own, or take turns under a lock);
    :meth:`shutdown` from any thread wakes one blocked in a request (it fails)."""

    def __init__(self, host: str, port: int, timeout_s: float, unit: int, connect_timeout_s: float | None = None):
        self.unit = int(unit)
        self.timeout_s = float(timeout_s)
        self._tid = 0
        self._buf = bytearray(MAX_ADU)
        self._view = memoryview(self._buf)
        sock = socket.create_connection((host, port), timeout=connect_timeout_s or timeout_s)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            sec = int(self.timeout_s)
            usec = max(1, int(round((self.timeout_s - sec) * 1e6))) if self.timeout_s > sec else 0
            timeval = struct.pack("ll", sec, usec)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, timeval)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, timeval)
        except OSError:                         # no kernel time-outs here: Python's (poll + recv)
            sock.settimeout(self.timeout_s)
        except BaseException:
            sock.close()
            raise
        self.socket: socket.socket | None = sock

    # ------------------------------------------------------------------ requests
    def read_registers(self, table: str, start: int, count: int) -> bytes:
        """Read ``count`` registers of ``table`` from ``start``: their bytes as on the wire
        (big-endian registers)."""
        function = READ_FUNCTION[table]
        tid = self._next_tid()
        self._send(_READ.pack(tid, 0, 6, self.unit, function, start, count))
        return self._register_reply(tid, function, count)

    def write_registers(self, address: int, values: Sequence[int]) -> None:
        """Write ``values`` (registers) from ``address`` (holding registers, function 16);
        returns once the device confirmed the write."""
        tid = self._next_tid()
        self._send(write_request(tid, self.unit, address, values))
        n = self._reply(tid, WRITE_MULTIPLE, 5)
        start, count = _WRITE_REPLY.unpack_from(self._buf, MBAP_SIZE + 1)
        if n != MBAP_SIZE + 5 or start != address or count != len(values):
            raise ProtocolError(f"write reply names {count} register(s) at {start}, asked {len(values)} at {address}")

    def read_write_registers(self, read_start: int, read_count: int, write_start: int,
                             values: Sequence[int]) -> bytes:
        """Function 23: write ``values`` from ``write_start``, then read ``read_count`` holding
        registers from ``read_start`` in one transaction (the read's bytes, as
        :meth:`read_registers`)."""
        tid = self._next_tid()
        self._send(read_write_request(tid, self.unit, read_start, read_count, write_start, values))
        return self._register_reply(tid, READ_WRITE_MULTIPLE, read_count)

    # ------------------------------------------------------------------ connection
    def shutdown(self) -> None:
        """Shut the connection down both ways (a thread blocked in a request on it wakes with
        an error); :meth:`close` still closes it."""
        sock = self.socket
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        sock, self.socket = self.socket, None
        if sock is not None:
            sock.close()

    # ------------------------------------------------------------------ frames
    def _next_tid(self) -> int:
        self._tid = tid = (self._tid + 1) & 0xFFFF
        return tid

    def _send(self, frame: bytes) -> None:
        sock = self.socket
        if sock is None:
            raise ConnectionError("not connected (the connection was closed)")
        try:
            sock.sendall(frame)
        except BlockingIOError:                 # SO_SNDTIMEO: the device takes no data
            raise TimeoutError(f"request not sent within timeout_s = {self.timeout_s:g} s") from None

    def _register_reply(self, tid: int, function: int, count: int) -> bytes:
        n = self._reply(tid, function, 2 + 2 * count)
        if n != MBAP_SIZE + 2 + 2 * count or self._buf[MBAP_SIZE + 1] != 2 * count:
            raise ProtocolError(f"reply to function {function} holds {self._buf[MBAP_SIZE + 1]} bytes of registers, "
                                f"asked {count} registers")
        return bytes(self._view[MBAP_SIZE + 2:n])

    def _reply(self, tid: int, function: int, pdu_size: int) -> int:
        """Receive the reply of request ``tid`` (``function``; a normal reply's PDU is
        ``pdu_size`` bytes) into the buffer, checked against the request; returns its length
        in bytes. A device exception is raised."""
        sock = self.socket
        if sock is None:
            raise ConnectionError("not connected (the connection was closed)")
        view = self._view
        need = MBAP_SIZE + pdu_size
        got = 0
        checked = False
        while got < need:
            try:
                n = sock.recv_into(view[got:], need - got)
            except (TimeoutError, BlockingIOError):
                raise TimeoutError(f"no reply to function {function} within timeout_s = {self.timeout_s:g} s") \
                    from None
            if n == 0:
                raise ConnectionError("connection closed by the device")
            got += n
            if got >= MBAP_SIZE + 1 and not checked:
                checked = True
                rtid, pid, length, unit = _MBAP.unpack_from(self._buf, 0)
                rfunction = self._buf[MBAP_SIZE]
                if rtid != tid or pid != 0 or (self.unit and unit != self.unit):
                    raise ProtocolError(f"reply (transaction {rtid}, protocol {pid}, unit {unit}) to a request "
                                        f"(transaction {tid}, protocol 0, unit {self.unit}) it does not answer")
                if rfunction == function | 0x80:
                    need = MBAP_SIZE + 2
                elif rfunction != function:
                    raise ProtocolError(f"reply with function {rfunction} to a request of function {function}")
                if length != need - MBAP_SIZE + 1:
                    raise ProtocolError(f"reply to function {function} says {length - 1} bytes of PDU, expected "
                                        f"{need - MBAP_SIZE}")
            if got > need:
                raise ProtocolError(f"reply to function {function}: {got} bytes, expected {need}")
        if self._buf[MBAP_SIZE] & 0x80:
            raise DeviceException(function, self._buf[MBAP_SIZE + 1])
        return got


class _FieldDecoder:
    """One field of a read block: its raw value from the block's reply bytes."""

    __slots__ = ("name", "offset", "end", "fmt", "perm", "lo", "hi", "scale", "si_offset")

    def __init__(self, f: Field, block: Block):
        code, count, _, _ = TYPES[f.type]
        self.name = f.name
        self.offset = 2 * (f.address - block.start)
        self.end = self.offset + 2 * count
        # The field's bytes in the order Field.registers_to_raw unpacks them (big-endian).
        words = [[2 * i, 2 * i + 1] for i in range(count)]
        if f.byte_order == "little":
            words = [w[::-1] for w in words]
        if f.word_order == "little":
            words.reverse()
        perm = tuple(i for w in words for i in w)
        identity = tuple(range(2 * count))
        self.perm: tuple[int, ...] | None = None      # None: the bytes unpack as they are, in fmt's order
        if perm == identity:
            self.fmt = struct.Struct(">" + code)
        elif perm == identity[::-1]:
            self.fmt = struct.Struct("<" + code)
        else:                                         # CDAB, BADC: reordered first
            self.fmt, self.perm = struct.Struct(">" + code), perm
        self.lo, self.hi = f.raw_limits
        self.scale, self.si_offset = f.scale, f.offset

    def raw(self, data: bytes) -> float:
        if self.perm is None:
            return self.fmt.unpack_from(data, self.offset)[0]
        base = self.offset
        return self.fmt.unpack(bytes(data[base + i] for i in self.perm))[0]


class BlockDecoder:
    """The signals of one read block, decoded from the reply's register bytes: the same
    conversion as :meth:`~ehs_ros.backends.register_map.Field.decode` (SI = raw*scale +
    offset; invalid, NaN, outside [raw_min, raw_max] or not finite), for every data type and
    byte/word order, without making register lists (``tests/test_modbus_codec.py`` checks
    the two agree)."""

    def __init__(self, block: Block, signals: Mapping[str, Field]):
        self.block = block
        self.fields = [_FieldDecoder(f, block) for f in signals.values()
                       if f.table == block.table and block.start <= f.address < block.start + block.count]

    def decode(self, data: bytes, si: dict[str, float], raw: dict[str, bytes], invalid: list[str]) -> None:
        """Add each signal of the block to ``si`` (SI value, NaN if invalid; the status word:
        its raw value) and ``raw`` (its bytes, as read); the invalid ones' names to ``invalid``."""
        isfinite = math.isfinite
        for d in self.fields:
            value = d.raw(data)
            raw[d.name] = data[d.offset:d.end]
            if d.name == "status":
                si[d.name] = value
            elif isfinite(value) and d.lo <= value <= d.hi:
                si[d.name] = value * d.scale + d.si_offset
            else:
                si[d.name] = math.nan
                invalid.append(d.name)
