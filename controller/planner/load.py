"""The load forecast the planner takes (pure): each coming 15-min step like the same quarter hour of the
last days measured (their mean), before any day the mean of what there is, before anything a default.

A building's load repeats by the time of day far more than by the weather; the mean of the same quarter
hour over up to `DAYS` days is what the peers' planners start from (EMHASS's "naive" forecast takes the
last day alone; the mean is steadier across one odd day)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

STEP_S = 900.0
DAYS = 7
QUARTERS_PER_DAY = 96


class LoadForecast(Protocol):
    def forecast(self, t_utc: FloatArray) -> FloatArray:
        """The forecast mean load [W] of the 15-min steps starting at `t_utc`."""
        ...


class LoadHistory:
    """15-min mean loads measured, by quarter hour since the epoch (UTC), the last `DAYS` days kept.

    default_w : the forecast before any load is measured [W].
    """

    def __init__(self, default_w: float, days: int = DAYS) -> None:
        self.default_w = float(default_w)
        self.days = days
        self._sum: dict[int, float] = {}
        self._count: dict[int, int] = {}
        self._newest = -(2**62)

    def add(self, t_utc: float, load_w: float) -> None:
        """One measurement; NaN and infinities are not load (a missing reading)."""
        if math.isfinite(t_utc) and math.isfinite(load_w):
            q = math.floor(t_utc / STEP_S)
            self._sum[q] = self._sum.get(q, 0.0) + load_w
            self._count[q] = self._count.get(q, 0) + 1
            if q > self._newest:
                self._newest = q
                self._prune()

    def add_series(self, t_utc: FloatArray, load_w: FloatArray) -> None:
        """Many measurements at once (a simulated chunk)."""
        ok = np.isfinite(t_utc) & np.isfinite(load_w)
        if not ok.any():
            return
        q = np.floor(t_utc[ok] / STEP_S).astype(np.int64)
        quarters, where = np.unique(q, return_inverse=True)
        sums = np.bincount(where, weights=load_w[ok])
        counts = np.bincount(where)
        for quarter, s, n in zip(quarters.tolist(), sums.tolist(), counts.tolist(), strict=True):
            self._sum[quarter] = self._sum.get(quarter, 0.0) + s
            self._count[quarter] = self._count.get(quarter, 0) + n
        self._newest = max(self._newest, int(quarters[-1]))
        self._prune()

    def _prune(self) -> None:
        oldest = self._newest - self.days * QUARTERS_PER_DAY
        if len(self._sum) > (self.days + 1) * QUARTERS_PER_DAY:
            for q in [q for q in self._sum if q < oldest]:
                del self._sum[q], self._count[q]

    def means(self) -> Iterable[tuple[int, float]]:
        return ((q, self._sum[q] / self._count[q]) for q in self._sum)

    def forecast(self, t_utc: FloatArray) -> FloatArray:
        """The forecast mean load [W] of the 15-min steps starting at `t_utc`."""
        mean = {q: self._sum[q] / self._count[q] for q in self._sum}
        if not mean:
            return np.full(len(t_utc), self.default_w)
        overall = sum(mean.values()) / len(mean)
        out = np.empty(len(t_utc))
        for i, t in enumerate(np.asarray(t_utc, dtype=np.float64).tolist()):
            q = math.floor(t / STEP_S)
            same = [mean[p] for k in range(1, self.days + 1) if (p := q - k * QUARTERS_PER_DAY) in mean]
            out[i] = sum(same) / len(same) if same else overall
        return out
