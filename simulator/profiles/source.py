"""The simulation's profiles as a stream, for periods of any length in bounded memory.

`open_profiles` takes the arguments of `build_profiles` and does the same work in phases: *read* (the
CSV files checked and cleaned, `csv_reader.scan_times`/`scan_values`, into a spool: one binary file a
column, at the input's own step), *convert* (irradiance to AC power with pvlib, a block of samples at a
time with an hour of context on either side, into the spool too). `ProfileSource.chunks` then resamples
the spooled samples onto the control grid a chunk of steps at a time (`resample_window`, with the
standard load computed for the chunk's instants). Every step's values equal those of `build_profiles`
for the same arguments, whatever the chunk: the phases carry or re-read exactly the context each
computation depends on (tests/test_streaming.py checks it on the demo week and on real files).
"""

from __future__ import annotations

import datetime as dt
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from simulator.profiles.base import MAX_GAP_S, ProfileError, Profiles, iso
from simulator.profiles.build import (
    PathLike,
    PvKind,
    PvPlan,
    _covered,
    _grid_bounds,
    annual_load,
    check_arguments,
    load_source_of,
    load_spec,
    pv_plan,
)
from simulator.profiles.csv_reader import (
    ColumnSpec,
    CsvLayout,
    TimeScan,
    read_layout,
    scan_times,
    scan_values,
)
from simulator.profiles.demo import DEMO_DAYS, DEMO_PERIOD_S, DEMO_START_UTC, demo_pv, demo_source
from simulator.profiles.load import standard_load, standard_load_source
from simulator.profiles.pv import solar_grid_for
from simulator.profiles.resample import resample_window, resample_word
from simulator.progress import QUIET, Progress

if TYPE_CHECKING:
    from config.schema import Site

FloatArray = NDArray[np.float64]

CONVERT_ROWS = 200_000
"""Samples converted with pvlib at a time."""
CONTEXT_BEFORE_S, CONTEXT_AFTER_S = 3600.0, 1200.0
"""Irradiance converted before and after a block: the module temperature remembers 20 minutes."""
READ_ROWS = 262_144
"""Samples read back from the spool at a time."""


class Samples(Protocol):
    """A series at its own step: instants ``"t"`` [s UTC], strictly increasing, and value columns."""

    @property
    def rows(self) -> int: ...

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]: ...


class Spool:
    """Float64 columns appended in row order to files of a folder, read back by row range.

    What is written stays in the page cache or on disk, not in the process's memory: a year of 1-s
    irradiance (5 columns, 1.3 GB) costs the reader only the rows it asks for.
    """

    def __init__(self, folder: Path, names: Sequence[str], prefix: str = "") -> None:
        self.names = tuple(names)
        self._files = {n: open(folder / f"{prefix}{n}.f64", "w+b") for n in self.names}  # noqa: SIM115
        self.rows = 0

    def append(self, columns: Mapping[str, FloatArray]) -> None:
        n = {len(columns[c]) for c in self.names}
        if len(n) != 1:
            raise ValueError("spool: columns of unequal length")
        for name, f in self._files.items():
            np.ascontiguousarray(columns[name], dtype=np.float64).tofile(f)
        self.rows += n.pop()

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]:
        lo, hi = max(0, lo), min(self.rows, hi)
        out = {}
        for name, f in self._files.items():
            f.flush()
            f.seek(lo * 8)
            out[name] = np.fromfile(f, dtype=np.float64, count=max(0, hi - lo))
        return out

    def column(self, name: str, lo: int, hi: int) -> FloatArray:
        return self.read(lo, hi)[name] if name in self._files else np.zeros(0)

    def close(self) -> None:
        for f in self._files.values():
            f.close()


@dataclass
class MemorySamples:
    """Samples held in memory (the demo week)."""

    columns: dict[str, FloatArray]

    @property
    def rows(self) -> int:
        return len(self.columns["t"])

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]:
        return {k: v[max(0, lo) : hi] for k, v in self.columns.items()}


def _search(samples: Samples, t: float, side: str = "left") -> int:
    """`np.searchsorted` over the samples' instants, reading them a block at a time."""
    lo = 0
    while lo < samples.rows:
        block = samples.read(lo, lo + READ_ROWS)["t"]
        if block[-1] >= t if side == "left" else block[-1] > t:
            return lo + int(np.searchsorted(block, t, side=side))  # type: ignore[call-overload]
        lo += len(block)
    return samples.rows


class _Cursor:
    """Consecutive windows of one column of `samples` rows lo..hi, each with the samples `resample_window`
    needs: from the last one at or before the window's first instant to the first at or after its end."""

    def __init__(self, samples: Samples, column: str, lo: int, hi: int) -> None:
        self.samples, self.column, self.hi = samples, column, hi
        self.next = lo  # the next row to read
        self.t = np.zeros(0)
        self.v = np.zeros(0)

    def take(self, t_first: float, t_stop: float) -> tuple[FloatArray, FloatArray]:
        while self.next < self.hi and (not self.t.size or self.t[-1] < t_stop):
            block = self.samples.read(self.next, min(self.hi, self.next + READ_ROWS))
            self.t = np.concatenate((self.t, block["t"]))
            self.v = np.concatenate((self.v, block[self.column]))
            self.next += len(block["t"])
        i = max(int(np.searchsorted(self.t, t_first, side="right")) - 1, 0)
        j = min(int(np.searchsorted(self.t, t_stop, side="left")) + 1, len(self.t))
        self.t, self.v = self.t[i:], self.v[i:]
        return self.t[: j - i], self.v[: j - i]


@dataclass
class _Input:
    """One CSV file read into the spool."""

    layout: CsvLayout
    scan: TimeScan
    samples: _Joined


def _read_csv(
    path: PathLike,
    folder: Path,
    stem: str,
    pick: Callable[[CsvLayout], Sequence[ColumnSpec]],
    progress: Progress,
) -> _Input:
    """Read a CSV file's timestamps, then the columns `pick(layout)` names, into a spool in `folder`."""
    layout = read_layout(path)
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(65536)
    estimate = max(2, round(size / max(1.0, len(head) / max(1, head.count(b"\n")))))
    times = Spool(folder, ["t"], f"{stem}_")
    with progress.phase("read", 2 * estimate, "row") as bar:
        scan = scan_times(layout, tz=None, max_gap_s=MAX_GAP_S, sink=lambda t: times.append({"t": t}),
                          progress=bar.update)  # fmt: skip
        specs = pick(layout)
        names = [s.column for s in specs]
        values = Spool(folder, [f"c{i}" for i in range(len(names))], f"{stem}_")
        columns = {n: f"c{i}" for i, n in enumerate(names)}

        def sink(row: int, t: FloatArray, got: dict[str, FloatArray]) -> None:
            values.append({columns[n]: v for n, v in got.items()})

        scan_values(layout, specs, scan, lambda lo, hi: times.read(lo, hi)["t"], sink, progress=bar.update)
    return _Input(layout, scan, _Joined(times, values, columns))


class _Joined:
    """The instants' spool and a values' spool read as one: ``"t"`` and the columns by their names."""

    def __init__(self, times: Spool, values: Spool, columns: Mapping[str, str]) -> None:
        self.times, self.values, self.columns = times, values, dict(columns)

    @property
    def rows(self) -> int:
        return self.times.rows

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]:
        out = {"t": self.times.read(lo, hi)["t"]}
        got = self.values.read(lo, hi)
        out.update({name: got[key] for name, key in self.columns.items()})
        return out

    def close(self) -> None:
        self.times.close()
        self.values.close()


class ProfileSource:
    """The profiles of a simulation, prepared to be read a chunk of steps at a time (`open_profiles`).

    Attributes
    ----------
    first_utc : float
        Start of the first step [s UTC].
    steps : int
        Steps of the grid.
    period_s : float
        Control period [s].
    pv_source, load_source : str
        Descriptions, as `build_profiles` gives them.
    tz : str
        The site's zone.
    """

    def __init__(
        self,
        *,
        first_utc: float,
        steps: int,
        period_s: float,
        pv: tuple[Samples, str, int, int],
        load: tuple[Samples, str, int, int] | tuple[float, str],
        pv_source: str,
        load_source: str,
        tz: str,
        folder: tempfile.TemporaryDirectory[str] | None,
        closers: Sequence[Callable[[], None]] = (),
    ) -> None:
        self.first_utc, self.steps, self.period_s = first_utc, steps, period_s
        self.pv_source, self.load_source, self.tz = pv_source, load_source, tz
        self._pv, self._load = pv, load
        self._folder = folder
        self._closers = list(closers)

    @property
    def last_utc(self) -> float:
        """Start of the last step [s UTC]."""
        return self.first_utc + (self.steps - 1) * self.period_s

    @property
    def end_utc(self) -> float:
        return self.first_utc + self.steps * self.period_s

    def load_before(self, days: float, step_s: float = 900.0) -> tuple[FloatArray, FloatArray] | None:
        """The load of the `days` before the first step, one value per `step_s` (the standard profile's,
        which is defined for any date: a planner's history, measured before the run began); None for a
        load file (its rows before the period are not kept)."""
        if len(self._load) == 4:
            return None
        annual, zone = self._load
        t = self.first_utc - days * 86400.0 + step_s * np.arange(round(days * 86400.0 / step_s))
        return t, standard_load(t + step_s / 2, annual, zone)

    def chunks(self, steps: int, *, load: bool = True) -> Iterator[tuple[int, Profiles]]:
        """(first step, the profiles of the next `steps` steps), from the first step to the last; each
        call reads the spool afresh. ``load=False`` leaves the load out (zeros), for PV-only passes."""
        pv = _Cursor(*self._pv)
        lc = _Cursor(*self._load) if len(self._load) == 4 else None
        for first in range(0, self.steps, steps):
            yield first, self._chunk(first, min(self.steps, first + steps), pv, lc, load)

    def _chunk(
        self, first: int, stop: int, pv_cursor: _Cursor, load_cursor: _Cursor | None, with_load: bool
    ) -> Profiles:
        t0 = self.first_utc + first * self.period_s
        t_stop = self.first_utc + stop * self.period_s
        t_in, pv_in = pv_cursor.take(t0, t_stop)
        pv = resample_window(t_in, pv_in, self.period_s, self.first_utc, first, stop)
        grid = self.first_utc + np.arange(first, stop, dtype=np.float64) * self.period_s
        if not with_load:
            load = np.zeros(len(grid))
        elif load_cursor is not None:
            t_l, v_l = load_cursor.take(t0, t_stop)
            load = resample_window(t_l, v_l, self.period_s, self.first_utc, first, stop)
        else:
            annual, zone = self._load  # type: ignore[misc]
            load = standard_load(grid, annual, zone)
        return Profiles(
            t_utc=grid, period_s=self.period_s, pv_w=pv, load_w=load, pv_source=self.pv_source,
            load_source=self.load_source, tz=self.tz,
        )  # fmt: skip

    def whole(self) -> Profiles:
        """All the steps at once (for short periods and tests)."""
        parts = [p for _, p in self.chunks(self.steps)]
        return parts[0]

    def close(self) -> None:
        for close in self._closers:
            close()
        if self._folder is not None:
            self._folder.cleanup()
            self._folder = None

    def __enter__(self) -> ProfileSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_profiles(
    site: Site,
    period_s: float,
    *,
    pv_path: PathLike | None = None,
    pv_column: str | None = None,
    pv_kind: PvKind = "power",
    pv_nameplate_w: float | None = None,
    load_path: PathLike | None = None,
    load_column: str | None = None,
    annual_load_kwh: float | None = None,
    start: dt.datetime | None = None,
    end: dt.datetime | None = None,
    progress: Progress = QUIET,
    workdir: PathLike | None = None,
) -> ProfileSource:
    """The profiles of `build_profiles` (same arguments, same checks and errors, same values), read and
    converted now, resampled later a chunk at a time (`ProfileSource.chunks`).

    `workdir` holds the spool (default: the system's temporary folder); it is deleted by `close`.

    Raises
    ------
    ProfileError
        As `build_profiles`.
    """
    lo_req, hi_req = check_arguments(
        site, period_s, pv_kind, pv_nameplate_w, load_path, annual_load_kwh, start, end
    )
    if pv_path is None and load_path is None:
        folder = None
    else:
        folder = tempfile.TemporaryDirectory(prefix="vrfb-ems-profiles-", dir=workdir)
    closers: list[Callable[[], None]] = []
    try:
        if pv_path is None:
            nameplate = pv_nameplate_w or site.pv.nameplate_w
            t_pv, pv = demo_pv(nameplate)
            step, pv_source = DEMO_PERIOD_S, demo_source(nameplate)
            lo = DEMO_START_UTC if lo_req is None else lo_req
            hi = DEMO_START_UTC + DEMO_DAYS * 86400.0 if hi_req is None else hi_req
            _covered("the demo week", t_pv, step, lo, hi, period_s)
            samples: Samples = MemorySamples({"t": t_pv, "pv": pv})
        else:
            assert folder is not None
            here = Path(folder.name)
            plans: list[PvPlan] = []

            def pick(layout: CsvLayout) -> Sequence[ColumnSpec]:
                plans.append(pv_plan(layout, site, pv_kind, pv_column, pv_nameplate_w))
                return plans[0].specs

            read = _read_csv(pv_path, here, "pv_in", pick, progress)
            closers.append(read.samples.close)
            plan = plans[0]
            step = read.scan.step_s
            pv_source = plan.source(Path(pv_path).name, step)
            ends = np.array([read.scan.first_utc, read.scan.last_utc])
            lo, hi = _grid_bounds(ends, step, period_s, lo_req, hi_req)
            _covered(str(pv_path), ends, step, lo, hi, period_s)
            samples = _converted(read, plan, here, lo - 2 * step, hi + 2 * step, progress)
            if isinstance(samples, Spool):
                closers.append(samples.close)
        # Only the needed part of the input is resampled (with a margin of one input step on each side).
        sel_lo, sel_hi = _search(samples, lo - 2 * step), _search(samples, hi + 2 * step)
        n = math.floor((hi - lo) / period_s + 1e-9)
        if n < 1:
            raise ProfileError(f"resample: the span {iso(lo)} .. {iso(hi)} holds no step")
        pv_cursor = (samples, "pv", sel_lo, sel_hi)
        pv_source += ", " + resample_word(step, period_s)
        load: tuple[Samples, str, int, int] | tuple[float, str]
        if load_path is None:
            annual = annual_load(annual_load_kwh)
            load = (annual, site.timezone)
            load_source = standard_load_source(annual, site.timezone)
        else:
            assert folder is not None
            specs: list[ColumnSpec] = []

            def pick_load(layout: CsvLayout) -> Sequence[ColumnSpec]:
                specs.append(load_spec(layout, load_column))
                return specs

            lread = _read_csv(load_path, Path(folder.name), "load_in", pick_load, progress)
            closers.append(lread.samples.close)
            lends = np.array([lread.scan.first_utc, lread.scan.last_utc])
            _covered(str(load_path), lends, lread.scan.step_s, lo, hi, period_s)
            column = specs[0].column
            load = (_Renamed(lread.samples, column, "load"), "load", 0, lread.samples.rows)
            load_source = load_source_of(Path(load_path).name, column, lread.scan.step_s, period_s)
        return ProfileSource(
            first_utc=lo, steps=n, period_s=float(period_s), pv=pv_cursor, load=load, pv_source=pv_source,
            load_source=load_source, tz=site.timezone, folder=folder, closers=closers,
        )  # fmt: skip
    except BaseException:
        for close in closers:
            close()
        if folder is not None:
            folder.cleanup()
        raise


class _Renamed:
    """Samples with one column read under another name."""

    def __init__(self, samples: Samples, name: str, as_name: str) -> None:
        self.samples, self.name, self.as_name = samples, name, as_name

    @property
    def rows(self) -> int:
        return self.samples.rows

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]:
        got = self.samples.read(lo, hi)
        return {"t": got["t"], self.as_name: got[self.name]}


def _converted(
    read: _Input, plan: PvPlan, folder: Path, t_lo: float, t_hi: float, progress: Progress
) -> Samples:
    """The PV power samples [W] of the spooled file: the power column (scaled), or the irradiance through
    pvlib, converted for the samples in t_lo..t_hi a block at a time with context either side."""
    samples = read.samples
    if plan.kind == "power":
        return _Scaled(samples, plan)
    scan = read.scan
    on_grid = solar_grid_for(scan.first_utc, scan.last_utc, scan.rows)
    first, stop = _search(samples, t_lo), _search(samples, t_hi)
    out = Spool(folder, ["t", "pv"], "pv_")
    rows_before = math.ceil(CONTEXT_BEFORE_S / 0.9) + 61  # steps are at least 0.9 s (1 s less jitter)
    rows_after = math.ceil(CONTEXT_AFTER_S / 0.9) + 1
    with progress.phase("convert", stop - first, "sample") as bar:
        for a in range(first, stop, CONVERT_ROWS):
            b = min(stop, a + CONVERT_ROWS)
            w0 = max(0, a - rows_before)
            got = samples.read(w0, b + rows_after)
            t = got["t"]
            core_lo, core_hi = a - w0, b - w0
            start = math.floor(t[core_lo] / 60.0) * 60.0 - CONTEXT_BEFORE_S  # whole minutes of context
            c0 = int(np.searchsorted(t, start, side="left"))
            c1 = int(np.searchsorted(t, t[core_hi - 1] + CONTEXT_AFTER_S, side="right"))
            window = {k: v[c0:c1] for k, v in got.items()}
            pv = plan.convert(window["t"], window, solar_grid=on_grid)
            out.append({"t": t[core_lo:core_hi], "pv": pv[core_lo - c0 : core_hi - c0]})
            bar.update(b - a)
    return out


class _Scaled:
    """A power file's samples as PV at the simulated nameplate."""

    def __init__(self, samples: Samples, plan: PvPlan) -> None:
        self.samples, self.plan = samples, plan

    @property
    def rows(self) -> int:
        return self.samples.rows

    def read(self, lo: int, hi: int) -> dict[str, FloatArray]:
        got = self.samples.read(lo, hi)
        return {"t": got["t"], "pv": self.plan.convert(got["t"], got)}

    def close(self) -> None:
        return None
