"""The day-ahead forecast that arms night charging: the IPMA client, the decision and the 01:30 service.

Three layers, each usable alone:

- `fetch_daily` (async): one GET of IPMA's daily city forecast under one total deadline (connection,
  headers and body, however slowly they come), validated with pydantic (`parse_daily`, pure); every
  failure becomes a `ForecastError` whose `kind` says what went wrong (timeout, TLS, network, HTTP status,
  non-JSON body, schema mismatch, empty data).
- `decide` (pure): the night-charge decision for one night from a forecast or an error, the setpoints and
  the fallback policy. It takes the entry whose ``forecastDate`` is the local date being prepared for, never
  "the first entry"; ``idWeatherType`` -99 and 0 mean "no information".
- `ForecastService` (async): fetches on the event loop (cancelled at once on shutdown), retries with
  exponential backoff until the charge start, decides, logs one event and persists the decision
  atomically in the data folder, so that a daemon restarted during the night resumes an armed charge.

Dates. A *night* is named by the local date of its decision time (`controller.decision.night_date`), and
the service keys its decisions by that date: ``cloudy_for(night_date(t_local_s, sp))`` is what the control
loop passes to the core. The forecast entry used is the local date of the night's ``end_time``: the day the
charge prepares for. With the default times (decision 01:30, start 02:00, end 08:00) both are the same date.

Local times are resolved in the site's time zone: a wall-clock time that occurs twice (the fall-back hour)
means its first occurrence, one that does not exist (the spring-forward gap) means the end of the gap.

What the daemon calls (all from inside its running event loop)::

    service = ForecastService(config, data_dir, on_decision=metrics_callback)  # reads persisted decisions
    await service.run_missed(now)                        # at start-up: a 01:30 run missed while down
    scheduler = make_scheduler(config)                   # controller.daemon.scheduler
    start_forecast_schedule(scheduler, service, config)  # the daily job at the decision time
    ControlLoop(config, ..., forecast=service)           # the loop calls service.cloudy_for(date)
    service.update_setpoints(config.setpoints)           # after a live edit; then start_forecast_schedule
                                                         # again if the decision time changed

- `ForecastService.cloudy_for(date) -> bool | None`: the loop's `ForecastSource` protocol. True arms the
  night charge, False does not, None means not decided (yet); `controller.decision.decide` passes these to
  the core's ``forecast_cloudy`` as 1, 0 and -1.
- `ForecastService.run(date) -> ForecastDecision` (async): fetch with retries, decide, log, persist; it
  never raises for network or data problems (the fallback decides).
- `ForecastService.run_missed(now=None) -> ForecastDecision | None` (async): runs the night's decision if
  its decision time has passed, its window has not ended and nothing is persisted for it.
- `start_forecast_schedule(scheduler, service, config) -> Job`: re-exported here from
  `controller.daemon.scheduler`, which holds the DST-safe trigger.
- `run_forecast_cli(config_path, ipma_base_url, date) -> int`: `vrfb-ems forecast`.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import enum
import json
import os
import re
import ssl
import sys
import tempfile
import zoneinfo
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import urlsplit

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from config.loader import ConfigError, load_config
from config.schema import Config, Forecast, NightCharge, Setpoints

if TYPE_CHECKING:
    from apscheduler.job import Job
    from apscheduler.schedulers.asyncio import AsyncIOScheduler

log = structlog.get_logger(__name__)

DAILY_PATH = "/forecast/meteorology/cities/daily/{location_id}.json"
NO_INFORMATION = frozenset({-99, 0})  # IPMA idWeatherType values that carry no forecast
DECISIONS_FILE = "forecast-decisions.json"
KEEP_DECISIONS = 30  # decisions kept in the file, newest nights
KEEP_FORECASTS = 5  # good raw forecasts kept for the last-good fallback (IPMA covers 5 days)
MAX_BODY_BYTES = 1 << 20  # a daily forecast is about 2 kB
STATE_VERSION = 1

FallbackPolicy = Literal["charge", "no-charge", "last-good"]
Clock = Callable[[], dt.datetime]  # returns an aware UTC datetime
Sleep = Callable[[float], Awaitable[None]]

_HEADERS = {"Accept": "application/json", "User-Agent": "vrfb-ems (night-charge forecast)"}


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


# --- errors ------------------------------------------------------------------------------------------


class ForecastErrorKind(enum.StrEnum):
    TIMEOUT = "timeout"
    TLS = "tls"
    NETWORK = "network"
    BAD_URL = "bad-url"
    HTTP_STATUS = "http-status"
    NOT_JSON = "not-json"
    SCHEMA = "schema"
    EMPTY = "empty"
    INTERNAL = "internal"


class ForecastError(Exception):
    """No usable forecast could be fetched; `kind` says why, `detail` says what exactly."""

    def __init__(self, kind: ForecastErrorKind, detail: str) -> None:
        self.kind, self.detail = kind, detail
        super().__init__(self.reason)

    @property
    def reason(self) -> str:
        return f"{self.kind.value}: {self.detail}"


# --- the IPMA daily city forecast ---------------------------------------------------------------------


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
    data_update: str = Field(alias="dataUpdate", description="when IPMA issued it, local time ISO 8601")

    def day(self, date: dt.date) -> IpmaDay | None:
        """The entry whose forecastDate is `date`, if any."""
        return next((d for d in self.data if d.forecast_date == date), None)

    def raw(self) -> dict[str, Any]:
        """The forecast in IPMA's own field names (unknown fields included), for persistence."""
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


def daily_url(base_url: str, location_id: int) -> str:
    return base_url.rstrip("/") + DAILY_PATH.format(location_id=location_id)


async def fetch_daily(base_url: str, location_id: int, timeout_s: float) -> IpmaDaily:
    """GET and validate the daily city forecast of `location_id`, all within `timeout_s` [s].

    `timeout_s` is one deadline for the whole exchange: the connection (name lookup, TCP, TLS), the
    status line and headers, and the body, however slowly a server sends them. Raises ForecastError on
    every failure, raised from the original exception where there is one.
    """
    url = daily_url(base_url, location_id)
    try:
        async with asyncio.timeout(timeout_s):
            status, phrase, headers, body = await http_get(url, _HEADERS, MAX_BODY_BYTES)
    except TimeoutError as exc:
        raise ForecastError(
            ForecastErrorKind.TIMEOUT, f"no complete answer from {_short(url)} within {timeout_s:g} s"
        ) from exc
    return parse_daily(status, phrase, headers.get("content-type", ""), body, _short(url), location_id)


def parse_daily(
    status: int, phrase: str, content_type: str, body: bytes, url: str, location_id: int
) -> IpmaDaily:
    """Validate an answer of the daily city forecast; ForecastError (and nothing else) when it is not one."""
    if not 200 <= status < 300:
        raise ForecastError(
            ForecastErrorKind.HTTP_STATUS,
            f"HTTP {status} {_short(phrase, 40)} from {url}{_snippet(body, ': ')}",
        )
    try:
        payload = json.loads(body)
    except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested thousands deep
        what = f" ({_short(content_type, 60)})" if content_type else ""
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
            ForecastErrorKind.EMPTY, f"the forecast of {_short(daily.data_update, 40)} has no days"
        )
    return daily


MAX_HEADER_LINE = 8192
MAX_HEADERS = 100


async def http_get(
    url: str, headers: dict[str, str], max_body: int
) -> tuple[int, str, dict[str, str], bytes]:
    """One HTTP/1.1 GET on a fresh connection: (status, reason phrase, headers lower-cased, body).

    Small on purpose, so that a caller's asyncio deadline covers every step and cancels it cleanly (a
    blocking client in a thread cannot be stopped): no redirects, no proxies, no compression. The body is
    read by Content-Length, chunks, or up to the end of the connection, and at most `max_body` bytes.
    Raises ForecastError (bad-url, network, tls, not-json for a body too large).
    """
    shown = _short(url)
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:  # an unclosed IPv6 bracket, a port out of range
        raise ForecastError(ForecastErrorKind.BAD_URL, f"{shown!r}: {exc}") from exc
    host = parts.hostname
    if parts.scheme not in ("http", "https") or not host:
        raise ForecastError(ForecastErrorKind.BAD_URL, f"{shown!r}: not an http:// or https:// URL")
    tls = ssl.create_default_context() if parts.scheme == "https" else None
    target = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    lines = [f"GET {target} HTTP/1.1", f"Host: {parts.netloc}", *(f"{k}: {v}" for k, v in headers.items()),
             "Accept-Encoding: identity", "Connection: close"]  # fmt: skip
    try:
        request = ("\r\n".join(lines) + "\r\n\r\n").encode("ascii")
    except UnicodeEncodeError as exc:
        raise ForecastError(ForecastErrorKind.BAD_URL, f"{shown!r}: not an ASCII URL") from exc
    try:
        reader, writer = await asyncio.open_connection(
            host, port or (443 if tls else 80), ssl=tls, server_hostname=host if tls else None,
            limit=MAX_HEADER_LINE,
        )  # fmt: skip
    except ssl.SSLError as exc:
        raise ForecastError(
            ForecastErrorKind.TLS, f"TLS failure with {shown}: {_short(str(exc), 99)}"
        ) from exc
    except OSError as exc:  # refused, unreachable, name lookup failed
        raise ForecastError(ForecastErrorKind.NETWORK, f"cannot reach {shown}: {_os_error(exc)}") from exc
    except ValueError as exc:  # a host name IDNA cannot encode (a label over 63 characters)
        raise ForecastError(ForecastErrorKind.BAD_URL, f"{shown!r}: {_short(str(exc), 99)}") from exc
    try:
        writer.write(request)
        await writer.drain()
        status, phrase = _status_line(await reader.readline(), shown)
        fields: dict[str, str] = {}
        for _ in range(MAX_HEADERS + 1):
            line = await reader.readline()
            if line in (b"\r\n", b"\n", b""):
                break
            name, sep, value = line.decode("latin-1").partition(":")
            if sep:
                fields[name.strip().lower()] = value.strip()
        else:
            raise ForecastError(ForecastErrorKind.NETWORK, f"{shown} sent more than {MAX_HEADERS} headers")
        body = await _read_body(reader, fields, max_body, shown)
    except ForecastError:
        raise
    except ssl.SSLError as exc:
        raise ForecastError(
            ForecastErrorKind.TLS, f"TLS failure with {shown}: {_short(str(exc), 99)}"
        ) from exc
    except (OSError, EOFError, ValueError) as exc:  # reset, a truncated answer, a line over the limit
        raise ForecastError(
            ForecastErrorKind.NETWORK, f"bad or broken answer from {shown}: {_os_error(exc)}"
        ) from exc
    finally:
        writer.close()
    return status, phrase, fields, body


def _status_line(line: bytes, url: str) -> tuple[int, str]:
    parts = line.decode("latin-1").split(None, 2)
    if len(parts) < 2 or not parts[0].startswith("HTTP/") or not parts[1].isdigit() or len(parts[1]) != 3:
        raise ForecastError(ForecastErrorKind.NETWORK, f"{url} did not answer HTTP: {_short(repr(line), 60)}")
    return int(parts[1]), parts[2].strip() if len(parts) > 2 else ""


async def _read_body(reader: asyncio.StreamReader, fields: dict[str, str], max_body: int, url: str) -> bytes:
    too_large = ForecastError(ForecastErrorKind.NOT_JSON, f"the body from {url} exceeds {max_body} bytes")
    encoding = fields.get("content-encoding", "identity").lower()
    if encoding not in ("identity", ""):
        raise ForecastError(ForecastErrorKind.NOT_JSON, f"{url} sent content-encoding {_short(encoding, 30)}")
    if "chunked" in fields.get("transfer-encoding", "").lower():
        chunks: list[bytes] = []
        size = 0
        while True:
            n = int((await reader.readline()).split(b";", 1)[0].strip() or b"x", 16)  # ValueError if not hex
            if n == 0:
                while (await reader.readline()) not in (b"\r\n", b"\n", b""):  # trailers
                    pass
                return b"".join(chunks)
            size += n
            if n < 0 or size > max_body:
                raise too_large
            chunks.append(await reader.readexactly(n))
            await reader.readexactly(2)  # the CRLF after each chunk
    length = fields.get("content-length")
    if length is not None:
        n = int(length)
        if n < 0 or n > max_body:
            raise too_large
        return await reader.readexactly(n)
    body = await reader.read(max_body + 1)
    while len(body) <= max_body:
        more = await reader.read(max_body + 1 - len(body))
        if not more:
            return body
        body += more
    raise too_large


def _os_error(exc: BaseException) -> str:
    if isinstance(exc, asyncio.IncompleteReadError):
        return f"connection closed after {len(exc.partial)} of {exc.expected} bytes"
    return _short(str(exc) or type(exc).__name__, 120)


def _short(text: str, limit: int = 80) -> str:
    one = " ".join(str(text).split())
    return one if len(one) <= limit else one[: limit - 5] + "[...]"


def _snippet(body: bytes, lead: str) -> str:
    text = " ".join(body[:120].decode("utf-8", errors="replace").split())
    return f"{lead}{text[:80]!r}" if text else ""


def _validation_detail(exc: ValidationError) -> str:
    errors = exc.errors()
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"]) or "<top level>"
    more = f" [and {len(errors) - 1} more]" if len(errors) > 1 else ""
    return f"{_short(where, 60)}: {_short(str(first['msg']), 120)}{more}"


# --- local time of the night ---------------------------------------------------------------------------


def local_instant(date: dt.date, at: dt.time, tz: zoneinfo.ZoneInfo) -> dt.datetime:
    """The aware UTC instant at which the site's clock shows `at` on `date`.

    A time that occurs twice (fall-back) is its first occurrence; a time that does not occur
    (spring-forward gap) is the end of the gap, the first instant the clock shows a later time.
    """
    wall = dt.datetime.combine(date, at.replace(tzinfo=None))
    first = wall.replace(tzinfo=tz, fold=0).astimezone(dt.UTC)
    if _wall(first, tz) == wall:
        return first
    # In a gap: fold=1 applies the offset after the change (an instant before it), fold=0 the offset
    # before (an instant after it). The change lies between; find it to the second.
    lo = wall.replace(tzinfo=tz, fold=1).astimezone(dt.UTC)
    hi = first
    while (hi - lo) > dt.timedelta(seconds=1):
        mid = lo + (hi - lo) / 2
        if _wall(mid, tz) >= wall:
            hi = mid
        else:
            lo = mid
    return hi.replace(microsecond=0)


def _wall(instant: dt.datetime, tz: zoneinfo.ZoneInfo) -> dt.datetime:
    return instant.astimezone(tz).replace(tzinfo=None)


@dataclass(frozen=True, slots=True)
class NightWindow:
    """The instants of one night, named by the local date of its decision time."""

    date: dt.date
    decision: dt.datetime
    start: dt.datetime
    end: dt.datetime
    forecast_date: dt.date  # the local date the charge prepares for: the date of the end time


def _day_after(t: dt.time, origin: dt.time) -> int:
    return 1 if t < origin else 0


def night_window(date: dt.date, night: NightCharge, tz: zoneinfo.ZoneInfo) -> NightWindow:
    start_day = date + dt.timedelta(days=_day_after(night.start_time, night.decision_time))
    end_day = date + dt.timedelta(days=_day_after(night.end_time, night.decision_time))
    return NightWindow(
        date=date,
        decision=local_instant(date, night.decision_time, tz),
        start=local_instant(start_day, night.start_time, tz),
        end=local_instant(end_day, night.end_time, tz),
        forecast_date=end_day,
    )


def forecast_date_for(date: dt.date, night: NightCharge) -> dt.date:
    """The forecastDate used for the night of `date`: the local date of its end time."""
    return date + dt.timedelta(days=_day_after(night.end_time, night.decision_time))


def coming_night_date(now: dt.datetime, night: NightCharge, tz: zoneinfo.ZoneInfo) -> dt.date:
    """The night that is running at `now` (up to its end time), or else the next one.

    With the default times: today before 08:00 local, tomorrow from 08:00 on.
    """
    today = now.astimezone(tz).date()
    for days in (-1, 0, 1):
        date = today + dt.timedelta(days=days)
        if now < night_window(date, night, tz).end:
            return date
    return today + dt.timedelta(days=2)  # not reached: a window ends within 48 h of its date


# --- the decision ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GoodForecast:
    """A forecast that validated, and when it was fetched."""

    fetched_at: dt.datetime
    daily: IpmaDaily


@dataclass(frozen=True, slots=True)
class FallbackState:
    """What `decide` may fall back on: the configured policy and earlier good forecasts (newest first)."""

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
            "fetched_at": _iso(self.fetched_at),
            "decided_at": _iso(self.decided_at),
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
            fetched_at=_from_iso(obj.get("fetched_at")),
            decided_at=_from_iso(obj.get("decided_at")),
        )


def _iso(t: dt.datetime | None) -> str | None:
    return None if t is None else t.astimezone(dt.UTC).isoformat()


def _from_iso(text: object) -> dt.datetime | None:
    if not isinstance(text, str):
        return None
    t = dt.datetime.fromisoformat(text)
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC)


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


def decide(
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
                f"{good.daily.data_update} fetched {_iso(good.fetched_at)}: {_verdict(cloudy)}"
            )
            return fell_back(day.id_weather_type, cloudy, how, good)
    return fell_back(seen, False, f"last-good: no earlier forecast holds {forecast_date}, so no charge")


# --- persistence -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PersistedState:
    decisions: dict[dt.date, ForecastDecision]
    recent: tuple[GoodForecast, ...]  # newest first


def load_state(path: Path) -> PersistedState:
    """Read the decisions file; a missing file is an empty state, an unreadable one raises ValueError."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return PersistedState({}, ())
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        obj = json.loads(data.decode("utf-8"))
        if not isinstance(obj, dict) or obj.get("version") != STATE_VERSION:
            raise ValueError(f"not a version {STATE_VERSION} decisions file")
        decisions = {d.date: d for d in (ForecastDecision.from_json(o) for o in obj.get("decisions", []))}
        recent = tuple(
            GoodForecast(_from_iso(o["fetched_at"]) or utc_now(), IpmaDaily.model_validate(o["forecast"]))
            for o in obj.get("recent_forecasts", [])
        )
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError, ValidationError) as exc:
        # any shape of damage (truncated, not UTF-8, nested 100000 deep, wrong types): start afresh
        raise ValueError(f"{path} is damaged: {type(exc).__name__}: {_short(str(exc))}") from exc
    return PersistedState(decisions, recent)


def dump_state(state: PersistedState) -> str:
    decisions = sorted(state.decisions.values(), key=lambda d: d.date)[-KEEP_DECISIONS:]
    return json.dumps(
        {
            "version": STATE_VERSION,
            "decisions": [d.to_json() for d in decisions],
            "recent_forecasts": [
                {"fetched_at": _iso(g.fetched_at), "forecast": g.daily.raw()}
                for g in state.recent[:KEEP_FORECASTS]
            ],
        },
        ensure_ascii=False,
        indent=1,
    )


def write_atomic(path: Path, text: str) -> None:
    """Replace `path` by `text` so that a reader (or a power cut) sees the old file or the new, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


# --- the service -------------------------------------------------------------------------------------------


class ForecastService:
    """Fetches, decides, logs and persists the night-charge decision; answers `cloudy_for(date)`.

    config : the site configuration (forecast, setpoints, site time zone, daemon data folder).
    data_dir : where `forecast-decisions.json` lives; default `config.daemon.data_dir`.
    clock : returns the current time as an aware UTC datetime.
    sleep : awaited between retries [s].
    read_only : read the persisted state but never write it (the `forecast` command).
    on_decision : called with each new decision (metrics, status lines); its errors are logged, not raised.
    """

    def __init__(
        self,
        config: Config,
        data_dir: str | Path | None = None,
        *,
        clock: Clock = utc_now,
        sleep: Sleep = asyncio.sleep,
        read_only: bool = False,
        on_decision: Callable[[ForecastDecision], None] | None = None,
    ) -> None:
        self._forecast: Forecast = config.forecast
        self._setpoints: Setpoints = config.setpoints
        self._tz = config.site.tz
        self._clock = clock
        self._sleep = sleep
        self._read_only = read_only
        self._on_decision = on_decision
        self.path = Path(config.daemon.data_dir if data_dir is None else data_dir) / DECISIONS_FILE
        self._lock = asyncio.Lock()
        try:
            state = load_state(self.path)
        except ValueError as exc:
            log.error("forecast.state_unreadable", path=str(self.path), error=str(exc))
            state = PersistedState({}, ())
        self._decisions = dict(state.decisions)
        self._recent = list(state.recent)

    # The control loop's side: cheap, synchronous, never blocks.

    def cloudy_for(self, date: dt.date) -> bool | None:
        """The decision for the night of `date`: True charge, False don't, None not decided yet."""
        decision = self._decisions.get(date)
        return None if decision is None else decision.cloudy

    def decision_for(self, date: dt.date) -> ForecastDecision | None:
        return self._decisions.get(date)

    @property
    def latest(self) -> ForecastDecision | None:
        """The decision of the newest night decided so far."""
        return self._decisions[max(self._decisions)] if self._decisions else None

    @property
    def setpoints(self) -> Setpoints:
        return self._setpoints

    def update_setpoints(self, setpoints: Setpoints) -> None:
        """Take live-edited setpoints (cloudy set, night times) for the next decision."""
        self._setpoints = setpoints

    def now(self) -> dt.datetime:
        """The injected clock, as UTC (arithmetic on local aware times is off by the DST shift)."""
        return self._clock().astimezone(dt.UTC)

    def night_date(self, now: dt.datetime | None = None) -> dt.date:
        """The night running at `now` (until its end time), or else the next one."""
        return coming_night_date(self.now() if now is None else now, self._setpoints.night_charge, self._tz)

    def window(self, date: dt.date) -> NightWindow:
        return night_window(date, self._setpoints.night_charge, self._tz)

    # The job's side.

    async def run(self, date: dt.date) -> ForecastDecision:
        """Fetch (with retries until the night's charge start), decide, log and persist; never raises
        for network or data problems."""
        async with self._lock:
            decision, attempts = await self._decide_with_retries(date)
            self._decisions[date] = decision
            log.info(
                "forecast.decision",
                **{k: v for k, v in decision.to_json().items() if v is not None},
                attempts=attempts,
            )
            if not self._read_only:
                await self._persist()
        if self._on_decision is not None:
            try:
                self._on_decision(decision)
            except Exception:  # a broken observer must not cost the night its decision
                log.exception("forecast.on_decision_failed", date=date.isoformat())
        return decision

    async def run_missed(self, now: dt.datetime | None = None) -> ForecastDecision | None:
        """At start-up: decide now if tonight's decision time has passed, its window still runs and no
        decision is persisted for it. Returns the new decision, or None when there was nothing to do.

        A persisted decision is kept (a restart during the night resumes an armed charge), except one
        that fell back while the charge has not started yet: that one is tried again, as the job would
        have kept retrying until the charge start had the daemon not stopped.
        """
        now = self.now() if now is None else now.astimezone(dt.UTC)
        date = self.night_date(now)
        window = self.window(date)
        if not window.decision <= now < window.end:
            return None
        known = self._decisions.get(date)
        if known is not None and not (known.fallback_used and now < window.start):
            log.info("forecast.restored", date=date.isoformat(), cloudy=known.cloudy, reason=known.reason)
            return None
        log.info(
            "forecast.missed_run",
            date=date.isoformat(),
            decision_time=_iso(window.decision),
            retried_fallback=known is not None,
        )
        return await self.run(date)

    async def _decide_with_retries(self, date: dt.date) -> tuple[ForecastDecision, int]:
        fc = self._forecast
        deadline = self.window(date).start
        fallback = FallbackState(fc.fallback, tuple(self._recent))  # what was had before this run
        attempt = 0
        while True:
            attempt += 1
            source = await self._fetch()
            now = self.now()
            if isinstance(source, IpmaDaily):
                self._remember(GoodForecast(now, source))
            decision = decide(source, date, self._setpoints, fallback, fetched_at=now)
            if not decision.fallback_used or attempt > fc.retries:
                break
            delay = min(fc.backoff_initial_s * 2.0 ** (attempt - 1), fc.backoff_max_s)
            if now + dt.timedelta(seconds=delay + fc.timeout_s) > deadline:
                log.warning(
                    "forecast.retries_stopped",
                    date=date.isoformat(),
                    attempt=attempt,
                    reason=decision.reason,
                    charge_start=_iso(deadline),
                )
                break
            log.warning(
                "forecast.attempt_failed",
                date=date.isoformat(),
                attempt=attempt,
                reason=decision.reason,
                retry_in_s=delay,
            )
            await self._sleep(delay)
        return replace(decision, decided_at=self.now()), attempt

    async def _fetch(self) -> IpmaDaily | ForecastError:
        fc = self._forecast
        try:  # on the event loop, under one deadline: cancelled at once when the daemon stops
            return await fetch_daily(fc.base_url, fc.location_id, fc.timeout_s)
        except ForecastError as exc:
            return exc
        except Exception as exc:  # a bug must not cost the night its decision: fall back, loudly
            log.exception("forecast.fetch_crashed")
            return ForecastError(ForecastErrorKind.INTERNAL, f"{type(exc).__name__}: {_short(str(exc))}")

    def _remember(self, good: GoodForecast) -> None:
        # the same issue fetched again (a retry) replaces its copy rather than pushing older issues out
        self._recent = [g for g in self._recent if g.daily.data_update != good.daily.data_update]
        self._recent.insert(0, good)
        del self._recent[KEEP_FORECASTS:]

    async def _persist(self) -> None:
        text = dump_state(PersistedState(dict(self._decisions), tuple(self._recent)))
        try:
            await asyncio.to_thread(write_atomic, self.path, text)
        except OSError as exc:
            log.error("forecast.persist_failed", path=str(self.path), error=str(exc))
        # keep memory as bounded as the file
        for date in sorted(self._decisions)[:-KEEP_DECISIONS]:
            del self._decisions[date]


def start_forecast_schedule(scheduler: AsyncIOScheduler, service: ForecastService, config: Config) -> Job:
    """See `controller.daemon.scheduler.start_forecast_schedule` (imported late: it imports this module)."""
    from controller.daemon.scheduler import start_forecast_schedule as start

    return start(scheduler, service, config)


# --- `vrfb-ems forecast` -------------------------------------------------------------------------------


def _check_base_url(url: str, origin: str) -> None:
    try:
        parts = urlsplit(url)
        _ = parts.port  # a port out of range raises here
        ok = parts.scheme in ("http", "https") and bool(parts.hostname)
        if ok and parts.hostname:
            parts.hostname.encode("idna")  # a label over 63 characters raises here
    except ValueError:  # an unclosed IPv6 bracket, a port out of range
        ok = False
    if not ok:
        raise ConfigError(
            origin, "forecast.base_url", f"expected an http:// or https:// URL, got {_short(url)!r}"
        )


async def forecast_command(
    config: Config,
    base_url: str | None = None,
    date: dt.date | None = None,
    *,
    clock: Clock = utc_now,
) -> dict[str, Any]:
    """Query the forecast and decide the night of `date` now; the one-line answer of `vrfb-ems forecast`.

    date : the night, named by the local date of its decision time; by default the night running now
        (until its end time) or else the coming one: today before 08:00 local, tomorrow from then on
        (default times). With decision and end time on the same day, this is also the date prepared for.
    base_url : overrides `forecast.base_url`.

    One attempt, no retries (an operator is waiting); the last-good fallback reads the daemon's persisted
    forecasts if the data folder is readable; nothing is written. Network and data problems give a
    decision with ``fallback_used`` true and the reason; only a bad configuration raises (ConfigError).
    """
    if base_url is not None:
        _check_base_url(base_url, "--ipma-base-url")
        config = config.model_copy(
            update={"forecast": config.forecast.model_copy(update={"base_url": base_url})}
        )
    else:
        _check_base_url(config.forecast.base_url, "configuration")
    fc = config.forecast
    night = (
        date
        if date is not None
        else coming_night_date(clock(), config.setpoints.night_charge, config.site.tz)
    )
    try:
        recent = load_state(Path(config.daemon.data_dir) / DECISIONS_FILE).recent
    except ValueError:
        recent = ()
    source: IpmaDaily | ForecastError
    try:
        source = await fetch_daily(fc.base_url, fc.location_id, fc.timeout_s)
    except ForecastError as exc:
        source = exc
    decision = decide(source, night, config.setpoints, FallbackState(fc.fallback, recent), fetched_at=clock())
    return decision.summary()


def run_forecast_cli(config_path: str | None, ipma_base_url: str | None, date: str | None) -> int:
    """`vrfb-ems forecast`: print the decision as one JSON line; exit 0, or 2 for a configuration error."""
    try:
        config = load_config(config_path)
        night = _parse_date(date)
        result = asyncio.run(forecast_command(config, ipma_base_url, night))
    except ConfigError as exc:
        print(f"vrfb-ems forecast: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, ensure_ascii=False), flush=True)
    return 0


def _parse_date(text: str | None) -> dt.date | None:
    from controller.timeutil import YEAR_MAX, YEAR_MIN

    if text is None:
        return None
    try:
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
            raise ValueError
        date = dt.date.fromisoformat(text)
    except ValueError:
        raise ConfigError(
            "--date", "date", f"expected a local date YYYY-MM-DD, got {_short(text)!r}"
        ) from None
    if not YEAR_MIN <= date.year <= YEAR_MAX:
        raise ConfigError("--date", "date", f"{text} is outside the years {YEAR_MIN}..{YEAR_MAX}")
    return date
