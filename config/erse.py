"""The ERSE time-of-use periods of mainland Portugal's low-voltage (BTN) tariffs, as data (pure).

Each cycle is a list of rules, ``(days, seasons, {period: ("HH:MM-HH:MM", ...)})``, in the form of a custom
schedule's ``days`` entries (`config.tariff.DayRule`), so that the built-in tables pass through the same
checks (every minute of every day in exactly one period) and the same calendar. Times are local legal time,
intervals ``[start, end)``; ``24:00`` is the end of the day.

Where the values come from (collected 2026-12, see docs/tariffs.md):
- `dgomes/pyerse` ``docs/erse-cycle-audit.md`` (built from ERSE's chart data ``horarios.json`` on erse.pt,
  retrieved 2026-10-08) and ``pyerse/ciclos.py``; cross-checked against `mikeMigUelSg/MVP`
  ``TAR_Periods.md``. Both agree on the whole weekly cycle, bi-horário included, and on the daily
  bi-horário.
- The daily tri-horário is pyerse's: the MVP repository gives ponta as winter 08:30-10:30 + 18:00-20:30 and
  summer 10:30-12:00 + 19:30-21:00 instead. pyerse's comes from ERSE's own data and is tested minute by
  minute there; it is UNCONFIRMED against ERSE's text.
- Winter and summer are the legal time: summer while the site's zone is on daylight saving time (last
  Sunday of March to last Sunday of October in Europe/Lisbon), derived from the zone's offset at each
  instant. pyerse switches at midnight instead; both agree on every minute, because the clocks change
  between 01:00 and 02:00 of a Sunday, all vazio in both seasons of every cycle here.
- Vazio holds vazio normal and super vazio (02:00-06:00 every day): BTN prices them as one period.
- Holidays: UNCONFIRMED (no ERSE text found). pyerse treats them as the weekday they fall on, a third-party
  project as Sundays; `config.tariff.TariffHolidays.treat_as` chooses, default weekday.
- ERSE's optional weekly cycle (``semanal opcional``; e.g. winter weekday ponta 17:00-22:00) is not built
  in: give it as a custom schedule. ERSE has announced new mainland schedules from 1 April 2027 (BTN meters
  migrating between 1 July and 31 December 2027): a tariff gives them as a later schedule with its ``from``
  date.
"""

from __future__ import annotations

from typing import Final

Rule = tuple[tuple[str, ...], tuple[str, ...], dict[str, tuple[str, ...]]]
"""(days mon..sun, seasons winter/summer, period -> its intervals "HH:MM-HH:MM")."""

WEEKDAYS: Final = ("mon", "tue", "wed", "thu", "fri")
ALL_DAYS: Final = (*WEEKDAYS, "sat", "sun")
BOTH: Final = ("winter", "summer")

TRI_PERIODS: Final = ("ponta", "cheias", "vazio")
BI_PERIODS: Final = ("fora_vazio", "vazio")

# Ciclo semanal, tri-horário (pyerse audit table; MVP TAR_Periods.md agrees).
TRI_WEEKLY: Final[tuple[Rule, ...]] = (
    (WEEKDAYS, ("winter",), {
        "ponta": ("09:30-12:00", "18:30-21:00"),
        "cheias": ("07:00-09:30", "12:00-18:30", "21:00-24:00"),
        "vazio": ("00:00-07:00",),
    }),
    (WEEKDAYS, ("summer",), {
        "ponta": ("09:15-12:15",),
        "cheias": ("07:00-09:15", "12:15-24:00"),
        "vazio": ("00:00-07:00",),
    }),
    (("sat",), ("winter",), {
        "cheias": ("09:30-13:00", "18:30-22:00"),
        "vazio": ("00:00-09:30", "13:00-18:30", "22:00-24:00"),
    }),
    (("sat",), ("summer",), {
        "cheias": ("09:00-14:00", "20:00-22:00"),
        "vazio": ("00:00-09:00", "14:00-20:00", "22:00-24:00"),
    }),
    (("sun",), BOTH, {"vazio": ("00:00-24:00",)}),
)  # fmt: skip

# Ciclo semanal, bi-horário: fora de vazio = ponta + cheias (both sources).
BI_WEEKLY: Final[tuple[Rule, ...]] = (
    (WEEKDAYS, BOTH, {"fora_vazio": ("07:00-24:00",), "vazio": ("00:00-07:00",)}),
    (("sat",), ("winter",), {
        "fora_vazio": ("09:30-13:00", "18:30-22:00"),
        "vazio": ("00:00-09:30", "13:00-18:30", "22:00-24:00"),
    }),
    (("sat",), ("summer",), {
        "fora_vazio": ("09:00-14:00", "20:00-22:00"),
        "vazio": ("00:00-09:00", "14:00-20:00", "22:00-24:00"),
    }),
    (("sun",), BOTH, {"vazio": ("00:00-24:00",)}),
)  # fmt: skip

# Ciclo diário, tri-horário (pyerse; the MVP repository's ponta differs: see the module's docstring).
TRI_DAILY: Final[tuple[Rule, ...]] = (
    (ALL_DAYS, ("winter",), {
        "ponta": ("09:00-10:30", "18:00-20:30"),
        "cheias": ("08:00-09:00", "10:30-18:00", "20:30-22:00"),
        "vazio": ("22:00-24:00", "00:00-08:00"),
    }),
    (ALL_DAYS, ("summer",), {
        "ponta": ("10:30-13:00", "19:30-21:00"),
        "cheias": ("08:00-10:30", "13:00-19:30", "21:00-22:00"),
        "vazio": ("22:00-24:00", "00:00-08:00"),
    }),
)  # fmt: skip

# Ciclo diário, bi-horário: vazio 22:00-08:00 every day (both sources).
BI_DAILY: Final[tuple[Rule, ...]] = (
    (ALL_DAYS, BOTH, {"fora_vazio": ("08:00-22:00",), "vazio": ("22:00-24:00", "00:00-08:00")}),
)

CYCLES: Final[dict[tuple[str, str], tuple[Rule, ...]]] = {
    ("tri-horario", "weekly"): TRI_WEEKLY,
    ("tri-horario", "daily"): TRI_DAILY,
    ("bi-horario", "weekly"): BI_WEEKLY,
    ("bi-horario", "daily"): BI_DAILY,
}
"""(type, cycle) -> its rules."""

PERIODS: Final[dict[str, tuple[str, ...]]] = {"tri-horario": TRI_PERIODS, "bi-horario": BI_PERIODS}
