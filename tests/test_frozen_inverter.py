"""An inverter whose battery power reading freezes is caught whatever its level, the standby draw near
0 W included, and a healthy one idle at its standby draw is not (docs/architecture.md, "What the loop
trusts"). Against the software plant over loopback Modbus TCP: its `freeze` fault stops the inverter's
registers while its physics goes on; the daemon's devices and control loop in this process on the
plant's stepped clock, and plant + daemon as processes (`run_hil`) for the demo week."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from config import Config, Strategy
from controller.daemon.app import make_devices
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import read_cycles
from simulator.hil import HilSpec, run_hil
from simulator.plant import Plant
from simulator.profiles import Profiles
from tests.plant_helpers import T0_UTC
from tests.test_loop import Recorder, run_cycles
from tests.test_plant_units import PlantClock

STANDBY_W = Config().battery.standby_w  # the plant's inverter reads -30 W at 0 W: its standby draw
PERIOD_S = Config().setpoints.control_period_s
STALE_S = Config().daemon.stale_after_s
# a command sent `stale_after_s` ago, and the cycle that reads under it
CAUGHT_WITHIN = math.ceil(STALE_S / PERIOD_S) + 1
LOAD_STEP_AT = 20  # cycle of the load's step up


def balanced_then_deficit(step_w: float = 400.0) -> Profiles:
    """PV 2 kW over a 2 kW load, then (from cycle `LOAD_STEP_AT`) a load `step_w` higher: SCM commands
    about 0 W, the battery sits at its standby draw, then the command moves to the deficit."""
    n = 3600
    t = T0_UTC + PERIOD_S * np.arange(n, dtype=np.float64)
    load = np.where(np.arange(n) < LOAD_STEP_AT, 2000.0, 2000.0 + step_w)
    return Profiles(t, PERIOD_S, np.full(n, 2000.0), load, "flat", "step")


def site(plant: Plant) -> Config:
    doc = plant.config.model_dump(mode="json")
    for name, port in (("pv_meter", plant.ports.meters), ("grid_meter", plant.ports.meters),
                       ("battery_inverter", plant.ports.inverter)):  # fmt: skip
        doc["devices"][name].update(host="127.0.0.1", port=port)
    return Config.model_validate(doc)


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    config = Config.model_validate({"setpoints": {"strategy": "scm"}})
    async with Plant(config, "stepped", profiles=balanced_then_deficit(), meters_port=0, inverter_port=0,
                     control_port=0) as p:  # fmt: skip
        yield p


class Daemon:
    """The daemon's devices and control loop against `plant`, one plant period per cycle."""

    def __init__(self, plant: Plant) -> None:
        cfg = site(plant)
        clock = PlantClock(plant)
        self.devices = make_devices(cfg, clock.monotonic)
        pv, grid, inverter = self.devices
        self.rec = Recorder()
        self.loop = ControlLoop(cfg, pv_meter=pv, grid_meter=grid, inverter=inverter, clock=clock,  # type: ignore[arg-type]
                                sinks=[self.rec])  # fmt: skip

    async def cycles(self, n: int) -> list[CycleRecord]:
        start = len(self.rec.records)
        await run_cycles(self.loop, n)
        return self.rec.records[start:]

    async def close(self) -> None:
        for device in self.devices:
            await device.close()


def frozen(r: CycleRecord) -> bool:
    return "inverter:frozen" in r.faults


async def test_a_reading_frozen_at_the_standby_draw_is_caught_once_the_command_moves(plant: Plant) -> None:
    """Before: readings within 50 W of zero were never called frozen; the command followed the load
    step with the battery reading -30 W all along, and nothing said so."""
    daemon = Daemon(plant)
    try:
        idle = await daemon.cycles(10)
        assert all(r.battery_w == -STANDBY_W and abs(r.battery_cmd_w) < 50.0 for r in idle)
        plant.inject("inverter", "freeze")  # its registers stop at -30 W; the plant goes on
        run = await daemon.cycles(40)
    finally:
        await daemon.close()
    assert not any(r.faults for r in idle), "a healthy inverter at its standby draw"
    sent = next(i for i, r in enumerate(run) if abs(r.battery_cmd_w) > 50.0)  # the load step's command
    caught = next(i for i, r in enumerate(run) if frozen(r))
    assert 0 < caught - sent <= CAUGHT_WITHIN, [(r.battery_w, r.battery_cmd_w, r.faults) for r in run]
    assert all(r.battery_w == -STANDBY_W for r in run[:caught])  # the frozen reading, near 0 W all along
    first = run[caught]
    assert first.mode == "fallback" and first.battery_cmd_w == 0.0 and first.battery_w is None
    # still frozen: judged afresh after holds of 6, 12, 24 s, each time caught again at the first read
    modes = "".join("F" if r.mode == "fallback" else "s" for r in run[caught:])
    assert modes == "F" * 3 + "s" + "F" * 6 + "s" + "F" * 12 + "s" + "FF", modes  # holds of 3, 6, 12 cycles
    assert max(abs(r.battery_cmd_w) for r in run) <= 400.0  # the deficit, never beyond


async def test_once_the_reading_is_live_again_the_loop_resumes(plant: Plant) -> None:
    """A frozen reading at the standby draw cannot move under the 0 W fallback even once live again: the
    fault is lifted after its hold, and the live inverter then answers the next command."""
    daemon = Daemon(plant)
    try:
        await daemon.cycles(10)
        plant.inject("inverter", "freeze")
        during = await daemon.cycles(30)
        plant.clear("inverter")
        after = await daemon.cycles(40)
    finally:
        await daemon.close()
    assert any(frozen(r) for r in during)
    back = next(i for i, r in enumerate(after) if r.mode == "scm" and not r.faults)
    assert back <= 4 * STALE_S / PERIOD_S, [(r.mode, r.faults) for r in after]  # the hold in force: 24 s
    assert all(r.mode == "scm" and not r.faults for r in after[back:])
    assert after[-1].battery_cmd_w == pytest.approx(400.0, abs=5.0)  # the deficit, covered ...
    assert after[-1].battery_w == pytest.approx(400.0 - STANDBY_W, abs=5.0)  # ... as the live reading says


async def test_a_healthy_inverter_at_its_standby_draw_is_never_called_frozen(plant: Plant) -> None:
    """The control of the tests above: the same plant and load step, no fault."""
    daemon = Daemon(plant)
    try:
        run = await daemon.cycles(60)
    finally:
        await daemon.close()
    assert [r for r in run if r.faults] == []
    assert sum(r.battery_w == -STANDBY_W for r in run) >= 10  # idle at its standby draw ...
    assert run[-1].battery_w == pytest.approx(400.0 - STANDBY_W, abs=5.0)  # ... then covering the deficit


# --- plant + daemon as processes, the demo week ------------------------------------------------------------

DAY = dt.datetime(2018, 1, 2, tzinfo=dt.UTC)  # the demo's day (`vrfb-ems demo`)


@pytest.mark.slow
def test_the_demo_day_frozen_at_midnight_at_the_standby_draw_is_caught(tmp_path: Path) -> None:
    """The issue's case: the inverter's registers frozen from the first cycle of 2 January, its battery
    power at the standby draw (-30 W), while the ramp limiter raises the command to cover the night's load.
    Before: 90 cycles, the command up to 635 W, no fault."""
    out = tmp_path / "frozen"
    run_hil(HilSpec(None, "stepped", Strategy.SCM_RR_WF, DAY, 0.05, out, faults_at=("0:inverter:freeze",)))
    rows = read_cycles(out / "telemetry.sqlite", columns=["battery_w", "battery_cmd_w", "mode", "faults"])
    faults = [str(f).split(",") for f in rows["faults"]]
    commands = rows["battery_cmd_w"]
    caught = next(i for i, f in enumerate(faults) if "inverter:frozen" in f)
    sent = next(i for i, c in enumerate(commands) if abs(c) > 50.0)
    assert 0 < caught - sent <= CAUGHT_WITHIN, commands[: caught + 1]
    assert (rows["battery_w"][:caught] == -STANDBY_W).all()
    assert max(abs(commands)) < 150.0  # the command the frozen reading drove, before and between relapses
    modes = list(rows["mode"][caught:])
    # each relapse is caught again once the limiter's ramp passes 50 W (at half the limit: a few cycles)
    assert modes.count("fallback") >= 0.5 * len(modes)


@pytest.mark.slow
def test_a_healthy_demo_day_raises_no_frozen_fault(tmp_path: Path) -> None:
    """The whole of 2 January, plant and daemon as processes: hours at the standby draw (the SOC at its
    low end, the ramp limiter nudging the command by tens of watts from it, midnight's ramp up from it),
    a night charge, SCM through the day; no fault of any kind, no cycle in fallback."""
    out = tmp_path / "day"
    result = run_hil(HilSpec(None, "stepped", Strategy.SCM_RR_WF, DAY, 24.0, out))
    assert result["faults"] == {} and result["fallback_cycles"] == 0, result["faults"]
    rows = read_cycles(out / "telemetry.sqlite", columns=["battery_w", "battery_cmd_w"])
    at_standby = rows["battery_w"] == -STANDBY_W
    assert at_standby.sum() > 0.25 * rows["battery_w"].size  # hours of it (16,010 cycles)
    # commands sent more than 50 W from the standby reading: each watched by the rule, once exempt
    away = np.abs(rows["battery_cmd_w"] - rows["battery_w"]) > 50.0
    assert (at_standby & away).sum() >= 1
