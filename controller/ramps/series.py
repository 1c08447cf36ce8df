"""Every definition of a violation on one series at once, whole or a chunk at a time in O(window) memory.

For one series (the raw PV, the grid exchange, the PV + battery output) `SeriesCounter` counts, with the
arithmetic of `controller.ramps.definitions` (so each count equals that definition's count exactly):

- ``per_sample``: consecutive samples, the paper's Eq. (1) at the control step ("paper");
- ``interval_average``: consecutive averages over back-to-back windows counted from the first sample of
  the series ("interval-average");
- ``interval_average_worst``: the same for the worst of the ``window / dt`` possible starts of the
  intervals: a meter's 60 s intervals need not start where the series does;
- ``sliding_window``: ``|x(t) - x(t - window)| >= limit`` at every sample ("sliding-window"), as samples
  and as events: runs of violating samples, where violations less than one window apart are one event
  (a utility reads "any 60 s": one cloud edge is one event however many samples straddle it);
- ``largest_step_w``: the largest change between two consecutive samples [W].

A chunk's comparisons reach back at most two windows, so the counter carries the last ``2 window / dt - 1``
samples, one count per possible start of the intervals, and the last violation's index: a year at 2 s is
counted in a few kilobytes, in O(1) per sample whatever the window. Plain numpy (no compiled code):
`vrfb-ems kpi` runs it where numba is not installed. The intervals from the first sample are formed as
`interval_averages` forms them (so ``interval_average`` is that definition's count to the bit); the other
starts from running sums, which agree with block means to about 1e-12 of the limit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.ramps.definitions import (
    DEFAULT_WINDOW_S,
    BoolArray,
    _floats,
    interval_averages,
    window_samples,
)

SERIES: tuple[str, ...] = ("pv", "grid", "output")
"""The series counted: the raw PV, the grid exchange, the PV + battery output (delivered battery power)."""


@dataclass(frozen=True, slots=True)
class SeriesRamps:
    """The violations of one series under every definition (module docstring).

    Attributes
    ----------
    per_sample, interval_average, interval_average_worst : int
        Violating samples ("paper"), violating interval pairs from the first sample, and the same at the
        worst start of the intervals.
    sliding_window, sliding_events : int
        Violating samples of the sliding window, and the events they make.
    largest_step_w : float or None
        The largest change between consecutive samples [W]; None without two consecutive valid samples.
    window_s : float
        The window of the windowed definitions [s].

    Two periods counted alike add up (`__add__`): the counts add, the largest step is the larger. The sum
    of two periods' worst starts is each period's own worst, at most one more than one start for the two
    would give per period boundary: an upper bound.
    """

    per_sample: int
    interval_average: int
    interval_average_worst: int
    sliding_window: int
    sliding_events: int
    largest_step_w: float | None
    window_s: float = DEFAULT_WINDOW_S

    def __add__(self, other: SeriesRamps) -> SeriesRamps:
        if self.window_s != other.window_s:
            raise ValueError("only counts of one window add up")
        steps = [s for s in (self.largest_step_w, other.largest_step_w) if s is not None]
        return SeriesRamps(
            per_sample=self.per_sample + other.per_sample,
            interval_average=self.interval_average + other.interval_average,
            interval_average_worst=self.interval_average_worst + other.interval_average_worst,
            sliding_window=self.sliding_window + other.sliding_window,
            sliding_events=self.sliding_events + other.sliding_events,
            largest_step_w=max(steps) if steps else None,
            window_s=self.window_s,
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (an entry of ``"series"`` in kpis.json's ``"ramps"``)."""
        return {
            "per_sample": self.per_sample,
            "interval_average": self.interval_average,
            "interval_average_worst": self.interval_average_worst,
            "sliding_window": {"samples": self.sliding_window, "events": self.sliding_events},
            "largest_step_w": None if self.largest_step_w is None else round(self.largest_step_w, 1),
            "window_s": float(self.window_s),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SeriesRamps:
        """The inverse of `as_dict` (the largest step as rounded there)."""
        sliding = d["sliding_window"]
        return cls(
            per_sample=int(d["per_sample"]),
            interval_average=int(d["interval_average"]),
            interval_average_worst=int(d["interval_average_worst"]),
            sliding_window=int(sliding["samples"]),
            sliding_events=int(sliding["events"]),
            largest_step_w=None if d.get("largest_step_w") is None else float(d["largest_step_w"]),
            window_s=float(d.get("window_s", DEFAULT_WINDOW_S)),
        )


@dataclass(frozen=True, slots=True)
class Masks:
    """What `SeriesCounter.add` found in a chunk, per sample of the chunk: the "paper" violations and the
    sliding-window violations (NaN never violates)."""

    per_sample: BoolArray
    sliding_window: BoolArray


class SeriesCounter:
    """Every definition's count of one series that arrives in consecutive chunks (module docstring).

    Parameters
    ----------
    dt_s : float
        Control step [s].
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit [%/min of ``P_N``]; a violation is ``|RR| >= limit``.
    window_s : float
        Window of the windowed definitions [s], a whole multiple of `dt_s`.
    """

    def __init__(
        self, dt_s: float, nameplate_w: float, limit_pct_per_min: float, window_s: float = DEFAULT_WINDOW_S
    ) -> None:
        if not nameplate_w > 0:
            raise ValueError(f"nameplate_w must be > 0, got {nameplate_w}")
        self.dt_s, self.nameplate_w = float(dt_s), float(nameplate_w)
        self.limit_pct_per_min, self.window_s = float(limit_pct_per_min), float(window_s)
        self.lag = window_samples(window_s, dt_s)
        self._tail = np.zeros(0)  # the last samples, at most 2 lag - 1
        self._seen = 0  # samples so far
        self._phase = np.zeros(self.lag, dtype=np.int64)  # interval pairs per start (start index % lag)
        self._per_sample = self._sliding = self._events = 0
        self._last_bad: int | None = None  # the index of the last sliding-window violation
        self._largest: float | None = None

    def add(self, x: npt.ArrayLike) -> Masks:
        """Count the next chunk; returns its per-sample masks."""
        chunk = _floats(x)
        n, lag = chunk.size, self.lag
        ext = np.concatenate((self._tail, chunk)) if self._tail.size else chunk
        o = ext.size - n  # the chunk's first sample in `ext`
        g0 = self._seen - o  # the series index of ext[0]
        # "paper": consecutive samples, as `ramp_rates` forms them
        paper = np.zeros(n, dtype=np.bool_)
        if ext.size >= 2 and n:
            first = max(o - 1, 0)
            step = np.diff(ext[first:])
            rr = step / self.nameplate_w / (self.dt_s / 60.0) * 100.0
            with np.errstate(invalid="ignore"):
                paper[n - rr.size :] = np.abs(rr) >= self.limit_pct_per_min
            finite = np.abs(step[np.isfinite(step)])
            if finite.size:
                top = float(finite.max())
                self._largest = top if self._largest is None else max(self._largest, top)
        # "sliding-window": every sample against the one a window earlier
        sliding = np.zeros(n, dtype=np.bool_)
        start = max(o, lag)  # in `ext`
        if ext.size > start:
            rr = (ext[start:] - ext[start - lag : ext.size - lag]) / self.nameplate_w
            rr = rr / (lag * self.dt_s / 60.0) * 100.0
            with np.errstate(invalid="ignore"):
                sliding[start - o :] = np.abs(rr) >= self.limit_pct_per_min
        bad = np.flatnonzero(sliding) + self._seen
        if bad.size:
            before = np.concatenate(([self._last_bad if self._last_bad is not None else -lag], bad[:-1]))
            self._events += int(np.count_nonzero(bad - before >= lag))
            self._last_bad = int(bad[-1])
        # "interval-average" from every possible start: the mean of the window that starts at each sample,
        # compared with the window just before it, counted per start (the sample's index modulo the window)
        # where the later window ends in this chunk. The windows come from running sums (O(1) a sample),
        # the intervals from the first sample exactly as `interval_averages` forms them.
        if ext.size >= 2 * lag:
            valid = ~np.isnan(ext)
            run = np.zeros(ext.size + 1)
            np.cumsum(np.where(valid, ext, 0.0), out=run[1:])
            count = np.full(ext.size - lag + 1, float(lag))
            if not valid.all():
                runs = np.zeros(ext.size + 1)
                np.cumsum(valid, out=runs[1:])
                count = runs[lag:] - runs[:-lag]
            mean = np.full(count.size, np.nan)
            np.divide(run[lag:] - run[:-lag], count, out=mean, where=count > 0)
            rr = (mean[lag:] - mean[:-lag]) / self.nameplate_w / (self.window_s / 60.0) * 100.0
            later = np.arange(lag, mean.size)  # the later window's first sample in `ext`
            phase = np.asarray((later + g0) % lag, dtype=np.intp)
            with np.errstate(invalid="ignore"):
                hit = (np.abs(rr) >= self.limit_pct_per_min) & (later + lag - 1 >= o) & (phase != 0)
            self._phase += np.bincount(phase[hit], minlength=lag)
        j0 = (-g0) % lag  # the first sample of `ext` that starts an interval counted from the first sample
        avg = interval_averages(ext[j0:], self.dt_s, self.window_s)
        if avg.size >= 2:
            ends = j0 + (np.arange(1, avg.size) + 1) * lag - 1  # the last sample of each later interval
            rr = np.diff(avg) / self.nameplate_w / (self.window_s / 60.0) * 100.0
            with np.errstate(invalid="ignore"):
                self._phase[0] += int(np.count_nonzero((np.abs(rr) >= self.limit_pct_per_min) & (ends >= o)))
        self._per_sample += int(np.count_nonzero(paper))
        self._sliding += int(bad.size)
        self._seen += n
        self._tail = ext[-(2 * lag - 1) :].copy() if lag > 1 else ext[-1:].copy()
        return Masks(paper, sliding)

    def counts(self) -> SeriesRamps:
        """The counts so far."""
        return SeriesRamps(
            per_sample=self._per_sample,
            interval_average=int(self._phase[0]),
            interval_average_worst=int(self._phase.max()),
            sliding_window=self._sliding,
            sliding_events=self._events,
            largest_step_w=self._largest,
            window_s=self.window_s,
        )


def series_ramps(
    x: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    window_s: float = DEFAULT_WINDOW_S,
) -> SeriesRamps:
    """Every definition's count of a whole series (`SeriesCounter` over one chunk).

    Parameters
    ----------
    x : array_like
        Power series [W], one value per control step of `dt_s`.
    dt_s, nameplate_w, limit_pct_per_min, window_s
        As for `SeriesCounter`.

    Returns
    -------
    SeriesRamps
    """
    counter = SeriesCounter(dt_s, nameplate_w, limit_pct_per_min, window_s)
    counter.add(x)
    return counter.counts()
