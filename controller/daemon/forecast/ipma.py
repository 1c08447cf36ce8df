"""IPMA's daily city forecast: its data (pydantic models) and the validation of an answer (pure).

`/open-data/forecast/meteorology/cities/daily/{globalIdLocal}.json`: up to 5 days for one location. Each
day: forecastDate ("YYYY-MM-DD"), idWeatherType, and strings for the numbers ("-99.0" = no data);
``idWeatherType`` -99 and 0 mean "no information".
"""

from __future__ import annotations

import datetime as dt
import json
import re
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short

DAILY_PATH = "/forecast/meteorology/cities/daily/{location_id}.json"
NO_INFORMATION = frozenset({-99, 0})  # IPMA idWeatherType values that carry no forecast
MAX_BODY_BYTES = 1 << 20  # a daily forecast is about 2 kB


class IpmaDay(BaseModel):
    """One day of the daily city forecast. Numbers other than the ids are strings ("2.0", "-99.0")."""

    model_config = ConfigDict(extra="allow", frozen=True, populate_by_name=True, coerce_numbers_to_str=True)

    forecast_date: dt.date = Field(alias="forecastDate")
    id_weather_type: int = Field(alias="idWeatherType")
    precipita_prob: str | None = Field(None, alias="precipitaProb")
    t_min: str | None = Field(None, alias="tMin")
    t_max: str | None = Field(None, alias="tMax")
    pred_wind_dir: str | None = Field(None, alias="predWindDir")
    class_wind_speed: int | None = Field(None, alias="classWindSpeed")
    class_prec_int: int | None = Field(None, alias="classPrecInt")
    latitude: str | None = None
    longitude: str | None = None

    @field_validator("forecast_date", mode="before")
    @classmethod
    def _iso_date(cls, value: object) -> object:
        if not isinstance(value, str) or not re.fullmatch(r"\d{4}-\d{2}-\d{2}", value):
            raise ValueError(f"expected a date 'YYYY-MM-DD', got {value!r}")
        return value


class IpmaDaily(BaseModel):
    """`/forecast/meteorology/cities/daily/{globalIdLocal}.json`: up to 5 days for one location."""

    model_config = ConfigDict(extra="allow", frozen=True, populate_by_name=True, coerce_numbers_to_str=True)

    owner: str
    country: str
    data: list[IpmaDay]
    global_id_local: int = Field(alias="globalIdLocal")
    data_update: str | None = Field(
        None,
        alias="dataUpdate",
        description="when IPMA issued it, local time ISO 8601; None when missing (then it is refused as "
        "stale: its age is unknown)",
    )

    def day(self, date: dt.date) -> IpmaDay | None:
        """The entry whose forecastDate is `date`, if any."""
        return next((d for d in self.data if d.forecast_date == date), None)

    def raw(self) -> dict[str, Any]:
        """The forecast in IPMA's own field names (unknown fields included), for persistence."""
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


def daily_url(base_url: str, location_id: int) -> str:
    return base_url.rstrip("/") + DAILY_PATH.format(location_id=location_id)


def parse_daily(
    status: int, phrase: str, content_type: str, body: bytes, url: str, location_id: int
) -> IpmaDaily:
    """Validate an answer of the daily city forecast; ForecastError (and nothing else) when it is not one."""
    if not 200 <= status < 300:
        raise ForecastError(
            ForecastErrorKind.HTTP_STATUS,
            f"HTTP {status} {short(phrase, 40)} from {url}{_snippet(body, ': ')}",
        )
    try:
        payload = json.loads(body)
    except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested thousands deep
        what = f" ({short(content_type, 60)})" if content_type else ""
        raise ForecastError(
            ForecastErrorKind.NOT_JSON, f"the body{what} from {url} is not JSON{_snippet(body, ': ')}"
        ) from exc
    if not isinstance(payload, dict):
        raise ForecastError(
            ForecastErrorKind.SCHEMA, f"the top level is {type(payload).__name__}, not an object"
        )
    try:
        daily = IpmaDaily.model_validate(payload)
    except ValidationError as exc:
        raise ForecastError(ForecastErrorKind.SCHEMA, _validation_detail(exc)) from exc
    except (ValueError, TypeError, RecursionError) as exc:  # a validator that failed in an unforeseen way
        raise ForecastError(ForecastErrorKind.SCHEMA, f"cannot be validated: {type(exc).__name__}") from exc
    if daily.global_id_local != location_id:
        raise ForecastError(
            ForecastErrorKind.SCHEMA,
            f"globalIdLocal {daily.global_id_local} is not the requested {location_id}",
        )
    if not daily.data:
        raise ForecastError(
            ForecastErrorKind.EMPTY, f"the forecast of {short(str(daily.data_update), 40)} has no days"
        )
    return daily


def _snippet(body: bytes, lead: str) -> str:
    text = " ".join(body[:120].decode("utf-8", errors="replace").split())
    return f"{lead}{text[:80]!r}" if text else ""


def _validation_detail(exc: ValidationError) -> str:
    errors = exc.errors()
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"]) or "<top level>"
    more = f" [and {len(errors) - 1} more]" if len(errors) > 1 else ""
    return f"{short(where, 60)}: {short(str(first['msg']), 120)}{more}"
