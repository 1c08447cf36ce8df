"""The instants of a night charge in the site's local time (pure).

A night is named by the local date of its decision time; the forecast entry it prepares for is the local
date of its end time (with the default 01:30 / 02:00 / 08:00, the same date). A wall-clock time that occurs
twice (the fall-back hour) means its first occurrence, one that does not exist (the spring-forward gap)
the end of the gap (`controller.timeutil.local_instant`).
"""

from __future__ import annotations

import datetime as dt
import zoneinfo
from dataclasses import dataclass

from config.schema import NightCharge
from controller.timeutil import local_instant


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
