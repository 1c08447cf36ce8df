"""The weather "oracle": each day called cloudy or not from its own PV energy against the clear sky
(a perfect day-ahead forecast, for simulations without a weather file).
"""

from __future__ import annotations

import datetime as dt
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from controller import timeutil
from simulator.profiles.base import Profiles
from simulator.profiles.pv import clear_sky_pv

if TYPE_CHECKING:
    from config.schema import Site

FloatArray = NDArray[np.float64]
PathLike = str | Path


DEFAULT_CLOUDY_THRESHOLD = 0.75
"""The oracle calls a day cloudy when its clear-sky index is below this [-]."""


@dataclass(frozen=True)
class OracleDay:
    """The oracle's view of one local day.

    Attributes
    ----------
    date : datetime.date
        Local date.
    clear_sky_index : float
        PV energy of the day over the clear-sky PV energy of the same steps [-].
    cloudy : bool
        Whether the index is below the threshold.
    pv_kwh, clear_sky_kwh : float
        The two energies [kWh] (PV counted where positive).
    threshold : float
        The threshold used [-].
    """

    date: dt.date
    clear_sky_index: float
    cloudy: bool
    pv_kwh: float = math.nan
    clear_sky_kwh: float = math.nan
    threshold: float = DEFAULT_CLOUDY_THRESHOLD

    @property
    def source(self) -> str:
        """A one-line description for reports."""
        verdict = "cloudy" if self.cloudy else "not cloudy"
        sign = "<" if self.cloudy else ">="
        return (
            f"oracle: clear-sky index {self.clear_sky_index:.2f} {sign} {self.threshold:g} "
            f"({self.pv_kwh:.1f} of {self.clear_sky_kwh:.1f} kWh) -> {verdict}"
        )


MIN_CLEAR_SKY_KWH_PER_KWP = 0.2
"""Days whose covered clear-sky energy is below this are left out by the oracle [kWh/kWp]."""


CLEAR_SKY_STEP_S = 300.0
"""The clear-sky PV of the oracle's daily energies is computed every this many seconds [s] (a smooth
curve: its daily energy on 5-min points is within 0.01 % of the 1-min one, at a fifth of the cost)."""
CONTEXT_S = 3600.0
"""Clear-sky PV computed before (and after) a block, for the module temperature's memory [s]."""


class ClearSkyStopped(Exception):
    """`OracleAccumulator.clear_sky` gave up because its caller asked it to."""


CLEAR_SKY_CACHE = 8
"""The per-day clear-sky sums of this many (site, grid) pairs are kept (a few kB each)."""
_CLEAR_SKY_DAYS: dict[tuple[Site, float, float, int, int], FloatArray] = {}
_CLEAR_SKY_LOCK = threading.Lock()
CLEAR_SKY_BLOCK = 8192
"""Clear-sky points computed in one call (about four weeks at 5 min: pvlib's cost per point is lowest
around there; a year in one call costs twice as much a point)."""


def oracle_weather(
    profiles: Profiles, site: Site, threshold: float = DEFAULT_CLOUDY_THRESHOLD
) -> dict[dt.date, OracleDay]:
    """Per local day, whether the day's own PV says it was cloudy (a perfect day-ahead forecast).

    The clear-sky index of a day is its PV energy (positive part) over the clear-sky PV energy of the
    same steps (`clear_sky_pv`, computed on a grid of `CLEAR_SKY_STEP_S`). Days partly covered by the
    profiles use the covered steps only; days with almost no daylight covered are left out.

    Parameters
    ----------
    profiles : Profiles
        The simulated PV.
    site : config.schema.Site
        Location, array and time zone (local days are days of `site.timezone`).
    threshold : float, default 0.75
        A day is cloudy when its clear-sky index is below this [-].

    Returns
    -------
    dict of datetime.date to OracleDay
        One entry per local day with enough daylight.
    """
    t = profiles.t_utc
    if len(t) == 0:
        return {}
    oracle = OracleAccumulator(site, profiles.period_s, float(t[0]), len(t), threshold)
    oracle.add(0, profiles.pv_w)
    return oracle.days()


class OracleAccumulator:
    """`oracle_weather` over PV that arrives in consecutive chunks of the grid, with the same result.

    The daily PV sums continue from chunk to chunk in the order the whole-array sums add the steps. The
    clear-sky PV depends on the grid alone (`clear_sky`): it is computed in blocks of its own, each with
    `CONTEXT_S` of the grid on either side (the module temperature remembers the last 20 minutes).

    Parameters
    ----------
    site : config.schema.Site
        Location, array and time zone.
    period_s, first_utc : float
        The grid: step [s] and its first instant [s UTC].
    steps : int
        Steps of the whole grid.
    threshold : float
        A day is cloudy when its clear-sky index is below this [-].
    """

    def __init__(
        self,
        site: Site,
        period_s: float,
        first_utc: float,
        steps: int,
        threshold: float = DEFAULT_CLOUDY_THRESHOLD,
    ) -> None:
        self.site, self.period_s, self.first_utc, self.steps, self.threshold = (
            site, float(period_s), float(first_utc), int(steps), threshold
        )  # fmt: skip
        self.stride = max(1, math.floor(CLEAR_SKY_STEP_S / period_s + 1e-9))
        span = np.array([self.first_utc, self.first_utc + (steps - 1) * period_s])
        days = timeutil.local_days(span, site.tz)
        self.first_day = int(days[0])
        n_days = int(days[1]) - self.first_day + 1
        self._pv = np.zeros(n_days)
        self._last_pv = -1  # the day of the last step added
        self._cs: FloatArray | None = None  # the clear-sky sums per day, once `clear_sky` has run

    def _instants(self, first: int, stop: int) -> FloatArray:
        return self.first_utc + np.arange(first, stop, dtype=np.float64) * self.period_s

    @staticmethod
    def _continue(acc: FloatArray, last: int, days: npt.NDArray[np.int64], weights: FloatArray) -> int:
        """Add `weights` into `acc` per day, each day's sum going on from where the last chunk left it."""
        if not days.size:
            return last
        if days[0] == last:  # the day goes on: its sum so far first, then this chunk's steps
            days = np.concatenate(([last], days))
            weights = np.concatenate(([acc[last]], weights))
            acc[last] = 0.0
        acc += np.bincount(days, weights=weights, minlength=len(acc))
        return int(days[-1])

    def add(self, first: int, pv_w: FloatArray) -> None:
        """Steps `first` .. `first + len(pv_w)` of the grid's PV [W]."""
        stop = first + len(pv_w)
        days = timeutil.local_days(self._instants(first, stop), self.site.tz) - self.first_day
        self._last_pv = self._continue(self._pv, self._last_pv, days, np.clip(pv_w, 0.0, None))

    def clear_sky(self, stop: threading.Event | None = None) -> None:
        """The clear-sky side of the days: the grid's clear-sky PV every `stride` steps, summed per day.

        It depends on the site and the grid alone, not on the PV: computed once (`days` calls it), in
        blocks of `CLEAR_SKY_BLOCK` points with `CONTEXT_S` of context either side, whatever the chunks
        of `add`, and kept for the process's next accumulator of the same site and grid (the cases of a
        sweep); a caller may run it on a thread of its own while the PV is read, and set `stop` to have
        it give up (`ClearSkyStopped`) at its next block, a few hundredths of a second, caching nothing."""
        if self._cs is not None:
            return
        key = (self.site, self.period_s, self.first_utc, self.steps, self.stride)
        with _CLEAR_SKY_LOCK:
            cached = _CLEAR_SKY_DAYS.get(key)
        if cached is None:
            cached = self._clear_sky_days(stop)
            with _CLEAR_SKY_LOCK:
                _CLEAR_SKY_DAYS[key] = cached
                while len(_CLEAR_SKY_DAYS) > CLEAR_SKY_CACHE:
                    del _CLEAR_SKY_DAYS[next(iter(_CLEAR_SKY_DAYS))]
        self._cs = cached.copy()

    def _clear_sky_days(self, stop: threading.Event | None) -> FloatArray:
        cs = np.zeros(len(self._pv))
        points = np.arange(0, self.steps, self.stride)
        margin = math.ceil(CONTEXT_S / (self.stride * self.period_s))
        last = -1
        for lo in range(0, len(points), CLEAR_SKY_BLOCK):
            if stop is not None and stop.is_set():
                raise ClearSkyStopped("the clear sky was stopped before its end")
            hi = min(len(points), lo + CLEAR_SKY_BLOCK)
            a, b = max(0, lo - margin), min(len(points), hi + margin)
            clear = clear_sky_pv(self.first_utc + points[a:b] * self.period_s, self.site)[lo - a : hi - a]
            days = timeutil.local_days(self.first_utc + points[lo:hi] * self.period_s, self.site.tz)
            last = self._continue(cs, last, days - self.first_day, clear)
        return cs

    def days(self) -> dict[dt.date, OracleDay]:
        """Per local day with enough daylight, the oracle's verdict."""
        self.clear_sky()
        assert self._cs is not None
        pv_wh = self._pv * self.period_s / 3600.0
        cs_wh = self._cs * self.period_s * self.stride / 3600.0
        out: dict[dt.date, OracleDay] = {}
        floor_wh = MIN_CLEAR_SKY_KWH_PER_KWP * self.site.pv.nameplate_w
        for j, (e_pv, e_cs) in enumerate(zip(pv_wh, cs_wh, strict=True)):
            if e_cs < floor_wh:
                continue
            day = dt.date(1970, 1, 1) + dt.timedelta(days=self.first_day + j)
            index = float(e_pv / e_cs)
            out[day] = OracleDay(
                day, index, index < self.threshold, e_pv / 1000.0, e_cs / 1000.0, self.threshold
            )
        return out
