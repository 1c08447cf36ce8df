"""The last guard on every write: what reaches the battery inverter is within the configured power
limits and the SOC rule, whatever computed it.

The daemon never holds the raw inverter: the control loop wraps it in a `GuardedInverter`, and every
write goes through its `command_power`: the cycle's command (normal, ramp, night charge, fallback), the
shutdown setpoint, and so the driver's keep-alive too (the driver re-sends the last value it was given).
The decision core clips its commands already; this guard is the independent second line, for a
configuration that escaped validation, a bug in the core or a path that bypasses it.

The rule (`clamp_command`, pure):
- a value that is not finite becomes 0 W;
- a discharge is refused (0 W) when the SOC is at or below `soc_min`, a charge when it is at or above
  `soc_max`, as the core does; the SOC is that of the inverter's latest reading, if younger than
  `daemon.stale_after_s`; without one only the power limits apply;
- a discharge is cut to `battery.discharge_power_max_w`, a charge to `battery.charge_power_max_w`.

The guard also watches for a second writer: each reading carries the setpoint the inverter holds, and
after a write that went through it must hold what was written. When it holds something else
(`FOREIGN_SEEN` of the last `FOREIGN_OF` readings, beyond `foreign_tolerance_w`: a writer slower than
the control period is caught too), somebody else commands the inverter:
`foreign_writer` says so, latched for the rest of the run, and the guard refuses every further command
(`ForeignWriter`) but the shutdown setpoint: two controllers fighting over one battery is the one thing
worse than none.

The guard does not log: the loop reports a clamp as the fault `inverter:clamped` and a second writer as
`inverter:foreign-writer` (each logged once when it starts and once when it clears, counted on
/metrics), the shutdown as `shutdown_setpoint_written` with the requested and the written value.
"""

from __future__ import annotations

import collections
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

from config.schema import Battery
from drivers.errors import DriverError
from drivers.protocols import BatteryInverter, BatteryReading

FOREIGN_SEEN, FOREIGN_OF = 3, 10  # readings of the last FOREIGN_OF that show another setpoint than written
FOREIGN_TOLERANCE_MIN_W = 5.0  # beyond the register's resolution ...
FOREIGN_TOLERANCE_SHARE = 0.01  # ... or this share of the larger power limit (a SunSpec rate's step)


class ForeignWriter(DriverError):
    """Another writer commands this inverter: this controller stopped commanding it."""


def foreign_tolerance_w(limits: CommandLimits) -> float:
    return max(
        FOREIGN_TOLERANCE_MIN_W, FOREIGN_TOLERANCE_SHARE * max(limits.charge_max_w, limits.discharge_max_w)
    )


class ClampRule(enum.StrEnum):
    """Which rule cut a command (NONE: it passed unchanged)."""

    NONE = "none"
    NOT_FINITE = "not finite"
    DISCHARGE_LIMIT = "discharge limit"
    CHARGE_LIMIT = "charge limit"
    SOC_LOW = "SOC at the window's lower end"
    SOC_HIGH = "SOC at the window's upper end"


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """What an inverter may be told: power limits [W, >= 0] and the SOC window [0..1]."""

    charge_max_w: float
    discharge_max_w: float
    soc_min: float
    soc_max: float

    @classmethod
    def from_battery(cls, battery: Battery) -> CommandLimits:
        b = battery
        return cls(b.charge_power_max_w, b.discharge_power_max_w, b.soc_min, b.soc_max)


@dataclass(frozen=True, slots=True)
class Clamp:
    """One write through the guard: what was asked, what was written, and the rule that cut it."""

    requested_w: float
    written_w: float
    rule: ClampRule
    soc: float | None

    @property
    def bit(self) -> bool:
        return self.rule is not ClampRule.NONE

    def describe(self) -> str:
        soc = "unknown" if self.soc is None else f"{self.soc:.3f}"
        return f"requested {self.requested_w:g} W, wrote {self.written_w:g} W ({self.rule.value}; SOC {soc})"


def clamp_command(watts: float, soc: float | None, limits: CommandLimits) -> tuple[float, ClampRule]:
    """The command that may reach the inverter [W, + = discharge], and the rule that cut it."""
    if not math.isfinite(watts):
        return 0.0, ClampRule.NOT_FINITE
    if watts > 0.0:
        if soc is not None and soc <= limits.soc_min:
            return 0.0, ClampRule.SOC_LOW
        if watts > limits.discharge_max_w:
            return limits.discharge_max_w, ClampRule.DISCHARGE_LIMIT
    elif watts < 0.0:
        if soc is not None and soc >= limits.soc_max:
            return 0.0, ClampRule.SOC_HIGH
        if -watts > limits.charge_max_w:
            return -limits.charge_max_w, ClampRule.CHARGE_LIMIT
    return watts + 0.0, ClampRule.NONE  # + 0.0: never a negative zero on the wire


class GuardedInverter:
    """A BatteryInverter whose every command passes `clamp_command` first.

    `limits` may be replaced at any time (a live edit of the battery section); `last` is the latest write.
    """

    def __init__(
        self,
        inverter: BatteryInverter,
        limits: CommandLimits,
        *,
        soc_max_age_s: float,
        clock: Callable[[], float],
    ) -> None:
        self.inner = inverter
        self.limits = limits
        self.soc_max_age_s = soc_max_age_s
        self._clock = clock
        self._reading: BatteryReading | None = None
        self.last: Clamp | None = None
        self._held: float | None = None  # what the inverter holds after our last write that went through
        self._seen: collections.deque[bool] = collections.deque(maxlen=FOREIGN_OF)  # True: a mismatch
        self.foreign_writer: str | None = None  # why another writer is taken to command it; latched

    def __repr__(self) -> str:
        return f"GuardedInverter({self.inner!r})"

    @property
    def soc(self) -> float | None:
        """The SOC of the latest reading, if it is fresh enough to act on."""
        r = self._reading
        if r is None or r.soc is None or self._clock() - r.t_monotonic_s > self.soc_max_age_s:
            return None
        return r.soc

    async def read_state(self) -> BatteryReading:
        reading = await self.inner.read_state()
        self._reading = reading
        self._watch(reading.setpoint_w)
        return reading

    def _watch(self, held: float | None) -> None:
        want = self._held
        if held is None or want is None or self.foreign_writer is not None:
            return
        self._seen.append(abs(held - want) > foreign_tolerance_w(self.limits))
        if self._seen[-1] and sum(self._seen) >= FOREIGN_SEEN:
            self.foreign_writer = (
                f"the inverter holds a setpoint of {held:g} W where this controller wrote {want:g} W "
                f"({sum(self._seen)} of its last {len(self._seen)} readings): another writer commands it"
            )

    async def command_power(self, watts: float, *, shutdown: bool = False) -> None:
        """Write `watts` within the limits; `ForeignWriter` (nothing written) once another writer was seen,
        unless this is the `shutdown` setpoint."""
        if self.foreign_writer is not None and not shutdown:
            raise ForeignWriter(self.foreign_writer)
        soc = self.soc
        written, rule = clamp_command(watts, soc, self.limits)
        self.last = Clamp(watts, written, rule, soc)
        self._held = None  # not known while the write is under way, nor after one that failed
        await self.inner.command_power(written)
        self._held = written
