"""The simulation of `vrfb-ems simulate`, streamed: periods of any length in bounded memory.

The profiles come from `open_profiles` a chunk of steps at a time; every run (strategy and ramp method)
advances over each chunk (`StrategyRun`), and what a report needs is gathered from the chunk before it
is dropped: the energy of each flow (`EnergyAccumulator`), the ramp counts (`RampCounter`), both per
local hour too, the SOC range, the nights charged, the steps around the worst PV ramps; the time series
goes to its file as a row group (`simulator.report.timeseries`, on a writer thread). The KPIs are those of
`simulator.runs.evaluate` on the whole arrays: the same counts, the same energies to rounding
(tests/test_streaming.py). What stays in memory grows with the hours of the period, a few hundred bytes
an hour, not with its steps.

Short periods (up to `DETAIL_DAYS`) keep their steps for the step-by-step plots (soc.png, ramps.png);
longer ones are drawn from the daily aggregates (`simulator.report.daily`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import math
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from config import Config, Strategy
from controller import core, kpi, ramps, timeutil
from controller.pvforecast import ForecastSpec
from controller.tariff import CostAccumulator, TariffCalendar
from controller.tariff.calendar import UNPRICED
from controller.timeutil import EPOCH, local_days
from simulator.engine import CloudyDays, Response, RunResult, StepOutputs, StrategyRun
from simulator.planning import OfflinePlanner, Truth
from simulator.profiles.oracle import OracleAccumulator
from simulator.profiles.source import ProfileSource
from simulator.progress import QUIET, Progress
from simulator.report import daily
from simulator.report.cost import add_stored_value
from simulator.report.timeseries import TIMESERIES_COLUMNS, TimeseriesFile, WriterThread, resampled
from simulator.runs import loop_of

F64 = npt.NDArray[np.float64]

CHUNK_STEPS = 131_072
"""Steps simulated, counted and written at a time (about three days at 2 s; one Parquet row group)."""
PV_PASS_CHUNKS = 4
"""The PV-only pass reads this many chunks at a time (fewer calls into pvlib for the clear sky)."""
LOAD_HISTORY_DAYS = 14.0
"""scm-rr-plan: the days of load before the run its load forecast starts from, where the load has them."""
DETAIL_DAYS = 10.0
"""Periods up to this long keep their steps for the step-by-step plots."""
EVENT_HALF_WIDTH_S = 900.0
"""The zoomed windows around the worst PV ramps: a quarter of an hour either side."""


@dataclass(frozen=True)
class Outputs:
    """What a streamed simulation writes besides kpis.json.

    timeseries : "parquet", "csv" or "none"
    columns : the time-series columns kept (t_utc always)
    every_s : a resampled view instead of every step: one row per `every_s` seconds (a multiple of the
        control period); None = every step
    plots : whether to draw the plots, in `plot_formats` ("png", "pdf", "svg")
    """

    timeseries: str = "parquet"
    columns: Sequence[str] = TIMESERIES_COLUMNS
    every_s: float | None = None
    plots: bool = True
    plot_formats: Sequence[str] = ("png",)


@dataclass
class StreamedRun:
    """One run's report entry: what `simulator.report` needs of a result for kpis.json and the table."""

    name: str
    strategy: Strategy
    kpis: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    engine_s: float = 0.0


def every_steps(every_s: float | None, period_s: float) -> int:
    """The steps of one row of the resampled view; ValueError unless a whole number of periods."""
    if every_s is None:
        return 1
    ratio = every_s / period_s
    if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
        raise ValueError(
            f"--timeseries-every: {every_s:g} s is not a whole number of control periods ({period_s:g} s)"
        )
    return round(ratio)


def pv_pass(
    source: ProfileSource,
    config: Config,
    *,
    oracle: bool,
    events: bool,
    progress: Progress = QUIET,
    chunk_steps: int = CHUNK_STEPS,
    background: bool = True,
    truth: list[Truth] | None = None,
) -> tuple[OracleAccumulator | None, daily.EventFinder | None]:
    """One pass over the PV alone, before the simulation, for what needs the whole period's PV first:
    the oracle's day-ahead forecast, and the worst PV ramp events (their windows are kept as the
    simulation passes them). The oracle's clear-sky side runs on a thread of its own meanwhile
    (`background`), or after the pass."""
    acc = OracleAccumulator(config.site, source.period_s, source.first_utc, source.steps) if oracle else None
    finder = daily.EventFinder(source.period_s) if events else None
    if acc is None and finder is None and truth is None:
        return None, None
    # the oracle's clear sky depends on the grid alone: computed on a thread while the PV is read
    pool, stop = ThreadPoolExecutor(1, thread_name_prefix="clear-sky"), threading.Event()
    try:
        clear_sky = pool.submit(acc.clear_sky, stop) if acc is not None and background else None
        with progress.phase("scan PV", source.steps) as bar:
            for first, p in source.chunks(chunk_steps, load=truth is not None):
                if truth is not None:  # the planner's oracle: quarter-hour means of the PV and the load
                    truth.append(Truth.of(p.t_utc, p.pv_w, p.load_w))
                if acc is not None:
                    acc.add(first, p.pv_w)
                if finder is not None:
                    finder.add(p.t_utc, p.pv_w)
                bar.update(len(p.t_utc))
        if clear_sky is not None:
            clear_sky.result()
    except BaseException:  # a reading error, Ctrl-C: the clear sky stops at its next block
        stop.set()
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    return acc, finder


def oracle_forecast(acc: OracleAccumulator) -> CloudyDays:
    """The oracle's forecast (as `simulator.runs.load_forecast` gives it for the whole profiles)."""
    days = acc.days()
    return CloudyDays(
        source="oracle (clear-sky index of the day's own PV)",
        cloudy={d: o.cloudy for d, o in days.items()},
        detail={d.isoformat(): round(o.clear_sky_index, 3) for d, o in days.items()},
    )


class _Run:
    """One run's state while the chunks go by."""

    def __init__(
        self,
        name: str,
        strategy: Strategy,
        config: Config,
        forecast: CloudyDays,
        source: ProfileSource,
        response: Response | None,
        definition: str,
        keep_steps: bool,
        hour_of_day: int,
        planner: OfflinePlanner | None = None,
    ) -> None:
        self.hour_of_day = hour_of_day  # the local hour of the day of the period's first step
        self.name, self.strategy, self.config = name, strategy, config
        dt_s = source.period_s
        self.run = StrategyRun(config, strategy, forecast, source.first_utc, source.last_utc, dt_s,
                               response=response, planner=planner)  # fmt: skip
        self.energy = kpi.EnergyAccumulator(dt_s)
        self.curtailed = kpi.CurtailedEnergy(dt_s) if self.run.curtail else None
        self.ramps = ramps.RampCounter(
            dt_s, config.site.pv.nameplate_w, config.setpoints.ramp_limit_pct_per_min,
            definition=definition, standby_w=config.battery.standby_w,
            loop=loop_of(config, self.run.response),
        )  # fmt: skip
        self.soc = daily.SocRange()
        self.cost = (
            None if config.tariff is None else CostAccumulator(TariffCalendar(config.tariff, source.tz))
        )
        self.nights: set[int] = set()
        self.day_cost = np.zeros(0)  # the energy cost of each local day of the period [EUR] (a tariff)
        self.parts: list[StepOutputs] | None = [] if keep_steps else None

    def add(self, pv: F64, load: F64, t: F64, bucket: npt.NDArray[np.int64], tz: str) -> StepOutputs:
        """The next chunk; `bucket`: each step's local hour of the period (the first hour's is 0)."""
        out = self.run.advance(t, pv, load)
        delivered = out.delivered_pv(pv)  # the profile's PV, less what a PV inverter held back
        grid = load - delivered - out.battery_w
        # the energies per local day (a day needs no more for its plots: a decade is 3,653 rows)
        self.energy.add(delivered, load, out.battery_w, bucket=(bucket + self.hour_of_day) // 24)
        if self.curtailed is not None:
            self.curtailed.add(pv, delivered)
        model, soc = self.run.model, out.soc

        def available(at: npt.NDArray[np.intp]) -> tuple[F64, F64]:
            return model.available_power_series(soc[at])

        self.ramps.add(
            pv, grid_w=grid, battery_w=out.battery_w, load_w=load, available=available,
            ramp_controlled=(out.flags & core.FLAG_RAMP_CONTROLLED) != 0, bucket=bucket,
            battery_cmd_w=out.battery_cmd_w, soc=out.soc,
        )  # fmt: skip
        self.soc.add(out.soc, bucket)
        if self.cost is not None:  # the metered grid series, and the same load and PV with no battery
            cal = self.cost.calendar
            codes = cal.lookup(t)
            self.cost.add(t, grid, self.run.dt_s, no_battery_w=load - pv, codes=codes)
            kwh = np.where(np.isfinite(grid), grid, 0.0) * self.run.dt_s / 3.6e6
            priced = codes != UNPRICED
            eur = np.where(priced, np.maximum(kwh, 0.0) * cal.import_price[codes]
                           - np.maximum(-kwh, 0.0) * cal.export_price[codes], 0.0)  # fmt: skip
            day = (bucket + self.hour_of_day) // 24
            per_day = np.bincount(day, weights=eur)
            if per_day.size > self.day_cost.size:
                self.day_cost = np.concatenate([self.day_cost, np.zeros(per_day.size - self.day_cost.size)])
            self.day_cost[: per_day.size] += per_day
        charging = out.mode == core.MODE_NIGHT_CHARGE  # the paper's rule (as `simulator.runs.evaluate`)
        if charging.any():
            self.nights.update(int(d) for d in np.unique(local_days(t[charging], tz)))
        if self.parts is not None:
            self.parts.append(out)
        return out

    def result(self, source: ProfileSource, forecast: CloudyDays) -> StreamedRun:
        k = kpi.kpis(self.energy.flows(self.run.stored_energy_delta_wh), self.ramps.counts())
        if self.curtailed is not None:
            k.update(self.curtailed.kpis())
        meta = self.run.meta(self.config, source.pv_source, source.load_source, forecast.source)
        k["meta"] = dict(meta)
        nights = sorted(self.nights)
        k["meta"]["nights_charged"] = [(EPOCH + dt.timedelta(days=d)).isoformat() for d in nights]
        k["meta"]["soc_end"] = round(self.run.soc, 5)
        if self.cost is not None:
            k["cost"] = self.cost.result()
            add_stored_value(k["cost"], self.run.stored_energy_delta_wh)
        meta["forecast_detail"] = {str(key): v for key, v in forecast.detail.items()}
        return StreamedRun(self.name, self.strategy, k, meta, self.run.engine_s)


@dataclass
class Streamed:
    """What `simulate_streaming` gives: the runs' report entries, the files written, the figures."""

    runs: dict[str, StreamedRun]
    files: dict[str, Path]
    steps: int
    period_s: float
    engine_s: float
    simulate_s: float
    days: dict[str, daily.Daily] = field(default_factory=dict)


def simulate_streaming(
    source: ProfileSource,
    runs: Mapping[str, tuple[Strategy, Config]],
    forecast: CloudyDays | None,
    out_dir: str | Path | None,
    *,
    config: Config,
    response: Response | None = None,
    definition: str = ramps.DEFAULT_DEFINITION,
    outputs: Outputs | None = None,
    progress: Progress = QUIET,
    chunk_steps: int = CHUNK_STEPS,
    threads: int | None = None,
    plan_forecast: ForecastSpec | None = None,
) -> Streamed:
    """Simulate every run over the source, a chunk at a time, and write its outputs into `out_dir`.

    Parameters
    ----------
    source : ProfileSource
        The profiles (`open_profiles`).
    runs : mapping of str to (Strategy, Config)
        Result name -> what runs (`simulator.runs.cases`).
    forecast : CloudyDays or None
        The nights' forecasts; None: the oracle's, from a pass over the PV first.
    out_dir : path or None
        Where the time series, daily.csv and the plots go (kpis.json is the caller's); None writes nothing.
    config : Config
        The study's configuration (the site and the ramp limit of the plots).
    outputs : Outputs
        What to write (default: Parquet time series of every column and step, PNG plots).
    threads : int, optional
        Threads the simulation may use (default: the CPU count): the runs advanced side by side over a
        chunk (at most one a run) and, when above 1, two helper threads beside the PV pass (the
        oracle's clear sky, the process's first loads). 1 does everything in turn, for callers that run
        several simulations side by side already (`vrfb-ems sweep`).
    plan_forecast : ForecastSpec, optional
        The forecast of the scm-rr-plan runs (`simulator.planning`; default ``ipma-class``).
    """
    outputs = Outputs() if outputs is None else outputs
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    dt_s, tz = source.period_s, source.tz
    every = every_steps(outputs.every_s, dt_s)
    chunk = max(every, chunk_steps // every * every)  # the resampled rows never straddle two chunks
    keep_steps = source.steps * dt_s <= DETAIL_DAYS * 86400.0
    plots = outputs.plots and out is not None
    threads = (os.cpu_count() or 1) if threads is None else max(1, threads)
    # what every run needs once per process, loaded on a thread while the PV is scanned (under a second:
    # on an error it is left to finish on its own, not waited for)
    prepare = ThreadPoolExecutor(1, thread_name_prefix="prepare")
    try:
        ready = prepare.submit(_prepare, source, runs, response, plots) if threads > 1 else None
        spec = ForecastSpec("ipma-class") if plan_forecast is None else plan_forecast
        planned = any(s == Strategy.SCM_RR_PLAN for s, _ in runs.values())
        truths: list[Truth] | None = [] if planned and spec.provider in ("oracle", "noisy-oracle") else None
        acc, finder = pv_pass(source, config, oracle=forecast is None, events=plots and not keep_steps,
                              progress=progress, chunk_steps=PV_PASS_CHUNKS * chunk,
                              background=threads > 1, truth=truths)  # fmt: skip
        if ready is not None:
            ready.result()
    finally:
        prepare.shutdown(wait=False, cancel_futures=True)
    if forecast is None:
        assert acc is not None
        forecast = oracle_forecast(acc)
    clock = daily.HourClock(source.first_utc, source.last_utc, tz)
    first_hour = int(clock.hours(np.array([source.first_utc]))[0])
    last_hour = int(clock.hours(np.array([source.last_utc]))[0])
    truth = None if not truths else Truth(*(np.concatenate([getattr(x, k) for x in truths])
                                            for k in ("t_utc", "pv_w", "load_w")))  # fmt: skip

    def planner(strategy: Strategy, c: Config) -> OfflinePlanner | None:
        cloudy = dict(forecast.cloudy) if forecast is not None else {}
        if strategy != Strategy.SCM_RR_PLAN:
            return None
        return OfflinePlanner(c, spec, cloudy, truth, load_before=source.load_before(LOAD_HISTORY_DAYS),
                              run_end_utc=source.end_utc)  # fmt: skip

    state = {name: _Run(name, s, c, forecast, source, response, definition, keep_steps, first_hour % 24,
                        planner(s, c))
             for name, (s, c) in runs.items()}  # fmt: skip
    files: dict[str, Path] = {}
    ts: dict[str, TimeseriesFile] = {}
    if out is not None and outputs.timeseries != "none":
        for name in state:
            ts[name] = TimeseriesFile(out / f"timeseries-{name}.{outputs.timeseries}", outputs.timeseries,
                                      outputs.columns)  # fmt: skip
            files[f"timeseries_{name}"] = ts[name].path
    windows = daily.WindowCollector(finder.events() if finder is not None else [], EVENT_HALF_WIDTH_S)
    t0 = time.perf_counter()
    rows_total = -(-source.steps // every) * len(ts)
    with progress.phase("simulate", source.steps * len(state)) as sim_bar, \
            progress.phase("write", rows_total or None, "row", position=1) as write_bar:  # fmt: skip
        writer = WriterThread(on_written=write_bar.update) if ts else None
        side_by_side = min(len(state), threads)
        pool = ThreadPoolExecutor(side_by_side, thread_name_prefix="run") if side_by_side > 1 else None
        finished = False
        try:
            for _, p in source.chunks(chunk):
                t, pv, load = p.t_utc, p.pv_w, p.load_w
                bucket = clock.hours(t) - first_hour
                # the runs of a chunk side by side: the compiled loops release the interpreter
                step = functools.partial(_advance, t=t, pv=pv, load=load, bucket=bucket, tz=tz, every=every)
                runs_files = ([state[name] for name in state], [ts.get(name) for name in state])
                done = pool.map(step, *runs_files) if pool is not None else map(step, *runs_files)
                for name, (columns, table) in zip(state, done, strict=True):
                    if windows.events:
                        windows.add(name, columns)
                    if writer is not None:
                        writer.put(ts[name], table)
                    sim_bar.update(len(t))
            finished = True
        finally:
            try:
                if pool is not None:
                    pool.shutdown()
                if writer is not None:
                    writer.close()
                for file in ts.values():
                    file.close()
            finally:
                if not finished:  # an error or Ctrl-C: what was written is kept, named for what it is
                    _mark_partial(ts.values())
    simulate_s = time.perf_counter() - t0
    results = {name: r.result(source, forecast) for name, r in state.items()}
    hours = last_hour - first_hour + 1
    days = {
        name: daily.daily(first_hour, r.energy.bucket_energies_wh(), r.ramps.bucket_counts(), r.soc, hours)
        for name, r in state.items()
    }
    if out is not None and not keep_steps:
        files["daily_csv"] = daily.write_daily_csv(days, out / "daily.csv")
    if out is not None and any(r.cost is not None for r in state.values()):
        first_day = dt.datetime.fromtimestamp(source.first_utc, dt.UTC).astimezone(timeutil.zone(tz)).date()
        files.update(_cost_per_day(state, first_day, out, plots, outputs.plot_formats))
    if plots:
        assert out is not None
        drawn = _plots(state, results, days, windows, source, config, definition, outputs, out, progress)
        files.update(drawn)
    return Streamed(
        runs=results, files=files, steps=source.steps, period_s=dt_s,
        engine_s=sum(r.engine_s for r in results.values()), simulate_s=simulate_s, days=days,
    )  # fmt: skip


def _cost_per_day(
    state: Mapping[str, _Run], first_day: dt.date, out: Path, plots: bool, formats: Sequence[str]
) -> dict[str, Path]:
    """cost_per_day.csv (a row per local day, a column per run [EUR]) and, with plots, its bar chart."""
    runs = {name: r.day_cost.tolist() for name, r in state.items() if r.cost is not None}
    n = max(len(c) for c in runs.values())
    days = [first_day + dt.timedelta(days=i) for i in range(n)]
    path = out / "cost_per_day.csv"
    with path.open("w", encoding="utf-8", newline="") as f:
        f.write(",".join(["date", *(f"{name}_eur" for name in runs)]) + "\n")
        for i, day in enumerate(days):
            cells = [f"{c[i]:.4f}" if i < len(c) else "" for c in runs.values()]
            f.write(",".join([day.isoformat(), *cells]) + "\n")
    files = {"cost_per_day_csv": path}
    if plots:
        from simulator.report.cost import cost_per_day_plot

        for fmt in formats:
            files[f"cost_per_day_{fmt}"] = cost_per_day_plot(days, runs, out / f"cost_per_day.{fmt}")
    return files


def _mark_partial(files: Iterable[TimeseriesFile]) -> None:
    """Rename the time series of an interrupted simulation ``<name>.partial``: valid files that hold only
    the steps before the interruption, which a complete file's name would hide."""
    for file in files:
        with contextlib.suppress(OSError):
            file.path.replace(file.path.with_name(file.path.name + ".partial"))


def _prepare(
    source: ProfileSource, runs: Mapping[str, tuple[Strategy, Config]], response: Response | None, plots: bool
) -> None:
    """The one-off costs of a process, paid while the PV is scanned: a run of each configuration is
    built and dropped (the battery model's tables, the span's UTC offsets, the compiled loop's load
    from numba's cache stay for the real runs), and the plotting library is imported when plots are
    drawn."""
    nothing = CloudyDays(source="", cloudy={}, detail={})
    span = (source.first_utc, source.last_utc, source.period_s)
    for strategy, c in runs.values():
        StrategyRun(c, strategy, nothing, *span, response=response)
    if plots:
        import simulator.report.plots  # noqa: F401


def _advance(
    r: _Run,
    file: TimeseriesFile | None,
    *,
    t: F64,
    pv: F64,
    load: F64,
    bucket: npt.NDArray[np.int64],
    tz: str,
    every: int,
) -> tuple[dict[str, npt.NDArray[Any]], Any]:
    """One run over a chunk: its steps, what is counted of them, and the table of its file."""
    o = r.add(pv, load, t, bucket, tz)
    columns = _columns(t, pv, load, o)
    if file is None:
        return columns, None
    chosen = {c: columns[c] for c in file.columns}
    return columns, file.table(chosen if every == 1 else resampled(chosen, every))


def _columns(t: F64, pv: F64, load: F64, o: StepOutputs) -> dict[str, npt.NDArray[Any]]:
    pv = o.delivered_pv(pv)
    return {
        "t_utc": t, "pv_w": pv, "load_w": load, "grid_w": load - pv - o.battery_w,
        "battery_cmd_w": o.battery_cmd_w, "battery_w": o.battery_w, "soc": o.soc, "mode": o.mode,
        "ramp_violation": (o.flags & core.FLAG_RAMP_VIOLATION) != 0,
        "ramp_controlled": (o.flags & core.FLAG_RAMP_CONTROLLED) != 0,
    }  # fmt: skip


def _plots(
    state: Mapping[str, _Run],
    results: Mapping[str, StreamedRun],
    days: Mapping[str, daily.Daily],
    windows: daily.WindowCollector,
    source: ProfileSource,
    config: Config,
    definition: str,
    outputs: Outputs,
    out: Path,
    progress: Progress,
) -> dict[str, Path]:
    from simulator.report import plots

    nameplate = config.site.pv.nameplate_w
    limit = config.setpoints.ramp_limit_pct_per_min
    formats = list(outputs.plot_formats)
    long = any(r.parts is None for r in state.values())
    with progress.phase("plot", (5 if long else 3) * len(formats), "plot") as bar:
        if long:
            return plots.write_daily_plots(
                days, {name: windows.windows(name) for name in state}, results, out, dt=source.period_s,
                nameplate_w=nameplate, limit_pct_per_min=limit, definition=definition, formats=formats,
                progress=bar.update,
            )  # fmt: skip
        steps = {name: _whole(r, source, results[name]) for name, r in state.items()}
        files = plots.write_plots(steps, out, nameplate_w=nameplate, limit_pct_per_min=limit, formats=formats,
                                  definition=definition)  # fmt: skip
        bar.update(3 * len(formats))
        return files


def _whole(r: _Run, source: ProfileSource, entry: StreamedRun) -> RunResult:
    """A short run's steps as one `RunResult` (for the step-by-step plots)."""
    assert r.parts is not None
    p = source.whole()
    cat = {k: np.concatenate([getattr(o, k) for o in r.parts]) if r.parts else np.zeros(0)
           for k in ("battery_cmd_w", "battery_w", "soc", "mode", "flags")}  # fmt: skip
    pv = np.concatenate([o.pv_w for o in r.parts if o.pv_w is not None]) if r.run.curtail else p.pv_w
    return RunResult(
        strategy=r.strategy, t_utc=p.t_utc, pv_w=pv, load_w=p.load_w, battery_cmd_w=cat["battery_cmd_w"],
        battery_w=cat["battery_w"], soc=cat["soc"], mode=cat["mode"].astype(np.int8),
        flags=cat["flags"].astype(np.int8), soc_end=float(r.run.soc),
        stored_energy_delta_wh=r.run.stored_energy_delta_wh, kpis=entry.kpis, meta=entry.meta,
        pv_available_w=p.pv_w if r.run.curtail else None,
    )  # fmt: skip
