"""The wall-clock check: the night's decision runs once, on time, whatever the wall clock did.

APScheduler 3 works out each wait from the wall clock but sleeps it on the event loop's monotonic clock.
A wall clock stepped *back* is caught (a wakeup is checked against the wall clock and the wait worked out
again); one stepped *forward* (NTP at boot on a board without a battery-backed clock, an operator, a VM
resumed) is not seen until the sleep ends, so a step before 01:30 delays the decision by the step, and a
step beyond the misfire grace loses the night.

`ClockCheck` closes that gap. Every `CHECK_S` of the monotonic clock it reads the wall clock (the
service's), and:

- when the wall clock moved more than `JUMP_S` away from the monotonic one since the last check, it logs
  ``forecast.clock_jump`` and wakes the scheduler, which works out its next run from the new time (a
  step at 20:00 then costs nothing at 01:30);
- when a night's decision is due (`ForecastService.due`: its decision time has passed, its window still
  runs, it is neither decided nor being decided) and either the clock jumped or the decision is overdue by
  a whole check period (the job had its chance), it runs it now (``forecast.caught_up``).

The first check only takes its bearings (a decision missed while the daemon was down is
`ForecastService.run_missed`'s, at start-up). The daily job decides through `ForecastService.run_due` too,
and `run_missed` gives way to a run under way, so a night is decided once, by whichever comes first; the
others find it decided or running.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

import structlog

from controller.daemon.forecast.decision import ForecastDecision, iso_or_none
from controller.daemon.forecast.service import ForecastService

log = structlog.get_logger("controller.daemon.forecast")

CHECK_S = 30.0  # how often the wall clock is checked [s of the monotonic clock]
JUMP_S = 2.0  # a difference between the two clocks' advance larger than this is a step [s]


class ClockCheck:
    """Checks the wall clock against the monotonic one and runs a due decision the scheduler has not.

    service : the forecast service; its clock is the wall clock checked.
    scheduler : woken after a step (an `AsyncIOScheduler`, or anything with ``wakeup()``); None: none.
    monotonic : the clock that never steps [s].
    sleep : awaited between checks [s] (`run`).
    period_s : the time between checks [s of `monotonic`].
    """

    def __init__(
        self,
        service: ForecastService,
        scheduler: Any = None,
        *,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        period_s: float = CHECK_S,
    ) -> None:
        self._service = service
        self._scheduler = scheduler
        self._monotonic = monotonic
        self._sleep = sleep
        self.period_s = period_s
        self._last: tuple[float, float] | None = None  # (wall, monotonic) at the last check

    async def check(self) -> ForecastDecision | None:
        """One check; the decision it ran, if any. Never raises for network or data problems."""
        now = self._service.now()
        wall, mono = now.timestamp(), self._monotonic()
        last, self._last = self._last, (wall, mono)
        if last is None:  # the first check only takes its bearings: a run missed at start-up is run_missed's
            return None
        step_s = (wall - last[0]) - (mono - last[1])
        jumped = abs(step_s) > JUMP_S
        if jumped:
            log.warning("forecast.clock_jump", step_s=round(step_s, 3), wall_utc=iso_or_none(now))
            if self._scheduler is not None and self._scheduler.running:
                self._scheduler.wakeup()  # its next run, worked out again from the new wall time
        window = self._service.due(now)
        if window is None:
            return None
        late_s = (now - window.decision).total_seconds()
        if not jumped and late_s < self.period_s:
            return None  # on time so far: the job's
        log.warning(
            "forecast.caught_up",
            date=window.date.isoformat(),
            decision_time=iso_or_none(window.decision),
            late_s=round(late_s, 3),
            after="a wall-clock step" if jumped else "no run by the daily job",
        )
        return await self._service.run_due(now, trigger="clock-check")

    async def run(self) -> None:
        """Check every `period_s`, until cancelled (the daemon's stop); a failed check is logged."""
        while True:
            try:
                await self.check()
            except Exception:  # a bug here must not end the checks, nor the daemon
                log.exception("forecast.clock_check_failed")
            await self._sleep(self.period_s)
