"""The plots of a simulation: soc.png (Fig. 7), ramps.png (the grid's ramps and the worst events) and
kpis.png (Fig. 8). matplotlib's Agg canvas directly (no pyplot, no global backend switch); long series are
drawn through a min/max envelope, so a week at 2 s for three strategies plots in about half a second."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller import core
from controller.kpi import FLOW_NAMES, KPI_NAMES
from controller.ramps import DEFAULT_DEFINITION, DEFAULT_WINDOW_S, GRID_VIOLATIONS, ORIGINAL, effective_window
from controller.ramps import violations as ramp_violations
from simulator.report.daily import Daily, EventWindow
from simulator.report.results import F64, IDEAL, RAMP_STRATEGIES, KpiResults, Results, StrategyResult
from simulator.report.table import strategy_label, strategy_of

_PLOT_POINTS = 4000  # points per drawn line after the min/max envelope


def downsample_minmax(x: npt.ArrayLike, y: npt.ArrayLike, max_points: int = _PLOT_POINTS) -> tuple[F64, F64]:
    """Reduce a series for plotting, keeping each bucket's minimum and maximum in time order.

    Parameters
    ----------
    x : array_like
        Abscissa, e.g. time [s], increasing.
    y : array_like
        Values, same length; NaN buckets stay NaN (drawn as gaps).
    max_points : int
        Largest number of points returned (>= 2).

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The reduced (x, y); the input itself when it is short enough.
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    n = ya.size
    if n <= max_points:
        return xa, ya
    buckets = max(1, max_points // 2)
    size = -(-n // buckets)
    pad = buckets * size - n
    yb = np.concatenate((ya, np.full(pad, np.nan))).reshape(buckets, size)
    nan = np.isnan(yb)
    lo = np.argmin(np.where(nan, np.inf, yb), axis=1)
    hi = np.argmax(np.where(nan, -np.inf, yb), axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    base = np.arange(buckets) * size
    idx = np.stack((base + first, base + second), axis=1).ravel()
    idx = idx[idx < n]
    return xa[idx], ya[idx]


def utc_datetimes(t_utc: npt.ArrayLike) -> npt.NDArray[np.datetime64]:
    ms = np.round(np.asarray(t_utc, dtype=np.float64) * 1000.0).astype(np.int64)
    return ms.astype("datetime64[ms]")


def new_figure(
    width: float, height: float, *, layout: Literal["constrained"] | None = "constrained"
) -> Figure:
    """A figure on its own Agg canvas; `layout` None for figures that place their axes themselves
    (matplotlib's constrained layout measures every tick label: half the time of a large figure)."""
    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


PLOT_FORMATS = ("png", "pdf", "svg")


def _save_as(fig: Figure, stem: Path, formats: Sequence[str], files: dict[str, Path]) -> None:
    """Save `fig` as ``stem.<format>`` for each format; ``files["<stem>_<format>"]`` = the file."""
    for fmt in formats:
        files[f"{stem.name}_{fmt}"] = save_figure(fig, stem.with_suffix(f".{fmt}"))


def plot_soc(results: Results, path: str | Path) -> Path:
    """SOC of each strategy over the period (paper Fig. 7).

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Strategy name -> result.
    path : str or Path
        PNG file to write.

    Returns
    -------
    Path
        The file written.
    """
    fig = new_figure(11, 4)
    ax = fig.add_subplot()
    for name, r in results.items():
        t, soc = downsample_minmax(r.t_utc, 100.0 * np.asarray(r.soc, dtype=np.float64))
        ax.plot(utc_datetimes(t), soc, lw=1.0, label=strategy_label(name))
    ax.set_ylabel("SOC [%]")
    ax.set_xlabel("time (UTC)")
    ax.set_title("Battery state of charge per strategy")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return save_figure(fig, path)


def controls_ramps(name: str, result: StrategyResult) -> bool:
    """Whether a strategy does ramp-rate control (by name, or because it ever entered MODE_RAMP)."""
    return strategy_of(name) in RAMP_STRATEGIES or bool(np.any(np.asarray(result.mode) == core.MODE_RAMP))


def worst_ramp_events(
    t_utc: npt.ArrayLike, pv_w: npt.ArrayLike, count: int = 3, window_s: float = 60.0, apart_s: float = 1800.0
) -> list[float]:
    """Instants [s UTC] of the largest PV changes over `window_s`, at least `apart_s` apart, worst first."""
    t = np.asarray(t_utc, dtype=np.float64)
    pv = np.asarray(pv_w, dtype=np.float64)
    if t.size < 3:
        return []
    dt = float(np.median(np.diff(t)))
    lag = max(1, round(window_s / dt))
    if lag >= t.size:
        lag = t.size - 1
    change = np.abs(pv[lag:] - pv[:-lag])
    change = np.where(np.isfinite(change), change, 0.0)
    order = np.argsort(-change, kind="stable")  # ties: the earliest window, which ends at the change
    picked: list[float] = []
    for i in order[: 50 * count + 1000]:
        if change[i] <= 0.0:
            break
        at = float(t[i + lag])
        if all(abs(at - p) >= apart_s for p in picked):
            picked.append(at)
            if len(picked) == count:
                break
    return picked


def _violations(
    x: F64, dt: float, nameplate_w: float, limit: float, definition: str
) -> npt.NDArray[np.bool_]:
    """Where `x` violates under `definition` (its window: 60 s, in whole steps of `dt`)."""
    return ramp_violations(x, dt, nameplate_w, limit, definition, effective_window(DEFAULT_WINDOW_S, dt))


def _daily_violations(
    t: F64, x: F64, dt: float, nameplate_w: float, limit: float, definition: str
) -> tuple[F64, F64]:
    """(day start [s UTC], violations of `x` that day) under `definition`."""
    hit = _violations(x, dt, nameplate_w, limit, definition)
    day = np.floor(t / 86400.0)
    days, index = np.unique(day, return_inverse=True)
    counts = np.bincount(index, weights=hit.astype(np.float64), minlength=days.size).astype(np.float64)
    return (days * 86400.0).astype(np.float64), counts


def plot_ramps(
    results: Results,
    path: str | Path,
    span_utc: tuple[float, float] | None = None,
    *,
    nameplate_w: float | None = None,
    limit_pct_per_min: float = 10.0,
    events: int = 3,
    half_width_s: float = 600.0,
    definition: str = DEFAULT_DEFINITION,
) -> Path:
    """The ramps the grid sees: violations per day, then the worst PV ramp events zoomed.

    The top panel (periods of two days or more) counts per day the violations of the raw PV and of each
    result's grid exchange (under `definition`, like the violations marked below). Below, one row per
    event (the largest PV changes over 60 s, `worst_ramp_events`) and one column per result: PV,
    PV + battery (delivered), the grid exchange ``load - pv - battery`` with its violating samples marked,
    and the grid exchange the command aimed at (``load - pv - command``: the limiter's envelope while it
    holds a ramp).

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Result name -> result (all over the same PV).
    path : str or Path
        PNG file to write.
    span_utc : (float, float), optional
        Only look for events in ``start <= t_utc < end`` [s UTC]; default the whole period.
    nameplate_w : float, optional
        PV nameplate [W] for the limit (default: the results' ramp meta or 6740 W).
    limit_pct_per_min : float
        Ramp-rate limit [%/min of the nameplate].
    events : int
        How many events to zoom on.
    half_width_s : float
        Each zoom spans this much either side of the event [s].
    definition : str
        The violation definition counted and marked (`controller.ramps`; 60 s windows).

    Returns
    -------
    Path
        The file written.
    """
    names = list(results)
    if not names:
        raise ValueError("no results to plot")
    first = results[names[0]]
    t_all = np.asarray(first.t_utc, dtype=np.float64)
    pv_all = np.asarray(first.pv_w, dtype=np.float64)
    if nameplate_w is None:
        nameplate_w = float((first.kpis.get("ramps") or {}).get("nameplate_w") or 6740.0)
    dt = float(np.median(np.diff(t_all))) if t_all.size > 1 else 2.0
    keep = np.ones(t_all.size, dtype=np.bool_)
    if span_utc is not None:
        keep = (t_all >= span_utc[0]) & (t_all < span_utc[1])
    found = worst_ramp_events(t_all[keep], pv_all[keep], events)
    overview = t_all.size > 1 and (t_all[-1] - t_all[0]) >= 2 * 86400.0
    rows = len(found) + (1 if overview else 0)
    fig = new_figure(4.2 * max(2, len(names)) + 1.0, 3.0 * max(1, rows))
    if rows == 0:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "no PV ramp in this period", ha="center", va="center")
        ax.set_axis_off()
        return save_figure(fig, path)
    grid_spec = fig.add_gridspec(rows, len(names))
    row = 0
    if overview:
        ax = fig.add_subplot(grid_spec[0, :])
        days, raw = _daily_violations(t_all, pv_all, dt, nameplate_w, limit_pct_per_min, definition)
        width = 0.8 / (len(names) + 1)
        x = np.arange(days.size, dtype=np.float64)
        ax.bar(x - 0.4 + width / 2, raw, width, color="tab:orange", label="raw PV")
        for i, name in enumerate(names):
            r = results[name]
            _, grid = _daily_violations(t_all, np.asarray(r.grid_w, dtype=np.float64), dt, nameplate_w,
                                        limit_pct_per_min, definition)  # fmt: skip
            ax.bar(x - 0.4 + (i + 1.5) * width, grid, width, label=f"grid, {strategy_label(name)}")
        step = max(1, days.size // 16)
        ax.set_xticks(x[::step], [str(d)[:10] for d in utc_datetimes(days[::step])], fontsize="small")
        ax.set_ylabel("violations / day")
        ax.set_title(f"Ramp violations per day ({definition} definition, {limit_pct_per_min:g} %/min of "
                     f"{nameplate_w:g} W, {dt:g} s samples)")  # fmt: skip
        ax.grid(axis="y", alpha=0.3)
        ax.legend(loc="upper right", fontsize="small", ncol=min(4, len(names) + 1))
        row = 1
    for at in found:
        for col, name in enumerate(names):
            r = results[name]
            ax = fig.add_subplot(grid_spec[row, col])
            t = np.asarray(r.t_utc, dtype=np.float64)
            sel = (t >= at - half_width_s) & (t < at + half_width_s)
            window = {
                "t_utc": t[sel],
                "pv_w": np.asarray(r.pv_w, dtype=np.float64)[sel],
                "battery_w": np.asarray(r.battery_w, dtype=np.float64)[sel],
                "grid_w": np.asarray(r.grid_w, dtype=np.float64)[sel],
                "load_w": np.asarray(r.load_w, dtype=np.float64)[sel],
                "battery_cmd_w": np.asarray(r.battery_cmd_w, dtype=np.float64)[sel],
            }
            draw_event(ax, window, at, name, col == 0, dt, nameplate_w, limit_pct_per_min, definition)
        row += 1
    return save_figure(fig, path)


def draw_event(
    ax: Any,
    window: Mapping[str, npt.ArrayLike],
    at: float,
    name: str,
    first_column: bool,
    dt: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
) -> None:
    """One run's steps around a ramp event: PV, PV + battery (delivered), the grid exchange with its
    violating samples (under `definition`) marked, and the grid exchange the command aimed at
    (``load - pv - command``)."""
    tt = utc_datetimes(window["t_utc"])
    pv = np.asarray(window["pv_w"], dtype=np.float64)
    bat = np.asarray(window["battery_w"], dtype=np.float64)
    grid = np.asarray(window["grid_w"], dtype=np.float64)
    aimed = np.asarray(window["load_w"], dtype=np.float64) - pv - np.asarray(window["battery_cmd_w"])
    hit = _violations(grid, dt, nameplate_w, limit_pct_per_min, definition)
    ax.plot(tt, pv / 1000.0, lw=0.9, color="tab:orange", label="PV")
    ax.plot(tt, (pv + bat) / 1000.0, lw=0.9, color="tab:blue", label="PV + battery")
    ax.plot(tt, aimed / 1000.0, lw=0.9, ls="--", color="0.55", label="grid, commanded")
    ax.plot(tt, grid / 1000.0, lw=1.1, color="black", label="grid exchange")
    ax.plot(tt[hit], grid[hit] / 1000.0, ls="none", marker=".", ms=4, color="tab:red",
            label=f"grid violation ({int(hit.sum())})")  # fmt: skip
    when = str(utc_datetimes(np.array([at]))[0])[:16]
    # fixed ticks every ten minutes (the date locators cost more than the drawing of a panel)
    minutes = np.arange(np.datetime64(int(at - 3600.0) // 600 * 600, "s"), np.datetime64(int(at) + 3600, "s"),
                        np.timedelta64(600, "s"))  # fmt: skip
    inside = minutes[(minutes >= tt[0]) & (minutes <= tt[-1])] if len(tt) else minutes[:0]
    ax.set_xticks(inside.astype("datetime64[ms]"), [str(m)[11:16] for m in inside])
    ax.set_title(f"{strategy_label(name)}, {when} UTC", fontsize="small")
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize="x-small")
    if first_column:
        ax.set_ylabel("power [kW]")
    ax.legend(loc="best", fontsize="xx-small")


def plot_kpis(results: KpiResults, path: str | Path) -> Path:
    """KPI bars per strategy with the ideal values (paper Fig. 8).

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Strategy name -> result.
    path : str or Path
        PNG file to write.

    Returns
    -------
    Path
        The file written; a KPI that is None is left out and marked "n/a".
    """
    names = list(results)
    fig = new_figure(11, 4.5)
    ax = fig.add_subplot()
    x = np.arange(len(KPI_NAMES), dtype=np.float64)
    width = 0.8 / (len(names) + 1)
    for i, name in enumerate(names):
        values = [results[name].kpis.get(k) for k in KPI_NAMES]
        heights = np.array([np.nan if v is None else 100.0 * float(v) for v in values])
        pos = x + (i - len(names) / 2.0) * width
        ax.bar(pos, np.nan_to_num(heights), width, label=strategy_label(name))
        for p, h in zip(pos, heights, strict=True):
            if np.isnan(h):
                ax.text(p, 1.0, "n/a", rotation=90, ha="center", va="bottom", fontsize="x-small")
    ideal = np.array([IDEAL[k] for k in KPI_NAMES])
    ax.bar(
        x + (len(names) / 2.0) * width,
        ideal,
        width,
        fill=False,
        hatch="//",
        edgecolor="black",
        label="ideal (prosumer best case)",
    )
    ax.set_xticks(x, KPI_NAMES)
    ax.set_ylabel("[%]")
    ax.set_title("Energy KPIs per strategy and the ideal values")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=len(names) + 1, fontsize="small")
    return save_figure(fig, path)


def write_plots(
    results: Results,
    out_dir: str | Path,
    *,
    nameplate_w: float | None = None,
    limit_pct_per_min: float = 10.0,
    formats: Sequence[str] = ("png",),
    definition: str = DEFAULT_DEFINITION,
) -> dict[str, Path]:
    """Write soc.png (Fig. 7), ramps.png and kpis.png (Fig. 8) into ``out_dir``.

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Strategy name -> result.
    out_dir : str or Path
        Output folder (created).
    nameplate_w : float, optional
        PV nameplate [W], for the ramp limit.
    limit_pct_per_min : float
        Ramp-rate limit [%/min of the nameplate].
    formats : sequence of {"png", "pdf", "svg"}
        The files written of each plot.
    definition : str
        The violation definition of ramps.png.

    Returns
    -------
    dict of str to Path
        ``"soc_png"``, ``"ramps_png"``, ``"kpis_png"`` (and ``"soc_pdf"``, ... for other formats).
    """
    out = Path(out_dir)
    files: dict[str, Path] = {}
    for fmt in formats:
        files[f"soc_{fmt}"] = plot_soc(results, out / f"soc.{fmt}")
        files[f"ramps_{fmt}"] = plot_ramps(
            results,
            out / f"ramps.{fmt}",
            nameplate_w=nameplate_w,
            limit_pct_per_min=limit_pct_per_min,
            definition=definition,
        )
        files[f"kpis_{fmt}"] = plot_kpis(results, out / f"kpis.{fmt}")
    return files


# --- long periods: daily aggregates ---------------------------------------------------------------------


def day_ticks(first: np.datetime64, last: np.datetime64) -> tuple[npt.NDArray[np.datetime64], list[str]]:
    """Ticks for an axis of days, `first` to `last` (datetime64[D]): up to two months about ten ticks a
    whole number of days apart, up to 400 days the first of each month, up to three years the first of
    each calendar quarter, beyond that the first of each year (of every k-th year past a dozen); at most
    14 (fixed ticks: matplotlib's date locators cost more than the rest of a year's daily plot)."""
    span = int((last - first).astype(np.int64)) + 1
    if span <= 62:
        ticks = np.arange(first, last + np.timedelta64(1, "D"), -(-span // 10)).astype("datetime64[D]")
        return ticks, [str(d)[5:] for d in ticks]
    if span <= 3 * 366:
        months = np.arange(first.astype("datetime64[M]") + 1, last.astype("datetime64[M]") + 1)
        marks = months if span <= 400 else months[months.astype(np.int64) % 3 == 0]
    else:
        years = np.arange(first.astype("datetime64[Y]") + 1, last.astype("datetime64[Y]") + 1)
        marks = years[:: -(-len(years) // 12) if len(years) else 1]
    return marks.astype("datetime64[D]"), [str(m) for m in marks]


def _day_axis(ax: Any, days: npt.NDArray[np.datetime64]) -> None:
    first, last = days[0].astype("datetime64[D]"), days[-1].astype("datetime64[D]")
    ax.set_xlim(first, last + np.timedelta64(1, "D"))
    ticks, labels = day_ticks(first, last)
    ax.set_xticks(ticks, labels)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize="small")


def plot_daily_soc(days: Mapping[str, Daily], path: str | Path) -> Path:
    """Per day, the SOC range of each run (lowest to highest), for periods too long to draw every step."""
    fig = new_figure(11, 4)
    ax = fig.add_subplot()
    for name, d in days.items():
        x = d.days.astype("datetime64[D]")
        ax.fill_between(
            x, 100 * d.soc_min, 100 * d.soc_max, step="post", alpha=0.35, label=strategy_label(name)
        )
    first = next(iter(days.values()))
    _day_axis(ax, first.days)
    ax.set_ylabel("SOC [%]")
    ax.set_title("Daily SOC range per strategy (lowest to highest of the day)")
    ax.legend(loc="best", fontsize="small")
    return save_figure(fig, path)


FLOW_COLOURS = {"pv_to_load": "#f0a30a", "pv_to_battery": "#7fbf3f", "pv_to_grid": "#ffd966",
                "grid_to_load": "#7f7f7f", "grid_to_battery": "#bfbfbf", "battery_to_load": "#3f7fbf",
                "battery_to_grid": "#9fc5e8"}  # fmt: skip


def plot_daily_energy(days: Mapping[str, Daily], path: str | Path) -> Path:
    """Per day and run, the energy of each of the seven flows [kWh], stacked."""
    names = list(days)
    fig = new_figure(11, 2.6 * len(names) + 0.6)
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, names, strict=True):
        d = days[name]
        # one stepped band a flow (a bar a day and flow is thousands of patches over a year)
        x = np.append(d.days, d.days[-1] + np.timedelta64(1, "D")).astype("datetime64[D]")
        bottom = np.zeros(len(x))
        for flow in FLOW_NAMES:
            kwh = d.flow(flow) / 1000.0
            top = bottom + np.append(kwh, kwh[-1])
            ax.fill_between(x, bottom, top, step="post", color=FLOW_COLOURS[flow], linewidth=0,
                            label=flow.replace("_", " "))  # fmt: skip
            bottom = top
        _day_axis(ax, d.days)
        ax.set_ylabel("kWh / day")
        ax.set_title(f"{strategy_label(name)}: energy per flow and day", fontsize="small")
    axes[0].legend(loc="upper center", bbox_to_anchor=(0.5, 1.45), ncol=4, fontsize="x-small")
    return save_figure(fig, path)


def plot_ramp_heatmap(days: Mapping[str, Daily], path: str | Path) -> Path:
    """Ramp violations by local day and hour: the raw PV's, then the grid exchange's of each run."""
    names = list(days)
    first = days[names[0]]
    panels = [("raw PV", first.ramps_by_hour[:, :, ORIGINAL])]
    panels += [(f"grid, {strategy_label(n)}", days[n].ramps_by_hour[:, :, GRID_VIOLATIONS]) for n in names]
    top = max(1, max(int(p.max()) for _, p in panels))
    fig = new_figure(11, 1.9 * len(panels) + 0.8)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    # matplotlib's date numbers: days since its epoch, 1970-01-01 by default
    lo = float(first.days[0].astype("datetime64[D]").astype(np.int64))
    hi = float(first.days[-1].astype("datetime64[D]").astype(np.int64)) + 1.0
    image = None
    for ax, (title, counts) in zip(axes, panels, strict=True):
        image = ax.imshow(counts.T, aspect="auto", origin="lower", extent=(lo, hi, 0, 24), cmap="magma_r",
                          vmin=0, vmax=top, interpolation="nearest")  # fmt: skip
        ticks, labels = day_ticks(
            first.days[0].astype("datetime64[D]"), first.days[-1].astype("datetime64[D]")
        )
        ax.set_xticks(ticks.astype(np.int64).astype(np.float64), labels)
        ax.tick_params(labelsize="small")
        ax.set_yticks([0, 6, 12, 18, 24])
        ax.set_ylabel("hour")
        ax.set_title(f"{title}: violations per hour", fontsize="small")
    if image is not None:
        fig.colorbar(image, ax=list(axes), label="violations / hour", shrink=0.8)
    return save_figure(fig, path)


def plot_daily_ramps(
    days: Mapping[str, Daily],
    windows: Mapping[str, Sequence[EventWindow]],
    path: str | Path,
    *,
    dt: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
) -> Path:
    """Ramp violations per day (raw PV and each run's grid exchange), then the worst PV ramp events
    zoomed, one row an event and one column a run (`draw_event`)."""
    names = list(days)
    events = [w.at_utc for w in windows.get(names[0], [])]
    width, height = 4.2 * max(2, len(names)) + 1.0, 3.0 * (1 + len(events))
    fig = new_figure(width, height, layout=None)
    # margins in inches, as fractions of the figure: room for the labels, the titles and the legends
    grid_spec = fig.add_gridspec(
        1 + len(events), len(names), left=0.75 / width, right=1 - 0.2 / width, bottom=0.45 / height,
        top=1 - 0.4 / height, hspace=0.85 / 3.0, wspace=0.5 / 4.2,
    )  # fmt: skip
    ax = fig.add_subplot(grid_spec[0, :])
    first = days[names[0]]
    x = first.days.astype("datetime64[D]")
    ax.plot(x, first.count("original"), drawstyle="steps-post", color="tab:orange", label="raw PV")
    colours = ("tab:blue", "tab:green", "tab:purple", "tab:red", "tab:brown", "tab:pink")
    for i, name in enumerate(names):
        ax.plot(x, days[name].count("grid_violations"), drawstyle="steps-post", lw=1.0,
                color=colours[i % len(colours)], label=f"grid, {strategy_label(name)}")  # fmt: skip
    _day_axis(ax, first.days)
    ax.set_ylabel("violations / day")
    ax.set_title(f"Ramp violations per day ({definition} definition, {limit_pct_per_min:g} %/min of "
                 f"{nameplate_w:g} W, {dt:g} s samples)")  # fmt: skip
    ax.legend(loc="upper right", fontsize="small", ncol=min(4, len(names) + 1))
    for row, at in enumerate(events, start=1):
        for col, name in enumerate(names):
            match = [w for w in windows.get(name, []) if w.at_utc == at]
            if not match:
                continue
            w = match[0]
            columns = {"t_utc": w.t_utc, "pv_w": w.pv_w, "battery_w": w.battery_w, "grid_w": w.grid_w,
                       "load_w": w.load_w, "battery_cmd_w": w.battery_cmd_w}  # fmt: skip
            draw_event(fig.add_subplot(grid_spec[row, col]), columns, at, name, col == 0, dt, nameplate_w,
                       limit_pct_per_min, definition)  # fmt: skip
    return save_figure(fig, path)


def write_daily_plots(
    days: Mapping[str, Daily],
    windows: Mapping[str, Sequence[EventWindow]],
    results: KpiResults,
    out_dir: str | Path,
    *,
    dt: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
    formats: Sequence[str] = ("png",),
    progress: Any = None,
) -> dict[str, Path]:
    """The plots of a long period: soc (daily SOC range), energy (daily flows), ramps (daily violations
    and the worst events zoomed), ramps_heatmap (violations by day and hour), kpis (Fig. 8)."""
    out = Path(out_dir)
    files: dict[str, Path] = {}
    for fmt in formats:
        files[f"soc_{fmt}"] = plot_daily_soc(days, out / f"soc.{fmt}")
        files[f"energy_{fmt}"] = plot_daily_energy(days, out / f"energy.{fmt}")
        files[f"ramps_{fmt}"] = plot_daily_ramps(
            days, windows, out / f"ramps.{fmt}", dt=dt, nameplate_w=nameplate_w,
            limit_pct_per_min=limit_pct_per_min, definition=definition,
        )  # fmt: skip
        files[f"ramps_heatmap_{fmt}"] = plot_ramp_heatmap(days, out / f"ramps_heatmap.{fmt}")
        files[f"kpis_{fmt}"] = plot_kpis(results, out / f"kpis.{fmt}")
        if progress is not None:
            progress(5)
    return files
