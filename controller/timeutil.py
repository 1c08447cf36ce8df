"""Instants given on the command line: ISO 8601, with an offset or without one (then UTC), in the years
1900..2199 (what the profiles, pandas' nanosecond times and the platform's time_t all hold)."""

from __future__ import annotations

import datetime as dt

YEAR_MIN, YEAR_MAX = 1900, 2199


def parse_instant(text: str, name: str) -> dt.datetime:
    """An aware datetime from ISO 8601 text; naive text is UTC. `name` (the option) goes in the error."""
    shown = repr(text if len(text) <= 40 else text[:35] + "[...]")
    try:
        t = dt.datetime.fromisoformat(text)
    except ValueError as exc:
        raise ValueError(f"{name}: not an ISO 8601 time: {shown}") from exc
    t = t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC)
    try:
        year = t.astimezone(dt.UTC).year
    except OverflowError:  # 9999-12-31T23:00-05:00 is in the year 10000
        year = YEAR_MAX + 1
    if not YEAR_MIN <= year <= YEAR_MAX:
        raise ValueError(f"{name}: {shown} is outside the years {YEAR_MIN}..{YEAR_MAX}")
    return t
