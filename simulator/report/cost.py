"""The cost block of a report: each result's ``cost`` entry (`controller.tariff.cost`) as a text table
(pure: results in, text out), printed under the KPI table by `vrfb-ems simulate` (None when no result has
a cost: no tariff configured); the value of the stored energy's change; the cost per day's chart."""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from simulator.report.results import KpiResults
from simulator.report.table import strategy_label

ROWS = (
    ("total_eur", "energy cost"),
    ("import_eur", "  import"),
    ("export_eur", "  export revenue"),
    ("no_battery_eur", "no battery"),
    ("savings_eur", "saved by the battery"),
    ("standing_eur", "standing charge (apart)"),
    ("stored_change_eur", "stored energy change, valued"),
    ("total_less_stored_eur", "energy cost less it"),
)


def add_stored_value(cost: dict[str, Any], stored_change_wh: float) -> None:
    """Value the change of the battery's stored energy over a run, for runs that end at different SOCs:
    `stored_change_kwh` (the model's stored energy at the end less at the start), `stored_change_eur` (it
    at the run's mean import price, import_eur / import_kwh: what the energy in store cost to buy) and
    `total_less_stored_eur` (the energy cost less it). An estimate beside `total_eur`, which it leaves as
    it is: a run that ends with energy bought for the day after is not charged for it twice."""
    kwh = float(stored_change_wh) / 1000.0
    imported = float(cost.get("import_kwh") or 0.0)
    price = float(cost["import_eur"]) / imported if imported > 0 else 0.0
    cost["stored_change_kwh"] = round(kwh, 3)
    cost["stored_change_eur"] = kwh * price
    cost["total_less_stored_eur"] = float(cost["total_eur"]) - kwh * price


def format_cost_table(results: KpiResults) -> str | None:
    """The cost of every result [EUR], in rows; None when none has a ``cost`` entry."""
    costs: dict[str, Mapping[str, Any]] = {
        name: r.kpis["cost"] for name, r in results.items() if r.kpis.get("cost") is not None
    }
    if not costs:
        return None
    return cost_table({strategy_label(name): c for name, c in costs.items()})


def cost_table(costs: Mapping[str, Mapping[str, Any]]) -> str:
    """Columns: label -> a ``cost`` entry; rows: the totals, then the energy cost of each period."""
    first = next(iter(costs.values()))
    periods: list[str] = []
    for c in costs.values():
        periods += [p for p in c.get("by_period") or {} if p not in periods]
    rows = [[f"cost [{first.get('currency', 'EUR')}]", *costs]]
    for key, label in ROWS:
        rows.append([label, *(_eur(c.get(key)) for c in costs.values())])
    for p in periods:
        cells = [_eur((c.get("by_period") or {}).get(p, {}).get("total_eur")) for c in costs.values()]
        rows.append([f"  in {p}", *cells])
    rows.append(["import [kWh]", *(_kwh(c.get("import_kwh")) for c in costs.values())])
    rows.append(["export [kWh]", *(_kwh(c.get("export_kwh")) for c in costs.values())])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(_cells(r, widths)).rstrip() for r in rows]
    lines.insert(1, "-" * max(len(line) for line in lines))
    unpriced = sum(int(c.get("steps_unpriced") or 0) for c in costs.values())
    lines.append("")
    lines.append(
        f"tariff {first.get('tariff')}: energy cost = import cost - export revenue, from the metered grid "
        "power and the tariff's periods; no battery = the same load and PV without it (docs/tariffs.md)"
    )
    if unpriced:
        lines.append(f"note: {unpriced} steps fall before the tariff's first schedule: not priced")
    return "\n".join(lines)


def _cells(row: list[str], widths: list[int]) -> list[str]:
    return [c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]


def _eur(x: Any) -> str:
    return "n/a" if x is None else f"{float(x):.2f}"


def _kwh(x: Any) -> str:
    return "n/a" if x is None else f"{float(x):.1f}"


def cost_per_day_plot(days: Sequence[dt.date], costs: Mapping[str, Sequence[float]], path: Path) -> Path:
    """Bars of each run's energy cost per local day [EUR] (cost_per_day.csv, drawn)."""
    import numpy as np

    from simulator.report.plots import new_figure, save_figure

    fig = new_figure(max(6.0, min(0.5 * len(days) * max(len(costs), 1) + 3.0, 40.0)), 4.0)
    ax = fig.add_subplot()
    x = np.arange(len(days), dtype=np.float64)
    width = 0.8 / max(len(costs), 1)
    for i, (name, cost) in enumerate(costs.items()):
        values = np.array([cost[d] if d < len(cost) else np.nan for d in range(len(days))])
        ax.bar(x + (i - (len(costs) - 1) / 2.0) * width, values, width, label=strategy_label(name))
    step = max(1, len(days) // 20)
    ax.set_xticks(x[::step], [d.isoformat() for d in days[::step]], rotation=45, ha="right", fontsize="small")
    ax.set_ylabel("energy cost [EUR/day]")
    ax.set_title("Energy cost per day (import cost - export revenue, from the metered grid)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small")
    return save_figure(fig, path)
