"""The plots of a simulation: soc.png (Fig. 7), ramps.png (the grid's ramps and the worst events) and
kpis.png (Fig. 8). matplotlib's Agg canvas directly (no pyplot, no global backend switch); long series are
drawn through a min/max envelope, so a week at 2 s for three strategies plots in about half a second."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller import core
from controller.kpi import KPI_NAMES
from controller.ramps import violations as ramp_violations
from simulator.report.results import F64, IDEAL, RAMP_STRATEGIES, Results, StrategyResult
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


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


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


def _daily_violations(t: F64, x: F64, dt: float, nameplate_w: float, limit: float) -> tuple[F64, F64]:
    """(day start [s UTC], violations of `x` that day) for the paper definition."""
    hit = ramp_violations(x, dt, nameplate_w, limit)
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
) -> Path:
    """The ramps the grid sees: violations per day, then the worst PV ramp events zoomed.

    The top panel (periods of two days or more) counts per day the violations of the raw PV and of each
    result's grid exchange (paper definition). Below, one row per event (the largest PV changes over 60 s,
    `worst_ramp_events`) and one column per result: PV, PV + battery (delivered), the grid exchange
    ``load - pv - battery`` with its violating samples marked, and the grid exchange the command aimed at
    (``load - pv - command``: the limiter's envelope while it holds a ramp).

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
        days, raw = _daily_violations(t_all, pv_all, dt, nameplate_w, limit_pct_per_min)
        width = 0.8 / (len(names) + 1)
        x = np.arange(days.size, dtype=np.float64)
        ax.bar(x - 0.4 + width / 2, raw, width, color="tab:orange", label="raw PV")
        for i, name in enumerate(names):
            r = results[name]
            _, grid = _daily_violations(t_all, np.asarray(r.grid_w, dtype=np.float64), dt, nameplate_w,
                                        limit_pct_per_min)  # fmt: skip
            ax.bar(x - 0.4 + (i + 1.5) * width, grid, width, label=f"grid, {strategy_label(name)}")
        step = max(1, days.size // 16)
        ax.set_xticks(x[::step], [str(d)[:10] for d in utc_datetimes(days[::step])], fontsize="small")
        ax.set_ylabel("violations / day")
        ax.set_title(f"Ramp violations per day (paper definition, {limit_pct_per_min:g} %/min of "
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
            tt = utc_datetimes(t[sel])
            pv = np.asarray(r.pv_w, dtype=np.float64)[sel]
            bat = np.asarray(r.battery_w, dtype=np.float64)[sel]
            grid = np.asarray(r.grid_w, dtype=np.float64)[sel]
            aimed = np.asarray(r.load_w, dtype=np.float64)[sel] - pv - np.asarray(r.battery_cmd_w)[sel]
            hit = ramp_violations(grid, dt, nameplate_w, limit_pct_per_min)
            ax.plot(tt, pv / 1000.0, lw=0.9, color="tab:orange", label="PV")
            ax.plot(tt, (pv + bat) / 1000.0, lw=0.9, color="tab:blue", label="PV + battery")
            ax.plot(tt, aimed / 1000.0, lw=0.9, ls="--", color="0.55", label="grid, commanded")
            ax.plot(tt, grid / 1000.0, lw=1.1, color="black", label="grid exchange")
            ax.plot(tt[hit], grid[hit] / 1000.0, ls="none", marker=".", ms=4, color="tab:red",
                    label=f"grid violation ({int(hit.sum())})")  # fmt: skip
            when = str(utc_datetimes(np.array([at]))[0])[:16]
            ax.set_title(f"{strategy_label(name)}, {when} UTC", fontsize="small")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize="x-small")
            if col == 0:
                ax.set_ylabel("power [kW]")
            ax.legend(loc="best", fontsize="xx-small")
        row += 1
    return save_figure(fig, path)


def plot_kpis(results: Results, path: str | Path) -> Path:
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

    Returns
    -------
    dict of str to Path
        ``"soc_png"``, ``"ramps_png"``, ``"kpis_png"``.
    """
    out = Path(out_dir)
    return {
        "soc_png": plot_soc(results, out / "soc.png"),
        "ramps_png": plot_ramps(
            results, out / "ramps.png", nameplate_w=nameplate_w, limit_pct_per_min=limit_pct_per_min
        ),
        "kpis_png": plot_kpis(results, out / "kpis.png"),
    }
