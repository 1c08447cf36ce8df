"""The control loop under a fake clock and fake devices: schedule, validation, faults, live edits."""

from __future__ import annotations

import asyncio

import pytest
from structlog.testing import capture_logs

from config import Config, Strategy
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from controller.decision import Decision, NightPhase
from tests.fakes import FakeClock, FakeInverter, FakeMeter


class Recorder:
    def __init__(self) -> None:
        self.records: list[CycleRecord] = []
        self.overran: list[bool] = []

    def cycle(self, record: CycleRecord, decision: Decision) -> None:
        self.records.append(record)
        self.overran.append(record.overrun)


def make_loop(
    config: Config | None = None, strategy: Strategy | None = None
) -> tuple[ControlLoop, FakeClock, FakeMeter, FakeMeter, FakeInverter, Recorder]:
    if config is None:  # fakes hold their values still: no frozen-value detection unless a test wants it
        config = still_fakes(Config())
    if strategy is not None:  # the fake meters do not answer the battery: SCM where a test needs them not to
        config = config.model_copy(
            update={"setpoints": config.setpoints.model_copy(update={"strategy": strategy})}
        )
    clock = FakeClock()
    pv, grid, inv = FakeMeter(clock, 1000.0), FakeMeter(clock, 500.0), FakeInverter(clock)
    rec = Recorder()
    loop = ControlLoop(config, pv_meter=pv, grid_meter=grid, inverter=inv, clock=clock, sinks=[rec])
    return loop, clock, pv, grid, inv, rec


def still_fakes(base: Config) -> Config:
    """For fakes whose values do not follow physics: no staleness rule, no grid cross-check."""
    limits = base.daemon.limits.model_copy(update={"grid_response_w": 0.0})
    return base.model_copy(
        update={"daemon": base.daemon.model_copy(update={"stale_after_s": 1e9, "limits": limits})}
    )


async def run_cycles(loop: ControlLoop, n: int) -> None:
    """Run `n` more cycles."""
    await loop.run(asyncio.Event(), max_cycles=loop.stats.cycles + n)


async def test_cycles_run_on_a_fixed_grid_without_drift() -> None:
    loop, clock, pv, *_, rec = make_loop()
    pv.delay_s = 0.3  # every read takes 0.3 s of clock time: the schedule must not slide by it
    await run_cycles(loop, 5)
    assert clock.sleeps == [2.0, 4.0, 6.0, 8.0, 10.0]
    starts = [r.t_utc - clock.origin for r in rec.records]
    assert starts == [0.0, 2.0, 4.0, 6.0, 8.0]
    assert loop.stats.overruns == 0


async def test_an_overrun_is_counted_and_the_schedule_skips_ahead() -> None:
    loop, clock, pv, *_, rec = make_loop()
    await run_cycles(loop, 2)
    pv.delay_s = 5.0  # the third cycle (start 4 s) ends at 9 s: slots 6 and 8 are missed
    await run_cycles(loop, 1)
    pv.delay_s = 0.0
    await run_cycles(loop, 1)
    assert loop.stats.overruns == 1
    starts = [r.t_utc - clock.origin for r in rec.records]
    assert starts == [0.0, 2.0, 4.0, 10.0]


async def test_scm_command_from_measured_grid_pv_and_battery() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(strategy=Strategy.SCM)
    inv.power_w = 200.0  # discharging 200 W already; grid imports 500 W, PV gives 1000 W: load 1700 W
    await run_cycles(loop, 1)
    r = rec.records[0]
    assert (r.pv_w, r.grid_w, r.battery_w, r.load_w) == (1000.0, 500.0, 200.0, 1700.0)
    assert r.battery_cmd_w == 700.0 and r.mode == "scm"
    assert inv.commands == [700.0]


async def test_the_limiter_starts_from_the_grid_exchange_as_measured() -> None:
    """First cycle of the default strategy: SCM wants the grid at 0 W, it is at 500 W: the limiter ramps
    it from there instead of stepping (0.5 x 10 %/min of 6740 W = 11.23 W per 2 s cycle)."""
    loop, clock, pv, grid, inv, rec = make_loop()
    inv.power_w = 200.0
    await run_cycles(loop, 1)
    r = rec.records[0]
    fraction = Config().setpoints.ramp_control.limiter_rate_fraction
    assert r.mode == "ramp" and r.battery_cmd_w == pytest.approx(200.0 + fraction * 0.1 * 6740.0 * 2.0 / 60.0)


async def test_a_meter_that_stops_answering_gives_the_fallback_logged_once() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(strategy=Strategy.SCM)
    with capture_logs() as logs:
        await run_cycles(loop, 1)
        pv.fail = True
        await run_cycles(loop, 3)
        pv.fail = False
        await run_cycles(loop, 2)
    modes = [r.mode for r in rec.records]
    assert modes[1:4] == ["fallback"] * 3 and modes[4] == "scm"
    assert all(r.battery_cmd_w == 0.0 for r in rec.records[1:4])
    assert all("pv-meter" in r.faults for r in rec.records[1:4])
    started = [e for e in logs if e["event"] == "fault_started"]
    cleared = [e for e in logs if e["event"] == "fault_cleared"]
    assert [e["fault"] for e in started] == ["pv-meter"]
    assert [e["fault"] for e in cleared] == ["pv-meter"]
    assert len(inv.commands) == 6, "the fallback setpoint is still written every cycle"


async def test_implausible_and_garbage_values_are_not_trusted() -> None:
    loop, clock, pv, grid, inv, rec = make_loop()
    pv.power_w = 1e9
    inv.soc = 3.2
    await run_cycles(loop, 1)
    r = rec.records[0]
    assert r.pv_w is None and r.soc is None and r.mode == "fallback"
    assert "pv-meter:implausible" in r.faults and "inverter:soc" in r.faults


async def test_a_frozen_meter_is_detected() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(Config())
    grid.power_w = 812.0  # never moves: after stale_after_s (6 s) it is no longer trusted
    inv.follow = False
    await run_cycles(loop, 6)
    frozen = ["grid-meter:frozen" in r.faults for r in rec.records]
    assert frozen == [False, False, False, False, True, True]  # unchanged for more than 6 s from t = 8 s
    assert rec.records[-1].mode == "fallback"


async def test_an_inverter_write_failure_does_not_end_the_loop() -> None:
    loop, clock, pv, grid, inv, rec = make_loop()
    inv.fail = True
    await run_cycles(loop, 3)
    assert len(rec.records) == 3
    assert all("inverter-write" in r.faults and "inverter" in r.faults for r in rec.records)


async def test_a_device_that_hangs_is_cut_by_the_read_deadline() -> None:
    loop, clock, pv, grid, inv, rec = make_loop()

    async def hang() -> None:
        await asyncio.sleep(3600)

    pv.read_power = hang  # type: ignore[method-assign,assignment]
    cfg = loop.config
    loop.apply_config(
        cfg.model_copy(update={"daemon": cfg.daemon.model_copy(update={"read_timeout_s": 0.05})})
    )
    await run_cycles(loop, 1)
    assert rec.records[0].mode == "fallback"
    assert "no answer within 0.05 s" in str(loop._faults.active.get("pv-meter"))


async def test_a_live_edit_applies_at_the_next_cycle_boundary() -> None:
    loop, clock, pv, grid, inv, rec = make_loop()
    new_sp = loop.config.setpoints.model_copy(update={"fallback_power_w": -300.0})
    edits: list[Config | None] = [None, None, loop.config.model_copy(update={"setpoints": new_sp})]

    def take_edit() -> None:
        edit = edits.pop(0) if edits else None
        if edit is not None:
            loop.apply_config(edit)

    loop.before_cycle = take_edit
    pv.fail = True
    await run_cycles(loop, 4)
    assert [r.battery_cmd_w for r in rec.records] == [0.0, 0.0, -300.0, -300.0]


async def test_a_new_filter_window_keeps_the_night_state() -> None:
    paper = Config().setpoints.ramp_control.model_copy(update={"method": "paper"})
    loop, *_ = make_loop(Config().model_copy(update={"setpoints": Config().setpoints.model_copy(
        update={"ramp_control": paper})}))  # fmt: skip
    loop.state.record[0].night_phase = NightPhase.CHARGING
    sp = loop.config.setpoints.model_copy(update={"moving_average_window_s": 60.0})
    loop.apply_config(loop.config.model_copy(update={"setpoints": sp}))
    assert len(loop.state.ring) == 30 and loop.state.field("night_phase") == NightPhase.CHARGING


@pytest.mark.parametrize("strategy", list(Strategy))
async def test_every_strategy_runs_in_the_loop(strategy: Strategy) -> None:
    loop, *_, rec = make_loop()
    loop.apply_config(
        loop.config.model_copy(
            update={"setpoints": loop.config.setpoints.model_copy(update={"strategy": strategy})}
        )
    )
    await run_cycles(loop, 3)
    assert len(rec.records) == 3


async def test_an_inverter_is_frozen_only_when_its_power_ignores_a_moving_command() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(Config())
    inv.follow, inv.power_w = False, 1200.0  # reports the same power, whatever is commanded
    for grid_w in (100.0, 400.0, 700.0, 1000.0, 1300.0, 1600.0):  # the deficit, so the command, grows
        grid.power_w = grid_w
        await run_cycles(loop, 1)
    frozen = ["inverter:frozen" in r.faults for r in rec.records]
    assert frozen == [False, False, False, False, True, True]  # unchanged for more than 6 s while commanded


async def test_a_steady_inverter_following_a_steady_command_is_not_frozen() -> None:
    loop, clock, pv, grid, inv, rec = make_loop(Config())
    pv.power_w, grid.power_w = 0.0, 0.0  # a steady deficit: the command and the battery power hold still
    inv.power_w = 1500.0
    for _ in range(10):
        await run_cycles(loop, 1)
        grid.power_w = 1500.0 - (inv.power_w or 0.0)  # the load the battery covers stays 1500 W
    assert not any("inverter:frozen" in r.faults for r in rec.records)
    assert rec.records[-1].mode == "scm"
