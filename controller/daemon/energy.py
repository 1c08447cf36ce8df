"""Energy counted live from the cycle records, as `vrfb-ems kpi` integrates the telemetry rows (pure).

A record's powers hold until the next record; a step longer than a gap (``max(3 x period, 10 s)``: the
daemon stalled or was stopped) counts one nominal period, because what happened in between is not known
(`controller.telemetry_kpis.step_durations`). A record with a missing PV, load or battery power adds to no
flow, as a telemetry row with a missing value adds to no energy total. So the running totals (the
``vrfb_ems_energy_joules_total`` counters, the daily summary line) equal the KPI report of the same rows.
"""

from __future__ import annotations

import math
from typing import Final

from controller.kpi import TOTAL_NAMES, step_totals_w
from controller.telemetry_kpis import GAP_MIN_S

# The exported name of each energy total of `controller.kpi` (the ``flow`` label of the counters).
FLOWS: Final = {
    "E_pv": "pv",
    "E_load": "load",
    "E_from_grid": "grid_import",
    "E_to_grid": "grid_export",
    "E_to_battery": "battery_charge",
    "E_from_battery": "battery_discharge",
}
assert set(FLOWS) == set(TOTAL_NAMES)


class EnergyIntegrator:
    """Turn cycle records into energy per flow [J], one step behind (a step ends at the next record).

    Parameters
    ----------
    period_s : float
        The control period [s]: the duration counted for a step across a gap, and for the last record.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._held: tuple[float, dict[str, float]] | None = None  # (t_utc, powers [W]) of the last record

    def step_s(self, t_from: float, t_to: float) -> float:
        """The duration a record at `t_from` counts for when the next one is at `t_to` [s]."""
        dt = t_to - t_from
        if dt < 0:
            return 0.0  # a clock that stepped back: nothing to count
        return self.period_s if dt > max(3.0 * self.period_s, GAP_MIN_S) else dt

    def add(
        self, t_utc: float, pv_w: float | None, load_w: float | None, battery_w: float | None
    ) -> dict[str, float]:
        """Take one record; the energy [J] per flow (`FLOWS` names) of the step that this record ended."""
        out: dict[str, float] = {}
        if self._held is not None:
            t0, watts = self._held
            seconds = self.step_s(t0, t_utc)
            out = {FLOWS[name]: w * seconds for name, w in watts.items()}
        powers: dict[str, float] = {}
        if _finite(pv_w) and _finite(load_w) and _finite(battery_w):
            powers = step_totals_w(pv_w, load_w, battery_w)  # type: ignore[arg-type]
        self._held = (t_utc, powers)
        return out

    def finish(self) -> dict[str, float]:
        """The energy [J] of the last record, counted for one nominal period (the end of a run)."""
        if self._held is None:
            return {}
        _, watts = self._held
        self._held = None
        return {FLOWS[name]: w * self.period_s for name, w in watts.items()}


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)
