"""What the 2 s loop takes from a plan (pure): per step, the SOC floor SCM discharges no lower than, and
the grid charge with the SOC it stops at. `controller.core.step` follows them (strategy scm-rr-plan);
docs/planner.md says why a floor, not the plan's battery power.

The floor of a step is the lowest SOC the plan reaches from it to the end of its price period (the
steps that follow at the same import price), and no higher than the plan's SOC at the step's start. So
within a period SCM spends the battery when the load comes, not when the forecast put it (the same
price either way), but it never spends what the plan keeps for a dearer period; where the plan holds
(a cheap period ahead of a dear one), the floor is the SOC itself and the battery rests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.planner.plan import Plan

FloatArray = npt.NDArray[np.float64]

PRICE_TOLERANCE = 1e-9
"""Two steps whose import prices differ by less than this [EUR/kWh] are of one price period."""


@dataclass(frozen=True)
class Guidance:
    """The plan's word for one instant: NaN floor = no plan (the paper's rule then)."""

    floor_soc: float
    charge_w: float
    charge_soc: float
    step: int | None = None

    @property
    def in_force(self) -> bool:
        return math.isfinite(self.floor_soc)


NO_PLAN = Guidance(math.nan, 0.0, math.nan)


@dataclass(frozen=True, eq=False)
class FollowedPlan:
    """A plan with what the loop follows of it, per step (see the module's docstring)."""

    plan: Plan
    import_price: FloatArray
    floor_soc: FloatArray
    charge_w: FloatArray
    charge_soc: FloatArray

    @classmethod
    def of(
        cls,
        plan: Plan,
        import_price: FloatArray,
        grid_charge_min_w: float = 0.0,
        efficient_charge_w: float = 0.0,
    ) -> FollowedPlan:
        """What the loop follows of `plan`. A planned grid charge below `grid_charge_min_w` is dropped;
        one below `efficient_charge_w` (the power the charge is most efficient at: the first segment of
        the LP's hull) is raised to it, and it stops at the step's planned SOC: the LP's hull prices a low
        mean charge at the efficient power's efficiency, which running at that power for part of the step
        gives, and running at the low power would not (the pumps)."""
        price = np.asarray(import_price, dtype=np.float64)
        if price.shape != plan.soc.shape:
            raise ValueError(f"{price.size} prices for a plan of {plan.soc.size} steps")
        start = np.concatenate([[plan.soc_start], plan.soc[:-1]])
        ahead = plan.soc.copy()  # the lowest SOC from each step to its price period's end
        for i in range(ahead.size - 2, -1, -1):
            if abs(price[i + 1] - price[i]) < PRICE_TOLERANCE:
                ahead[i] = min(ahead[i], ahead[i + 1])
        grid = plan.grid_charge_w
        charge = np.where(grid >= max(grid_charge_min_w, 1.0), np.maximum(grid, efficient_charge_w), 0.0)
        return cls(plan, price, np.minimum(start, ahead), charge, plan.soc.copy())

    def at(self, t_utc: float) -> Guidance:
        """The guidance for an instant [s UTC]; `NO_PLAN` before or after the plan."""
        i = self.plan.step_at(t_utc)
        if i is None:
            return NO_PLAN
        return Guidance(float(self.floor_soc[i]), float(self.charge_w[i]), float(self.charge_soc[i]), i)


def apply(sp: Any, guidance: Guidance) -> None:
    """Write the guidance into a setpoint record in either form `controller.core.step` takes (a record
    array, or `controller.decision.plain`'s one-element list), in place."""
    row = sp[0]
    if isinstance(sp, np.ndarray):
        row["plan_floor_soc"] = guidance.floor_soc
        row["plan_charge_w"] = guidance.charge_w
        row["plan_charge_soc"] = guidance.charge_soc
    else:
        row.plan_floor_soc = guidance.floor_soc
        row.plan_charge_w = guidance.charge_w
        row.plan_charge_soc = guidance.charge_soc
