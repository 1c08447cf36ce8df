"""Open-Meteo's hourly forecast of irradiance on the array's plane: the request, and the validation of
an answer (pure).

``GET /v1/forecast?latitude=..&longitude=..&hourly=global_tilted_irradiance,temperature_2m&tilt=..
&azimuth=..&timeformat=unixtime&start_date=..&end_date=..``: times in seconds UTC, each the END of the
hour whose mean the values are (so a value stamped T belongs to the step starting T - 1 h).
Open-Meteo's azimuth is 0 = south, -90 = east, 90 = west; the configuration's (pvlib's) is 180 = south.
Negative GTI has been reported (open-meteo issue 1355): clipped at 0. An error is HTTP 400 with
``{"error": true, "reason": "..."}``, said to come with HTTP 200 at times, so the ``error`` key is checked
whatever the status; HTTP 429 is the rate limit.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlencode

import numpy as np

from config.schema import Site
from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short
from controller.pvforecast import HOUR_S
from controller.pvforecast.base import FloatArray

FORECAST_PATH = "/v1/forecast"
HOURLY = ("global_tilted_irradiance", "temperature_2m")
MAX_BODY_BYTES = 1 << 20  # 16 days of two hourly variables is about 15 kB
MAX_GTI_W_M2 = 1500.0  # above the solar constant on any plane: not irradiance
MIN_GTI_W_M2 = -50.0  # a small negative GTI at night is a known artefact (clipped at 0); below: garbage
TEMPERATURE_RANGE_C = (-80.0, 65.0)


@dataclass(frozen=True)
class OpenMeteoHourly:
    """A validated answer: the hourly steps' start times [s UTC], GTI [W/m2] (>= 0) and air temperature
    [degC], and the grid point Open-Meteo answered for [deg]."""

    t_utc: FloatArray
    gti_w_m2: FloatArray
    temp_air_c: FloatArray
    latitude_deg: float
    longitude_deg: float


def open_meteo_azimuth(pvlib_azimuth_deg: float) -> float:
    """The configuration's azimuth (pvlib: 0 = N, 90 = E, 180 = S) as Open-Meteo's (0 = S, -90 = E) [deg]."""
    return pvlib_azimuth_deg % 360.0 - 180.0


def forecast_url(base_url: str, site: Site, first_utc: float, last_utc: float) -> str:
    """The request for the hours whose steps start from `first_utc` to `last_utc` [s UTC]: whole UTC dates
    from the first step's to the last step's end."""
    first = dt.datetime.fromtimestamp(first_utc, dt.UTC).date()
    last = dt.datetime.fromtimestamp(last_utc + HOUR_S, dt.UTC).date()
    query = {
        "latitude": f"{site.latitude_deg:.4f}",
        "longitude": f"{site.longitude_deg:.4f}",
        "hourly": ",".join(HOURLY),
        "tilt": f"{site.pv.tilt_deg:g}",
        "azimuth": f"{open_meteo_azimuth(site.pv.azimuth_deg):g}",
        "timeformat": "unixtime",
        "start_date": first.isoformat(),
        "end_date": last.isoformat(),
    }
    return base_url.rstrip("/") + FORECAST_PATH + "?" + urlencode(query, safe=",")


def parse_hourly(
    status: int, phrase: str, body: bytes, url: str, site: Site, max_offset_deg: float
) -> OpenMeteoHourly:
    """Validate an answer; ForecastError (and nothing else) when it is not a usable forecast for `site`."""
    payload = _json(body)
    reason = payload.get("reason") if isinstance(payload, dict) else None
    said = f": {short(str(reason), 80)!r}" if reason is not None else _snippet(body)
    if status == 429:
        raise ForecastError(ForecastErrorKind.RATE_LIMITED, f"HTTP 429 from {url} (rate limited){said}")
    if not 200 <= status < 300:
        raise ForecastError(
            ForecastErrorKind.HTTP_STATUS, f"HTTP {status} {short(phrase, 40)} from {url}{said}"
        )
    if payload is None:
        raise ForecastError(ForecastErrorKind.NOT_JSON, f"the body from {url} is not JSON{_snippet(body)}")
    if not isinstance(payload, dict):
        raise ForecastError(
            ForecastErrorKind.SCHEMA, f"the top level is {type(payload).__name__}, not an object"
        )
    if payload.get("error") not in (None, False):
        raise ForecastError(ForecastErrorKind.SCHEMA, f"an error answer with HTTP {status}{said}")
    lat, lon = _number(payload, "latitude"), _number(payload, "longitude")
    if abs(lat - site.latitude_deg) > max_offset_deg or abs(lon - site.longitude_deg) > max_offset_deg:
        raise ForecastError(
            ForecastErrorKind.SCHEMA,
            f"the answer is for {lat:.4f}, {lon:.4f}, not the site's {site.latitude_deg:.4f}, "
            f"{site.longitude_deg:.4f} (more than {max_offset_deg:g} deg apart)",
        )
    hourly = payload.get("hourly")
    if not isinstance(hourly, dict):
        raise ForecastError(ForecastErrorKind.SCHEMA, "hourly: missing or not an object")
    times = _values(hourly, "time")
    gti = _values(hourly, HOURLY[0])
    temp = _values(hourly, HOURLY[1])
    if not times.size:
        raise ForecastError(ForecastErrorKind.EMPTY, "hourly.time has no values")
    if not (gti.size == temp.size == times.size):
        raise ForecastError(
            ForecastErrorKind.SCHEMA,
            f"hourly lengths differ: time {times.size}, {HOURLY[0]} {gti.size}, {HOURLY[1]} {temp.size}",
        )
    if not np.all(np.isfinite(times)) or np.any(times % HOUR_S != 0) or np.any(np.diff(times) != HOUR_S):
        raise ForecastError(
            ForecastErrorKind.SCHEMA, "hourly.time: not whole hours one hour apart (unixtime)"
        )
    for name, values in ((HOURLY[0], gti), (HOURLY[1], temp)):
        missing = np.flatnonzero(~np.isfinite(values))
        if missing.size:
            raise ForecastError(
                ForecastErrorKind.SCHEMA,
                f"hourly.{name}: {missing.size} of {values.size} values missing (null or NaN), the first at "
                f"{_iso(times[missing[0]])}",
            )
    if gti.min() < MIN_GTI_W_M2:
        at = _iso(times[int(np.argmin(gti))])
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{HOURLY[0]}: {gti.min():g} W/m2 at {at}")
    if gti.max() > MAX_GTI_W_M2:
        at = _iso(times[int(np.argmax(gti))])
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{HOURLY[0]}: {gti.max():g} W/m2 at {at}")
    low, high = TEMPERATURE_RANGE_C
    if temp.min() < low or temp.max() > high:
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{HOURLY[1]}: outside {low:g}..{high:g} degC")
    return OpenMeteoHourly(times - HOUR_S, np.clip(gti, 0.0, None), temp, lat, lon)


def _json(body: bytes) -> Any:
    try:
        return json.loads(body)
    except (ValueError, RecursionError):  # RecursionError: JSON nested thousands deep
        return None


def _number(payload: dict[str, Any], key: str) -> float:
    value = payload.get(key)
    try:  # an integer beyond a float's range overflows
        number = float(value) if isinstance(value, int | float) and not isinstance(value, bool) else math.nan
    except OverflowError:
        number = math.nan
    if not math.isfinite(number):
        raise ForecastError(
            ForecastErrorKind.SCHEMA, f"{key}: expected a number, got {short(repr(value), 40)}"
        )
    return number


def _values(hourly: dict[str, Any], key: str) -> FloatArray:
    """A list of numbers as floats, null as NaN; ForecastError when it is not such a list."""
    values = hourly.get(key)
    if not isinstance(values, list):
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{key}: missing or not a list")
    if not all(v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in values):
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{key}: not a list of numbers")
    try:
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    except OverflowError:  # an integer beyond a float's range
        raise ForecastError(ForecastErrorKind.SCHEMA, f"hourly.{key}: a number out of range") from None


def _iso(t_utc: float) -> str:
    return dt.datetime.fromtimestamp(t_utc, dt.UTC).isoformat(timespec="minutes")


def _snippet(body: bytes) -> str:
    text = " ".join(body[:120].decode("utf-8", errors="replace").split())
    return f": {text[:80]!r}" if text else ""
