"""The ``tariff:`` section of the configuration: the periods and prices of the grid supply (docs/tariffs.md).

A tariff is a list of schedules, each in force from its ``from`` date (local midnight of the site; the
first may leave it out: in force from the start of any record) until the next one's, so that a change of
periods or prices (ERSE's new mainland schedules of 2027) is a new entry, not an edit of the past. A
schedule is ``flat`` (one price), one of ERSE's BTN cycles (``bi-horario`` or ``tri-horario`` with
``cycle: daily`` or ``weekly``: `config.erse`), or ``custom`` (its own periods per day and season, each
minute of every day in exactly one). Prices are in EUR/kWh per period, for import and for export; the
standing charge in EUR/day is kept apart from the energy cost.

Every fault is refused at its own field, so the loader names its line: a price above
`MAX_PRICE_EUR_PER_KWH` (233.6 is cents or EUR/MWh), a period without a price or a price for a period the
cycle does not have, an unknown cycle, overlapping or missing intervals of a custom schedule, a day and
season that no rule covers or that two rules cover, ``from`` dates out of order.
"""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

import config.erse as erse
from config.rules import RuleError

MAX_PRICE_EUR_PER_KWH: Final = 5.0
"""The highest plausible energy price [EUR/kWh]: above it a value is in another unit (cents, EUR/MWh)."""
MAX_STANDING_EUR_PER_DAY: Final = 50.0
"""The highest plausible standing charge [EUR/day] (a BTN contract pays well under 2 EUR/day)."""
DAY_NAMES: Final = erse.ALL_DAYS
SEASONS: Final = erse.BOTH
CYCLE_NAMES: Final = ("daily", "weekly")
FLAT_PERIOD: Final = "flat"
PERIOD_NAME: Final = r"^[a-z][a-z0-9_]{0,31}$"
MINUTES_PER_DAY: Final = 1440
_INTERVAL = re.compile(r"^\s*(\d{1,2}):(\d{2})\s*-\s*(\d{1,2}):(\d{2})\s*$")


def _number(value: object) -> object:
    """A price is a number in the file: not a boolean, not text (``"0.18"`` is a slip, so is ``yes``)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        shown = str(value).lower() if isinstance(value, bool) else repr(value)[:40]
        raise ValueError(f"expected a number in EUR/kWh, got {shown}")
    return value


def _prices(value: object) -> object:
    """One number, or period -> number (each checked by `_number`, the period named)."""
    if isinstance(value, dict):
        for key, price in value.items():
            try:
                _number(price)
            except ValueError as exc:
                raise ValueError(f"{str(key)[:30]}: {exc}") from None
        return value
    try:
        return _number(value)
    except ValueError:
        shown = str(value).lower() if isinstance(value, bool) else repr(value)[:40]
        raise ValueError(f"expected a number in EUR/kWh, or period -> number, got {shown}") from None


Price = Annotated[float, BeforeValidator(_number)]
Prices = Annotated[float | dict[str, float], BeforeValidator(_prices)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


def _rule_error(broken: list[tuple[str, str]]) -> ValueError:
    return RuleError(broken)


def parse_interval(text: str) -> tuple[int, int]:
    """``"HH:MM-HH:MM"`` -> (start, end) in minutes of the day; an end of 24:00 is 1440, an end before the
    start wraps past midnight (``22:00-08:00``: end + 1440). ValueError for anything else."""
    m = _INTERVAL.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"expected an interval 'HH:MM-HH:MM', got {str(text)[:40]!r}")
    h0, m0, h1, m1 = (int(g) for g in m.groups())
    if h0 > 23 or m0 > 59 or m1 > 59 or h1 > 24 or (h1 == 24 and m1 != 0):
        raise ValueError(f"{text.strip()!r}: not a time of day (00:00 .. 24:00)")
    start, end = h0 * 60 + m0, h1 * 60 + m1
    if start == end:
        raise ValueError(f"{text.strip()!r}: an empty interval")
    return start, end if end > start else end + MINUTES_PER_DAY


def _days(names: tuple[str, ...]) -> list[str]:
    out: list[str] = []
    for name in names:
        for day in {"all": DAY_NAMES, "weekdays": erse.WEEKDAYS, "weekend": ("sat", "sun")}.get(
            name, (name,)
        ):
            if day not in out:
                out.append(day)
    return out


DayName = Literal["mon", "tue", "wed", "thu", "fri", "sat", "sun", "weekdays", "weekend", "all"]


class DayRule(_Model):
    """One entry of a custom schedule's ``days``: the periods of some days of the week in a season."""

    days: tuple[DayName, ...] = Field(
        min_length=1, description="the days it is for: mon .. sun, weekdays (mon-fri), weekend, all"
    )
    season: Literal["winter", "summer", "all"] = Field(
        "all", description="winter (standard time), summer (daylight saving time in the site's zone), all"
    )
    periods: dict[Annotated[str, Field(pattern=PERIOD_NAME)], tuple[str, ...]] = Field(
        min_length=1,
        description="period name -> its local intervals 'HH:MM-HH:MM' [start, end); 24:00 ends the day, "
        "22:00-08:00 wraps past midnight",
    )


Rule = erse.Rule


def day_tables(rules: tuple[Rule, ...]) -> tuple[
    dict[tuple[int, int], list[tuple[int, int, str]]], list[tuple[str, str]]
]:  # fmt: skip
    """Each (weekday 0 = Monday, season 0 = winter) -> its spans (start, end minute, period), in order of
    the day, and every fault as (field path, reason), the rules named as a custom schedule's
    ``days.<i>``."""
    tables: dict[tuple[int, int], list[tuple[int, int, str]]] = {}
    owner: dict[tuple[int, int], str] = {}
    broken: list[tuple[str, str]] = []
    for i, (days, seasons, periods) in enumerate(rules):
        at = f"days.{i}"
        spans: list[tuple[int, int, str, str]] = []  # start, end, period, field
        for period, texts in periods.items():
            for j, text in enumerate(texts):
                field = f"{at}.periods.{period}.{j}"
                try:
                    start, end = parse_interval(text)
                except ValueError as exc:
                    broken.append((field, str(exc)))
                    continue
                if end > MINUTES_PER_DAY:  # wraps past midnight: two spans of the same day's table
                    spans += [
                        (start, MINUTES_PER_DAY, period, field),
                        (0, end - MINUTES_PER_DAY, period, field),
                    ]
                else:
                    spans.append((start, end, period, field))
        spans.sort()
        label = f"{'/'.join(days)} {'/'.join(seasons)}"
        clock, reach = 0, (0, 0, "")  # the span that reached furthest so far
        for start, end, period, field in spans:
            if start < clock:
                broken.append((field, f"{_hhmm(start)}-{_hhmm(end)} of {period} overlaps {reach[2]} "
                                      f"{_hhmm(reach[0])}-{_hhmm(reach[1])} ({label})"))  # fmt: skip
            elif start > clock:
                broken.append((f"{at}.periods", f"{_hhmm(clock)}-{_hhmm(start)} is in no period ({label}): "
                                                "every minute of the day needs one"))  # fmt: skip
            if end > clock:
                clock, reach = end, (start, end, period)
        if spans and clock < MINUTES_PER_DAY:
            broken.append((f"{at}.periods", f"{_hhmm(clock)}-24:00 is in no period ({label}): every minute "
                                            "of the day needs one"))  # fmt: skip
        for day in days:
            for season in seasons:
                key = (DAY_NAMES.index(day), SEASONS.index(season))
                if key in owner:
                    broken.append((f"{at}.days", f"{day} {season} is given by {owner[key]} already"))
                    continue
                owner[key] = at
                tables[key] = [(s, e, p) for s, e, p, _ in spans]
    missing = [f"{DAY_NAMES[d]} {SEASONS[s]}" for d in range(7) for s in range(2) if (d, s) not in owner]
    if missing and rules:
        shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
        broken.append(("days", f"no rule covers {shown}: every day of the week needs its periods in both "
                               "seasons (season: all)"))  # fmt: skip
    return tables, broken


def _hhmm(minute: int) -> str:
    return f"{minute // 60:02d}:{minute % 60:02d}"


class Schedule(_Model):
    """The periods and prices in force from one date on."""

    model_config = ConfigDict(populate_by_name=True)

    from_date: dt.date | None = Field(
        None,
        alias="from",
        description="local date it is in force from (until the next schedule's); the first may leave it out",
    )
    type: Literal["flat", "bi-horario", "tri-horario", "custom"] = Field(
        description="flat (one period), ERSE's BTN bi-horario or tri-horario (with cycle), custom (days)"
    )
    cycle: str | None = Field(None, description="bi-horario and tri-horario: ERSE's daily or weekly cycle")
    import_eur_per_kwh: Prices = Field(
        description="energy price of import [EUR/kWh]: one number for every period, or period -> price"
    )
    export_eur_per_kwh: Prices = Field(
        0.0, description="what export earns [EUR/kWh]: one number, or period -> price; default 0"
    )
    standing_eur_per_day: Price = Field(
        0.0, ge=0, description="standing charge [EUR/day], reported apart from the energy cost"
    )
    days: tuple[DayRule, ...] | None = Field(
        None, description="custom: the periods of each day of the week and season (DayRule)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> Schedule:
        broken = self._cycle_faults()
        if not broken:
            _, faults = day_tables(self.rules())
            broken += [(("type" if self.type != "custom" else f), r) for f, r in faults]
        if not broken:
            broken += self._price_faults()
        if self.standing_eur_per_day > MAX_STANDING_EUR_PER_DAY:
            broken.append(("standing_eur_per_day", f"{self.standing_eur_per_day:g} EUR/day is implausible: "
                                                   "looks like cents (the unit is EUR/day)"))  # fmt: skip
        if broken:
            raise _rule_error(broken)
        return self

    def _cycle_faults(self) -> list[tuple[str, str]]:
        if self.type in erse.PERIODS:
            if self.cycle is None:
                return [
                    ("cycle", f"{self.type} needs cycle: daily or weekly (ERSE's ciclo diário or semanal)")
                ]
            if self.cycle not in CYCLE_NAMES:
                shown = str(self.cycle)[:30]
                return [("cycle", f"unknown cycle {shown!r} (known: daily, weekly; another cycle, e.g. "
                                  "ERSE's semanal opcional, is a custom schedule)")]  # fmt: skip
            if self.days is not None:
                return [("days", f"{self.type} has ERSE's periods: days are for type custom")]
            return []
        if self.cycle is not None:
            return [("cycle", f"{self.type} has no cycle (cycles are for bi-horario and tri-horario)")]
        if self.type == "custom" and not self.days:
            return [("days", "custom needs days: the periods of each day of the week and season")]
        if self.type == "flat" and self.days is not None:
            return [("days", "flat has one period all day: days are for type custom")]
        return []

    def rules(self) -> tuple[Rule, ...]:
        """The schedule's rules (`config.erse.Rule`): ERSE's, one period all day, or its own days."""
        if self.type == "flat":
            return ((DAY_NAMES, SEASONS, {FLAT_PERIOD: ("00:00-24:00",)}),)
        if self.type == "custom":
            return tuple(
                (tuple(_days(r.days)), SEASONS if r.season == "all" else (r.season,), dict(r.periods))
                for r in self.days or ()
            )
        return erse.CYCLES[(self.type, str(self.cycle))]

    def periods(self) -> tuple[str, ...]:
        """The period names, in order of first appearance."""
        if self.type in erse.PERIODS:
            return erse.PERIODS[self.type]
        names: dict[str, None] = {}
        for _, _, periods in self.rules():
            names.update(dict.fromkeys(periods))
        return tuple(names)

    def _price_faults(self) -> list[tuple[str, str]]:
        broken: list[tuple[str, str]] = []
        periods = self.periods()
        listed = ", ".join(periods)
        for field in ("import_eur_per_kwh", "export_eur_per_kwh"):
            value: float | dict[str, float] = getattr(self, field)
            prices = value if isinstance(value, dict) else {}
            if isinstance(value, dict):
                for name in periods:
                    if name not in prices:
                        broken.append((field, f"no price for period {name} (the periods: {listed})"))
                for name in prices:
                    if name not in periods:
                        broken.append((f"{field}.{name}", f"{self.type} has no period {name[:30]!r} (its "
                                                          f"periods: {listed})"))  # fmt: skip
            for name, price in prices.items() if isinstance(value, dict) else [("", value)]:
                at = f"{field}.{name}" if name else field
                if price > MAX_PRICE_EUR_PER_KWH:
                    why = f"{price:g} EUR/kWh is implausible: looks like cents or EUR/MWh"
                    broken.append((at, why + f" (prices are in EUR/kWh, at most {MAX_PRICE_EUR_PER_KWH:g})"))
                elif price < 0:
                    broken.append((at, f"{price:g} EUR/kWh: a negative price is not supported"))
        return broken

    def price(self, direction: Literal["import", "export"], period: str) -> float:
        """The price of `period` [EUR/kWh] for import or export."""
        value: float | dict[str, float] = getattr(self, f"{direction}_eur_per_kwh")
        return float(value[period] if isinstance(value, dict) else value)


class TariffHolidays(_Model):
    """Which days are holidays, and which day's periods they take (UNCONFIRMED for ERSE: docs/tariffs.md)."""

    country: str = Field("PT", description="ISO 3166 country of the public holidays (python-holidays)")
    subdivision: str | None = Field(
        None, description="a subdivision's holidays too (python-holidays' code); null = national only"
    )
    treat_as: Literal["weekday", "saturday", "sunday"] = Field(
        "weekday",
        description="a holiday takes the periods of the weekday it falls on (as pyerse, default), of a "
        "Saturday, or of a Sunday (as one third-party project); ERSE's rule is UNCONFIRMED",
    )

    @model_validator(mode="after")
    def _known(self) -> TariffHolidays:
        import holidays as holidays_lib

        supported: dict[str, Any] = holidays_lib.list_supported_countries()
        if self.country not in supported:
            raise _rule_error([("country", f"{self.country[:20]!r} is not a country python-holidays knows "
                                           "(ISO 3166 alpha-2, e.g. PT)")])  # fmt: skip
        subdivisions = list(supported[self.country])
        if self.subdivision is not None and self.subdivision not in subdivisions:
            shown = ", ".join(subdivisions[:12]) + (" ..." if len(subdivisions) > 12 else "")
            raise _rule_error([("subdivision", f"{self.subdivision[:20]!r} is not a subdivision of "
                                               f"{self.country} (known: {shown or 'none'})")])  # fmt: skip
        return self


class Tariff(_Model):
    """The grid supply's tariff: holidays, and the schedules in force from their dates on."""

    name: str = Field("tariff", min_length=1, max_length=80, description="shown with the cost")
    currency: Literal["EUR"] = "EUR"
    holidays: TariffHolidays = TariffHolidays()
    schedules: tuple[Schedule, ...] = Field(description="at least one, in order of their from dates")

    @field_validator("name")
    @classmethod
    def _one_line(cls, value: str) -> str:
        return " ".join(value.split()) or "tariff"

    @model_validator(mode="after")
    def _in_order(self) -> Tariff:
        broken: list[tuple[str, str]] = []
        if not self.schedules:
            broken.append(("schedules", "no schedule: give at least one (type, prices)"))
        previous: dt.date | None = None
        for i, s in enumerate(self.schedules):
            if s.from_date is None:
                if i > 0:
                    broken.append(
                        (f"schedules.{i}", "needs a from date: only the first schedule may leave it out")
                    )
            elif previous is not None and s.from_date <= previous:
                why = f"{s.from_date} is not after the previous schedule's {previous}: in date order, please"
                broken.append((f"schedules.{i}.from", why))
            previous = s.from_date if s.from_date is not None else previous
        if broken:
            raise _rule_error(broken)
        return self
