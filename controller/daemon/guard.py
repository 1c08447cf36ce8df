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

The guard does not log: the loop reports a clamp as the fault `inverter:clamped` (logged once when it
starts and once when it clears, counted on /metrics), the shutdown as `shutdown_setpoint_written` with
the requested and the written value.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

from config.schema import Battery
from drivers.protocols import BatteryInverter, BatteryReading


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
        return reading

    async def command_power(self, watts: float) -> None:
        soc = self.soc
        written, rule = clamp_command(watts, soc, self.limits)
        self.last = Clamp(watts, written, rule, soc)
        await self.inner.command_power(written)
