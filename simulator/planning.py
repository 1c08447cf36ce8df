"""Strategy scm-rr-plan offline: the daemon's planning cycle (`controller.planner.cycle.plan_cycle`) on
the simulated clock, with the forecasts a backtest may have.

Forecasts (`vrfb-ems simulate --forecast`):
- ``ipma-class`` (the default): the PV from the run's IPMA weather classes (the demo week's file, or
  ``--weather``), the load from the load measured so far (`controller.planner.load.LoadHistory`): no
  run sees the future unless asked;
- ``persistence``: the PV of the last full day simulated, the load as above;
- ``oracle``: the true PV and the true load of the coming hours (the bound of what a forecast can give);
- ``noisy-oracle:S%``: both with a seeded relative error of standard deviation S per hour.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from config.schema import Config
from controller.planner.cycle import horizon_steps, plan_cycle
from controller.planner.errors import PlanError
from controller.planner.follow import NO_PLAN, FollowedPlan, Guidance, apply
from controller.planner.load import STEP_S, LoadHistory
from controller.pvforecast import (
    ForecastSpec,
    PvForecast,
    PvForecastError,
    Series,
    ac_limit_w,
    ipma_class_forecast,
    noisy_oracle_forecast,
    oracle_forecast,
    persistence_forecast,
)
from controller.tariff.calendar import TariffCalendar

F64 = npt.NDArray[np.float64]

IPMA_ISSUE_DAYS = 5
"""Days in one IPMA daily issue, from its own date on (the daemon fetches one at each night decision)."""


@dataclass
class Truth:
    """Quarter-hour means of the whole period's PV and load (for ``oracle`` and ``noisy-oracle``)."""

    t_utc: F64
    pv_w: F64
    load_w: F64

    @classmethod
    def of(cls, t_utc: F64, pv_w: F64, load_w: F64) -> Truth:
        q = np.floor(t_utc / STEP_S).astype(np.int64)
        quarters, where = np.unique(q, return_inverse=True)
        n = np.bincount(where)
        pv, load = np.bincount(where, pv_w) / n, np.bincount(where, load_w) / n
        return cls(np.asarray(quarters * STEP_S, dtype=np.float64), np.asarray(pv, dtype=np.float64),
                   np.asarray(load, dtype=np.float64))  # fmt: skip


class _TrueLoad:
    """The true load of each step, with a seeded relative error per hour (sigma 0: exact)."""

    def __init__(self, truth: Truth, sigma: float, seed: int) -> None:
        self._series, self._sigma, self._seed = Series(truth.t_utc, truth.load_w), sigma, seed

    def forecast(self, t_utc: F64) -> F64:
        load = self._series.step_means(t_utc, STEP_S)
        load = np.where(np.isfinite(load), load, np.nanmean(load) if np.isfinite(load).any() else 0.0)
        if self._sigma > 0:
            rng = np.random.default_rng([self._seed, 1, int(t_utc[0] // 3600.0)])
            load = load * (1.0 + rng.normal(0.0, self._sigma, load.size))
        return np.asarray(np.clip(load, 0.0, None), dtype=np.float64)


@dataclass
class PlanStats:
    """What kpis.json says of a run's planning: plans made, failures (the paper's rule meanwhile)."""

    forecast: str
    plans: int = 0
    failures: int = 0
    first_failure: str | None = None
    solve_s: list[float] = field(default_factory=list)
    steps_without_plan: int = 0
    steps: int = 0

    def summary(self) -> dict[str, Any]:
        times = np.array(self.solve_s) if self.solve_s else np.zeros(1)
        return {
            "forecast": self.forecast,
            "plans": self.plans,
            "failures": self.failures,
            "first_failure": self.first_failure,
            "solve_ms_p50": round(float(np.percentile(times, 50)) * 1000.0, 2),
            "solve_ms_p99": round(float(np.percentile(times, 99)) * 1000.0, 2),
            "solve_ms_max": round(float(times.max()) * 1000.0, 2),
            "steps_without_plan_pct": round(100.0 * self.steps_without_plan / max(self.steps, 1), 3),
        }


def first_decision_date(config: Config, t_utc: float) -> dt.date:
    """The local date of the first night decision (`setpoints.night_charge.decision_time`) at or after
    `t_utc`."""
    tz = config.site.tz
    decision = config.setpoints.night_charge.decision_time
    day = dt.datetime.fromtimestamp(t_utc, tz).date()
    if dt.datetime.combine(day, decision, tzinfo=tz).timestamp() < t_utc:
        day += dt.timedelta(days=1)
    return day


class OfflinePlanner:
    """Plans on a simulated clock: `before(t, soc, sp)` at each quarter hour writes the plan's guidance
    for the coming steps into the setpoint record (solving again when `replan_min` has passed);
    `observe` feeds the load the run has measured."""

    def __init__(
        self, config: Config, spec: ForecastSpec, cloudy: dict[dt.date, bool], truth: Truth | None,
        *, seed: int = 0, load_before: tuple[F64, F64] | None = None, run_end_utc: float | None = None,
        run_start_utc: float | None = None,
    ) -> None:  # fmt: skip
        if spec.provider == "open-meteo":
            raise PlanError("forecast open-meteo is the daemon's (a live API): offline, give ipma-class, "
                            "persistence, oracle or noisy-oracle:S%")  # fmt: skip
        if spec.provider in ("oracle", "noisy-oracle") and truth is None:
            raise PlanError(f"forecast {spec}: the run's true PV and load are not at hand")
        self.config, self.spec, self._cloudy, self._truth, self._seed = config, spec, cloudy, truth, seed
        if config.tariff is None:
            raise PlanError("scm-rr-plan plans against prices: the configuration has no tariff section")
        self.calendar = TariffCalendar(config.tariff, config.site.timezone)
        self.history = LoadHistory(config.setpoints.plan.default_load_w, config.site.timezone,
                                   self.calendar.is_holiday)  # fmt: skip
        if load_before is not None:  # the load measured before the run began (the daemon's telemetry)
            self.history.add_series(*load_before)
        self._pv_seen: list[F64] = []  # the PV simulated so far, quarter means (for persistence)
        self._pv_t: list[F64] = []
        self._replan_s = config.setpoints.plan.replan_min * 60.0
        self._next_plan = -math.inf
        self.followed: FollowedPlan | None = None
        self.stats = PlanStats(str(spec))
        self._ac_limit = ac_limit_w(config)
        # a run that starts with the daemon: its first IPMA issue is fetched at the first night decision
        self._first_fetch = None if run_start_utc is None else first_decision_date(config, run_start_utc)
        # the plan's horizon ends with the run (a backtest's convention: energy bought for after the study
        # would be a cost without its use), and with the truth's data for the oracles
        ends = [e for e in (run_end_utc, None if truth is None else float(truth.t_utc[-1] + STEP_S)) if e]
        self._end = min(ends) if ends else None

    def _horizon_end(self, now: float) -> float:
        """The end of the plan made at `now` [s UTC]: the horizon, or the end of the run's truth."""
        end = math.floor(now / STEP_S) * STEP_S + horizon_steps(self.config) * STEP_S
        return (
            end if self._end is None else min(end, max(self._end, math.floor(now / STEP_S) * STEP_S + STEP_S))
        )

    def _pv(self, now: float) -> PvForecast:
        start = dt.datetime.fromtimestamp(now, dt.UTC)
        hours = max(1, math.ceil((self._horizon_end(now) - math.floor(now / 3600.0) * 3600.0) / 3600.0))
        if self.spec.provider == "ipma-class":
            return ipma_class_forecast(start, hours, self.config.site, self._ac_limit, self._known(now),
                                       issued=start)  # fmt: skip
        if self.spec.provider == "persistence":
            t = np.concatenate(self._pv_t) if self._pv_t else np.zeros(0)
            p = np.concatenate(self._pv_seen) if self._pv_seen else np.zeros(0)
            return persistence_forecast(Series(t, p), start, hours, self.config.site.tz, issued=start)
        assert self._truth is not None
        series = Series(self._truth.t_utc, self._truth.pv_w)
        if self.spec.sigma is None:
            return oracle_forecast(series, start, hours, issued=start)
        return noisy_oracle_forecast(series, start, hours, self.spec.sigma, self._seed, issued=start)

    def _known(self, now: float) -> Callable[[dt.date], bool | None]:
        """The IPMA class of a local date as the daemon has it at `now`: from the issue it fetches at the
        night decision (`setpoints.night_charge.decision_time`) of a date up to `IPMA_ISSUE_DAYS` - 1
        days before, not earlier (`controller.daemon.plan.ipma_classes`)."""
        tz = self.config.site.tz
        decision = self.config.setpoints.night_charge.decision_time
        ahead = dt.timedelta(days=IPMA_ISSUE_DAYS - 1)
        first = self._first_fetch

        def cloudy_for(date: dt.date) -> bool | None:
            if first is not None and date < first:
                return None  # before the run's first fetch: a fresh daemon has no issue of it
            issue = date - ahead if first is None else max(date - ahead, first)
            fetched = dt.datetime.combine(issue, decision, tzinfo=tz).timestamp()
            return self._cloudy.get(date) if now >= fetched else None

        return cloudy_for

    def _load(self) -> Any:
        if self.spec.provider in ("oracle", "noisy-oracle"):
            assert self._truth is not None
            return _TrueLoad(self._truth, self.spec.sigma or 0.0, self._seed)
        return self.history

    def replan(self, now: float, soc: float) -> None:
        """A new plan from `now`; on any failure none (the paper's rule), counted."""
        try:
            end = self._horizon_end(now)
            followed = plan_cycle(self.config, self.calendar, now, soc, self._pv(now), self._load(),
                                  end_utc=end)  # fmt: skip
        except (PlanError, PvForecastError, ValueError) as exc:
            self.followed = None
            self.stats.failures += 1
            if self.stats.first_failure is None:
                when = dt.datetime.fromtimestamp(now, dt.UTC).isoformat(timespec="minutes")
                self.stats.first_failure = f"{when}: {exc}"
            return
        self.followed = followed
        self.stats.plans += 1
        self.stats.solve_s.append(followed.plan.solve_time_s)

    def before(self, now: float, soc: float, sp: Any) -> Guidance:
        """At the start of a quarter hour: solve again when due, and write the guidance into `sp`."""
        if now >= self._next_plan:
            self.replan(now, soc)
            self._next_plan = (math.floor(now / self._replan_s) + 1) * self._replan_s
        guidance = NO_PLAN if self.followed is None else self.followed.at(now)
        apply(sp, guidance)
        return guidance

    def observe(self, t_utc: F64, pv_w: F64, load_w: F64, planned: bool) -> None:
        """The steps just simulated: their load (the load forecast's history), their PV (persistence's)."""
        self.history.add_series(t_utc, load_w)
        if self.spec.provider == "persistence":
            q = Truth.of(t_utc, pv_w, load_w)
            self._pv_t.append(q.t_utc)
            self._pv_seen.append(q.pv_w)
            if len(self._pv_t) > 4 * 96 * 8:  # a week and a day of quarters is all persistence looks at
                del self._pv_t[:96], self._pv_seen[:96]
        self.stats.steps += len(t_utc)
        if not planned:
            self.stats.steps_without_plan += len(t_utc)
