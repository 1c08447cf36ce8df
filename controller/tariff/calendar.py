"""`TariffCalendar`: the tariff period and prices of any instant, vectorised over numpy arrays (pure).

For each instant (UTC seconds) the site's local legal time gives the date, the minute of the day and the
season: summer while the zone is on daylight saving time (its UTC offset above its standard offset, so a
23 h or 25 h day is counted as the clocks show it), winter otherwise. The date gives the day of the week,
a public holiday (python-holidays) takes the periods of the day `TariffHolidays.treat_as` names, and the
schedule in force is the last whose ``from`` date is not after it. A minute table per schedule, day of the
week and season then gives the period: a year at 2 s (15.8 M instants) takes about a second.

Codes: each (schedule, period) pair has an integer code, -1 for an instant before the first schedule
(unpriced); `names` and `import_price`/`export_price` are indexed by code, their last entry for -1.
"""

from __future__ import annotations

import datetime as dt
import functools
import zoneinfo
from typing import Final

import numpy as np
import numpy.typing as npt

from config.tariff import DAY_NAMES, MINUTES_PER_DAY, Tariff, day_tables
from controller.timeutil import EPOCH, utc_offsets_s

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
CodeArray = npt.NDArray[np.int16]

UNPRICED: Final = -1
CHUNK: Final = 1 << 20  # instants per pass: bounds the temporaries for a year at 2 s to ~100 MB
_TREAT_AS: Final = {"saturday": DAY_NAMES.index("sat"), "sunday": DAY_NAMES.index("sun")}


class TariffCalendar:
    """Maps instants to the tariff's period codes and prices.

    Parameters
    ----------
    tariff : Tariff
        The validated ``tariff:`` section.
    tz : str
        The site's IANA time zone: local time, the season and the dates of ``from`` and holidays.

    Attributes
    ----------
    period_names : tuple of str
        Every period of every schedule, once (in order of first appearance).
    code_period : numpy.ndarray
        Per code, its index in `period_names` (the entry for -1: ``len(period_names)``).
    code_schedule : numpy.ndarray
        Per code, the index of its schedule (the entry for -1: -1).
    import_price, export_price : numpy.ndarray
        Per code [EUR/kWh]; NaN for -1.
    """

    def __init__(self, tariff: Tariff, tz: str) -> None:
        self.tariff = tariff
        self.tz = tz
        self._zone = zoneinfo.ZoneInfo(tz)
        names: dict[str, None] = {}
        for s in tariff.schedules:
            names.update(dict.fromkeys(s.periods()))
        self.period_names: tuple[str, ...] = tuple(names)
        codes: list[tuple[int, str]] = [(i, p) for i, s in enumerate(tariff.schedules) for p in s.periods()]
        self.codes: tuple[tuple[int, str], ...] = tuple(codes)
        index = {pair: c for c, pair in enumerate(codes)}
        # per schedule: (7 days, 2 seasons, 1440 minutes) -> code
        tables = np.full((len(tariff.schedules), 7, 2, MINUTES_PER_DAY), UNPRICED, dtype=np.int16)
        for i, s in enumerate(tariff.schedules):
            spans, broken = day_tables(s.rules())
            if broken:  # the schema refuses such a schedule: not expected here
                raise ValueError(f"schedule {i}: {broken[0][1]}")
            for (day, season), parts in spans.items():
                for start, end, period in parts:
                    tables[i, day, season, start:end] = index[(i, period)]
        self._tables = tables
        n = len(codes)
        self.code_period = np.array(
            [self.period_names.index(p) for _, p in codes] + [len(names)], dtype=np.int64
        )
        self.code_schedule = np.array([i for i, _ in codes] + [UNPRICED], dtype=np.int64)
        self.import_price = np.array([tariff.schedules[i].price("import", p) for i, p in codes] + [np.nan])
        self.export_price = np.array([tariff.schedules[i].price("export", p) for i, p in codes] + [np.nan])
        self.standing_eur_per_day = np.array([s.standing_eur_per_day for s in tariff.schedules] + [0.0])
        assert self.import_price.shape == (n + 1,)
        starts = [s.from_date for s in tariff.schedules]
        # the first day of each schedule, as days since 1970-01-01 (the first without a date: always)
        self._from_days = np.array(
            [np.iinfo(np.int64).min if d is None else (d - EPOCH).days for d in starts], dtype=np.int64
        )
        self._holidays: dict[int, frozenset[int]] = {}  # year -> its holidays, as days since 1970-01-01
        self._std_offset: dict[int, float] = {}  # day -> the zone's standard offset that day [s]

    # -- per instant

    def lookup(self, t_utc: npt.ArrayLike) -> CodeArray:
        """The code of each instant [s UTC]; -1 before the first schedule or for a NaN instant."""
        t = np.asarray(t_utc, dtype=np.float64)
        flat = t.reshape(-1)
        out = np.empty(flat.size, dtype=np.int16)
        for lo in range(0, flat.size, CHUNK):
            out[lo : lo + CHUNK] = self._lookup(flat[lo : lo + CHUNK])
        return out.reshape(t.shape)

    def _lookup(self, t: FloatArray) -> CodeArray:
        ok = np.isfinite(t)
        if not ok.all():
            some = np.full(t.size, UNPRICED, dtype=np.int16)
            if ok.any():
                some[ok] = self._lookup(t[ok])
            return some
        if t.size == 0:
            return np.zeros(0, dtype=np.int16)
        offsets = utc_offsets_s(t, self._zone)
        local = t + offsets
        day = np.floor(local / 86400.0).astype(np.int64)
        minute = ((local - day * 86400.0) // 60.0).astype(np.int64)
        np.clip(minute, 0, MINUTES_PER_DAY - 1, out=minute)  # rounding at a day's last instant
        summer = (offsets > self._standard_offsets(day)).astype(np.int64)
        weekday = (day + 3) % 7  # 1970-01-01 was a Thursday; 0 = Monday
        treat = self.tariff.holidays.treat_as
        if treat != "weekday":
            weekday[self.is_holiday(day)] = _TREAT_AS[treat]
        schedule = np.searchsorted(self._from_days, day, side="right") - 1
        priced = schedule >= 0
        codes: CodeArray = self._tables[np.maximum(schedule, 0), weekday, summer, minute]
        if not priced.all():
            codes[~priced] = UNPRICED
        return codes

    def is_holiday(self, day: IntArray) -> npt.NDArray[np.bool_]:
        """Whether each local day (days since 1970-01-01) is a public holiday of the tariff's country."""
        days = np.asarray(day, dtype=np.int64)
        if days.size == 0:
            return np.zeros(0, dtype=np.bool_)
        lo, hi = int(days.min()), int(days.max())
        years = range((EPOCH + dt.timedelta(days=lo)).year, (EPOCH + dt.timedelta(days=hi)).year + 1)
        found = sorted(d for y in years for d in self._holidays_of(y))
        return np.isin(days, np.array(found, dtype=np.int64))

    def _holidays_of(self, year: int) -> frozenset[int]:
        if year not in self._holidays:
            h = self.tariff.holidays
            self._holidays[year] = _holidays(h.country, h.subdivision, year)
        return self._holidays[year]

    def _standard_offsets(self, day: IntArray) -> FloatArray:
        """The zone's standard (winter) UTC offset [s] on each local day: its offset less its DST at noon."""
        lo, hi = int(day.min()), int(day.max())
        missing = [d for d in range(lo, hi + 1) if d not in self._std_offset]
        for d in missing:
            noon = dt.datetime.combine(EPOCH + dt.timedelta(days=d), dt.time(12), self._zone)
            offset, dst = noon.utcoffset(), noon.dst()
            std = (offset - dst) if offset is not None and dst is not None else offset or dt.timedelta(0)
            self._std_offset[d] = std.total_seconds()
        table = np.array([self._std_offset[d] for d in range(lo, hi + 1)])
        return np.asarray(table[day - lo], dtype=np.float64)

    # -- conveniences

    def period_of(self, codes: npt.ArrayLike) -> list[str | None]:
        """The period name of each code (None for -1)."""
        names = [*self.period_names, None]
        return [names[int(i)] for i in self.code_period[np.asarray(codes, dtype=np.int64)]]

    def at(self, t_utc: float) -> tuple[str | None, float, float]:
        """(period, import price, export price [EUR/kWh]) at one instant; (None, NaN, NaN) unpriced."""
        code = int(self.lookup(np.array([t_utc]))[0])
        return self.period_of([code])[0], float(self.import_price[code]), float(self.export_price[code])


@functools.lru_cache(maxsize=64)
def _holidays(country: str, subdivision: str | None, year: int) -> frozenset[int]:
    import holidays as holidays_lib

    found = holidays_lib.country_holidays(country, subdiv=subdivision, years=year)
    return frozenset((d - EPOCH).days for d in found if d.year == year)
