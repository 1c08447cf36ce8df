"""The PV forecast's data (`PvForecast`), its one interface (`PvForecaster`) and its error (pure)."""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

HOUR_S = 3600.0
MAX_HOURS = 16 * 24  # Open-Meteo's longest horizon; no provider forecasts further


class PvForecastError(ValueError):
    """A provider cannot forecast the window asked for (no data for it, a missing library); one line."""


@dataclass(frozen=True)
class PvForecast:
    """Expected PV AC power per step of a window.

    t_utc : step start times, seconds since 1970-01-01 UTC [s], equally spaced by `step_s`.
    power_w : expected mean PV AC power over each step [W], finite and >= 0.
    step_s : the step [s] (3600: hourly; 900: 15 min).
    source : the provider that answered (``open-meteo``, ``ipma-class``, ...).
    issued : when the forecast was made (aware, UTC).
    fallback_reason : why the provider asked first did not answer, when this one answered in its place.
    """

    t_utc: FloatArray
    power_w: FloatArray
    step_s: float
    source: str
    issued: dt.datetime
    fallback_reason: str | None = field(default=None)

    def __post_init__(self) -> None:
        t, p = self.t_utc, self.power_w
        if t.ndim != 1 or t.shape != p.shape:
            raise ValueError("PvForecast: t_utc and power_w must be 1-D arrays of equal length")
        if not (np.all(np.isfinite(p)) and np.all(p >= 0.0)):
            raise ValueError("PvForecast: power_w must be finite and >= 0")
        if t.size > 1 and not np.allclose(np.diff(t), self.step_s):
            raise ValueError(f"PvForecast: t_utc must be equally spaced by step_s ({self.step_s:g} s)")
        if self.issued.tzinfo is None:
            raise ValueError("PvForecast: issued must be an aware datetime")

    def energy_wh(self) -> float:
        """The expected PV energy over the window [Wh]."""
        return float(self.power_w.sum() * self.step_s / HOUR_S)


class PvForecaster(Protocol):
    """One provider of the PV forecast. Network providers await I/O; offline ones answer at once."""

    name: str

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        """The forecast of the `hours` hourly steps from `start` floored to the hour (UTC).

        Raises PvForecastError or controller.daemon.forecast.ForecastError (network providers) when
        there is none.
        """
        ...


def hourly_window(start: dt.datetime, hours: int) -> FloatArray:
    """The step start times [s UTC] of `hours` hourly steps from `start` (aware) floored to the hour."""
    if start.tzinfo is None:
        raise ValueError("the forecast window's start must be an aware datetime")
    if not 1 <= hours <= MAX_HOURS:
        raise ValueError(f"the forecast window must be 1..{MAX_HOURS} h, got {hours}")
    first = math.floor(start.timestamp() / HOUR_S) * HOUR_S
    return first + np.arange(hours, dtype=np.float64) * HOUR_S
