"""The standard load profile: the Portuguese DSO's low-voltage shape (15-min) with the local working
days and public holidays, scaled to an annual consumption.
"""

from __future__ import annotations

import datetime as dt
import functools
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller import timeutil
from simulator.profiles.base import ProfileError

if TYPE_CHECKING:
    pass

FloatArray = NDArray[np.float64]
PathLike = str | Path


DEFAULT_ANNUAL_LOAD_KWH = 17_500.0
"""Default annual consumption of the standard load [kWh/year].

With it the demo week's load (368 kWh) is 2.7 times the week's PV energy (136 kWh), the ratio implied
by the paper's SCR (58.6 %) and SSR (21.8 %) for the same week (SCR / SSR = E_load / E_PV).
"""
LOAD_STEP_S = 900.0
"""Step of the standard load profile [s] (the DSO's standard profiles are 15-min averages)."""

# Relative load power at local hours 0, 1, ..., 24 of the three day types of a small services building on
# the low-voltage network (offices, teaching rooms, a canteen): the working day rises from 07:00, holds a
# plateau from 09:00 to 18:00 with a dip at lunch, and falls through the evening; Saturday is a reduced
# morning; Sundays and public holidays keep only the base load (servers, fridges, ventilation, lighting
# of common areas) with a small daytime hump. Every shape has the same value at midnight, so day types
# join without a step.
_SHAPE_WORKDAY = (
    0.42, 0.40, 0.38, 0.38, 0.38, 0.40, 0.48, 0.68, 0.98, 1.22, 1.32, 1.35, 1.30,
    1.22, 1.30, 1.34, 1.32, 1.25, 1.15, 1.02, 0.85, 0.68, 0.55, 0.46, 0.42,
)  # fmt: skip
_SHAPE_SATURDAY = (
    0.42, 0.40, 0.38, 0.38, 0.38, 0.39, 0.43, 0.52, 0.66, 0.80, 0.88, 0.92, 0.90,
    0.84, 0.76, 0.72, 0.70, 0.70, 0.72, 0.72, 0.66, 0.58, 0.50, 0.45, 0.42,
)  # fmt: skip
_SHAPE_SUNDAY = (
    0.42, 0.40, 0.38, 0.37, 0.37, 0.37, 0.39, 0.43, 0.49, 0.55, 0.60, 0.62, 0.62,
    0.58, 0.55, 0.54, 0.54, 0.56, 0.60, 0.62, 0.59, 0.54, 0.48, 0.44, 0.42,
)  # fmt: skip
# Seasonal factor 1 + A1 cos(2 pi (d - D1) / Y) + A2 cos(4 pi (d - D2) / Y), d = day of year: a winter
# maximum in mid-January (heating, lighting), a small summer hump in July (cooling), minima in spring and
# autumn: about 1.17 in January, 0.95 in April and October, 0.93 in July.
_SEASON_A1, _SEASON_D1 = 0.12, 15.0
_SEASON_A2, _SEASON_D2 = 0.05, 200.0


def _easter(year: int) -> dt.date:
    """Gregorian Easter Sunday (anonymous Gregorian algorithm)."""
    a, b, c = year % 19, year // 100, year % 100
    d, e = b // 4, b % 4
    g = (8 * b + 13) // 25
    h = (19 * a + b - d - g + 15) % 30
    i, k = c // 4, c % 4
    m = (32 + 2 * e + 2 * i - h - k) % 7
    n = (a + 11 * h + 22 * m) // 451
    month, day = divmod(h + m - 7 * n + 114, 31)
    return dt.date(year, month, day + 1)


def portuguese_holidays(year: int) -> set[dt.date]:
    """The national public holidays of Portugal in `year` (the 2016 calendar; Carnival excluded).

    Parameters
    ----------
    year : int
        Calendar year.

    Returns
    -------
    set of datetime.date
        New Year, Good Friday, Easter, Freedom Day, Labour Day, Corpus Christi, Portugal Day,
        Assumption, Republic Day, All Saints, Restoration of Independence, Immaculate Conception,
        Christmas.
    """
    easter = _easter(year)
    fixed = [(1, 1), (4, 25), (5, 1), (6, 10), (8, 15), (10, 5), (11, 1), (12, 1), (12, 8), (12, 25)]
    days = {dt.date(year, m, d) for m, d in fixed}
    days |= {easter - dt.timedelta(days=2), easter, easter + dt.timedelta(days=60)}
    return days


def standard_load_15min(year: int, annual_kwh: float, tz: str) -> tuple[FloatArray, FloatArray]:
    """The standard load of one local calendar year as 15-min means (read-only arrays, built once).

    Parameters
    ----------
    year : int
        Local calendar year.
    annual_kwh : float
        Energy of the year [kWh]; the profile sums to it exactly.
    tz : str
        IANA zone of the local time that the daily shape follows.

    Returns
    -------
    t_utc : numpy.ndarray
        Start of each 15-min interval, seconds since 1970-01-01 UTC [s] (35,040 intervals, 35,136 in a
        leap year; daylight-saving days keep 23 or 25 local hours).
    load_w : numpy.ndarray
        Mean load power of each interval [W].
    """
    if not annual_kwh > 0:
        raise ProfileError(f"annual load must be positive, got {annual_kwh} kWh")
    return _standard_year(year, float(annual_kwh), tz)


@functools.lru_cache(maxsize=32)
def _standard_year(year: int, annual_kwh: float, tz: str) -> tuple[FloatArray, FloatArray]:
    zone = timeutil.zone(tz)
    t0 = dt.datetime(year, 1, 1, tzinfo=zone).timestamp()
    t1 = dt.datetime(year + 1, 1, 1, tzinfo=zone).timestamp()
    t = t0 + np.arange(round((t1 - t0) / LOAD_STEP_S), dtype=np.float64) * LOAD_STEP_S
    mid = t + LOAD_STEP_S / 2
    local = mid + timeutil.utc_offsets_s(mid, zone)
    day = np.floor(local / 86400.0).astype(np.int64)
    hour = (local - day * 86400.0) / 3600.0
    weekday = (day + 3) % 7  # 1970-01-01 was a Thursday; Monday = 0
    holidays = np.array([(d - dt.date(1970, 1, 1)).days for d in portuguese_holidays(year)])
    sunday = (weekday == 6) | np.isin(day, holidays)
    hours = np.arange(25.0)
    shape = np.where(
        sunday,
        np.interp(hour, hours, _SHAPE_SUNDAY),
        np.where(
            weekday == 5, np.interp(hour, hours, _SHAPE_SATURDAY), np.interp(hour, hours, _SHAPE_WORKDAY)
        ),
    )
    doy = (day - (dt.date(year, 1, 1) - dt.date(1970, 1, 1)).days).astype(np.float64) + hour / 24.0
    season = (
        1.0
        + _SEASON_A1 * np.cos(2 * np.pi * (doy - _SEASON_D1) / 365.25)
        + _SEASON_A2 * np.cos(4 * np.pi * (doy - _SEASON_D2) / 365.25)
    )
    rel = shape * season
    load = rel * (annual_kwh * 1000.0 / (rel.sum() * LOAD_STEP_S / 3600.0))
    t.setflags(write=False)
    load.setflags(write=False)
    return t, load


def standard_load(t_utc: ArrayLike, annual_kwh: float, tz: str) -> FloatArray:
    """The standard load at given instants, scaled to an annual consumption.

    A documented stand-in for the Portuguese DSO's BTN B standard profile used by the paper (which is not
    available here): a small services building on the low-voltage network, with working-day, Saturday
    and Sunday/holiday daily shapes (Portuguese public holidays count as Sundays) and a seasonal factor,
    as 15-min means over each local calendar year that sum to `annual_kwh`. Between the 15-min means,
    placed at the middle of their intervals, the load is interpolated linearly, which keeps the energy of
    the year.

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s], any step.
    annual_kwh : float
        Annual consumption [kWh/year].
    tz : str
        IANA zone of the local time that the daily shape follows.

    Returns
    -------
    numpy.ndarray
        Load power [W] at each instant.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0)
    zone = timeutil.zone(tz)
    first = dt.datetime.fromtimestamp(float(t.min()) - 86400, zone).year
    last = dt.datetime.fromtimestamp(float(t.max()) + 86400, zone).year
    parts = [standard_load_15min(y, annual_kwh, tz) for y in range(first, last + 1)]
    mids = np.concatenate([p[0] for p in parts]) + LOAD_STEP_S / 2
    load = np.concatenate([p[1] for p in parts])
    return np.asarray(np.interp(t, mids, load), dtype=np.float64)


def standard_load_source(annual_kwh: float, tz: str) -> str:
    return f"standard services-building profile (BTN B stand-in), {annual_kwh:,.0f} kWh/year, {tz}"
