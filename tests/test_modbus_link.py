"""The modbus backend's client connection (ehs_ros.backends.modbus_link.ModbusLink) against a
scripted device on loopback TCP: its request frames are the ones pymodbus's own framer and PDU
encoders make, it reads pymodbus-encoded replies, and every reply that does not answer its
request (transaction, unit, function, length), an exception reply, silence and a closed
connection are errors, never a hang nor a wrong value. No timing assertions."""

from __future__ import annotations

import socket
import threading

import pytest
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU, ExceptionResponse
from pymodbus.pdu.register_message import (ReadHoldingRegistersRequest, ReadHoldingRegistersResponse,
                                           ReadInputRegistersRequest, ReadInputRegistersResponse,
                                           ReadWriteMultipleRegistersRequest, ReadWriteMultipleRegistersResponse,
                                           WriteMultipleRegistersRequest, WriteMultipleRegistersResponse)

from ehs_ros.backends.modbus_link import DeviceException, ModbusLink, ProtocolError

CLIENT = FramerSocket(DecodePDU(False))
SERVER = FramerSocket(DecodePDU(True))


class Device:
    """A listening socket on loopback; ``answer(frame)`` -> the bytes to send back (None: say
    nothing), run for each request in a thread."""

    def __init__(self, answer):
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.answer = answer
        self.requests: list[bytes] = []
        self.conn: socket.socket | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        self.conn, _ = self.server.accept()
        while True:
            try:
                frame = self.conn.recv(260)
            except OSError:
                return
            if not frame:
                return
            self.requests.append(frame)
            reply = self.answer(frame)
            if reply is not None:
                for part in (reply if isinstance(reply, list) else [reply]):
                    self.conn.sendall(part)

    def close(self):
        if self.conn is not None:
            self.conn.close()
        self.server.close()


def _pdu(frame: bytes):
    """The request decoded by pymodbus's server-side framer."""
    _, pdu = SERVER.handleFrame(frame, 0, 0)
    assert pdu is not None, frame.hex()
    return pdu


def _registers_reply(frame: bytes, registers) -> bytes:
    req = _pdu(frame)
    cls = {3: ReadHoldingRegistersResponse, 4: ReadInputRegistersResponse,
           23: ReadWriteMultipleRegistersResponse}[req.function_code]
    return SERVER.buildFrame(cls(registers=list(registers), dev_id=req.dev_id, transaction_id=req.transaction_id))


@pytest.fixture
def link_to():
    made: list[tuple[Device, ModbusLink]] = []

    def make(answer, timeout_s: float = 5.0, unit: int = 1):
        device = Device(answer)
        link = ModbusLink("127.0.0.1", device.port, timeout_s, unit)
        made.append((device, link))
        return device, link

    yield make
    for device, link in made:
        link.close()
        device.close()


def test_request_frames_are_pymodbus_frames(link_to):
    device, link = link_to(lambda f: _registers_reply(f, range(7)) if f[7] in (3, 4, 23) else
                           SERVER.buildFrame(WriteMultipleRegistersResponse(
                               address=_pdu(f).address, count=_pdu(f).count, dev_id=1,
                               transaction_id=_pdu(f).transaction_id)), unit=1)
    link.read_registers("input", 0, 7)
    link.read_registers("holding", 300, 7)
    link.write_registers(5, [0x8000, 1])
    link.read_write_registers(16, 7, 0, [0xFFFF])
    assert link.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    expected = [
        CLIENT.buildFrame(ReadInputRegistersRequest(address=0, count=7, dev_id=1, transaction_id=1)),
        CLIENT.buildFrame(ReadHoldingRegistersRequest(address=300, count=7, dev_id=1, transaction_id=2)),
        CLIENT.buildFrame(WriteMultipleRegistersRequest(address=5, registers=[0x8000, 1], dev_id=1,
                                                        transaction_id=3)),
        CLIENT.buildFrame(ReadWriteMultipleRegistersRequest(read_address=16, read_count=7, write_address=0,
                                                            write_registers=[0xFFFF], dev_id=1, transaction_id=4)),
    ]
    assert device.requests == expected


def test_replies_are_decoded_also_when_they_come_in_pieces(link_to):
    regs = [0x1234, 0, 0xFFFF, 7, 8, 9, 10]

    def answer(frame):
        reply = _registers_reply(frame, regs)
        return [reply[:3], reply[3:9], reply[9:]]                # three segments

    _, link = link_to(answer)
    for _ in range(3):
        assert link.read_registers("input", 0, 7) == b"".join(r.to_bytes(2, "big") for r in regs)


def test_the_transaction_id_wraps_at_16_bits(link_to):
    device, link = link_to(lambda f: _registers_reply(f, [1]))
    link._tid = 0xFFFE
    for _ in range(3):
        link.read_registers("holding", 0, 1)
    assert [int.from_bytes(r[:2], "big") for r in device.requests] == [0xFFFF, 0, 1]


def test_an_exception_reply_is_a_device_exception_naming_the_code(link_to):
    def answer(frame):
        req = _pdu(frame)
        exc = ExceptionResponse(req.function_code, 2)
        exc.dev_id, exc.transaction_id = req.dev_id, req.transaction_id
        return SERVER.buildFrame(exc)

    _, link = link_to(answer)
    with pytest.raises(DeviceException, match=r"function 4 with exception 2 \(illegal data address\)") as info:
        link.read_registers("input", 0, 7)
    assert info.value.code == 2 and isinstance(info.value, ConnectionError)
    with pytest.raises(DeviceException, match="function 16"):
        link.write_registers(0, [1])


def _patched(frame: bytes, at: int, value: bytes) -> bytes:
    return frame[:at] + value + frame[at + len(value):]


@pytest.mark.parametrize("what,patch", [
    ("transaction", lambda r: _patched(r, 0, b"\x77\x77")),
    ("protocol", lambda r: _patched(r, 2, b"\x00\x01")),
    ("unit", lambda r: _patched(r, 6, b"\x09")),
    ("function", lambda r: _patched(r, 7, b"\x03")),
    ("length", lambda r: _patched(r, 4, b"\x00\x05")),
    ("byte count", lambda r: _patched(r, 8, b"\x0c")),
])
def test_a_reply_that_does_not_answer_the_request_is_a_protocol_error(link_to, what, patch):
    _, link = link_to(lambda f: patch(_registers_reply(f, range(7))), timeout_s=5.0)
    with pytest.raises(ProtocolError):
        link.read_registers("input", 0, 7)


def test_a_write_reply_naming_other_registers_is_a_protocol_error(link_to):
    _, link = link_to(lambda f: SERVER.buildFrame(WriteMultipleRegistersResponse(
        address=9, count=1, dev_id=1, transaction_id=_pdu(f).transaction_id)))
    with pytest.raises(ProtocolError, match="1 register.s. at 9, asked 1 at 0"):
        link.write_registers(0, [1])


def test_silence_or_half_a_reply_is_a_timeout(link_to):
    _, link = link_to(lambda f: None, timeout_s=0.05)
    with pytest.raises(TimeoutError, match=r"no reply to function 4 within timeout_s = 0.05 s"):
        link.read_registers("input", 0, 7)
    _, link = link_to(lambda f: _registers_reply(f, range(7))[:5], timeout_s=0.05)   # half a header
    with pytest.raises(TimeoutError):
        link.read_registers("input", 0, 7)
    _, link = link_to(lambda f: _registers_reply(f, range(7))[:-1], timeout_s=0.05)  # a byte short
    with pytest.raises(TimeoutError):
        link.read_registers("input", 0, 7)


def test_a_connection_closed_by_the_device_or_shut_down_here_fails_and_never_reconnects(link_to):
    device, link = link_to(lambda f: _registers_reply(f, range(7)))
    link.read_registers("input", 0, 7)
    device.conn.shutdown(socket.SHUT_RDWR)
    with pytest.raises(ConnectionError, match="closed by the device|reset|pipe"):
        link.read_registers("input", 0, 7)
        link.read_registers("input", 0, 7)
    link.shutdown()
    link.close()
    assert link.socket is None
    with pytest.raises(ConnectionError, match="not connected"):
        link.read_registers("input", 0, 7)
    with pytest.raises(ConnectionError, match="not connected"):
        link.write_registers(0, [0])
    device.server.setblocking(False)
    with pytest.raises(BlockingIOError):        # no second connection was made
        device.server.accept()
