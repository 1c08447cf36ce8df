"""The paper's KPIs over the daemon's telemetry rows, with the KPI and ramp code of the offline simulator
(pure: arrays in, a dict out; `vrfb-ems kpi` reads the rows and prints the result).

Energies integrate the measured powers over each row's own duration (a gap in the record counts one
nominal period); ramps are counted within the segments of regular steps only, each with its own step.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from controller.timeutil import iso_utc

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

KPI_COLUMNS: Final = (
    "pv_w", "load_w", "grid_w", "battery_w", "soc", "mode", "ramp_controlled", "strategy",
    "p_charge_avail_w", "p_discharge_avail_w", "battery_cmd_w",
)  # fmt: skip
"""The telemetry columns `telemetry_kpis` needs (t_utc comes always)."""


GAP_MIN_S: Final = 10.0  # a step longer than this (and than 3 nominal periods) is a gap in the record


def step_durations(
    t_utc: npt.ArrayLike, nominal_s: float | None = None
) -> tuple[FloatArray, BoolArray, float]:
    """Per-row durations for integrating telemetry, and where the record has gaps.

    Parameters
    ----------
    t_utc : array_like
        Cycle start times [s UTC], ascending.
    nominal_s : float, optional
        The control period [s]; default: the median time difference (rounded to 1 ms), or 2 s for one row.

    Returns
    -------
    (dt_s, gap, nominal_s)
        ``dt_s`` [s]: the time to the next row; at a gap (a difference above ``max(3 x nominal, 10 s)``:
        the daemon was stopped or stalled) and for the last row, one nominal period, because what
        happened in between is not known. ``gap`` (bool): True at the rows followed by a gap.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    diffs = np.diff(t)
    if nominal_s is None:
        nominal_s = round(float(np.median(diffs)), 3) if diffs.size else 2.0
        if not nominal_s > 0:
            nominal_s = 2.0
    gap_s = max(3.0 * nominal_s, GAP_MIN_S)
    dt_s = np.full(t.size, nominal_s)
    gap = np.zeros(t.size, dtype=np.bool_)
    if diffs.size:
        gap[:-1] = diffs > gap_s
        dt_s[:-1] = np.where(gap[:-1], nominal_s, diffs)
    return dt_s, gap, nominal_s


STEP_TOLERANCE: Final = 0.25  # a step this far (relative) from the period is not a regular step


def ramp_segments(t_utc: npt.ArrayLike, nominal_s: float) -> list[tuple[int, int, float]]:
    """Row ranges of regular steps, over which ramp rates can be computed, and their step [s].

    Parameters
    ----------
    t_utc : array_like
        Cycle start times [s UTC], ascending.
    nominal_s : float
        The control period [s] (`step_durations`).

    Returns
    -------
    list of (lo, hi, dt_s)
        Rows ``lo:hi`` whose consecutive steps are all within `STEP_TOLERANCE` of ``dt_s``. Steps near
        the nominal period form segments with ``dt_s = nominal_s``; a run of two or more other, mutually
        consistent steps (the period was edited live) forms a segment with its own median step. Gaps and
        isolated irregular steps (an overrun that skipped a slot) belong to no segment: a ramp rate is
        never computed across them. Adjacent segments share their boundary row, so each step is in at
        most one segment.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    diffs = np.diff(t)
    if diffs.size == 0:
        return []
    gap_s = max(3.0 * nominal_s, GAP_MIN_S)
    kind = np.where(np.abs(diffs - nominal_s) <= STEP_TOLERANCE * nominal_s, 0, 1)
    kind[diffs > gap_s] = 2
    starts = [0, *(np.flatnonzero(np.diff(kind)) + 1).tolist()]
    ends = [*starts[1:], diffs.size]
    out: list[tuple[int, int, float]] = []
    for lo, hi in zip(starts, ends, strict=True):  # steps lo .. hi-1 cover rows lo .. hi
        k = int(kind[lo])
        if k == 0:
            out.append((lo, hi + 1, nominal_s))
        elif k == 1 and hi - lo >= 2:
            run = diffs[lo:hi]
            median = float(np.median(run))
            if median > 0 and np.all(np.abs(run - median) <= STEP_TOLERANCE * median):
                out.append((lo, hi + 1, round(median, 3)))
    return out


def _meta_float(meta: Mapping[str, str], key: str) -> float | None:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        return None


def _available(data: Mapping[str, npt.NDArray[Any]], column: str, limit_w: float | None) -> npt.NDArray[Any]:
    """An available-power column [W]; a row without it counts the configured inverter limit (or no limit)."""
    if column not in data:
        return np.full(len(data["t_utc"]), np.inf if limit_w is None else limit_w)
    a = np.asarray(data[column], dtype=np.float64)
    return np.where(np.isfinite(a), a, np.inf if limit_w is None else limit_w)


def no_usable_rows(result: Mapping[str, Any], db: str) -> str | None:
    """Why KPIs over `result` (`telemetry_kpis`) would say nothing: none of its rows has every measured
    power the energies need. None when some row has."""
    if int((result.get("energy_wh") or {}).get("steps") or 0) > 0:
        return None
    rows = int((result.get("meta") or {}).get("rows") or 0)
    return (
        f"{db}: none of the {rows} cycles in the window has the measured powers the KPIs need (PV, load, "
        "grid and battery): the daemon was in fallback, or its devices did not answer"
    )


def telemetry_kpis(
    data: Mapping[str, npt.NDArray[Any]],
    meta: Mapping[str, str],
    *,
    definition: str | None = None,
) -> dict[str, Any]:
    """The paper's KPIs over telemetry rows, with the KPI and ramp code of the offline simulator.

    Parameters
    ----------
    data : mapping
        `read_cycles` output (at least t_utc, pv_w, load_w, grid_w, battery_w, soc, mode, ramp_controlled;
        p_charge_avail_w and p_discharge_avail_w when present).
    meta : mapping
        The database's ``meta``: ``nameplate_w`` and ``ramp_limit_pct_per_min`` for the ramp counts
        (defaults of the reference site when absent), ``capacity_wh`` for the losses; for the causes of
        the grid's violations ``soc_min``, ``soc_max``, ``standby_w``, the inverter limits and
        ``inverter_time_constant_s`` (the configuration's defaults when absent).
    definition : str, optional
        Ramp-violation definition (`controller.ramps`; default its default, the sliding window).

    Returns
    -------
    dict
        `controller.kpi.compute_kpis` output plus ``"meta"``: the window, rows, nominal step, gaps,
        strategies seen, SOC at both ends. The energies integrate the measured battery power over each
        row's own duration (a gap counts one nominal period); ramps are counted within the segments of
        regular steps only (`ramp_segments`), each with its own step.
    """
    from config.schema import Config
    from controller import ramps
    from controller.kpi import compute_kpis

    t = np.asarray(data["t_utc"], dtype=np.float64)
    if t.size == 0:
        raise ValueError("no cycles")
    defaults = Config()
    nameplate = _meta_float(meta, "nameplate_w") or defaults.site.pv.nameplate_w
    limit = _meta_float(meta, "ramp_limit_pct_per_min") or defaults.setpoints.ramp_limit_pct_per_min
    dt_s, gap, nominal = step_durations(t, None if t.size > 1 else _meta_float(meta, "control_period_s"))

    pv, load, bat = data["pv_w"], data["load_w"], data["battery_w"]
    grid = np.asarray(data["grid_w"], dtype=np.float64)
    charge_avail = _available(data, "p_charge_avail_w", _meta_float(meta, "charge_power_max_w"))
    discharge_avail = _available(data, "p_discharge_avail_w", _meta_float(meta, "discharge_power_max_w"))
    controlled = np.asarray(data["ramp_controlled"], dtype=np.bool_)
    standby = _meta_float(meta, "standby_w") or 0.0
    command = np.asarray(data["battery_cmd_w"], dtype=np.float64) if "battery_cmd_w" in data else None
    soc = np.asarray(data["soc"], dtype=np.float64)

    def loop(step_s: float) -> ramps.Loop:
        def value(key: str, default: float) -> float:
            got = _meta_float(meta, key)
            return default if got is None else got

        b = defaults.battery
        return ramps.Loop(
            soc_min=value("soc_min", b.soc_min), soc_max=value("soc_max", b.soc_max), standby_w=standby,
            charge_max_w=value("charge_power_max_w", b.charge_power_max_w),
            discharge_max_w=value("discharge_power_max_w", b.discharge_power_max_w), period_s=step_s,
            time_constant_s=value("inverter_time_constant_s", defaults.plant.response_time_constant_s),
        )  # fmt: skip

    def segment(lo: int, hi: int, step_s: float) -> ramps.RampCounts:
        part = slice(lo, hi)
        return ramps.count_ramps(
            pv[part],
            step_s,
            nameplate,
            limit,
            definition=ramps.DEFAULT_DEFINITION if definition is None else definition,
            window_s=ramps.DEFAULT_WINDOW_S,
            grid_w=grid[part],
            battery_w=bat[part],
            load_w=load[part],
            charge_avail_w=charge_avail[part],
            discharge_avail_w=discharge_avail[part],
            standby_w=standby,
            ramp_controlled=controlled[part],
            battery_cmd_w=None if command is None else command[part],
            soc=soc[part],
            loop=loop(step_s),
        )

    counts = segment(0, 0, nominal)  # no rows, nothing counted: the sum's start
    for lo, hi, seg_dt in ramp_segments(t, nominal):
        counts += segment(lo, hi, seg_dt)
    finite = np.flatnonzero(np.isfinite(soc))
    soc_start = float(soc[finite[0]]) if finite.size else None
    soc_end = float(soc[finite[-1]]) if finite.size else None
    capacity = _meta_float(meta, "capacity_wh")
    stored = None
    if soc_start is not None and soc_end is not None and capacity is not None:
        stored = (soc_end - soc_start) * capacity
    result = compute_kpis(pv, load, bat, dt_s, ramps=counts, stored_energy_change_wh=stored)
    strategies = sorted({str(s) for s in data.get("strategy", np.array([], dtype=object)) if s})
    gap_rows = np.flatnonzero(gap)
    result["meta"] = {
        "source": "telemetry",
        "from_utc": iso_utc(float(t[0])),
        "to_utc": iso_utc(float(t[-1] + dt_s[-1])),
        "rows": int(t.size),
        "dt_nominal_s": nominal,
        "gaps": int(gap_rows.size),
        "gap_s": float(np.sum(t[gap_rows + 1] - t[gap_rows])) if gap_rows.size else 0.0,
        "strategies": strategies,
        "site": meta.get("site"),
        "soc_start": soc_start,
        "soc_end": soc_end,
        "stored_energy_change_wh": stored,
    }
    return result


_KPI_LABELS: Final = {
    "SCR": "self-consumption ratio",
    "SSR": "self-sufficiency ratio",
    "GRF": "grid relative flow",
    "BCR": "battery charge ratio",
    "EG": "import share of grid exchange",
    "FGU": "from grid / load",
    "TGU": "to grid / load",
    "FBU": "from battery / load",
    "TBU": "to battery / load",
    "CRR": "controlled ramps ratio: raw-PV violations the grid exchange did not see",
    "CRR_commanded": "the paper's CRR: raw-PV violations the core commanded away",
}


def format_kpis(result: Mapping[str, Any], db: str) -> str:
    """The terminal table of `telemetry_kpis`."""
    from controller.kpi import KPI_NAMES

    m = result["meta"]
    e = result["energy_wh"]
    r = result.get("ramps") or {}
    lines = [
        f"telemetry {db}: {m['from_utc']} .. {m['to_utc']} (UTC)",
        f"rows {m['rows']} (with a missing value {e['steps_missing']}), step {m['dt_nominal_s']:g} s, "
        f"gaps {m['gaps']} ({m['gap_s']:.0f} s without records), "
        f"strategy {', '.join(m['strategies']) or 'n/a'}",
        "",
        f"{'KPI':<5}{'[%]':>9}  ",
    ]
    for name in (*KPI_NAMES, "CRR_commanded"):
        value = result.get(name)
        shown = "n/a" if value is None else f"{100.0 * float(value):.2f}"
        lines.append(f"{name:<5}{shown:>9}  {_KPI_LABELS.get(name, '')}")
    lines.append("")
    energies = ("E_load", "E_pv", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery")
    lines.append(
        "energy [kWh]  " + "  ".join(f"{k.removeprefix('E_')} {e[k] / 1000.0:.3f}" for k in energies)
    )
    losses = e.get("losses_wh")
    err = e.get("balance_error")
    lines.append(
        f"battery losses {'n/a' if losses is None else f'{losses / 1000.0:.3f} kWh'}, balance error "
        f"{'n/a' if err is None else f'{100.0 * err:.2g} %'}"
    )
    if r:
        paper = ((r.get("series") or {}).get("pv") or {}).get("per_sample", "n/a")
        lines.append(
            f"ramps ({r['definition']}: {r['description']}; limit {r['limit_pct_per_min']:g} %/min of "
            f"{r['nameplate_w']:g} W, in {r['unit']}): raw PV {r['original']}, metered grid exchange "
            f"{r['grid_violations']}, PV + battery {r['output_violations']}; of the raw PV violations "
            f"{r['controlled']} not seen at the grid, {r['infeasible']} beyond the battery's power; on the "
            f"paper's definition (per sample) {r['commanded']} of {paper} commanded away"
        )
        lines.extend(every_definition_lines(r))
    if len(m["strategies"]) > 1:
        lines.append(f"note: the window spans several strategies ({', '.join(m['strategies'])})")
    return "\n".join(lines)


def every_definition_lines(r: Mapping[str, Any]) -> list[str]:
    """The lines of every definition's counts and of the causes, from kpis.json's ``"ramps"`` entry."""
    lines: list[str] = []
    series = r.get("series") or {}
    for name, label in (("grid", "metered grid exchange"), ("pv", "raw PV")):
        s = series.get(name)
        if not s:
            continue
        w = f"{s['window_s']:g} s"
        step = s["largest_step_w"]
        lines.append(
            f"{label}, every definition: per sample {s['per_sample']}, {w} averages {s['interval_average']} "
            f"(worst start {s['interval_average_worst']}), sliding {w} {s['sliding_window']['samples']} "
            f"samples in {s['sliding_window']['events']} events, largest step "
            f"{'n/a' if step is None else f'{step:.0f} W'}"
        )
    causes = r.get("causes")
    if causes:
        parts = ", ".join(
            f"{c} {causes['samples'][c]} ({causes['events'][c]} events)" for c in causes["samples"]
        )
        lines.append(f"grid's sliding-window violations by cause: {parts}")
    return lines
