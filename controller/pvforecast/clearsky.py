"""The clear-sky PV of the site for the ``ipma-class`` forecast: Ineichen's clear sky (pvlib, with its
climatological Linke turbidity) where pvlib is installed, the numpy model of `controller.pvforecast.power`
otherwise (pure; cached by day: a backtest asks for the same days every quarter hour).

The numpy model needs nothing but numpy, so ``ipma-class`` answers on every install; its daily energy is
about 20 % below Ineichen's in December and January (a fixed Meinel beam, where winter's air is clearer),
6 % above in June. With pvlib (the ``sim`` extra, which ``open-meteo`` needs anyway) the estimate follows
the season's turbidity: the demo week's clear days (1, 6, 7 January 2018) gave 97-103 % of it."""

from __future__ import annotations

import functools

import numpy as np

from config.schema import Site
from controller.pvforecast.base import HOUR_S, FloatArray
from controller.pvforecast.power import clear_sky_pv, pv_from_poa, step_instants

AIR_TEMPERATURE_C = 15.0
"""The air temperature of the clear-sky PV with pvlib [degC] (the numpy model's cell: 15 + 0.03 POA)."""
SAMPLES_PER_HOUR = 6


def hourly_clear_sky_pv(t_utc: FloatArray, site: Site, ac_limit_w: float) -> tuple[FloatArray, str]:
    """The clear-sky mean AC power [W] of the hourly steps starting at `t_utc` (whole hours, UTC) and the
    model that gave it ("ineichen" or "numpy")."""
    t = np.asarray(t_utc, dtype=np.float64)
    days = np.floor(t / 86400.0).astype(np.int64)
    key = site.model_dump_json()
    out = np.empty(t.size)
    model = "numpy"
    for day in np.unique(days).tolist():
        values, model = _day(int(day), key, float(ac_limit_w))
        at = days == day
        out[at] = values[((t[at] - day * 86400.0) // HOUR_S).astype(np.int64)]
    return out, model


@functools.lru_cache(maxsize=512)
def _day(day: int, site_json: str, ac_limit_w: float) -> tuple[FloatArray, str]:
    site = Site.model_validate_json(site_json)
    hours = day * 86400.0 + HOUR_S * np.arange(24, dtype=np.float64)
    instants = step_instants(hours, HOUR_S, SAMPLES_PER_HOUR)
    try:
        values = _ineichen(instants.ravel(), site, ac_limit_w).reshape(instants.shape).mean(axis=1)
        model = "ineichen"
    except ImportError:
        values = clear_sky_pv(instants, site, ac_limit_w).mean(axis=1)
        model = "numpy"
    values.setflags(write=False)
    return values, model


def _ineichen(t_utc: FloatArray, site: Site, ac_limit_w: float) -> FloatArray:
    import pandas as pd
    import pvlib

    index = pd.DatetimeIndex(pd.to_datetime(np.round(t_utc * 1e3).astype(np.int64), unit="ms", utc=True))
    loc = pvlib.location.Location(site.latitude_deg, site.longitude_deg, altitude=site.altitude_m)
    sun = loc.get_solarposition(index)
    cs = loc.get_clearsky(index, model="ineichen", solar_position=sun)
    poa = pvlib.irradiance.get_total_irradiance(
        site.pv.tilt_deg, site.pv.azimuth_deg, sun["apparent_zenith"], sun["azimuth"],
        cs["dni"], cs["ghi"], cs["dhi"], albedo=0.2,
    )["poa_global"].to_numpy(dtype=np.float64)  # fmt: skip
    poa = np.where(sun["apparent_zenith"].to_numpy() < 90.0, np.nan_to_num(poa), 0.0)
    return pv_from_poa(poa, np.full(poa.shape, AIR_TEMPERATURE_C), site.pv, ac_limit_w)
