"""The planner's input and output: `PlanInputs` (forecasts, prices and limits per step, validated) and
`Plan` (the plan table). Units: W, EUR/kWh, SOC 0..1; the LP that turns one into the other is
`controller.planner.lp`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from controller.planner.curve import EfficiencyCurve
from controller.planner.errors import PlanError

FloatArray = npt.NDArray[np.float64]

STEP_S: Final = 900.0
MAX_STEPS: Final = 7 * 96  # a week of 15-min steps
MAX_PRICE_EUR_PER_KWH: Final = 10.0  # a larger |price| is a unit slip (EUR/MWh, cents)
MAX_POWER_W: Final = 1e8


@dataclass(frozen=True, eq=False)  # arrays: compared by identity
class PlanInputs:
    """Everything one solve needs, per 15-min step (arrays of equal length, float64, read-only).

    t_utc : step start times [s UTC], spaced by `step_s`.
    load_w, pv_w : forecast mean load and PV AC power per step [W], >= 0.
    import_price, export_price : [EUR/kWh] per step; negative allowed, NaN not.
    soc_now : the SOC at the first step's start [0..1].
    capacity_wh, capacity_soc_span : battery.capacity_wh [Wh], battery.capacity_soc_span [-].
    soc_min, soc_max : the battery's SOC window [0..1]; soc_reserve : ramp control's reserve at each end.
    charge_power_max_w, discharge_power_max_w : AC inverter limits [W]; standby_w : AC standby [W].
    curve : the piecewise efficiency (`EfficiencyCurve`).
    import_cap_w, export_cap_w : grid caps [W] or None (no cap); soft, at
        `controller.planner.lp.CAP_PENALTY_EUR_PER_KWH`.
    throughput_eur_per_kwh : cost per kWh of AC charge + discharge [EUR/kWh] (wear), >= 0.
    step_s : step length [s].
    """

    t_utc: FloatArray
    load_w: FloatArray
    pv_w: FloatArray
    import_price: FloatArray
    export_price: FloatArray
    soc_now: float
    capacity_wh: float
    capacity_soc_span: float
    soc_min: float
    soc_max: float
    soc_reserve: float
    charge_power_max_w: float
    discharge_power_max_w: float
    standby_w: float
    curve: EfficiencyCurve
    import_cap_w: float | None = None
    export_cap_w: float | None = None
    throughput_eur_per_kwh: float = 0.0
    step_s: float = STEP_S

    def __post_init__(self) -> None:
        arrays = ("t_utc", "load_w", "pv_w", "import_price", "export_price")
        for name in arrays:
            try:
                a = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise PlanError(f"plan inputs: {name} is not an array of numbers") from None
            if a.ndim != 1:
                raise PlanError(f"plan inputs: {name} must be 1-D, got shape {a.shape}")
            if not np.isfinite(a).all():
                raise PlanError(
                    f"plan inputs: {name} has {int((~np.isfinite(a)).sum())} NaN or infinite values"
                )
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        n = self.t_utc.size
        if not 1 <= n <= MAX_STEPS:
            raise PlanError(f"plan inputs: {n} steps; 1..{MAX_STEPS} allowed")
        for name in arrays[1:]:
            if getattr(self, name).size != n:
                raise PlanError(f"plan inputs: {name} has {getattr(self, name).size} steps, t_utc has {n}")
        _number(self, "step_s", lo=60.0, hi=86400.0)
        if n > 1 and not np.allclose(np.diff(self.t_utc), self.step_s, rtol=0, atol=1e-3):
            raise PlanError(f"plan inputs: t_utc must be spaced by step_s ({self.step_s:g} s)")
        for name in ("load_w", "pv_w"):
            a = getattr(self, name)
            if a.min() < 0 or a.max() > MAX_POWER_W:
                raise PlanError(f"plan inputs: {name} must be in 0..{MAX_POWER_W:g} W")
        for name in ("import_price", "export_price"):
            if np.abs(getattr(self, name)).max() > MAX_PRICE_EUR_PER_KWH:
                raise PlanError(
                    f"plan inputs: {name} beyond +-{MAX_PRICE_EUR_PER_KWH:g} EUR/kWh (a price in EUR/MWh?)"
                )
        _number(self, "soc_now", lo=0.0, hi=1.0)
        _number(self, "capacity_wh", lo=1.0, hi=1e10)
        _number(self, "capacity_soc_span", lo=0.01, hi=1.0)
        _number(self, "soc_min", lo=0.0, hi=1.0)
        _number(self, "soc_max", lo=0.0, hi=1.0)
        _number(self, "soc_reserve", lo=0.0, hi=0.5)
        if not self.soc_min + self.soc_reserve < self.soc_max - self.soc_reserve:
            raise PlanError(
                f"plan inputs: no SOC window: soc_min {self.soc_min:g} + reserve {self.soc_reserve:g} is not "
                f"below soc_max {self.soc_max:g} - reserve"
            )
        _number(self, "charge_power_max_w", lo=1.0, hi=MAX_POWER_W)
        _number(self, "discharge_power_max_w", lo=1.0, hi=MAX_POWER_W)
        _number(self, "standby_w", lo=0.0, hi=MAX_POWER_W)
        _number(self, "throughput_eur_per_kwh", lo=0.0, hi=MAX_PRICE_EUR_PER_KWH)
        for name in ("import_cap_w", "export_cap_w"):
            if getattr(self, name) is not None:
                _number(self, name, lo=0.0, hi=MAX_POWER_W)
        if not isinstance(self.curve, EfficiencyCurve):
            raise PlanError(f"plan inputs: curve must be an EfficiencyCurve, got {type(self.curve).__name__}")

    @property
    def steps(self) -> int:
        return int(self.t_utc.size)

    @property
    def window(self) -> tuple[float, float]:
        """The SOC window the plan keeps to [0..1]: the battery's, less the ramp reserve at each end."""
        return self.soc_min + self.soc_reserve, self.soc_max - self.soc_reserve


def _number(inputs: PlanInputs, name: str, *, lo: float, hi: float) -> None:
    v = getattr(inputs, name)
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating) or not lo <= float(v) <= hi:
        raise PlanError(f"plan inputs: {name} must be a number in {lo:g}..{hi:g}, got {v!r}")


@dataclass(frozen=True, eq=False)
class Plan:
    """The plan, per step (arrays [W] unless said; + values, one direction each).

    charge_w, discharge_w : battery AC power. import_w, export_w : grid exchange (caps included).
    curtail_w : PV the plan curtails. soc : SOC at each step's end [0..1]. cost_eur : the step's energy
    cost, import - export [EUR]. import_over_cap_w, export_over_cap_w : the part beyond a cap.
    soc_outside_window : how far each step's SOC is outside the window [SOC].
    status : "optimal" (LP) or "optimal, N steps with binaries" (see docs/planner.md).
    warnings : one line each: a cap exceeded, the SOC outside its window.
    """

    t_utc: FloatArray
    step_s: float
    soc_start: float
    charge_w: FloatArray
    discharge_w: FloatArray
    import_w: FloatArray
    export_w: FloatArray
    curtail_w: FloatArray
    soc: FloatArray
    cost_eur: FloatArray
    import_over_cap_w: FloatArray
    export_over_cap_w: FloatArray
    soc_outside_window: FloatArray
    objective_eur: float
    terminal_value_eur: float
    solve_time_s: float
    status: str
    binary_steps: int = 0
    warnings: tuple[str, ...] = field(default=())

    @property
    def total_cost_eur(self) -> float:
        """The plan's energy cost over the horizon [EUR] (no throughput cost, no terminal value)."""
        return float(self.cost_eur.sum())

    @property
    def grid_charge_w(self) -> FloatArray:
        """The charge power drawn from the grid per step [W]: the part of the charge the PV does not cover."""
        return np.minimum(self.charge_w, self.import_w)

    def step_at(self, t_utc: float) -> int | None:
        """The index of the step that holds an instant [s UTC]; None before or after the plan."""
        i = int(np.floor((t_utc - float(self.t_utc[0])) / self.step_s)) if np.isfinite(t_utc) else -1
        return i if 0 <= i < self.t_utc.size else None

    def table(self) -> dict[str, list[float]]:
        """The plan as columns of plain numbers (JSON-ready: status, the live page, the report)."""
        columns = ("t_utc", "charge_w", "discharge_w", "import_w", "export_w", "curtail_w", "soc", "cost_eur")
        return {name: [float(v) for v in getattr(self, name)] for name in columns}

    def soc_target(self, t_utc: float) -> float:
        """The plan's SOC at an instant [0..1]: linear within a step, held past the ends."""
        x = np.concatenate([self.t_utc[:1], self.t_utc + self.step_s])
        y = np.concatenate([[self.soc_start], self.soc])
        return float(np.interp(t_utc, x, y))
