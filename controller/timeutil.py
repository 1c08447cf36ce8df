"""The project's one time vocabulary: instants, the site's local time, nights, clock specifications.

Pure functions, no clock reads. Conventions:
- instants at rest are UTC seconds since 1970-01-01 (`t_utc`), or aware datetimes;
- the decision core's local time is `t_local_s` = UTC seconds + the UTC offset in force, so that
  ``t_local_s % 86400`` is the local time of day (`local_seconds`);
- a night is named by the local date of its decision time; its index is the number of days since
  1970-01-01 counted from the decision time of day (`night_index`). `controller.core` computes the same
  index inline, in numba; `tests/test_timeutil.py` checks that the two agree.
"""

from __future__ import annotations

import datetime as dt
import enum
import functools
import math
import zoneinfo
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

YEAR_MIN, YEAR_MAX = 1900, 2199
"""The years an instant may fall in: what the profiles, pandas' nanosecond times and time_t all hold."""

OFFSET_STEP_S = 900.0
"""UTC offsets change on quarter hours of UTC in every zone there is (Lord Howe Island's half-hour
change included); the offset tables have one entry per quarter hour."""

EPOCH = dt.date(1970, 1, 1)

FloatArray = npt.NDArray[np.float64]
Calendar = tuple[int, FloatArray]  # (first quarter hour since the epoch, the UTC offset [s] of each)


# --- instants -------------------------------------------------------------------------------------------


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


def iso_utc(t_utc: float, timespec: str = "milliseconds") -> str:
    """UTC seconds as ISO 8601 with a Z: ``2018-01-03T10:00:00.000Z`` (`timespec` as `isoformat`'s)."""
    return dt.datetime.fromtimestamp(t_utc, dt.UTC).isoformat(timespec=timespec).replace("+00:00", "Z")


def iso(t: dt.datetime | None) -> str | None:
    """An aware datetime as ISO 8601 (its own offset), None as None."""
    return None if t is None else t.isoformat()


def aware(t: dt.datetime, zone: dt.tzinfo) -> dt.datetime:
    """`t`, read in `zone` when it is naive."""
    return t if t.tzinfo is not None else t.replace(tzinfo=zone)


# --- the site's local time ------------------------------------------------------------------------------


def zone(tz: str | dt.tzinfo) -> dt.tzinfo:
    return zoneinfo.ZoneInfo(tz) if isinstance(tz, str) else tz


def utc_offset_s(t_utc: float, tz: str | dt.tzinfo) -> float:
    """The UTC offset in force at an instant [s]."""
    offset = dt.datetime.fromtimestamp(t_utc, dt.UTC).astimezone(zone(tz)).utcoffset()
    return offset.total_seconds() if offset is not None else 0.0


def local_seconds(t: dt.datetime, tz: str | dt.tzinfo) -> float:
    """An aware instant as the core's local wall-clock seconds (UTC seconds + the offset in force)."""
    if t.tzinfo is None:
        raise ValueError("local_seconds needs an aware datetime")
    return t.timestamp() + utc_offset_s(t.timestamp(), tz)


def offset_calendar(t_utc: npt.ArrayLike, tz: str | dt.tzinfo) -> Calendar:
    """The UTC offset in force [s] for every quarter hour that `t_utc` spans.

    Returns (first quarter hour since the epoch, table): the offset at instant ``t`` is
    ``table[floor(t / OFFSET_STEP_S) - first]``, a lookup numba loops can do.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return 0, np.zeros(1)
    first = math.floor(float(np.nanmin(t)) / OFFSET_STEP_S)
    last = math.floor(float(np.nanmax(t)) / OFFSET_STEP_S)
    return first, _table(first, last, zone(tz)).copy()  # a copy: the caller may write to it


PROBE_QUARTERS = 24
"""`_table` asks the zone every this many quarter hours (6 h), and each quarter hour only between two
probes that differ: a zone changes its offset a few times a year, never twice within hours."""


@functools.lru_cache(maxsize=16)
def _table(first: int, last: int, place: dt.tzinfo) -> FloatArray:
    # a year is 35,040 quarter hours: 1,460 probes and 48 quarter hours per change, not 35,040 calls
    n = last - first + 1
    probes = np.arange(0, n + PROBE_QUARTERS, PROBE_QUARTERS)
    at = np.array([utc_offset_s((first + int(i)) * OFFSET_STEP_S, place) for i in probes])
    table = np.repeat(at[:-1], PROBE_QUARTERS)[:n]
    for j in np.flatnonzero(at[1:] != at[:-1]):
        lo, hi = int(probes[j]), min(n, int(probes[j + 1]))
        table[lo:hi] = [utc_offset_s((first + i) * OFFSET_STEP_S, place) for i in range(lo, hi)]
    return table


def utc_offsets_s(t_utc: npt.ArrayLike, tz: str | dt.tzinfo) -> FloatArray:
    """The UTC offset in force at each instant [s] (daylight saving safe)."""
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0)
    first, table = offset_calendar(t, tz)
    out: FloatArray = table[(np.floor(t / OFFSET_STEP_S) - first).astype(np.int64)]
    return out


def local_days(t_utc: npt.ArrayLike, tz: str | dt.tzinfo) -> npt.NDArray[np.int64]:
    """The local calendar day of each instant, as days since 1970-01-01."""
    t = np.asarray(t_utc, dtype=np.float64)
    return np.floor((t + utc_offsets_s(t, tz)) / 86400.0).astype(np.int64)


def local_instant(date: dt.date, at: dt.time, tz: str | dt.tzinfo) -> dt.datetime:
    """The aware UTC instant at which the site's clock shows `at` on `date`.

    A time that occurs twice (fall-back) is its first occurrence; a time that does not occur
    (spring-forward gap) is the end of the gap, the first instant the clock shows a later time.
    """
    place = zone(tz)
    wall = dt.datetime.combine(date, at.replace(tzinfo=None))
    first = wall.replace(tzinfo=place, fold=0).astimezone(dt.UTC)
    if _wall(first, place) == wall:
        return first
    # In a gap: fold=1 applies the offset after the change (an instant before it), fold=0 the offset
    # before (an instant after it). The change lies between; find it to the second.
    lo = wall.replace(tzinfo=place, fold=1).astimezone(dt.UTC)
    hi = first
    while (hi - lo) > dt.timedelta(seconds=1):
        mid = lo + (hi - lo) / 2
        if _wall(mid, place) >= wall:
            hi = mid
        else:
            lo = mid
    return hi.replace(microsecond=0)


def _wall(instant: dt.datetime, place: dt.tzinfo) -> dt.datetime:
    return instant.astimezone(place).replace(tzinfo=None)


def seconds_of_day(t: dt.time) -> float:
    """A time of day as seconds after midnight."""
    return float(t.hour * 3600 + t.minute * 60 + t.second)


# --- nights -------------------------------------------------------------------------------------------------


def night_index(t_local_s: float, decision_s: float) -> int:
    """The night a local instant belongs to: days since the epoch, counted from the decision time of day
    (`decision_s`, seconds after local midnight). The decision core's twin is inline in `core._night`."""
    return math.floor((t_local_s - decision_s) / 86400.0)


def night_date(t_local_s: float, decision_s: float) -> dt.date:
    """The local date whose decision time opens the night that `t_local_s` belongs to: the date whose
    forecast the core's `forecast_cloudy` input describes."""
    return EPOCH + dt.timedelta(days=night_index(t_local_s, decision_s))


def night_calendar(
    t_utc: npt.ArrayLike, offsets: Calendar, decision_s: float, cloudy: dict[dt.date, bool]
) -> tuple[int, npt.NDArray[np.int64]]:
    """The core's `forecast_cloudy` input for every night `t_utc` spans: 1 cloudy, 0 not, -1 unknown.

    Returns (first night index, one value per night), for a lookup in a numba loop.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return 0, np.full(1, -1, dtype=np.int64)
    _, table = offsets
    lo, hi = float(t.min()) + float(table.min()), float(t.max()) + float(table.max())
    first, last = night_index(lo, decision_s), night_index(hi, decision_s)
    nights = np.full(last - first + 1, -1, dtype=np.int64)
    for i in range(nights.size):
        value = cloudy.get(EPOCH + dt.timedelta(days=first + i))
        if value is not None:
            nights[i] = 1 if value else 0
    return first, nights


# --- clocks -------------------------------------------------------------------------------------------------


class ClockKind(enum.StrEnum):
    REALTIME = "realtime"  # the wall clock: the daemon on the machine's own clock (production), the plant
    # with plant time = wall time elapsed since its start
    ACCELERATED = "accelerated"  # N x wall time elapsed since a given instant
    STEPPED = "stepped"  # time moves only on a tick of the plant, one control period each


ACCELERATION_MIN, ACCELERATION_MAX = 1e-3, 1e6  # beyond: time that stands still or overflows
# the daemon's earlier words for its stepped and its wall clock (one name each in every command now)
_ALIASES = {"plant-stepped": ClockKind.STEPPED, "system": ClockKind.REALTIME}


class ClockSpecError(ValueError):
    """An invalid clock specification."""


@dataclass(frozen=True)
class ClockSpec:
    """How time advances: ``realtime``, ``accelerated:N`` or ``stepped``."""

    kind: ClockKind = ClockKind.REALTIME
    factor: float = 1.0  # seconds of time per wall second (accelerated); 1 for realtime

    @classmethod
    def parse(cls, text: str | ClockSpec, allowed: Iterable[ClockKind] = tuple(ClockKind)) -> ClockSpec:
        """Parse a clock specification, one of the `allowed` kinds; ClockSpecError otherwise."""
        kinds = tuple(allowed)
        words = ", ".join(f"{k.value}:N" if k is ClockKind.ACCELERATED else k.value for k in kinds)
        if isinstance(text, ClockSpec):
            spec = text
        else:
            name, sep, arg = text.strip().lower().partition(":")
            kind: Any = _ALIASES.get(name, name)
            if kind not in {k.value for k in ClockKind} or (kind == ClockKind.ACCELERATED) != bool(sep):
                raise ClockSpecError(f"unknown clock {text[:40]!r}: expected {words}")
            factor = 1.0
            if kind == ClockKind.ACCELERATED:
                try:
                    factor = float(arg)
                except ValueError:
                    factor = math.nan
                if not (math.isfinite(factor) and ACCELERATION_MIN <= factor <= ACCELERATION_MAX):
                    raise ClockSpecError(
                        f"accelerated:N needs a positive factor N from {ACCELERATION_MIN:g} to "
                        f"{ACCELERATION_MAX:g}, got {arg[:20]!r}"
                    )
            spec = cls(ClockKind(kind), factor)
        if spec.kind not in kinds:
            raise ClockSpecError(f"the clock {spec} is not one of {words} here")
        return spec

    @property
    def stepped(self) -> bool:
        return self.kind is ClockKind.STEPPED

    def __str__(self) -> str:
        if self.kind is ClockKind.ACCELERATED:
            return f"accelerated:{self.factor:g}"
        return self.kind.value
