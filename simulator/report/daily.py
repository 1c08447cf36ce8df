"""What a long simulation is summarised by: per local hour, then per local day, the energy of each flow,
the ramp violations and the SOC range; and the windows of the worst PV ramp events. Pure numpy: filled a
chunk of steps at a time while the simulation runs, read by the plots and `daily.csv`."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller import kpi, ramps
from controller.timeutil import OFFSET_STEP_S, offset_calendar, utc_offsets_s

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def local_hours(t_utc: F64, tz: str) -> I64:
    """The local hour of each instant, as hours since 1970-01-01 00:00 local (daylight saving included)."""
    return np.floor((t_utc + utc_offsets_s(t_utc, tz)) / 3600.0).astype(np.int64)


class HourClock:
    """`local_hours` for instants within a span, from one calendar of UTC offsets built for the span."""

    def __init__(self, first_utc: float, last_utc: float, tz: str) -> None:
        self._first, self._table = offset_calendar(np.array([first_utc, last_utc]), tz)

    def hours(self, t_utc: F64) -> I64:
        offsets = self._table[(np.floor(t_utc / OFFSET_STEP_S) - self._first).astype(np.int64)]
        return np.floor((t_utc + offsets) / 3600.0).astype(np.int64)


class SocRange:
    """The lowest and highest SOC per bucket, a chunk at a time."""

    def __init__(self) -> None:
        self.low = np.full(0, np.inf)
        self.high = np.full(0, -np.inf)

    def add(self, soc: F64, bucket: I64) -> None:
        if not soc.size:
            return
        size = int(bucket.max()) + 1
        if size > len(self.low):
            grow = max(size, 2 * len(self.low))
            self.low = np.concatenate((self.low, np.full(grow - len(self.low), np.inf)))
            self.high = np.concatenate((self.high, np.full(grow - len(self.high), -np.inf)))
        starts = np.flatnonzero(np.concatenate(([True], bucket[1:] != bucket[:-1])))  # runs of one bucket
        np.minimum.at(self.low, bucket[starts], np.minimum.reduceat(soc, starts))
        np.maximum.at(self.high, bucket[starts], np.maximum.reduceat(soc, starts))


@dataclass
class Daily:
    """Per local day of a run.

    Attributes
    ----------
    days : numpy.ndarray of datetime64[D]
        The local dates.
    energy_wh : numpy.ndarray
        (days, len(kpi.ACCUMULATED)): the seven flows then the six totals [Wh].
    ramps : numpy.ndarray
        (days, len(ramps.COUNT_FIELDS)): the violations counted that day.
    ramps_by_hour : numpy.ndarray
        (days, 24, len(ramps.COUNT_FIELDS)): the same by local hour.
    soc_min, soc_max : numpy.ndarray
        The SOC range of the day [0..1] (NaN: no step).
    """

    days: npt.NDArray[np.datetime64]
    energy_wh: F64
    ramps: I64
    ramps_by_hour: I64
    soc_min: F64
    soc_max: F64

    def flow(self, name: str) -> F64:
        return np.asarray(self.energy_wh[:, kpi.ACCUMULATED.index(name)], dtype=np.float64)

    def count(self, name: str) -> I64:
        return np.asarray(self.ramps[:, ramps.COUNT_FIELDS.index(name)], dtype=np.int64)


def daily(first_hour: int, energy_wh: F64, counts: I64, soc: SocRange, hours: int) -> Daily:
    """Fold `hours` hourly buckets of ramp counts and SOC range (the first at local hour `first_hour`
    since the epoch) into days; `energy_wh` is already per local day (the first: ``first_hour // 24``)."""
    first_day = first_hour // 24
    last_day = (first_hour + hours - 1) // 24
    n_days = last_day - first_day + 1
    offset = first_hour - first_day * 24  # the first bucket's hour of its day

    def by_hour(x: npt.NDArray[np.generic], fill: float) -> npt.NDArray[np.generic]:
        rows = np.full((n_days * 24, *x.shape[1:]), fill, dtype=x.dtype)
        rows[offset : offset + hours] = x[:hours]
        return rows.reshape(n_days, 24, *x.shape[1:])

    def pad(x: npt.NDArray[np.generic], size: int, fill: float) -> npt.NDArray[np.generic]:
        out = np.full((size, *x.shape[1:]), fill, dtype=x.dtype)
        out[: min(size, len(x))] = x[:size]
        return out

    energy = pad(energy_wh, n_days, 0.0)
    counted = by_hour(pad(counts, hours, 0), 0)
    low = by_hour(pad(soc.low, hours, np.inf), np.inf).min(axis=1)
    high = by_hour(pad(soc.high, hours, -np.inf), -np.inf).max(axis=1)
    return Daily(
        days=(np.arange(first_day, last_day + 1)).astype("datetime64[D]"),
        energy_wh=np.asarray(energy, dtype=np.float64),
        ramps=np.asarray(counted.sum(axis=1), dtype=np.int64),
        ramps_by_hour=np.asarray(counted, dtype=np.int64),
        soc_min=np.where(np.isfinite(low), low, np.nan).astype(np.float64),
        soc_max=np.where(np.isfinite(high), high, np.nan).astype(np.float64),
    )


def write_daily_csv(days: Mapping[str, Daily], path: str | Path) -> Path:
    """daily.csv: one row per run and local day: the flows and totals [kWh], the SOC range [%], and the
    violations of the raw PV and of the grid exchange."""
    out = Path(path)
    with out.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "date", *(f"{n}_kwh" for n in kpi.ACCUMULATED), "soc_min_pct", "soc_max_pct",
                    *(f"ramps_{n}" for n in ramps.COUNT_FIELDS)])  # fmt: skip
        for name, d in days.items():
            for i, day in enumerate(d.days):
                soc = (f"{100 * d.soc_min[i]:.3f}", f"{100 * d.soc_max[i]:.3f}")
                w.writerow([name, str(day), *(f"{x / 1000.0:.4f}" for x in d.energy_wh[i]), *soc,
                            *map(int, d.ramps[i])])  # fmt: skip
    return out


@dataclass
class EventWindow:
    """One run's steps around a PV ramp event (a few hundred steps)."""

    at_utc: float
    t_utc: F64
    pv_w: F64
    load_w: F64
    battery_w: F64
    battery_cmd_w: F64

    @property
    def grid_w(self) -> F64:
        return self.load_w - self.pv_w - self.battery_w


@dataclass
class EventFinder:
    """`simulator.report.plots.worst_ramp_events` over PV that arrives in chunks, with the same events.

    The largest changes over `window_s` are kept (as many as the whole-array search looks at, ties in
    time order), carrying the last `lag` samples from chunk to chunk; `events` then picks as it does.
    """

    period_s: float
    count: int = 3
    window_s: float = 60.0
    apart_s: float = 1800.0
    _t: F64 = field(default_factory=lambda: np.zeros(0))
    _pv: F64 = field(default_factory=lambda: np.zeros(0))
    _change: F64 = field(default_factory=lambda: np.zeros(0))
    _at: F64 = field(default_factory=lambda: np.zeros(0))  # the instant of each candidate's later sample
    _index: I64 = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _seen: int = 0

    @property
    def lag(self) -> int:
        return max(1, round(self.window_s / self.period_s))

    @property
    def keep(self) -> int:
        return 50 * self.count + 1000

    def add(self, t_utc: F64, pv_w: F64) -> None:
        lag = self.lag
        t = np.concatenate((self._t, t_utc))
        pv = np.concatenate((self._pv, pv_w))
        first = self._seen - len(self._t)  # the global index of t[0]
        if len(pv) > lag:
            change = np.abs(pv[lag:] - pv[:-lag])
            change = np.where(np.isfinite(change), change, 0.0)
            index = first + np.arange(len(change), dtype=np.int64)
            at = t[lag:]
            if len(change) > self.keep:  # this chunk's best (all ties of the last one kept)
                cut = np.partition(change, len(change) - self.keep)[len(change) - self.keep]
                mine = change >= cut
                change, index, at = change[mine], index[mine], at[mine]
            change = np.concatenate((self._change, change))
            index = np.concatenate((self._index, index))
            at = np.concatenate((self._at, at))
            order = np.lexsort((index, -change))[: self.keep]
            self._change, self._index, self._at = change[order], index[order], at[order]
        self._seen += len(t_utc)
        self._t, self._pv = t[-lag:].copy(), pv[-lag:].copy()

    def events(self) -> list[float]:
        picked: list[float] = []
        for change, at in zip(self._change, self._at, strict=True):
            if change <= 0.0:
                break
            if all(abs(at - p) >= self.apart_s for p in picked):
                picked.append(float(at))
                if len(picked) == self.count:
                    break
        return picked


class WindowCollector:
    """The steps of each run around given instants, gathered while the chunks go by."""

    def __init__(self, events: Sequence[float], half_width_s: float) -> None:
        self.events, self.half = list(events), half_width_s
        self._parts: dict[tuple[str, float], list[dict[str, F64]]] = {}

    def add(self, name: str, columns: Mapping[str, F64]) -> None:
        t = columns["t_utc"]
        if not t.size:
            return
        for at in self.events:
            if t[-1] < at - self.half or t[0] >= at + self.half:
                continue
            sel = (t >= at - self.half) & (t < at + self.half)
            self._parts.setdefault((name, at), []).append(
                {k: np.asarray(v)[sel].copy() for k, v in columns.items()}
            )

    def windows(self, name: str) -> list[EventWindow]:
        out = []
        for at in self.events:
            parts = self._parts.get((name, at), [])
            if not parts:
                continue
            joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            out.append(EventWindow(at, joined["t_utc"], joined["pv_w"], joined["load_w"], joined["battery_w"],
                                   joined["battery_cmd_w"]))  # fmt: skip
        return out
