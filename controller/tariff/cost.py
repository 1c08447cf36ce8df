"""The cost of the grid exchange under a tariff, from the metered grid series and the calendar alone (pure).

Each step's energy is its grid power times its duration, priced at the period of the step's start instant
(a step of 2 s never straddles a period boundary: every boundary is on a whole minute): import at the
period's import price, export at its export price. ``total_eur`` is the energy cost, import cost less
export revenue; the standing charge is kept apart (``standing_eur``: the schedule's EUR/day over the
priced time). ``no_battery_eur`` prices the same load and PV with no battery, ``load - pv``, on the same
calendar. One place computes it all (`CostAccumulator`): ``kpis.json`` of `vrfb-ems simulate` and of the
telemetry (`vrfb-ems kpi`, `vrfb-ems report`, a HIL run), the daemon's /metrics, its live page and its
daily summary (`CostAccumulator.add_step`, one step at a time, the code from `CodeCache`).
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from controller.tariff.calendar import UNPRICED, TariffCalendar

FloatArray = npt.NDArray[np.float64]

J_PER_KWH: Final = 3.6e6
SERIES: Final = ("import_kwh", "export_kwh", "nb_import_kwh", "nb_export_kwh", "seconds")
SOURCE: Final = "metered grid power x step duration x the price of the step's period (tariff calendar)"


class CostAccumulator:
    """Energy per tariff code over consecutive chunks of steps, and the ``cost`` entry of kpis.json.

    Parameters
    ----------
    calendar : TariffCalendar
        The tariff's calendar.
    """

    def __init__(self, calendar: TariffCalendar) -> None:
        self.calendar = calendar
        self._n = len(calendar.codes) + 1  # the last row: unpriced steps
        self._sums = np.zeros((self._n, len(SERIES)))
        self._steps = np.zeros(self._n, dtype=np.int64)
        self._missing = 0

    def add(
        self,
        t_utc: npt.ArrayLike,
        grid_w: npt.ArrayLike,
        dt_s: float | npt.ArrayLike,
        *,
        no_battery_w: npt.ArrayLike | None = None,
        codes: npt.ArrayLike | None = None,
    ) -> None:
        """The next chunk: step start instants [s UTC], grid power [W] (+ = import), step durations [s] (one
        or one per step), and the grid power with no battery, ``load - pv`` [W]. A step whose grid power is
        NaN is counted in ``steps_missing`` (its time still carries the standing charge). `codes`: the
        calendar's codes of `t_utc`, when the caller has them already."""
        t = np.asarray(t_utc, dtype=np.float64)
        grid = np.asarray(grid_w, dtype=np.float64)
        if grid.shape != t.shape:
            raise ValueError(f"shape mismatch: t_utc {t.shape}, grid_w {grid.shape}")
        seconds = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), t.shape)
        net = None if no_battery_w is None else np.asarray(no_battery_w, dtype=np.float64)
        if net is not None and net.shape != t.shape:
            raise ValueError(f"shape mismatch: t_utc {t.shape}, no_battery_w {net.shape}")
        code = self.calendar.lookup(t) if codes is None else np.asarray(codes, dtype=np.int64)
        row = np.where(code == UNPRICED, self._n - 1, code).astype(np.int64)
        ok = np.isfinite(grid) & np.isfinite(seconds)
        self._missing += int(t.size - np.count_nonzero(ok))
        counted = np.where(ok, seconds, 0.0) / J_PER_KWH  # [h] x 1/1000: W -> kWh
        kwh = np.where(ok, grid, 0.0) * counted
        columns = [np.maximum(kwh, 0.0), np.maximum(-kwh, 0.0)]
        if net is not None:
            nb = np.where(ok & np.isfinite(net), net, 0.0) * counted
            columns += [np.maximum(nb, 0.0), np.maximum(-nb, 0.0)]
        else:
            columns += [np.zeros(t.size), np.zeros(t.size)]
        columns.append(np.where(np.isfinite(seconds), seconds, 0.0))  # the standing charge's time
        for j, x in enumerate(columns):
            self._sums[:, j] += np.bincount(row, weights=x, minlength=self._n)
        self._steps += np.bincount(row[ok], minlength=self._n)

    def add_step(self, code: int, grid_w: float | None, seconds: float, no_battery_w: float | None) -> None:
        """One step (the daemon's cycle), with its code already looked up."""
        row = self._n - 1 if code == UNPRICED else code
        if not math.isfinite(seconds) or seconds <= 0:
            return
        self._sums[row, 4] += seconds
        if grid_w is None or not math.isfinite(grid_w):
            self._missing += 1
            return
        kwh = grid_w * seconds / J_PER_KWH
        self._sums[row, 0] += max(kwh, 0.0)
        self._sums[row, 1] += max(-kwh, 0.0)
        if no_battery_w is not None and math.isfinite(no_battery_w):
            nb = no_battery_w * seconds / J_PER_KWH
            self._sums[row, 2] += max(nb, 0.0)
            self._sums[row, 3] += max(-nb, 0.0)
        self._steps[row] += 1

    # -- what it sums to

    def eur_by_code(self) -> dict[str, FloatArray]:
        """Per code (unpriced last, 0): import cost, export revenue, no-battery import and export [EUR]."""
        imp = np.nan_to_num(self.calendar.import_price)
        exp = np.nan_to_num(self.calendar.export_price)
        s = self._sums
        return {
            "import_eur": s[:, 0] * imp,
            "export_eur": s[:, 1] * exp,
            "nb_import_eur": s[:, 2] * imp,
            "nb_export_eur": s[:, 3] * exp,
        }

    def totals_by_period(self) -> dict[str, dict[str, float]]:
        """Per period name: kWh and EUR each way (schedules sharing a name add up)."""
        eur = self.eur_by_code()
        out: dict[str, dict[str, float]] = {}
        for code, (_, period) in enumerate(self.calendar.codes):
            e = out.setdefault(period, dict.fromkeys(
                ("import_kwh", "export_kwh", "import_eur", "export_eur", "no_battery_eur"), 0.0))  # fmt: skip
            e["import_kwh"] += float(self._sums[code, 0])
            e["export_kwh"] += float(self._sums[code, 1])
            e["import_eur"] += float(eur["import_eur"][code])
            e["export_eur"] += float(eur["export_eur"][code])
            e["no_battery_eur"] += float(eur["nb_import_eur"][code] - eur["nb_export_eur"][code])
        for e in out.values():
            e["total_eur"] = e["import_eur"] - e["export_eur"]
        return out

    def result(self) -> dict[str, Any]:
        """The ``cost`` entry of kpis.json (JSON-ready; docs/kpis.md)."""
        eur = self.eur_by_code()
        import_eur = math.fsum(eur["import_eur"])
        export_eur = math.fsum(eur["export_eur"])
        no_battery = math.fsum(eur["nb_import_eur"]) - math.fsum(eur["nb_export_eur"])
        per_schedule = np.bincount(
            np.maximum(self.calendar.code_schedule[:-1], 0), weights=self._sums[:-1, 4],
            minlength=len(self.calendar.tariff.schedules),
        )  # fmt: skip
        standing = math.fsum(per_schedule * self.calendar.standing_eur_per_day[:-1] / 86400.0)
        unpriced = self._sums[-1]
        total = import_eur - export_eur
        return {
            "tariff": self.calendar.tariff.name,
            "currency": self.calendar.tariff.currency,
            "total_eur": total,
            "import_eur": import_eur,
            "export_eur": export_eur,
            "standing_eur": standing,
            "no_battery_eur": no_battery,
            "savings_eur": no_battery - total,
            "import_kwh": math.fsum(self._sums[:-1, 0]),
            "export_kwh": math.fsum(self._sums[:-1, 1]),
            "by_period": self.totals_by_period(),
            "steps": int(self._steps[:-1].sum()),
            "steps_missing": self._missing,
            "steps_unpriced": int(self._steps[-1]),
            "unpriced_kwh": {"import": float(unpriced[0]), "export": float(unpriced[1])},
            "source": SOURCE,
        }


class CodeCache:
    """The calendar's code of one instant after another (the daemon's cycles): asked once per minute.

    Periods change on whole minutes of UTC too: every zone's offset is a whole number of minutes.
    """

    def __init__(self, calendar: TariffCalendar) -> None:
        self.calendar = calendar
        self._minute: int | None = None
        self._code = UNPRICED

    def code(self, t_utc: float) -> int:
        """The code at `t_utc` [s UTC]."""
        minute = math.floor(t_utc / 60.0)
        if minute != self._minute:
            self._minute, self._code = minute, int(self.calendar.lookup(np.array([t_utc]))[0])
        return self._code


def cost_lines(cost: dict[str, Any] | None) -> list[str]:
    """The ``cost`` entry in a few lines of text (`vrfb-ems kpi`, the report's table)."""
    if cost is None:
        return ["cost: no tariff configured"]
    if "error" in cost:
        return [f"cost: not computed: {cost['error']}"]
    cur = cost.get("currency", "EUR")
    periods = cost.get("by_period") or {}
    per = ", ".join(f"{p} {float(e['total_eur']):.2f}" for p, e in periods.items())
    lines = [
        f"cost [{cur}] ({cost.get('tariff')}): energy {float(cost['total_eur']):.2f} = import "
        f"{float(cost['import_eur']):.2f} - export {float(cost['export_eur']):.2f}; no battery "
        f"{float(cost['no_battery_eur']):.2f} (saved {float(cost['savings_eur']):.2f}); standing charge "
        f"{float(cost['standing_eur']):.2f} apart",
        f"cost by period [{cur}]: {per}",
    ]
    if cost.get("steps_unpriced"):
        lines.append(f"cost: {cost['steps_unpriced']} steps before the tariff's first schedule, not priced")
    return lines


_SUMMED: Final = ("total_eur", "import_eur", "export_eur", "standing_eur", "no_battery_eur", "savings_eur",
                  "import_kwh", "export_kwh", "steps", "steps_missing", "steps_unpriced")  # fmt: skip


def add_costs(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """The ``cost`` entries of two periods together (a report read a day at a time); an entry with an
    ``error`` wins, as nothing can be added to it."""
    if "error" in a or "error" in b:
        return a if "error" in a else b
    out = {**a, **{k: a[k] + b[k] for k in _SUMMED}}
    periods = {p: dict(e) for p, e in a["by_period"].items()}
    for p, e in b["by_period"].items():
        mine = periods.setdefault(p, dict.fromkeys(e, 0.0))
        for k, v in e.items():
            mine[k] = mine.get(k, 0.0) + v
    out["by_period"] = periods
    out["unpriced_kwh"] = {k: a["unpriced_kwh"][k] + b["unpriced_kwh"][k] for k in a["unpriced_kwh"]}
    return out


def cost_summary(cost: dict[str, Any]) -> dict[str, Any]:
    """The short form of a ``cost`` entry: the totals and each period's energy cost, rounded [EUR]."""
    keys = ("total_eur", "import_eur", "export_eur", "no_battery_eur", "savings_eur", "standing_eur")
    return {
        **{k: round(float(cost[k]), 4) for k in keys},
        "import_kwh": round(float(cost["import_kwh"]), 3),
        "export_kwh": round(float(cost["export_kwh"]), 3),
        "by_period": {p: round(float(e["total_eur"]), 4) for p, e in cost["by_period"].items()},
    }
