"""The weather "oracle": each day called cloudy or not from its own PV energy against the clear sky
(a perfect day-ahead forecast, for simulations without a weather file).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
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


def oracle_weather(
    profiles: Profiles, site: Site, threshold: float = DEFAULT_CLOUDY_THRESHOLD
) -> dict[dt.date, OracleDay]:
    """Per local day, whether the day's own PV says it was cloudy (a perfect day-ahead forecast).

    The clear-sky index of a day is its PV energy (positive part) over the clear-sky PV energy of the
    same steps (`clear_sky_pv`, computed on a grid of at most 60 s). Days partly covered by the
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
    t, period = profiles.t_utc, profiles.period_s
    if len(t) == 0:
        return {}
    stride = max(1, math.floor(60.0 / period + 1e-9))
    coarse = t[::stride]
    clear = clear_sky_pv(coarse, site)
    days = timeutil.local_days(t, site.tz)
    coarse_days = days[::stride]
    first = int(days.min())
    pv_wh = np.bincount(days - first, weights=np.clip(profiles.pv_w, 0.0, None)) * period / 3600.0
    cs_wh = np.bincount(coarse_days - first, weights=clear, minlength=len(pv_wh)) * period * stride / 3600.0
    out: dict[dt.date, OracleDay] = {}
    floor_wh = MIN_CLEAR_SKY_KWH_PER_KWP * site.pv.nameplate_w
    for j, (e_pv, e_cs) in enumerate(zip(pv_wh, cs_wh, strict=True)):
        if e_cs < floor_wh:
            continue
        day = dt.date(1970, 1, 1) + dt.timedelta(days=first + j)
        index = float(e_pv / e_cs)
        out[day] = OracleDay(day, index, index < threshold, e_pv / 1000.0, e_cs / 1000.0, threshold)
    return out
