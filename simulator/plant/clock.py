"""The plant's clocks: real time, accelerated, and stepped (one control period per external tick)."""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass


class ClockKind(enum.StrEnum):
    REALTIME = "realtime"  # plant time = wall time elapsed since the start
    ACCELERATED = "accelerated"  # plant time = N x wall time elapsed
    STEPPED = "stepped"  # plant time moves only on a tick, one control period each


FACTOR_MIN, FACTOR_MAX = 1e-3, 1e6  # beyond: plant time that stands still or overflows


class ClockError(ValueError):
    """An invalid clock specification."""


@dataclass(frozen=True)
class ClockSpec:
    """How plant time advances: `realtime`, `accelerated:N` or `stepped`."""

    kind: ClockKind = ClockKind.REALTIME
    factor: float = 1.0  # plant seconds per wall second (1 for realtime, unused when stepped)

    @classmethod
    def parse(cls, text: str | ClockSpec) -> ClockSpec:
        if isinstance(text, ClockSpec):
            return text
        spec = text.strip().lower()
        if spec == ClockKind.REALTIME:
            return cls(ClockKind.REALTIME, 1.0)
        if spec == ClockKind.STEPPED:
            return cls(ClockKind.STEPPED, 0.0)
        name, sep, arg = spec.partition(":")
        if name == ClockKind.ACCELERATED and sep:
            try:
                factor = float(arg)
            except ValueError:
                factor = math.nan
            if not (math.isfinite(factor) and FACTOR_MIN <= factor <= FACTOR_MAX):
                raise ClockError(
                    f"accelerated:N needs a positive factor N from {FACTOR_MIN:g} to {FACTOR_MAX:g}, "
                    f"got {arg[:20]!r}"
                )
            return cls(ClockKind.ACCELERATED, factor)
        raise ClockError(f"unknown clock {text[:40]!r}: expected realtime, accelerated:N or stepped")

    @property
    def stepped(self) -> bool:
        return self.kind is ClockKind.STEPPED

    def __str__(self) -> str:
        if self.kind is ClockKind.ACCELERATED:
            return f"accelerated:{self.factor:g}"
        return self.kind.value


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
