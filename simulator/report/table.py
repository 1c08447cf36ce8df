"""The KPI table of a simulation as text, like the paper's Table 4 (pure: results in, text out)."""

from __future__ import annotations

from typing import Any

from controller.kpi import KPI_NAMES
from controller.ramps import CAUSES
from simulator.report.results import IDEAL, PAPER_TABLE4, RAMP_METHOD_NAMES, STRATEGY_LABELS, KpiResults

_ENERGY_ROWS = ("E_load", "E_pv", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery")


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100.0 * float(x):.2f}"


def strategy_of(name: str) -> str:
    """The strategy of a result name: "scm-rr-limiter" -> "scm-rr" (several ramp methods side by side)."""
    for method in RAMP_METHOD_NAMES:
        if name.endswith("-" + method):
            return name.removesuffix("-" + method)
    return name


def strategy_label(name: str) -> str:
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
# The rows of every definition's counts (kpis["ramps"]["series"][name][key]), `w`: the window.
EVERY_DEFINITION_ROWS = (
    ("per_sample", "per sample"),
    ("interval_average", "{w} averages"),
    ("interval_average_worst", "{w} averages, worst start"),
    ("sliding_samples", "sliding {w}, samples"),
    ("sliding_events", "sliding {w}, events"),
    ("largest_step_w", "largest step [W]"),
    ("max_w", "peak (import) [W]"),
)


def _every_definition(series: dict[str, Any] | None, key: str) -> str:
    """A cell of the every-definition block: the grid's count, the raw PV's in brackets."""
    if not series or "grid" not in series:
        return "n/a"

    def one(entry: dict[str, Any]) -> str:
        if key.startswith("sliding_"):
            value = entry["sliding_window"][key.removeprefix("sliding_")]
        else:
            value = entry[key]
        return "n/a" if value is None else f"{value:.0f}" if key.endswith("_w") else str(value)

    return f"{one(series['grid'])} ({one(series['pv'])})" if "pv" in series else one(series["grid"])


def format_kpi_table(results: KpiResults) -> str:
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
        head += [strategy_label(name), "paper"]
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
    if any("curtailed_wh" in r.kpis for r in results.values()):  # a PV inverter that may curtail
        for key, label, scale in (
            ("curtailed_wh", "curtailed", 1e-3),
            ("curtailed_pct_of_pv", "curtailed [%]", 1.0),
        ):
            row = [label]
            for name in names:
                value = results[name].kpis.get(key)
                row += ["n/a" if value is None else f"{value * scale:.2f}", ""]
            rows.append([*row, ""])
    row = ["balance err [%]"]
    for name in names:
        err = results[name].kpis.get("energy_wh", {}).get("balance_error")
        row += ["n/a" if err is None else f"{100.0 * err:.2g}", ""]
    rows.append([*row, ""])
    rows.append([""] * len(head))
    rows.append(["ramp violations"] + [""] * (len(head) - 1))
    definitions = {str((r.kpis.get("ramps") or {}).get("definition")) for r in results.values()}
    rows[-1][0] = f"ramp violations ({', '.join(sorted(definitions))})"
    for key, label in RAMP_ROWS:
        row = [label + (" (paper def.)" if key == "commanded" else "")]
        for name in names:
            value = (results[name].kpis.get("ramps") or {}).get(key)
            row += ["n/a" if value is None else str(value), ""]
        rows.append([*row, ""])
    windows = {((r.kpis.get("ramps") or {}).get("series") or {}).get("grid", {}).get("window_s")
               for r in results.values()} - {None}  # fmt: skip
    if windows:
        w = f"{min(windows):g} s"
        rows.append([""] * len(head))
        rows.append(["grid exchange (raw PV)"] + [""] * (len(head) - 1))
        for key, label in EVERY_DEFINITION_ROWS:
            row = [label.format(w=w)]
            for name in names:
                row += [_every_definition((results[name].kpis.get("ramps") or {}).get("series"), key), ""]
            rows.append([*row, ""])
    if any((r.kpis.get("ramps") or {}).get("causes") for r in results.values()):
        rows.append([""] * len(head))
        rows.append(["grid, sliding, by cause"] + [""] * (len(head) - 1))
        for cause in CAUSES:
            row = [f"{cause} (samples/events)"]
            for name in names:
                causes = (results[name].kpis.get("ramps") or {}).get("causes")
                cell = "n/a" if not causes else f"{causes['samples'][cause]} / {causes['events'][cause]}"
                row += [cell, ""]
            rows.append([*row, ""])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(_cells(r, widths)).rstrip() for r in rows]
    lines.insert(1, "-" * max(len(line) for line in lines))
    lines.append("")
    lines.append(_ramp_note(results))
    lines.append(
        "CRR = raw-PV violations the grid exchange did not see / raw-PV violations (the outcome, on the "
        "definition above); CRR_commanded = those the controller commanded away, on the paper's definition "
        "(per sample; the paper's count, beside its Table 4 CRR). Rows 'raw, ...' count raw-PV violations: "
        "not seen at the grid, beyond the battery's available power, commanded away. 'grid exchange (raw "
        "PV)': every definition's count; the worst start is the worst of every start of the intervals. "
        "By cause: each sliding-window violation of the grid (docs/kpis.md)."
    )
    if any("curtailed_wh" in r.kpis for r in results.values()):
        lines.append(
            "curtailed = the PV the PV inverter was limited to hold back [kWh], and its share of "
            "the PV available [%]; E_pv is the PV delivered; the raw-PV ramps are the available PV's."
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


def _ramp_note(results: KpiResults) -> str:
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
