"""One planning cycle (pure, but for HiGHS and its deadline): from the configuration, the SOC now, a PV
forecast and the load history to the plan the loop follows. The daemon's plan service runs it every
`setpoints.plan.replan_min` on a worker thread; the offline simulator runs the very same function on its
simulated clock (strategy scm-rr-plan)."""

from __future__ import annotations

import math
import time

from config.schema import Config
from controller.planner.errors import PlanError
from controller.planner.follow import FollowedPlan
from controller.planner.inputs import inputs_from_config, step_prices, step_pv, step_starts
from controller.planner.load import LoadForecast
from controller.planner.lp import solve
from controller.planner.plan import STEP_S
from controller.pvforecast.base import PvForecast
from controller.tariff.calendar import TariffCalendar


def horizon_steps(config: Config) -> int:
    """The plan's 15-min steps (`setpoints.plan.horizon_h`)."""
    return max(1, math.ceil(config.setpoints.plan.horizon_h * 3600.0 / STEP_S))


def plan_cycle(
    config: Config,
    calendar: TariffCalendar,
    now_utc: float,
    soc: float | None,
    pv: PvForecast,
    load: LoadForecast,
    *,
    deadline_s: float | None = None,
    end_utc: float | None = None,
) -> FollowedPlan:
    """The plan from the step that holds `now_utc` over `setpoints.plan.horizon_h`, to follow.

    Raises PlanError (one line) for no SOC, a forecast or tariff that does not cover the horizon, a solve
    that fails or passes its deadline (default `setpoints.plan.deadline_s`, counted from the call).
    `end_utc` cuts the horizon short (an offline run's data ends there).
    """
    started = time.monotonic()
    settings = config.setpoints.plan
    deadline = settings.deadline_s if deadline_s is None else deadline_s
    if soc is None or not math.isfinite(soc):
        raise PlanError("planner: the SOC is not known")
    t = step_starts(now_utc, horizon_steps(config))
    if end_utc is not None:
        t = t[t < end_utc] if t[0] < end_utc else t[:1]
    imp, exp_ = step_prices(calendar, t)
    inputs = inputs_from_config(
        config,
        t_utc=t,
        load_w=load.forecast(t),
        pv_w=step_pv(pv, t),
        import_price=imp,
        export_price=exp_,
        soc_now=min(max(float(soc), 0.0), 1.0),
        throughput_eur_per_kwh=settings.throughput_eur_per_kwh,
    )
    plan = solve(inputs, max(deadline - (time.monotonic() - started), 1e-6))
    efficient_w = float(inputs.curve.charge_segments(inputs.charge_power_max_w).width_w[0])
    return FollowedPlan.of(plan, imp, settings.grid_charge_min_w, efficient_w)
