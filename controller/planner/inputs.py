"""`PlanInputs` from what the controller has: the configuration, the tariff calendar, a PV forecast.

The builders `controller.planner.cycle.plan_cycle` calls (the daemon and the simulator alike); pure.
"""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import numpy.typing as npt

from config.schema import Config
from controller.planner.curve import REFERENCE_SITE_CURVE, EfficiencyCurve
from controller.planner.errors import PlanError
from controller.planner.plan import STEP_S, PlanInputs
from controller.pvforecast.base import PvForecast
from controller.tariff.calendar import UNPRICED, TariffCalendar

FloatArray = npt.NDArray[np.float64]


def step_starts(now_utc: float, steps: int, step_s: float = STEP_S) -> FloatArray:
    """The start times [s UTC] of `steps` steps, the first the step that holds `now_utc`."""
    if not math.isfinite(now_utc) or steps < 1:
        raise PlanError(f"planner: bad horizon: now {now_utc!r}, {steps!r} steps")
    first = math.floor(now_utc / step_s) * step_s
    return first + step_s * np.arange(steps, dtype=np.float64)


def step_prices(calendar: TariffCalendar, t_utc: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(import, export) price [EUR/kWh] of each step, taken at its start (ERSE's periods change on the
    quarter hour). PlanError when a step is not priced (before the tariff's first schedule)."""
    codes = calendar.lookup(t_utc)
    if (codes == UNPRICED).any():
        first = float(t_utc[int(np.argmax(codes == UNPRICED))])
        when = dt.datetime.fromtimestamp(first, dt.UTC).isoformat(timespec="minutes")
        raise PlanError(f"planner: the tariff does not price the step of {when} (before its first schedule)")
    return calendar.import_price[codes], calendar.export_price[codes]


def step_pv(forecast: PvForecast, t_utc: FloatArray) -> FloatArray:
    """The forecast's mean PV power [W] over each step: the forecast step that holds it (an hourly
    forecast gives each of its quarter hours its hour's mean). PlanError when the forecast does not cover
    the horizon."""
    f = forecast
    if f.t_utc.size == 0 or t_utc[0] < f.t_utc[0] or t_utc[-1] >= f.t_utc[-1] + f.step_s:
        raise PlanError(f"planner: the PV forecast ({f.source}) does not cover the horizon")
    index = np.floor((t_utc - f.t_utc[0]) / f.step_s).astype(np.int64)
    return np.asarray(f.power_w[index], dtype=np.float64)


def inputs_from_config(
    config: Config,
    *,
    t_utc: FloatArray,
    load_w: FloatArray,
    pv_w: FloatArray,
    import_price: FloatArray,
    export_price: FloatArray,
    soc_now: float,
    curve: EfficiencyCurve = REFERENCE_SITE_CURVE,
    throughput_eur_per_kwh: float = 0.0,
) -> PlanInputs:
    """The plan inputs with the battery, the caps and the ramp reserve of `config` (the reserve counts
    when ramp control is the limiter, which keeps it)."""
    bat, sp = config.battery, config.setpoints
    reserve = sp.ramp_control.soc_reserve if sp.ramp_control.method == "limiter" else 0.0
    return PlanInputs(
        t_utc=t_utc,
        load_w=load_w,
        pv_w=pv_w,
        import_price=import_price,
        export_price=export_price,
        soc_now=soc_now,
        capacity_wh=bat.capacity_wh,
        capacity_soc_span=bat.capacity_soc_span,
        soc_min=bat.soc_min,
        soc_max=bat.soc_max,
        soc_reserve=reserve,
        charge_power_max_w=bat.charge_power_max_w,
        discharge_power_max_w=bat.discharge_power_max_w,
        standby_w=bat.standby_w,
        curve=curve,
        import_cap_w=sp.grid.import_limit_w,
        export_cap_w=sp.grid.export_limit_w,
        throughput_eur_per_kwh=throughput_eur_per_kwh,
    )
