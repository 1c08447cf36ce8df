"""The plant's own Modbus server at the byte level: frames built by hand (from the specifications'
layouts and published CRC vectors), sent over real loopback sockets, the answers read back raw. The
drivers' tests and mbpoll test the same server through clients that are not ours."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator

import pytest

from simulator.plant.faults import Fault, FaultKind
from simulator.plant.image import RegisterImage, RegisterTable, Span
from simulator.plant.server import Framing, PlantModbusServer

HOLDING, INPUT = RegisterTable.HOLDING, RegisterTable.INPUT
faults: dict[int, Fault] = {}


def image() -> RegisterImage:
    img = RegisterImage([Span(INPUT, 0, 4, False), Span(INPUT, 8, 2, False),
                         Span(HOLDING, 100, 2, True), Span(HOLDING, 102, 1, False)])  # fmt: skip
    img.write(INPUT, 0, [1, 2, 3, 4])
    img.write(INPUT, 8, [0xFFFF, 0x8000])
    img.write(HOLDING, 102, [7])
    return img


async def serving(framing: Framing, img: RegisterImage) -> PlantModbusServer:
    server = PlantModbusServer({1: img, 2: RegisterImage([Span(INPUT, 0, 1, False)])}, "127.0.0.1", 0,
                               faults.get, framing)  # fmt: skip
    await server.start()
    return server


@pytest.fixture
async def tcp() -> AsyncIterator[tuple[PlantModbusServer, RegisterImage]]:
    faults.clear()
    img = image()
    server = await serving(Framing.TCP, img)
    yield server, img
    await server.stop()


class Conn:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def send(self, raw: bytes) -> None:
        self.writer.write(raw)
        await self.writer.drain()

    async def recv(self, n: int) -> bytes:
        return await asyncio.wait_for(self.reader.readexactly(n), 5)

    async def silent(self, within_s: float = 0.3) -> bool:
        """True when nothing comes back within `within_s` (and the connection stays open)."""
        try:
            await asyncio.wait_for(self.reader.read(1), within_s)
        except TimeoutError:
            return True
        return False

    async def closed(self) -> bool:
        try:
            return await asyncio.wait_for(self.reader.read(1), 5) == b""
        except ConnectionResetError:
            return True


async def connect(server: PlantModbusServer) -> Conn:
    reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", server.port), 5)
    return Conn(reader, writer)


def mbap(tid: int, unit: int, pdu: bytes, protocol: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1, unit) + pdu


async def tcp_call(conn: Conn, tid: int, unit: int, pdu: bytes) -> bytes:
    """Send one request; the answer's PDU, after checking its MBAP header echoes the request's."""
    await conn.send(mbap(tid, unit, pdu))
    header = await conn.recv(7)
    rtid, protocol, length, runit = struct.unpack(">HHHB", header)
    assert (rtid, protocol, runit) == (tid, 0, unit)
    return await conn.recv(length - 1)


async def test_reads_holding_and_input_registers(tcp: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, _ = tcp
    conn = await connect(server)
    assert await tcp_call(conn, 1, 1, bytes.fromhex("04 0000 0004")) == bytes.fromhex(
        "04 08 0001 0002 0003 0004"
    )
    assert await tcp_call(conn, 2, 1, bytes.fromhex("04 0008 0002")) == bytes.fromhex("04 04 FFFF 8000")
    assert await tcp_call(conn, 3, 1, bytes.fromhex("03 0066 0001")) == bytes.fromhex("03 02 0007")
    # a gap between defined registers reads as 0
    assert await tcp_call(conn, 4, 1, bytes.fromhex("04 0003 0003")) == bytes.fromhex("04 06 0004 0000 0000")


async def test_exception_codes(tcp: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, _ = tcp
    conn = await connect(server)
    assert await tcp_call(conn, 1, 1, bytes.fromhex("01 0000 0001")) == bytes.fromhex("81 01")  # coils
    assert await tcp_call(conn, 2, 1, bytes.fromhex("2B 0E 01 00")) == bytes.fromhex("AB 01")
    assert await tcp_call(conn, 3, 1, bytes.fromhex("04 0009 0002")) == bytes.fromhex("84 02")  # past the end
    assert await tcp_call(conn, 4, 1, bytes.fromhex("03 0000 0001")) == bytes.fromhex(
        "83 02"
    )  # not a holding
    assert await tcp_call(conn, 5, 1, bytes.fromhex("04 0000 0000")) == bytes.fromhex("84 03")  # count 0
    assert await tcp_call(conn, 6, 1, bytes.fromhex("04 0000 007E")) == bytes.fromhex("84 03")  # count 126
    assert await tcp_call(conn, 7, 1, bytes.fromhex("04 0000")) == bytes.fromhex("84 03")  # truncated
    assert await tcp_call(conn, 8, 1, bytes.fromhex("06 0066 0001")) == bytes.fromhex("86 02")  # read-only
    assert await tcp_call(conn, 9, 9, bytes.fromhex("04 0000 0001")) == bytes.fromhex("84 0B")  # no such id
    # the connection still serves
    assert await tcp_call(conn, 10, 2, bytes.fromhex("04 0000 0001")) == bytes.fromhex("04 02 0000")


async def test_writes_single_and_multiple(tcp: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, img = tcp
    conn = await connect(server)
    assert await tcp_call(conn, 1, 1, bytes.fromhex("06 0064 FC18")) == bytes.fromhex("06 0064 FC18")
    assert img.read(HOLDING, 100, 1) == [0xFC18]
    assert await tcp_call(conn, 2, 1, bytes.fromhex("10 0064 0002 04 0001 0002")) == bytes.fromhex(
        "10 0064 0002"
    )
    assert img.read(HOLDING, 100, 2) == [1, 2]
    # a byte count that does not match the register count, and a write across a read-only register
    assert await tcp_call(conn, 3, 1, bytes.fromhex("10 0064 0002 02 0001")) == bytes.fromhex("90 03")
    assert await tcp_call(conn, 4, 1, bytes.fromhex("10 0065 0002 04 0009 0009")) == bytes.fromhex("90 02")
    assert img.read(HOLDING, 100, 3) == [1, 2, 7]


async def test_a_refused_value_answers_the_hooks_code_and_changes_nothing(
    tcp: tuple[PlantModbusServer, RegisterImage],
) -> None:
    server, img = tcp
    img.on_client_write(lambda table, address, values: 0x03 if values[0] > 5000 else None)
    conn = await connect(server)
    assert await tcp_call(conn, 1, 1, bytes.fromhex("06 0064 1388")) == bytes.fromhex("06 0064 1388")
    assert await tcp_call(conn, 2, 1, bytes.fromhex("06 0064 1389")) == bytes.fromhex("86 03")
    assert img.read(HOLDING, 100, 1) == [5000]


async def test_pipelined_requests_are_answered_in_order(tcp: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, _ = tcp
    conn = await connect(server)
    await conn.send(b"".join(mbap(t, 1, bytes.fromhex("04 0000 0001") if t % 2 else bytes.fromhex("03 0066 0001"))
                             for t in range(1, 21)))  # fmt: skip
    for t in range(1, 21):
        tid, _, _, _ = struct.unpack(">HHHB", await conn.recv(7))
        assert tid == t
        assert await conn.recv(4) == (bytes.fromhex("04 02 0001") if t % 2 else bytes.fromhex("03 02 0007"))


async def test_a_frame_that_is_not_modbus_tcp_closes_the_connection(
    tcp: tuple[PlantModbusServer, RegisterImage],
) -> None:
    server, _ = tcp
    conn = await connect(server)
    await conn.send(mbap(1, 1, bytes.fromhex("04 0000 0001"), protocol=7))
    assert await conn.closed()
    conn = await connect(server)
    await conn.send(struct.pack(">HHHB", 1, 0, 0x0800, 1) + b"\x04")  # a length over 254
    assert await conn.closed()
    conn = await connect(server)  # the server itself goes on
    assert await tcp_call(conn, 1, 1, bytes.fromhex("04 0000 0001")) == bytes.fromhex("04 02 0001")


async def test_faults_act_per_device_on_one_connection(tcp: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, _ = tcp
    conn = await connect(server)
    faults[1] = Fault(FaultKind.SILENT)
    await conn.send(mbap(1, 1, bytes.fromhex("04 0000 0001")))
    assert await conn.silent()
    assert await tcp_call(conn, 2, 2, bytes.fromhex("04 0000 0001")) == bytes.fromhex("04 02 0000")
    faults[1] = Fault(FaultKind.EXCEPTION, code=0x06)
    assert await tcp_call(conn, 3, 1, bytes.fromhex("03 0066 0001")) == bytes.fromhex("83 06")
    faults[1] = Fault(FaultKind.DROP)
    await conn.send(mbap(4, 1, bytes.fromhex("04 0000 0001")))
    assert await conn.closed()
    faults[2] = Fault(FaultKind.DROP)  # every device of the port drops: a new connection is closed at once
    conn = await connect(server)
    assert await conn.closed()
    faults.clear()
    conn = await connect(server)
    assert await tcp_call(conn, 5, 1, bytes.fromhex("04 0000 0001")) == bytes.fromhex("04 02 0001")


async def test_stop_closes_open_connections_and_the_port() -> None:
    faults.clear()
    server = await serving(Framing.TCP, image())
    conns = [await connect(server) for _ in range(3)]
    await conns[0].send(b"\x00\x01")  # half a header: its reader waits
    for _ in range(100):
        if server.connection_count == 3:
            break
        await asyncio.sleep(0.01)
    assert server.connection_count == 3
    port = server.port
    await asyncio.wait_for(server.stop(), 5)
    for c in conns:
        assert await c.closed()
    with pytest.raises(OSError):
        await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 5)


# -- RTU framing over a TCP socket --------------------------------------------------------------------

# Published CRC-16/MODBUS vectors (Modbus over Serial Line V1.02, and the common read example)
RTU_READ_10_HOLDING = bytes.fromhex("01 03 0000 000A C5CD")


@pytest.fixture
async def rtu() -> AsyncIterator[tuple[PlantModbusServer, RegisterImage]]:
    faults.clear()
    img = image()
    server = await serving(Framing.RTU, img)
    yield server, img
    await server.stop()


def with_crc(body: bytes) -> bytes:
    """CRC-16/MODBUS written out bit by bit, independently of the server's table-free loop."""
    crc = 0xFFFF
    for b in body:
        crc ^= b
        for _ in range(8):
            lsb = crc & 1
            crc >>= 1
            if lsb:
                crc ^= 0xA001
    return body + bytes((crc & 0xFF, crc >> 8))


def test_the_crc_of_the_published_example() -> None:
    assert with_crc(RTU_READ_10_HOLDING[:-2]) == RTU_READ_10_HOLDING


async def test_rtu_read_write_and_exception(rtu: tuple[PlantModbusServer, RegisterImage]) -> None:
    server, img = rtu
    conn = await connect(server)
    await conn.send(with_crc(bytes.fromhex("01 04 0000 0002")))
    assert await conn.recv(9) == with_crc(bytes.fromhex("01 04 04 0001 0002"))
    await conn.send(with_crc(bytes.fromhex("01 10 0064 0002 04 0005 0006")))
    assert await conn.recv(8) == with_crc(bytes.fromhex("01 10 0064 0002"))
    assert img.read(HOLDING, 100, 2) == [5, 6]
    await conn.send(with_crc(bytes.fromhex("01 03 0000 0001")))
    assert await conn.recv(5) == with_crc(bytes.fromhex("01 83 02"))
    await conn.send(with_crc(bytes.fromhex("01 11")))  # report server id: a length we do not parse
    assert await conn.recv(5) == with_crc(bytes.fromhex("01 91 01"))


async def test_rtu_bad_crc_and_broadcast_are_not_answered(
    rtu: tuple[PlantModbusServer, RegisterImage],
) -> None:
    server, img = rtu
    conn = await connect(server)
    damaged = bytearray(with_crc(bytes.fromhex("01 06 0064 0009")))
    damaged[-1] ^= 0xFF
    await conn.send(bytes(damaged))
    assert await conn.silent()
    assert img.read(HOLDING, 100, 1) == [0]  # nothing written
    await conn.send(with_crc(bytes.fromhex("00 04 0000 0001")))  # broadcast
    assert await conn.silent()
    # and the link resynchronises on the next good frame
    await conn.send(with_crc(bytes.fromhex("01 03 0066 0001")))
    assert await conn.recv(7) == with_crc(bytes.fromhex("01 03 02 0007"))
