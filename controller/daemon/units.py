"""Several devices in one role, seen by the control loop as one: `MeterGroup` is a PowerMeter (the PV
meters summed, or the grid meters of the phases), `InverterGroup` a BatteryInverter (the battery's units).

The loop reads, decides and writes as for one device; a group reads its units concurrently, each under
its own deadline (`UNIT_DEADLINE_FRACTION` of `daemon.read_timeout_s`, so one silent unit never costs the
others the cycle), checks each unit as the loop checks a device (`ReadingValidator.check_power`: plausible,
not frozen) and names the faults of each unit by the unit's name (``inverter-2``, ``inverter-2:frozen``,
``inverter-2-write``); the loop takes them in with `UnitReport.unit_faults` and logs each once when it
starts and once when it clears.

A meter group's total needs every unit: one meter missing makes the total missing (the loop's fault for the
role, e.g. ``pv-meter``, and the core's fallback for a missing value).

An inverter group takes a unit out of service for the cycle when it did not answer, answered a power that
is implausible or frozen, gave no valid SOC, or refused its last write. With `devices.on_unit_fault:
redistribute` the others carry the command within their limits (the battery's SOC and available power are
those of the units in service: `controller.units`); with `fallback` a unit out makes the battery's reading
missing, so the core gives its fallback command, which the units in service share. Each unit's command
passes its own `GuardedInverter` (the unit's limits and the SOC rule on its own reading), after the loop's
guard cut the total to the battery's limits; every unit in service is commanded every cycle, so its
driver's keep-alive refreshes it before its revert timeout. A unit out that still answers is commanded
0 W; one that does not answer is left to its own revert timeout (a write would only wait for it).

The battery power of a unit that does not answer is taken as its last command until its revert timeout
has passed since its last accepted write, then 0 W: the load the loop derives from the battery power
stays right while the unit winds down by itself.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, runtime_checkable

from config.schema import Config, InverterUnit, MeterUnit
from controller.daemon.guard import CommandLimits, GuardedInverter
from controller.daemon.readings import ReadingValidator
from controller.units import (
    UnitCapacity,
    combined_available,
    combined_soc,
    split_by_available,
    split_per_phase,
    unit_available,
)
from drivers.errors import DeviceUnavailable, InvalidValue
from drivers.protocols import BatteryInverter, BatteryReading, MeterReading, PowerMeter

__all__ = ["UNIT_DEADLINE_FRACTION", "InverterGroup", "MeterGroup", "UnitReport"]

UNIT_DEADLINE_FRACTION = 0.8  # of daemon.read_timeout_s: a unit's read or write, inside the loop's deadline
UNPLACED_TOLERANCE_W = 1.0  # a total the units could not take by more than this is reported

T = TypeVar("T")


@runtime_checkable
class UnitReport(Protocol):
    """What a group tells the loop besides the Protocol of its role."""

    def unit_faults(self) -> dict[str, str]:
        """The faults of the units in the latest read and write, by fault name (as the loop's)."""
        ...

    def unit_summary(self) -> str | None:
        """The units' commands of the latest write, for telemetry (``inverter-1=1667,inverter-2=out``)."""
        ...

    def apply_config(self, config: Config) -> None:
        """A live edit: the battery's limits and SOC window, from the next cycle on."""
        ...


async def _timed(call: Awaitable[T], limit_s: float, name: str, faults: dict[str, str]) -> T | None:
    """`call` under a deadline; None with the fault in `faults` (as the loop words its own)."""
    try:
        async with asyncio.timeout(limit_s):
            return await call
    except TimeoutError:
        faults[name] = f"no answer within {limit_s:g} s"
    except Exception as exc:  # translated device errors, and anything a driver let through
        faults[name] = f"{type(exc).__name__}: {exc}"
    return None


class MeterGroup:
    """A PowerMeter of several meters of one role: the sum of their powers and counters.

    Parameters
    ----------
    role : ``pv_meter`` or ``grid_meter`` (the plausibility bounds of the role).
    units : each unit's configuration (named) and its meter.
    config : the site configuration (plausibility limits, deadline).
    clock : the loop's monotonic clock [s].
    """

    def __init__(
        self,
        role: str,
        units: Sequence[tuple[MeterUnit, PowerMeter]],
        config: Config,
        clock: Callable[[], float],
    ) -> None:
        self.role = role
        self.units = list(units)
        self.config = config
        self._clock = clock
        self._validator = ReadingValidator(config)
        self._faults: dict[str, str] = {}
        self._phases: dict[str, float] | None = None

    def __repr__(self) -> str:
        return f"MeterGroup({', '.join(str(u.name) for u, _ in self.units)})"

    def _bounds(self, unit: MeterUnit) -> tuple[float, float]:
        lim = self.config.daemon.limits
        if self.role == "pv_meter":
            nameplate = unit.nameplate_w or self.config.site.pv.nameplate_w
            return lim.pv_w_min, lim.pv_w_max_factor * nameplate
        return -lim.grid_w_abs_max, lim.grid_w_abs_max

    async def read_power(self) -> MeterReading:
        """The sum of every unit's reading; DeviceUnavailable or InvalidValue when a unit gives none."""
        faults: dict[str, str] = {}
        self._faults = faults
        self._phases = None
        limit = UNIT_DEADLINE_FRACTION * self.config.daemon.read_timeout_s
        readings = await asyncio.gather(
            *(_timed(meter.read_power(), limit, str(unit.name), faults) for unit, meter in self.units)
        )
        now = self._clock()
        powers: list[float] = []
        for (unit, _), reading in zip(self.units, readings, strict=True):
            lo, hi = self._bounds(unit)
            value = self._validator.check_power(str(unit.name), reading, lo, hi, now, faults)
            if value is not None:
                powers.append(value)
        missing = [str(u.name) for u, _ in self.units if str(u.name) in faults]
        if missing:
            error = DeviceUnavailable if any(r is None for r in readings) else InvalidValue
            raise error("no total without " + "; ".join(f"{n} ({faults[n]})" for n in missing))
        good = [r for r in readings if r is not None]
        self._phases = {str(u.phase): p for (u, _), p in zip(self.units, powers, strict=True) if u.phase}
        return MeterReading(
            power_w=math.fsum(powers),
            energy_import_wh=_sum_or_none(r.energy_import_wh for r in good),
            energy_export_wh=_sum_or_none(r.energy_export_wh for r in good),
            t_monotonic_s=min(r.t_monotonic_s for r in good),
            t_utc=min(r.t_utc for r in good),
        )

    def phase_powers(self) -> dict[str, float] | None:
        """Each phase's power of the latest read [W] (meters with a phase), None after a failed read."""
        return None if self._phases is None else dict(self._phases)

    def unit_faults(self) -> dict[str, str]:
        return dict(self._faults)

    def unit_summary(self) -> str | None:
        return None

    def apply_config(self, config: Config) -> None:
        self.config = config
        self._validator.apply_config(config)

    async def close(self) -> None:
        for _, meter in self.units:
            close = getattr(meter, "close", None)
            if close is not None:
                try:
                    await close()
                except Exception:  # closing the others matters more
                    continue


def _sum_or_none(values: Any) -> float | None:
    items = list(values)
    return None if not items or any(v is None for v in items) else math.fsum(items)


@dataclass
class _Unit:
    """One inverter unit: its configuration, its guarded driver, and what the group knows of it."""

    spec: InverterUnit
    guard: GuardedInverter
    charge_max_w: float
    discharge_max_w: float
    share: float
    reading: BatteryReading | None = None
    answered: bool = False  # it answered the latest read
    power_w: float | None = None  # its validated battery power of the latest read [W]
    in_service: bool = False
    write_failed: bool = False  # its latest write failed: out until a write succeeds again
    command_w: float = 0.0  # its latest command accepted [W]
    accepted_at: float | None = None  # loop clock of that write [s]
    summary: str = field(default="out")

    @property
    def name(self) -> str:
        return str(self.spec.name)


class InverterGroup:
    """A BatteryInverter of several units on one battery or on several (`devices.soc_source`).

    Parameters
    ----------
    units : each unit's configuration (named) and its inverter (a driver, not yet guarded).
    config : the site configuration (battery, devices settings, limits, deadline).
    clock : the loop's monotonic clock [s].
    revert_s : the units' revert timeout [s] (the estimate of a silent unit's power).
    phase_grid : the grid power of each phase in this cycle [W], for `devices.split: per-phase`.
    """

    def __init__(
        self,
        units: Sequence[tuple[InverterUnit, BatteryInverter]],
        config: Config,
        clock: Callable[[], float],
        *,
        revert_s: float,
        phase_grid: Callable[[], dict[str, float] | None] | None = None,
    ) -> None:
        self.config = config
        self._clock = clock
        self.revert_s = revert_s
        self._phase_grid = phase_grid
        self._validator = ReadingValidator(config)
        self._faults: dict[str, str] = {}
        self.units: list[_Unit] = []
        n = len(units)
        shares = [u.capacity_share if u.capacity_share is not None else 1.0 / n for u, _ in units]
        for (spec, inverter), share in zip(units, shares, strict=True):
            charge, discharge = spec.limits_w(config.battery, n)
            guard = GuardedInverter(inverter, self._limits(charge, discharge), soc_max_age_s=
                                    config.daemon.stale_after_s, clock=clock)  # fmt: skip
            self.units.append(_Unit(spec, guard, charge, discharge, share))

    def __repr__(self) -> str:
        return f"InverterGroup({', '.join(u.name for u in self.units)})"

    def _limits(self, charge_w: float, discharge_w: float) -> CommandLimits:
        b = self.config.battery
        return CommandLimits(charge_w, discharge_w, b.soc_min, b.soc_max)

    @property
    def _deadline_s(self) -> float:
        return UNIT_DEADLINE_FRACTION * self.config.daemon.read_timeout_s

    # -- read ------------------------------------------------------------------------------------------

    async def read_state(self) -> BatteryReading:
        """The battery as the units in service see it; DeviceUnavailable when none is in service (or, with
        `on_unit_fault: fallback`, when any unit is out)."""
        faults: dict[str, str] = {}
        self._faults = faults
        readings = await asyncio.gather(
            *(_timed(u.guard.read_state(), self._deadline_s, u.name, faults) for u in self.units)
        )
        now = self._clock()
        lim = self.config.daemon.limits
        for u, reading in zip(self.units, readings, strict=True):
            u.reading, u.answered = reading, reading is not None
            bound = lim.battery_w_abs_max_factor * max(u.charge_max_w, u.discharge_max_w)
            u.power_w = self._validator.check_power(u.name, reading, -bound, bound, now, faults, u.command_w)
            soc = None if reading is None else reading.soc
            if reading is not None and (soc is None or not 0.0 <= soc <= 1.0):
                faults[f"{u.name}:soc"] = f"no valid SOC ({soc!r})"
            if u.guard.foreign_writer is not None:  # another writer commands it: out, and never written
                faults[f"{u.name}:foreign-writer"] = u.guard.foreign_writer
            u.in_service = (
                u.power_w is not None
                and soc is not None
                and 0.0 <= soc <= 1.0
                and not u.write_failed
                and u.name not in faults
                and u.guard.foreign_writer is None
            )
        serving = [u for u in self.units if u.in_service]
        out = [u.name for u in self.units if not u.in_service]
        if not serving:
            raise DeviceUnavailable(f"no battery inverter unit in service ({', '.join(out)} out)")
        if out and self.config.devices.on_unit_fault == "fallback":
            raise DeviceUnavailable(f"{', '.join(out)} out of service (devices.on_unit_fault: fallback)")
        source = self.config.devices.soc_source
        soc = combined_soc([u.reading.soc if u.reading else None for u in serving],
                           [u.share for u in serving], source)  # fmt: skip
        charge = [unit_available(u.reading.available_charge_w if u.reading else None, u.charge_max_w)
                  for u in serving]  # fmt: skip
        discharge = [unit_available(u.reading.available_discharge_w if u.reading else None, u.discharge_max_w)
                     for u in serving]  # fmt: skip
        used = [u.reading for u in serving if u.reading is not None]
        return BatteryReading(
            soc=soc,
            power_w=math.fsum(self._power_estimate(u, now) for u in self.units),
            status=None,
            available_charge_w=combined_available(charge, [u.charge_max_w for u in serving], source),
            available_discharge_w=combined_available(discharge, [u.discharge_max_w for u in serving], source),
            t_monotonic_s=min(r.t_monotonic_s for r in used),
            t_utc=min(r.t_utc for r in used),
        )

    def _power_estimate(self, u: _Unit, now: float) -> float:
        """A unit's battery power [W]: measured; else its last command while it may still follow it."""
        if u.power_w is not None:
            return u.power_w
        if u.accepted_at is not None and now - u.accepted_at < self.revert_s:
            return u.command_w
        return 0.0

    # -- write -----------------------------------------------------------------------------------------

    def split(self, total_w: float) -> list[float]:
        """Each unit's share of `total_w` [W] by the latest read (0 for a unit out of service)."""
        capacities = []
        for u in self.units:
            r = u.reading
            if not u.in_service or r is None:
                capacities.append(UnitCapacity(0.0, 0.0, u.spec.phase))
                continue
            capacities.append(UnitCapacity(unit_available(r.available_charge_w, u.charge_max_w),
                                           unit_available(r.available_discharge_w, u.discharge_max_w),
                                           u.spec.phase))  # fmt: skip
        if self.config.devices.split == "per-phase":
            return split_per_phase(total_w, capacities, self._phase_net())
        return split_by_available(total_w, capacities)

    def _phase_net(self) -> dict[str, float] | None:
        """Per phase, what it would import without the battery [W]: its grid power + the units' power."""
        grid = self._phase_grid() if self._phase_grid is not None else None
        if grid is None:
            return None
        now = self._clock()
        net = dict(grid)
        for u in self.units:
            if u.spec.phase is not None and u.spec.phase in net:
                net[u.spec.phase] += self._power_estimate(u, now)
        return net

    async def command_power(self, watts: float) -> None:
        """Split `watts` [W, + = discharge] across the units in service and write each through its guard;
        0 W to a unit out that answers. DeviceUnavailable when no write got through."""
        shares = self.split(watts)
        calls: list[tuple[_Unit, float]] = []
        for u, share in zip(self.units, shares, strict=True):
            if u.in_service:
                calls.append((u, share))
            elif u.answered and u.guard.foreign_writer is None:
                calls.append((u, 0.0))
            else:
                u.summary = "out"
        faults = self._faults
        await asyncio.gather(
            *(_timed(u.guard.command_power(w), self._deadline_s, f"{u.name}-write", faults) for u, w in calls)
        )
        now = self._clock()
        accepted, placed = 0, 0.0
        for u, _ in calls:
            clamp = u.guard.last
            if f"{u.name}-write" in faults or clamp is None:
                u.write_failed = True
                u.summary = "failed"
                continue
            accepted += 1
            u.write_failed = False
            u.command_w, u.accepted_at = clamp.written_w, now
            if u.in_service:
                placed += clamp.written_w
                u.summary = f"{clamp.written_w:.0f}"
            else:
                u.summary = "out"
            if clamp.bit:
                faults[f"{u.name}:clamped"] = clamp.describe()
        if abs(watts - placed) > UNPLACED_TOLERANCE_W:
            faults["inverter:unplaced"] = f"{watts:.0f} W commanded, the units in service take {placed:.0f} W"
        if calls and not accepted:
            raise DeviceUnavailable(f"no unit took the command ({', '.join(u.name for u, _ in calls)})")

    # -- the loop's view -------------------------------------------------------------------------------

    def unit_faults(self) -> dict[str, str]:
        return dict(self._faults)

    def unit_summary(self) -> str | None:
        return ",".join(f"{u.name}={u.summary}" for u in self.units)

    def apply_config(self, config: Config) -> None:
        self.config = config
        self._validator.apply_config(config)
        n = len(self.units)
        for u in self.units:
            u.charge_max_w, u.discharge_max_w = u.spec.limits_w(config.battery, n)
            u.guard.limits = self._limits(u.charge_max_w, u.discharge_max_w)
            u.guard.soc_max_age_s = config.daemon.stale_after_s

    async def close(self) -> None:
        for u in self.units:
            close = getattr(u.guard.inner, "close", None)
            if close is not None:
                try:
                    await close()
                except Exception:  # closing the others matters more
                    continue
