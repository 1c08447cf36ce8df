"""Strategy scm-rr-plan in the daemon: `PlanService` keeps the plan the control loop follows.

The service is a sink of the control loop (in-memory work only): each cycle's measured load feeds its
`LoadHistory` (the load forecast), the measured PV its persistence series, the SOC the next solve's start.
At start (the first cycle that knows the SOC) and every `setpoints.plan.replan_min` (a scheduler job, as
the 01:30 forecast job; none unless the strategy is scm-rr-plan) `replan`:

1. asks the PV forecast of `setpoints.plan.forecast` (``open-meteo`` with ``ipma-class`` behind it,
   ``ipma-class`` from IPMA's classes (the night decisions, the newest issue), or ``persistence`` from
   the PV measured here),
   awaited under a deadline longer than the provider's own worst case, so that a failing Open-Meteo
   still leaves time for its fallback;
2. runs `controller.planner.cycle.plan_cycle`, the function the offline simulator runs
   (`simulator.planning.OfflinePlanner`), on a worker thread (`asyncio.to_thread`): the control loop
   goes on meanwhile, following the plan in force, and never waits for a solve;
3. on success puts the new `FollowedPlan` in force (``plan.updated``); on any failure (PlanError, a
   forecast error, the deadline, even a bug) clears it (``plan.fallback`` with the one-line reason): the
   core then applies the paper's night-charge rule, as SCM+RR+WF does.

The loop asks `guidance(t_utc)` each cycle and writes it into its setpoint record before it decides
(`controller.planner.follow.apply`); a plan whose horizon has passed gives `NO_PLAN`. Live edits of
`setpoints.plan` or of the tariff take effect at the next replan (`apply_config`). `summary` is what
the live page, ``/api/status`` and `vrfb-ems status` show; `PlanCollector` puts two gauges on /metrics.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Protocol

import numpy as np
import numpy.typing as npt
import structlog
from apscheduler.triggers.interval import IntervalTrigger
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from config.schema import Config, Strategy
from controller.daemon.forecast.errors import ForecastError
from controller.daemon.forecast.pv import FallbackForecaster, make_forecaster
from controller.daemon.telemetry.reader import read_cycles
from controller.planner.cycle import horizon_steps, plan_cycle
from controller.planner.errors import PlanError
from controller.planner.follow import NO_PLAN, FollowedPlan, Guidance
from controller.planner.inputs import step_starts
from controller.planner.load import DAYS as LOAD_DAYS
from controller.planner.load import STEP_S, LoadHistory
from controller.pvforecast import PvForecast, PvForecaster, PvForecastError
from controller.tariff.calendar import TariffCalendar
from controller.timeutil import iso_utc

if TYPE_CHECKING:
    from controller.daemon.forecast import ForecastDecision
    from controller.daemon.forecast.schedule import JobScheduler
    from controller.daemon.record import CycleRecord
    from controller.decision import Decision

log = structlog.get_logger("vrfb_ems.plan")

F64 = npt.NDArray[np.float64]
PLAN_JOB_ID: Final = "plan-replan"
HISTORY_DAYS: Final = LOAD_DAYS  # read from the telemetry at start
PV_DAYS: Final = 8  # persistence looks at the last full day: a week and a day of quarter hours is plenty
SOLVE_MARGIN_S: Final = 5.0  # the worker's answer is awaited this much past the solve's own deadline
FORECAST_MARGIN_S: Final = 5.0
STATUS_STEPS: Final = 8  # the coming steps `vrfb-ems status` lists
PAGE_HOURS: Final = 48.0  # the live page's plan panel

Solver = Callable[..., FollowedPlan]


class Decisions(Protocol):
    """Where the IPMA decision of a night and IPMA's forecast of a date are looked up (`ForecastService`)."""

    def decision_for(self, date: dt.date) -> ForecastDecision | None: ...

    def weather_type(self, date: dt.date) -> int | None: ...


def enabled(config: Config) -> bool:
    return config.setpoints.strategy == Strategy.SCM_RR_PLAN


def ipma_classes(
    decisions: Decisions | None, cloudy_types: frozenset[int] = frozenset()
) -> Callable[[dt.date], bool | None]:
    """The IPMA class of a local date for ``ipma-class``: the night decision of that date where it rests
    on a forecast (``forecast``, ``last-good``; a fallback policy's "charge" is no class), else IPMA's
    forecast of the date in the newest issue fetched (an issue holds up to 5 days: at 01:30 the plan
    learns tomorrow's class too, which it needs in the evening's vazio), cloudy when its idWeatherType is
    in `cloudy_types` (setpoints.cloudy_weather_types)."""

    def cloudy_for(date: dt.date) -> bool | None:
        if decisions is None:
            return None
        d = decisions.decision_for(date)
        if d is not None and d.forecast_date == date and d.basis in ("forecast", "last-good"):
            return d.cloudy
        kind = decisions.weather_type(date)
        return None if kind is None else kind in cloudy_types

    return cloudy_for


def forecast_deadline_s(config: Config) -> float:
    """How long a replan waits for its PV forecast: Open-Meteo's attempts and their delays (its own
    deadlines), and a margin for the fallback's answer; never more than half the replan interval."""
    om = config.forecast.open_meteo
    worst = om.timeout_s * (om.retries + 1) + om.backoff_initial_s * (2.0**om.retries - 1.0)
    return min(worst + FORECAST_MARGIN_S, 30.0 * config.setpoints.plan.replan_min)


class _Loads:
    """A load forecast computed on the event loop (the history goes on changing while the worker solves)."""

    def __init__(self, t_utc: F64, load_w: F64) -> None:
        self._t, self._w = t_utc, load_w

    def forecast(self, t_utc: F64) -> F64:
        where = np.searchsorted(self._t, t_utc)
        if where.size and (where.max() >= self._t.size or not np.allclose(self._t[where], t_utc)):
            raise ValueError("the load forecast was made for other steps")
        return np.asarray(self._w[where], dtype=np.float64)


@dataclass(frozen=True)
class _Outcome:
    """The last replan's outcome (read by the HTTP threads: replaced whole, never changed)."""

    followed: FollowedPlan | None
    made_utc: float | None
    reason: str  # why there is no plan ("" with one)
    forecast: str | None = None  # the PV forecast's source
    forecast_fallback: str | None = None  # why the primary provider did not answer
    grid_charge_kwh: float = 0.0


class PlanService:
    """The plan in force, made every `replan_min` off the event loop (see the module's docstring).

    clock : the daemon's time [s UTC]. decisions : the forecast service (the IPMA classes of
    ``ipma-class``). solver : `plan_cycle` (a test slows it down).
    """

    def __init__(
        self,
        config: Config,
        *,
        clock: Callable[[], float],
        decisions: Decisions | None = None,
        solver: Solver = plan_cycle,
    ) -> None:
        self.config = config
        self._clock, self._decisions, self._solver = clock, decisions, solver
        self.history = self._new_history(config)
        self._pv: dict[int, tuple[float, int]] = {}  # measured PV per quarter hour: sum, count
        self._pv_newest = -(2**62)
        self.soc: float | None = None
        self.first_utc: float | None = None  # this run's first cycle
        self._outcome = _Outcome(None, None, "no plan yet")
        self._lock = threading.Lock()
        self.plans = 0
        self.failures = 0
        self.last_solve_s: float | None = None
        self.start_pending = enabled(config)  # a plan at the first cycle that knows the SOC
        self._running: asyncio.Task[Any] | None = None
        self._calendar: TariffCalendar | None = None
        self._forecaster: PvForecaster | None = None
        self._build(config)

    def _new_history(self, config: Config) -> LoadHistory:
        """The load forecast, as the simulator's: by local quarter hour and kind of day (the holidays of
        the tariff in force, looked up when the forecast is asked)."""
        return LoadHistory(config.setpoints.plan.default_load_w, config.site.timezone, self._is_holiday)

    def _is_holiday(self, days: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
        calendar = self._calendar
        if calendar is None:
            return np.zeros(np.shape(days), dtype=np.bool_)
        return calendar.is_holiday(days)

    def _build(self, config: Config) -> None:
        self._calendar = None
        if config.tariff is not None:
            self._calendar = TariffCalendar(config.tariff, config.site.timezone)
        spec = config.setpoints.plan.forecast
        self._forecaster = None
        if spec == "open-meteo":
            self._forecaster = FallbackForecaster(
                make_forecaster("open-meteo", config),
                make_forecaster("ipma-class", config, cloudy_for=self._classes(config)),
            )
        elif spec == "ipma-class":
            self._forecaster = make_forecaster("ipma-class", config, cloudy_for=self._classes(config))

    def _classes(self, config: Config) -> Callable[[dt.date], bool | None]:
        return ipma_classes(self._decisions, config.setpoints.cloudy_weather_types)

    def apply_config(self, config: Config) -> None:
        """A live edit: the next replan plans with it (the tariff, the forecast, the plan's settings)."""
        was, old = enabled(self.config), self.config
        self.config = config
        self.history.default_w = config.setpoints.plan.default_load_w
        if old.site.timezone != config.site.timezone:  # its quarter hours are local: start again
            self.history = self._new_history(config)
        if _inputs(old) != _inputs(config):
            self._build(config)
        if enabled(config) and not was:
            self.start_pending = True
        elif was and not enabled(config):
            self._set(_Outcome(None, None, f"strategy {config.setpoints.strategy}"))

    def now(self) -> float:
        """The daemon's time [s UTC]."""
        return self._clock()

    # -- the loop's side

    def cycle(self, record: CycleRecord, decision: Decision | None) -> None:
        """A sink of the loop: the measured load, PV and SOC."""
        if record.load_w is not None:
            self.history.add(record.t_utc, record.load_w)
        if record.pv_w is not None:
            self._add_pv(record.t_utc, record.pv_w)
        self.soc = record.soc if record.soc is not None and math.isfinite(record.soc) else None
        if self.first_utc is None:
            self.first_utc = record.t_utc

    def _add_pv(self, t_utc: float, pv_w: float) -> None:
        if not (math.isfinite(t_utc) and math.isfinite(pv_w)):
            return
        q = math.floor(t_utc / STEP_S)
        s, n = self._pv.get(q, (0.0, 0))
        self._pv[q] = (s + pv_w, n + 1)
        if q > self._pv_newest:
            self._pv_newest = q
            if len(self._pv) > (PV_DAYS + 1) * 96:
                for old in [k for k in self._pv if k < q - PV_DAYS * 96]:
                    del self._pv[old]

    def guidance(self, t_utc: float) -> Guidance:
        """The plan's word for the instant; `NO_PLAN` without a plan or past its horizon."""
        followed = self._outcome.followed
        return NO_PLAN if followed is None else followed.at(t_utc)

    @property
    def followed(self) -> FollowedPlan | None:
        return self._outcome.followed

    @property
    def running(self) -> bool:
        return self._running is not None and not self._running.done()

    # -- the history before this run

    async def seed(self, telemetry_db: str | Path, before_utc: float | None = None) -> int:
        """Feed the load and PV forecasts with what earlier runs measured: the telemetry's last
        `HISTORY_DAYS` days before `before_utc` (default now), read and averaged by quarter hour on a worker
        thread, added here, on the event loop. The rows read; 0 without telemetry (logged, never raised)."""
        end = self._clock() if before_utc is None else before_utc
        start = end - HISTORY_DAYS * 86400.0
        try:
            rows, load, pv = await asyncio.to_thread(_history, telemetry_db, start, end)
        except Exception as exc:  # no file yet, unreadable: the forecasts start from this run
            log.info("plan.history_unavailable", error=f"{type(exc).__name__}: {exc}"[:300])
            return 0
        self.history.add_series(*load)  # a few hundred quarter means: little work on the event loop
        for when, mean in zip(*(a.tolist() for a in pv), strict=True):
            self._add_pv(when, mean)
        log.info("plan.history_loaded", rows=rows, days=HISTORY_DAYS)
        return rows

    # -- the job's side

    async def replan(self, trigger: str = "schedule") -> bool:
        """A new plan from now; whether one is in force after it. Never raises (but for cancellation)."""
        if self.running:
            log.info("plan.skipped", trigger=trigger, why="a replan is under way")
            return self._outcome.followed is not None
        self._running = asyncio.current_task()
        try:
            return await self._replan(trigger)
        finally:
            self._running = None

    async def _replan(self, trigger: str) -> bool:
        config, soc, now = self.config, self.soc, self._clock()
        settings = config.setpoints.plan
        try:
            if not enabled(config):
                raise _NotPlanned(f"strategy {config.setpoints.strategy}")
            if self._calendar is None:
                raise _NotPlanned("scm-rr-plan plans against prices: the configuration has no tariff section")
            calendar = self._calendar
            wait_s = forecast_deadline_s(config)
            try:
                pv = await asyncio.wait_for(self._pv_forecast(config, now), wait_s)
            except TimeoutError:
                raise _NotPlanned(f"PV forecast: no answer within {wait_s:g} s") from None
            t = step_starts(now, horizon_steps(config))
            loads = _Loads(t, self.history.forecast(t))  # here: the loop goes on adding to the history
            wait_s = settings.deadline_s + SOLVE_MARGIN_S
            try:  # the solve on a worker thread: the event loop, and so the control loop, go on
                followed = await asyncio.wait_for(
                    asyncio.to_thread(self._solver, config, calendar, now, soc, pv, loads,
                                      deadline_s=settings.deadline_s),
                    wait_s,
                )  # fmt: skip
            except TimeoutError:
                raise _NotPlanned(f"planner: the solve gave no answer within {wait_s:g} s") from None
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # any failure, a bug included: the paper's rule until the next plan
            self._fail(now, trigger, _reason(exc))
            return False
        self._adopt(followed, now, trigger, pv)
        return True

    async def _pv_forecast(self, config: Config, now: float) -> PvForecast:
        start = dt.datetime.fromtimestamp(now, dt.UTC)
        hours = math.ceil(horizon_steps(config) * STEP_S / 3600.0) + 1
        forecaster = self._forecaster
        if forecaster is None:  # persistence: from the PV measured so far
            q = np.array(sorted(self._pv), dtype=np.int64)
            t = q.astype(np.float64) * STEP_S
            p = np.array([self._pv[k][0] / self._pv[k][1] for k in q.tolist()], dtype=np.float64)
            forecaster = make_forecaster("persistence", config, measured=(t, p))
        return await forecaster.forecast(start, hours)

    def _adopt(self, followed: FollowedPlan, now: float, trigger: str, pv: PvForecast) -> None:
        if not enabled(self.config):  # the strategy was edited away during the solve
            log.info("plan.discarded", trigger=trigger, strategy=str(self.config.setpoints.strategy))
            return
        plan = followed.plan
        grid_kwh = float((followed.charge_w * plan.step_s).sum()) / 3.6e6
        self._set(_Outcome(followed, now, "", pv.source, pv.fallback_reason, grid_kwh))
        self.plans += 1
        self.last_solve_s = plan.solve_time_s
        log.info(
            "plan.updated",
            trigger=trigger,
            status=plan.status,
            solve_ms=round(plan.solve_time_s * 1000.0, 1),
            horizon_h=round(plan.t_utc.size * plan.step_s / 3600.0, 2),
            grid_charge_kwh=round(grid_kwh, 3),
            soc_start=round(plan.soc_start, 4),
            forecast=pv.source,
            forecast_fallback=pv.fallback_reason,
            warnings=list(plan.warnings),
        )

    def _fail(self, now: float, trigger: str, reason: str) -> None:
        self._set(_Outcome(None, now, reason))
        self.failures += 1
        log.warning("plan.fallback", trigger=trigger, reason=reason,
                    detail="no plan in force: the paper's night-charge rule until the next plan")  # fmt: skip

    def _set(self, outcome: _Outcome) -> None:
        with self._lock:
            self._outcome = outcome

    # -- what is shown

    def summary(self, t_utc: float | None) -> dict[str, Any] | None:
        """The plan in force at `t_utc` for the page and `vrfb-ems status` (JSON-ready); None when the
        strategy is not scm-rr-plan."""
        if not enabled(self.config):
            return None
        with self._lock:
            o = self._outcome
        doc: dict[str, Any] = {
            "in_force": False,
            "made_utc": o.made_utc,
            "plans": self.plans,
            "failures": self.failures,
            "replan_min": self.config.setpoints.plan.replan_min,
        }
        f = o.followed
        if f is None:
            doc["reason"] = o.reason
            return doc
        plan = f.plan
        end = float(plan.t_utc[-1] + plan.step_s)
        if t_utc is not None and f.at(t_utc) is NO_PLAN:
            when = "starts" if t_utc < float(plan.t_utc[0]) else "ended"
            doc["reason"] = f"the plan made at {iso_utc(o.made_utc or 0.0, 'minutes')} {when} at " + (
                iso_utc(float(plan.t_utc[0]) if when == "starts" else end, "minutes")
            )
            return doc
        now_i = 0 if t_utc is None else (plan.step_at(t_utc) or 0)
        page_n = min(plan.t_utc.size - now_i, math.ceil(PAGE_HOURS * 3600.0 / plan.step_s))
        sl = slice(now_i, now_i + page_n)
        doc.update(
            in_force=True,
            status=plan.status,
            solve_ms=round(plan.solve_time_s * 1000.0, 1),
            horizon_end_utc=end,
            forecast=o.forecast,
            forecast_fallback=o.forecast_fallback,
            grid_charge_kwh=round(o.grid_charge_kwh, 3),
            warnings=list(plan.warnings),
            soc_target_now=None if t_utc is None else round(plan.soc_target(t_utc), 4),
            steps={
                "t_utc": [float(x) for x in plan.t_utc[sl]],
                "step_s": plan.step_s,
                "soc": [round(float(x), 4) for x in plan.soc[sl]],
                "floor_soc": [round(float(x), 4) for x in f.floor_soc[sl]],
                "grid_charge_w": [round(float(x), 1) for x in f.charge_w[sl]],
                "import_price": [round(float(x), 5) for x in f.import_price[sl]],
            },
        )
        return doc


def _inputs(config: Config) -> tuple[object, ...]:
    """What the calendar and the PV forecaster are made of."""
    plan = config.setpoints.plan.forecast
    return (config.tariff, config.site, config.forecast, plan, config.devices.pv_inverter)


def _history(db: str | Path, start: float, end: float) -> tuple[int, tuple[F64, F64], tuple[F64, F64]]:
    """The telemetry's load and PV in [start, end) as 15-min means (the worker thread's part of `seed`):
    the rows read, (quarter midpoints, mean load), (quarter midpoints, mean PV)."""
    rows = read_cycles(db, start, end, ("load_w", "pv_w"))
    t = np.asarray(rows["t_utc"], dtype=np.float64)
    return int(t.size), _quarter_means(t, rows["load_w"]), _quarter_means(t, rows["pv_w"])


def _quarter_means(t_utc: F64, values: npt.NDArray[Any]) -> tuple[F64, F64]:
    w = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(t_utc) & np.isfinite(w)
    if not ok.any():
        return np.zeros(0), np.zeros(0)
    quarters, where = np.unique(np.floor(t_utc[ok] / STEP_S), return_inverse=True)
    means = np.bincount(where, weights=w[ok]) / np.bincount(where)
    return quarters * STEP_S + 0.5 * STEP_S, np.asarray(means, dtype=np.float64)


class _NotPlanned(Exception):
    """A replan that cannot plan (no tariff, another strategy): its message is the reason."""


def _reason(exc: BaseException) -> str:
    """One line: the error's own words (PlanError's are one line), its kind when it has none."""
    if isinstance(exc, ForecastError):
        line = f"PV forecast: {exc.reason}"
    elif isinstance(exc, PvForecastError):
        line = f"PV forecast: {exc}"
    elif isinstance(exc, _NotPlanned | PlanError):
        line = str(exc)
    else:  # a bug: its kind too
        line = f"{type(exc).__name__}: {exc}"
    line = " ".join(line.split())
    return line[:300] or type(exc).__name__


async def run_plan_job(service: PlanService) -> None:
    """The scheduler's job: a replan (its outcome is logged by the service)."""
    await service.replan("schedule")


def plan_trigger(config: Config, now_utc: float) -> IntervalTrigger:
    """Every `replan_min`, at multiples of it since the epoch (the offline simulator's instants), from the
    first one after `now_utc` (given: the daemon's clock, not the system's)."""
    every_s = config.setpoints.plan.replan_min * 60.0
    first = (math.floor(now_utc / every_s) + 1) * every_s
    tz = config.site.tz
    start = dt.datetime.fromtimestamp(first, dt.UTC).astimezone(tz)
    return IntervalTrigger(seconds=every_s, start_date=start, timezone=tz)


def start_plan_schedule(scheduler: JobScheduler, service: PlanService, config: Config) -> Any:
    """Add (or replace) the replan job when the strategy is scm-rr-plan; remove it otherwise. The job,
    or None. Call it again after a live edit of the strategy or of `replan_min`."""
    if not enabled(config):
        if scheduler.get_job(PLAN_JOB_ID) is not None:
            scheduler.remove_job(PLAN_JOB_ID)
        return None
    every_s = config.setpoints.plan.replan_min * 60.0
    job = scheduler.add_job(
        run_plan_job,
        plan_trigger(config, service.now()),
        args=[service],
        id=PLAN_JOB_ID,
        name="scm-rr-plan replan",
        misfire_grace_time=max(1, int(every_s)),
        coalesce=True,
        max_instances=1,
        replace_existing=True,
    )
    if not scheduler.running:
        scheduler.start()
    job = scheduler.get_job(PLAN_JOB_ID) or job
    next_run: Any = getattr(job, "next_run_time", None)
    log.info("plan.scheduled", replan_min=config.setpoints.plan.replan_min,
             next_run=None if next_run is None else next_run.isoformat())  # fmt: skip
    return job


def reschedule_plan_on_edit(
    scheduler: JobScheduler, service: PlanService
) -> Callable[[Config, Config], None]:
    """A live-configuration subscriber: the service takes the edit; the job follows the strategy and
    `replan_min`."""

    def on_edit(old: Config, new: Config) -> None:
        service.apply_config(new)
        before = (enabled(old), old.setpoints.plan.replan_min)
        if before != (enabled(new), new.setpoints.plan.replan_min):
            start_plan_schedule(scheduler, service, new)

    return on_edit


class PlanCollector(Collector):
    """/metrics: ``vrfb_ems_plan_in_force`` (1 while a plan is followed) and
    ``vrfb_ems_plan_solve_seconds`` (the last successful solve), read at scrape time."""

    def __init__(self, service: PlanService, latest_t_utc: Callable[[], float | None]) -> None:
        self._service, self._latest = service, latest_t_utc

    def collect(self) -> Iterator[Metric]:
        s = self._service
        if not enabled(s.config):
            return
        t = self._latest()
        in_force = s.followed is not None and (t is None or s.guidance(t).in_force)
        yield GaugeMetricFamily("vrfb_ems_plan_in_force", "1 while the loop follows a plan (scm-rr-plan)",
                                float(in_force))  # fmt: skip
        solve = s.last_solve_s
        yield GaugeMetricFamily("vrfb_ems_plan_solve_seconds", "the last successful plan solve's time",
                                math.nan if solve is None else solve)  # fmt: skip
