"""The files of a report: kpis.json, the per-step time series (Parquet or CSV), and the whole report
folder (table, kpis.json, plots)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from simulator.report.results import Results, StrategyResult
from simulator.report.table import format_kpi_table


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
        from simulator.report.plots import write_plots

        files.update(write_plots(results, out))
    return files
