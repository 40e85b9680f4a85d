"""The virtual bench's own Modbus TCP server (ehs_ros.modbus_server) against pymodbus's
ModbusTcpServer as the reference (test-only): the same raw requests to both, holding the same
registers, and the reply bytes compared, exception replies included; where pymodbus departs
from the Modbus specification (V1.1b3) the specification's reply is asserted, and the case
named. Real TCP on loopback, no ROS."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time
from collections.abc import Iterator

import pytest

from ehs_ros.backends.register_map import load_register_map
from ehs_ros.modbus_server import ModbusTcpServer, serve_pdu
from ehs_ros.virtual_bench import VirtualBench

MAP = load_register_map()
FC23_MAP = load_register_map("bench_modbus_fc23.yaml")


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    return data


def _reply(sock: socket.socket) -> bytes:
    head = _recv_exact(sock, 6)
    return head + _recv_exact(sock, struct.unpack(">H", head[4:])[0])


def _frame(pdu: bytes, unit: int = 1, tid: int = 0x1234, protocol: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1, unit) + pdu


class Frozen:
    """A clock that does not move: the bench's registers hold still (no noise either)."""

    def __call__(self) -> int:
        return 5_000_000_000


class Reference:
    """pymodbus's ModbusTcpServer on loopback in a thread, holding the given register tables."""

    def __init__(self, holding: list[int], inputs: list[int]):
        from pymodbus.server import ModbusTcpServer as PymodbusServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        simdata = ([SimData(0, count=16, values=False, datatype=DataType.BITS)],
                   [SimData(0, count=16, values=False, datatype=DataType.BITS)],
                   [SimData(0, values=list(holding), datatype=DataType.REGISTERS)],
                   [SimData(0, values=list(inputs), datatype=DataType.REGISTERS)])
        self._make = lambda: PymodbusServer(SimDevice(1, simdata=simdata), address=("127.0.0.1", 0))
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()
        assert self._ready.wait(30)

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._server = self._make()             # in its loop (pymodbus takes the running loop)
        await self._server.serve_forever(background=True)
        self.port = self._server.transport.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop.wait()
        await self._server.shutdown()

    def close(self) -> None:
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)


@pytest.fixture(params=["bench_modbus.yaml", "bench_modbus_fc23.yaml"])
def pair(request) -> Iterator[tuple[socket.socket, socket.socket, VirtualBench]]:
    """(a connection to the virtual bench, one to the reference, the bench): the same registers."""
    vb = VirtualBench(request.param, port=0, noise_counts=0.0, clock=Frozen()).start()
    images = vb.model.images
    ref = Reference(images["holding"], images["input"])
    ours = socket.create_connection(("127.0.0.1", vb.port), timeout=10)
    theirs = socket.create_connection(("127.0.0.1", ref.port), timeout=10)
    try:
        yield ours, theirs, vb
    finally:
        ours.close()
        theirs.close()
        ref.close()
        vb.stop()


def _both(pair, pdu: bytes, **frame) -> tuple[bytes, bytes]:
    ours, theirs, _ = pair
    for sock in (ours, theirs):
        sock.sendall(_frame(pdu, **frame))
    return _reply(ours), _reply(theirs)


def _read(fc: int, address: int, count: int) -> bytes:
    return struct.pack(">BHH", fc, address, count)


def _write(address: int, values: list[int]) -> bytes:
    return struct.pack(f">BHHB{len(values)}H", 16, address, len(values), 2 * len(values), *values)


def _read_write(read: tuple[int, int], address: int, values: list[int]) -> bytes:
    return struct.pack(f">BHHHHB{len(values)}H", 23, *read, address, len(values), 2 * len(values), *values)


def test_the_replies_are_pymodbus_s_byte_for_byte(pair):
    """Reads of both tables, writes (the enable word never set to 'enabled': the status word
    would change on our side only; only the command registers written: the bench refreshes
    the signals' registers), function 23, every range exception and a bad byte count; then
    the holding table read back from both (the writes landed alike)."""
    _, _, vb = pair
    n_in, n_hold = vb.model.size["input"], vb.model.size["holding"]
    assert MAP.enable_on == 1                      # the values written below leave the bench disabled
    requests = [
        _read(4, 0, n_in), _read(4, 0, 1), _read(4, 2, 2), _read(4, n_in - 1, 1),
        _read(4, n_in - 1, 2), _read(4, n_in, 1), _read(4, 100, 1), _read(4, 65535, 1),   # 02
        _read(3, 0, n_hold), _read(3, 1, 1), _read(3, n_hold, 1), _read(3, 0, n_hold + 1),
        struct.pack(">BHH", 6, 0, 1234), struct.pack(">BHH", 6, 1, 0), struct.pack(">BHH", 6, n_hold, 7),
        _write(0, [5]), _write(0, [0xFFFF, 6]), _write(1, [7]), _write(1, [7, 8] * n_hold),   # the last: 02
        _write(n_hold, [1]),
        struct.pack(">BHHBH", 16, 0, 1, 4, 5),     # byte count 4 for 1 register: 03
        _read_write((0, 1), 0, [77]), _read_write((0, n_hold), 0, [4321, 3]),
        _read_write((0, 1), n_hold, [1]),          # write address out of range: 02 (nothing written)
        _read(3, 0, n_hold),
    ]
    for pdu in requests:
        ours, theirs = _both(pair, pdu)
        assert ours == theirs, (pdu.hex(), ours.hex(), theirs.hex())
    assert vb.model.images["holding"][:2] == [4321, 3]


def test_pipelined_and_split_requests_are_answered_alike(pair):
    """Three requests in one segment: three replies in order, transaction ids kept, each as
    the reference answers it alone (pymodbus 3.16's server answers only the first of a
    segment's requests); one request split over two segments."""
    ours, theirs, _ = pair
    frames = [_frame(_read(4, 0, i + 1), tid=100 + i) for i in range(3)]
    ours.sendall(b"".join(frames))
    replies = [_reply(ours) for _ in range(3)]
    alone = []
    for frame in frames:
        theirs.sendall(frame)
        alone.append(_reply(theirs))
    assert replies == alone
    assert [struct.unpack(">H", r[:2])[0] for r in replies] == [100, 101, 102]
    frame = _frame(_read(4, 0, 2), tid=7)
    split = []
    for sock in (ours, theirs):
        sock.sendall(frame[:5])
        time.sleep(0.05)
        sock.sendall(frame[5:])
        split.append(_reply(sock))
    assert split[0] == split[1]


@pytest.mark.parametrize("pdu,expected,pymodbus", [
    (_read(1, 0, 1), bytes((0x81, 1)), "serves its 16 simulated coils"),
    (_read(2, 0, 1), bytes((0x82, 1)), "serves discrete inputs"),
    (struct.pack(">BHH", 5, 0, 0xFF00), bytes((0x85, 1)), "writes a coil"),
    (struct.pack(">BHH", 8, 0, 0x1234), bytes((0x88, 1)), "echoes the diagnostic"),
    (bytes((43, 14, 1, 0)), bytes((0xAB, 1)), "answers the device identification"),
    (struct.pack(">BHH", 0x41, 0, 1), bytes((0xC1, 1)), "answers function 0x80, code 01"),
    (bytes((0x64,)), bytes((0xE4, 1)), "answers function 0x80, code 01"),
    (_read(4, 0, 0), bytes((0x84, 3)), "answers function 0x80, code 01 (illegal function)"),
    (_read(4, 0, 126), bytes((0x84, 3)), "answers function 0x80, code 01"),
    (_read(3, 0, 0), bytes((0x83, 3)), "answers function 0x80, code 01"),
    (bytes((3, 0)), bytes((0x83, 3)), "answers function 0x80, code 01"),
    (struct.pack(">BHHBHH", 16, 0, 1, 2, 5, 6), bytes((0x90, 3)), "writes the first register"),
    (_read_write((0, 0), 0, [1]), bytes((0x97, 3)), "answers function 0x80, code 01"),
])
def test_where_pymodbus_departs_from_the_specification_the_specification_holds(pdu, expected, pymodbus):
    """Functions the bench does not serve: illegal function (01) with the function code's high
    bit set; a count out of range or a PDU of the wrong length: illegal data value (03).
    ``pymodbus``: what pymodbus 3.16's server does instead."""
    with VirtualBench(port=0, noise_counts=0.0, clock=Frozen()) as vb, \
            socket.create_connection(("127.0.0.1", vb.port), timeout=10) as sock:
        holding = list(vb.model.images["holding"])
        sock.sendall(_frame(pdu, tid=9))
        reply = _reply(sock)
        assert reply == struct.pack(">HHHB", 9, 0, len(expected) + 1, 1) + expected, reply.hex()
        assert vb.model.images["holding"] == holding          # nothing written
        sock.sendall(_frame(_read(4, 0, 1)))                   # the connection still serves
        assert _reply(sock)[7] == 4


def test_unit_ids_and_protocol_ids():
    """Another unit id: exception 0B (gateway target failed to respond; pymodbus: 04 device
    failure); a frame with a protocol id other than 0 is discarded (no reply) and the next one
    answered; a length field that cannot be Modbus closes the connection."""
    with VirtualBench(port=0, noise_counts=0.0, clock=Frozen()) as vb, \
            socket.create_connection(("127.0.0.1", vb.port), timeout=10) as sock:
        for unit in (0, 2, 255):
            sock.sendall(_frame(_read(4, 0, 1), unit=unit, tid=3))
            assert _reply(sock) == struct.pack(">HHHBBB", 3, 0, 3, unit, 0x84, 0x0B)
        sock.sendall(_frame(_read(4, 0, 1), protocol=1, tid=4) + _frame(_read(4, 0, 1), tid=5))
        assert struct.unpack(">H", _reply(sock)[:2])[0] == 5
        sock.sendall(struct.pack(">HHHB", 6, 0, 300, 1) + bytes(8))
        assert sock.recv(16) == b""                            # closed by the server


class Registers:
    def __init__(self) -> None:
        self.size = {"holding": 4, "input": 2}
        self.holding = [0, 0, 0, 0]
        self.writes: list[tuple[int, list[int]]] = []

    def read(self, table: str, address: int, count: int) -> list[int]:
        return ([10, 11] if table == "input" else self.holding)[address:address + count]

    def write(self, address: int, values: list[int]) -> None:
        self.writes.append((address, values))
        self.holding[address:address + len(values)] = values


def test_serve_pdu_writes_before_it_reads_and_only_when_the_whole_request_is_valid():
    store = Registers()
    assert serve_pdu(store, _read_write((0, 2), 1, [5, 6])) == bytes((23, 4, 0, 0, 0, 5))
    assert store.writes == [(1, [5, 6])]
    assert serve_pdu(store, _read_write((3, 2), 0, [9])) == bytes((0x97, 2))    # the read is out of range
    assert serve_pdu(store, struct.pack(">BHH", 6, 3, 0xBEEF)) == struct.pack(">BHH", 6, 3, 0xBEEF)
    assert store.writes == [(1, [5, 6]), (3, [0xBEEF])]
    assert serve_pdu(store, _read(4, 0, 2)) == bytes((4, 4, 0, 10, 0, 11))


def test_the_server_closes_its_connections_and_threads_on_stop():
    """A handler that holds a request (as the silence fault does) does not keep stop() waiting
    once the connection is closed; the accept and connection threads end."""
    release = threading.Event()

    def handler(conn, unit, pdu):
        while not conn.closed and not release.is_set():
            time.sleep(0.005)
        return None if conn.closed else serve_pdu(Registers(), pdu)

    server = ModbusTcpServer(handler, port=0, name="t").start()
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    sock.sendall(_frame(_read(4, 0, 1)))
    deadline = time.monotonic() + 30
    while not server.connections() and time.monotonic() < deadline:
        time.sleep(0.01)
    (conn,) = server.connections()
    server.stop(timeout_s=30)
    assert conn.thread is not None and not conn.thread.is_alive()
    assert sock.recv(16) == b""
    sock.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("t-")]


def test_a_request_the_handler_fails_on_is_a_device_failure_and_counted():
    """An exception in the handler (e.g. the model's state gone NaN): exception 04 for that
    request, counted with its reason; the connection goes on serving."""
    calls = []

    def handler(conn, unit, pdu):
        calls.append(pdu)
        if len(calls) == 1:
            raise ValueError("field position: value nan must be finite")
        return serve_pdu(Registers(), pdu)

    server = ModbusTcpServer(handler, port=0, name="f").start()
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
            sock.sendall(_frame(_read(4, 0, 1), tid=1))
            assert _reply(sock) == struct.pack(">HHHBBB", 1, 0, 3, 1, 0x84, 0x04)
            sock.sendall(_frame(_read(4, 0, 1), tid=2))
            assert _reply(sock) == struct.pack(">HHHBBBH", 2, 0, 5, 1, 4, 2, 10)
        assert server.handler_errors == 1 and "must be finite" in (server.last_error or "")
    finally:
        server.stop()
