"""The generic Modbus driver and the role adapters against a real pymodbus server on 127.0.0.1.

The test server serves the register images of each map through pymodbus' current server API (SimDevice /
SimData), over a real TCP socket on a free port, with switches for the faults the driver must handle.
No mocks: every request crosses the loopback interface.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable
from pathlib import Path
from typing import Any

import pytest
from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice
from structlog.testing import capture_logs

from config.schema import DeviceEndpoint
from drivers.codec import decode, decode_scale_factor, encode, garbage_words, pack
from drivers.devices import RegisterInverter, SunSpecInverter, make_inverter, make_meter
from drivers.errors import DeviceMisconfigured, DeviceRejected, DeviceUnavailable, InvalidValue
from drivers.modbus import Backoff, ConnectionPool, ModbusDriver
from drivers.protocols import BatteryInverter, PowerMeter
from drivers.registermap import Register, RegisterMap, load_register_map, map_names
from tests.ports import refused_port

FAST: dict[str, Any] = {"backoff_initial_s": 0.05, "backoff_max_s": 0.2}


# -- the test server -----------------------------------------------------------------------------------


class Activity:
    """Counts requests and how many are in flight at once, across the devices of a server."""

    def __init__(self) -> None:
        self.requests = 0
        self.in_flight = 0
        self.max_in_flight = 0


class FakeDevice:
    """One device id: register images built from a map, served by a SimDevice, with fault switches."""

    def __init__(
        self,
        rmap: RegisterMap,
        device_id: int = 1,
        *,
        fill_holes: bool = True,
        activity: Activity | None = None,
        extra_holding: dict[int, int] | None = None,
    ) -> None:
        self.rmap, self.id, self.fill_holes = rmap, device_id, fill_holes
        self.activity = activity or Activity()
        self.images: dict[str, dict[int, int]] = {"input": {}, "holding": dict(extra_holding or {})}
        self.delay_s = 0.0
        self.exception: ExcCodes | None = None
        self.stuck_writes = False  # writes are acknowledged but do not change the value
        self.writes: list[tuple[int, list[int]]] = []
        for i, reg in enumerate(rmap.registers):
            self.set_words(reg.name, sample_words(rmap, reg, i))

    # images
    def set_words(self, name: str, words: list[int]) -> None:
        reg = self.rmap.get(name)
        for k, w in enumerate(words):
            self.images[reg.table][reg.address + k] = w

    def words(self, name: str) -> list[int]:
        reg = self.rmap.get(name)
        return [self.images[reg.table].get(reg.address + k, 0) for k in range(reg.count)]

    def set(self, name: str, value: float) -> None:
        reg = self.rmap.get(name)
        self.set_words(name, encode(value, reg, self.sf(reg)))

    def sf(self, reg: Register) -> int | None:
        if reg.scale_register is None:
            return None
        return decode_scale_factor(self.words(reg.scale_register), self.rmap.get(reg.scale_register))

    def value(self, name: str) -> float:
        reg = self.rmap.get(name)
        return decode(self.words(name), reg, self.sf(reg))

    # pymodbus
    def simdevice(self) -> SimDevice:
        blocks: dict[str, list[SimData]] = {}
        for table, image in self.images.items():
            if not image:  # a table the map does not use: one register, so the server has the block
                blocks[table] = [SimData(0, values=[0], datatype=DataType.REGISTERS)]
            elif self.fill_holes:
                lo, hi = min(image), max(image)
                blocks[table] = [SimData(lo, values=[image.get(a, 0) for a in range(lo, hi + 1)],
                                         datatype=DataType.REGISTERS)]  # fmt: skip
            else:
                blocks[table] = [
                    SimData(a, values=[w], datatype=DataType.REGISTERS) for a, w in sorted(image.items())
                ]
        bits = [SimData(0, values=False, datatype=DataType.BITS)]
        return SimDevice(
            id=self.id, simdata=(bits, list(bits), blocks["holding"], blocks["input"]), action=self._action
        )

    async def _action(
        self, fc: int, start: int, address: int, count: int, registers: list[int], values: Any
    ) -> ExcCodes | None:
        act = self.activity
        act.requests += 1
        act.in_flight += 1
        act.max_in_flight = max(act.max_in_flight, act.in_flight)
        try:
            await asyncio.sleep(self.delay_s if self.delay_s else 0.001)  # hold the request a moment
            if self.exception is not None:
                return self.exception
            image = self.images["input" if fc == 4 else "holding"]
            if values is not None:  # a write
                if self.stuck_writes:
                    values[:] = [image.get(address + k, 0) for k in range(len(values))]
                self.writes.append((address, list(values)))
                for k, w in enumerate(values):
                    image[address + k] = int(w)
            for k in range(count):
                registers[address - start + k] = image.get(address + k, 0)
            return None
        finally:
            act.in_flight -= 1


def sample_words(rmap: RegisterMap, reg: Register, i: int) -> list[int]:
    """Distinct, valid words for every register: what 'every register round-trips' is checked with."""
    if reg.constant is not None:
        return encode(reg.constant, reg)
    if any(r.scale_register == reg.name for r in rmap.registers):
        return pack(-1 if i % 2 else -2, reg)
    sf = -1 if reg.scale_register is not None else None
    fake_sf = {reg.scale_register: sf} if sf is not None else {}
    del fake_sf
    candidates: list[int | float] = [(i * 13) % 200 + 1, -((i * 7) % 90 + 1), 0]
    for raw in candidates:
        try:
            words = pack(raw if reg.type != "float32" else raw + 0.5, reg)
            decode(words, reg, _sf_of(rmap, reg, i))
            return words
        except InvalidValue:
            continue
    assert reg.min is not None and reg.max is not None
    return encode((reg.min + reg.max) / 2, reg, _sf_of(rmap, reg, i))


def _sf_of(rmap: RegisterMap, reg: Register, i: int) -> int | None:
    if reg.scale_register is None:
        return None
    idx = rmap.names.index(reg.scale_register)
    return -1 if idx % 2 else -2


class Server:
    """A pymodbus TCP server on 127.0.0.1 serving FakeDevices; can be stopped and restarted.

    The first start binds port 0 (the kernel picks a free port: none is picked here and bound later);
    a restart binds the port the first start got.
    """

    def __init__(self, devices: list[FakeDevice], *, framer: FramerType = FramerType.SOCKET) -> None:
        self.devices, self.framer = devices, framer
        self.port = 0  # the bound port once started
        self._server: ModbusTcpServer | None = None

    async def start(self) -> None:
        self._server = ModbusTcpServer(
            [d.simdevice() for d in self.devices], framer=self.framer, address=("127.0.0.1", self.port)
        )
        await self._server.serve_forever(background=True)
        listening = self._server.transport  # an asyncio.Server once serving
        assert isinstance(listening, asyncio.Server) and listening.sockets, "the test server is not serving"
        self.port = int(listening.sockets[0].getsockname()[1])

    async def stop(self) -> None:
        if self._server is not None:
            listening = self._server.transport
            await self._server.shutdown()
            self._server = None
            if isinstance(listening, asyncio.Server):
                await listening.wait_closed()  # the port is free for a restart

    def endpoint(self, map_name: str, device_id: int = 1, **kw: Any) -> DeviceEndpoint:
        return DeviceEndpoint(map=map_name, host="127.0.0.1", port=self.port, device_id=device_id,
                              timeout_s=kw.pop("timeout_s", 0.3), **kw)  # fmt: skip


@contextlib.asynccontextmanager
async def serving(*devices: FakeDevice, framer: FramerType = FramerType.SOCKET) -> AsyncIterator[Server]:
    server = Server(list(devices), framer=framer)
    await server.start()
    try:
        yield server
    finally:
        await server.stop()


@pytest.fixture
def pool() -> ConnectionPool:
    return ConnectionPool()


@pytest.fixture(autouse=True)
async def no_tasks_left_behind() -> AsyncIterator[None]:
    """Fail a test that leaves asyncio tasks running (a reconnect loop, a forgotten request)."""
    yield
    me = asyncio.current_task()
    for _ in range(50):  # let closing transports and servers finish their last callbacks
        left = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        if not left:
            return
        await asyncio.sleep(0.01)
    pytest.fail(f"tasks left behind: {left}")


# -- reads ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", map_names())
async def test_every_register_round_trips(name: str, pool: ConnectionPool) -> None:
    rmap = load_register_map(name)
    device = FakeDevice(rmap)
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint(name), pool=pool, **FAST)
        got = await driver.read(rmap.names)
        assert got == {n: device.value(n) for n in rmap.names}
        assert all(v is not None for v in got.values())
        assert driver.requests == len(rmap.blocks()) + (6 if rmap.sunspec else 0)  # + marker and 5 headers
        await driver.close()


async def test_reads_take_as_few_requests_as_the_map_allows(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap)
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("circutor-cvm-1d"), pool=pool)
        await driver.read(rmap.names)
        assert device.activity.requests == 1  # 8 values, 36 registers, one request
        inverter = FakeDevice(load_register_map("ingeteam-sun-storage"))
    async with serving(inverter) as server:
        driver = ModbusDriver(server.endpoint("ingeteam-sun-storage"), pool=pool)
        await driver.read(["soc", "battery_power", "inverter_status", "available_charge_power"])
        assert inverter.activity.requests == 2  # input 15..36 and 90..91


async def test_holes_refused_by_the_device_fall_back_to_exact_blocks(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap, fill_holes=False)  # unmapped registers answer "illegal data address"
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("circutor-cvm-1d"), pool=pool)
        with capture_logs() as logs:
            assert await driver.read(rmap.names) == {n: device.value(n) for n in rmap.names}
            assert await driver.read(["active_power"]) == {"active_power": device.value("active_power")}
        assert [e["event"] for e in logs].count("device refuses reads across unmapped registers") == 1


async def test_garbage_and_out_of_range_values_read_as_none(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    device.set_words("soc", [0xFFFF])
    device.set_words("battery_power", garbage_words(rmap.get("battery_power")))  # 0x8000
    device.set_words("soh", [101])  # above max
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("ingeteam-sun-storage"), pool=pool)
        with capture_logs() as logs:
            for _ in range(3):
                got = await driver.read(["soc", "battery_power", "soh", "battery_voltage"])
                assert got["soc"] is None and got["battery_power"] is None and got["soh"] is None
                assert got["battery_voltage"] == device.value("battery_voltage")
            device.set("soc", 55)
            assert (await driver.read(["soc"]))["soc"] == 55
        events = [(e["event"], e.get("register")) for e in logs]
        assert events.count(("invalid value", "soc")) == 1  # logged once, not every poll
        assert events.count(("value valid again", "soc")) == 1


async def test_unknown_register_is_misconfigured(pool: ConnectionPool) -> None:
    with refused_port() as port:
        driver = ModbusDriver(DeviceEndpoint(map="circutor-cvm-1d", port=port), pool=pool)
        with pytest.raises(DeviceMisconfigured):
            await driver.read(["frequency"])
        with pytest.raises(DeviceMisconfigured):
            await driver.write("active_power", 1)  # read-only, refused before any I/O would matter


# -- writes --------------------------------------------------------------------------------------------


async def test_write_reads_back(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("ingeteam-sun-storage"), pool=pool)
        await driver.write("active_power_setpoint", -2500)
        assert device.value("active_power_setpoint") == -2500
        assert (await driver.read(["active_power_setpoint"]))["active_power_setpoint"] == -2500
        with pytest.raises(InvalidValue):
            await driver.write("active_power_setpoint", 9000)  # outside the map's bounds: nothing written
        assert device.value("active_power_setpoint") == -2500
        device.stuck_writes = True
        with pytest.raises(DeviceRejected, match="reads back"):
            await driver.write("active_power_setpoint", 1000)


async def test_32_bit_write_uses_one_request_and_reads_back(pool: ConnectionPool, tmp_path: Any) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(
        "device: m\nword_order: little\nregisters:\n"
        "  - {name: target, table: holding, address: 10, type: int32, scale: 0.1, access: rw}\n",
        encoding="utf-8",
    )
    rmap = load_register_map(path)
    device = FakeDevice(rmap)
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint(str(path)), rmap, pool=pool)
        await driver.write("target", -123456.7)
        assert device.writes[-1] == (10, encode(-123456.7, rmap.get("target")))
        assert device.value("target") == -123456.7


async def test_setpoint_written_on_change_and_keepalive(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    now = [1000.0]
    async with serving(device) as server:
        driver = ModbusDriver(
            server.endpoint("ingeteam-sun-storage"), pool=pool, setpoint_keepalive_s=4.0, clock=lambda: now[0]
        )
        assert await driver.write_setpoint("active_power_setpoint", 1500)
        assert len(device.writes) == 1
        now[0] += 1.0
        assert not await driver.write_setpoint("active_power_setpoint", 1500)
        assert not await driver.write_setpoint("active_power_setpoint", 1500.2)  # same raw value
        assert len(device.writes) == 1
        assert await driver.write_setpoint("active_power_setpoint", 1600)  # changed
        assert len(device.writes) == 2
        now[0] += 3.9
        assert not await driver.write_setpoint("active_power_setpoint", 1600)
        now[0] += 0.2  # 4.1 s since the last write: keep-alive
        assert await driver.write_setpoint("active_power_setpoint", 1600)
        assert [w for _, w in device.writes] == [[1500], [1600], [1600]]
        device.stuck_writes = True
        with pytest.raises(DeviceRejected):
            await driver.write_setpoint("active_power_setpoint", 0)
        device.stuck_writes = False
        assert await driver.write_setpoint("active_power_setpoint", 0)  # a failed write is retried


# -- faults --------------------------------------------------------------------------------------------


async def test_timeout_is_unavailable_then_backoff_then_recovery(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap)
    now = [0.0]  # the driver's clock: the backoff ends when the test says, not after a wall-clock wait
    async with serving(device) as server:
        driver = ModbusDriver(
            server.endpoint("circutor-cvm-1d", timeout_s=0.1), pool=pool, clock=lambda: now[0], **FAST
        )
        device.delay_s = 0.5
        with capture_logs() as logs:
            with pytest.raises(DeviceUnavailable, match="no response within") as info:
                await driver.read(["active_power"])
            assert isinstance(info.value.__cause__, TimeoutError)
            assert not driver.available
            sent = driver.requests
            for _ in range(20):  # in backoff: refused at once, nothing on the wire, no busy loop
                with pytest.raises(DeviceUnavailable, match="backoff"):
                    await driver.read(["active_power"])
            assert driver.requests == sent
            device.delay_s = 0.0
            now[0] += 1.0  # past the backoff (0.05 s)
            assert (await driver.read(["active_power"]))["active_power"] == device.value("active_power")
            assert driver.available
        events = [e["event"] for e in logs]
        assert events.count("device fault") == 1 and events.count("device recovered") == 1


async def test_modbus_exception_is_rejected(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    now = [0.0]  # the driver's clock, moved past the backoff by hand
    async with serving(device) as server:
        driver = ModbusDriver(
            server.endpoint("ingeteam-sun-storage"), pool=pool, clock=lambda: now[0], **FAST
        )
        device.exception = ExcCodes.DEVICE_FAILURE
        with capture_logs() as logs:
            for _ in range(3):
                with pytest.raises(DeviceRejected, match="device failure") as info:
                    await driver.read(["soc"])
                assert info.value.exception_code == 4
                assert driver.available  # the device answers: no backoff
            device.exception = ExcCodes.GATEWAY_NO_RESPONSE
            with pytest.raises(DeviceUnavailable, match="gateway"):
                await driver.read(["soc"])
            device.exception = None
            now[0] += 1.0  # past the backoff (0.05 s)
            assert (await driver.read(["soc"]))["soc"] == device.value("soc")
        assert [(e["event"], e.get("kind")) for e in logs] == [
            ("device fault", "DeviceRejected"),  # once, not on every poll
            ("device fault", "DeviceUnavailable"),  # the fault changed kind
            ("device recovered", None),
        ]


async def test_connection_refused_is_unavailable(pool: ConnectionPool) -> None:
    with refused_port() as port:
        driver = ModbusDriver(DeviceEndpoint(map="circutor-cvm-1d", port=port, timeout_s=0.2), pool=pool)
        with pytest.raises(DeviceUnavailable, match="cannot connect"):
            await driver.read(["active_power"])


async def test_server_restart_is_survived_by_reconnecting(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap)
    server = Server([device])
    await server.start()
    try:
        driver = ModbusDriver(server.endpoint("circutor-cvm-1d"), pool=pool, **FAST)
        assert (await driver.read(["active_power"]))["active_power"] is not None
        await server.stop()
        with capture_logs() as logs:
            for _ in range(5):
                with pytest.raises(DeviceUnavailable):
                    await driver.read(["active_power"])
                await asyncio.sleep(0.03)
            device.set("active_power", -1234)
            await server.start()
            deadline = time.monotonic() + 10.0  # a guard against a hang, not a speed target
            while True:
                try:
                    value = (await driver.read(["active_power"]))["active_power"]
                    break
                except DeviceUnavailable:
                    assert time.monotonic() < deadline
                    await asyncio.sleep(0.02)
            assert value == -1234
        events = [e["event"] for e in logs]
        assert events.count("device fault") == 1 and events.count("device recovered") == 1
        await driver.close()
    finally:
        await server.stop()


async def test_concurrent_callers_are_serialised(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    device.delay_s = 0.005
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("ingeteam-sun-storage"), pool=pool)
        other = ModbusDriver(server.endpoint("ingeteam-sun-storage"), pool=pool)  # same device, same link
        jobs: list[Awaitable[object]] = [driver.read(["soc", "battery_power"]) for _ in range(10)]
        jobs += [other.write_setpoint("active_power_setpoint", 100 * k) for k in range(5)]
        results = await asyncio.gather(*jobs)
        assert all(r == {"soc": device.value("soc"), "battery_power": device.value("battery_power")}
                   for r in results[:10])  # fmt: skip
        assert device.activity.max_in_flight == 1
        assert len(pool) == 1


async def test_gateway_devices_share_one_connection_and_lock(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    activity = Activity()
    pv, grid = FakeDevice(rmap, 1, activity=activity), FakeDevice(rmap, 2, activity=activity)
    pv.set("active_power", -3000)
    grid.set("active_power", 1200)
    async with serving(pv, grid) as server:
        pv_meter = make_meter(server.endpoint("circutor-cvm-1d", 1, invert_power=True), pool=pool)
        grid_meter = make_meter(server.endpoint("circutor-cvm-1d", 2), pool=pool)
        readings = await asyncio.gather(*(m.read_power() for m in [pv_meter, grid_meter] * 5))
        assert [r.power_w for r in readings[:2]] == [3000, 1200]
        assert activity.max_in_flight == 1
        assert len(pool) == 1
        await pv_meter.close()
        assert len(pool) == 1
        await grid_meter.close()
        assert len(pool) == 0


async def test_rtu_framing_over_tcp(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap, 7)
    async with serving(device, framer=FramerType.RTU) as server:
        driver = ModbusDriver(server.endpoint("circutor-cvm-1d", 7, transport="rtu-over-tcp"), pool=pool)
        assert await driver.read(rmap.names) == {n: device.value(n) for n in rmap.names}


async def test_serial_transport_without_pyserial_is_misconfigured(pool: ConnectionPool) -> None:
    pytest.importorskip("pymodbus")
    try:
        import serial  # type: ignore[import-untyped]  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pyserial is installed")
    driver = ModbusDriver(
        DeviceEndpoint(map="circutor-cvm-1d", transport="rtu", serial_port="/dev/null"), pool=pool
    )
    with pytest.raises(DeviceMisconfigured, match="serial"):
        await driver.read(["active_power"])


def test_backoff_doubles_up_to_the_maximum() -> None:
    now = [0.0]
    b = Backoff(0.5, 4.0, clock=lambda: now[0])
    delays = []
    for _ in range(6):
        b.failed()
        delays.append(b.delay_s)
    assert delays == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert b.remaining_s() == 4.0
    now[0] += 4.0
    assert b.remaining_s() == 0.0
    b.reset()
    assert not b.failing


# -- role adapters -------------------------------------------------------------------------------------


async def test_circutor_meter(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap)
    device.set("active_power", -2750)
    device.set("active_energy", 1_000)
    device.set("generated_active_energy", 5_000_000)
    async with serving(device) as server:
        meter = make_meter(server.endpoint("circutor-cvm-1d"), pool=pool)
        assert isinstance(meter, PowerMeter)
        t0 = time.monotonic()
        r = await meter.read_power()
        assert (r.power_w, r.energy_import_wh, r.energy_export_wh) == (-2750, 1000, 5_000_000)
        assert t0 <= r.t_monotonic_s <= time.monotonic() and r.t_utc.tzinfo is not None
        pv = make_meter(server.endpoint("circutor-cvm-1d", invert_power=True), pool=pool)
        r = await pv.read_power()
        assert (r.power_w, r.energy_import_wh, r.energy_export_wh) == (2750, 5_000_000, 1000)
        device.set_words("active_power", garbage_words(rmap.get("active_power")))
        with pytest.raises(InvalidValue, match="active_power: the device sent its error pattern 0x80000000"):
            await meter.read_power()
        device.set("active_power", 500)
        device.set_words("active_energy", [0xFFFF, 0xFFFF])  # -1 Wh: below the counter's minimum 0
        r = await meter.read_power()  # a broken counter does not cost the power reading
        assert (r.power_w, r.energy_import_wh) == (500, None)


async def test_ingeteam_inverter(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    for name, value in {
        "soc": 43,
        "battery_power": -1800,
        "inverter_status": 3,
        "available_charge_power": 4200,
        "available_discharge_power": 5000,
    }.items():
        device.set(name, value)  # fmt: skip
    async with serving(device) as server:
        inv = make_inverter(server.endpoint("ingeteam-sun-storage"), pool=pool)
        assert isinstance(inv, RegisterInverter) and isinstance(inv, BatteryInverter)
        s = await inv.read_state()
        assert (s.soc, s.power_w, s.status, s.available_charge_w, s.available_discharge_w) == (
            0.43, -1800, 3, 4200, 5000
        )  # fmt: skip
        await inv.command_power(-2700)
        assert device.value("active_power_setpoint") == -2700
        assert (await inv.read_state()).setpoint_w == -2700, "the setpoint held, read back each reading"
        details = await inv.read_details()
        assert set(details) == {"battery_voltage", "battery_temperature", "soh", "battery_status"}
        flipped = make_inverter(server.endpoint("ingeteam-sun-storage", invert_power=True), pool=pool)
        assert (await flipped.read_state()).power_w == 1800
        await flipped.command_power(1000)
        assert device.value("active_power_setpoint") == -1000


def _sunspec_device(rmap: RegisterMap, **kw: Any) -> FakeDevice:
    device = FakeDevice(rmap, **kw)
    for name, value in {
        "meter_active_power_sf": 0,
        "storage_max_charge_power_sf": 0,
        "storage_rate_sf": -1,
        "battery_soc_sf": -1,
        "battery_power_sf": 0,
    }.items():
        device.set_words(name, pack(value, rmap.get(name)))  # fmt: skip
    device.set("meter_active_power", 1500)
    device.set("storage_max_charge_power", 5000)
    device.set("battery_soc", 61.5)
    device.set("battery_power", 2000)
    device.set("battery_state", 3)
    return device


async def test_sunspec_meter_and_storage(pool: ConnectionPool) -> None:
    rmap = load_register_map("sunspec")
    device = _sunspec_device(rmap)
    async with serving(device) as server:
        meter = make_meter(server.endpoint("sunspec"), pool=pool)
        r = await meter.read_power()
        assert r.power_w == 1500 and r.energy_import_wh == device.value("meter_energy_imported")
        inv = make_inverter(server.endpoint("sunspec"), pool=pool, revert_s=10)
        assert isinstance(inv, SunSpecInverter)
        s = await inv.read_state()
        assert (s.soc, s.power_w, s.status, s.available_charge_w) == (0.615, 2000, 3, None)
        await inv.command_power(2500)  # discharge 2.5 kW of WChaMax 5 kW
        assert device.value("storage_discharge_rate") == 50
        assert device.value("storage_charge_rate") == -50
        assert device.value("storage_control_mode") == 3
        assert device.value("storage_rate_revert_s") == 10
        await inv.command_power(-9000)  # charge beyond WChaMax: capped at 100 %
        assert device.value("storage_charge_rate") == 100
        writes = len(device.writes)
        for bad in (float("nan"), float("inf")):
            with pytest.raises(InvalidValue, match="cannot command"):
                await inv.command_power(bad)
        assert len(device.writes) == writes


async def test_sunspec_chain_is_discovered_on_the_device(pool: ConnectionPool) -> None:
    base = load_register_map("sunspec")
    # a device at base 0 with an inverter model 103 between models 1 and 203, and no model 802
    found = {1: (2, 66), 203: (2 + 68 + 52, 105), 124: (2 + 68 + 52 + 107, 24)}
    layout = base.relocated(found, base=0)
    device = _sunspec_device(layout) if False else FakeDevice(layout, extra_holding={70: 103, 71: 50})
    for name, value in {"meter_active_power_sf": 0, "storage_charge_state_sf": 0}.items():
        device.set_words(name, pack(value, layout.get(name)))
    device.set("meter_active_power", -700)
    device.set("storage_charge_state", 35)
    device.set("storage_charge_status", 4)
    end = found[124][0] + 2 + 24
    device.images["holding"][end] = 0xFFFF
    device.images["holding"][end + 1] = 0
    async with serving(device) as server:
        meter = make_meter(server.endpoint("sunspec"), pool=pool)
        assert (await meter.read_power()).power_w == -700
        inv = make_inverter(server.endpoint("sunspec"), pool=pool)
        s = await inv.read_state()
        assert (s.soc, s.power_w, s.status) == (0.35, None, 4)  # SOC from model 124 when 802 is missing
        driver = inv.driver
        assert driver.register_map.get("meter_active_power").address == found[203][0] + 18
        assert "battery_soc" not in driver.register_map


async def test_sunspec_without_marker_is_misconfigured(pool: ConnectionPool) -> None:
    device = FakeDevice(load_register_map("circutor-cvm-1d"))
    device.images["holding"] = {0: 0, 1: 0}
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint("sunspec"), pool=pool)
        with pytest.raises(DeviceMisconfigured, match="SunS"):
            await driver.read(["meter_active_power"])


def test_make_for_a_map_without_roles(tmp_path: Any) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(
        "device: x\nregisters:\n  - {name: w, table: input, address: 0, type: int16}\n", encoding="utf-8"
    )
    with pytest.raises(DeviceMisconfigured, match="meter role"):
        make_meter(DeviceEndpoint(map=str(path)))
    with pytest.raises(DeviceMisconfigured, match="battery-inverter role"):
        make_inverter(DeviceEndpoint(map=str(path)))


# -- garbage at the capability boundary ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("register", "words", "message"),
    [
        ("soc", [0xFFFF], r"soc: the device sent its error pattern 0xffff"),
        ("soc", [150], r"soc: 150 % is above the plausible maximum 100"),
        ("battery_power", [0x8000], r"battery_power: the device sent its error pattern 0x8000"),
        ("battery_power", [0x7FFF], r"battery_power: the device sent its error pattern 0x7fff"),
        ("battery_power", [20000], r"battery_power: 20000 W is above the plausible maximum 10000"),
        ("battery_power", [(-20000) & 0xFFFF], r"battery_power: -20000 W is below the plausible minimum"),
    ],
)
async def test_inverter_garbage_is_invalid_value(
    register: str, words: list[int], message: str, pool: ConnectionPool
) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    device.set("soc", 50)
    device.set_words(register, words)
    async with serving(device) as server:
        inv = make_inverter(server.endpoint("ingeteam-sun-storage"), pool=pool)
        with capture_logs() as logs:
            for _ in range(3):
                with pytest.raises(InvalidValue, match=message) as info:
                    await inv.read_state()
                assert "ingeteam-sun-storage@127.0.0.1" in str(info.value)  # names the device
                assert isinstance(info.value.__cause__, InvalidValue)
        assert [e["event"] for e in logs].count("invalid value") == 1  # logged once, not every poll
        assert inv.driver.available  # the device answers: no backoff


async def test_inverter_secondary_garbage_reads_as_none(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    device.set("soc", 20)
    device.set_words("available_charge_power", [0xFFFF])
    device.set_words("inverter_status", [0xFFFF])
    async with serving(device) as server:
        s = await make_inverter(server.endpoint("ingeteam-sun-storage"), pool=pool).read_state()
        assert (s.soc, s.status, s.available_charge_w) == (0.2, None, None)
        assert s.available_discharge_w == device.value("available_discharge_power")


async def test_soc_outside_0_1_without_map_bounds_is_invalid(pool: ConnectionPool, tmp_path: Any) -> None:
    path = tmp_path / "inv.yaml"
    path.write_text(
        "device: inv\nregisters:\n"
        "  - {name: soc, table: input, address: 0, type: uint16, unit: '%'}\n"
        "  - {name: battery_power, table: input, address: 1, type: int16, unit: W}\n"
        "  - {name: active_power_setpoint, table: holding, address: 0, type: int16, unit: W, access: rw}\n",
        encoding="utf-8",
    )
    rmap = load_register_map(path)
    device = FakeDevice(rmap)
    device.set_words("soc", [250])
    async with serving(device) as server:
        inv = make_inverter(server.endpoint(str(path)), pool=pool)
        with pytest.raises(InvalidValue, match=r"soc: SOC 250 % is outside 0\.\.100 %"):
            await inv.read_state()
        device.set_words("soc", [100])
        assert (await inv.read_state()).soc == 1.0


async def test_sunspec_garbage_soc_is_invalid_value(pool: ConnectionPool) -> None:
    rmap = load_register_map("sunspec")
    device = _sunspec_device(rmap)
    device.set_words("battery_soc", [0xFFFF])
    device.set_words("storage_charge_state", [0xFFFF])
    async with serving(device) as server:
        inv = make_inverter(server.endpoint("sunspec"), pool=pool)
        with pytest.raises(
            InvalidValue, match="no valid SOC: battery_soc: the device sent its error pattern"
        ):
            await inv.read_state()
        device.set_words("storage_charge_state", pack(45, rmap.get("storage_charge_state")))
        device.set_words("storage_charge_state_sf", pack(0, rmap.get("storage_charge_state_sf")))
        assert (await inv.read_state()).soc == 0.45  # falls back to model 124's ChaState
        device.set_words("battery_power", [0x8000])
        with pytest.raises(InvalidValue, match="battery_power: the device sent its error pattern 0x8000"):
            await inv.read_state()


# -- the codec over the wire ---------------------------------------------------------------------------


async def test_every_type_and_order_over_the_wire(pool: ConnectionPool, tmp_path: Any) -> None:
    lines, address, expected = [], 0, {}
    for type_ in ("int16", "uint16", "int32", "uint32", "float32"):
        for word in ("big", "little"):
            for byte in ("big", "little"):
                name = f"{type_}_{word}_{byte}"
                value = {"int16": -1234, "uint16": 12345, "int32": -7654321, "uint32": 1_500_000_000,
                         "float32": -12.5}[type_]  # fmt: skip
                lines.append(f"  - {{name: {name}, table: holding, address: {address}, type: {type_}, "
                             f"word_order: {word}, byte_order: {byte}, access: rw, scale: 0.5}}\n")  # fmt: skip
                expected[name] = value
                address += 1 if type_.endswith("16") else 2
    path = tmp_path / "all.yaml"
    path.write_text("device: all\nregisters:\n" + "".join(lines), encoding="utf-8")
    rmap = load_register_map(path)
    device = FakeDevice(rmap)
    async with serving(device) as server:
        driver = ModbusDriver(server.endpoint(str(path)), rmap, pool=pool)
        for name, value in expected.items():
            await driver.write(name, value)
            reg = rmap.get(name)
            assert device.words(name) == pack(value * 2 if reg.type == "float32" else int(value * 2), reg)
        driver.requests = 0
        assert await driver.read(expected) == expected
        assert driver.requests == 1  # 32 contiguous registers: one request
        # raw -15308642 = 0xFF16689E: high word first, low word first, bytes swapped in each word
        assert device.words("int32_big_big") == [0xFF16, 0x689E]
        assert device.words("int32_little_big") == [0x689E, 0xFF16]
        assert device.words("int32_big_little") == [0x16FF, 0x9E68]
        assert device.words("int32_little_little") == [0x9E68, 0x16FF]


# -- connection drops ----------------------------------------------------------------------------------


class DroppingProxy:
    """A TCP relay on 127.0.0.1 in front of a server; `drop()` cuts every open link, as a flaky gateway does."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.accepted = 0
        self._writers: list[asyncio.StreamWriter] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._server: asyncio.Server | None = None
        self.port = 0

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        self._writers += [writer, up_writer]

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(ConnectionError, OSError):
                while data := await src.read(4096):
                    dst.write(data)
                    await dst.drain()
            dst.close()

        await asyncio.gather(pipe(reader, up_writer), pipe(up_reader, writer))

    def drop(self) -> None:
        for w in self._writers:
            w.close()
        self._writers.clear()

    async def stop(self) -> None:
        self.drop()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()


async def test_dropped_connection_is_reopened(pool: ConnectionPool) -> None:
    rmap = load_register_map("circutor-cvm-1d")
    device = FakeDevice(rmap)
    async with serving(device) as server:
        proxy = DroppingProxy(server.port)
        await proxy.start()
        try:
            endpoint = DeviceEndpoint(map="circutor-cvm-1d", port=proxy.port, timeout_s=0.3)
            meter = make_meter(endpoint, pool=pool, **FAST)
            assert (await meter.read_power()).power_w == device.value("active_power")
            for k in range(3):
                proxy.drop()
                device.set("active_power", 100 * k)
                deadline = time.monotonic() + 10.0  # a guard against a hang, not a speed target
                while True:  # at most one failed cycle, then the driver reconnects after its backoff
                    try:
                        power = (await meter.read_power()).power_w
                        break
                    except DeviceUnavailable as exc:
                        assert "backoff" in str(exc) or "connection" in str(exc) or "no response" in str(exc)
                        assert time.monotonic() < deadline
                        await asyncio.sleep(0.02)
                assert power == 100 * k
            assert proxy.accepted == 4  # one new link per drop, no connection storm
            await meter.close()
        finally:
            await proxy.stop()


# -- the inverter's setpoint through the capability ----------------------------------------------------


async def test_inverter_command_on_change_keepalive_and_read_back(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    now = [50.0]
    async with serving(device) as server:
        inv = make_inverter(server.endpoint("ingeteam-sun-storage"), pool=pool, revert_s=10.0,
                            setpoint_keepalive_s=4.0, clock=lambda: now[0], **FAST)  # fmt: skip
        for _ in range(3):  # the daemon commands every cycle (2 s); an unchanged value stays off the wire
            await inv.command_power(2000)
            now[0] += 2.0
        assert [w for _, w in device.writes] == [[2000], [2000]]  # t=50 written; t=54 keep-alive
        await inv.command_power(-1500.4)
        assert device.value("active_power_setpoint") == -1500
        assert len(device.writes) == 3
        device.stuck_writes = True  # the inverter acknowledges but keeps the old value
        with capture_logs() as logs, pytest.raises(DeviceRejected, match="reads back"):
            await inv.command_power(500)
        assert [e["event"] for e in logs] == ["device fault"]
        assert logs[0]["kind"] == "DeviceRejected"
        device.stuck_writes = False
        with capture_logs() as logs:
            await inv.command_power(500)  # retried at once: a failed write is not remembered
        assert device.value("active_power_setpoint") == 500
        assert [e["event"] for e in logs] == ["device recovered"]


async def test_setpoint_rewritten_after_the_device_was_unavailable(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    now = [0.0]  # the driver's clock, moved past the backoff by hand
    async with serving(device) as server:
        inv = make_inverter(
            server.endpoint("ingeteam-sun-storage", timeout_s=0.1), pool=pool, clock=lambda: now[0], **FAST
        )
        await inv.command_power(1000)
        device.delay_s = 0.3
        with pytest.raises(DeviceUnavailable):
            await inv.read_state()
        device.delay_s = 0.0
        device.set("active_power_setpoint", 0)  # it reverted while we could not reach it
        now[0] += 1.0  # past the backoff (0.05 s), within the keep-alive (4 s)
        await inv.command_power(1000)  # unchanged, within the keep-alive, but rewritten
        assert device.value("active_power_setpoint") == 1000


def test_keepalive_must_be_below_the_revert_timeout() -> None:
    endpoint = DeviceEndpoint(map="ingeteam-sun-storage")
    with pytest.raises(DeviceMisconfigured, match="must be below the revert timeout 4 s"):
        make_inverter(endpoint, revert_s=4.0)
    with pytest.raises(DeviceMisconfigured, match="below the revert timeout 10 s"):
        make_inverter(endpoint, revert_s=10, setpoint_keepalive_s=12.0)
    with pytest.raises(DeviceMisconfigured, match="revert_s must be > 0"):
        make_inverter(endpoint, revert_s=0)
    assert isinstance(make_inverter(endpoint, revert_s=10.0), RegisterInverter)


async def test_command_outside_the_register_is_refused_and_nothing_written(pool: ConnectionPool) -> None:
    rmap = load_register_map("ingeteam-sun-storage")
    device = FakeDevice(rmap)
    async with serving(device) as server:
        inv = make_inverter(server.endpoint("ingeteam-sun-storage"), pool=pool)
        for bad in (7000.0, float("nan"), float("inf")):
            with pytest.raises(InvalidValue, match="active_power_setpoint"):
                await inv.command_power(bad)
        assert device.writes == []


# -- the daemon's loop on these drivers ----------------------------------------------------------------


async def test_control_loop_runs_on_the_drivers(pool: ConnectionPool) -> None:
    from config.schema import Config
    from controller.daemon.clock import SystemClock
    from controller.daemon.loop import ControlLoop

    circutor, ingeteam = load_register_map("circutor-cvm-1d"), load_register_map("ingeteam-sun-storage")
    activity = Activity()
    pv, grid = FakeDevice(circutor, 1, activity=activity), FakeDevice(circutor, 2, activity=activity)
    inverter = FakeDevice(ingeteam)
    pv.set("active_power", -3000)  # the analyser reports generation as negative
    grid.set("active_power", 500)
    for name, value in {
        "soc": 45,
        "battery_power": -1000,
        "available_charge_power": 5000,
        "available_discharge_power": 5000,
        "active_power_setpoint": 0,
    }.items():
        inverter.set(name, value)  # fmt: skip
    async with serving(pv, grid) as gateway, serving(inverter) as inv_server:
        config = Config()
        devices = config.devices.model_copy(update={
            "pv_meter": config.devices.pv_meter.model_copy(update={"port": gateway.port, "invert_power": True}),
            "grid_meter": config.devices.grid_meter.model_copy(update={"port": gateway.port}),
            "battery_inverter": config.devices.battery_inverter.model_copy(update={"port": inv_server.port}),
        })  # fmt: skip
        pv_meter = make_meter(devices.pv_meter, pool=pool)
        grid_meter = make_meter(devices.grid_meter, pool=pool)
        inv = make_inverter(devices.battery_inverter, revert_s=config.plant.setpoint_timeout_s, pool=pool,
                            setpoint_keepalive_s=config.daemon.setpoint_keepalive_s)  # fmt: skip
        loop = ControlLoop(
            config, pv_meter=pv_meter, grid_meter=grid_meter, inverter=inv, clock=SystemClock()
        )
        record = await loop.run_cycle(time.monotonic())
        assert (record.pv_w, record.grid_w, record.battery_w, record.soc) == (3000, 500, -1000, 0.45)
        assert record.faults == ()
        assert inverter.value("active_power_setpoint") == round(record.battery_cmd_w)
        assert activity.max_in_flight == 1  # the two meters behind one gateway never overlap
        inverter.set_words("soc", [0xFFFF])
        with capture_logs() as logs:
            record = await loop.run_cycle(time.monotonic())
        assert "inverter" in record.faults and record.soc is None and record.battery_w is None
        started = [e for e in logs if e["event"] == "fault_started" and e["fault"] == "inverter"]
        assert len(started) == 1
        assert started[0]["detail"].startswith("InvalidValue: ingeteam-sun-storage@127.0.0.1")
        assert "soc: the device sent its error pattern 0xffff" in started[0]["detail"]
        for device in (pv_meter, grid_meter, inv):
            await device.close()
        assert len(pool) == 0


INGETEAM_MAP = (
    Path(__file__).resolve().parents[1] / "config" / "devices" / "ingeteam-sun-storage.yaml"
).read_text(encoding="utf-8")


async def test_a_map_with_a_revert_register_gets_the_timeout_with_every_setpoint(
    pool: ConnectionPool, tmp_path: Any
) -> None:
    """The Ingeteam map has no revert register (no public document names one); a site whose EMS interface
    has one adds `setpoint_revert_s`, and the driver writes the timeout before each setpoint write."""
    text = INGETEAM_MAP + (
        "  - {name: setpoint_revert_s, table: holding, address: 201, type: uint16, unit: s, access: rw}\n"
    )
    path = tmp_path / "site-ingeteam.yaml"
    path.write_text(text, encoding="utf-8")
    rmap = load_register_map(path)
    device = FakeDevice(rmap)
    device.set("soc", 50)
    async with serving(device) as server:
        inv = make_inverter(server.endpoint(str(path)), register_map=rmap, revert_s=10.0,
                            setpoint_keepalive_s=4.0, pool=pool)  # fmt: skip
        await inv.command_power(1500)
        assert device.value("setpoint_revert_s") == 10 and device.value("active_power_setpoint") == 1500
        written = [address for address, _ in device.writes]
        assert written.index(201) < written.index(200), "the timeout before the setpoint"
    plain = make_inverter(DeviceEndpoint(map="ingeteam-sun-storage"), revert_s=10.0, pool=pool)
    assert isinstance(plain, RegisterInverter) and plain._revert is None, "the public map has none"
