"""`RampCounter`: `count_ramps` over a series that arrives in consecutive chunks, with the same counts."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from controller.ramps.causes import CauseCounter, Loop
from controller.ramps.counts import RampCounts
from controller.ramps.definitions import (
    DEFAULT_DEFINITION,
    DEFAULT_WINDOW_S,
    BoolArray,
    FloatArray,
    _check_definition,
    _floats,
    effective_window,
    interval_averages,
    window_samples,
)
from controller.ramps.series import Masks, SeriesCounter

# The columns of `RampCounter.bucket_counts`: the fields of `RampCounts`, per bucket.
ORIGINAL, CONTROLLED, GRID_VIOLATIONS, OUTPUT_VIOLATIONS, INFEASIBLE, COMMANDED = range(6)
COUNT_FIELDS = ("original", "controlled", "grid_violations", "output_violations", "infeasible", "commanded")

IntArray = npt.NDArray[np.intp]
Available = Callable[[IntArray], tuple[FloatArray, FloatArray]]
"""The battery's available (charge, discharge) AC power [W] at the given steps of the current chunk."""


class RampCounter:
    """`count_ramps` over a series that arrives in consecutive chunks, with the same counts, exactly.

    Each chunk's comparisons reach back into the previous one (the last sample, the last `window`, the
    interval the chunk cut in two), so the counter carries that much of the series and nothing more: a
    year at 2 s is counted in a few megabytes. "paper" and "sliding-window" take the masks of the
    series' `SeriesCounter` (which also counts every definition of each series, ``series``);
    "interval-average" forms the interval means with `interval_averages` itself. The infeasible count
    needs the battery's available power only where the raw PV violates, so it is asked for at those steps
    (`available`), not computed for every step; so do the causes of the grid's violations
    (`controller.ramps.causes.CauseCounter`).

    Counts can also be kept per bucket (an integer per step, e.g. the hour of the period it falls in; a
    violation belongs to the bucket of its sample, an interval's to that of its first sample):
    `bucket_counts`.

    Parameters
    ----------
    dt_s, nameplate_w, limit_pct_per_min, definition, window_s, standby_w, loop
        As for `count_ramps`.
    """

    def __init__(
        self,
        dt_s: float,
        nameplate_w: float,
        limit_pct_per_min: float,
        *,
        definition: str = DEFAULT_DEFINITION,
        window_s: float = DEFAULT_WINDOW_S,
        standby_w: float = 0.0,
        loop: Loop | None = None,
    ) -> None:
        self.definition = _check_definition(definition)
        if not nameplate_w > 0:
            raise ValueError(f"nameplate_w must be > 0, got {nameplate_w}")
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.dt_s, self.nameplate_w = float(dt_s), float(nameplate_w)
        window_s = effective_window(window_s, dt_s)
        self.limit_pct_per_min, self.window_s, self.standby_w = (
            float(limit_pct_per_min),
            float(window_s),
            standby_w,
        )
        self.loop = loop
        self._every = {name: SeriesCounter(dt_s, nameplate_w, limit_pct_per_min, window_s)
                       for name in ("pv", "grid", "output")}  # fmt: skip
        self._causes = (
            None if loop is None else CauseCounter(dt_s, nameplate_w, limit_pct_per_min, loop, window_s)
        )
        self._lag = 1 if self.definition == "paper" else window_samples(window_s, dt_s)
        span_s = dt_s if self.definition == "paper" else window_s
        self._limit_w = limit_pct_per_min / 100.0 * nameplate_w * span_s / 60.0  # as infeasible_violations
        self._counts = np.zeros((1, len(COUNT_FIELDS)), dtype=np.int64)
        self._given: tuple[bool, ...] | None = None
        self._tail: dict[str, FloatArray] = {}  # the samples the next chunk compares with
        self._tail_bucket = 0
        self._prev_avg: dict[str, float] = {}  # interval-average: the last complete interval's means
        self._tail_ch = self._tail_dis = np.zeros(0)  # ... and the open interval's available power

    # -- public ---------------------------------------------------------------------------------------
    def add(
        self,
        pv_w: npt.ArrayLike,
        *,
        grid_w: npt.ArrayLike | None = None,
        battery_w: npt.ArrayLike | None = None,
        load_w: npt.ArrayLike | None = None,
        available: Available | None = None,
        ramp_controlled: npt.ArrayLike | None = None,
        bucket: npt.ArrayLike | None = None,
        battery_cmd_w: npt.ArrayLike | None = None,
        soc: npt.ArrayLike | None = None,
    ) -> None:
        """Count the next chunk of the series.

        Parameters
        ----------
        pv_w, grid_w, battery_w, load_w, ramp_controlled, battery_cmd_w, soc
            As for `count_ramps`, this chunk's part; give the same ones with every chunk.
        available : callable, optional
            ``available(steps) -> (charge_avail_w, discharge_avail_w)`` at those steps of this chunk (with
            `grid_w` and `load_w`, gives ``infeasible``; with `grid_w`, `battery_w`, `soc` and the
            counter's `loop`, the causes).
        bucket : array_like of int, optional
            The bucket of each step (>= 0, non-decreasing is not required).
        """
        pv = _floats(pv_w)
        n = pv.size
        grid = self._series(grid_w, n, "grid_w")
        battery = self._series(battery_w, n, "battery_w")
        load = self._series(load_w, n, "load_w")
        states = self._series(soc, n, "soc")
        command = self._series(battery_cmd_w, n, "battery_cmd_w")
        flags = None if ramp_controlled is None else np.asarray(ramp_controlled, dtype=np.bool_)
        if flags is not None and flags.shape != pv.shape:
            raise ValueError(f"shape mismatch: pv {pv.shape}, ramp_controlled {flags.shape}")
        causes = self._causes is not None and grid is not None and battery is not None and states is not None
        given = (grid is not None, battery is not None, grid is not None and load is not None
                 and available is not None, flags is not None, causes and available is not None)  # fmt: skip
        if self._given is None:
            self._given = given
        elif given != self._given:
            raise ValueError("give the same series with every chunk")
        buckets = None if bucket is None else np.ascontiguousarray(bucket, dtype=np.int64)
        if buckets is not None:
            if buckets.shape != pv.shape:
                raise ValueError(f"shape mismatch: pv {pv.shape}, bucket {buckets.shape}")
            if n and int(buckets.min()) < 0:
                raise ValueError("buckets must be >= 0")
            self._grow(int(buckets.max()) + 1 if n else 1)
        if n == 0:
            return
        masks = {"pv": self._every["pv"].add(pv)}
        if grid is not None:
            masks["grid"] = self._every["grid"].add(grid)
        if battery is not None:
            masks["output"] = self._every["output"].add(pv + battery)
        if self.definition == "interval-average":
            self._add_intervals(pv, grid, battery, load, available, buckets)
        else:
            self._add_samples(masks, grid, load, pv, available, buckets)
        if flags is not None:  # the paper's count of commands, on the paper's definition
            self._bump(COMMANDED, self._rows(buckets, np.flatnonzero(masks["pv"].per_sample & flags)))
        if self._causes is not None and given[4]:
            assert grid is not None and battery is not None and states is not None and available is not None
            self._causes.add(grid, battery, command, states, masks["grid"].sliding_window, available)

    def counts(self) -> RampCounts:
        """The counts so far, as `count_ramps` gives them for the whole series."""
        total = self._counts.sum(axis=0)
        grid, battery, infeasible, commanded, causes = self._given or (False,) * 5

        def field(column: int, present: bool) -> int | None:
            return int(total[column]) if present else None

        return RampCounts(
            definition=self.definition,
            original=int(total[ORIGINAL]),
            controlled=field(CONTROLLED, grid),
            grid_violations=field(GRID_VIOLATIONS, grid),
            output_violations=field(OUTPUT_VIOLATIONS, battery),
            infeasible=field(INFEASIBLE, infeasible),
            commanded=field(COMMANDED, commanded),
            limit_pct_per_min=self.limit_pct_per_min,
            nameplate_w=self.nameplate_w,
            dt_s=self.dt_s,
            window_s=None if self.definition == "paper" else self.window_s,
            series={name: c.counts() for name, c in self._every.items()
                    if name == "pv" or (name == "grid" and grid) or (name == "output" and battery)},
            causes=self._causes.counts() if self._causes is not None and causes else None,
        )  # fmt: skip

    def bucket_counts(self) -> npt.NDArray[np.int64]:
        """Counts per bucket, one row per bucket, columns `COUNT_FIELDS` (0 where a series is not given)."""
        return self._counts.copy()

    # -- inside ---------------------------------------------------------------------------------------
    @staticmethod
    def _series(x: npt.ArrayLike | None, n: int, name: str) -> FloatArray | None:
        if x is None:
            return None
        a = _floats(x)
        if a.size != n:
            raise ValueError(f"shape mismatch: pv ({n},), {name} {a.shape}")
        return a

    def _grow(self, size: int) -> None:
        if size > len(self._counts):
            grown = np.zeros((max(size, 2 * len(self._counts)), len(COUNT_FIELDS)), dtype=np.int64)
            grown[: len(self._counts)] = self._counts
            self._counts = grown

    def _before(self, name: str) -> FloatArray:
        return self._tail.get(name, np.full(self._lag, np.nan))

    def _add_samples(
        self,
        masks: dict[str, Masks],
        grid: FloatArray | None,
        load: FloatArray | None,
        pv: FloatArray,
        available: Available | None,
        buckets: npt.NDArray[np.int64] | None,
    ) -> None:
        """ "paper" and "sliding-window": the series' masks of this chunk, counted per bucket."""
        lag = self._lag

        def hits(name: str) -> BoolArray:
            m = masks[name]
            return m.per_sample if self.definition == "paper" else m.sliding_window

        raw = hits("pv")
        self._bump(ORIGINAL, self._rows(buckets, np.flatnonzero(raw)))
        if "grid" in masks:
            seen = hits("grid")
            self._bump(GRID_VIOLATIONS, self._rows(buckets, np.flatnonzero(seen)))
            self._bump(CONTROLLED, self._rows(buckets, np.flatnonzero(raw & ~seen)))
        if "output" in masks:
            self._bump(OUTPUT_VIOLATIONS, self._rows(buckets, np.flatnonzero(hits("output"))))
        prev_grid = self._before("grid")
        at = np.flatnonzero(raw)
        if self._given and self._given[2] and at.size and grid is not None and load is not None:
            ch, dis = self._available(available, at)
            compared = np.where(at >= lag, grid[np.maximum(at - lag, 0)], prev_grid[np.minimum(at, lag - 1)])
            need = (load[at] - pv[at]) - compared
            lo = -ch - self.standby_w - self._limit_w
            hi = dis - self.standby_w + self._limit_w
            with np.errstate(invalid="ignore"):
                hopeless = (need <= lo) | (need >= hi)
            self._bump(INFEASIBLE, self._rows(buckets, at[hopeless]))
        if grid is not None:  # what the next chunk's infeasible count compares with: the last `lag` samples
            self._tail["grid"] = self._last(prev_grid, grid)

    @staticmethod
    def _rows(buckets: npt.NDArray[np.int64] | None, at: IntArray) -> npt.NDArray[np.int64]:
        """The bucket of each step `at` (0 without buckets)."""
        return np.zeros(at.size, dtype=np.int64) if buckets is None else buckets[at]

    def _last(self, before: FloatArray, x: FloatArray) -> FloatArray:
        if x.size >= self._lag:
            return x[-self._lag :].copy()
        return np.concatenate((before, x))[-self._lag :]

    @staticmethod
    def _available(available: Available | None, at: IntArray) -> tuple[FloatArray, FloatArray]:
        assert available is not None
        ch, dis = available(at)
        return _floats(ch), _floats(dis)

    def _add_intervals(
        self,
        pv: FloatArray,
        grid: FloatArray | None,
        battery: FloatArray | None,
        load: FloatArray | None,
        available: Available | None,
        buckets: npt.NDArray[np.int64] | None,
    ) -> None:
        n = self._lag  # samples per interval
        carried = len(self._tail.get("pv", ()))
        series = {"pv": pv}
        if grid is not None:
            series["grid"] = grid
        if battery is not None:
            series["out"] = pv + battery
        infeasible = bool(self._given and self._given[2]) and load is not None and grid is not None
        if infeasible:
            assert load is not None
            series["net"] = load - pv
        ext = {k: np.concatenate((self._tail[k], x)) if carried else x for k, x in series.items()}
        m = len(ext["pv"]) // n
        full = m * n
        first_bucket = np.zeros(m, dtype=np.int64)
        if buckets is not None and m:
            starts = np.arange(m) * n - carried  # the first sample of each interval, in chunk steps
            first_bucket = np.where(starts >= 0, buckets[np.maximum(starts, 0)], self._tail_bucket)
        averages = {k: interval_averages(x[:full], self.dt_s, self.window_s) for k, x in ext.items()}

        def hits(name: str) -> tuple[BoolArray, FloatArray]:
            avg = averages[name]
            before = np.concatenate(([self._prev_avg.get(name, np.nan)], avg[:-1])) if m else avg
            rr = (avg - before) / self.nameplate_w / (self.window_s / 60.0) * 100.0  # as ramp_rates
            return np.abs(rr) >= self.limit_pct_per_min, before

        raw, _ = hits("pv")
        self._bump(ORIGINAL, first_bucket[raw])
        if grid is not None:
            grid_hit, grid_before = hits("grid")
            self._bump(GRID_VIOLATIONS, first_bucket[grid_hit])
            self._bump(CONTROLLED, first_bucket[raw & ~grid_hit])
            if infeasible and raw.any():
                rows = np.flatnonzero(raw)
                ch, dis = self._interval_available(available, rows, carried)
                need = averages["net"][rows] - grid_before[rows]
                lo = -interval_averages(ch, self.dt_s, self.window_s) - self.standby_w - self._limit_w
                hi = interval_averages(dis, self.dt_s, self.window_s) - self.standby_w + self._limit_w
                with np.errstate(invalid="ignore"):
                    hopeless = (need <= lo) | (need >= hi)
                self._bump(INFEASIBLE, first_bucket[rows[hopeless]])
        if battery is not None:
            out_hit, _ = hits("out")
            self._bump(OUTPUT_VIOLATIONS, first_bucket[out_hit])
        if m:
            self._prev_avg = {k: float(avg[-1]) for k, avg in averages.items()}
        # the interval this chunk leaves open, with the available power of its steps (asked for now)
        self._tail = {k: x[full:].copy() for k, x in ext.items()}
        start = full - carried  # the open interval's first step in this chunk (< 0: it began before)
        if infeasible and len(self._tail["pv"]):
            own = np.arange(max(start, 0), len(pv))
            ch, dis = self._available(available, own) if own.size else (np.zeros(0), np.zeros(0))
            keep = self._tail_ch if start < 0 else np.zeros(0)
            self._tail_ch = np.concatenate((keep, ch))
            self._tail_dis = np.concatenate((self._tail_dis if start < 0 else np.zeros(0), dis))
        if start >= 0 and start < len(pv):
            self._tail_bucket = int(buckets[start]) if buckets is not None else 0

    def _interval_available(
        self, available: Available | None, rows: IntArray, carried: int
    ) -> tuple[FloatArray, FloatArray]:
        """The available power at every step of the intervals `rows` (the carried steps' from the tail)."""
        n = self._lag
        steps = (rows[:, None] * n + np.arange(n)[None, :]).ravel() - carried  # chunk steps; < 0: carried
        ch = np.empty(steps.size)
        dis = np.empty(steps.size)
        old = steps < 0
        if old.any():
            ch[old] = self._tail_ch[steps[old] + carried]
            dis[old] = self._tail_dis[steps[old] + carried]
        if (~old).any():
            c, d = self._available(available, steps[~old])
            ch[~old], dis[~old] = c, d
        return ch, dis

    def _bump(self, column: int, rows: npt.NDArray[np.int64]) -> None:
        if rows.size:
            np.add.at(self._counts[:, column], rows, 1)
