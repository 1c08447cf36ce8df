"""PV AC power of the site's array from plane-of-array irradiance (pvlib), and the clear-sky PV of a
simple model with numpy alone (pure).

pvlib comes with the project's ``sim`` extra only, not with the daemon's base dependencies: it is imported
inside `pv_from_poa`, and a daemon installed without it gets `PVLIB_MISSING` as a `PvForecastError`.
`clear_sky_pv` needs numpy only, so the ``ipma-class`` forecast (the fallback) works on every install.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from config.schema import Config, PvArray, Site
from controller.pvforecast.base import FloatArray, PvForecastError

PVLIB_MISSING = "the open-meteo forecast needs pvlib: pip install 'vrfb-ems[sim]'"

# The same choices as the offline simulator's chain (simulator/profiles/pv.py), which the core may not import
DC_LOSS_PCT = 8.77
"""DC losses of the PVWatts model [%] (soiling, mismatch, wiring, connections, LID, nameplate)."""
INVERTER_ETA_REF = 0.9637
"""Reference efficiency of the PVWatts inverter curve [-] (pvlib default)."""
MODULE_TEMPERATURE_MODEL = "open_rack_glass_polymer"
"""SAPM cell-temperature parameters (rack-mounted roof array)."""
WIND_SPEED_M_S = 1.0
"""Wind speed of the cell-temperature model [m/s] (the forecast asks for none)."""
ALBEDO = 0.2
"""Ground reflectance of the clear-sky model's transposition [-] (Open-Meteo's GTI assumes the same)."""


def ac_limit_w(config: Config) -> float:
    """The PV inverter's rated AC power [W]: `devices.pv_inverter`'s, else the PV nameplate."""
    pv_inverter = config.devices.pv_inverter
    nameplate = config.site.pv.nameplate_w
    return nameplate if pv_inverter is None else pv_inverter.rated_w(nameplate)


def pv_from_poa(poa_w_m2: ArrayLike, temp_air_c: ArrayLike, pv: PvArray, ac_limit_w: float) -> FloatArray:
    """AC power of the array [W] from plane-of-array irradiance, with pvlib.

    SAPM cell temperature (open rack, `WIND_SPEED_M_S`), PVWatts DC (`pv.nameplate_w` at 1000 W/m2 and
    25 degC, `pv.temperature_coefficient_per_c`) less `DC_LOSS_PCT`, PVWatts inverter
    (`pv.inverter_efficiency`), clipped at `ac_limit_w`. No incidence-angle loss: the irradiance given is
    what reaches the cells.

    Parameters
    ----------
    poa_w_m2 : array_like
        Irradiance on the plane of the array [W/m2]; negative values count as 0.
    temp_air_c : array_like
        Air temperature [degC], the same shape.
    pv : config.schema.PvArray
        The array.
    ac_limit_w : float
        The inverter's rated AC power [W].

    Returns
    -------
    numpy.ndarray
        AC power [W], >= 0.
    """
    try:  # lazily: pvlib is in the `sim` extra, not in the daemon's dependencies
        import pvlib
    except ImportError as exc:
        raise PvForecastError(PVLIB_MISSING) from exc
    poa = np.clip(np.asarray(poa_w_m2, dtype=np.float64), 0.0, None)
    air = np.asarray(temp_air_c, dtype=np.float64)
    params = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"][MODULE_TEMPERATURE_MODEL]
    cell = pvlib.temperature.sapm_cell(poa, air, WIND_SPEED_M_S, **params)
    pdc = pvlib.pvsystem.pvwatts_dc(poa, cell, pv.nameplate_w, pv.temperature_coefficient_per_c)
    pdc = np.asarray(pdc, dtype=np.float64) * (1.0 - DC_LOSS_PCT / 100.0)
    pac = pvlib.inverter.pvwatts(
        pdc, pv.nameplate_w, eta_inv_nom=pv.inverter_efficiency, eta_inv_ref=INVERTER_ETA_REF
    )
    return np.clip(np.nan_to_num(np.asarray(pac, dtype=np.float64)), 0.0, ac_limit_w)


def clear_sky_pv(t_utc: ArrayLike, site: Site, ac_limit_w: float) -> FloatArray:
    """Clear-sky AC power of the site's array at the instants [W], from a simple model with numpy alone.

    Solar position from NOAA's low-accuracy formulas (about 0.5 deg); Meinel's clear-sky beam
    (DNI = 1353 * 0.7 ** AM ** 0.678, Kasten-Young air mass) with a diffuse of 10 % of it; an isotropic
    transposition to the array (`ALBEDO`); cell temperature 15 degC + 0.03 degC per W/m2; the array's
    temperature coefficient, `DC_LOSS_PCT` and the inverter's nominal efficiency; clipped at
    `ac_limit_w`. A coarse profile for the class-based estimate (``ipma-class``), not a physics model:
    the simulator's pvlib chain is the reference.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    lat = np.deg2rad(site.latitude_deg)
    day = np.floor(t / 86400.0)
    hour = (t - day * 86400.0) / 3600.0
    doy = (day.astype("datetime64[D]") - day.astype("datetime64[D]").astype("datetime64[Y]")).astype(float)
    g = 2.0 * np.pi / 365.0 * (doy + (hour - 12.0) / 24.0)
    eqtime_min = 229.18 * (0.000075 + 0.001868 * np.cos(g) - 0.032077 * np.sin(g)
                           - 0.014615 * np.cos(2 * g) - 0.040849 * np.sin(2 * g))  # fmt: skip
    decl = (0.006918 - 0.399912 * np.cos(g) + 0.070257 * np.sin(g) - 0.006758 * np.cos(2 * g)
            + 0.000907 * np.sin(2 * g) - 0.002697 * np.cos(3 * g) + 0.00148 * np.sin(3 * g))  # fmt: skip
    solar_min = hour * 60.0 + eqtime_min + 4.0 * site.longitude_deg
    ha = np.deg2rad(solar_min / 4.0 - 180.0)
    cos_z = np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(ha)
    zenith = np.rad2deg(np.arccos(np.clip(cos_z, -1.0, 1.0)))
    sun_az = np.arctan2(np.sin(ha), np.cos(ha) * np.sin(lat) - np.tan(decl) * np.cos(lat)) + np.pi
    up = zenith < 90.0
    kasten_young = 0.50572 * np.clip(96.07995 - zenith, 1e-3, None) ** -1.6364
    air_mass = 1.0 / (np.clip(cos_z, 1e-6, None) + kasten_young)
    dni = np.where(up, 1353.0 * 0.7 ** (air_mass**0.678), 0.0)
    dhi = 0.1 * dni
    ghi = dni * np.clip(cos_z, 0.0, None) + dhi
    tilt, array_az = np.deg2rad(site.pv.tilt_deg), np.deg2rad(site.pv.azimuth_deg)
    sin_z = np.sqrt(np.clip(1.0 - cos_z**2, 0.0, None))
    cos_aoi = cos_z * np.cos(tilt) + sin_z * np.sin(tilt) * np.cos(sun_az - array_az)
    poa = (dni * np.clip(cos_aoi, 0.0, None) + dhi * (1.0 + np.cos(tilt)) / 2.0
           + ALBEDO * ghi * (1.0 - np.cos(tilt)) / 2.0)  # fmt: skip
    cell_c = 15.0 + 0.03 * poa
    pv = site.pv
    dc = pv.nameplate_w * poa / 1000.0 * (1.0 + pv.temperature_coefficient_per_c * (cell_c - 25.0))
    ac = dc * (1.0 - DC_LOSS_PCT / 100.0) * pv.inverter_efficiency
    return np.asarray(np.clip(ac, 0.0, ac_limit_w), dtype=np.float64)


def step_instants(t_utc: FloatArray, step_s: float, samples: int = 6) -> FloatArray:
    """The instants that sample each step [t, t + step_s) for its mean: `samples` midpoints of equal
    parts of it [s UTC], shape (steps, samples)."""
    offsets = (np.arange(samples, dtype=np.float64) + 0.5) * step_s / samples
    return np.asarray(t_utc[:, None] + offsets[None, :], dtype=np.float64)
