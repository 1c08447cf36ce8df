"""``ipma-class``: the paper's forecast (IPMA's weather class of the day, cloudy or clear) turned into an
energy estimate: the clear-sky PV of the site scaled by a factor per class (pure)."""

from __future__ import annotations

import asyncio
import datetime as dt
import zoneinfo
from collections.abc import Callable

import numpy as np

from config.schema import Site
from controller.pvforecast.base import HOUR_S, PvForecast, hourly_window
from controller.pvforecast.clearsky import hourly_clear_sky_pv

CLASS_FACTORS = {"clear": 0.85, "cloudy": 0.35, "unknown": 0.6}
"""The day's PV as a share of the clear-sky PV, per IPMA class [-]. A coarse rule, not fitted: a clear
day gives somewhat less than the clear-sky model (haze, soiling, thin cloud); a day of a cloudy IPMA type
(setpoints.cloudy_weather_types) about a third; a day with no class (no forecast had) the middle."""

CloudyFor = Callable[[dt.date], bool | None]
"""The IPMA class of a local date: True cloudy, False clear, None unknown."""


def class_of(cloudy: bool | None) -> str:
    return "unknown" if cloudy is None else "cloudy" if cloudy else "clear"


def ipma_class_forecast(
    start: dt.datetime,
    hours: int,
    site: Site,
    ac_limit_w: float,
    cloudy_for: CloudyFor,
    *,
    issued: dt.datetime,
) -> PvForecast:
    """The class-scaled clear-sky PV of each hourly step: `CLASS_FACTORS` of the step's local date."""
    t = hourly_window(start, hours)
    clear, _model = hourly_clear_sky_pv(t, site, ac_limit_w)
    tz = zoneinfo.ZoneInfo(site.timezone)
    dates = [dt.datetime.fromtimestamp(s, dt.UTC).astimezone(tz).date() for s in t]
    factors = {d: CLASS_FACTORS[class_of(cloudy_for(d))] for d in set(dates)}
    power = clear * np.array([factors[d] for d in dates])
    return PvForecast(t, power, HOUR_S, "ipma-class", issued)


class IpmaClassForecaster:
    """``ipma-class``: `ipma_class_forecast` from the IPMA classes `cloudy_for` gives (the daemon's night
    decisions, or a run's weather file); needs no network and no pvlib."""

    name = "ipma-class"

    def __init__(
        self,
        site: Site,
        ac_limit_w: float,
        cloudy_for: CloudyFor,
        clock: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    ) -> None:
        self._site, self._ac_limit_w, self._cloudy_for, self._clock = site, ac_limit_w, cloudy_for, clock

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        # on a worker thread: the clear sky's first call imports pvlib and reads its turbidity table (about
        # a second), which the daemon's event loop must not wait for
        return await asyncio.to_thread(
            ipma_class_forecast, start, hours, self._site, self._ac_limit_w, self._cloudy_for,
            issued=self._clock(),
        )  # fmt: skip
