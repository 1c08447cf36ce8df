"""The plant's Modbus server: function codes 3, 4, 6 and 16 over a TCP socket, in Modbus TCP (MBAP) or
RTU framing, for one or more devices (device ids) of the plant.

It is our own, not pymodbus's server. The plant's faults act on the connection (`silent` reads a request
and never answers, `drop` closes the connection), which pymodbus's server offers only through its internal
request handler; that handler's signature changed in a patch release (3.16.1 -> 3.16.3) and broke the
plant on every fresh install. What a server must do here is small and fixed by the specifications (Modbus
Application Protocol V1.1b3, Messaging on TCP/IP V1.0b, Serial Line V1.02): the project's drivers
(pymodbus's client) and mbpoll test it from outside, over real sockets.

Per request, in order: a device id the port does not serve gets 0x0B (gateway target device failed to
respond), as a gateway does; then the device's fault: `silent` swallows the request, `drop` closes the
connection, `exception` answers the fault's code; then the request itself, served from the device's
register image: 0x01 for another function code, 0x02 for a register the device does not have (or may not
be written), 0x03 for a malformed request, or the plant's own code when it refuses a written value.

Requests on one connection are answered in order, one at a time; connections are independent. A frame that
cannot be Modbus (an MBAP protocol id other than 0, a length outside 2..254) closes the connection; an RTU
frame with a bad CRC is discarded unanswered, as a serial device does.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass

from simulator.plant.faults import Fault, FaultKind
from simulator.plant.image import RegisterImage, RegisterTable

log = logging.getLogger(__name__)

FaultLookup = Callable[[int], Fault | None]

ILLEGAL_FUNCTION = 0x01
ILLEGAL_ADDRESS = 0x02
ILLEGAL_VALUE = 0x03
GATEWAY_TARGET_FAILED = 0x0B

MAX_READ = 125  # registers in one FC 3/4 request (the specification's limit)
MAX_WRITE = 123  # registers in one FC 16 request
MBAP_LENGTH = (2, 254)  # the MBAP length field: the unit id and a PDU of 1..253 bytes
DRAIN_S = 5.0  # a client that does not read its answers for this long is disconnected
STOP_S = 2.0  # stop: how long the connections get to end once closed
RTU_TAIL_S = 0.02  # RTU, unknown function code: the rest of the frame is what arrives within this


class Framing(enum.StrEnum):
    TCP = "tcp"  # MBAP header: transaction id, protocol id 0, length, unit id
    RTU = "rtu"  # device id, PDU, CRC-16 (Modbus RTU over a TCP socket, as many serial gateways offer)


class _Close(Exception):
    """The connection is to be closed (a `drop` fault, or a frame that is not Modbus)."""


@dataclass(frozen=True)
class _Request:
    device_id: int
    pdu: bytes
    transaction_id: int = 0  # TCP only


def answer(image: RegisterImage, pdu: bytes) -> bytes:
    """The response PDU to a request PDU, served from one device's register image."""
    if not pdu:
        return exception_pdu(0, ILLEGAL_VALUE)
    fc = pdu[0]
    if fc in (3, 4):
        if len(pdu) != 5:
            return exception_pdu(fc, ILLEGAL_VALUE)
        address, count = struct.unpack(">HH", pdu[1:5])
        if not 1 <= count <= MAX_READ:
            return exception_pdu(fc, ILLEGAL_VALUE)
        table = RegisterTable.HOLDING if fc == 3 else RegisterTable.INPUT
        words = image.client_read(table, address, count)
        if words is None:
            return exception_pdu(fc, ILLEGAL_ADDRESS)
        return struct.pack(f">BB{count}H", fc, 2 * count, *words)
    if fc == 6:
        if len(pdu) != 5:
            return exception_pdu(fc, ILLEGAL_VALUE)
        address, value = struct.unpack(">HH", pdu[1:5])
        code = image.client_write(address, [value])
        return pdu if code is None else exception_pdu(fc, code)
    if fc == 16:
        if len(pdu) < 6:
            return exception_pdu(fc, ILLEGAL_VALUE)
        address, count, byte_count = struct.unpack(">HHB", pdu[1:6])
        if not 1 <= count <= MAX_WRITE or byte_count != 2 * count or len(pdu) != 6 + byte_count:
            return exception_pdu(fc, ILLEGAL_VALUE)
        if address + count > 0x10000:
            return exception_pdu(fc, ILLEGAL_ADDRESS)
        values = list(struct.unpack(f">{count}H", pdu[6:]))
        code = image.client_write(address, values)
        return pdu[:5] if code is None else exception_pdu(fc, code)
    return exception_pdu(fc, ILLEGAL_FUNCTION)


def exception_pdu(function_code: int, code: int) -> bytes:
    return bytes(((function_code | 0x80) & 0xFF, code & 0xFF))


def crc16(data: bytes) -> int:
    """Modbus RTU's CRC-16 (polynomial 0xA001, initial 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def rtu_frame(device_id: int, pdu: bytes) -> bytes:
    body = bytes((device_id,)) + pdu
    return body + struct.pack("<H", crc16(body))


async def _read_tcp(reader: asyncio.StreamReader) -> _Request:
    header = await reader.readexactly(7)
    transaction_id, protocol_id, length, device_id = struct.unpack(">HHHB", header)
    if protocol_id != 0 or not MBAP_LENGTH[0] <= length <= MBAP_LENGTH[1]:
        raise _Close(f"not a Modbus TCP frame (protocol id {protocol_id}, length {length})")
    return _Request(device_id, await reader.readexactly(length - 1), transaction_id)


async def _read_rtu(reader: asyncio.StreamReader) -> _Request | None:
    """One RTU frame; None for a frame to discard unanswered (bad CRC, or a broadcast)."""
    head = await reader.readexactly(2)
    fc = head[1]
    if fc in (3, 4, 6):
        frame = head + await reader.readexactly(6)
    elif fc == 16:
        fixed = await reader.readexactly(5)
        frame = head + fixed + await reader.readexactly(fixed[4] + 2)
    else:  # a function code whose length we do not know: the frame is what arrives at once
        frame = head
        with contextlib.suppress(TimeoutError):
            frame += await asyncio.wait_for(reader.read(256), RTU_TAIL_S)
    body, crc = frame[:-2], frame[-2:]
    if len(frame) < 4 or struct.pack("<H", crc16(body)) != crc:
        await _skip_burst(reader)  # resynchronise on the next frame
        return None
    if body[0] == 0:  # a broadcast: never answered
        return None
    return _Request(body[0], body[1:])


async def _skip_burst(reader: asyncio.StreamReader) -> None:
    """Drop what the client is sending now: the rest of a damaged frame (a few reads at most)."""
    for _ in range(16):
        try:
            chunk = await asyncio.wait_for(reader.read(256), RTU_TAIL_S)
        except TimeoutError:
            return
        if not chunk:
            return


class PlantModbusServer:
    """Modbus on one TCP port for one or more devices of the plant, each its own device id."""

    def __init__(
        self,
        images: dict[int, RegisterImage],
        host: str,
        port: int,
        faults: FaultLookup,
        framing: Framing = Framing.TCP,
    ) -> None:
        self.images = dict(images)
        self.device_ids = frozenset(self.images)
        self.host = host
        self.port = port  # the bound port once started (port 0 picks a free one)
        self.framing = framing
        self._faults = faults
        self._server: asyncio.Server | None = None
        self._connections: dict[asyncio.StreamWriter, asyncio.Task[None]] = {}

    def fault_of(self, device_id: int) -> Fault | None:
        return self._faults(device_id)

    def drops_every_connection(self) -> bool:
        return all((f := self._faults(i)) is not None and f.kind is FaultKind.DROP for i in self.device_ids)

    async def start(self) -> None:
        """Listen; RuntimeError when the port cannot be bound."""
        try:
            self._server = await asyncio.start_server(self._serve, self.host, self.port)
        except OSError as exc:
            raise RuntimeError(f"cannot listen on {self.host}:{self.port}: {exc.strerror}") from exc
        self.port = int(self._server.sockets[0].getsockname()[1])

    def close_connections(self) -> None:
        """Close every open client connection (a `drop` fault just injected)."""
        for writer in list(self._connections):
            writer.close()

    @property
    def connection_count(self) -> int:
        return len(self._connections)

    async def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        tasks = list(self._connections.values())
        self.close_connections()  # each connection's reader then sees the end of its stream
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=STOP_S)
            for task in stuck:
                task.cancel()
        if server is not None:
            with contextlib.suppress(TimeoutError):  # a connection that does not end cannot hold the stop
                await asyncio.wait_for(server.wait_closed(), STOP_S)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._connections[writer] = task
        try:
            if self.drops_every_connection():
                log.debug("plant: closing a new connection on port %s (drop fault)", self.port)
                return
            while True:
                request = await (_read_tcp(reader) if self.framing is Framing.TCP else _read_rtu(reader))
                if request is None:
                    continue
                reply = self._reply(request)
                if reply is None:
                    continue
                if self.framing is Framing.TCP:
                    header = struct.pack(
                        ">HHHB", request.transaction_id, 0, len(reply) + 1, request.device_id
                    )
                    writer.write(header + reply)
                else:
                    writer.write(rtu_frame(request.device_id, reply))
                await asyncio.wait_for(writer.drain(), DRAIN_S)
        except _Close as exc:
            log.debug("plant: port %s closes a connection: %s", self.port, exc)
        except (asyncio.IncompleteReadError, ConnectionError, TimeoutError):
            pass  # the client went away, or stopped reading
        finally:
            self._connections.pop(writer, None)
            writer.close()
            with contextlib.suppress(ConnectionError, asyncio.CancelledError):
                await writer.wait_closed()

    def _frame(self, request: _Request, reply: bytes) -> bytes:
        if self.framing is Framing.RTU:
            return rtu_frame(request.device_id, reply)
        return struct.pack(">HHHB", request.transaction_id, 0, len(reply) + 1, request.device_id) + reply

    def _reply(self, request: _Request) -> bytes | None:
        """The response PDU; None to stay silent; _Close to close the connection."""
        image = self.images.get(request.device_id)
        fc = request.pdu[0] if request.pdu else 0
        if image is None:
            return exception_pdu(fc, GATEWAY_TARGET_FAILED)
        fault = self._faults(request.device_id)
        if fault is not None:
            if fault.kind is FaultKind.SILENT:
                return None
            if fault.kind is FaultKind.DROP:
                raise _Close(f"device {request.device_id} has a drop fault")
            if fault.kind is FaultKind.EXCEPTION and fault.code is not None:
                return exception_pdu(fc, fault.code)
        return answer(image, request.pdu)
