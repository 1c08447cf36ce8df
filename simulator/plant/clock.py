"""The plant's clocks: real time, accelerated, and stepped (one control period per external tick); their
specifications are the project's one vocabulary (`controller.timeutil.ClockSpec`)."""

from __future__ import annotations

import time
from collections.abc import Callable

from controller.timeutil import ClockKind, ClockSpec, ClockSpecError

PLANT_CLOCKS = (ClockKind.REALTIME, ClockKind.ACCELERATED, ClockKind.STEPPED)


def plant_clock(text: str | ClockSpec) -> ClockSpec:
    """A clock the plant runs on: ``realtime``, ``accelerated:N`` or ``stepped``; ClockSpecError otherwise."""
    return ClockSpec.parse(text, PLANT_CLOCKS)


class WallClock:
    """Plant time from a monotonic wall clock, scaled by the clock factor; pausable for nothing."""

    def __init__(self, factor: float, monotonic: Callable[[], float] = time.monotonic) -> None:
        self.factor = factor
        self._monotonic = monotonic
        self._origin = monotonic()

    def plant_time(self) -> float:
        """Plant seconds since the start."""
        return (self._monotonic() - self._origin) * self.factor

    def wall_delay(self, plant_s: float) -> float:
        """Wall seconds until `plant_s` plant seconds from now."""
        return plant_s / self.factor


__all__ = ["PLANT_CLOCKS", "ClockKind", "ClockSpec", "ClockSpecError", "WallClock", "plant_clock"]
