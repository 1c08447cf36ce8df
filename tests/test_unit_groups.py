"""Several devices per role in the control loop (`controller.daemon.units`), on fake devices and a fake
clock: the split, the units' limits, a unit taken out and back, the fallback setting, SOC and available
power of the whole, the meters summed, per-phase, and what the cycle record says."""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from config import Config, Strategy, parse_model
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import TelemetryWriter, read_cycles
from controller.daemon.units import InverterGroup, MeterGroup
from tests.fakes import FakeClock, FakeInverter, FakeMeter
from tests.test_loop import Recorder, run_cycles, still_fakes

INV = "{map: ingeteam-sun-storage, port: 5021"


def site(extra: str = "", *, rated: float = 3000.0, phases: bool = False, setpoints: str = "") -> Config:
    """Three units of `rated` W on one battery; SCM (the fakes do not answer the battery physically)."""
    ph = [", phase: L1", ", phase: L2", ", phase: L3"] if phases else ["", "", ""]
    text = (
        "setpoints:\n  strategy: scm\n"
        + setpoints
        + "devices:\n  battery_inverters:\n"
        + "".join(f"    - {INV}, device_id: {i + 1}, rated_power_w: {rated}{ph[i]}}}\n" for i in range(3))
        + extra
    )
    return still_fakes(parse_model(Config, text))


@dataclass
class Unit(FakeInverter):
    """A fake unit that reverts to 0 W when not written for `revert_s` of clock time, as the real ones."""

    revert_s: float = 10.0
    written_at: float = 0.0

    def actual_w(self) -> float:
        if self.follow and self.clock.monotonic() - self.written_at >= self.revert_s:
            self.power_w = 0.0
        return self.power_w or 0.0

    async def read_state(self):  # type: ignore[no-untyped-def]
        self.actual_w()
        return await super().read_state()

    async def command_power(self, watts: float) -> None:
        await super().command_power(watts)
        self.written_at = self.clock.monotonic()


@dataclass
class BusGrid(FakeMeter):
    """A grid meter on the site's bus: the load less the battery units' power (no PV)."""

    load_w: float = 0.0
    units: list[Unit] = field(default_factory=list)

    async def read_power(self):  # type: ignore[no-untyped-def]
        self.power_w = self.load_w - sum(u.actual_w() for u in self.units)
        return await super().read_power()


class Site:
    """A loop over fake devices: PV, grid, and three fake inverter units in a group."""

    def __init__(self, config: Config, grid: object | None = None, clock: FakeClock | None = None) -> None:
        self.clock = clock = clock or FakeClock()
        n_units = len(config.devices.inverters())
        self.units = [Unit(clock) for _ in range(n_units)]
        self.pv, self.grid = FakeMeter(clock, 0.0), BusGrid(clock, 0.0, units=self.units)
        specs = config.devices.inverters()
        grid_device = grid if grid is not None else self.grid
        phase_grid = grid_device.phase_powers if isinstance(grid_device, MeterGroup) else None
        self.group = InverterGroup(list(zip(specs, self.units, strict=True)), config, clock.monotonic,
                                   revert_s=config.plant.setpoint_timeout_s, phase_grid=phase_grid)  # fmt: skip
        self.rec = Recorder()
        self.loop = ControlLoop(config, pv_meter=self.pv, grid_meter=grid_device,  # type: ignore[arg-type]
                                inverter=self.group, clock=clock, sinks=[self.rec])  # fmt: skip

    def deficit(self, watts: float) -> None:
        """The building takes `watts` (no PV): SCM commands the battery there."""
        self.grid.load_w = watts

    @property
    def last(self) -> list[float]:
        return [u.commands[-1] if u.commands else float("nan") for u in self.units]


async def test_the_command_is_split_by_available_power_and_the_total_recorded() -> None:
    s = Site(site())
    s.units[2].available_discharge_w = 1000.0  # the third unit can give only 1000 W now
    s.deficit(4000.0)
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert r.battery_cmd_w == pytest.approx(4000.0) and r.mode == "scm"
    assert s.last == pytest.approx([1714.2857, 1714.2857, 571.4286], abs=1e-3)  # 3000 : 3000 : 1000
    assert r.unit_cmd_w == "inverter-1=1714,inverter-2=1714,inverter-3=571"
    assert r.p_discharge_avail_w == pytest.approx(7000.0)
    assert r.faults == ()


async def test_each_unit_stays_within_its_limits_and_the_battery_within_its_own() -> None:
    s = Site(site(rated=1500.0))  # three units of 1500 W: 4500 W together, below the battery's 5000 W
    s.deficit(9000.0)
    await run_cycles(s.loop, 1)
    assert s.last == pytest.approx([1500.0] * 3)
    assert s.rec.records[-1].battery_cmd_w == pytest.approx(4500.0)  # the core took the units' 4500 W
    s2 = Site(site(rated=3000.0))
    s2.deficit(9000.0)
    await run_cycles(s2.loop, 1)
    assert sum(s2.last) == pytest.approx(5000.0)  # the battery's limit, split 1667 W each
    assert max(s2.last) <= 3000.0


async def test_a_silent_unit_is_taken_out_logged_once_and_the_others_carry_its_share() -> None:
    s = Site(site())
    s.deficit(4500.0)
    with capture_logs() as logs:
        await run_cycles(s.loop, 2)
        assert s.last == pytest.approx([1500.0] * 3)
        s.units[1].fail = True
        await run_cycles(s.loop, 5)
        records = s.rec.records[2:]
        assert all("inverter-2" in r.faults and "inverter" not in r.faults for r in records)
        assert all(r.mode == "scm" for r in records)
        assert [u.commands[-1] for u in (s.units[0], s.units[2])] == pytest.approx([2250.0, 2250.0])
        assert max(max(u.commands) for u in s.units) <= 3000.0
        assert records[-1].unit_cmd_w == "inverter-1=2250,inverter-2=out,inverter-3=2250"
        s.units[1].fail = False
        await run_cycles(s.loop, 2)
    assert s.last == pytest.approx([1500.0] * 3)
    started = [e["fault"] for e in logs if e["event"] == "fault_started"]
    cleared = [e["fault"] for e in logs if e["event"] == "fault_cleared"]
    assert started == ["inverter-2"] and cleared == ["inverter-2"]


async def test_under_shadow_a_silent_unit_is_still_named_and_no_unit_is_commanded() -> None:
    from controller.daemon.shadow import ShadowInverter

    s = Site(site())
    shadow = ShadowInverter(s.group, keepalive_s=10.0, clock=s.clock.monotonic)
    loop = ControlLoop(s.loop.config, pv_meter=s.pv, grid_meter=s.grid,  # type: ignore[arg-type]
                       inverter=shadow, clock=s.clock, sinks=[s.rec])  # fmt: skip
    s.deficit(4500.0)
    s.units[1].fail = True
    await run_cycles(loop, 3)
    assert all("inverter-2" in r.faults for r in s.rec.records), [r.faults for r in s.rec.records]
    assert all(not u.commands for u in s.units)  # nothing written to any unit
    assert shadow.last_w == pytest.approx(4500.0)  # the would-be command


async def test_a_silent_units_power_counts_as_its_last_command_until_its_revert_timeout() -> None:
    s = Site(site())
    s.deficit(4500.0)
    await run_cycles(s.loop, 2)
    s.units[1].fail = True
    await run_cycles(s.loop, 1)
    assert s.rec.records[-1].battery_w == pytest.approx(4500.0)  # 1500 + 1500 measured, 1500 assumed
    await run_cycles(s.loop, 6)  # 12 s later: past the 10 s revert timeout, it is at 0 W
    assert s.rec.records[-1].battery_w == pytest.approx(4500.0)  # now 2250 + 2250 measured, 0 assumed
    assert s.units[1].commands[-1] == pytest.approx(1500.0), "a silent unit is not written"


async def test_a_unit_that_answers_an_invalid_soc_is_commanded_zero_and_back_when_valid() -> None:
    s = Site(site())
    s.deficit(3000.0)
    await run_cycles(s.loop, 1)
    s.units[0].soc = 3.2
    await run_cycles(s.loop, 2)
    r = s.rec.records[-1]
    assert "inverter-1:soc" in r.faults and r.mode == "scm"
    assert s.units[0].commands[-1] == 0.0, "out but answering: commanded 0 W"
    assert s.last[1:] == pytest.approx([1500.0, 1500.0])
    s.units[0].soc = 0.5
    await run_cycles(s.loop, 1)
    assert s.last == pytest.approx([1000.0] * 3)


async def test_a_unit_with_an_implausible_power_is_out_and_commanded_zero() -> None:
    s = Site(site())
    s.deficit(1000.0)
    await run_cycles(s.loop, 1)
    s.units[2].follow, s.units[2].power_w = False, 4600.0  # beyond 1.5 x its 3000 W
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert "inverter-3:implausible" in r.faults and "inverter-3" in r.faults
    assert s.units[2].commands[-1] == 0.0


async def test_a_unit_whose_write_fails_is_out_until_a_write_gets_through() -> None:
    s = Site(site())
    s.deficit(3000.0)
    calls = {"n": 0}
    real = s.units[2].command_power

    async def refuse(watts: float) -> None:
        calls["n"] += 1
        if calls["n"] <= 2:
            raise RuntimeError("exception 0x04 on the setpoint")
        await real(watts)

    s.units[2].command_power = refuse  # type: ignore[method-assign]
    with capture_logs() as logs:
        await run_cycles(s.loop, 1)  # the write fails: its share is lost this cycle
        r = s.rec.records[-1]
        assert "inverter-3-write" in r.faults and "inverter:unplaced" in r.faults
        assert r.unit_cmd_w == "inverter-1=1000,inverter-2=1000,inverter-3=failed"
        await run_cycles(s.loop, 1)  # out: the others carry, a 0 W write probes it (fails again)
        assert s.last[:2] == pytest.approx([1500.0, 1500.0])
        await run_cycles(s.loop, 1)  # out, the probe gets through
        assert s.units[2].commands[-1] == 0.0
        await run_cycles(s.loop, 1)  # back in service
    assert s.last == pytest.approx([1000.0] * 3)
    started = [e["fault"] for e in logs if e["event"] == "fault_started"]
    assert started.count("inverter-3-write") == 1


async def test_on_unit_fault_fallback_gives_the_fallback_command_to_the_units_in_service() -> None:
    s = Site(site("  on_unit_fault: fallback\n", setpoints="  fallback_power_w: -600\n"))
    s.deficit(3000.0)
    await run_cycles(s.loop, 1)
    s.units[1].fail = True
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert r.mode == "fallback" and r.battery_cmd_w == pytest.approx(-600.0)
    assert "inverter" in r.faults and "inverter-2" in r.faults
    assert [s.units[0].commands[-1], s.units[2].commands[-1]] == pytest.approx([-300.0, -300.0])


async def test_every_unit_out_is_the_inverters_fault_and_the_loop_carries_on() -> None:
    s = Site(site())
    for u in s.units:
        u.fail = True
    await run_cycles(s.loop, 3)
    assert all({"inverter", "inverter-1", "inverter-2", "inverter-3"} <= set(r.faults) for r in s.rec.records)
    assert all(r.mode == "fallback" for r in s.rec.records)


async def test_shared_soc_is_the_median_per_unit_soc_the_capacity_weighted_mean() -> None:
    s = Site(site())
    for u, soc in zip(s.units, (0.40, 0.42, 0.95), strict=True):
        u.soc = soc
    await run_cycles(s.loop, 1)
    assert s.rec.records[-1].soc == pytest.approx(0.42)
    per_unit = site("  soc_source: per-unit\n").devices.model_copy()
    cfg = site("  soc_source: per-unit\n")
    units = [u.model_copy(update={"capacity_share": w}) for u, w in zip(per_unit.inverters(), (0.5, 0.25, 0.25),
                                                                         strict=True)]  # fmt: skip
    cfg = cfg.model_copy(update={"devices": per_unit.model_copy(update={"battery_inverters": tuple(units)})})
    s2 = Site(cfg)
    for u, soc in zip(s2.units, (0.40, 0.60, 0.80), strict=True):
        u.soc = soc
    await run_cycles(s2.loop, 1)
    assert s2.rec.records[-1].soc == pytest.approx(0.55)


async def test_a_unit_at_the_end_of_its_soc_window_is_cut_by_its_own_guard() -> None:
    cfg = site("  soc_source: per-unit\n")
    s = Site(cfg)
    s.units[0].soc = 0.15  # its battery is empty: below soc_min 0.20
    for u in s.units[1:]:
        u.soc = 0.5
    s.deficit(3000.0)
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert s.units[0].commands[-1] == 0.0
    assert "inverter-1:clamped" in r.faults
    assert sum(s.last) == pytest.approx(2000.0)  # its share did not reach it
    assert "inverter:unplaced" in r.faults


async def test_pv_meters_are_summed_and_one_missing_makes_the_total_missing() -> None:
    cfg = still_fakes(parse_model(Config, "setpoints:\n  strategy: scm\ndevices:\n  pv_meters:\n"
                                  "    - {map: circutor-cvm-1d, device_id: 1, nameplate_w: 3500}\n"
                                  "    - {map: circutor-cvm-1d, device_id: 5, nameplate_w: 3200}\n"))  # fmt: skip
    clock = FakeClock()
    poly, mono = FakeMeter(clock, 1200.0), FakeMeter(clock, 900.0)
    pv = MeterGroup("pv_meter", list(zip(cfg.devices.meters("pv_meter"), (poly, mono), strict=True)), cfg,
                    clock.monotonic)  # fmt: skip
    inv, grid, rec = FakeInverter(clock), FakeMeter(clock, 0.0), Recorder()
    loop = ControlLoop(cfg, pv_meter=pv, grid_meter=grid, inverter=inv, clock=clock, sinks=[rec])
    with capture_logs() as logs:
        await run_cycles(loop, 1)
        assert rec.records[-1].pv_w == pytest.approx(2100.0)
        mono.fail = True
        await run_cycles(loop, 2)
        assert all(r.pv_w is None and r.mode == "fallback" for r in rec.records[1:])
        assert {"pv-meter", "pv-meter-2"} <= set(rec.records[-1].faults)
        poly.power_w = 9000.0  # beyond 1.3 x its own 3500 W
        mono.fail = False
        await run_cycles(loop, 1)
        assert "pv-meter-1:implausible" in rec.records[-1].faults
    started = [e["fault"] for e in logs if e["event"] == "fault_started"]
    assert started.count("pv-meter-2") == 1


async def test_per_phase_split_follows_the_phase_grid_readings() -> None:
    extra = ("  split: per-phase\n  grid_meters:\n"
             + "".join(f"    - {{map: circutor-cvm-1d, device_id: {i + 2}, phase: L{i + 1}}}\n" for i in range(3)))  # fmt: skip
    cfg = site(extra, phases=True)
    clock = FakeClock()
    phases = [FakeMeter(clock, w) for w in (2500.0, 1000.0, 0.0)]  # L1 imports most
    grid = MeterGroup("grid_meter", list(zip(cfg.devices.meters("grid_meter"), phases, strict=True)), cfg,
                      clock.monotonic)  # fmt: skip
    s = Site(cfg, grid=grid, clock=clock)
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert r.grid_w == pytest.approx(3500.0) and r.battery_cmd_w == pytest.approx(3500.0)
    assert s.last == pytest.approx([2500.0, 1000.0, 0.0])  # each phase's grid brought to 0 W
    phases[0].fail = True  # a phase reading missing: the total too (the core's fallback, split evenly)
    await run_cycles(s.loop, 1)
    assert s.rec.records[-1].mode == "fallback"


async def test_the_group_closes_every_unit_and_its_deadline_is_inside_the_loops() -> None:
    s = Site(site())
    hung = asyncio.Event()

    async def hang() -> None:
        hung.set()
        await asyncio.sleep(3600)

    s.units[1].read_state = hang  # type: ignore[method-assign,assignment]
    cfg = s.loop.config
    s.loop.apply_config(
        cfg.model_copy(update={"daemon": cfg.daemon.model_copy(update={"read_timeout_s": 0.1})})
    )
    s.deficit(3000.0)
    await run_cycles(s.loop, 1)
    r = s.rec.records[-1]
    assert hung.is_set() and "inverter-2" in r.faults and "inverter" not in r.faults
    assert "no answer within 0.08 s" in str(s.loop._faults.active["inverter-2"])
    assert s.last[0] == pytest.approx(1500.0)


def test_strategy_of_the_site_helper_is_scm() -> None:
    assert site().setpoints.strategy is Strategy.SCM


def test_a_telemetry_file_older_than_the_unit_column_is_read_and_extended(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    with TelemetryWriter(path) as writer:
        writer.append(CycleRecord(t_utc=1514808000.0, soc=0.5))
    with contextlib.closing(sqlite3.connect(path)) as db:
        db.execute("ALTER TABLE cycles DROP COLUMN unit_cmd_w")  # as a file of the release before
        db.commit()
    assert list(read_cycles(path)["unit_cmd_w"]) == [""]  # read as NULL
    with TelemetryWriter(path) as writer:  # opening adds the column
        writer.append(CycleRecord(t_utc=1514808002.0, soc=0.5, unit_cmd_w="inverter-1=100,inverter-2=out"))
    assert list(read_cycles(path)["unit_cmd_w"]) == ["", "inverter-1=100,inverter-2=out"]
