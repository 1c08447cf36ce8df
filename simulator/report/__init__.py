"""Reporting of a simulation: the KPI table (paper Table 4), kpis.json, the time series and the PNG plots
(Fig. 7, 8).

- `results`: what a report is made of (`StrategyResult`, `Results`) and the paper's reference figures;
- `table`: the KPI table as text (pure);
- `files`: kpis.json, the per-step time series, the report folder;
- `timeseries`: the time series written a chunk at a time, in compact types, on a writer thread;
- `plots`: the PNG plots (matplotlib, imported on first use of a plot).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from simulator.report.files import (
    kpis_document,
    to_jsonable,
    write_kpis_json,
    write_report,
    write_timeseries,
)
from simulator.report.results import (
    IDEAL,
    PAPER_TABLE4,
    RAMP_METHOD_NAMES,
    RAMP_STRATEGIES,
    STRATEGY_LABELS,
    Results,
    StrategyResult,
)
from simulator.report.table import format_kpi_table, strategy_label, strategy_of
from simulator.report.timeseries import TIMESERIES_COLUMNS, TimeseriesFile, WriterThread

if TYPE_CHECKING:
    from simulator.report.plots import (
        downsample_minmax,
        new_figure,
        plot_kpis,
        plot_ramps,
        plot_soc,
        save_figure,
        utc_datetimes,
        worst_ramp_events,
        write_plots,
    )

_PLOTS = frozenset({"downsample_minmax", "new_figure", "plot_kpis", "plot_ramps", "plot_soc", "save_figure",
                    "utc_datetimes", "worst_ramp_events", "write_plots"})  # fmt: skip

format_table = format_kpi_table  # the name the simulate command uses

__all__ = [
    "IDEAL",
    "PAPER_TABLE4",
    "RAMP_METHOD_NAMES",
    "RAMP_STRATEGIES",
    "STRATEGY_LABELS",
    "TIMESERIES_COLUMNS",
    "Results",
    "StrategyResult",
    "TimeseriesFile",
    "WriterThread",
    "downsample_minmax",
    "format_kpi_table",
    "format_table",
    "kpis_document",
    "new_figure",
    "plot_kpis",
    "plot_ramps",
    "plot_soc",
    "save_figure",
    "strategy_label",
    "strategy_of",
    "to_jsonable",
    "utc_datetimes",
    "worst_ramp_events",
    "write_kpis_json",
    "write_plots",
    "write_report",
    "write_timeseries",
]


def __getattr__(name: str) -> Any:
    if name in _PLOTS:
        return getattr(importlib.import_module("simulator.report.plots"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
