"""The commissioning run: step the battery inverter, sample it and the grid meter, always end at 0 W.

The plan: 0 W (the baseline), a charge step of -W, 0 W, a discharge step of +W, each held `hold_s`
seconds; then 0 W again. Every write passes the daemon's last guard (`GuardedInverter`: power limits and
the SOC window) and is refreshed within the inverter's revert timeout by the driver's keep-alive; every
read and write has a deadline. Whatever ends the run (the last hold, an error, a stop request: SIGINT or
SIGTERM), `commission` commands 0 W before it returns, retrying until `REVERT_DEADLINE_S`; if even that
fails, the inverter falls back to 0 W by itself after its revert timeout.

Before the first write it reads both devices once and refuses (nothing written) a SOC at either end of
the window or an inverter that cannot take the step now.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from config.schema import Battery
from controller.commissioning.analysis import Sample, StepResponse, analyse_step
from controller.daemon.guard import GuardedInverter
from drivers.errors import DriverError
from drivers.protocols import BatteryReading, MeterReading, PowerMeter

__all__ = [
    "REVERT_DEADLINE_S",
    "SAMPLE_S",
    "CommissionError",
    "Outcome",
    "Plan",
    "Segment",
    "commission",
]

SAMPLE_S = 0.1  # one reading of the inverter and the grid meter this often
REVERT_DEADLINE_S = 10.0  # keep trying to command 0 W this long at the end
REVERT_RETRY_S = 0.25


class CommissionError(Exception):
    """The run cannot go on (or cannot start): one line that says why."""


@dataclass(frozen=True, slots=True)
class Plan:
    step_w: float  # [W, > 0]
    hold_s: float  # each command is held this long [s]
    sample_s: float = SAMPLE_S

    def segments(self) -> list[tuple[str, float]]:
        """(name, command [W, + = discharge]) in order."""
        return [("baseline", 0.0), ("charge", -self.step_w), ("rest", 0.0), ("discharge", self.step_w)]


@dataclass
class Segment:
    name: str
    command_w: float
    samples: list[Sample] = field(default_factory=list)


@dataclass
class Outcome:
    """How a run ended: the holds measured, and why it stopped early (None: it ran to the end)."""

    plan: Plan
    segments: list[Segment] = field(default_factory=list)
    error: str | None = None  # why it stopped early
    stopped: bool = False  # a stop request (SIGINT, SIGTERM) ended it
    revert_error: str | None = None  # None: 0 W was commanded at the end
    first: tuple[BatteryReading, MeterReading] | None = None  # the readings before any write

    @property
    def complete(self) -> bool:
        return self.error is None and not self.stopped and len(self.segments) == len(self.plan.segments())

    def steps(self) -> list[StepResponse]:
        """The charge and discharge steps, measured against the hold before each (complete runs only)."""
        if not self.complete:
            return []
        s = self.segments
        hold = self.plan.hold_s
        return [
            analyse_step(s[i].name, s[i - 1].command_w, s[i].command_w, hold, s[i - 1].samples, s[i].samples)
            for i in (1, 3)
        ]

    @property
    def offset_w(self) -> float | None:
        """The battery's reading at 0 W (the baseline's steady state): its standby draw, or an offset."""
        return self.steps()[0].before_battery_w if self.complete else None


class _Stopped(Exception):
    pass


async def _read(
    inverter: GuardedInverter, grid: PowerMeter, timeout_s: float
) -> tuple[BatteryReading, MeterReading]:
    try:
        async with asyncio.timeout(timeout_s):
            bat, meter = await asyncio.gather(inverter.read_state(), grid.read_power())
    except TimeoutError:
        what = "reading the inverter and the grid meter"
        raise CommissionError(f"{what}: no answer within {timeout_s:g} s") from None
    if bat.power_w is None:
        raise CommissionError("the inverter reports no battery power: the step response cannot be measured")
    if meter.power_w is None:
        raise CommissionError("the grid meter reports no power")
    return bat, meter


async def _command(inverter: GuardedInverter, watts: float, timeout_s: float) -> None:
    try:
        async with asyncio.timeout(timeout_s):
            await inverter.command_power(watts)
    except TimeoutError:
        raise CommissionError(f"commanding {watts:+.0f} W: no answer within {timeout_s:g} s") from None
    clamp = inverter.last
    if clamp is not None and clamp.bit:
        raise CommissionError(f"the last guard cut the command: {clamp.describe()}")


def precheck(bat: BatteryReading, step_w: float, battery: Battery) -> None:
    """Refuse, before any write, a step that the guard or the inverter would cut."""
    soc = bat.soc
    if soc is not None and soc <= battery.soc_min:
        raise CommissionError(
            f"SOC {100 * soc:.0f} % is at or below battery.soc_min ({100 * battery.soc_min:.0f} %): "
            "the discharge step would be refused; charge the battery first"
        )
    if soc is not None and soc >= battery.soc_max:
        raise CommissionError(
            f"SOC {100 * soc:.0f} % is at or above battery.soc_max ({100 * battery.soc_max:.0f} %): "
            "the charge step would be refused; discharge the battery first"
        )
    for what, avail in (("charge", bat.available_charge_w), ("discharge", bat.available_discharge_w)):
        if avail is not None and avail < step_w:
            raise CommissionError(
                f"the inverter can {what} only {avail:.0f} W now (step {step_w:.0f} W): give a smaller --step"
            )


async def commission(
    inverter: GuardedInverter,
    grid: PowerMeter,
    plan: Plan,
    battery: Battery,
    stop: asyncio.Event,
    *,
    io_timeout_s: float,
    clock: Callable[[], float] = time.monotonic,
    report: Callable[[str], None] = lambda line: None,
) -> Outcome:
    """Run `plan`; whatever happens, command 0 W before returning. Never raises for a device fault.

    `clock` must be the clock of the readings' `t_monotonic_s` (time.monotonic for the drivers).
    """
    out = Outcome(plan)
    wrote = False
    try:
        out.first = await _read(inverter, grid, io_timeout_s)
        precheck(out.first[0], plan.step_w, battery)
        for name, target in plan.segments():
            if stop.is_set():
                raise _Stopped
            report(f"{name:<9} {target:+6.0f} W for {plan.hold_s:g} s")
            segment = Segment(name, target)
            out.segments.append(segment)
            t0 = clock()
            wrote = True
            await _command(inverter, target, io_timeout_s)
            await _hold(inverter, grid, segment, t0, plan, stop, io_timeout_s, clock)
    except _Stopped:
        out.stopped = True
    except (CommissionError, DriverError) as exc:  # a driver error names its device
        out.error = str(exc)
    except Exception as exc:  # anything a driver let through
        out.error = f"{type(exc).__name__}: {exc}"
    finally:
        if wrote:  # from the first write on; a refusal before it leaves the inverter as it was
            out.revert_error = await revert_to_zero(inverter, io_timeout_s)
    return out


async def _hold(
    inverter: GuardedInverter,
    grid: PowerMeter,
    segment: Segment,
    t0: float,
    plan: Plan,
    stop: asyncio.Event,
    io_timeout_s: float,
    clock: Callable[[], float],
) -> None:
    """Sample until the hold ends; refresh the command each sample (the driver writes it only when due)."""
    end = t0 + plan.hold_s
    next_at = t0
    while True:
        bat, meter = await _read(inverter, grid, io_timeout_s)
        assert bat.power_w is not None and meter.power_w is not None
        segment.samples.append(Sample(bat.t_monotonic_s - t0, bat.power_w, meter.power_w))
        now = clock()
        if now >= end:
            return
        next_at = max(next_at + plan.sample_s, now)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(min(next_at, end) - now):
                await stop.wait()
        if stop.is_set():
            raise _Stopped
        await _command(inverter, segment.command_w, io_timeout_s)  # the keep-alive


async def revert_to_zero(inverter: GuardedInverter, io_timeout_s: float) -> str | None:
    """Command 0 W, retrying until `REVERT_DEADLINE_S`; None once done, else the last error."""
    deadline = time.monotonic() + REVERT_DEADLINE_S
    error = "not tried"
    while True:
        try:
            async with asyncio.timeout(io_timeout_s):
                await inverter.command_power(0.0)
            return None
        except TimeoutError:
            error = f"no answer within {io_timeout_s:g} s"
        except Exception as exc:  # whatever the fault, try again until the deadline
            error = f"{type(exc).__name__}: {exc}"
        if time.monotonic() + REVERT_RETRY_S >= deadline:
            return error
        await asyncio.sleep(REVERT_RETRY_S)
