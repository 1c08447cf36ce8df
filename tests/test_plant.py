"""The software plant over real loopback TCP: every map served and round-tripped, the physics, the stepped
clock, the truth log, the control interface and the `vrfb-ems plant` command as a real process."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient

from config.schema import Config
from controller.daemon.clock import PlantSteppedClock
from drivers.codec import decode, decode_scale_factor, encode
from drivers.registermap import Register, load_register_map, map_names
from simulator.plant import ControlClient, ControlError, Plant, PlantError
from simulator.plant.clock import ClockSpecError, plant_clock
from simulator.plant.devices import DeviceRegisters
from simulator.plant.truth import COLUMNS, read_truth
from tests.plant_helpers import flat_profiles, ramp_profiles

ROOT = Path(__file__).resolve().parents[1]


def make_config(**plant: Any) -> Config:
    return Config.model_validate({"plant": plant}) if plant else Config()


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    async with Plant(
        make_config(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0, control_port=0
    ) as p:
        yield p


async def connect(port: int, request_timeout_s: float = 1.0) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=request_timeout_s, retries=0)
    assert await client.connect()
    return client


async def read_words(client: AsyncModbusTcpClient, reg: Register, device_id: int) -> list[int]:
    if reg.table == "input":
        rr = await client.read_input_registers(reg.address, count=reg.count, device_id=device_id)
    else:
        rr = await client.read_holding_registers(reg.address, count=reg.count, device_id=device_id)
    assert not rr.isError(), f"{reg.name}: {rr}"
    return list(rr.registers)


# -- every map, every register ---------------------------------------------------------------------------


def sample_value(regs: DeviceRegisters, reg: Register) -> float:
    """A non-zero value the register carries exactly (on its scale step), inside its plausible range."""
    sf = regs.scale_factor(reg)
    step = reg.scale * 10.0 ** (sf or 0)
    lo, hi = regs.value_bounds(reg)
    for candidate in (123.0, 42.0, 7.0, 1.0, -1.0):
        if lo <= candidate <= hi:
            break
    else:
        candidate = (lo + hi) / 2.0
    return candidate if reg.type == "float32" else round(candidate / step) * step


def inverter_map_of(name: str) -> str:
    return name if name in ("ingeteam-sun-storage", "sunspec") else "ingeteam-sun-storage"


@pytest.mark.parametrize("map_name", map_names())
async def test_every_register_round_trips_through_the_plant(map_name: str) -> None:
    """Values set in the plant read back over TCP with the one codec; writable registers take writes."""
    config = make_config(inverter_map=inverter_map_of(map_name))
    if map_name == "sunspec-pv-inverter":  # served only for a site with a curtailable PV inverter
        config = Config.model_validate({**config.model_dump(mode="json"), "devices": {"pv_inverter": {}}})
    async with Plant(
        config, "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0, control=False
    ) as p:
        served = {d.map: d for d in p.served()}
        assert map_name in served, f"the plant does not serve map {map_name}"
        device = served[map_name]
        regs = p.registers(device.name)
        assert regs.map == load_register_map(map_name)
        client = await connect(device.port)
        try:
            checked = 0
            for reg in regs.map.registers:
                sf_reg = None if reg.scale_register is None else regs.register(reg.scale_register)
                sf = None
                if sf_reg is not None:
                    sf = decode_scale_factor(await read_words(client, sf_reg, device.device_id), sf_reg)
                    assert sf == regs.scale_factor(reg)
                if reg.constant is not None:
                    words = await read_words(client, reg, device.device_id)
                    assert decode(words, reg) == reg.constant, reg.name
                elif reg.writable:
                    value = sample_value(regs, reg)
                    if reg.name == "storage_control_mode":
                        value = 3.0  # both limits on: the only bits model 124 defines
                    words = encode(value, reg, sf)
                    wr = await client.write_registers(reg.address, words, device_id=device.device_id)
                    assert not wr.isError(), f"{reg.name}: {wr}"
                    assert regs.get(reg.name) == pytest.approx(value), reg.name
                    back = await read_words(client, reg, device.device_id)
                    assert decode(back, reg, sf) == pytest.approx(value), reg.name
                else:
                    value = sample_value(regs, reg)
                    regs.set(reg.name, value)
                    words = await read_words(client, reg, device.device_id)
                    assert words == regs.words(reg.name), reg.name
                    assert decode(words, reg, sf) == pytest.approx(value, rel=1e-6), reg.name
                checked += 1
            assert checked == len(regs.map.registers)
        finally:
            client.close()


async def test_default_plant_serves_the_documented_devices(plant: Plant) -> None:
    served = {d.name.value: d for d in plant.served()}
    assert served["pv-meter"].device_id == 1 and served["grid-meter"].device_id == 2
    assert served["pv-meter"].port == served["grid-meter"].port == plant.ports.meters
    assert served["inverter"].port == plant.ports.inverter and served["inverter"].device_id == 1
    assert {d.map for d in served.values()} == {"circutor-cvm-1d", "ingeteam-sun-storage"}
    lines = plant.describe()
    assert any("pv-meter" in line and f":{plant.ports.meters}" in line for line in lines)
    assert any(line.startswith("control") and "http://127.0.0.1:" in line for line in lines)


async def test_defaults_are_the_documented_ports() -> None:
    p = Plant(None, "stepped", profiles=flat_profiles())
    assert [d.port for d in p.served()] == [5020, 5020, 5021]


# -- physics ---------------------------------------------------------------------------------------------


async def test_grid_is_load_minus_pv_minus_battery_on_the_wire(plant: Plant) -> None:
    meters = await connect(plant.ports.meters)
    inverter = await connect(plant.ports.inverter)
    try:
        await inverter.write_register(200, encode(-2000, plant.registers("inverter").register(
            "active_power_setpoint"))[0], device_id=1)  # fmt: skip
        for _ in range(5):
            s = plant.tick()
            assert s.grid_w == pytest.approx(s.load_w - s.pv_w - s.battery_w)
            pv = decode(list((await meters.read_input_registers(4, count=2, device_id=1)).registers),
                        plant.registers("pv-meter").register("active_power"))  # fmt: skip
            grid = decode(list((await meters.read_input_registers(4, count=2, device_id=2)).registers),
                          plant.registers("grid-meter").register("active_power"))  # fmt: skip
            battery = (await inverter.read_input_registers(19, count=1, device_id=1)).registers[0]
            battery_w = battery - 0x10000 if battery >= 0x8000 else battery
            assert pv == round(s.pv_w) == 3000
            assert grid == round(s.grid_w)
            assert battery_w == round(s.battery_w)
            assert abs(grid - (1000 - pv - battery_w)) <= 1  # rounding of each value
        assert s.battery_w < -1900  # charging
        assert s.grid_w > 0  # 1 kW load + ~2 kW charge from 3 kW PV: importing
    finally:
        meters.close()
        inverter.close()


async def test_inverter_follows_with_a_first_order_lag(plant: Plant) -> None:
    assert plant.physics.tau_s == 1.0 and plant.period_s == 2.0
    plant.physics.write_setpoint(3000.0)
    s = plant.tick()
    assert s.inverter_w == pytest.approx(3000.0 * (1.0 - math.exp(-2.0)), rel=1e-3)
    s = plant.tick()
    assert s.inverter_w == pytest.approx(3000.0 * (1.0 - math.exp(-4.0)), rel=1e-3)
    for _ in range(3):
        s = plant.tick()
    assert s.inverter_w == pytest.approx(3000.0, abs=1.0)
    # What it really delivers at the meter: the command less the standby draw of the stack.
    assert s.battery_w == pytest.approx(3000.0 - plant.config.battery.standby_w, abs=5.0)


async def test_no_lag_with_a_zero_time_constant() -> None:
    p = Plant(make_config(response_time_constant_s=0.0), "stepped", profiles=flat_profiles())
    p.physics.write_setpoint(-1500.0)
    assert p.tick().inverter_w == pytest.approx(-1500.0)


@pytest.mark.parametrize(
    ("soc", "setpoint_w", "limited"), [(0.99, -4000.0, "charge"), (0.01, 4000.0, "discharge")]
)
async def test_setpoint_is_clipped_to_the_soc_dependent_limits(
    soc: float, setpoint_w: float, limited: str
) -> None:
    p = Plant(make_config(response_time_constant_s=0.0), "stepped", profiles=flat_profiles())
    p.physics.set_soc(soc)
    p.physics.write_setpoint(setpoint_w)
    before = p.state
    limit = before.charge_max_w if limited == "charge" else before.discharge_max_w
    assert limit < abs(setpoint_w)  # the limit binds at this SOC
    s = p.tick()
    assert abs(s.inverter_w) <= limit + 1e-6
    assert math.copysign(1.0, s.inverter_w) == math.copysign(1.0, setpoint_w)
    assert s.setpoint_w == setpoint_w  # the command is kept; only the delivery is limited


async def test_limits_are_served_by_the_inverter(plant: Plant) -> None:
    plant.physics.set_soc(0.95)
    plant.tick()
    inverter = await connect(plant.ports.inverter)
    try:
        rr = await inverter.read_input_registers(90, count=2, device_id=1)
        assert rr.registers == [round(plant.state.charge_max_w), round(plant.state.discharge_max_w)]
        assert rr.registers[0] < 5000
        soc = (await inverter.read_input_registers(20, count=1, device_id=1)).registers[0]
        assert soc == round(100 * plant.state.soc) == 95
    finally:
        inverter.close()


async def test_setpoint_reverts_to_zero_after_the_timeout() -> None:
    config = make_config(setpoint_timeout_s=10.0)
    async with Plant(
        config, "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0, control=False
    ) as p:
        client = await connect(p.ports.inverter)
        try:
            assert not (await client.write_register(200, 2500, device_id=1)).isError()
            p.tick(4)  # 8 s
            assert p.state.setpoint_effective_w == 2500.0 and not p.state.reverted
            assert (await client.write_register(200, 2500, device_id=1)).registers == [2500]  # refresh
            p.tick(4)  # 8 s after the refresh
            assert p.state.setpoint_effective_w == 2500.0 and p.state.inverter_w > 2400
            p.tick(1)  # 10 s: reverted
            s = p.state
            assert s.reverted and s.setpoint_effective_w == 0.0
            back = await client.read_holding_registers(200, count=1, device_id=1)
            assert back.registers == [0]  # the command register shows the revert
            p.tick(5)
            assert abs(p.state.inverter_w) < 5.0
            assert not (await client.write_register(200, 1000, device_id=1)).isError()
            p.tick(4)
            assert p.state.inverter_w == pytest.approx(1000.0, abs=10.0) and not p.state.reverted
        finally:
            client.close()


async def test_minimum_soc_written_by_a_client_stops_the_discharge(plant: Plant) -> None:
    plant.physics.set_soc(0.30)
    client = await connect(plant.ports.inverter)
    try:
        assert not (await client.write_register(125, 40, device_id=1)).isError()  # minimum_soc 40 %
        assert not (await client.write_register(200, 3000, device_id=1)).isError()
        plant.tick(3)
        assert plant.state.discharge_max_w == 0.0 and abs(plant.state.inverter_w) < 1e-6
        refused = await client.write_register(125, 150, device_id=1)  # above the map's max of 100 %
        assert refused.isError() and refused.exception_code == 3
    finally:
        client.close()


async def test_out_of_range_setpoint_is_refused_with_an_exception(plant: Plant) -> None:
    client = await connect(plant.ports.inverter)
    try:
        rr = await client.write_register(200, 9000, device_id=1)  # the map allows +/- 6000 W
        assert rr.isError() and rr.exception_code == 3
        back = await client.read_holding_registers(200, count=1, device_id=1)
        assert back.registers == [0]
        assert plant.state.setpoint_w == 0.0
    finally:
        client.close()


async def test_sunspec_inverter_follows_model_124_rates() -> None:
    config = make_config(inverter_map="sunspec", response_time_constant_s=0.0)
    async with Plant(
        config, "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0, control=False
    ) as p:
        regs = p.registers("inverter")
        mode, out_rte, in_rte = (regs.register(n) for n in
                                 ("storage_control_mode", "storage_discharge_rate", "storage_charge_rate"))  # fmt: skip
        sf = regs.scale_factor(out_rte)
        client = await connect(p.ports.inverter)
        try:
            # discharge 2000 W of WChaMax 5000 W = 40 %: OutWRte 40, InWRte -40, both limits on
            await client.write_registers(out_rte.address, encode(40.0, out_rte, sf), device_id=1)
            await client.write_registers(in_rte.address, encode(-40.0, in_rte, sf), device_id=1)
            await client.write_registers(mode.address, encode(3.0, mode), device_id=1)
            p.tick()
            assert p.state.setpoint_w == pytest.approx(2000.0)
            assert p.state.inverter_w == pytest.approx(2000.0)
        finally:
            client.close()


# -- the stepped clock, determinism, the truth log -------------------------------------------------------


async def run_scenario(truth: Path) -> list[dict[str, Any]]:
    """A fixed sequence of writes and ticks against a stepped plant on the demo week; the states seen."""
    config = make_config(setpoint_timeout_s=10.0)
    states = []
    async with Plant(
        config, "stepped", start="2018-01-02T11:00:00", meters_port=0, inverter_port=0, control=False,
        truth=truth,
    ) as p:  # fmt: skip
        client = await connect(p.ports.inverter)
        try:
            for i in range(40):
                if i % 3 == 0 and i < 30:
                    await client.write_register(200, (-1500 + 100 * i) & 0xFFFF, device_id=1)
                s = p.tick(1 + i % 2).to_json()
                states.append({k: v for k, v in s.items() if k != "faults"})
        finally:
            client.close()
    return states


async def test_stepped_plant_is_deterministic(tmp_path: Path) -> None:
    a = await run_scenario(tmp_path / "a.csv")
    b = await run_scenario(tmp_path / "b.csv")
    assert a == b
    assert a[-1]["reverted"]  # the scenario went through a revert too
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


@pytest.mark.parametrize("suffix", [".csv", ".sqlite"])
async def test_truth_log_has_one_row_per_control_period(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"truth{suffix}"
    async with Plant(
        make_config(), "stepped", profiles=ramp_profiles(), meters_port=0, inverter_port=0, control=False,
        truth=path,
    ) as p:  # fmt: skip
        states = [p.state]
        p.physics.write_setpoint(-1000.0)
        for n in (1, 3, 1):
            p.tick(n)
            states.append(p.state)
    rows = read_truth(path)
    assert len(rows) == 1 + 5
    assert list(rows[0]) == list(COLUMNS)
    t0 = rows[0]["t_utc"]
    assert [r["t_utc"] for r in rows] == pytest.approx([t0 + 2.0 * k for k in range(6)])
    by_tick = {int(r["tick"]): r for r in rows}
    for s in states:
        r = by_tick[s.tick]
        for col in ("t_utc", "soc", "pv_w", "load_w", "grid_w", "battery_w", "setpoint_w"):
            assert r[col] == pytest.approx(getattr(s, col), rel=1e-12, abs=1e-9), col
        assert r["grid_w"] == pytest.approx(r["load_w"] - r["pv_w"] - r["battery_w"])


async def test_truth_log_on_an_accelerated_clock_lands_on_control_periods(tmp_path: Path) -> None:
    path = tmp_path / "truth.db"
    async with Plant(
        make_config(), "accelerated:200", profiles=flat_profiles(), meters_port=0, inverter_port=0,
        control=False, truth=path,
    ) as p:  # fmt: skip
        for _ in range(3000):  # 20 plant seconds: 0.1 s of wall time, a minute at most on a loaded machine
            if p.physics.t_s >= 20.0:
                break
            await asyncio.sleep(0.02)
    rows = read_truth(path)
    assert len(rows) >= 11
    t0 = rows[0]["t_utc"]
    assert all(math.isclose(r["t_utc"] - t0, 2.0 * k, abs_tol=1e-6) for k, r in enumerate(rows))


async def test_truth_log_that_cannot_be_opened_fails_the_start(tmp_path: Path) -> None:
    p = Plant(make_config(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
              control=False, truth=tmp_path / "no-such-dir" / "truth.csv")  # fmt: skip
    with pytest.raises(PlantError, match="truth log"):
        await p.start()
    assert not p._servers  # nothing left serving


async def test_tick_needs_the_stepped_clock() -> None:
    async with Plant(
        make_config(), "accelerated:10", profiles=flat_profiles(), meters_port=0, inverter_port=0,
        control_port=0,
    ) as p:  # fmt: skip
        with pytest.raises(PlantError, match="stepped"):
            p.tick()
        assert p.ports.control is not None
        with pytest.raises(ControlError) as err:
            await asyncio.to_thread(ControlClient("127.0.0.1", p.ports.control).tick, 1)
        assert err.value.status == 409
        for _ in range(1000):  # plant time runs on its own (10 s at least: a guard against a hang only)
            if p.physics.t_s > 0.0:
                break
            await asyncio.sleep(0.01)
        assert p.physics.t_s > 0.0


@pytest.mark.parametrize(("clock", "message"), [("fast", "unknown clock"), ("accelerated:-2", "positive"),
                                                ("accelerated:x", "positive")])  # fmt: skip
def test_bad_clock_is_refused(clock: str, message: str) -> None:
    with pytest.raises(ClockSpecError, match=message):
        plant_clock(clock)


def test_start_outside_the_profiles_is_refused() -> None:
    with pytest.raises(PlantError, match="outside the profiles"):
        Plant(make_config(), "stepped", profiles=flat_profiles(), start="2019-06-01T00:00:00Z")
    with pytest.raises(PlantError, match="ISO 8601"):
        Plant(make_config(), "stepped", profiles=flat_profiles(), start="yesterday")


# -- the control interface -------------------------------------------------------------------------------


async def test_control_interface_state_and_tick(plant: Plant) -> None:
    assert plant.ports.control is not None
    client = ControlClient("127.0.0.1", plant.ports.control)
    state = await asyncio.to_thread(client.state)
    for key in ("t_utc", "soc", "pv_w", "load_w", "grid_w", "battery_w", "setpoint_w"):
        assert isinstance(state[key], float), key
    assert state["clock"] == "stepped"
    after = await asyncio.to_thread(client.tick, 3)
    assert after["t_utc"] == pytest.approx(state["t_utc"] + 6.0)
    assert after["tick"] == 3
    with pytest.raises(ControlError, match="n must be"):
        await asyncio.to_thread(client.tick, 0)


async def test_daemon_plant_stepped_clock_drives_the_plant(plant: Plant) -> None:
    assert plant.ports.control is not None
    clock = PlantSteppedClock("127.0.0.1", plant.ports.control, plant.period_s)
    await clock.start()
    t0 = clock.time()
    assert t0 == plant.state.t_utc
    await clock.sleep_until(clock.monotonic() + 10.0)
    assert clock.time() == pytest.approx(t0 + 10.0)
    assert plant.state.tick == 5


async def test_control_interface_keeps_a_connection_alive_until_asked_to_close(plant: Plant) -> None:
    assert plant.ports.control is not None
    reader, writer = await asyncio.open_connection("127.0.0.1", plant.ports.control)

    async def exchange(request: bytes) -> tuple[bytes, dict[str, Any]]:
        writer.write(request)
        await writer.drain()
        head = await reader.readuntil(b"\r\n\r\n")
        length = int(head.lower().split(b"content-length:")[1].split(b"\r\n")[0])
        return head, json.loads(await reader.readexactly(length))

    for tick in (1, 2, 3):  # three ticks, one connection
        head, body = await exchange(b"POST /tick?n=1 HTTP/1.1\r\nContent-Length: 0\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 200") and b"Connection: keep-alive" in head
        assert body["tick"] == tick
    head, _ = await exchange(b"GET /state HTTP/1.1\r\nConnection: close\r\n\r\n")
    assert b"Connection: close" in head
    assert await reader.read() == b""  # the plant closed it
    writer.close()


async def test_control_interface_refuses_bad_requests(plant: Plant) -> None:
    assert plant.ports.control is not None
    port = plant.ports.control

    async def raw(request: bytes) -> tuple[int, dict[str, Any]]:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(request)
        await writer.drain()
        data = await reader.read()
        writer.close()
        head, _, body = data.partition(b"\r\n\r\n")
        return int(head.split()[1]), json.loads(body)

    status, body = await raw(b"GET /nowhere HTTP/1.1\r\n\r\n")
    assert status == 404 and "no such path" in body["error"]
    status, body = await raw(b"DELETE /state HTTP/1.1\r\n\r\n")
    assert status == 405
    status, body = await raw(b"POST /fault HTTP/1.1\r\nContent-Length: 5\r\n\r\n{nope")
    assert status == 400 and "not JSON" in body["error"]
    status, body = await raw(b"POST /tick?n=abc HTTP/1.1\r\n\r\n")
    assert status == 400 and "integer" in body["error"]
    status, body = await raw(b"garbage\r\n\r\n")
    assert status == 400
    assert plant.state.tick == 0  # nothing happened


# -- the command, as a real process ----------------------------------------------------------------------


def start_plant_process(
    tmp_path: Path, *extra: str
) -> tuple[subprocess.Popen[str], dict[str, int], list[str]]:
    config = tmp_path / "site.yaml"
    config.write_text("plant:\n  setpoint_timeout_s: 4\n")
    ports_file = tmp_path / "ports.json"
    cmd = [
        sys.executable, "-m", "controller.cli", "plant", "--config", str(config), "--clock", "stepped",
        "--meters-port", "0", "--inverter-port", "0", "--control-port", "0", "--ports-file", str(ports_file),
        *extra,
    ]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    deadline = time.monotonic() + 60.0
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("plant: clock"):
            break
    # the plant binds its own ports (none is picked here and bound later) and says which, before its lines
    ports = json.loads(ports_file.read_text(encoding="utf-8")) if ports_file.is_file() else {}
    return proc, ports, lines


def stop_process(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


async def test_plant_command_serves_prints_and_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    proc, ports, lines = start_plant_process(
        tmp_path, "--truth", str(truth), "--start", "2018-01-03T12:00:00"
    )
    try:
        served = [line for line in lines if "modbus-tcp" in line]
        assert len(served) == 3, lines
        assert f"127.0.0.1:{ports['meters']}  device id 1  map circutor-cvm-1d" in served[0]
        assert f"127.0.0.1:{ports['meters']}  device id 2  map circutor-cvm-1d" in served[1]
        assert f"127.0.0.1:{ports['inverter']}  device id 1  map ingeteam-sun-storage" in served[2]
        assert any(f"http://127.0.0.1:{ports['control']}" in line for line in lines)
        meters = await connect(ports["meters"])
        try:
            rr = await meters.read_input_registers(4, count=2, device_id=1)
            assert not rr.isError()
            pv_w = (rr.registers[0] << 16 | rr.registers[1]) - (1 << 32 if rr.registers[0] & 0x8000 else 0)
        finally:
            meters.close()
        control = ControlClient("127.0.0.1", ports["control"])
        before = await asyncio.to_thread(control.state)
        assert before["t_iso"] == "2018-01-03T12:00:00.000Z"  # Évora is on UTC in January
        assert pv_w == round(before["pv_w"]) and pv_w > 0
        state = await asyncio.to_thread(control.tick, 7)
        assert state["tick"] == 7
    finally:
        code, out, err = stop_process(proc)
    assert code == 0, err
    assert "plant: stopped" in out
    rows = read_truth(truth)
    assert len(rows) == 8
    assert rows[-1]["t_utc"] == pytest.approx(state["t_utc"])


async def test_plant_command_sigint_exits_cleanly(tmp_path: Path) -> None:
    proc, _, lines = start_plant_process(tmp_path)
    assert any("modbus-tcp" in line for line in lines), lines
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err


def test_plant_command_refuses_a_bad_clock(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "controller.cli", "plant", "--clock", "warp"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2
    assert "unknown clock 'warp'" in res.stderr


async def test_plant_command_reports_a_port_in_use(tmp_path: Path) -> None:
    async with Plant(make_config(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                     control=False) as busy:  # fmt: skip
        from controller.errors import UserError
        from simulator.plant.cli import serve_plant

        with pytest.raises(UserError) as err:
            await asyncio.to_thread(
                serve_plant, None, "stepped", None,
                meters_port=busy.ports.meters, inverter_port=0, control_port=0,
            )  # fmt: skip
    assert err.value.exit_code == 1


async def test_meters_behind_an_rtu_over_tcp_gateway_are_served_in_rtu_framing() -> None:
    from pymodbus import FramerType

    rtu = {"map": "circutor-cvm-1d", "transport": "rtu-over-tcp"}
    config = Config.model_validate({"devices": {"pv_meter": rtu, "grid_meter": {**rtu, "device_id": 2}}})
    async with Plant(
        config, "stepped", profiles=flat_profiles(pv_w=2500.0), meters_port=0, inverter_port=0, control=False
    ) as p:
        p.tick()
        reg = p.registers("pv-meter").register("active_power")
        client = AsyncModbusTcpClient(
            "127.0.0.1", port=p.ports.meters, framer=FramerType.RTU, timeout=1.0, retries=0
        )
        assert await client.connect()
        try:
            assert decode(await read_words(client, reg, 1), reg) == 2500.0
        finally:
            client.close()
        tcp = await connect(p.ports.inverter)  # the inverter's own link stays Modbus TCP
        try:
            rr = await tcp.read_input_registers(20, count=1, device_id=1)
            assert not rr.isError()
        finally:
            tcp.close()


async def test_meters_of_one_gateway_in_two_framings_are_refused() -> None:
    pv = {"map": "circutor-cvm-1d", "transport": "rtu-over-tcp"}
    config = Config.model_validate({"devices": {"pv_meter": pv}})
    with pytest.raises(PlantError, match="one framing"):
        Plant(config, "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0, control=False)
