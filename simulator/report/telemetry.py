"""`vrfb-ems report`: the simulator's plots and KPI table for the daemon's real telemetry, and the rows.

The telemetry of a window becomes one `TelemetryResult`, an object with the attributes of
`simulator.report.results.StrategyResult`, so the simulator's own `plot_soc`, `plot_ramps`, `plot_kpis`,
`format_kpi_table` and `write_kpis_json` draw and tabulate it; its KPIs are `controller.telemetry_kpis`,
the code of `vrfb-ems kpi`, so ``kpi_table.txt`` and ``kpis.json`` are what that command prints.

A period longer than `FULL_RESOLUTION_DAYS` is read one local day at a time (memory stays that of a
day): each day's KPIs go to ``daily.csv`` and ``daily.png``, the SOC is drawn as its daily range, and the
period's KPIs add up the days' energy flows and ramp counts (ramps are counted within each day, so a ramp
across midnight is not counted; `vrfb-ems kpi` over the whole period may count a few more). The rows go
to ``rows.parquet`` or ``rows.csv``, a day at a time.

A report never overwrites silently: an --out that already holds a file a report writes (a previous
report, a HIL run's kpis.json) is refused unless `force`, and then those files are removed before the
new report is written (no file of the old one is left beside it). A new or empty folder, or one whose
other files a report does not write, is used as it is.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from controller.daemon.telemetry import COLUMNS, check_telemetry, next_cycle_time, read_cycles, read_meta
from controller.decision import Mode
from controller.kpi import EnergyFlows, kpis
from controller.ramps import RampCounts
from controller.tariff.cost import add_costs
from controller.telemetry_kpis import format_kpis, no_usable_rows, telemetry_kpis
from controller.timeutil import local_instant, zone
from simulator.report.results import F64

FULL_RESOLUTION_DAYS: Final = 7.0  # longer periods are reported as daily aggregates
MODE_CODES: Final = {m.label: int(m.value) for m in Mode}
EXPORTS: Final = ("parquet", "csv", "none")
_DAILY_KPIS: Final = ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU", "CRR", "CRR_commanded")
_ENERGIES: Final = ("E_pv", "E_load", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery")
REPORT_FILES: Final = ("kpi_table.txt", "table4.txt", "kpis.json", "soc.png", "ramps.png", "kpis.png",
                       "daily.csv", "daily.png", "rows.parquet", "rows.csv")  # fmt: skip


class ReportError(ValueError):
    """A window without rows, or a database that is not telemetry (one line)."""


@dataclass
class TelemetryResult:
    """The telemetry of a window with the attributes of `StrategyResult` (one row per cycle)."""

    t_utc: F64
    pv_w: F64
    load_w: F64
    grid_w: F64
    battery_cmd_w: F64
    battery_w: F64
    soc: F64
    mode: npt.NDArray[np.int8]
    ramp_violation: npt.NDArray[np.bool_]
    ramp_controlled: npt.NDArray[np.bool_]
    kpis: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_rows(cls, data: dict[str, npt.NDArray[Any]], result: dict[str, Any]) -> TelemetryResult:
        """`read_cycles` columns and their `telemetry_kpis`."""

        def f64(name: str) -> F64:
            return np.asarray(data[name], dtype=np.float64)

        modes = np.array([MODE_CODES.get(str(m), -1) for m in data["mode"]], dtype=np.int8)
        return cls(f64("t_utc"), f64("pv_w"), f64("load_w"), f64("grid_w"), f64("battery_cmd_w"),
                   f64("battery_w"), f64("soc"), modes, np.asarray(data["ramp_violation"], dtype=np.bool_),
                   np.asarray(data["ramp_controlled"], dtype=np.bool_), result,
                   {"source": "telemetry", "response": "the real plant, measured"})  # fmt: skip


@dataclass(frozen=True)
class Window:
    """The period of a report: [start, end) in s UTC, and the site's time zone of its days."""

    start: float
    end: float
    timezone: str

    @property
    def days(self) -> float:
        return (self.end - self.start) / 86400.0

    def local_days(self) -> Iterator[tuple[dt.date, float, float]]:
        """(local date, start, end) of each local day the window touches, clipped to the window."""
        tz = zone(self.timezone)
        date = dt.datetime.fromtimestamp(self.start, dt.UTC).astimezone(tz).date()
        while True:
            lo = max(local_instant(date, dt.time(0), tz).timestamp(), self.start)
            hi = min(local_instant(date + dt.timedelta(days=1), dt.time(0), tz).timestamp(), self.end)
            if lo >= self.end:
                return
            if lo < hi:
                yield date, lo, hi
            date += dt.timedelta(days=1)

    def local_day(self, t_utc: float) -> tuple[dt.date, float, float]:
        """(local date, start, end) of the local day of the instant `t_utc`, clipped to the window."""
        tz = zone(self.timezone)
        date = dt.datetime.fromtimestamp(t_utc, dt.UTC).astimezone(tz).date()
        lo = max(local_instant(date, dt.time(0), tz).timestamp(), self.start)
        hi = min(local_instant(date + dt.timedelta(days=1), dt.time(0), tz).timestamp(), self.end)
        return date, lo, hi


def resolve_window(db: str | Path, day: dt.date | None, start: float | None, end: float | None) -> Window:
    """The report's window: a local day of the site, --from/--to, or else the whole telemetry.

    The file is checked first (`check_telemetry`, as `vrfb-ems kpi` does): a t_utc that is not a time
    between 1970 and 2200 or a meta entry that is not a number refuses it.
    """
    meta, first, last = check_telemetry(db)
    tz = meta.get("timezone") or "UTC"
    if day is not None:
        place = zone(tz)
        lo = local_instant(day, dt.time(0), place).timestamp()
        return Window(lo, local_instant(day + dt.timedelta(days=1), dt.time(0), place).timestamp(), tz)
    if start is None or end is None:
        if first is None or last is None:
            raise ReportError(f"{db}: no cycles")
        period = float(meta.get("control_period_s") or 2.0)
        start = first if start is None else start
        end = last + period if end is None else end
    if not start < end:
        raise ReportError("the window is empty: --from must be before --to")
    return Window(start, end, tz)


def write_telemetry_report(
    db: str | Path,
    window: Window,
    out: str | Path,
    *,
    export: str = "parquet",
    plots: bool = True,
    full_resolution_days: float = FULL_RESOLUTION_DAYS,
    force: bool = False,
) -> dict[str, Path]:
    """Write the report of `window` into `out`: kpi_table.txt (as `vrfb-ems kpi` prints it), kpis.json,
    table4.txt (the simulator's table with the paper's columns), the plots and the rows. An `out` that
    holds a report's files already is refused (`check_out`), unless `force`: then they are replaced."""
    from simulator.report import format_kpi_table, plot_kpis, plot_ramps, plot_soc

    folder = Path(out)
    previous = check_out(folder, force=force)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a regular file of that name, no permission, ...
        raise ReportError(f"--out {folder}: cannot make the folder: {exc.strerror or exc}") from None
    meta = read_meta(db)
    files: dict[str, Path] = {}
    if window.days <= full_resolution_days:
        data = read_cycles(db, window.start, window.end)
        if data["t_utc"].size == 0:
            raise ReportError(f"{db}: no cycles in the window")
        result = telemetry_kpis(data, meta)
        _refuse_unusable(result, db)
        _remove(folder, previous)  # --force, and there is a report to write: the old one goes
        result["meta"]["db"] = str(db)
        results = {_name(result): TelemetryResult.from_rows(data, result)}
        if export != "none":
            files["rows"] = _export(folder / f"rows.{export}", export, [data])
        if plots:
            nameplate, limit = _ramp_limit(meta)
            files["soc_png"] = plot_soc(results, folder / "soc.png")
            files["ramps_png"] = plot_ramps(results, folder / "ramps.png", nameplate_w=nameplate,
                                            limit_pct_per_min=limit)  # fmt: skip
            files["kpis_png"] = plot_kpis(results, folder / "kpis.png")
    else:
        _remove(folder, previous)
        result, daily, envelope = _by_day(db, window, meta, folder, export, files)
        _refuse_unusable(result, db)
        results = {_name(result): envelope}
        files["daily_csv"] = _write_daily(folder / "daily.csv", daily)
        if plots:
            files["soc_png"] = plot_soc(results, folder / "soc.png")
            files["kpis_png"] = plot_kpis(results, folder / "kpis.png")
            files["daily_png"] = plot_daily(daily, folder / "daily.png")
    files["kpi_table"] = _text(folder / "kpi_table.txt", format_kpis(result, str(db)))
    files["table4"] = _text(folder / "table4.txt", format_kpi_table(results))
    files["kpis_json"] = _json(folder / "kpis.json", result)
    return files


def check_out(out: str | Path, *, force: bool) -> list[str]:
    """The report's files `out` holds already (none for a new or empty folder); ReportError (naming
    --out) when there are some and not `force`."""
    import os

    folder = Path(out)
    found = [name for name in REPORT_FILES if os.path.lexists(folder / name)] if folder.is_dir() else []
    if found and not force:
        shown = ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")
        raise ReportError(
            f"--out {folder} holds a previous report ({shown}): give a new or empty folder, "
            "or --force to replace it"
        )
    return found


def _remove(folder: Path, names: list[str]) -> None:
    for name in names:
        try:
            (folder / name).unlink(missing_ok=True)
        except OSError as exc:  # a folder of that name, no permission
            raise ReportError(f"--out {folder}: cannot replace {name}: {exc.strerror or exc}") from None


def _refuse_unusable(result: dict[str, Any], db: str | Path) -> None:
    empty = no_usable_rows(result, str(db))
    if empty is not None:
        raise ReportError(empty)


def _name(result: dict[str, Any]) -> str:
    strategies = result["meta"].get("strategies") or []
    return str(strategies[0]) if len(strategies) == 1 else "telemetry"


def _ramp_limit(meta: dict[str, str]) -> tuple[float, float]:
    def number(key: str, default: float) -> float:
        try:
            return float(meta[key])
        except (KeyError, ValueError):
            return default

    return number("nameplate_w", 6740.0), number("ramp_limit_pct_per_min", 10.0)


def _text(path: Path, text: str) -> Path:
    path.write_text(text + "\n", encoding="utf-8")
    return path


def _json(path: Path, result: dict[str, Any]) -> Path:
    import json

    path.write_text(json.dumps(result, allow_nan=False, ensure_ascii=False, separators=(",", ":")) + "\n",
                    encoding="utf-8")  # fmt: skip
    return path


# --- long periods: a day at a time ---------------------------------------------------------------------

ENVELOPE_S: Final = 900.0  # the SOC of a long period is drawn from 15-minute minima and maxima


def _by_day(
    db: str | Path, window: Window, meta: dict[str, str], folder: Path, export: str, files: dict[str, Path]
) -> tuple[dict[str, Any], list[dict[str, Any]], TelemetryResult]:
    daily: list[dict[str, Any]] = []
    cost: dict[str, Any] | None = None  # the days' costs added up (controller.tariff.cost)
    flows: EnergyFlows | None = None
    counts: RampCounts | None = None
    parts: list[dict[str, npt.NDArray[Any]]] = []
    writer = _RowWriter(folder / f"rows.{export}", export) if export != "none" else None
    strategies: set[str] = set()
    first = last = None
    soc_first = soc_last = None
    rows = 0
    try:
        t = window.start
        while (at := next_cycle_time(db, t, window.end)) is not None:  # the days with rows, not every day
            date, lo, hi = window.local_day(at)
            t = hi
            data = read_cycles(db, lo, hi)
            if data["t_utc"].size == 0:
                continue
            if writer is not None:
                writer.write(data)
            r = telemetry_kpis(data, meta)
            m = r["meta"]
            strategies.update(m["strategies"])
            first = m["from_utc"] if first is None else first
            last = m["to_utc"]
            soc_first = m["soc_start"] if soc_first is None else soc_first
            soc_last = m["soc_end"] if m["soc_end"] is not None else soc_last
            rows += m["rows"]
            flows = _flows(r["energy_wh"]) if flows is None else _add_flows(flows, _flows(r["energy_wh"]))
            day_counts = _counts(r.get("ramps"))
            if day_counts is not None:
                counts = day_counts if counts is None else counts + day_counts
            if "cost" in r:
                cost = r["cost"] if cost is None else add_costs(cost, r["cost"])
            daily.append(_daily_row(date, data, r))
            parts.append(_envelope(data))
    finally:
        if writer is not None:
            files["rows"] = writer.close()
    if flows is None:
        raise ReportError(f"{db}: no cycles in the window")
    result = kpis(flows, counts)
    if cost is not None:
        result["cost"] = cost
    result["meta"] = {
        "source": "telemetry",
        "from_utc": first,
        "to_utc": last,
        "rows": rows,
        "dt_nominal_s": float(meta.get("control_period_s") or 2.0),
        "gaps": sum(d["gaps"] for d in daily),
        "gap_s": float(sum(d["gap_s"] for d in daily)),
        "strategies": sorted(strategies),
        "site": meta.get("site"),
        "soc_start": soc_first,
        "soc_end": soc_last,
        "stored_energy_change_wh": None,
        "days": len(daily),
        "aggregated": "daily: ramps counted within each day",
        "db": str(db),
    }
    joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return result, daily, TelemetryResult.from_rows(joined, result)


def _flows(e: dict[str, Any]) -> EnergyFlows:
    return EnergyFlows(
        e_load_wh=e["E_load"],
        e_pv_wh=e["E_pv"],
        e_from_grid_wh=e["E_from_grid"],
        e_to_grid_wh=e["E_to_grid"],
        e_to_battery_wh=e["E_to_battery"],
        e_from_battery_wh=e["E_from_battery"],
        flows_wh=dict(e["flows"]),
        losses_wh=None,
        balance_error=e.get("balance_error"),
        steps=int(e["steps"]),
        steps_missing=int(e["steps_missing"]),
    )


def _add_flows(a: EnergyFlows, b: EnergyFlows) -> EnergyFlows:
    """The flows of two periods together (the balance error recomputed)."""
    names = ("e_load_wh", "e_pv_wh", "e_from_grid_wh", "e_to_grid_wh", "e_to_battery_wh", "e_from_battery_wh")
    totals = {name: getattr(a, name) + getattr(b, name) for name in names}
    residual = (
        totals["e_pv_wh"] + totals["e_from_grid_wh"] + totals["e_from_battery_wh"] - totals["e_load_wh"]
    )
    residual -= totals["e_to_grid_wh"] + totals["e_to_battery_wh"]
    load = totals["e_load_wh"]
    return EnergyFlows(
        **totals,
        flows_wh={k: a.flows_wh[k] + b.flows_wh[k] for k in a.flows_wh},
        losses_wh=None,
        balance_error=residual / load if load else None,
        steps=a.steps + b.steps,
        steps_missing=a.steps_missing + b.steps_missing,
    )


def _counts(ramps: dict[str, Any] | None) -> RampCounts | None:
    return RampCounts.from_dict(ramps) if ramps else None


def _daily_row(date: dt.date, data: dict[str, npt.NDArray[Any]], r: dict[str, Any]) -> dict[str, Any]:
    e, m, ramps = r["energy_wh"], r["meta"], r.get("ramps") or {}
    soc = np.asarray(data["soc"], dtype=np.float64)
    finite = soc[np.isfinite(soc)]
    row: dict[str, Any] = {"day": date.isoformat(), "rows": m["rows"], "gaps": m["gaps"], "gap_s": m["gap_s"]}
    row.update({f"{k.removeprefix('E_')}_kwh": round(e[k] / 1000.0, 4) for k in _ENERGIES})
    row.update({k: None if r.get(k) is None else round(float(r[k]), 5) for k in _DAILY_KPIS})
    row.update(
        soc_min=round(float(finite.min()), 4) if finite.size else None,
        soc_mean=round(float(finite.mean()), 4) if finite.size else None,
        soc_max=round(float(finite.max()), 4) if finite.size else None,
        ramps_raw_pv=ramps.get("original"),
        ramps_grid=ramps.get("grid_violations"),
        night_charge_min=round(
            float(np.count_nonzero(data["mode"] == "night-charge")) * m["dt_nominal_s"] / 60, 1
        ),
        # scm-rr-plan: the minutes the plan charged from the grid, and held the battery for dearer hours
        plan_charge_min=round(
            float(np.count_nonzero(data["mode"] == "plan-charge")) * m["dt_nominal_s"] / 60, 1
        ),
        plan_hold_min=round(
            float(np.count_nonzero(data["reason"] == "plan-hold")) * m["dt_nominal_s"] / 60, 1
        )
        if "reason" in data
        else None,
    )
    if "total_eur" in (r.get("cost") or {}):  # a tariff recorded with the rows
        row["cost_eur"] = round(float(r["cost"]["total_eur"]), 4)
    return row


def _envelope(data: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
    """Per `ENVELOPE_S` bucket, the rows with the lowest and the highest SOC, in time order: a day in
    under 200 rows for the period's SOC plot."""
    t = np.asarray(data["t_utc"], dtype=np.float64)
    soc = np.asarray(data["soc"], dtype=np.float64)
    bucket = np.floor((t - t[0]) / ENVELOPE_S).astype(np.int64)
    keep: list[int] = []
    for b in np.unique(bucket):
        idx = np.flatnonzero(bucket == b)
        values = soc[idx]
        if np.all(np.isnan(values)):
            keep.append(int(idx[0]))
            continue
        lo, hi = int(idx[np.nanargmin(values)]), int(idx[np.nanargmax(values)])
        keep.extend(sorted({lo, hi}))
    chosen = np.array(keep, dtype=np.int64)
    return {k: np.asarray(v)[chosen] for k, v in data.items()}


def _write_daily(path: Path, daily: list[dict[str, Any]]) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(daily[0]))
        writer.writeheader()
        writer.writerows(daily)
    return path


def plot_daily(daily: list[dict[str, Any]], path: str | Path) -> Path:
    """Energy per flow per day, the SOC's daily range, and the ramp violations per day (raw PV, grid)."""
    from simulator.report import new_figure, save_figure

    days = [d["day"] for d in daily]
    x = np.arange(len(days), dtype=np.float64)
    fig = new_figure(11, 8)
    energy, soc, ramps = fig.subplots(3, 1, sharex=True)
    flows = (("pv_kwh", "PV"), ("load_kwh", "load"), ("from_grid_kwh", "grid import"),
             ("to_grid_kwh", "grid export"), ("to_battery_kwh", "battery charge"),
             ("from_battery_kwh", "battery discharge"))  # fmt: skip
    width = 0.8 / len(flows)
    for i, (key, label) in enumerate(flows):
        energy.bar(x - 0.4 + (i + 0.5) * width, [d[key] for d in daily], width, label=label)
    energy.set_ylabel("energy [kWh/day]")
    energy.legend(loc="upper right", fontsize="small", ncol=3)
    energy.grid(axis="y", alpha=0.3)
    energy.set_title("Daily energy, state of charge and ramp violations (from telemetry)")

    def pct(key: str) -> F64:
        return np.array([math.nan if d[key] is None else 100.0 * d[key] for d in daily], dtype=np.float64)

    soc.fill_between(x, pct("soc_min"), pct("soc_max"), alpha=0.3, label="SOC min..max")
    soc.plot(x, pct("soc_mean"), marker=".", label="SOC mean")
    soc.set_ylabel("SOC [%]")
    soc.legend(loc="upper right", fontsize="small")
    soc.grid(alpha=0.3)
    for offset, key, label in ((-0.2, "ramps_raw_pv", "raw PV"), (0.2, "ramps_grid", "grid exchange")):
        ramps.bar(x + offset, [d[key] or 0 for d in daily], 0.4, label=label)
    ramps.set_ylabel("ramp violations / day")
    ramps.legend(loc="upper right", fontsize="small")
    ramps.grid(axis="y", alpha=0.3)
    step = max(1, len(days) // 16)
    ramps.set_xticks(x[::step], days[::step], rotation=45, ha="right", fontsize="small")
    return save_figure(fig, path)


# --- the rows --------------------------------------------------------------------------------------------


class _RowWriter:
    """The rows of the report, one chunk (a day) at a time, as Parquet or CSV."""

    def __init__(self, path: Path, fmt: str) -> None:
        if fmt not in ("parquet", "csv"):
            raise ValueError(f"unknown export {fmt!r}; expected one of {', '.join(EXPORTS)}")
        self.path, self.fmt = path, fmt
        self._writer: Any = None

    def write(self, data: dict[str, npt.NDArray[Any]]) -> None:
        import pyarrow as pa

        table = pa.table({c: _arrow(data[c]) for c in COLUMNS if c in data})
        if self._writer is None:
            if self.fmt == "parquet":
                import pyarrow.parquet as pq

                self._writer = pq.ParquetWriter(self.path, table.schema)
            else:
                import pyarrow.csv as pcsv

                self._writer = pcsv.CSVWriter(self.path, table.schema)
        self._writer.write_table(table)

    def close(self) -> Path:
        if self._writer is not None:
            self._writer.close()
        return self.path


def _arrow(values: npt.NDArray[Any]) -> Any:
    import pyarrow as pa

    if values.dtype == object:
        return pa.array([str(v) for v in values], type=pa.string())
    return pa.array(values)


def _export(path: Path, fmt: str, chunks: list[dict[str, npt.NDArray[Any]]]) -> Path:
    writer = _RowWriter(path, fmt)
    for chunk in chunks:
        writer.write(chunk)
    return writer.close()
