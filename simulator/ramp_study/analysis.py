"""The ramp-rate study's computation (pure): Table 1's distribution of the 1-min ramp rates, Fig. 4(b)'s
counts of violating ramps per averaging window, the paper's values beside them, and the text table."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from controller import ramps

F64 = npt.NDArray[np.float64]

# Foles et al., Table 1 (UEvora 6.74 kWp, the year 2018) [% of the 1-min ramps]; the rows do not sum to 100.
PAPER_TABLE1: dict[str, float] = {"< 5": 78.5, ">= 5": 8.09, ">= 10": 5.16, "> 10": 4.83, ">= 50": 0.65}
# Foles et al., Fig. 4(b): violating ramps (>= 10 %/min) in the week 1-7 January 2018, per averaging window
# [s] (2 s = the raw series).
PAPER_FIG4B: dict[float, int] = {2.0: 5716, 10.0: 5751, 20.0: 5660, 60.0: 5039, 300.0: 364, 900.0: 0}
AVERAGING_WINDOWS_S: tuple[float, ...] = (10.0, 20.0, 60.0, 300.0, 900.0)


def _bins(abs_rr: F64) -> dict[str, float | None]:
    n = abs_rr.size
    if n == 0:
        return dict.fromkeys(PAPER_TABLE1)
    return {
        "< 5": np.count_nonzero(abs_rr < 5.0) / n,
        ">= 5": np.count_nonzero(abs_rr >= 5.0) / n,
        ">= 10": np.count_nonzero(abs_rr >= 10.0) / n,
        "> 10": np.count_nonzero(abs_rr > 10.0) / n,
        ">= 50": np.count_nonzero(abs_rr >= 50.0) / n,
    }


def ramp_rate_distribution(
    pv_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    *,
    definition: str = "interval-average",
    window_s: float = 60.0,
) -> dict[str, Any]:
    """Distribution of the ramp rates of a PV series, as the paper's Table 1.

    Parameters
    ----------
    pv_w : array_like
        PV AC power [W], one value per step of ``dt_s``.
    dt_s : float
        Step [s].
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    definition : {"interval-average", "sliding-window", "paper"}
        How a ramp rate is formed (`controller.ramps.ramp_rates`); the default compares consecutive
        ``window_s`` averages, i.e. 1-min ramp rates.
    window_s : float
        Window [s] of the first two definitions.

    Returns
    -------
    dict
        ``definition``, ``window_s``, ``ramps`` (number of ramp rates that could be formed), ``shares``
        (fraction 0..1 of them in each Table 1 row), and the same over daylight only (``ramps_daylight``,
        ``shares_daylight``: ramps where either compared value is > 0 W, which leaves the nights out).
    """
    pv = np.asarray(pv_w, dtype=np.float64)
    rr = ramps.ramp_rates(pv, dt_s, nameplate_w, definition, window_s)
    if definition == "interval-average":
        values, lag = ramps.interval_averages(pv, dt_s, window_s), 1
    elif definition == "sliding-window":
        values, lag = pv, ramps.window_samples(window_s, dt_s)
    else:
        values, lag = pv, 1
    ok = np.isfinite(rr)
    day = np.zeros(rr.size, dtype=np.bool_)
    if values.size > lag:
        day[lag:] = (values[lag:] > 0.0) | (values[:-lag] > 0.0)
    abs_rr = np.abs(rr)
    return {
        "definition": definition,
        "window_s": None if definition == "paper" else float(window_s),
        "ramps": int(np.count_nonzero(ok)),
        "shares": _bins(abs_rr[ok]),
        "ramps_daylight": int(np.count_nonzero(ok & day)),
        "shares_daylight": _bins(abs_rr[ok & day]),
    }


def averaging_counts(
    pv_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    windows_s: Sequence[float] = AVERAGING_WINDOWS_S,
) -> list[dict[str, Any]]:
    """Violating ramps (paper definition) of the raw series and of its moving averages (Fig. 4(b)).

    Parameters
    ----------
    pv_w : array_like
        PV AC power [W], one value per step of ``dt_s``.
    dt_s : float
        Step [s].
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit [%/min of ``P_N``].
    windows_s : sequence of float
        Averaging windows [s] after the raw series; each must be a whole multiple of ``dt_s``.

    Returns
    -------
    list of dict
        One ``{"window_s", "samples", "violations"}`` per window, the raw series first (``window_s`` =
        ``dt_s``, ``samples`` = 1). A window that is not a whole multiple of the step has ``violations``
        None and a ``"skipped"`` reason.
    """
    pv = np.asarray(pv_w, dtype=np.float64)
    rows: list[dict[str, Any]] = [
        {
            "window_s": float(dt_s),
            "samples": 1,
            "violations": ramps.count_violations(pv, dt_s, nameplate_w, limit_pct_per_min, "paper"),
        }
    ]
    for w in windows_s:
        try:
            n = ramps.window_samples(float(w), dt_s)
        except ValueError as exc:
            rows.append({"window_s": float(w), "samples": None, "violations": None, "skipped": str(exc)})
            continue
        avg = ramps.moving_average(pv, n)
        count = ramps.count_violations(avg, dt_s, nameplate_w, limit_pct_per_min, "paper")
        rows.append({"window_s": float(w), "samples": n, "violations": count})
    return rows


def busiest_day(t_utc: F64, violations: npt.NDArray[np.bool_]) -> tuple[float, float]:
    """(start, end) [s UTC] of the UTC day with the most violations (the whole series if it is shorter)."""
    if t_utc.size == 0:
        return 0.0, 0.0
    if t_utc[-1] - t_utc[0] <= 86400.0:
        return float(t_utc[0]), float(t_utc[-1]) + 1.0
    day = np.floor(t_utc / 86400.0).astype(np.int64)
    first = int(day[0])
    per_day = np.bincount(day - first, weights=violations.astype(np.float64))
    best = first + int(np.argmax(per_day))
    return best * 86400.0, (best + 1) * 86400.0


def format_ramp_study(study: dict[str, Any]) -> str:
    """The study as text: Table 1 beside the paper's, then the Fig. 4(b) counts beside the paper's."""
    t1 = study["table1"]
    window = t1.get("window_s")
    lines = [
        f"Table 1: ramp-rate distribution ({t1['definition']}"
        + ("" if window is None else f", {window:g} s")
        + f"; {t1['ramps']} ramps, {t1['ramps_daylight']} in daylight)",
        f"  {'ramp rate':<12}{'all [%]':>10}{'daylight [%]':>14}{'paper [%]':>11}",
    ]
    for key, paper in PAPER_TABLE1.items():
        a, d = t1["shares"][key], t1["shares_daylight"][key]
        fa = "n/a" if a is None else f"{100 * a:.2f}"
        fd = "n/a" if d is None else f"{100 * d:.2f}"
        lines.append(f"  {key + ' %/min':<12}{fa:>10}{fd:>14}{paper:>11g}")
    lines.append("")
    lines.append(
        f"Fig. 4(b): violating ramps >= {study['limit_pct_per_min']:g} %/min of {study['nameplate_w']:g} W "
        "(paper definition)"
    )
    lines.append(f"  {'window':<10}{'count':>10}{'paper':>10}")
    for row in study["fig4b"]["counts"]:
        count = "skipped" if row["violations"] is None else str(row["violations"])
        reference = PAPER_FIG4B.get(float(row["window_s"]))
        lines.append(f"  {row['window_s']:<10g}{count:>10}{'' if reference is None else reference:>10}")
    return "\n".join(lines)
