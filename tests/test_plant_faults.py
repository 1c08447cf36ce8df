"""Fault injection in the software plant, each kind seen by a plain pymodbus client over loopback TCP,
switched through the Plant API, the control interface and the `vrfb-ems plant-fault` command."""

from __future__ import annotations

import asyncio
import io
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException

from config.schema import Config
from controller.errors import UserError
from drivers.codec import decode, garbage_words
from drivers.errors import InvalidValue
from simulator.plant import ControlClient, ControlError, FaultError, Plant
from simulator.plant.cli import switch_fault
from tests.plant_helpers import ramp_profiles
from tests.ports import refused_port

PV, GRID, INVERTER = "pv-meter", "grid-meter", "inverter"
ACTIVE_POWER = 4  # Circutor input register, int32
SOC = 20  # Ingeteam input register


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    async with Plant(
        Config(), "stepped", profiles=ramp_profiles(), meters_port=0, inverter_port=0, control_port=0
    ) as p:
        p.tick()
        yield p


async def connect(port: int, **kw: Any) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=0.3, retries=0, **kw)
    assert await client.connect()
    return client


async def until(what: str, predicate: Callable[[], bool]) -> None:
    """Poll a condition the event loop makes true (10 s at least: a guard against a hang only)."""
    for _ in range(2000):
        if predicate():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"not within 10 s: {what}")


async def read_power(client: AsyncModbusTcpClient, device_id: int) -> list[int]:
    rr = await client.read_input_registers(ACTIVE_POWER, count=2, device_id=device_id)
    assert not rr.isError(), rr
    return list(rr.registers)


def power_of(plant: Plant, words: list[int]) -> float:
    return decode(words, plant.registers(PV).register("active_power"))


async def test_silent_device_never_answers_then_recovers(plant: Plant) -> None:
    client = await connect(plant.ports.meters)
    try:
        plant.inject(PV, "silent")
        with pytest.raises(ModbusIOException):
            await client.read_input_registers(ACTIVE_POWER, count=2, device_id=1)
        assert await read_power(client, 2)  # the grid meter on the same gateway still answers
        plant.clear(PV)
        if not client.connected:
            await client.connect()
        assert power_of(plant, await read_power(client, 1)) == round(plant.state.pv_w)
    finally:
        client.close()


async def test_drop_closes_connections_and_refuses_new_ones(plant: Plant) -> None:
    client = await connect(plant.ports.inverter, reconnect_delay=0)  # no reconnect behind the test's back
    try:
        assert plant.connection_count(INVERTER) == 1
        plant.inject(INVERTER, "drop")
        await until("the plant closed the connection", lambda: plant.connection_count(INVERTER) == 0)
        with pytest.raises((ConnectionException, ModbusIOException)):
            await client.read_input_registers(SOC, count=1, device_id=1)
        # A new connection is accepted by the socket, then closed at once, before any request.
        assert await client.connect()
        await until("the plant closed the new connection", lambda: not client.connected)
        with pytest.raises((ConnectionException, ModbusIOException)):
            await client.read_input_registers(SOC, count=1, device_id=1)
        plant.clear(INVERTER)
        assert await client.connect()
        rr = await client.read_input_registers(SOC, count=1, device_id=1)
        assert rr.registers == [round(100 * plant.state.soc)]
    finally:
        client.close()


async def test_drop_on_one_meter_closes_only_its_requests(plant: Plant) -> None:
    client = await connect(plant.ports.meters)
    try:
        plant.inject(GRID, "drop")
        assert await read_power(client, 1)  # a round trip after the drop: the gateway stays up
        assert client.connected  # for the PV meter
        with pytest.raises((ConnectionException, ModbusIOException)):
            await client.read_input_registers(ACTIVE_POWER, count=2, device_id=2)
        plant.clear()
        await client.connect()
        assert await read_power(client, 2)
    finally:
        client.close()


@pytest.mark.parametrize(("device", "port_of", "device_id", "code", "expected"), [
    (PV, "meters", 1, None, 0x0B),  # behind the gateway: target device failed to respond
    (INVERTER, "inverter", 1, None, 0x04),  # the inverter itself: server device failure
    (GRID, "meters", 2, 0x06, 0x06),  # any code asked for: busy
])  # fmt: skip
async def test_exception_fault_answers_the_exception_code(
    plant: Plant, device: str, port_of: str, device_id: int, code: int | None, expected: int
) -> None:
    client = await connect(getattr(plant.ports, port_of))
    try:
        plant.inject(device, "exception", code=code)
        table_address = ACTIVE_POWER if port_of == "meters" else SOC
        rr = await client.read_input_registers(table_address, count=1, device_id=device_id)
        assert rr.isError() and rr.exception_code == expected
        if device == INVERTER:
            wr = await client.write_register(200, 1000, device_id=1)
            assert wr.isError() and wr.exception_code == expected
            assert plant.state.setpoint_w == 0.0  # the refused write did not reach the inverter
        plant.clear(device)
        rr = await client.read_input_registers(table_address, count=1, device_id=device_id)
        assert not rr.isError()
    finally:
        client.close()


async def test_freeze_keeps_values_while_the_plant_moves_on(plant: Plant) -> None:
    client = await connect(plant.ports.meters)
    try:
        plant.inject(PV, "freeze")
        frozen = await read_power(client, 1)
        plant.tick(10)  # the PV ramp rises 1 W/s: 20 W more
        assert await read_power(client, 1) == frozen
        assert power_of(plant, await read_power(client, 2)) == round(plant.state.grid_w)  # not frozen
        plant.clear(PV)
        assert power_of(plant, await read_power(client, 1)) == round(plant.state.pv_w)
        assert power_of(plant, await read_power(client, 1)) > power_of(plant, frozen) + 15
    finally:
        client.close()


async def test_garbage_sentinel_is_the_error_pattern(plant: Plant) -> None:
    reg = plant.registers(PV).register("active_power")
    client = await connect(plant.ports.meters)
    try:
        plant.inject(PV, "garbage", pattern="sentinel")
        words = await read_power(client, 1)
        assert words == garbage_words(reg) == [0x8000, 0x0000]
        with pytest.raises(InvalidValue, match="error pattern"):
            decode(words, reg)
        inverter = await connect(plant.ports.inverter)
        try:
            plant.inject(INVERTER, "garbage", pattern="sentinel")
            rr = await inverter.read_input_registers(15, count=6, device_id=1)
            assert rr.registers[SOC - 15] == 0xFFFF  # uint16 SOC
            assert rr.registers[19 - 15] == 0x8000  # int16 battery power
        finally:
            inverter.close()
    finally:
        client.close()


async def test_garbage_out_of_range_is_implausible(plant: Plant) -> None:
    reg = plant.registers(PV).register("active_power")
    client = await connect(plant.ports.meters)
    try:
        plant.inject(PV, "garbage", pattern="out-of-range")
        words = await read_power(client, 1)
        assert words == [0x7FFF, 0xFFFE]
        with pytest.raises(InvalidValue, match="above the plausible maximum"):
            decode(words, reg)
    finally:
        client.close()


async def test_garbage_mixed_alternates_by_tick_and_clears(plant: Plant) -> None:
    client = await connect(plant.ports.meters)
    try:
        plant.inject(GRID, "garbage")  # default pattern: mixed
        seen = set()
        for _ in range(4):
            plant.tick()
            seen.add(tuple(await read_power(client, 2)))
        assert seen == {(0x8000, 0x0000), (0x7FFF, 0xFFFE)}
        plant.clear(GRID)
        assert power_of(plant, await read_power(client, 2)) == round(plant.state.grid_w)
    finally:
        client.close()


async def test_unknown_device_id_on_the_gateway_is_0x0b(plant: Plant) -> None:
    client = await connect(plant.ports.meters)
    try:
        rr = await client.read_input_registers(ACTIVE_POWER, count=2, device_id=7)
        assert rr.isError() and rr.exception_code == 0x0B
    finally:
        client.close()


async def test_faults_do_not_stop_the_physics(plant: Plant) -> None:
    plant.inject("all", "silent")
    before = plant.state
    plant.tick(3)
    assert plant.state.t_s == before.t_s + 6.0
    assert set(plant.faults) == {d for d in plant.faults} and len(plant.faults) == 3
    plant.clear()
    assert plant.faults == {}


@pytest.mark.parametrize(("device", "kind", "kw", "message"), [
    ("boiler", "silent", {}, "unknown device"),
    (PV, "explode", {}, "unknown fault kind"),
    (PV, "exception", {"code": 0x42}, "not a Modbus exception code"),
    (PV, "silent", {"code": 4}, "goes with kind 'exception'"),
    (PV, "garbage", {"pattern": "noise"}, "unknown garbage pattern"),
])  # fmt: skip
async def test_bad_fault_requests_are_refused(
    plant: Plant, device: str, kind: str, kw: dict[str, object], message: str
) -> None:
    with pytest.raises(FaultError, match=message):
        plant.inject(device, kind, **kw)  # type: ignore[arg-type]
    assert plant.faults == {}


async def test_faults_through_the_control_interface(plant: Plant) -> None:
    assert plant.ports.control is not None
    control = ControlClient("127.0.0.1", plant.ports.control)
    answer = await asyncio.to_thread(control.inject, INVERTER, "exception", 6)
    assert answer["faults"][INVERTER] == {"kind": "exception", "code": 6}
    state = await asyncio.to_thread(control.state)
    assert state["faults"] == {PV: None, GRID: None, INVERTER: {"kind": "exception", "code": 6}}
    with pytest.raises(ControlError, match="unknown fault kind") as err:
        await asyncio.to_thread(control.inject, PV, "melt")
    assert err.value.status == 400
    answer = await asyncio.to_thread(control.inject, "all", "clear")
    assert answer["faults"] == {PV: None, GRID: None, INVERTER: None}


async def test_plant_fault_command(plant: Plant) -> None:
    assert plant.ports.control is not None
    out = io.StringIO()
    code = await asyncio.to_thread(
        switch_fault, PV, "garbage", plant.ports.control, pattern="sentinel", out=out
    )
    assert code == 0
    assert out.getvalue().strip() == "plant faults: pv-meter=garbage(sentinel), grid-meter=ok, inverter=ok"
    client = await connect(plant.ports.meters)
    try:
        assert await read_power(client, 1) == [0x8000, 0x0000]
    finally:
        client.close()
    out = io.StringIO()
    assert await asyncio.to_thread(switch_fault, "all", "clear", plant.ports.control, out=out) == 0
    assert "pv-meter=ok" in out.getvalue()
    assert plant.faults == {}


async def test_plant_fault_command_errors(plant: Plant) -> None:
    with pytest.raises(UserError, match="unknown fault kind") as refused:
        await asyncio.to_thread(switch_fault, PV, "explode", plant.ports.control)
    assert refused.value.exit_code == 2
    with refused_port() as port, pytest.raises(UserError, match="no plant control interface") as absent:
        await asyncio.to_thread(switch_fault, PV, "silent", port)
    assert absent.value.exit_code == 1


async def test_vrfb_ems_plant_fault_subcommand(plant: Plant, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.cli import main

    assert plant.ports.control is not None
    argv = ["plant-fault", INVERTER, "exception", "--code", "0x06", "--port", str(plant.ports.control)]
    assert await asyncio.to_thread(main, argv) == 0
    assert "inverter=exception(0x06)" in capsys.readouterr().out
    assert plant.faults[plant.served()[2].name].code == 6
    argv = ["plant-fault", "all", "clear", "--port", str(plant.ports.control)]
    assert await asyncio.to_thread(main, argv) == 0
    assert plant.faults == {}
