"""The ramp-rate study's plots: averaged_series.png (Fig. 4(a)) and averaging_counts.png (Fig. 4(b))."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller import ramps
from simulator.ramp_study.analysis import AVERAGING_WINDOWS_S, F64, PAPER_FIG4B, busiest_day
from simulator.report.plots import downsample_minmax, new_figure, save_figure, utc_datetimes


def plot_averaged_series(
    t_utc: npt.ArrayLike,
    pv_w: npt.ArrayLike,
    dt_s: float,
    path: str | Path,
    *,
    nameplate_w: float,
    limit_pct_per_min: float,
    windows_s: Sequence[float] = AVERAGING_WINDOWS_S,
    span_utc: tuple[float, float] | None = None,
) -> Path:
    """The raw PV and its moving averages over one day (paper Fig. 4(a)).

    Parameters
    ----------
    t_utc : array_like
        Time [s UTC] of each sample.
    pv_w : array_like
        PV AC power [W].
    dt_s : float
        Step [s].
    path : str or Path
        PNG file to write.
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit [%/min of ``P_N``]; picks the day drawn.
    windows_s : sequence of float
        Averaging windows [s]; those that are not whole multiples of ``dt_s`` are left out.
    span_utc : (float, float), optional
        ``[start, end)`` [s UTC] to draw; default the UTC day with the most raw violations.

    Returns
    -------
    Path
        The file written.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    pv = np.asarray(pv_w, dtype=np.float64)
    if span_utc is None:
        span_utc = busiest_day(t, ramps.violations(pv, dt_s, nameplate_w, limit_pct_per_min, "paper"))
    keep = (t >= span_utc[0]) & (t < span_utc[1])
    fig = new_figure(11, 4.5)
    ax = fig.add_subplot()
    series: list[tuple[str, F64]] = [(f"{dt_s:g} s (raw)", pv)]
    for w in windows_s:
        try:
            n = ramps.window_samples(float(w), dt_s)
        except ValueError:
            continue
        series.append((f"{w:g} s", ramps.moving_average(pv, n)))
    for label, y in series:
        tx, yy = downsample_minmax(t[keep], y[keep], 8000)
        ax.plot(utc_datetimes(tx), yy / 1000.0, lw=0.8, label=label)
    ax.set_ylabel("PV power [kW]")
    ax.set_xlabel("time (UTC)")
    ax.set_title("PV power and its moving averages")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", title="averaging window")
    return save_figure(fig, path)


def plot_averaging_counts(
    counts: Sequence[dict[str, Any]], path: str | Path, limit_pct_per_min: float
) -> Path:
    """Bar chart of the violating ramps per averaging window, beside the paper's Fig. 4(b).

    Parameters
    ----------
    counts : sequence of dict
        Result of `averaging_counts`.
    path : str or Path
        PNG file to write.
    limit_pct_per_min : float
        The limit used [%/min], for the title.

    Returns
    -------
    Path
        The file written.
    """
    rows = [c for c in counts if c.get("violations") is not None]
    labels = [f"{c['window_s']:g} s" for c in rows]
    ours = np.array([float(c["violations"]) for c in rows])
    paper = np.array([float(PAPER_FIG4B.get(float(c["window_s"]), np.nan)) for c in rows])
    x = np.arange(len(rows), dtype=np.float64)
    fig = new_figure(8, 4)
    ax = fig.add_subplot()
    bars = ax.bar(x - 0.2, ours, 0.4, label="this series")
    ax.bar_label(bars, fmt="%d", fontsize="small")
    if np.any(np.isfinite(paper)):
        ax.bar(x + 0.2, np.nan_to_num(paper), 0.4, fill=False, hatch="//", label="paper, 1-7 Jan 2018")
    ax.set_xticks(x, labels)
    ax.set_xlabel("averaging window")
    ax.set_ylabel("violating ramps [samples]")
    ax.set_title(f"Ramps >= {limit_pct_per_min:g} %/min (paper definition) per averaging window")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return save_figure(fig, path)
