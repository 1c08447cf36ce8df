"""Providers from a measured or a true PV series (pure): ``persistence``, and, offline only, ``oracle``
and ``noisy-oracle``. A series is (t_utc [s], power [W]) at any step, NaN where unknown."""

from __future__ import annotations

import datetime as dt
import zoneinfo
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from controller.pvforecast.base import HOUR_S, FloatArray, PvForecast, PvForecastError, hourly_window

Clock = Callable[[], dt.datetime]
PERSISTENCE_LOOKBACK_DAYS = 7  # how far back `persistence` looks for a full day of measured PV


def _utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Series:
    """A PV series, sorted by time, answering the mean power of steps."""

    def __init__(self, t_utc: ArrayLike, power_w: ArrayLike) -> None:
        t, p = np.asarray(t_utc, dtype=np.float64), np.asarray(power_w, dtype=np.float64)
        if t.ndim != 1 or t.shape != p.shape:
            raise ValueError("a PV series needs t_utc and power_w as 1-D arrays of equal length")
        order = np.argsort(t, kind="stable")
        self.t, self.p = t[order], p[order]
        ok = np.isfinite(self.p)
        self._count = np.concatenate(([0], np.cumsum(ok)))
        self._sum = np.concatenate(([0.0], np.cumsum(np.where(ok, self.p, 0.0))))

    def step_means(self, starts: FloatArray, step_s: float) -> FloatArray:
        """The mean of the finite samples in each [start, start + step_s) [W]; NaN where there is none."""
        lo = np.searchsorted(self.t, starts, side="left")
        hi = np.searchsorted(self.t, starts + step_s, side="left")
        n = self._count[hi] - self._count[lo]
        total = self._sum[hi] - self._sum[lo]
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def oracle_forecast(truth: Series, start: dt.datetime, hours: int, *, issued: dt.datetime) -> PvForecast:
    """The true PV, step by step: what a perfect forecast would say (offline only)."""
    t = hourly_window(start, hours)
    power = truth.step_means(t, HOUR_S)
    missing = np.flatnonzero(~np.isfinite(power))
    if missing.size:
        first = dt.datetime.fromtimestamp(t[missing[0]], dt.UTC).isoformat(timespec="minutes")
        raise PvForecastError(f"oracle: the true PV has no samples in {missing.size} of {hours} hours "
                              f"from {first}")  # fmt: skip
    return PvForecast(t, np.clip(power, 0.0, None), HOUR_S, "oracle", issued)


def noisy_oracle_forecast(
    truth: Series, start: dt.datetime, hours: int, sigma: float, seed: int, *, issued: dt.datetime
) -> PvForecast:
    """The true PV times (1 + e) per step, e normal with standard deviation `sigma` [-], clipped at 0 W.

    The error of a window depends on `seed` and the window's first step only: the same window asked twice
    gets the same forecast, and a run is reproducible.
    """
    exact = oracle_forecast(truth, start, hours, issued=issued)
    rng = np.random.default_rng([seed, int(exact.t_utc[0] // HOUR_S)])
    error = rng.normal(0.0, sigma, exact.power_w.size)
    power = np.clip(exact.power_w * (1.0 + error), 0.0, None)
    return PvForecast(exact.t_utc, power, HOUR_S, f"noisy-oracle:{sigma * 100:g}%", issued)


def persistence_forecast(
    measured: Series, start: dt.datetime, hours: int, tz: zoneinfo.ZoneInfo, *, issued: dt.datetime
) -> PvForecast:
    """Every coming day like the last full local day measured before `start`: each step takes that day's
    mean PV at the same local clock hour (across a daylight-saving change, the nearest such hour)."""
    t = hourly_window(start, hours)
    first_day = dt.datetime.fromtimestamp(t[0], dt.UTC).astimezone(tz).date()
    for back in range(1, PERSISTENCE_LOOKBACK_DAYS + 1):
        day = first_day - dt.timedelta(days=back)
        midnight = dt.datetime.combine(day, dt.time(0), tzinfo=tz).timestamp()
        next_midnight = dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0), tzinfo=tz).timestamp()
        hours_of_day = np.arange(midnight, next_midnight, HOUR_S)
        means = measured.step_means(hours_of_day, HOUR_S)
        if np.all(np.isfinite(means)):
            break
    else:
        raise PvForecastError(f"persistence: no full day of measured PV in the {PERSISTENCE_LOOKBACK_DAYS} "
                              f"days before {first_day.isoformat()}")  # fmt: skip
    local_hour = [dt.datetime.fromtimestamp(s, dt.UTC).astimezone(tz).hour for s in t]
    day_hour = [dt.datetime.fromtimestamp(s, dt.UTC).astimezone(tz).hour for s in hours_of_day]
    index = {h: i for i, h in reversed(list(enumerate(day_hour)))}  # the first of a repeated hour
    power = np.array([means[index.get(h, index.get(h - 1, 0))] for h in local_hour])
    return PvForecast(t, np.clip(power, 0.0, None), HOUR_S, "persistence", issued)


class OracleForecaster:
    """``oracle``: the true PV (offline only: a backtest's own PV series)."""

    name = "oracle"

    def __init__(self, truth: Series, clock: Clock = _utc_now) -> None:
        self._truth, self._clock = truth, clock

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        return oracle_forecast(self._truth, start, hours, issued=self._clock())


class NoisyOracleForecaster:
    """``noisy-oracle:S%``: the true PV with a seeded relative error of standard deviation S (offline)."""

    def __init__(self, truth: Series, sigma: float, seed: int = 0, clock: Clock = _utc_now) -> None:
        self._truth, self._sigma, self._seed, self._clock = truth, sigma, seed, clock
        self.name = f"noisy-oracle:{sigma * 100:g}%"

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        return noisy_oracle_forecast(self._truth, start, hours, self._sigma, self._seed, issued=self._clock())


class PersistenceForecaster:
    """``persistence``: tomorrow is the last full day measured (the site's own PV series)."""

    name = "persistence"

    def __init__(self, measured: Series, tz: zoneinfo.ZoneInfo, clock: Clock = _utc_now) -> None:
        self._measured, self._tz, self._clock = measured, tz, clock

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        return persistence_forecast(self._measured, start, hours, self._tz, issued=self._clock())
