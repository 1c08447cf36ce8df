"""The ramp-rate study of a PV series: the paper's Table 1 and Fig. 4.

- Table 1: how the 1-min ramp rates of a PV series are distributed (shares < 5, >= 5, >= 10, > 10 and
  >= 50 %/min of the nameplate), by default from consecutive 1-min interval averages.
- Fig. 4(b): violating ramps under the paper's definition (slope between consecutive samples) of the raw
  series and of its trailing moving averages over 10, 20, 60, 300 and 900 s; Fig. 4(a) draws those series.

`analysis` computes (pure), `plots` draws; `run_ramp_study` writes ramp_study.json and the two PNGs and
returns the same content as a dict.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from simulator.ramp_study.analysis import (
    AVERAGING_WINDOWS_S,
    PAPER_FIG4B,
    PAPER_TABLE1,
    averaging_counts,
    format_ramp_study,
    ramp_rate_distribution,
)
from simulator.report.files import to_jsonable

format_study = format_ramp_study  # the name the ramps command uses

__all__ = [
    "AVERAGING_WINDOWS_S",
    "PAPER_FIG4B",
    "PAPER_TABLE1",
    "averaging_counts",
    "format_ramp_study",
    "format_study",
    "ramp_rate_distribution",
    "run_ramp_study",
]


def run_ramp_study(
    t_utc: npt.ArrayLike,
    pv_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    out_dir: str | Path,
    *,
    windows_s: Sequence[float] = AVERAGING_WINDOWS_S,
    distribution_definition: str = "interval-average",
    plots: bool = True,
) -> dict[str, Any]:
    """Table 1 and Fig. 4 for one PV series; writes ramp_study.json and the PNGs into ``out_dir``.

    Parameters
    ----------
    t_utc : array_like
        Time [s UTC] of each sample, evenly spaced by ``dt_s``.
    pv_w : array_like
        PV AC power [W].
    dt_s : float
        Step [s].
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit of Fig. 4(b) [%/min of ``P_N``].
    out_dir : str or Path
        Output folder (created).
    windows_s : sequence of float
        Averaging windows of Fig. 4 [s].
    distribution_definition : str
        Ramp-rate definition of Table 1 (`ramp_rate_distribution`).
    plots : bool
        Also write averaged_series.png (Fig. 4(a)) and averaging_counts.png (Fig. 4(b)).

    Returns
    -------
    dict
        ``period`` (start, end [s UTC], samples, dt_s), ``nameplate_w``, ``limit_pct_per_min``,
        ``table1`` (`ramp_rate_distribution`), ``fig4b`` (definition "paper", ``counts`` from
        `averaging_counts`), ``paper`` (the paper's values, for reference) and ``files``.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    pv = np.asarray(pv_w, dtype=np.float64)
    if t.shape != pv.shape:
        raise ValueError(f"shape mismatch: t_utc {t.shape}, pv_w {pv.shape}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    counts = averaging_counts(pv, dt_s, nameplate_w, limit_pct_per_min, windows_s)
    study: dict[str, Any] = {
        "period": {
            "start_utc": float(t[0]) if t.size else None,
            "end_utc": float(t[-1]) + dt_s if t.size else None,
            "samples": int(t.size),
            "dt_s": float(dt_s),
        },
        "nameplate_w": float(nameplate_w),
        "limit_pct_per_min": float(limit_pct_per_min),
        "table1": ramp_rate_distribution(pv, dt_s, nameplate_w, definition=distribution_definition),
        "fig4b": {
            "definition": "paper",
            "description": "slope between consecutive samples of the (averaged) series, %/min of P_N",
            "counts": counts,
        },
        "paper": {
            "table1_pct": PAPER_TABLE1,
            "fig4b_counts": {f"{w:g}": c for w, c in PAPER_FIG4B.items()},
            "note": "Table 1: UEvora PV, the year 2018; Fig. 4(b): the week 1-7 January 2018",
        },
        "files": {},
    }
    if plots:
        from simulator.ramp_study.plots import plot_averaged_series, plot_averaging_counts

        study["files"]["averaged_series_png"] = str(
            plot_averaged_series(
                t,
                pv,
                dt_s,
                out / "averaged_series.png",
                nameplate_w=nameplate_w,
                limit_pct_per_min=limit_pct_per_min,
                windows_s=windows_s,
            ).name
        )
        study["files"]["averaging_counts_png"] = str(
            plot_averaging_counts(counts, out / "averaging_counts.png", limit_pct_per_min).name
        )
    study["files"]["json"] = "ramp_study.json"
    (out / "ramp_study.json").write_text(
        json.dumps(to_jsonable(study), indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    return study
