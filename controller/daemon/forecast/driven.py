"""The production schedule under a simulated clock: the same scheduler, trigger and job, on the daemon's time.

Under the plant's stepped clock or an accelerated one (HIL runs, the demo) the daemon keeps its
`AsyncIOScheduler`, the `DailyLocalTimeTrigger` job and `run_forecast_job`, so those runs go through the
path production takes. Two things differ, both here:

- the time APScheduler reads. APScheduler 3 takes "now" from ``datetime.now`` in two of its modules and
  nowhere else on this path (`tests/test_forecast_driven.py` checks its source): `scheduler_time` points
  those two names at the daemon's clock for as long as the run lasts, and puts them back after;
- when it wakes. A `schedule.CycleDrivenScheduler` has no timer (its waits would be simulated seconds slept
  on the real clock); `CycleDriver`, the control loop's ``on_cycle_start``, wakes it at each cycle start,
  which is when a simulated clock moves. On the plant's stepped clock it then waits until the scheduler
  has handled what was due, and until a job it started has ended, before the cycle goes on: the decision
  lands in the first cycle at or after its fire time whatever the machine's speed, and a run is
  deterministic. It also runs the wall-clock check there (`clockcheck`), for the same reason. On an
  accelerated clock the job runs in the background, as in production.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import apscheduler.executors.base as _executors
import apscheduler.schedulers.base as _schedulers
from apscheduler.events import EVENT_JOB_ERROR, EVENT_JOB_EXECUTED, EVENT_JOB_MISSED, EVENT_JOB_SUBMITTED

from controller.daemon.forecast.clockcheck import ClockCheck
from controller.daemon.forecast.schedule import FORECAST_JOB_ID

PATCHED: tuple[Any, ...] = (_schedulers, _executors)  # the modules whose `datetime.now` is the time
_ENDED = EVENT_JOB_EXECUTED | EVENT_JOB_ERROR | EVENT_JOB_MISSED


class SchedulerClock:
    """What APScheduler's modules see as ``datetime``: only ``now(tz)`` is used, and it reads `time_s`."""

    def __init__(self, time_s: Callable[[], float]) -> None:
        self._time_s = time_s

    def now(self, tz: dt.tzinfo | None = None) -> dt.datetime:
        t = dt.datetime.fromtimestamp(self._time_s(), dt.UTC)
        return t.astimezone(tz) if tz is not None else t.astimezone().replace(tzinfo=None)


def use_scheduler_time(time_s: Callable[[], float]) -> Callable[[], None]:
    """From now on APScheduler reads the time from `time_s` (UTC seconds) instead of the system clock;
    returns what puts the system clock back."""
    saved = [m.datetime for m in PATCHED]
    clock = SchedulerClock(time_s)
    for module in PATCHED:
        module.datetime = clock

    def restore() -> None:
        for module, original in zip(PATCHED, saved, strict=True):
            module.datetime = original

    return restore


@contextlib.contextmanager
def scheduler_time(time_s: Callable[[], float]) -> Iterator[None]:
    """Within: APScheduler reads the time from `time_s` (`use_scheduler_time`)."""
    restore = use_scheduler_time(time_s)
    try:
        yield
    finally:
        restore()


class CycleDriver:
    """The control loop's ``on_cycle_start`` under a simulated clock: wake the scheduler, and on a stepped
    clock wait for what it started (and run the clock check) before the cycle goes on.

    scheduler : a started `schedule.CycleDrivenScheduler` holding the forecast job.
    settle : awaits what the cycle must wait for (the daemon's "until stopped" wait); None: wait for
        nothing (an accelerated clock: the job runs in the background).
    check : run after the scheduler at each cycle when `settle` is given; None: none.
    deadline_s : the longest a job may keep a cycle waiting [s]; past it the cycle goes on.
    """

    def __init__(
        self,
        scheduler: Any,
        *,
        settle: Callable[[Awaitable[object]], Awaitable[None]] | None = None,
        check: ClockCheck | None = None,
        deadline_s: float = 3600.0,
    ) -> None:
        self._scheduler = scheduler
        self._settle = settle
        self._check = check
        self._deadline_s = deadline_s
        self._submitted = 0
        self._ended = asyncio.Event()
        scheduler.add_listener(self._on_event, EVENT_JOB_SUBMITTED | _ENDED)

    def _on_event(self, event: Any) -> None:
        if event.job_id != FORECAST_JOB_ID:
            return
        if event.code == EVENT_JOB_SUBMITTED:
            self._submitted += 1
            self._ended.clear()
        else:
            self._ended.set()

    async def __call__(self) -> None:
        submitted = self._submitted
        self._scheduler.wakeup()  # queued on this loop: the scheduler reads the clock and submits what is due
        if self._settle is None:
            return
        await self._settle(self._handled())
        if self._submitted != submitted:
            await self._settle(self._job_ended())
        if self._check is not None:
            await self._settle(self._check.check())

    async def _handled(self) -> None:
        """Return once the wakeup queued before has run (callbacks run in the order they were queued)."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        loop.call_soon_threadsafe(done.set_result, None)
        await done

    async def _job_ended(self) -> None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self._deadline_s):
                await self._ended.wait()
