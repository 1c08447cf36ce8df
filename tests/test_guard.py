"""The last guard on every write: whatever reaches the inverter is within the power limits and the SOC
rule, whatever the decision core, the configuration in memory or the path of the write."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import pytest
from structlog.testing import capture_logs

from config import Config
from controller.daemon.guard import ClampRule, CommandLimits, GuardedInverter, clamp_command
from drivers.protocols import BatteryReading
from tests.fakes import FakeClock, FakeInverter
from tests.test_loop import make_loop, run_cycles, still_fakes

LIMITS = CommandLimits(charge_max_w=3000.0, discharge_max_w=1000.0, soc_min=0.2, soc_max=0.7)


@pytest.mark.parametrize(
    ("watts", "soc", "written", "rule"),
    [
        (500.0, 0.5, 500.0, ClampRule.NONE),
        (-2500.0, 0.5, -2500.0, ClampRule.NONE),
        (5900.0, 0.5, 1000.0, ClampRule.DISCHARGE_LIMIT),
        (-1e9, 0.5, -3000.0, ClampRule.CHARGE_LIMIT),
        (5900.0, None, 1000.0, ClampRule.DISCHARGE_LIMIT),  # no SOC known: the power limits still hold
        (300.0, 0.2, 0.0, ClampRule.SOC_LOW),  # at the window's lower end: no discharge
        (-300.0, 0.7, 0.0, ClampRule.SOC_HIGH),  # at the upper end: no charge
        (-300.0, 0.2, -300.0, ClampRule.NONE),  # charging at the lower end is what it should do
        (math.nan, 0.5, 0.0, ClampRule.NOT_FINITE),
        (math.inf, 0.5, 0.0, ClampRule.NOT_FINITE),
        (0.0, None, 0.0, ClampRule.NONE),
    ],
)
def test_clamp_command(watts: float, soc: float | None, written: float, rule: ClampRule) -> None:
    assert clamp_command(watts, soc, LIMITS) == (written, rule)


async def test_the_guard_takes_the_soc_of_the_inverters_latest_reading_while_it_is_fresh() -> None:
    clock = FakeClock()
    inv = FakeInverter(clock, soc=0.15)
    guard = GuardedInverter(inv, LIMITS, soc_max_age_s=6.0, clock=clock.monotonic)
    await guard.command_power(800.0)
    assert inv.commands == [800.0], "no reading yet: the power limits only"
    await guard.read_state()
    await guard.command_power(800.0)
    assert inv.commands[-1] == 0.0 and guard.last.rule is ClampRule.SOC_LOW
    clock.advance(7.0)  # the reading is older than the staleness limit: SOC unknown again
    await guard.command_power(800.0)
    assert inv.commands[-1] == 800.0


def _out_of_limits(fallback_w: float, shutdown_w: float = 0.0) -> Config:
    """A configuration in memory that escaped validation (model_copy does not validate)."""
    base = Config()
    battery = base.battery.model_copy(update={"discharge_power_max_w": 1000.0})
    daemon = still_fakes(base).daemon.model_copy(update={"shutdown_power_w": shutdown_w})
    setpoints = base.setpoints.model_copy(update={"fallback_power_w": fallback_w})
    return base.model_copy(update={"battery": battery, "daemon": daemon, "setpoints": setpoints})


async def test_a_fallback_beyond_the_limits_is_clamped_logged_once_and_does_not_latch() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(_out_of_limits(5900.0))
    inv.soc = None  # the SOC register at its error pattern: the core gives the fallback
    await run_cycles(loop, 1)
    assert inv.commands == [1000.0], "the core clips the fallback to the power limits itself"
    assert "inverter:clamped" not in rec.records[0].faults
    # A core out of step with the guard (a bug, or setpoints that escaped the limits): the guard bites.
    loop.sp[0].discharge_max_w = 6000.0
    rec.records.clear()
    inv.commands.clear()
    with capture_logs() as logs:
        await run_cycles(loop, 4)
        inv.soc = 0.5  # the SOC is back: normal control resumes (the echo of the command is plausible)
        await run_cycles(loop, 4)
    assert max(inv.commands) <= 1000.0
    assert [r.battery_cmd_w for r in rec.records[:4]] == [1000.0] * 4, "the record shows what was written"
    assert all("inverter:clamped" in r.faults for r in rec.records[:4])
    assert all(r.mode in ("scm", "ramp") for r in rec.records[5:]), "the fallback did not latch"
    started = [e for e in logs if e["event"] == "fault_started" and e["fault"] == "inverter:clamped"]
    assert len(started) == 1 and "5900" in started[0]["detail"] and "1000" in started[0]["detail"]


async def test_the_shutdown_setpoint_passes_the_same_guard() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(_out_of_limits(0.0, shutdown_w=5900.0))
    await run_cycles(loop, 2)
    result = await loop.command_shutdown(loop.config.daemon.shutdown_power_w)
    assert inv.commands[-1] == 1000.0
    assert (result.requested_w, result.written_w, result.rule) == (5900.0, 1000.0, ClampRule.DISCHARGE_LIMIT)


async def test_a_live_edit_of_the_limits_moves_the_guard_with_it() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(_out_of_limits(900.0))
    inv.soc = None
    await run_cycles(loop, 1)
    cfg = loop.config
    loop.apply_config(
        cfg.model_copy(update={"battery": cfg.battery.model_copy(update={"discharge_power_max_w": 400.0})})
    )
    await run_cycles(loop, 1)
    assert inv.commands == [900.0, 400.0]


async def test_a_write_that_hangs_is_still_cut_by_the_deadline() -> None:
    loop, clock, pv, grid, inv, rec = make_loop()

    async def hang(watts: float) -> None:
        await asyncio.sleep(3600)

    inv.command_power = hang  # type: ignore[method-assign]
    cfg = loop.config
    loop.apply_config(
        cfg.model_copy(update={"daemon": cfg.daemon.model_copy(update={"read_timeout_s": 0.05})})
    )
    await run_cycles(loop, 1)
    assert "inverter-write" in rec.records[0].faults


class Held(FakeInverter):
    """An inverter whose readings carry the setpoint it holds: the last command, or another writer's."""

    held: float | None = None

    async def read_state(self) -> BatteryReading:
        return dataclasses.replace(await super().read_state(), setpoint_w=self.held)

    async def command_power(self, watts: float) -> None:
        await super().command_power(watts)
        self.held = watts


async def test_a_second_writer_is_seen_in_3_of_10_readings_and_then_nothing_is_written() -> None:
    from drivers.errors import DriverError

    clock = FakeClock()
    inner = Held(clock)
    guard = GuardedInverter(inner, LIMITS, soc_max_age_s=10.0, clock=clock.monotonic)
    for k in range(12):  # the inverter holds what was written: nothing seen
        await guard.command_power(100.0 + k)
        await guard.read_state()
    assert guard.foreign_writer is None
    for _ in range(2):  # another writer twice (within 10 readings): not yet
        await guard.command_power(200.0)
        inner.held = 777.0
        await guard.read_state()
    await guard.command_power(200.0)
    await guard.read_state()
    assert guard.foreign_writer is None
    await guard.command_power(200.0)
    inner.held = 777.0
    await guard.read_state()
    assert (
        guard.foreign_writer is not None and "777 W where this controller wrote 200 W" in guard.foreign_writer
    )
    writes = len(inner.commands)
    with pytest.raises(DriverError, match="another writer"):
        await guard.command_power(300.0)
    assert len(inner.commands) == writes, "nothing written once another writer was seen"
    await guard.command_power(0.0, shutdown=True)  # but the shutdown setpoint is
    assert inner.commands[-1] == 0.0


async def test_after_a_failed_write_the_setpoint_held_is_not_compared() -> None:
    clock = FakeClock()
    inner = Held(clock)
    guard = GuardedInverter(inner, LIMITS, soc_max_age_s=10.0, clock=clock.monotonic)
    await guard.command_power(500.0)
    inner.fail = True
    for _ in range(5):
        with pytest.raises(Exception, match="timeout"):
            await guard.command_power(600.0)
    inner.fail = False
    for _ in range(5):  # the inverter reverted by itself to 0 W meanwhile: not another writer
        inner.held = 0.0
        await guard.read_state()
    assert guard.foreign_writer is None
