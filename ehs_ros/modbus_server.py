"""A lean Modbus TCP server: one thread per client connection on a blocking socket, and a
small struct codec for exactly the register functions the bench's map uses.

Why not pymodbus's server (what the virtual bench used before): its asyncio server, framer and
PDU classes cost the server several times the CPU per request of a blocking socket and a
struct codec with the same model behind it (measured: docs/lab/2026-12-15-code-timings.md).
Every request's cost is exposure to the host's stalls, so the serving path is kept short:
``recv`` -> decode -> the register store -> ``sendall``, in the
connection's own thread (a thread created by a SCHED_FIFO thread inherits its policy).

Functions served (Modbus Application Protocol V1.1b3): 3 read holding registers, 4 read input
registers, 6 write single register, 16 write multiple registers, 23 read/write multiple
registers (its write first, then its read). Anything else gets the exception reply *illegal
function* (01); an address range outside the table *illegal data address* (02); a count out
of range, a byte count that does not match, or a PDU of the wrong length *illegal data value*
(03); a unit id other than the server's *gateway target device failed to respond* (0B). A
frame with a protocol id other than 0 is discarded; a length field outside 2..254 (no Modbus
frame) closes the connection; a request the handler fails on (an exception) gets *server
device failure* (04), counted in ``handler_errors`` with ``last_error``.
``tests/test_modbus_server.py`` compares the replies byte for byte with pymodbus's own
ModbusTcpServer where pymodbus follows the specification and names the cases where it does
not.

ROS-free, model-free: the caller hands a ``handler(connection, unit, pdu) -> reply PDU | None``
(:func:`serve_pdu` does the register functions on a :class:`RegisterStore`).
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

ILLEGAL_FUNCTION = 0x01
ILLEGAL_DATA_ADDRESS = 0x02
ILLEGAL_DATA_VALUE = 0x03
SERVER_DEVICE_FAILURE = 0x04
GATEWAY_TARGET_FAILED = 0x0B
#: Function codes served by :func:`serve_pdu`.
FUNCTIONS = (3, 4, 6, 16, 23)

MBAP = struct.Struct(">HHHB")          # transaction id, protocol id, length (unit id + PDU), unit id
_TWO = struct.Struct(">HH")
_WRITE_MULTIPLE = struct.Struct(">HHB")
_READ_WRITE = struct.Struct(">HHHHB")
_REPLY_WRITE = struct.Struct(">BHH")


class RegisterStore(Protocol):
    """What :func:`serve_pdu` reads and writes: two 16-bit register tables."""

    size: dict[str, int]               # registers in "holding" and "input"

    def read(self, table: str, address: int, count: int) -> Sequence[int]: ...

    def write(self, address: int, values: list[int]) -> None: ...   # the holding table


def exception_pdu(function_code: int, code: int) -> bytes:
    """The exception reply: the function code with its high bit set, then the code."""
    return bytes((function_code | 0x80, code))


def serve_pdu(store: RegisterStore, pdu: bytes) -> bytes:
    """One request PDU (function code first) against ``store``; the reply PDU."""
    fc = pdu[0]
    n = len(pdu)
    if fc == 3 or fc == 4:
        if n != 5:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        address, count = _TWO.unpack_from(pdu, 1)
        if not 1 <= count <= 125:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        table = "input" if fc == 4 else "holding"
        if address + count > store.size[table]:
            return exception_pdu(fc, ILLEGAL_DATA_ADDRESS)
        return struct.pack(f">BB{count}H", fc, 2 * count, *store.read(table, address, count))
    if fc == 6:
        if n != 5:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        address, value = _TWO.unpack_from(pdu, 1)
        if address >= store.size["holding"]:
            return exception_pdu(fc, ILLEGAL_DATA_ADDRESS)
        store.write(address, [value])
        return bytes(pdu)
    if fc == 16:
        if n < 6:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        address, count, byte_count = _WRITE_MULTIPLE.unpack_from(pdu, 1)
        if not 1 <= count <= 123 or byte_count != 2 * count or n != 6 + byte_count:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        if address + count > store.size["holding"]:
            return exception_pdu(fc, ILLEGAL_DATA_ADDRESS)
        store.write(address, list(struct.unpack_from(f">{count}H", pdu, 6)))
        return _REPLY_WRITE.pack(16, address, count)
    if fc == 23:
        if n < 10:
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        read_address, read_count, write_address, write_count, byte_count = _READ_WRITE.unpack_from(pdu, 1)
        if (not 1 <= read_count <= 125 or not 1 <= write_count <= 121 or byte_count != 2 * write_count
                or n != 10 + byte_count):
            return exception_pdu(fc, ILLEGAL_DATA_VALUE)
        if (write_address + write_count > store.size["holding"]
                or read_address + read_count > store.size["holding"]):
            return exception_pdu(fc, ILLEGAL_DATA_ADDRESS)
        store.write(write_address, list(struct.unpack_from(f">{write_count}H", pdu, 10)))
        registers = store.read("holding", read_address, read_count)
        return struct.pack(f">BB{read_count}H", fc, 2 * read_count, *registers)
    return exception_pdu(fc, ILLEGAL_FUNCTION)


class Connection:
    """One client connection: its socket (TCP_NODELAY set), the client's address and the
    thread serving it."""

    def __init__(self, sock: socket.socket, peername: tuple[str, int]):
        self.sock = sock
        self.peername = peername
        self.closed = False
        self.thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def abort(self) -> None:
        """Close the connection at once (thread-safe; as asyncio's ``transport.abort()``: a
        FIN, no reply to a request in flight): the serving thread wakes from its ``recv``,
        sends nothing more and closes the socket."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self.sock.shutdown(socket.SHUT_RDWR)        # wakes the recv
            except OSError:
                pass

    def close(self) -> None:
        with self._lock:
            self.closed = True
            try:
                self.sock.close()
            except OSError:
                pass


Handler = Callable[[Connection, int, bytes], "bytes | None"]


class ModbusTcpServer:
    """Modbus TCP on ``(host, port)`` (port 0: any free port, :attr:`port` tells which): an
    accept thread and one thread per connection. ``handler(connection, unit id, request PDU)``
    returns the reply PDU (None: no reply); ``on_connect(connection)`` may refuse a new
    connection (False: it is closed at once); ``on_served(arrived_ns, answered_ns, reply
    function code)``: each reply, the request's first bytes handed over by ``recv`` and its
    reply about to be written (CLOCK_MONOTONIC; read before ``sendall``, so that it comes
    before the client can have the reply). Threads are daemons named ``{name}-accept``,
    ``{name}-conn-N``."""

    def __init__(self, handler: Handler, host: str = "127.0.0.1", port: int = 0, *, name: str = "modbus",
                 on_connect: Callable[[Connection], bool] | None = None,
                 on_served: Callable[[int, int, int], None] | None = None):
        self.handler = handler
        self.on_connect = on_connect
        self.on_served = on_served
        self.name = name
        self._listener = socket.create_server((host, port), backlog=16)
        self._listener.settimeout(1.0)            # the accept thread sees a stop within 1 s at worst
        self.host, self.port = self._listener.getsockname()[:2]
        self._connections: dict[int, Connection] = {}
        self._lock = threading.Lock()
        self._stopping = False
        self._count = 0
        self._thread: threading.Thread | None = None
        self.handler_errors = 0                   # requests the handler failed on (answered 04)
        self.last_error: str | None = None

    def start(self) -> ModbusTcpServer:
        self._thread = threading.Thread(target=self._accept, name=f"{self.name}-accept", daemon=True)
        self._thread.start()
        return self

    def connections(self) -> list[Connection]:
        """The open connections (a copy)."""
        with self._lock:
            return [c for c in self._connections.values() if not c.closed]

    def _accept(self) -> None:
        while not self._stopping:
            try:
                sock, peer = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stopping:
                    break
                time.sleep(0.05)                  # e.g. out of file descriptors: try again
                continue
            sock.settimeout(None)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = Connection(sock, peer)
            if self._stopping or (self.on_connect is not None and not self.on_connect(conn)):
                conn.abort()
                conn.close()
                continue
            with self._lock:
                self._count += 1
                self._connections[id(conn)] = conn
                conn.thread = threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                               name=f"{self.name}-conn-{self._count}")
            conn.thread.start()

    def _serve(self, conn: Connection) -> None:
        sock, handler, on_served, clock = conn.sock, self.handler, self.on_served, time.monotonic_ns
        buf = b""
        since = 0                                 # when the buffer's first byte came in
        try:
            while True:
                data = sock.recv(4096)
                now = clock()
                if not data or conn.closed:
                    break
                if not buf:
                    since = now
                buf += data
                while len(buf) >= 8:
                    tid, protocol, length, unit = MBAP.unpack_from(buf)
                    if not 2 <= length <= 254:
                        return                     # not Modbus TCP: the framing is lost
                    end = 6 + length
                    if len(buf) < end:
                        break
                    pdu, buf = buf[7:end], buf[end:]
                    arrived, since = since, now
                    if protocol != 0:
                        continue                   # not Modbus: discarded
                    try:
                        reply = handler(conn, unit, pdu)
                    except Exception as exc:  # noqa: BLE001 - answered as the device's failure, counted
                        self.handler_errors += 1
                        self.last_error = f"{type(exc).__name__}: {exc}"
                        reply = exception_pdu(pdu[0], SERVER_DEVICE_FAILURE)
                    if conn.closed:
                        return
                    if reply is None:
                        continue
                    if on_served is not None:
                        on_served(arrived, clock(), reply[0])
                    sock.sendall(MBAP.pack(tid, 0, len(reply) + 1, unit) + reply)
        except OSError:
            pass                                   # reset by the peer, or aborted
        finally:
            conn.close()
            with self._lock:
                self._connections.pop(id(conn), None)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop accepting, close every connection, join the threads (at most ``timeout_s``)."""
        self._stopping = True
        try:
            self._listener.shutdown(socket.SHUT_RDWR)      # wakes the accept (Linux)
        except OSError:
            pass
        self._listener.close()
        threads = [self._thread] if self._thread is not None else []
        for conn in self.connections():
            conn.abort()
            if conn.thread is not None:
                threads.append(conn.thread)
        deadline = time.monotonic() + timeout_s
        for thread in threads:
            if thread is not threading.current_thread():
                thread.join(max(0.0, deadline - time.monotonic()))
