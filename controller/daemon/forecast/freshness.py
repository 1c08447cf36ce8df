"""The stale-data rule: a forecast issued too long before the night it decides is treated as missing (pure).

IPMA updates its daily forecast twice a day (the 00 UTC run about 10:00, the 12 UTC run about 20:00 local):
at the 01:30 decision the newest issue is the previous evening's, the one before it the previous
morning's, and both are less than 24 h old. A forecast issued more than `forecast.max_age_h` (default 24 h)
before the night's decision time comes from a source that has stopped updating (a stuck cache or proxy, a
feed that serves an old file): it is refused as a ``stale`` `ForecastError`, so the fallback decides
exactly as for a forecast that could not be had. A forecast whose issue time is missing or unreadable has
no known age and is refused the same way.

The age is taken at the night's decision time, or at the fetch when that came earlier (`vrfb-ems forecast`
asked in the afternoon for the coming night): a retry, a late run or a run at start-up judges the answer
as the 01:30 run would have, and the rule does not depend on when the command is run for a past night.

The rule knows nothing of IPMA: a source hands over the text of its issue time (IPMA: ``dataUpdate``),
ISO 8601, a time without an offset being the site's local time. Any other source goes through
`stale_error` the same way.
"""

from __future__ import annotations

import datetime as dt
import zoneinfo

from controller.daemon.forecast.decision import GoodForecast
from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short
from controller.timeutil import local_instant


def issued_at(text: str | None, tz: zoneinfo.ZoneInfo) -> dt.datetime | None:
    """The instant (UTC) an issue-time text names, or None when there is none or it cannot be read.

    A local time that occurs twice (the fall-back hour) is its first occurrence, one in the spring-forward
    gap the end of the gap (`controller.timeutil.local_instant`).
    """
    if not isinstance(text, str) or not text.strip():
        return None
    try:
        t = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        return None
    try:
        return local_instant(t.date(), t.time(), tz) if t.tzinfo is None else t.astimezone(dt.UTC)
    except (OverflowError, ValueError):  # year 1 or 9999 pushed out of range by the offset
        return None


def age_reference(decision: dt.datetime, fetched_at: dt.datetime) -> tuple[dt.datetime, str]:
    """The instant a forecast's age is taken at, and what it is: the night's decision time, or the fetch
    when that came earlier."""
    if fetched_at < decision:
        return fetched_at, "it was fetched"
    return decision, "the night's decision time"


def _age(seconds: float) -> str:
    hours = seconds / 3600.0
    return f"{hours:.1f} h" if hours < 72 else f"{hours / 24.0:.1f} days"


def stale_error(
    issued: str | None,
    reference: dt.datetime,
    max_age_h: float,
    tz: zoneinfo.ZoneInfo,
    *,
    at: str = "the night's decision time",
    field: str = "dataUpdate",
) -> ForecastError | None:
    """Why a forecast issued at `issued` (the source's text) is too old at `reference`; None if it is not.

    at : what `reference` is, for the message (`age_reference`).
    field : what the source calls its issue time, for the message.
    """
    limit = f"forecast.max_age_h is {max_age_h:g} h"
    when = reference.astimezone(tz).isoformat(timespec="minutes")
    if issued is None or not str(issued).strip():
        return ForecastError(
            ForecastErrorKind.STALE, f"the forecast has no {field}, so its age is unknown ({limit})"
        )
    instant = issued_at(issued, tz)
    if instant is None:
        return ForecastError(
            ForecastErrorKind.STALE,
            f"{field} {short(str(issued), 40)!r} is not an ISO 8601 time, so the forecast's age is unknown "
            f"({limit})",
        )
    age_s = (reference - instant).total_seconds()
    if age_s <= max_age_h * 3600.0:
        return None
    return ForecastError(
        ForecastErrorKind.STALE,
        f"the forecast of {short(str(issued), 40)} was issued {_age(age_s)} before {when}, {at} ({limit})",
    )


def stale_age_h(issued: str | None, reference: dt.datetime, tz: zoneinfo.ZoneInfo) -> float | None:
    """The age [h] of a forecast at `reference`, rounded to 0.1 h; None when it has no readable issue time."""
    instant = issued_at(issued, tz)
    return None if instant is None else round((reference - instant).total_seconds() / 3600.0, 1)


def fresh_when_fetched(
    recent: tuple[GoodForecast, ...], max_age_h: float, tz: zoneinfo.ZoneInfo
) -> tuple[GoodForecast, ...]:
    """The earlier forecasts the last-good fallback may use: those that were fresh when they were fetched
    (a stale answer is never kept for it, but a decisions file written before this rule may hold one)."""
    return tuple(g for g in recent if stale_error(g.daily.data_update, g.fetched_at, max_age_h, tz) is None)
