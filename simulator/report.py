"""Reporting of a simulation: the KPI table (paper Table 4), kpis.json and the PNG plots (Fig. 7, 8).

The results of a simulation are a mapping strategy name ("scm", "scm-rr", "scm-rr-wf") -> an object with
the attributes of `StrategyResult` (``simulator.engine.RunResult`` is one). Plots use matplotlib's Agg
canvas directly (no pyplot, no global backend switch) and draw long series through a min/max envelope, so
a week at 2 s for three strategies plots in about half a second.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller import core
from controller.kpi import KPI_NAMES
from controller.ramps import violations as ramp_violations

F64 = npt.NDArray[np.float64]

STRATEGY_LABELS = {"scm": "SCM", "scm-rr": "SCM+RR", "scm-rr-wf": "SCM+RR+WF"}
RAMP_STRATEGIES = frozenset({"scm-rr", "scm-rr-wf"})
RAMP_METHOD_NAMES = ("limiter", "paper")

# Foles et al., Table 4 (simulated week 1-7 January 2018) [%]
PAPER_TABLE4: dict[str, dict[str, float]] = {
    "scm": {"SCR": 58.6, "SSR": 21.8, "GRF": 57.9, "BCR": 38.7, "EG": 98.8,
            "FGU": 57.2, "TGU": 0.71, "FBU": 13.2, "TBU": 20.9, "CRR": 0.0},
    "scm-rr": {"SCR": 58.7, "SSR": 22.9, "GRF": 63.3, "BCR": 37.4, "EG": 95.2,
               "FGU": 60.2, "TGU": 3.06, "FBU": 10.8, "TBU": 18.1, "CRR": 85.9},
    "scm-rr-wf": {"SCR": 59.2, "SSR": 21.8, "GRF": 60.8, "BCR": 40.9, "EG": 94.9,
                  "FGU": 57.7, "TGU": 3.09, "FBU": 22.2, "TBU": 32.0, "CRR": 100.0},
}  # fmt: skip
# The paper's "ideal best value" column of Table 4 (drawn in Fig. 8) [%]
IDEAL: dict[str, float] = {"SCR": 100.0, "SSR": 100.0, "GRF": 100.0, "BCR": 50.0, "EG": 100.0,
                           "FGU": 0.0, "TGU": 0.0, "FBU": 100.0, "TBU": 0.0, "CRR": 100.0}  # fmt: skip

_ENERGY_ROWS = ("E_load", "E_pv", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery")
_PLOT_POINTS = 4000  # points per drawn line after the min/max envelope


class StrategyResult(Protocol):
    """What the report needs of one strategy's simulation (one row per control step)."""

    @property
    def t_utc(self) -> F64: ...  # [s since 1970-01-01 UTC]
    @property
    def pv_w(self) -> F64: ...  # [W]
    @property
    def load_w(self) -> F64: ...  # [W]
    @property
    def grid_w(self) -> F64: ...  # [W], + = import
    @property
    def battery_cmd_w(self) -> F64: ...  # [W], + = discharge
    @property
    def battery_w(self) -> F64: ...  # delivered [W], + = discharge
    @property
    def soc(self) -> F64: ...  # [0..1]
    @property
    def mode(self) -> npt.NDArray[np.int8]: ...  # controller.core.MODE_*
    @property
    def ramp_violation(self) -> npt.NDArray[np.bool_]: ...
    @property
    def ramp_controlled(self) -> npt.NDArray[np.bool_]: ...
    @property
    def kpis(self) -> Mapping[str, Any]: ...  # controller.kpi.compute_kpis
    @property
    def meta(self) -> Mapping[str, Any]: ...  # period, profile and weather sources, ramp definition


Results = Mapping[str, StrategyResult]


# --- terminal table ---------------------------------------------------------------------------------------


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100.0 * float(x):.2f}"


def strategy_of(name: str) -> str:
    """The strategy of a result name: "scm-rr-limiter" -> "scm-rr" (several ramp methods side by side)."""
    for method in RAMP_METHOD_NAMES:
        if name.endswith("-" + method):
            return name.removesuffix("-" + method)
    return name


def _label(name: str) -> str:
    base = strategy_of(name)
    label = STRATEGY_LABELS.get(base, base)
    return label if base == name else f"{label} {name.removeprefix(base + '-')}"


# The rows of the ramp block of the table: (kpis["ramps"] key, label).
RAMP_ROWS = (
    ("original", "raw PV"),
    ("grid_violations", "grid exchange"),
    ("output_violations", "PV + battery"),
    ("controlled", "raw, not at grid"),
    ("infeasible", "raw, beyond power"),
    ("commanded", "raw, commanded"),
)


def format_kpi_table(results: Results) -> str:
    """The KPIs as a text table like the paper's Table 4.

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Result name -> result.

    Returns
    -------
    str
        Rows = KPIs [%], energy totals [kWh] and the ramp violations; for each result a column of ours and
        one of the paper's value (its simulated week, for reference), then the paper's ideal. The paper's
        CRR is a count of what its controller commanded: its column stands beside our CRR_commanded, not
        beside CRR, which counts what the grid saw.
    """
    names = list(results)
    head = ["KPI [%]"]
    for name in names:
        head += [_label(name), "paper"]
    head.append("ideal")
    rows: list[list[str]] = [head]
    for kpi in (*KPI_NAMES, "CRR_commanded"):
        row = [kpi]
        for name in names:
            paper_key = {"CRR": None, "CRR_commanded": "CRR"}.get(kpi, kpi)
            paper = PAPER_TABLE4.get(strategy_of(name), {}).get(paper_key) if paper_key else None
            row += [_pct(results[name].kpis.get(kpi)), "-" if paper is None else f"{paper:g}"]
        row.append(f"{IDEAL[kpi if kpi in IDEAL else 'CRR']:g}")
        rows.append(row)
    rows.append([""] * len(head))
    rows.append(["energy [kWh]"] + [""] * (len(head) - 1))
    for key in (*_ENERGY_ROWS, "losses_wh"):
        row = [key.removesuffix("_wh") + (" (battery)" if key == "losses_wh" else "")]
        for name in names:
            value = results[name].kpis.get("energy_wh", {}).get(key)
            row += ["n/a" if value is None else f"{value / 1000.0:.2f}", ""]
        rows.append([*row, ""])
    row = ["balance err [%]"]
    for name in names:
        err = results[name].kpis.get("energy_wh", {}).get("balance_error")
        row += ["n/a" if err is None else f"{100.0 * err:.2g}", ""]
    rows.append([*row, ""])
    rows.append([""] * len(head))
    rows.append(["ramp violations"] + [""] * (len(head) - 1))
    for key, label in RAMP_ROWS:
        row = [label]
        for name in names:
            value = (results[name].kpis.get("ramps") or {}).get(key)
            row += ["n/a" if value is None else str(value), ""]
        rows.append([*row, ""])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(_cells(r, widths)).rstrip() for r in rows]
    lines.insert(1, "-" * max(len(line) for line in lines))
    lines.append("")
    lines.append(_ramp_note(results))
    lines.append(
        "CRR = raw-PV violations the grid exchange did not see / raw-PV violations (the outcome); "
        "CRR_commanded = those the controller commanded away (the paper's count, beside its Table 4 CRR). "
        "Rows 'raw, ...' count raw-PV violations: not seen at the grid, beyond the battery's available "
        "power, commanded away."
    )
    responses = sorted({str(r.meta.get("response")) for r in results.values() if r.meta.get("response")})
    if responses:
        lines.append("battery response: " + "; ".join(responses))
    lines.append(
        "Formulas as printed in the paper's Table 2 (GRF = (E_from_grid + E_to_grid)/E_load, BCR = charge "
        "share); see docs/kpis.md for where its Table 4 differs."
    )
    return "\n".join(lines)


def _cells(row: list[str], widths: list[int]) -> list[str]:
    return [c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]


def _ramp_note(results: Results) -> str:
    seen = []
    for r in results.values():
        ramps = r.kpis.get("ramps") or {}
        if ramps:
            window = ramps.get("window_s")
            note = f"ramp definition: {ramps.get('definition')} ({ramps.get('description', '')}), limit "
            note += f"{ramps.get('limit_pct_per_min'):g} %/min of {ramps.get('nameplate_w'):g} W"
            note += "" if window is None else f", window {window:g} s"
            note += f"; counts in {ramps.get('unit', 'samples')}"
            if note not in seen:
                seen.append(note)
    return "\n".join(seen) if seen else "ramp definition: not given"


# --- kpis.json ------------------------------------------------------------------------------------------


def to_jsonable(x: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays unwrapped, non-finite floats as None, others as str."""
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple | set | frozenset | np.ndarray):
        seq = sorted(x, key=str) if isinstance(x, set | frozenset) else list(x)
        return [to_jsonable(v) for v in seq]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


def kpis_document(results: Results) -> dict[str, Any]:
    """The content of kpis.json: strategy -> its KPI dict, with the run metadata under ``"meta"``.

    ``"meta"`` merges a ``"meta"`` entry already in the result's ``kpis`` with the result's ``meta``
    attribute (the latter wins on a clash).
    """
    doc: dict[str, Any] = {}
    for name, r in results.items():
        entry = dict(r.kpis)
        meta = dict(entry.get("meta") or {})  # metadata already put into the KPI dict, then the run's
        meta.update(getattr(r, "meta", None) or {})
        entry["meta"] = meta
        doc[str(name)] = to_jsonable(entry)
    return doc


def write_kpis_json(results: Results, path: str | Path) -> Path:
    """Write kpis.json: ``{"scm": {...}, "scm-rr": {...}, "scm-rr-wf": {...}}``.

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Strategy name -> result; each entry is its ``kpis`` plus ``"meta"`` (the run metadata).
    path : str or Path
        File to write.

    Returns
    -------
    Path
        The file written: strict JSON (no NaN; missing values are null), UTF-8, indented.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(kpis_document(results), indent=2, allow_nan=False, ensure_ascii=False)
    out.write_text(text + "\n", encoding="utf-8")
    return out


# --- plots -------------------------------------------------------------------------------------------------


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
        ax.plot(utc_datetimes(t), soc, lw=1.0, label=_label(name))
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
            ax.bar(x - 0.4 + (i + 1.5) * width, grid, width, label=f"grid, {_label(name)}")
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
            ax.set_title(f"{_label(name)}, {when} UTC", fontsize="small")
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
        ax.bar(pos, np.nan_to_num(heights), width, label=_label(name))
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


TIMESERIES_COLUMNS = ("t_utc", "pv_w", "load_w", "grid_w", "battery_cmd_w", "battery_w", "soc", "mode",
                      "ramp_violation", "ramp_controlled")  # fmt: skip


def write_timeseries(result: StrategyResult, path: str | Path, fmt: str = "parquet") -> Path:
    """Write one strategy's per-step series (`TIMESERIES_COLUMNS`) as Parquet or CSV.

    Parameters
    ----------
    result : StrategyResult
        One strategy's result.
    path : str or Path
        File to write.
    fmt : {"parquet", "csv"}
        File format. Units: t_utc [s UTC], powers [W] (battery + = discharge, grid + = import), soc [0..1],
        mode = ``controller.core.MODE_*``.

    Returns
    -------
    Path
        The file written.
    """
    import pyarrow as pa

    columns: dict[str, Any] = {}
    for name in TIMESERIES_COLUMNS:
        value = np.asarray(getattr(result, name))
        if name == "mode":
            value = value.astype(np.int8)
        elif name.startswith("ramp_"):
            value = value.astype(np.bool_)
        else:
            value = value.astype(np.float64)
        columns[name] = value
    table = pa.table(columns)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, out)
    elif fmt == "csv":
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, out)
    else:
        raise ValueError(f"unknown time-series format {fmt!r}; expected parquet or csv")
    return out


def write_report(results: Results, out_dir: str | Path, *, plots: bool = True) -> dict[str, Path]:
    """Write the KPI table (kpi_table.txt), kpis.json and the three plots into ``out_dir``.

    Parameters
    ----------
    results : mapping of str to StrategyResult
        Strategy name -> result.
    out_dir : str or Path
        Output folder (created).
    plots : bool
        Also write soc.png, ramps.png and kpis.png.

    Returns
    -------
    dict of str to Path
        ``"table"``, ``"kpis_json"`` and, with plots, ``"soc_png"``, ``"ramps_png"``, ``"kpis_png"``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "kpi_table.txt"
    table.write_text(format_kpi_table(results) + "\n", encoding="utf-8")
    files = {"table": table, "kpis_json": write_kpis_json(results, out / "kpis.json")}
    if plots:
        files.update(write_plots(results, out))
    return files


format_table = format_kpi_table  # the name the simulate command uses
