"""The load forecast the planner takes (pure): each coming 15-min step like the same local quarter hour
of the last days of the same kind (workday, Saturday, Sunday or public holiday) measured, their mean;
without such a day, the same quarter hour of any day; before that, the mean of what there is; before
anything, a default.

A building's load repeats by the time of day and the kind of day far more than by the weather: the
naive forecast the peers' planners start from (EMHASS: the last day) misses the first workday after a
holiday or a weekend by the whole difference (the demo week's standard load: 36 kWh on 1 January,
63 kWh on the 2nd). The kinds come from the tariff's holiday calendar (`holidays`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import numpy.typing as npt

from controller.timeutil import utc_offsets_s

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
HolidayTest = Callable[[IntArray], npt.NDArray[np.bool_]]  # local days since 1970-01-01 -> holiday

STEP_S = 900.0
DAYS = 14
QUARTERS_PER_DAY = 96
WORKDAY, SATURDAY, SUNDAY_OR_HOLIDAY = 0, 1, 2


class LoadForecast(Protocol):
    def forecast(self, t_utc: FloatArray) -> FloatArray:
        """The forecast mean load [W] of the 15-min steps starting at `t_utc`."""
        ...


class LoadHistory:
    """15-min mean loads measured, by local quarter hour, the last `days` days kept.

    default_w : the forecast before any load is measured [W].
    tz : the site's time zone (the local quarter hours, the kinds of day).
    is_holiday : which local days are public holidays (default: none), e.g.
        `controller.tariff.calendar.TariffCalendar.is_holiday`.
    """

    def __init__(
        self, default_w: float, tz: str = "UTC", is_holiday: HolidayTest | None = None, days: int = DAYS
    ) -> None:
        self.default_w = float(default_w)
        self.tz, self.days = tz, days
        self._is_holiday = is_holiday
        self._sum: dict[int, float] = {}
        self._count: dict[int, int] = {}
        self._newest = -(2**62)

    def _quarters(self, t_utc: FloatArray) -> IntArray:
        t = np.asarray(t_utc, dtype=np.float64)
        return np.floor((t + utc_offsets_s(t, self.tz)) / STEP_S).astype(np.int64)

    def _kinds(self, days: IntArray) -> IntArray:
        weekday = (days + 3) % 7  # 1970-01-01 was a Thursday: 0 = Monday
        kind = np.where(weekday == 5, SATURDAY, np.where(weekday == 6, SUNDAY_OR_HOLIDAY, WORKDAY))
        if self._is_holiday is not None and days.size:
            kind = np.where(self._is_holiday(days), SUNDAY_OR_HOLIDAY, kind)
        return np.asarray(kind, dtype=np.int64)

    def add(self, t_utc: float, load_w: float) -> None:
        """One measurement; NaN and infinities are not load (a missing reading)."""
        self.add_series(np.array([t_utc], dtype=np.float64), np.array([load_w], dtype=np.float64))

    def add_series(self, t_utc: FloatArray, load_w: FloatArray) -> None:
        """Measurements (a cycle's, or a simulated chunk's)."""
        t, w = np.asarray(t_utc, dtype=np.float64), np.asarray(load_w, dtype=np.float64)
        ok = np.isfinite(t) & np.isfinite(w)
        if not ok.any():
            return
        quarters, where = np.unique(self._quarters(t[ok]), return_inverse=True)
        sums = np.bincount(where, weights=w[ok])
        counts = np.bincount(where)
        for q, s, n in zip(quarters.tolist(), sums.tolist(), counts.tolist(), strict=True):
            self._sum[q] = self._sum.get(q, 0.0) + s
            self._count[q] = self._count.get(q, 0) + n
        if int(quarters[-1]) > self._newest:
            self._newest = int(quarters[-1])
            oldest = self._newest - self.days * QUARTERS_PER_DAY
            if len(self._sum) > (self.days + 1) * QUARTERS_PER_DAY:
                for q in [q for q in self._sum if q < oldest]:
                    del self._sum[q], self._count[q]

    def forecast(self, t_utc: FloatArray) -> FloatArray:
        """The forecast mean load [W] of the 15-min steps starting at `t_utc`."""
        mean = {q: self._sum[q] / self._count[q] for q in self._sum}
        if not mean:
            return np.full(len(t_utc), self.default_w)
        overall = sum(mean.values()) / len(mean)
        quarters = self._quarters(np.asarray(t_utc, dtype=np.float64))
        days = np.floor_divide(quarters, QUARTERS_PER_DAY)
        lo = int(days.min()) - self.days
        kind_of = dict(zip(range(lo, int(days.max()) + 1),
                           self._kinds(np.arange(lo, int(days.max()) + 1, dtype=np.int64)).tolist(),
                           strict=True))  # fmt: skip
        out = np.empty(quarters.size)
        for i, (q, day) in enumerate(zip(quarters.tolist(), days.tolist(), strict=True)):
            back = [q - k * QUARTERS_PER_DAY for k in range(1, self.days + 1)]
            same = [mean[p] for p in back if p in mean and kind_of[day - (q - p) // QUARTERS_PER_DAY]
                    == kind_of[day]]  # fmt: skip
            if not same:
                same = [mean[p] for p in back if p in mean]
            out[i] = sum(same) / len(same) if same else overall
        return out

    def __len__(self) -> int:
        return len(self._sum)
