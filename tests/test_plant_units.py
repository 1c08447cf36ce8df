"""A site with several devices per role on the software plant, over real loopback Modbus TCP: the plant
serving three inverter units on one battery (each its own setpoint, lag, revert timeout, limits and
faults), the PV shared between two meters, per-phase grid meters, scheduled faults; and the daemon's
devices and control loop against it, one unit going silent."""

from __future__ import annotations

import asyncio
import io
import json
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from config import Config, load_config
from controller.daemon.app import make_devices
from controller.daemon.loop import ControlLoop
from controller.daemon.units import InverterGroup, MeterGroup
from simulator.plant import FaultError, Plant
from simulator.plant.cli import switch_fault
from simulator.plant.faults import ScheduledFault
from simulator.plant.physics import UnitSnapshot
from simulator.plant.truth import read_truth
from tests.plant_helpers import flat_profiles
from tests.test_loop import Recorder, run_cycles

ROOT = Path(__file__).resolve().parents[1]
THREE = ROOT / "config" / "examples" / "three-inverters.yaml"
UNITS = ("inverter-1", "inverter-2", "inverter-3")


def three_inverters(**devices: object) -> Config:
    cfg = load_config(THREE)
    doc = cfg.model_dump(mode="json")
    doc["setpoints"]["strategy"] = "scm"
    doc["devices"].update(devices)
    return Config.model_validate(doc)


def pointed_at(config: Config, plant: Plant) -> Config:
    """`config` with every device's endpoint where the plant serves it."""
    doc = config.model_dump(mode="json")
    ports = plant.ports.devices
    for plural in ("pv_meters", "grid_meters", "battery_inverters"):
        for unit in doc["devices"][plural]:
            unit.update(host="127.0.0.1", port=ports[unit["name"]])
    return Config.model_validate(doc)


class PlantClock:
    """The loop's clock on the plant's stepped clock, in process: sleeping ticks the plant."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def monotonic(self) -> float:
        return float(self.plant.state.t_s)

    def time(self) -> float:
        return float(self.plant.state.t_utc)

    async def sleep_until(self, deadline: float) -> None:
        ticks = round((deadline - self.monotonic()) / self.plant.period_s)
        if ticks > 0:
            self.plant.tick(ticks)


class PlantUnits:
    """A sink that keeps the plant's units as they are at the end of each cycle (after the write)."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.units: list[tuple[UnitSnapshot, ...]] = []

    def cycle(self, record: object, decision: object) -> None:
        self.units.append(self.plant.state.units)


@pytest.fixture
async def plant(tmp_path: Path) -> AsyncIterator[Plant]:
    async with Plant(three_inverters(), "stepped", profiles=flat_profiles(pv_w=1000.0, load_w=4000.0),
                     meters_port=0, inverter_port=0, control_port=0, truth=tmp_path / "truth.csv") as p:  # fmt: skip
        yield p


async def test_the_plant_serves_every_unit_each_on_its_own_link(plant: Plant) -> None:
    ports = plant.ports.devices
    assert list(ports) == ["pv-poly", "pv-mono", "grid-l1", "grid-l2", "grid-l3", *UNITS]
    assert (
        len({ports[n] for n in ("pv-poly", "pv-mono", "grid-l1", "grid-l2", "grid-l3")}) == 1
    )  # the gateway
    assert len({ports[n] for n in UNITS}) == 3  # each 1Play its own Ethernet port
    assert plant.ports.inverter == ports["inverter-1"]
    lines = plant.describe()
    assert any(line.startswith("inverter-2") and f":{ports['inverter-2']}" in line for line in lines)


async def test_units_behind_one_gateway_share_its_port_with_their_own_ids() -> None:
    units = [{"name": n, "map": "ingeteam-sun-storage", "port": 5021, "device_id": i + 1, "rated_power_w": 3000,
              "phase": f"L{i + 1}"} for i, n in enumerate(UNITS)]  # fmt: skip
    async with Plant(three_inverters(battery_inverters=units), "stepped", profiles=flat_profiles(),
                     meters_port=0, inverter_port=0, control_port=0) as p:  # fmt: skip
        served = {d.name: d for d in p.served()}
        assert {served[n].port for n in UNITS} == {p.ports.inverter}
        assert [served[n].device_id for n in UNITS] == [1, 2, 3]


async def test_the_pv_is_shared_by_nameplate_and_the_phases_add_up_to_the_site(plant: Plant) -> None:
    plant.tick()
    pv = [plant.registers(n).get("active_power") for n in ("pv-poly", "pv-mono")]
    assert pv == pytest.approx([1000.0 * 3500 / 6700, 1000.0 * 3200 / 6700], abs=1.0)
    grid = [plant.registers(n).get("active_power") for n in ("grid-l1", "grid-l2", "grid-l3")]
    s = plant.state
    assert sum(grid) == pytest.approx(s.grid_w, abs=3.0)
    # each phase a third of the load; L1 carries the poly array, L2 the mono, L3 none
    assert grid[2] == pytest.approx(4000.0 / 3 - s.units[2].battery_w, abs=1.0)
    assert grid[0] < grid[1] < grid[2]


async def test_each_unit_follows_its_own_setpoint_within_its_rating_and_reverts_by_itself(
    plant: Plant,
) -> None:
    for index, watts in enumerate((1000.0, 2000.0, 2500.0)):
        plant.physics.write_setpoint(watts, unit=index)
    plant.tick(4)  # 8 s: the lag of 1 s long settled, the 10 s revert timeout not yet reached
    units = plant.state.units
    assert [u.setpoint_effective_w for u in units] == [1000.0, 2000.0, 2500.0]
    assert plant.state.battery_w == pytest.approx(5000.0 - 30.0, abs=5.0)  # capped at the battery's 5 kW
    assert sum(u.battery_w for u in units) == pytest.approx(plant.state.battery_w)
    assert [u.battery_w + 10.0 for u in units] == pytest.approx([5000.0 / 5.5, 2 * 5000.0 / 5.5, 2.5 * 5000.0 / 5.5],
                                                                abs=5.0)  # fmt: skip
    plant.physics.write_setpoint(6000.0, unit=0)  # beyond its 3 kW rating
    plant.physics.write_setpoint(0.0, unit=1)
    plant.tick(3)
    assert plant.state.units[0].inverter_w == pytest.approx(3000.0, abs=15.0)  # its rating, lagged
    assert not plant.state.units[0].reverted and plant.state.units[2].reverted  # not written for 14 s
    assert plant.state.units[2].setpoint_effective_w == 0.0 and plant.state.units[2].setpoint_w == 2500.0
    assert plant.registers("inverter-3").get("active_power_setpoint") == 0.0  # reads 0 after its revert
    assert (
        plant.registers("inverter-1").get("active_power_setpoint") == 0.0
    )  # (written in process, not by Modbus)


async def test_a_scheduled_fault_switches_on_at_its_plant_time(tmp_path: Path) -> None:
    fault = ScheduledFault.parse("0.001:inverter-2:silent")  # 3.6 s: on the second period's boundary
    async with Plant(three_inverters(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                     control_port=0, faults_at=[fault]) as p:  # fmt: skip
        p.tick()
        assert p.faults == {}
        p.tick()
        assert set(p.faults) == {"inverter-2"} and str(p.faults["inverter-2"]) == "silent"
    with pytest.raises(FaultError, match="unknown device 'inverter-9'"):
        Plant(three_inverters(), "stepped", profiles=flat_profiles(),
              faults_at=[ScheduledFault.parse("1:inverter-9:silent")])  # fmt: skip
    for bad in ("1:inverter-2", "x:inverter-2:silent", "1:inverter-2:explode", "-1:inverter-2:silent"):
        with pytest.raises(FaultError):
            ScheduledFault.parse(bad)


async def test_a_units_fault_through_the_plant_fault_command(plant: Plant) -> None:
    out = io.StringIO()
    assert plant.ports.control is not None
    code = await asyncio.to_thread(
        switch_fault, "inverter-2", "exception", plant.ports.control, code=6, out=out
    )
    assert code == 0
    assert plant.faults["inverter-2"].code == 6
    line = out.getvalue().strip()
    assert line.startswith("plant faults: pv-poly=ok, pv-mono=ok, ") and "inverter-2=exception(0x06)" in line
    with pytest.raises(Exception, match="unknown device 'inverter'"):
        await asyncio.to_thread(switch_fault, "inverter", "silent", plant.ports.control)
    state = plant.state_json()
    assert set(state["inverters"]) == set(UNITS) and state["faults"]["inverter-2"] == {"kind": "exception",
                                                                                        "code": 6}  # fmt: skip


@pytest.mark.slow
async def test_the_daemon_against_three_units_one_going_silent(plant: Plant, tmp_path: Path) -> None:
    """The loopback test of the issue: the daemon's devices for three units over Modbus TCP, the plant's
    stepped clock, one unit silent for a minute: the fault logged once when it starts and once when it
    clears, the other two carrying the command within their 3 kW, the silent one back to 0 W by its own
    revert timeout, every unit's keep-alive honoured."""
    cfg = pointed_at(three_inverters(), plant)
    clock = PlantClock(plant)
    pv, grid, inverter = make_devices(cfg, clock.monotonic)
    assert isinstance(pv, MeterGroup) and isinstance(grid, MeterGroup) and isinstance(inverter, InverterGroup)
    rec, seen = Recorder(), PlantUnits(plant)
    loop = ControlLoop(cfg, pv_meter=pv, grid_meter=grid, inverter=inverter, clock=clock,  # type: ignore[arg-type]
                       sinks=[rec, seen])  # fmt: skip
    try:
        with capture_logs() as logs:
            await run_cycles(loop, 10)
            before = plant.state
            assert before.battery_w == pytest.approx(3000.0, abs=60.0)  # the 3 kW deficit, shared
            plant.inject("inverter-2", "silent")
            await run_cycles(loop, 30)  # 60 s of plant time with inverter-2 silent
            during = plant.state
            plant.clear("inverter-2")
            await run_cycles(loop, 20)
        after = plant.state
    finally:
        for device in (pv, grid, inverter):
            await device.close()
    silent = [r for r in rec.records[10:40]]
    assert all("inverter-2" in r.faults and r.mode == "scm" for r in silent[1:])
    assert not any("inverter-1" in f or "inverter-3" in f for r in rec.records for f in r.faults)
    # the silent unit reverted by itself; the other two carry the whole command, within their rating
    assert during.units[1].reverted and during.units[1].setpoint_effective_w == 0.0
    assert during.battery_w == pytest.approx(3000.0, abs=60.0)
    assert all(abs(u.setpoint_w) <= 3000.0 for u in during.units)
    assert rec.records[39].unit_cmd_w is not None and "inverter-2=out" in rec.records[39].unit_cmd_w
    # back: all three share it again (per phase: L3 without PV takes the most)
    assert all(u.setpoint_w > 300.0 for u in after.units), [u.setpoint_w for u in after.units]
    assert after.units[2].setpoint_w > after.units[0].setpoint_w
    assert after.battery_w == pytest.approx(3000.0, abs=60.0)
    started = [e["fault"] for e in logs if e["event"] == "fault_started"]
    cleared = [e["fault"] for e in logs if e["event"] == "fault_cleared"]
    assert started == ["inverter-2"] and cleared == ["inverter-2"]
    # every unit in service refreshed within its revert timeout: only the silent one ever reverted
    states = seen.units
    assert len(states) == 60
    for i in (0, 2):
        assert not any(u[i].reverted for u in states), UNITS[i]
        assert max(abs(u[i].setpoint_w) for u in states) <= 3000.0
    assert any(u[1].reverted and u[1].setpoint_w > 0.0 for u in states)
    # the units' guards act on a SOC as fresh as the loop's own clock says (readings stamped on it)
    assert all(u.guard.soc is not None for u in inverter.units)


async def test_the_truth_log_has_each_units_setpoint_and_power(tmp_path: Path) -> None:
    for name in ("truth.csv", "truth.sqlite"):
        path = tmp_path / name
        async with Plant(three_inverters(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                         control_port=0, truth=path) as p:  # fmt: skip
            p.physics.write_setpoint(1200.0, unit=2)
            p.tick(3)
        rows = read_truth(path)
        assert len(rows) == 4
        last = rows[-1]
        assert last["inverter-3:setpoint_w"] == 1200.0 and last["inverter-1:setpoint_w"] == 0.0
        assert last["inverter-3:battery_w"] == pytest.approx(1200.0 - 10.0, abs=15.0)  # lagged 6 s
        total = sum(last[f"{n}:battery_w"] for n in UNITS)
        assert total == pytest.approx(last["battery_w"])


async def test_the_ports_file_names_every_devices_port(tmp_path: Path) -> None:
    from simulator.plant.cli import _write_ports

    async with Plant(three_inverters(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                     control_port=0) as p:  # fmt: skip
        _write_ports(tmp_path / "ports.json", p.ports)
        data = json.loads((tmp_path / "ports.json").read_text())
        assert data["devices"] == p.ports.devices and data["inverter"] == p.ports.devices["inverter-1"]
