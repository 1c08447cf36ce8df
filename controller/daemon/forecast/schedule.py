"""The 01:30 forecast job: APScheduler's asyncio scheduler with a cron trigger in the site's time zone.

APScheduler 3's own CronTrigger gets both daylight-saving changes of Europe/Lisbon wrong for a 01:30 job:

- spring forward (last Sunday of March, 01:00 UTC: the clock jumps from 01:00 to 02:00, so 01:30 local
  does not exist that day): it fires at 02:30 local, half an hour after the charge start;
- fall back (last Sunday of October, 01:00 UTC: the clock goes back from 02:00 to 01:00, so 01:30 local
  occurs twice): it fires twice.

`DailyLocalTimeTrigger` keeps CronTrigger's arithmetic and fixes both: a time that occurs twice fires at
its first occurrence only, a time that does not exist fires at the end of the gap (02:00 local, the first
instant the clock shows a later time). Either way the job runs exactly once per local day.

The job decides through `ForecastService.run_due`, as the wall-clock check does (`clockcheck`): a night is
decided once, by whichever comes first.

`start_forecast_schedule` takes the scheduler as a `JobScheduler`: the part of APScheduler's public API
the daemon uses. In production that is an `AsyncIOScheduler` on the system clock. Under a simulated clock
(HIL runs, the demo) it is a `driven.CycleScheduler`, timed by the control loop on the daemon's clock,
which asks the same trigger for its fire times and runs the same job.
"""

from __future__ import annotations

import datetime as dt
import zoneinfo
from collections.abc import Callable
from typing import Any, Protocol

import structlog
from apscheduler.schedulers.asyncio import AsyncIOScheduler
from apscheduler.triggers.cron import CronTrigger

from config.schema import Config, NightCharge
from controller.daemon.forecast.service import ForecastService
from controller.timeutil import local_instant, seconds_of_day

log = structlog.get_logger(__name__)

FORECAST_JOB_ID = "forecast-decision"
_TICK = dt.timedelta(microseconds=1)


class DailyLocalTimeTrigger(CronTrigger):  # type: ignore[misc]  # APScheduler ships no type information
    """Fires once per local day at a wall-clock time of `timezone`, right across daylight-saving changes."""

    def __init__(self, at: dt.time, timezone: zoneinfo.ZoneInfo) -> None:
        super().__init__(hour=at.hour, minute=at.minute, second=at.second, timezone=timezone)

    def get_next_fire_time(
        self, previous_fire_time: dt.datetime | None, now: dt.datetime
    ) -> dt.datetime | None:
        # All comparisons in UTC: comparing aware datetimes inside a repeated hour is fold-sensitive.
        while True:
            searched_from = now.astimezone(dt.UTC)  # CronTrigger searches from now, or just after the
            if previous_fire_time is not None:  # previous fire time when that is earlier
                previous = previous_fire_time.astimezone(dt.UTC)
                searched_from = min(searched_from, previous + _TICK)
                if searched_from == previous:
                    searched_from += _TICK
            candidate: dt.datetime | None = super().get_next_fire_time(previous_fire_time, now)
            if candidate is None:
                return None
            wall = candidate.replace(tzinfo=None)
            instant = local_instant(wall.date(), wall.time(), self.timezone)
            if candidate.astimezone(dt.UTC) == instant:  # an ordinary day, or a first occurrence
                return candidate
            if instant >= searched_from:  # the wall time is in a spring-forward gap: fire at its end
                result: dt.datetime = instant.astimezone(self.timezone)
                return result
            # the second occurrence of a repeated (fall-back) hour, the first one being past: skip the day
            previous_fire_time = now = candidate


def decision_trigger(night: NightCharge, timezone: zoneinfo.ZoneInfo) -> DailyLocalTimeTrigger:
    return DailyLocalTimeTrigger(night.decision_time, timezone)


def misfire_grace_s(night: NightCharge) -> int:
    """A late run is still useful until the charge window ends: from the decision time to the end time."""
    d, e = (seconds_of_day(t) for t in (night.decision_time, night.end_time))
    return max(60, int((e - d) % 86400))


def make_scheduler(config: Config) -> AsyncIOScheduler:
    """An asyncio scheduler in the site's time zone (create it inside the running event loop)."""
    return AsyncIOScheduler(timezone=config.site.tz)


class JobScheduler(Protocol):
    """What the daemon asks of a scheduler: a subset of APScheduler 3's public `BaseScheduler` API, which
    `AsyncIOScheduler` has, and `driven.CycleScheduler` (a simulated clock's) has too."""

    @property
    def running(self) -> bool: ...

    def add_job(
        self,
        func: Callable[..., Any],
        trigger: Any,
        *,
        args: list[Any] | tuple[Any, ...],
        id: str,
        name: str,
        misfire_grace_time: int,
        coalesce: bool,
        max_instances: int,
        replace_existing: bool,
    ) -> Any: ...

    def get_job(self, job_id: str) -> Any: ...

    def remove_job(self, job_id: str) -> None: ...

    def start(self) -> None: ...

    def wakeup(self) -> None: ...

    def shutdown(self, wait: bool = True) -> None: ...


async def run_forecast_job(service: ForecastService) -> None:
    """The job: decide the night whose decision time just passed, unless it is decided or being decided
    (the wall-clock check came first, after a clock step)."""
    now = service.now()
    try:
        decision = await service.run_due(now, trigger="schedule")
    except Exception:  # the scheduler would log it too, but not as structured JSON
        log.exception("forecast.job_failed", date=service.night_date(now).isoformat())
        return
    if decision is None:
        date = service.night_date(now)
        why = "not due"
        if service.decision_for(date) is not None:
            why = "decided"
        elif service.running(date):
            why = "being decided"
        log.info("forecast.job_skipped", date=date.isoformat(), why=why)


def start_forecast_schedule(scheduler: JobScheduler, service: ForecastService, config: Config) -> Any:
    """Add (or replace) the daily decision job and start the scheduler if it is not running yet; the job
    (APScheduler's `Job`, or a `driven.CycleJob`).

    Call it from inside the running event loop; call it again after a live edit of the decision time.
    coalesce: runs missed while the loop was stalled collapse into one; misfire_grace_time: a late run
    still happens while the night's charge window lasts; max_instances 1: never two decisions at once.
    A run missed because the daemon was down is `ForecastService.run_missed`'s business, at start-up.
    """
    night = config.setpoints.night_charge
    tz = config.site.tz
    job = scheduler.add_job(
        run_forecast_job,
        decision_trigger(night, tz),
        args=[service],
        id=FORECAST_JOB_ID,
        name="night-charge forecast decision",
        misfire_grace_time=misfire_grace_s(night),
        coalesce=True,
        max_instances=1,
        replace_existing=True,
    )
    if not scheduler.running:
        scheduler.start()
    job = scheduler.get_job(FORECAST_JOB_ID) or job
    next_run: Any = getattr(job, "next_run_time", None)
    log.info(
        "forecast.scheduled",
        decision_time=night.decision_time.isoformat("minutes"),
        timezone=tz.key,
        next_run=None if next_run is None else next_run.isoformat(),
        trigger=type(job.trigger).__name__,
        timer=type(scheduler).__name__,  # AsyncIOScheduler; CycleScheduler under a simulated clock
    )
    return job


def reschedule_on_edit(scheduler: JobScheduler, service: ForecastService) -> Callable[[Config, Config], None]:
    """A live-configuration subscriber: after an edit of the night's decision or end time (the trigger
    and the misfire grace), the daily job is replaced, so it fires at the new time from the next day on
    (or today, when the new time is still ahead)."""

    def on_edit(old: Config, new: Config) -> None:
        before, after = old.setpoints.night_charge, new.setpoints.night_charge
        if (before.decision_time, before.end_time) != (after.decision_time, after.end_time):
            log.info(
                "forecast.rescheduled",
                was=before.decision_time.isoformat("minutes"),
                now=after.decision_time.isoformat("minutes"),
            )
            start_forecast_schedule(scheduler, service, new)

    return on_edit
