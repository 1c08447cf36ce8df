"""The generic register-map driver on pymodbus: Modbus TCP, RTU over serial and RTU over TCP gateways.

One `ModbusDriver` per device (endpoint + register map). Devices behind one gateway (same host, port and
transport) or on one serial line share one connection and one lock from a `ConnectionPool`, so requests
to them never overlap: the Ingeteam accepts very few TCP connections and answers stale frames to parallel
requests, and an RS-485 bus carries one frame at a time.

Behaviour on faults, the same for every device:
- a request that gets no answer within `endpoint.timeout_s` raises DeviceUnavailable, and its connection
  is closed (a late answer could otherwise be taken for the answer to the next request) and reopened by
  the next request;
- after a DeviceUnavailable the device is left alone for a backoff delay that doubles on each failure
  (`backoff_initial_s` .. `backoff_max_s`); a call during the delay raises DeviceUnavailable at once
  without touching the network, so no caller can busy-loop on a dead device;
- a Modbus exception response raises DeviceRejected (gateway exceptions 0x0A / 0x0B, "target device did
  not respond", raise DeviceUnavailable); a write that does not read back raises DeviceRejected;
- the fault is logged once when it starts and once on recovery, not on every poll.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import weakref
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any

import structlog
from pymodbus import FramerType, ModbusException
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.client.base import ModbusBaseClient
from pymodbus.exceptions import ConnectionException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from config.schema import DeviceEndpoint
from drivers.codec import decode, decode_scale_factor, encode
from drivers.errors import DeviceMisconfigured, DeviceRejected, DeviceUnavailable, DriverError, InvalidValue
from drivers.registermap import SUNSPEC_END_ID, ReadBlock, Register, RegisterMap, load_register_map

__all__ = [
    "DEFAULT_SETPOINT_KEEPALIVE_S",
    "Backoff",
    "ConnectionPool",
    "ModbusConnection",
    "ModbusDriver",
    "connection_key",
    "default_pool",
]

log = structlog.get_logger("drivers.modbus")

ConnectionKey = tuple[str, str, int]
_GATEWAY_UNAVAILABLE = {0x0A, 0x0B}  # gateway path unavailable / target device failed to respond
_EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    8: "memory parity error",
    0x0A: "gateway path unavailable",
    0x0B: "gateway target device failed to respond",
}
_SUNSPEC_BASES = (40000, 0, 50000)
DEFAULT_SETPOINT_KEEPALIVE_S = 4.0  # the config's Daemon.setpoint_keepalive_s default
_SUNSPEC_MARKER_WORDS = [0x5375, 0x6E53]


class Backoff:
    """Exponential backoff: after a failure, the next attempt waits `initial_s`, doubling up to `max_s`."""

    def __init__(self, initial_s: float, max_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if initial_s <= 0 or max_s < initial_s:
            raise ValueError("backoff needs 0 < initial_s <= max_s")
        self.initial_s, self.max_s, self._clock = initial_s, max_s, clock
        self.delay_s = 0.0
        self._next_at = 0.0
        self.failures = 0

    @property
    def failing(self) -> bool:
        return self.failures > 0

    def remaining_s(self) -> float:
        """Seconds until the next attempt is allowed (0 when allowed now)."""
        return max(0.0, self._next_at - self._clock()) if self.failing else 0.0

    def failed(self) -> None:
        self.failures += 1
        self.delay_s = self.initial_s if self.failures == 1 else min(2 * self.delay_s, self.max_s)
        self._next_at = self._clock() + self.delay_s

    def reset(self) -> None:
        self.failures, self.delay_s, self._next_at = 0, 0.0, 0.0


def connection_key(endpoint: DeviceEndpoint) -> ConnectionKey:
    """Endpoints with the same key share one connection: a gateway's host/port, or a serial line."""
    if endpoint.transport == "rtu":
        return ("rtu", endpoint.serial_port or "", 0)
    return (endpoint.transport, endpoint.host, endpoint.port)


class ModbusConnection:
    """One pymodbus client and the lock that serialises every request on it."""

    def __init__(self, key: ConnectionKey, endpoint: DeviceEndpoint) -> None:
        self.key = key
        self._endpoint = endpoint  # the first user's settings (baud rate, parity, stop bits) apply
        self.lock = asyncio.Lock()
        self.users = 0
        self._client: ModbusBaseClient | None = None

    def __str__(self) -> str:
        transport, where, port = self.key
        return f"{transport}:{where}" if transport == "rtu" else f"{transport}://{where}:{port}"

    def _make_client(self, timeout_s: float) -> ModbusBaseClient:
        ep = self._endpoint
        # Our own asyncio timeout (timeout_s) fires first, so pymodbus' slightly longer one never does;
        # reconnection is ours (reconnect_delay=0: no background reconnect task in pymodbus).
        common: dict[str, Any] = {
            "timeout": timeout_s + 0.25,
            "retries": 0,
            "reconnect_delay": 0,
            "name": str(self),
        }
        if ep.transport == "rtu":
            try:
                return AsyncModbusSerialClient(
                    self.key[1],
                    framer=FramerType.RTU,
                    baudrate=ep.baudrate,
                    parity=ep.parity,
                    stopbits=ep.stopbits,
                    **common,
                )
            except RuntimeError as exc:  # pymodbus raises this when pyserial is not installed
                raise DeviceMisconfigured(f"{self}: serial transport unavailable: {exc}") from exc
        framer = FramerType.SOCKET if ep.transport == "tcp" else FramerType.RTU
        return AsyncModbusTcpClient(self.key[1], port=self.key[2], framer=framer, **common)

    @property
    def connected(self) -> bool:
        return self._client is not None and self._client.connected

    async def connect(self, timeout_s: float, device: str = "") -> ModbusBaseClient:
        """The connected client; connects first if needed. Call with the lock held."""
        if self._client is None:
            self._client = self._make_client(timeout_s)
        if not self._client.connected:
            try:
                async with asyncio.timeout(timeout_s):
                    ok = await self._client.connect()
            except TimeoutError:
                ok = False
            if not ok:
                self._client.close()
                raise DeviceUnavailable(f"cannot connect to {self}", device=device)
        return self._client

    def drop(self) -> None:
        """Close the link; the next request reconnects."""
        if self._client is not None:
            self._client.close()

    def close(self) -> None:
        self.drop()
        self._client = None


class ConnectionPool:
    """Connections keyed by host/port/transport (or serial line), shared by the devices behind them."""

    def __init__(self) -> None:
        self._connections: dict[ConnectionKey, ModbusConnection] = {}

    def __len__(self) -> int:
        return len(self._connections)

    def acquire(self, endpoint: DeviceEndpoint) -> ModbusConnection:
        key = connection_key(endpoint)
        conn = self._connections.get(key)
        if conn is None:
            conn = self._connections[key] = ModbusConnection(key, endpoint)
        conn.users += 1
        return conn

    def release(self, conn: ModbusConnection) -> None:
        conn.users -= 1
        if conn.users <= 0 and self._connections.get(conn.key) is conn:
            del self._connections[conn.key]
            conn.close()

    def close(self) -> None:
        for conn in self._connections.values():
            conn.close()
        self._connections.clear()


_default_pools: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, ConnectionPool] = (
    weakref.WeakKeyDictionary()
)


def default_pool() -> ConnectionPool:
    """The pool shared by every driver of the running event loop that was not given one."""
    loop = asyncio.get_running_loop()
    pool = _default_pools.get(loop)
    if pool is None:
        pool = _default_pools[loop] = ConnectionPool()
    return pool


@dataclass(frozen=True, slots=True)
class _Written:
    words: list[int]
    scale_factor: int | None
    t_monotonic_s: float


class ModbusDriver:
    """Read and write a device's registers by name, through its register map.

    `read(names)` fetches the registers (and their scale factors) in as few requests as the map allows
    and returns engineering values, None for a value the device sent as garbage or out of bounds.
    `write(name, value)` writes and reads back. `write_setpoint(name, value)` writes only when the encoded
    value changed or `setpoint_keepalive_s` passed since the last write, sparing flash-backed registers
    while refreshing the device before its revert timeout.

    SunSpec maps: on first use the driver finds the "SunS" marker, walks the device's model chain and
    moves the map's registers to where the device has them (`.register_map` shows the result).
    """

    def __init__(
        self,
        endpoint: DeviceEndpoint,
        register_map: RegisterMap | None = None,
        *,
        pool: ConnectionPool | None = None,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        setpoint_keepalive_s: float = DEFAULT_SETPOINT_KEEPALIVE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.endpoint = endpoint
        self._base_map = register_map if register_map is not None else load_register_map(endpoint.map)
        self._map: RegisterMap | None = None if self._base_map.sunspec is not None else self._base_map
        where = endpoint.serial_port if endpoint.transport == "rtu" else f"{endpoint.host}:{endpoint.port}"
        self.name = f"{self._base_map.device}@{where}/{endpoint.device_id}"
        self.setpoint_keepalive_s = setpoint_keepalive_s
        self._clock = clock
        self._pool = pool
        self._pool_used: ConnectionPool | None = None
        self._conn: ModbusConnection | None = None
        self._backoff = Backoff(backoff_initial_s, backoff_max_s, clock)
        self._last_error: DriverError | None = None
        self._fault_since: float | None = None
        self._gap_max = self._base_map.read_gap_max
        self._written: dict[str, _Written] = {}
        self._invalid: dict[str, InvalidValue] = {}
        self.requests = 0  # Modbus requests sent (for tests and metrics)

    def __repr__(self) -> str:
        return f"ModbusDriver({self.name})"

    @property
    def register_map(self) -> RegisterMap:
        """The map in use: for SunSpec, relocated to the device's model chain once it was read."""
        return self._map if self._map is not None else self._base_map

    @property
    def available(self) -> bool:
        """False while in reconnect backoff after a failure."""
        return not self._backoff.failing

    @property
    def invalid(self) -> dict[str, str]:
        """Registers whose last read was garbage or out of bounds -> why (the codec's message)."""
        return {name: exc.message for name, exc in self._invalid.items()}

    # -- public API ------------------------------------------------------------------------------------

    async def read(self, names: Iterable[str], *, required: Iterable[str] = ()) -> dict[str, float | None]:
        """Engineering values of the named registers; None where the device sent garbage.

        A register in `required` that reads as garbage (an error pattern, out of its bounds) raises
        InvalidValue instead, with the codec's message (which register, which pattern or bound).
        """
        must = list(dict.fromkeys(required))
        wanted = list(dict.fromkeys([*names, *must]))
        if self._map is not None:
            for name in wanted:
                self._map.get(name)  # DeviceMisconfigured before any I/O
        async with self._session() as client:
            rmap = await self._ready_map(client)
            words = await self._read_words(client, rmap, wanted)
        values = self._decode(rmap, wanted, words)
        for name in must:
            if values[name] is None:
                exc = self._invalid[name]
                raise InvalidValue(exc.message, device=self.name) from exc
        return values

    async def write(self, name: str, value: float) -> None:
        """Write `value` to a writable register and read it back (DeviceRejected if it does not stick)."""
        if self._map is not None:
            self._writable(self._map, name)  # DeviceMisconfigured before any I/O
        async with self._session() as client:
            rmap = await self._ready_map(client)
            reg = self._writable(rmap, name)
            sf = await self._scale_factor(client, rmap, reg)
            words = encode(value, reg, sf)
            await self._write_words(client, reg, words)
        self._written[name] = _Written(words, sf, self._clock())

    async def write_setpoint(self, name: str, value: float) -> bool:
        """Write `value` unless it equals the last value written less than the keep-alive interval ago.

        Returns True when the value went on the wire.
        """
        last = self._written.get(name)
        if last is not None and self._clock() - last.t_monotonic_s < self.setpoint_keepalive_s:
            reg = self._writable(self.register_map, name)
            if encode(value, reg, last.scale_factor) == last.words:
                return False
        try:
            await self.write(name, value)
        except BaseException:
            self._written.pop(name, None)
            raise
        return True

    async def ready_map(self) -> RegisterMap:
        """The map in use, after SunSpec discovery (one-off I/O on a SunSpec device, none otherwise)."""
        if self._map is None:
            async with self._session() as client:
                await self._ready_map(client)
        return self.register_map

    def forget_setpoints(self) -> None:
        """Make the next write_setpoint go on the wire whatever its value."""
        self._written.clear()

    def retry_now(self) -> None:
        """Let the next request try the device at once, whatever the reconnect backoff says (the
        shutdown setpoint: a stop must not wait out a backoff that outlasts its own deadline)."""
        self._backoff.reset()

    async def read_raw(self, table: str, address: int, count: int) -> list[int]:
        """Raw register words (diagnostics; no decoding)."""
        async with self._session() as client:
            return await self._read_range(client, table, address, count)

    async def close(self) -> None:
        """Release the connection (closed when no other device uses it)."""
        if self._conn is not None and self._pool_used is not None:
            self._pool_used.release(self._conn)
        self._conn = None

    async def __aenter__(self) -> ModbusDriver:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    # -- session: backoff, lock, connection, error translation ------------------------------------------

    def _connection(self) -> ModbusConnection:
        if self._conn is None:
            self._pool_used = self._pool if self._pool is not None else default_pool()
            self._conn = self._pool_used.acquire(self.endpoint)
        return self._conn

    @contextlib.asynccontextmanager
    async def _session(self) -> AsyncIterator[ModbusBaseClient]:
        if self._backoff.failing and (wait := self._backoff.remaining_s()) > 0:
            raise DeviceUnavailable(
                f"in reconnect backoff for {wait:.2f} s more", device=self.name
            ) from self._last_error
        conn = self._connection()
        async with conn.lock:
            try:
                client = await conn.connect(self.endpoint.timeout_s, self.name)
                yield client
            except DeviceUnavailable as exc:
                conn.drop()  # never reuse a link that timed out: a late answer would be misattributed
                self._unavailable(exc)
                raise
            except DeviceRejected as exc:
                self._fault(exc)
                raise
            except asyncio.CancelledError:
                conn.drop()  # cancelled mid-request: same reason as a timeout
                raise
        self._succeeded()

    def _fault(self, exc: DriverError) -> None:
        # once when a fault starts, and again only when it turns into another kind (rejected -> silent)
        if self._fault_since is None or type(self._last_error) is not type(exc):
            if self._fault_since is None:
                self._fault_since = self._clock()
            log.warning("device fault", device=self.name, error=exc.message, kind=type(exc).__name__)
        self._last_error = exc

    def _unavailable(self, exc: DeviceUnavailable) -> None:
        self._fault(exc)
        self._backoff.failed()
        self._written.clear()  # the device may have reverted its setpoint meanwhile: rewrite it

    def _succeeded(self) -> None:
        if self._fault_since is not None:
            log.info(
                "device recovered", device=self.name, after_s=round(self._clock() - self._fault_since, 3)
            )
        self._fault_since = None
        self._last_error = None
        self._backoff.reset()

    async def _request(
        self, what: str, call: Callable[..., Awaitable[ModbusPDU]], *args: Any, **kw: Any
    ) -> ModbusPDU:
        self.requests += 1
        timeout_s = self.endpoint.timeout_s
        try:
            async with asyncio.timeout(timeout_s):
                resp = await call(*args, device_id=self.endpoint.device_id, **kw)
        except TimeoutError as exc:
            raise DeviceUnavailable(f"{what}: no response within {timeout_s:g} s", device=self.name) from exc
        except ConnectionException as exc:
            raise DeviceUnavailable(f"{what}: connection lost", device=self.name) from exc
        except ModbusIOException as exc:
            raise DeviceUnavailable(f"{what}: no valid response ({exc})", device=self.name) from exc
        except (ModbusException, OSError) as exc:
            raise DeviceUnavailable(f"{what}: {exc}", device=self.name) from exc
        except Exception as exc:  # anything else from inside pymodbus: a broken frame, a state error
            raise DeviceUnavailable(f"{what}: {type(exc).__name__}: {exc}", device=self.name) from exc
        if resp.isError():
            code = int(getattr(resp, "exception_code", 0))
            text = f"{what}: Modbus exception {code:#04x} ({_EXCEPTION_NAMES.get(code, 'unknown')})"
            if code in _GATEWAY_UNAVAILABLE:
                raise DeviceUnavailable(text, device=self.name)
            raise DeviceRejected(text, device=self.name, exception_code=code)
        return resp

    # -- reads -----------------------------------------------------------------------------------------

    async def _read_range(self, client: ModbusBaseClient, table: str, address: int, count: int) -> list[int]:
        if table == "input":
            call = client.read_input_registers
        elif table == "holding":
            call = client.read_holding_registers
        else:
            raise DeviceMisconfigured(f"unknown register table {table!r}", device=self.name)
        what = f"read {table} {address}+{count}"
        resp = await self._request(what, call, address, count=count)
        words = list(resp.registers)
        if len(words) != count:
            raise DeviceRejected(f"{what}: answered {len(words)} registers", device=self.name)
        return words

    async def _read_words(
        self, client: ModbusBaseClient, rmap: RegisterMap, names: list[str]
    ) -> dict[str, list[int]]:
        blocks = rmap.blocks(names, gap_max=self._gap_max)
        out: dict[str, list[int]] = {}
        for block in blocks:
            try:
                words = await self._read_range(client, block.table, block.address, block.count)
            except DeviceRejected as exc:
                if exc.exception_code == 2 and block.has_holes and self._gap_max > 0:
                    # the device refuses to read across unmapped registers: stop spanning holes, for good
                    log.warning("device refuses reads across unmapped registers", device=self.name)
                    self._gap_max = 0
                    return await self._read_words(client, rmap, names)
                raise
            out.update(self._split(block, words))
        return out

    @staticmethod
    def _split(block: ReadBlock, words: list[int]) -> dict[str, list[int]]:
        return {reg.name: block.words_of(words, reg) for reg in block.registers}

    def _decode(
        self, rmap: RegisterMap, names: list[str], words: dict[str, list[int]]
    ) -> dict[str, float | None]:
        values: dict[str, float | None] = {}
        for name in names:
            reg = rmap.get(name)
            try:
                sf = None
                if reg.scale_register is not None:
                    sf = decode_scale_factor(words[reg.scale_register], rmap.get(reg.scale_register))
                values[name] = decode(words[name], reg, sf)
            except InvalidValue as exc:
                values[name] = None
                if name not in self._invalid:
                    log.warning("invalid value", device=self.name, register=name, error=exc.message)
                self._invalid[name] = exc
            else:
                if self._invalid.pop(name, None) is not None:
                    log.info("value valid again", device=self.name, register=name)
        return values

    async def _scale_factor(self, client: ModbusBaseClient, rmap: RegisterMap, reg: Register) -> int | None:
        if reg.scale_register is None:
            return None
        sf_reg = rmap.get(reg.scale_register)
        words = await self._read_range(client, sf_reg.table, sf_reg.address, sf_reg.count)
        return decode_scale_factor(words, sf_reg)

    # -- writes ----------------------------------------------------------------------------------------

    def _writable(self, rmap: RegisterMap, name: str) -> Register:
        reg = rmap.get(name)
        if not reg.writable:
            raise DeviceMisconfigured(f"register {name!r} is read-only (access r)", device=self.name)
        return reg

    async def _write_words(self, client: ModbusBaseClient, reg: Register, words: list[int]) -> None:
        what = f"write holding {reg.address} ({reg.name})"
        if reg.count == 1:
            await self._request(what, client.write_register, reg.address, words[0])
        else:
            await self._request(what, client.write_registers, reg.address, words)
        back = await self._read_range(client, "holding", reg.address, reg.count)
        if back != words:
            raise DeviceRejected(
                f"{reg.name}: wrote {[hex(w) for w in words]} but it reads back {[hex(w) for w in back]}",
                device=self.name,
            )

    # -- SunSpec ---------------------------------------------------------------------------------------

    async def _ready_map(self, client: ModbusBaseClient) -> RegisterMap:
        if self._map is None:
            self._map = await self._discover(client)
        return self._map

    async def _discover(self, client: ModbusBaseClient) -> RegisterMap:
        layout = self._base_map.sunspec
        assert layout is not None
        for base in dict.fromkeys((layout.base, *_SUNSPEC_BASES)):
            try:
                if await self._read_range(client, "holding", base, 2) == _SUNSPEC_MARKER_WORDS:
                    break
            except DeviceRejected:
                continue
        else:
            raise DeviceMisconfigured("no SunSpec marker 'SunS' at 40000, 0 or 50000", device=self.name)
        found: dict[int, tuple[int, int]] = {}
        address = base + 2
        while address + 2 <= 65536 and len(found) < 256:
            model_id, length = await self._read_range(client, "holding", address, 2)
            if model_id == SUNSPEC_END_ID or (model_id == 0 and length == 0):
                break
            found.setdefault(model_id, (address, length))
            address += 2 + length
        rmap = self._base_map.relocated(found, base)
        log.info("sunspec models found", device=self.name, base=base, models=sorted(found))
        return rmap
