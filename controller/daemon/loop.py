"""The control loop: every period, read every device, decide with the shared core, write, record.

Fixed phases per cycle (as OpenEMS's cycle worker): read the PV meter, the grid meter and the battery
inverter concurrently under one deadline; validate (plausible, not frozen: `controller.daemon.readings`);
decide with `controller.decision.decide`, the function the offline simulator runs too; write the battery
setpoint; record one telemetry row. Cycles are scheduled on a monotonic clock at start + k * period, so
they do not drift; a cycle that ends after the next start is an overrun: counted, logged, and the
schedule skips to the next slot in the future rather than bunching cycles.

No device fault ends the loop: a missing or implausible value becomes None, the core then gives its
defined fallback, and the fault is logged once when it starts and once when it clears.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import structlog

from config.schema import Config, Strategy
from controller import core
from controller.daemon.clock import Clock
from controller.daemon.curtailment import Curtailment
from controller.daemon.guard import Clamp, CommandLimits, GuardedInverter
from controller.daemon.readings import ReadingValidator
from controller.daemon.record import CycleRecord
from controller.daemon.shadow import ShadowInverter
from controller.daemon.units import UnitReport
from controller.decision import (
    CoreState,
    Decision,
    Measurements,
    decide,
)
from controller.planner.follow import Guidance, apply
from controller.ramps import Loop, RampWatch, SlidingWatch
from controller.timeutil import night_date, seconds_of_day, utc_offset_s
from drivers.protocols import BatteryInverter, PowerMeter

log = structlog.get_logger("vrfb_ems.loop")

T = TypeVar("T")

SHUTDOWN_WRITE_TIMEOUT_S = 3.0


class ForecastSource(Protocol):
    def cloudy_for(self, date: dt.date) -> bool | None: ...


class NoForecast:
    def cloudy_for(self, date: dt.date) -> bool | None:
        return None


class PlanGuide(Protocol):
    """The plan in force (`controller.daemon.plan.PlanService`), for strategy scm-rr-plan."""

    def guidance(self, t_utc: float) -> Guidance: ...


class Sink(Protocol):
    """What receives each cycle's record (telemetry, metrics, systemd): in-memory work only, no I/O."""

    def cycle(self, record: CycleRecord, decision: Decision) -> None: ...


class FaultLog:
    """Log a fault once when it starts and once when it clears, never every cycle."""

    def __init__(self) -> None:
        self.active: dict[str, str] = {}

    def update(self, current: dict[str, str]) -> None:
        for name, detail in current.items():
            if name not in self.active:
                log.warning("fault_started", fault=name, detail=detail)
        for name in self.active.keys() - current.keys():
            log.info("fault_cleared", fault=name)
        self.active = dict(current)


@dataclass
class LoopStats:
    cycles: int = 0
    overruns: int = 0
    last_cycle_ms: float = 0.0
    faults: dict[str, int] = field(default_factory=dict)


class ControlLoop:
    def __init__(
        self,
        config: Config,
        *,
        pv_meter: PowerMeter,
        grid_meter: PowerMeter,
        inverter: BatteryInverter,
        clock: Clock,
        forecast: ForecastSource | None = None,
        sinks: list[Sink] | None = None,
        before_cycle: Callable[[], None] | None = None,
        on_cycle_start: Callable[[], Awaitable[None]] | None = None,
        curtailment: Curtailment | None = None,
        plan: PlanGuide | None = None,
    ) -> None:
        self.pv_meter, self.grid_meter = pv_meter, grid_meter
        self.plan = plan  # scm-rr-plan: its guidance goes into the setpoint record each cycle
        # the PV inverter's limit (devices.pv_inverter): the core curtails only while this writes it
        self.curtailment = curtailment
        # Every write to the inverter, the shutdown setpoint included, passes this one guard.
        self.inverter = GuardedInverter(
            inverter,
            CommandLimits.from_battery(config.battery),
            soc_max_age_s=config.daemon.stale_after_s,
            clock=clock.monotonic,
        )
        self.clock = clock
        self.forecast: ForecastSource = forecast or NoForecast()
        self.sinks = sinks or []
        self.before_cycle = before_cycle
        self.on_cycle_start = on_cycle_start
        self.stats = LoopStats()
        self._faults = FaultLog()
        self._readings = ReadingValidator(config)
        self.config = config
        self.sp = _setpoints(config, curtail=self.curtailing)
        self._decision_s = seconds_of_day(config.setpoints.night_charge.decision_time)
        self.state = CoreState.fresh(config.setpoints.ring_samples)
        self.last_command_w: float = 0.0
        self._shadow = isinstance(inverter, ShadowInverter)  # `run --shadow`: nothing is ever written
        self._clock_failing = False
        self._foreign_logged = False
        self._grid_ramps = RampWatch()
        self._grid_sliding = SlidingWatch()
        self._limits = Loop.from_config(config)  # what bounds the battery: the causes of grid violations

    # --- configuration ---------------------------------------------------------------------------
    def apply_config(self, config: Config) -> None:
        """Take new setpoints at a cycle boundary; the filter restarts only if its window changed."""
        old_n = self.config.setpoints.ring_samples
        self.config = config
        self.sp = _setpoints(config, curtail=self.curtailing)
        self._decision_s = seconds_of_day(config.setpoints.night_charge.decision_time)
        self._readings.apply_config(config)
        self._limits = Loop.from_config(config)
        self.inverter.limits = CommandLimits.from_battery(config.battery)
        self.inverter.soc_max_age_s = config.daemon.stale_after_s
        for group in self._groups():
            group.apply_config(config)
        new_n = config.setpoints.ring_samples
        if new_n != old_n:
            self.state = self.state.with_ring(new_n)

    def _groups(self) -> list[UnitReport]:
        """The devices that are groups of units (`controller.daemon.units`)."""
        inverter = self.inverter.inner
        shadowed = getattr(inverter, "inner", None)  # run --shadow: the group is inside the ShadowInverter
        devices: tuple[object, ...] = (self.pv_meter, self.grid_meter, inverter, shadowed)
        return [d for d in devices if isinstance(d, UnitReport)]

    @property
    def curtailing(self) -> bool:
        """Whether the core may limit the PV: a PV inverter is written, and curtailment has not stopped."""
        return self.curtailment is not None and self.curtailment.active

    @property
    def period_s(self) -> float:
        return self.config.setpoints.control_period_s

    # --- the loop --------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event, max_cycles: int | None = None) -> None:
        """Run cycles until `stop` is set (or `max_cycles` ran); never raises for a device fault."""
        next_start = self.clock.monotonic()
        while not stop.is_set() and (max_cycles is None or self.stats.cycles < max_cycles):
            if self.on_cycle_start is not None:
                try:
                    await self.on_cycle_start()
                except Exception:  # a failing job must not stop the control of the battery
                    log.exception("cycle_start_job_failed")
            if self.before_cycle is not None:
                try:
                    self.before_cycle()  # the daemon takes live edits here (`apply_config`)
                except Exception:  # a live edit must never stop the control of the battery
                    log.exception("before_cycle_failed")
            period = self.period_s
            started = self.clock.monotonic()
            await self.run_cycle(started, lateness_s=max(0.0, started - next_start))
            next_start += period
            now = self.clock.monotonic()
            if now > next_start:
                missed = math.floor((now - next_start) / period) + 1
                self.stats.overruns += 1
                log.warning(
                    "cycle_overrun",
                    cycle_ms=round(self.stats.last_cycle_ms, 3),  # read, decide, write
                    total_ms=round((now - started) * 1000.0, 3),  # with the jobs, live edits and sinks
                    skipped=missed,
                )
                next_start += missed * period
            if not await self._sleep_or_stop(next_start, stop):
                # The clock could not sleep (the plant's control interface is down under the stepped
                # clock): wait a period of wall time instead of spinning, and restart the schedule from
                # the clock's present so that no backlog of periods is ticked through on recovery.
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), timeout=period)
                next_start = self.clock.monotonic()

    async def _sleep_or_stop(self, deadline: float, stop: asyncio.Event) -> bool:
        """False when the clock failed to sleep (logged once when it starts failing, once on recovery)."""
        sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
        stopper = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({sleeper, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (sleeper, stopper):
                if not task.done():
                    task.cancel()
            await asyncio.gather(sleeper, stopper, return_exceptions=True)
        error = None if sleeper.cancelled() else sleeper.exception()
        if error is not None:
            if not self._clock_failing:
                log.error("clock_failed", error=f"{type(error).__name__}: {error}")
            self._clock_failing = True
            return False
        if self._clock_failing and sleeper.done() and not sleeper.cancelled():
            log.info("clock_recovered")
            self._clock_failing = False
        return True

    async def run_cycle(self, started: float, lateness_s: float = 0.0) -> CycleRecord:
        wall0 = time.perf_counter()
        t_utc = self.clock.time()
        faults: dict[str, str] = {}
        deadline = self.config.daemon.read_timeout_s
        pv_r, grid_r, bat_r = await asyncio.gather(
            self._guard("pv-meter", self.pv_meter.read_power(), deadline, faults),
            self._guard("grid-meter", self.grid_meter.read_power(), deadline, faults),
            self._guard("inverter", self.inverter.read_state(), deadline, faults),
        )
        sent = None if self._shadow else self.last_command_w  # shadow: no command reached the inverter
        pv_w, grid_w, battery_w, soc, p_ch, p_dis = self._readings.validate(
            pv_r, grid_r, bat_r, started, sent, faults
        )
        load_w = None
        if pv_w is not None and grid_w is not None and battery_w is not None:
            load_w = grid_w + pv_w + battery_w

        t_local = t_utc + utc_offset_s(t_utc, self.config.site.tz)
        cloudy = self.forecast.cloudy_for(night_date(t_local, self._decision_s))
        measured = Measurements(pv_w, load_w, soc, p_ch, p_dis, battery_w)
        if self.plan is not None and self.config.setpoints.strategy == Strategy.SCM_RR_PLAN:
            # each cycle: a live edit or the end of curtailment rebuilds the record without it
            apply(self.sp, self.plan.guidance(t_utc))
        decision = decide(measured, self.state, self.sp, t_local, cloudy)
        self.state = decision.state
        command: float | None
        if self.inverter.foreign_writer is None:
            await self._guard(
                "inverter-write", self.inverter.command_power(decision.command_w), deadline, faults
            )
            clamp = self.inverter.last
            command = decision.command_w if clamp is None else clamp.written_w  # what the inverter was told
        else:  # another writer commands the inverter: this controller stays out of its way
            clamp, command = None, None
            faults["inverter:foreign-writer"] = self.inverter.foreign_writer
            if not self._foreign_logged:
                self._foreign_logged = True
                log.error("foreign_writer", device="inverter", detail=self.inverter.foreign_writer,
                          action="stopped commanding the inverter until the daemon restarts")  # fmt: skip
        if clamp is not None and clamp.bit:
            faults["inverter:clamped"] = clamp.describe()
        if self.curtailment is not None and self.curtailment.active:
            # the limit assumed the battery's command: none while another writer commands the battery
            limit = decision.pv_limit_w if command is not None else None
            await self.curtailment.cycle(limit, pv_w, faults)
            if not self.curtailment.active:  # stopped: the battery alone from the next cycle on
                self.sp = _setpoints(self.config, curtail=False)
        unit_cmd_w = None
        for group in self._groups():  # each unit's faults by its own name (inverter-2, inverter-2:frozen)
            faults.update(group.unit_faults())
            unit_cmd_w = group.unit_summary() or unit_cmd_w
        if command is not None:  # not commanding (a second writer): the readings' checks keep the last one
            self.last_command_w = command
        self._faults.update(faults)
        for name in faults:
            self.stats.faults[name] = self.stats.faults.get(name, 0) + 1

        cycle_ms = (time.perf_counter() - wall0) * 1000.0
        self.stats.cycles += 1
        self.stats.last_cycle_ms = cycle_ms
        sp = self.config.setpoints
        grid_violation = self._grid_ramps.update(
            t_utc, grid_w, self.config.site.pv.nameplate_w, sp.ramp_limit_pct_per_min,
            core.GAP_PERIODS * sp.control_period_s,
        )  # fmt: skip
        sliding = self._grid_sliding.update(
            t_utc, grid_w, battery_w, None if self._shadow else command, soc, p_ch, p_dis,
            nameplate_w=self.config.site.pv.nameplate_w, limit_pct_per_min=sp.ramp_limit_pct_per_min,
            loop=self._limits,
        )  # fmt: skip
        record = CycleRecord(
            t_utc=t_utc,
            pv_w=pv_w,
            load_w=load_w,
            grid_w=grid_w,
            battery_cmd_w=command,
            battery_w=battery_w,
            soc=soc,
            mode=decision.mode.label,
            reason=decision.reason.label,
            ramp_violation=decision.ramp_violation,
            ramp_controlled=decision.ramp_controlled,
            faults=tuple(sorted(faults)),
            cycle_ms=cycle_ms,
            p_charge_avail_w=p_ch,
            p_discharge_avail_w=p_dis,
            forecast_cloudy=cloudy,
            overrun=lateness_s > self.period_s,
            strategy=sp.strategy.value,
            grid_ramp_violation=grid_violation,
            grid_sliding_cause=sliding.cause,
            grid_sliding_event=sliding.new_event,
            unit_cmd_w=unit_cmd_w,
            pv_limit_w=None if self.curtailment is None else self.curtailment.limit_w,
        )
        for sink in self.sinks:
            try:
                sink.cycle(record, decision)
            except Exception:  # a broken sink must not stop the control of the battery
                log.exception("sink_failed", sink=type(sink).__name__)
        return record

    async def command_shutdown(self, watts: float, timeout_s: float = SHUTDOWN_WRITE_TIMEOUT_S) -> Clamp:
        """Write the shutdown setpoint through the guard, trying the device now whatever its reconnect
        backoff; raises what the write raises (or TimeoutError)."""
        _retry_now(self.inverter.inner)
        async with asyncio.timeout(timeout_s):
            await self.inverter.command_power(watts, shutdown=True)
        assert self.inverter.last is not None
        return self.inverter.last

    async def release_pv_limit(self) -> bool | None:
        """The shutdown's release of the PV inverter's limit; whether confirmed (None: no PV inverter)."""
        if self.curtailment is None:
            return None
        self.curtailment.inverter.driver.retry_now()
        released = await self.curtailment.release()
        if released:
            log.info("pv_limit_released", confirmed=True)
        else:
            log.error("pv_limit_release_unconfirmed", detail="the inverter's revert time drops the limit")
        return released

    async def _guard(self, name: str, call: Awaitable[T], limit_s: float, faults: dict[str, str]) -> T | None:
        try:
            async with asyncio.timeout(limit_s):
                return await call
        except TimeoutError:
            faults[name] = f"no answer within {limit_s:g} s"
        except Exception as exc:  # translated device errors, and anything a driver let through
            faults[name] = f"{type(exc).__name__}: {exc}"
        return None


def _retry_now(device: object) -> None:
    """Clear the reconnect backoff of every driver inside `device` (a driver, an inverter on one, a shadow
    or a guard around one, a group of units)."""
    retry = getattr(getattr(device, "driver", None), "retry_now", None)
    if callable(retry):
        retry()
    inner = getattr(device, "inner", None)
    if inner is not None:
        _retry_now(inner)
    for unit in getattr(device, "units", ()):
        _retry_now(getattr(unit, "guard", None))


def _setpoints(config: Config, *, curtail: bool = False) -> object:
    """The core's setpoints of `config`, with the SOC register's resolution of its inverters' map; with
    `curtail` the core limits the PV (devices.pv_inverter, written by `controller.daemon.curtailment`)."""
    from controller.decision import for_core, setpoint_record
    from drivers.devices import soc_register_resolution

    pv_inverter = config.devices.pv_inverter if curtail else None
    record = setpoint_record(config.setpoints, config.battery, config.site, pv_inverter)
    record[0]["soc_step"] = soc_register_resolution(config.devices.inverters()[0].map) or 0.0
    return for_core(record)
