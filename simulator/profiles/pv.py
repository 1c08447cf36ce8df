"""PV AC power from irradiance with pvlib for the configured array (plane-of-array transposition, cell
temperature, PVWatts DC and inverter models), and the clear-sky PV. pandas and pvlib are imported only
by the functions that need them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from config.schema import Site

FloatArray = NDArray[np.float64]
PathLike = str | Path


DEFAULT_TEMP_AIR_C = 15.0
"""Air temperature used when an irradiance profile has none [degC]."""
DEFAULT_WIND_SPEED_M_S = 1.0
"""Wind speed of the cell-temperature model [m/s]."""
DEFAULT_ALBEDO = 0.2
"""Ground albedo of the transposition [-]."""
DC_LOSS_PCT = 8.77
"""DC losses of the PVWatts model [%]: pvlib `pvwatts_losses` with soiling 2, mismatch 2, wiring 2,
connections 0.5, LID 1.5, nameplate 1, and no shading, snow, ageing or availability loss (those are
energy, not power, derates)."""
MODULE_TEMPERATURE_MODEL = "open_rack_glass_polymer"
"""SAPM cell-temperature parameters (rack-mounted roof array)."""
INVERTER_ETA_REF = 0.9637
"""Reference efficiency of the PVWatts inverter curve [-] (pvlib default)."""


def solar_grid_for(first_utc: float, last_utc: float, samples: int) -> bool:
    """Whether `pv_from_irradiance` computes the solar position of a series on a 60 s grid (when the grid
    has fewer points than the series) and interpolates it: a property of the whole series, so that a
    series converted a block at a time decides as the whole would."""
    lo, hi = math.floor(first_utc / 60.0) * 60.0, math.ceil(last_utc / 60.0) * 60.0 + 60.0
    return len(np.arange(lo, hi, 60.0)) < samples


def solar_position(t_utc: FloatArray, site: Site) -> tuple[FloatArray, FloatArray]:
    """Apparent zenith and azimuth [deg] at the instants (NREL SPA, pvlib)."""
    import pandas as pd
    import pvlib

    index = pd.DatetimeIndex(pd.to_datetime(np.round(t_utc * 1e3).astype(np.int64), unit="ms", utc=True))
    pos = pvlib.solarposition.get_solarposition(
        index, site.latitude_deg, site.longitude_deg, altitude=site.altitude_m
    )
    return pos["apparent_zenith"].to_numpy(dtype=np.float64), pos["azimuth"].to_numpy(dtype=np.float64)


def _solar_position(
    t_utc: FloatArray, site: Site, on_grid: bool | None = None
) -> tuple[FloatArray, FloatArray]:
    """Apparent zenith and azimuth [deg], computed on a grid of 60 s and interpolated when `on_grid`
    (default: when the grid has fewer points than `t_utc`, `solar_grid_for`).

    Each instant is interpolated between the grid points of the minutes on either side of it, the
    azimuth the short way round: the result depends on the instant alone, not on the span computed.
    """
    lo, hi = float(t_utc.min()), float(t_utc.max())
    if on_grid is None:
        on_grid = solar_grid_for(lo, hi, len(t_utc))
    if not on_grid:
        return solar_position(t_utc, site)
    grid = np.arange(math.floor(lo / 60.0) * 60.0, math.ceil(hi / 60.0) * 60.0 + 60.0, 60.0)
    zenith, azimuth = solar_position(grid, site)
    j = np.clip(np.searchsorted(grid, t_utc, side="right") - 1, 0, len(grid) - 2)
    turn = np.mod(azimuth[j + 1] - azimuth[j] + 180.0, 360.0) - 180.0
    fraction = (t_utc - grid[j]) / 60.0
    return np.interp(t_utc, grid, zenith), np.mod(azimuth[j] + fraction * turn, 360.0)


def _day_of_year(t_utc: FloatArray) -> FloatArray:
    days = np.floor(t_utc / 86400.0).astype("datetime64[D]")
    year_start = days.astype("datetime64[Y]").astype("datetime64[D]")
    return np.asarray((days - year_start).astype(np.float64), dtype=np.float64) + 1.0


def _cell_temperature(
    t_utc: FloatArray, poa_w_m2: FloatArray, temp_air_c: FloatArray, wind_speed_m_s: float
) -> FloatArray:
    """SAPM cell temperature with the thermal inertia of the module (Prilliman et al. 2020) [degC].

    The steady-state SAPM model would follow second-scale irradiance instantly; the module takes
    minutes. Irradiance and air temperature are averaged on a 1-min grid, the SAPM temperature of each
    minute is smoothed by pvlib's `prilliman` model, and the result is interpolated back.
    """
    import pandas as pd
    import pvlib

    params = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"][MODULE_TEMPERATURE_MODEL]
    lo = math.floor(float(t_utc.min()) / 60.0) * 60.0
    n = math.floor((float(t_utc.max()) - lo) / 60.0) + 1
    grid = lo + np.arange(n) * 60.0
    if n < 3:
        return np.asarray(
            pvlib.temperature.sapm_cell(poa_w_m2, temp_air_c, wind_speed_m_s, **params), dtype=np.float64
        )
    k = np.floor((t_utc - lo) / 60.0).astype(np.int64)
    counts = np.bincount(k, minlength=n)
    mean_poa = np.interp(grid + 30.0, t_utc, poa_w_m2)
    mean_air = np.interp(grid + 30.0, t_utc, temp_air_c)
    has = counts > 0
    mean_poa[has] = (np.bincount(k, weights=poa_w_m2, minlength=n) / np.maximum(counts, 1))[has]
    mean_air[has] = (np.bincount(k, weights=temp_air_c, minlength=n) / np.maximum(counts, 1))[has]
    steady = pvlib.temperature.sapm_cell(mean_poa, mean_air, wind_speed_m_s, **params)
    index = pd.DatetimeIndex(pd.to_datetime((grid + 30.0).astype(np.int64), unit="s", utc=True))
    wind = pd.Series(np.full(n, wind_speed_m_s), index=index)
    smooth = pvlib.temperature.prilliman(pd.Series(steady, index=index), wind).to_numpy(dtype=np.float64)
    smooth = np.where(np.isfinite(smooth), smooth, steady)
    return np.asarray(np.interp(t_utc, grid + 30.0, smooth), dtype=np.float64)


def pv_from_irradiance(
    t_utc: ArrayLike,
    ghi: ArrayLike,
    site: Site,
    *,
    dni: ArrayLike | None = None,
    dhi: ArrayLike | None = None,
    temp_air: ArrayLike | float | None = None,
    wind_speed_m_s: float = DEFAULT_WIND_SPEED_M_S,
    albedo: float = DEFAULT_ALBEDO,
    dc_loss_pct: float = DC_LOSS_PCT,
    solar_grid: bool | None = None,
    sun: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """AC power of the site's PV array from horizontal irradiance, with pvlib.

    The chain: solar position (NREL SPA, on a grid of at most 60 s, interpolated); decomposition of GHI
    into DNI and DHI with Erbs where they are not given (or NaN); Hay-Davies transposition to the plane
    of the array (tilt, azimuth of `site.pv`); the physical incidence-angle modifier on the beam; SAPM
    cell temperature (open rack) smoothed by the module's thermal inertia (Prilliman); PVWatts DC
    (`site.pv.nameplate_w` at 1000 W/m2 and 25 degC, `site.pv.temperature_coefficient_per_c`) less
    `dc_loss_pct`; PVWatts inverter (`site.pv.inverter_efficiency`, DC rating = nameplate).

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s], increasing; any step.
    ghi : array_like
        Global horizontal irradiance [W/m2]; negative values (night offsets) count as 0.
    site : config.schema.Site
        Location and array.
    dni, dhi : array_like, optional
        Direct normal and diffuse horizontal irradiance [W/m2]; used only when both are given.
    temp_air : array_like or float, optional
        Air temperature [degC]; default `DEFAULT_TEMP_AIR_C`.
    wind_speed_m_s : float, default 1
        Wind speed of the cell-temperature model [m/s].
    albedo : float, default 0.2
        Ground reflectance [-].
    dc_loss_pct : float, default `DC_LOSS_PCT`
        DC system losses [%].
    solar_grid : bool, optional
        Compute the solar position on a 60 s grid and interpolate (default: when that grid is shorter
        than the series; a block of a longer series passes the whole series' `solar_grid_for`).
    sun : (numpy.ndarray, numpy.ndarray), optional
        Apparent zenith and azimuth [deg] at `t_utc`, when already computed (`solar_position`).

    Returns
    -------
    numpy.ndarray
        AC power [W], 0 at night; NaN where `ghi` is NaN.
    """
    import pvlib

    t = np.asarray(t_utc, dtype=np.float64)
    g = np.clip(np.asarray(ghi, dtype=np.float64), 0.0, None)
    if t.ndim != 1 or t.shape != g.shape:
        raise ValueError("pv_from_irradiance: t_utc and ghi must be 1-D arrays of equal length")
    if t.size == 0:
        return np.zeros(0)
    pv = site.pv
    zenith, azimuth = sun if sun is not None else _solar_position(t, site, solar_grid)
    doy = _day_of_year(t)
    dni_extra = np.asarray(pvlib.irradiance.get_extra_radiation(doy), dtype=np.float64)
    erbs = pvlib.irradiance.erbs(g, zenith, doy)
    b = np.asarray(erbs["dni"], dtype=np.float64)
    d = np.asarray(erbs["dhi"], dtype=np.float64)
    if dni is not None and dhi is not None:
        given_b = np.clip(np.asarray(dni, dtype=np.float64), 0.0, None)
        given_d = np.clip(np.asarray(dhi, dtype=np.float64), 0.0, None)
        ok = np.isfinite(given_b) & np.isfinite(given_d)
        b = np.where(ok, given_b, b)
        d = np.where(ok, given_d, d)
    up = zenith < 90.0
    b = np.where(up, b, 0.0)
    d = np.where(up, d, 0.0)
    sky = pvlib.irradiance.haydavies(
        pv.tilt_deg, pv.azimuth_deg, d, b, dni_extra, solar_zenith=zenith, solar_azimuth=azimuth
    )
    ground = pvlib.irradiance.get_ground_diffuse(pv.tilt_deg, g, albedo=albedo)
    aoi = pvlib.irradiance.aoi(pv.tilt_deg, pv.azimuth_deg, zenith, azimuth)
    beam = np.clip(b * np.cos(np.deg2rad(aoi)), 0.0, None) * np.where(up, 1.0, 0.0)
    iam = np.nan_to_num(np.asarray(pvlib.iam.physical(aoi), dtype=np.float64), nan=0.0)
    poa = beam + np.asarray(sky, dtype=np.float64) + np.asarray(ground, dtype=np.float64)
    effective = beam * iam + (poa - beam)
    if temp_air is None:
        air = np.full_like(t, DEFAULT_TEMP_AIR_C)
    else:
        air = np.broadcast_to(np.asarray(temp_air, dtype=np.float64), t.shape).astype(np.float64)
        air = np.where(np.isfinite(air), air, DEFAULT_TEMP_AIR_C)
    cell = _cell_temperature(t, np.nan_to_num(poa), air, wind_speed_m_s)
    pdc = pvlib.pvsystem.pvwatts_dc(effective, cell, pv.nameplate_w, pv.temperature_coefficient_per_c)
    pdc = np.asarray(pdc, dtype=np.float64) * (1.0 - dc_loss_pct / 100.0)
    pac = pvlib.inverter.pvwatts(
        pdc, pv.nameplate_w, eta_inv_nom=pv.inverter_efficiency, eta_inv_ref=INVERTER_ETA_REF
    )
    out = np.asarray(pac, dtype=np.float64)
    out = np.where(np.isnan(g), np.nan, np.clip(np.nan_to_num(out), 0.0, None))
    return out


def clear_sky_pv(t_utc: ArrayLike, site: Site) -> FloatArray:
    """Clear-sky AC power of the site's array [W]: Ineichen with pvlib's Linke turbidity climatology.

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s].
    site : config.schema.Site
        Location and array.

    Returns
    -------
    numpy.ndarray
        Clear-sky AC power [W] at `DEFAULT_TEMP_AIR_C`.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0)
    sun = solar_position(t, site)
    ghi, dni, dhi = clear_sky_irradiance(t, site, sun=sun)
    return pv_from_irradiance(t, ghi, site, dni=dni, dhi=dhi, sun=sun)


def clear_sky_irradiance(
    t_utc: ArrayLike, site: Site, *, sun: tuple[FloatArray, FloatArray] | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Clear-sky GHI, DNI and DHI [W/m2] at the site (Ineichen, Linke turbidity climatology).

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s].
    site : config.schema.Site
        Location.
    sun : (numpy.ndarray, numpy.ndarray), optional
        Apparent zenith and azimuth [deg] at the instants (`solar_position`), when already computed.

    Returns
    -------
    ghi, dni, dhi : numpy.ndarray
        Clear-sky irradiance components [W/m2].
    """
    import pandas as pd
    import pvlib

    t = np.asarray(t_utc, dtype=np.float64)
    index = pd.DatetimeIndex(pd.to_datetime(np.round(t * 1e3).astype(np.int64), unit="ms", utc=True))
    loc = pvlib.location.Location(site.latitude_deg, site.longitude_deg, altitude=site.altitude_m)
    position = None
    if sun is not None:
        position = pd.DataFrame(
            {"apparent_zenith": sun[0], "apparent_elevation": 90.0 - sun[0], "azimuth": sun[1]}, index=index
        )  # Ineichen reads the zenith only
    cs = loc.get_clearsky(index, model="ineichen", solar_position=position)
    ghi, dni, dhi = (
        np.asarray(cs[c].to_numpy(dtype=np.float64), dtype=np.float64) for c in ("ghi", "dni", "dhi")
    )
    return ghi, dni, dhi
