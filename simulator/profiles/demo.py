"""The embedded demo week: Évora's clear sky times measured cloud variability, at 2 s (see
simulator/demo/README.md), with the standard load.
"""

from __future__ import annotations

import datetime as dt
import functools
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from simulator.profiles.base import ProfileError, Profiles
from simulator.profiles.load import DEFAULT_ANNUAL_LOAD_KWH, standard_load, standard_load_source
from simulator.profiles.resample import resample, resample_word

if TYPE_CHECKING:
    from config.schema import Site

FloatArray = NDArray[np.float64]
PathLike = str | Path


DEMO_DIR = Path(__file__).resolve().parent.parent / "demo"
DEMO_PV_FILE = DEMO_DIR / "demo_week_pv.npz"
DEMO_WEATHER_FILE = DEMO_DIR / "weather.csv"
DEMO_TIMEZONE = "Europe/Lisbon"
DEMO_START_UTC = dt.datetime(2018, 1, 1, tzinfo=dt.UTC).timestamp()  # Lisbon local time = UTC in January
DEMO_DAYS = 7
DEMO_PERIOD_S = 2.0
DEMO_NAMEPLATE_W = 6740.0
DEMO_SAMPLES = round(DEMO_DAYS * 86400 / DEMO_PERIOD_S)


@functools.lru_cache(maxsize=1)
def _demo_pv_stored() -> NDArray[np.int16]:
    try:
        with np.load(DEMO_PV_FILE) as data:
            pv = data["pv_w"]
            start, period = float(data["start_utc"]), float(data["period_s"])
    except (OSError, KeyError, ValueError) as exc:
        raise ProfileError(f"{DEMO_PV_FILE.name}: the embedded demo week cannot be read ({exc})") from exc
    if len(pv) != DEMO_SAMPLES or start != DEMO_START_UTC or period != DEMO_PERIOD_S:
        raise ProfileError(f"{DEMO_PV_FILE.name}: unexpected layout of the embedded demo week")
    pv.setflags(write=False)
    return pv  # type: ignore[no-any-return]


def demo_pv(nameplate_w: float) -> tuple[FloatArray, FloatArray]:
    t = DEMO_START_UTC + np.arange(DEMO_SAMPLES, dtype=np.float64) * DEMO_PERIOD_S
    pv = _demo_pv_stored().astype(np.float64) * (nameplate_w / DEMO_NAMEPLATE_W)
    return t, pv


def demo_source(nameplate_w: float) -> str:
    return (
        "demo week Évora 2018-01-01..07 (BSRN Payerne 1-min clear-sky index + HOPE Melpitz 1-s "
        f"fluctuations, pvlib), {nameplate_w:.0f} Wp"
    )


def demo_week(period_s: float = DEMO_PERIOD_S, site: Site | None = None) -> Profiles:
    """The embedded demo week: 2018-01-01 00:00 to 2018-01-08 00:00 local Évora time.

    PV was built by `simulator/demo/build_demo_week.py` (see simulator/demo/README.md) at 2 s for the
    6.74 kWp array; the load is the standard profile at `DEFAULT_ANNUAL_LOAD_KWH`, generated on the fly.

    Parameters
    ----------
    period_s : float, default 2
        Step of the returned profiles [s]; other steps than 2 s are resampled (`resample`).
    site : config.schema.Site, optional
        When given, PV is scaled to `site.pv.nameplate_w` (the array's location, tilt and azimuth stay
        those of Évora).

    Returns
    -------
    Profiles
        302,400 steps at 2 s (604,800 s / `period_s` otherwise), local zone Europe/Lisbon.
    """
    nameplate = DEMO_NAMEPLATE_W if site is None else site.pv.nameplate_w
    t, pv = demo_pv(nameplate)
    source = demo_source(nameplate)
    if not math.isclose(period_s, DEMO_PERIOD_S, rel_tol=1e-9):
        t, pv = resample(t, pv, period_s, DEMO_START_UTC, DEMO_START_UTC + DEMO_DAYS * 86400.0)
    source += ", " + resample_word(DEMO_PERIOD_S, period_s)
    load = standard_load(t, DEFAULT_ANNUAL_LOAD_KWH, DEMO_TIMEZONE)
    return Profiles(
        t_utc=t,
        period_s=float(period_s),
        pv_w=pv,
        load_w=load,
        pv_source=source,
        load_source=standard_load_source(DEFAULT_ANNUAL_LOAD_KWH, DEMO_TIMEZONE),
        tz=DEMO_TIMEZONE,
    )


def demo_weather_path() -> Path:
    """The weather-type file of the demo week (date,idWeatherType): cloudy types on days 2-5.

    The cloudy days are the days whose demo PV is cloudy (clear-sky index below the oracle's threshold),
    so the file and the oracle agree on the demo week.
    """
    return DEMO_WEATHER_FILE
