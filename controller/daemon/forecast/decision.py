"""The night-charge decision for one night, from a forecast or the error that prevented one (pure)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any, Literal

from config.schema import Setpoints
from controller.daemon.forecast.errors import ForecastError
from controller.daemon.forecast.ipma import NO_INFORMATION, IpmaDaily, IpmaDay
from controller.daemon.forecast.nights import forecast_date_for
from controller.timeutil import aware

FallbackPolicy = Literal["charge", "no-charge", "last-good"]


@dataclass(frozen=True, slots=True)
class GoodForecast:
    """A forecast that validated, and when it was fetched."""

    fetched_at: dt.datetime
    daily: IpmaDaily


@dataclass(frozen=True, slots=True)
class FallbackState:
    """What `decide_night` may fall back on: the configured policy, earlier good forecasts (newest first)."""

    policy: FallbackPolicy
    recent: tuple[GoodForecast, ...] = ()


@dataclass(frozen=True, slots=True)
class ForecastDecision:
    date: dt.date  # the night: the local date of its decision time
    forecast_date: dt.date  # the forecastDate looked up
    id_weather_type: int | None  # the IPMA id the decision rests on (or the no-information id seen)
    cloudy: bool  # True = charge tonight
    fallback_used: bool
    reason: str
    data_update: str | None = None  # IPMA's issue time of the forecast used
    fetched_at: dt.datetime | None = None  # when that forecast was fetched
    decided_at: dt.datetime | None = None

    @property
    def basis(self) -> Literal["forecast", "last-good", "fallback-charge", "fallback-no-charge"]:
        """What the decision rests on, in a word: the forecast of the night, an earlier forecast
        (``last-good``), or the configured policy (``fallback-charge``, ``fallback-no-charge``; the latter
        also when ``last-good`` found no earlier forecast)."""
        if not self.fallback_used:
            return "forecast"
        if self.data_update is not None:
            return "last-good"
        return "fallback-charge" if self.cloudy else "fallback-no-charge"

    def summary(self) -> dict[str, Any]:
        """The one-line answer of `vrfb-ems forecast`."""
        return {
            "date": self.date.isoformat(),
            "id_weather_type": self.id_weather_type,
            "cloudy": self.cloudy,
            "fallback_used": self.fallback_used,
            "reason": self.reason,
        }

    def to_json(self) -> dict[str, Any]:
        return {
            **self.summary(),
            "forecast_date": self.forecast_date.isoformat(),
            "data_update": self.data_update,
            "fetched_at": iso_or_none(self.fetched_at),
            "decided_at": iso_or_none(self.decided_at),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> ForecastDecision:
        wt = obj.get("id_weather_type")
        return cls(
            date=dt.date.fromisoformat(obj["date"]),
            forecast_date=dt.date.fromisoformat(obj.get("forecast_date") or obj["date"]),
            id_weather_type=None if wt is None else int(wt),
            cloudy=bool(obj["cloudy"]),
            fallback_used=bool(obj["fallback_used"]),
            reason=str(obj["reason"]),
            data_update=obj.get("data_update"),
            fetched_at=parse_utc(obj.get("fetched_at")),
            decided_at=parse_utc(obj.get("decided_at")),
        )


def iso_or_none(t: dt.datetime | None) -> str | None:
    """An instant of the decisions file: ISO 8601 in UTC, or None."""
    return None if t is None else t.astimezone(dt.UTC).isoformat()


def parse_utc(text: object) -> dt.datetime | None:
    """An instant of the decisions file back (naive text is UTC); None for anything but text."""
    if not isinstance(text, str):
        return None
    return aware(dt.datetime.fromisoformat(text), dt.UTC)


def _verdict(cloudy: bool) -> str:
    return "charge" if cloudy else "no charge"


def _usable(daily: IpmaDaily, forecast_date: dt.date) -> tuple[IpmaDay | None, str]:
    """The entry for `forecast_date` if it carries a forecast, else None and why not."""
    day = daily.day(forecast_date)
    if day is None:
        dates = sorted(d.forecast_date for d in daily.data)
        covers = f"{dates[0]}..{dates[-1]}" if dates else "no dates"
        return (
            None,
            f"no entry for {forecast_date} in the forecast of {daily.data_update} (it covers {covers})",
        )
    if day.id_weather_type in NO_INFORMATION or day.id_weather_type < 0:
        return day, f"idWeatherType {day.id_weather_type} for {forecast_date} means no information"
    return day, ""


def decide_night(
    source: IpmaDaily | ForecastError,
    date: dt.date,
    setpoints: Setpoints,
    fallback: FallbackState,
    *,
    fetched_at: dt.datetime | None = None,
) -> ForecastDecision:
    """The night-charge decision for the night of `date` (pure).

    source : the forecast just fetched, or why none could be had.
    date : the night, i.e. the local date of its decision time; the entry used is `forecast_date_for`.
    setpoints : `cloudy_weather_types` says which ids arm the charge.
    fallback : used when `source` gives no valid entry (an error, no entry for the date, -99 or 0):
        "charge" arms, "no-charge" does not, "last-good" takes the newest earlier forecast that holds a
        valid entry for the date, and does not charge when there is none.
    fetched_at : when `source` was fetched (recorded in the decision).
    """
    forecast_date = forecast_date_for(date, setpoints.night_charge)
    cloudy_set = setpoints.cloudy_weather_types
    seen: int | None = None
    if isinstance(source, ForecastError):
        problem = source.reason
    else:
        day, problem = _usable(source, forecast_date)
        if day is not None and not problem:
            cloudy = day.id_weather_type in cloudy_set
            return ForecastDecision(
                date=date,
                forecast_date=forecast_date,
                id_weather_type=day.id_weather_type,
                cloudy=cloudy,
                fallback_used=False,
                reason=(
                    f"IPMA idWeatherType {day.id_weather_type} for {forecast_date} (forecast of "
                    f"{source.data_update}) is {'' if cloudy else 'not '}in the cloudy set: "
                    f"{_verdict(cloudy)}"
                ),
                data_update=source.data_update,
                fetched_at=fetched_at,
            )
        seen = None if day is None else day.id_weather_type

    def fell_back(
        id_weather_type: int | None, cloudy: bool, how: str, good: GoodForecast | None = None
    ) -> ForecastDecision:
        return ForecastDecision(
            date=date,
            forecast_date=forecast_date,
            id_weather_type=id_weather_type,
            cloudy=cloudy,
            fallback_used=True,
            reason=f"{problem}; fallback {how}",
            data_update=None if good is None else good.daily.data_update,
            fetched_at=None if good is None else good.fetched_at,
        )

    if fallback.policy == "charge":
        return fell_back(seen, True, "charge")
    if fallback.policy == "no-charge":
        return fell_back(seen, False, "no-charge")
    for good in fallback.recent:
        day, why_not = _usable(good.daily, forecast_date)
        if day is not None and not why_not:
            cloudy = day.id_weather_type in cloudy_set
            how = (
                f"last-good: idWeatherType {day.id_weather_type} for {forecast_date} from the forecast of "
                f"{good.daily.data_update} fetched {iso_or_none(good.fetched_at)}: {_verdict(cloudy)}"
            )
            return fell_back(day.id_weather_type, cloudy, how, good)
    return fell_back(seen, False, f"last-good: no earlier forecast holds {forecast_date}, so no charge")
