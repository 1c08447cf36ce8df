"""The daily job under a simulated clock: the production trigger and job, timed by the control loop.

Under the plant's stepped clock or an accelerated one (HIL runs, the demo) APScheduler cannot keep the
daemon's time: it reads the system clock and sleeps its waits on the event loop's. The daemon then hands
`schedule.start_forecast_schedule` a `CycleScheduler` instead of an `AsyncIOScheduler`; everything else
is production's: the same call, so the same job options, the same trigger object (`DailyLocalTimeTrigger`)
and the same job (`run_forecast_job`, which decides through `ForecastService.run_due`, so once per night
whoever comes first, the wall-clock check included).

Only the timer differs. `CycleScheduler` has none: the control loop calls `run_pending` at each cycle
start, which is when a simulated clock moves. It asks the job's trigger, through its public
``get_next_fire_time(previous_fire_time, now)`` with ``now`` read from the daemon's clock in the
scheduler's time zone, when the job fires, and runs it when that time has come, applying the options as
APScheduler 3 does: the run times passed since the last run are coalesced into one, a run later than its
``misfire_grace_time`` is skipped (``forecast.job_missed``), and a job whose ``max_instances`` runs are
still under way is not started again (``forecast.job_max_instances``). Nothing of APScheduler's own
machinery (its scheduler, job stores, executors) runs here, and nothing of it is replaced.

On the plant's stepped clock the daemon awaits `run_pending` with a deadline (``wait_s``): the cycle goes
on once the job has ended, so the decision lands in the first cycle at or after its fire time, whatever
the machine's speed, and a run is deterministic. On an accelerated clock the job runs in the background,
as APScheduler's executor runs it in production.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import zoneinfo
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import structlog

log = structlog.get_logger("controller.daemon.forecast")


class FireTimes(Protocol):
    """An APScheduler trigger, as used here: its public method only."""

    def get_next_fire_time(
        self, previous_fire_time: dt.datetime | None, now: dt.datetime
    ) -> dt.datetime | None: ...


@dataclass
class CycleJob:
    """A job of a `CycleScheduler`: what `add_job` was given, and its next run time."""

    id: str
    name: str
    func: Callable[..., Awaitable[object]]
    trigger: FireTimes
    args: tuple[Any, ...]
    misfire_grace_time: float | None
    coalesce: bool
    max_instances: int
    next_run_time: dt.datetime | None = None
    running: set[asyncio.Task[None]] = field(default_factory=set)  # its runs under way


class CycleScheduler:
    """A scheduler without a timer, for a simulated clock: `run_pending` runs what is due.

    timezone : the scheduler's time zone (the site's): the ``now`` its triggers are asked with is in it.
    clock : the daemon's clock, an aware datetime.

    It answers the calls `schedule.JobScheduler` names (``add_job``, ``get_job``, ``start``, ``running``,
    ``wakeup``, ``shutdown``) as APScheduler's schedulers do, for coroutine functions.
    """

    def __init__(self, timezone: zoneinfo.ZoneInfo, clock: Callable[[], dt.datetime]) -> None:
        self.timezone = timezone
        self._clock = clock
        self._jobs: dict[str, CycleJob] = {}
        self._running = False

    @property
    def running(self) -> bool:
        return self._running

    def now(self) -> dt.datetime:
        """The daemon's time in the scheduler's time zone: the ``now`` the triggers are asked with."""
        return self._clock().astimezone(self.timezone)

    def add_job(
        self,
        func: Callable[..., Awaitable[object]],
        trigger: FireTimes,
        *,
        args: list[Any] | tuple[Any, ...] = (),
        id: str,
        name: str | None = None,
        misfire_grace_time: float | None = 1,
        coalesce: bool = True,
        max_instances: int = 1,
        replace_existing: bool = False,
    ) -> CycleJob:
        """Add a job (APScheduler's defaults); once the scheduler runs, its first run time is the
        trigger's next fire time from now. Raises ValueError for a taken id unless `replace_existing`."""
        old = self._jobs.get(id)
        if old is not None and not replace_existing:
            raise ValueError(f"a job with the id {id!r} exists")
        job = CycleJob(
            id, name or id, func, trigger, tuple(args), misfire_grace_time, coalesce, max_instances
        )
        if old is not None:
            job.running = old.running  # its runs under way still count against max_instances
        if self._running:
            job.next_run_time = trigger.get_next_fire_time(None, self.now())
        self._jobs[id] = job
        return job

    def get_job(self, job_id: str) -> CycleJob | None:
        return self._jobs.get(job_id)

    def remove_job(self, job_id: str) -> None:
        """Remove a job (its runs under way go on); KeyError for an unknown id, as APScheduler's
        JobLookupError is one."""
        del self._jobs[job_id]

    def get_jobs(self) -> list[CycleJob]:
        return list(self._jobs.values())

    def start(self) -> None:
        """Start: the jobs added so far get their first run time from now."""
        if self._running:
            raise RuntimeError("the scheduler is already running")
        self._running = True
        now = self.now()
        for job in self._jobs.values():
            job.next_run_time = job.trigger.get_next_fire_time(None, now)

    def wakeup(self) -> None:
        """APScheduler's "there may be jobs due": nothing to do, the loop asks at every cycle start."""

    def shutdown(self, wait: bool = True) -> None:
        """Stop; the runs under way are cancelled (each is an asyncio wait: at once)."""
        self._running = False
        for job in self._jobs.values():
            for task in job.running:
                task.cancel()

    async def run_pending(self, *, wait_s: float | None = None) -> None:
        """Start the runs that are due at the clock's present; with `wait_s`, return once they have
        ended, or after `wait_s` seconds at the most (they then go on in the background)."""
        if not self._running:
            return
        now = self.now()
        started: list[asyncio.Task[None]] = []
        for job in list(self._jobs.values()):
            run_times = self._run_times(job, now)
            if not run_times:
                continue
            if job.coalesce:
                run_times = run_times[-1:]
            if len(job.running) >= job.max_instances:
                log.warning(
                    "forecast.job_max_instances",
                    job=job.id,
                    scheduled=run_times[-1].isoformat(),
                    max_instances=job.max_instances,
                )
            else:
                task = asyncio.create_task(self._run(job, run_times), name=f"job-{job.id}")
                job.running.add(task)
                task.add_done_callback(job.running.discard)
                started.append(task)
            job.next_run_time = job.trigger.get_next_fire_time(run_times[-1], now)
            if job.next_run_time is None:  # a trigger that has finished: its job goes, as in APScheduler
                del self._jobs[job.id]
        if started and wait_s is not None:
            await asyncio.wait(started, timeout=wait_s)

    @staticmethod
    def _run_times(job: CycleJob, now: dt.datetime) -> list[dt.datetime]:
        """The fire times from the job's next run time to `now` included (in UTC: fold-safe)."""
        times: list[dt.datetime] = []
        t = job.next_run_time
        while t is not None and t.astimezone(dt.UTC) <= now.astimezone(dt.UTC):
            times.append(t)
            t = job.trigger.get_next_fire_time(t, now)
        return times

    async def _run(self, job: CycleJob, run_times: list[dt.datetime]) -> None:
        for run_time in run_times:
            late_s = (self.now() - run_time).total_seconds()
            if job.misfire_grace_time is not None and late_s > job.misfire_grace_time:
                log.warning("forecast.job_missed", job=job.id, scheduled=run_time.isoformat(), late_s=late_s)
                continue
            try:
                await job.func(*job.args)
            except Exception:  # as APScheduler's executor: logged, and the schedule goes on
                log.exception("forecast.job_error", job=job.id, scheduled=run_time.isoformat())
