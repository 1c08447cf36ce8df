"""The files of a report: kpis.json, the per-step time series (Parquet or CSV), and the whole report
folder (table, kpis.json, plots)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from simulator.report.results import KpiResults, Results, StrategyResult
from simulator.report.table import format_kpi_table
from simulator.report.timeseries import TIMESERIES_COLUMNS, TimeseriesFile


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


def kpis_document(results: KpiResults) -> dict[str, Any]:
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


def write_kpis_json(results: KpiResults, path: str | Path) -> Path:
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


def write_timeseries(
    result: StrategyResult,
    path: str | Path,
    fmt: str = "parquet",
    columns: Sequence[str] = TIMESERIES_COLUMNS,
) -> Path:
    """Write one strategy's per-step series (`TIMESERIES_COLUMNS`, or some of them) as Parquet or CSV.

    Parameters
    ----------
    result : StrategyResult
        One strategy's result.
    path : str or Path
        File to write.
    fmt : {"parquet", "csv"}
        File format. Units: t_utc [s UTC], powers [W] (battery + = discharge, grid + = import), soc [0..1],
        mode = ``controller.core.MODE_*``. Parquet holds the powers and the SOC as float32, zstd
        (`simulator.report.timeseries`).
    columns : sequence of str
        The columns to keep (t_utc always).

    Returns
    -------
    Path
        The file written.
    """
    file = TimeseriesFile(path, fmt, columns)
    file.write(file.table({name: getattr(result, name) for name in file.columns}))
    return file.close()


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
        from simulator.report.plots import write_plots

        files.update(write_plots(results, out))
    return files
