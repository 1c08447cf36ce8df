"""The tariff calendar against the ERSE tables of shared/reference/planning-and-grid-facts.md section 1,
minute by minute on chosen days: a winter weekday, a summer Saturday, a Sunday, a holiday, the two days the
clocks change (23 h and 25 h), and the days either side of a schedule's ``from`` date.

The expected periods are written here from the facts file's tables, and each local minute's instant is
found with zoneinfo from the wall clock: nothing of the calendar's own arithmetic is reused."""

from __future__ import annotations

import datetime as dt
import zoneinfo
from typing import Any

import numpy as np
import pytest

from config import erse
from config.tariff import Tariff, day_tables
from controller.tariff import UNPRICED, TariffCalendar

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")

# The facts file's tables, as (from, to, period) in local time; "24:00" ends the day.
WEEKLY = {
    ("weekday", "winter"): [("00:00", "07:00", "vazio"), ("07:00", "09:30", "cheias"), ("09:30", "12:00", "ponta"),
                            ("12:00", "18:30", "cheias"), ("18:30", "21:00", "ponta"), ("21:00", "24:00", "cheias")],
    ("weekday", "summer"): [("00:00", "07:00", "vazio"), ("07:00", "09:15", "cheias"), ("09:15", "12:15", "ponta"),
                            ("12:15", "24:00", "cheias")],
    ("sat", "winter"): [("00:00", "09:30", "vazio"), ("09:30", "13:00", "cheias"), ("13:00", "18:30", "vazio"),
                        ("18:30", "22:00", "cheias"), ("22:00", "24:00", "vazio")],
    ("sat", "summer"): [("00:00", "09:00", "vazio"), ("09:00", "14:00", "cheias"), ("14:00", "20:00", "vazio"),
                        ("20:00", "22:00", "cheias"), ("22:00", "24:00", "vazio")],
    ("sun", "winter"): [("00:00", "24:00", "vazio")],
    ("sun", "summer"): [("00:00", "24:00", "vazio")],
}  # fmt: skip
DAILY = {
    "winter": [("00:00", "08:00", "vazio"), ("08:00", "09:00", "cheias"), ("09:00", "10:30", "ponta"),
               ("10:30", "18:00", "cheias"), ("18:00", "20:30", "ponta"), ("20:30", "22:00", "cheias"),
               ("22:00", "24:00", "vazio")],
    "summer": [("00:00", "08:00", "vazio"), ("08:00", "10:30", "cheias"), ("10:30", "13:00", "ponta"),
               ("13:00", "19:30", "cheias"), ("19:30", "21:00", "ponta"), ("21:00", "22:00", "cheias"),
               ("22:00", "24:00", "vazio")],
}  # fmt: skip
PRICES = {"ponta": 0.2336, "cheias": 0.1710, "vazio": 0.1073}


def tariff(cycle: str, kind: str = "tri-horario", treat_as: str = "weekday", **extra: Any) -> Tariff:
    prices = PRICES if kind == "tri-horario" else {"fora_vazio": 0.1815, "vazio": 0.0958}
    return Tariff.model_validate({
        "holidays": {"country": "PT", "treat_as": treat_as},
        "schedules": [{"type": kind, "cycle": cycle, "import_eur_per_kwh": prices, **extra}],
    })  # fmt: skip


def local_minutes(day: dt.date) -> tuple[np.ndarray, list[str]]:
    """Every minute of the site's local `day`: its instant [s UTC] and its wall time 'HH:MM'."""
    start = dt.datetime.combine(day, dt.time(0), LISBON).timestamp()
    end = dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0), LISBON).timestamp()
    t = np.arange(start, end, 60.0)
    walls = [dt.datetime.fromtimestamp(x, LISBON).strftime("%H:%M") for x in t]
    return t, walls


def expected(table: list[tuple[str, str, str]], wall: str) -> str:
    for lo, hi, period in table:
        if lo <= wall < hi or (hi == "24:00" and wall >= lo):
            return period
    raise AssertionError(f"{wall} is in no period of the table")


def season(t_utc: float) -> str:
    """Legal summer time in Lisbon: the clock is an hour ahead of UTC."""
    offset = dt.datetime.fromtimestamp(t_utc, LISBON).utcoffset()
    return "summer" if offset == dt.timedelta(hours=1) else "winter"


def periods(cal: TariffCalendar, t: np.ndarray) -> list[str | None]:
    return cal.period_of(cal.lookup(t))


@pytest.mark.parametrize(
    ("day", "kind", "minutes"),
    [
        (dt.date(2026, 1, 13), "weekday", 1440),  # a winter Tuesday
        (dt.date(2026, 7, 4), "sat", 1440),  # a summer Saturday
        (dt.date(2026, 1, 17), "sat", 1440),  # a winter Saturday
        (dt.date(2026, 8, 19), "weekday", 1440),  # a summer Wednesday
        (dt.date(2026, 1, 11), "sun", 1440),  # a Sunday
        (dt.date(2026, 3, 29), "sun", 1380),  # the spring change: a 23 h Sunday
        (dt.date(2026, 10, 25), "sun", 1500),  # the autumn change: a 25 h Sunday
        (dt.date(2026, 3, 30), "weekday", 1440),  # the first summer Monday
        (dt.date(2026, 10, 23), "weekday", 1440),  # the last summer Friday
        (dt.date(2026, 10, 26), "weekday", 1440),  # the first winter Monday
    ],
)
def test_the_weekly_cycle_minute_by_minute(day: dt.date, kind: str, minutes: int) -> None:
    cal = TariffCalendar(tariff("weekly"), "Europe/Lisbon")
    t, walls = local_minutes(day)
    assert len(t) == minutes
    got = periods(cal, t)
    want = [expected(WEEKLY[(kind, season(x))], w) for x, w in zip(t, walls, strict=True)]
    assert got == want
    prices = cal.import_price[cal.lookup(t)]
    assert list(prices) == [PRICES[p] for p in want]


@pytest.mark.parametrize(
    "day",
    [dt.date(2026, 1, 13), dt.date(2026, 7, 4), dt.date(2026, 3, 29), dt.date(2026, 10, 25),
     dt.date(2026, 3, 28), dt.date(2026, 10, 24), dt.date(2026, 12, 25)],
)  # fmt: skip
def test_the_daily_cycle_minute_by_minute_the_same_every_day_of_the_week(day: dt.date) -> None:
    cal = TariffCalendar(tariff("daily", treat_as="sunday"), "Europe/Lisbon")
    t, walls = local_minutes(day)
    got = periods(cal, t)
    assert got == [expected(DAILY[season(x)], w) for x, w in zip(t, walls, strict=True)]
    bi = TariffCalendar(tariff("daily", "bi-horario"), "Europe/Lisbon")
    vazio = [w >= "22:00" or w < "08:00" for w in walls]
    assert periods(bi, t) == ["vazio" if v else "fora_vazio" for v in vazio]


def test_on_the_change_days_the_season_follows_the_clock() -> None:
    """The daily cycle's summer ponta (10:30-13:00) from the first morning of summer time, winter's
    (09:00-10:30) from the first morning of winter time: the season is the offset in force."""
    cal = TariffCalendar(tariff("daily"), "Europe/Lisbon")

    def at(day: dt.date, hhmm: str) -> str | None:
        wall = dt.datetime.combine(day, dt.time.fromisoformat(hhmm), LISBON)
        return cal.period_of(cal.lookup(np.array([wall.timestamp()])))[0]

    for day in (dt.date(2026, 3, 28), dt.date(2026, 10, 25)):  # winter time all day
        assert (at(day, "09:30"), at(day, "11:00")) == ("ponta", "cheias")
    for day in (dt.date(2026, 3, 29), dt.date(2026, 10, 24)):  # summer time by 08:00
        assert (at(day, "09:30"), at(day, "11:00")) == ("cheias", "ponta")


@pytest.mark.parametrize(
    ("treat_as", "table"), [("weekday", ("weekday", "summer")), ("saturday", ("sat", "summer")),
                            ("sunday", ("sun", "summer"))],
)  # fmt: skip
def test_a_national_holiday_takes_the_periods_the_configuration_names(
    treat_as: str, table: tuple[str, str]
) -> None:
    day = dt.date(2026, 6, 10)  # Dia de Portugal, a Wednesday in summer time
    cal = TariffCalendar(tariff("weekly", treat_as=treat_as), "Europe/Lisbon")
    t, walls = local_minutes(day)
    assert periods(cal, t) == [expected(WEEKLY[table], w) for w in walls]
    after = t + 86400.0  # 11 June is no holiday: a weekday whatever the treatment
    assert periods(cal, after) == [expected(WEEKLY[("weekday", "summer")], w) for w in walls]


def test_the_holidays_are_portugals_national_ones_from_the_calendar_library() -> None:
    cal = TariffCalendar(tariff("weekly", treat_as="sunday"), "Europe/Lisbon")
    epoch = dt.date(1970, 1, 1)
    days = [dt.date(2026, 4, 25), dt.date(2026, 12, 8), dt.date(2026, 12, 1), dt.date(2026, 4, 3),
            dt.date(2027, 3, 26), dt.date(2026, 4, 24), dt.date(2026, 12, 24)]  # fmt: skip
    flags = cal.is_holiday(np.array([(d - epoch).days for d in days]))
    # Freedom Day, Immaculate Conception, Restoration of Independence, Good Friday 2026 and 2027; not the
    # day before Freedom Day, nor Christmas Eve
    assert flags.tolist() == [True, True, True, True, True, False, False]


def test_a_later_schedule_takes_over_at_local_midnight_of_its_date_and_nothing_is_priced_before_the_first() -> (
    None
):
    t = Tariff.model_validate({"schedules": [
        {"from": "2026-01-01", "type": "flat", "import_eur_per_kwh": 0.15},
        {"from": "2027-07-01", "type": "tri-horario", "cycle": "weekly", "import_eur_per_kwh": PRICES,
         "standing_eur_per_day": 0.3},
    ]})  # fmt: skip
    cal = TariffCalendar(t, "Europe/Lisbon")
    midnight = dt.datetime(2027, 7, 1, tzinfo=LISBON).timestamp()  # 23:00 UTC the day before
    first = dt.datetime(2026, 1, 1, tzinfo=LISBON).timestamp()
    instants = np.array([first - 60.0, first, midnight - 60.0, midnight, midnight + 60.0, np.nan])
    codes = cal.lookup(instants)
    assert cal.period_of(codes) == [None, "flat", "flat", "vazio", "vazio", None]
    assert codes[0] == UNPRICED and codes[-1] == UNPRICED
    assert cal.import_price[codes].tolist()[1:5] == [0.15, 0.15, 0.1073, 0.1073]
    assert cal.at(dt.datetime(2027, 7, 5, 10, 0, tzinfo=LISBON).timestamp()) == ("ponta", 0.2336, 0.0)


def test_a_year_at_2_s_in_one_call() -> None:
    """15.8 M instants of 2026 at 2 s, looked up in one call (in chunks inside): the count per period is
    the facts' table times the days of each kind."""
    cal = TariffCalendar(tariff("weekly"), "Europe/Lisbon")
    t0 = dt.datetime(2026, 1, 1, tzinfo=LISBON).timestamp()
    t1 = dt.datetime(2027, 1, 1, tzinfo=LISBON).timestamp()
    t = np.arange(t0, t1, 2.0)
    assert t.size == 365 * 43_200
    counts = np.bincount(cal.lookup(t), minlength=3)
    # the same from the tables, day by day (minutes x 30 samples a minute)
    want = dict.fromkeys(("ponta", "cheias", "vazio"), 0)
    day = dt.date(2026, 1, 1)
    while day.year == 2026:
        minutes, walls = local_minutes(day)
        kind = ("weekday", "weekday", "weekday", "weekday", "weekday", "sat", "sun")[day.weekday()]
        for x, w in zip(minutes, walls, strict=True):
            want[expected(WEEKLY[(kind, season(x))], w)] += 30
        day += dt.timedelta(days=1)
    assert dict(zip(cal.period_names, counts.tolist(), strict=True)) == want


def test_the_built_in_tables_cover_every_minute_of_every_day_once() -> None:
    for (kind, cycle), rules in erse.CYCLES.items():
        tables, broken = day_tables(rules)
        assert broken == [], (kind, cycle)
        assert len(tables) == 14
        for spans in tables.values():
            assert sum(e - s for s, e, _ in spans) == 1440
            assert {p for _, _, p in spans} <= set(erse.PERIODS[kind])
