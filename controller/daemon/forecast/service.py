"""`ForecastService`: fetches on the event loop, retries until the charge start, decides, logs one event,
persists, and answers the control loop's `cloudy_for(date)` (async orchestration)."""

from __future__ import annotations

import asyncio
import datetime as dt
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path

import structlog

from config.schema import Config, Forecast, Setpoints
from controller.daemon.forecast.client import fetch_daily
from controller.daemon.forecast.decision import (
    FallbackState,
    ForecastDecision,
    GoodForecast,
    decide_night,
    iso_or_none,
)
from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short
from controller.daemon.forecast.freshness import age_reference, fresh_when_fetched, stale_age_h, stale_error
from controller.daemon.forecast.ipma import NO_INFORMATION, IpmaDaily
from controller.daemon.forecast.nights import NightWindow, coming_night_date, night_window
from controller.daemon.forecast.store import (
    DECISIONS_FILE,
    KEEP_DECISIONS,
    KEEP_FORECASTS,
    PersistedState,
    dump_state,
    load_state,
    write_atomic,
)

log = structlog.get_logger("controller.daemon.forecast")

Clock = Callable[[], dt.datetime]  # returns an aware UTC datetime
Sleep = Callable[[float], Awaitable[None]]


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class ForecastService:
    """Fetches, decides, logs and persists the night-charge decision; answers `cloudy_for(date)`.

    config : the site configuration (forecast, setpoints, site time zone, daemon data folder).
    data_dir : where `forecast-decisions.json` lives; default `config.daemon.data_dir`.
    clock : returns the current time as an aware UTC datetime.
    sleep : awaited between retries [s].
    read_only : read the persisted state but never write it (the `forecast` command).
    on_decision : called with each new decision (metrics, status lines); its errors are logged, not raised.
    """

    def __init__(
        self,
        config: Config,
        data_dir: str | Path | None = None,
        *,
        clock: Clock = utc_now,
        sleep: Sleep = asyncio.sleep,
        read_only: bool = False,
        on_decision: Callable[[ForecastDecision], None] | None = None,
    ) -> None:
        self._forecast: Forecast = config.forecast
        self._setpoints: Setpoints = config.setpoints
        self._tz = config.site.tz
        self._clock = clock
        self._sleep = sleep
        self._read_only = read_only
        self._on_decision = on_decision
        self.path = Path(config.daemon.data_dir if data_dir is None else data_dir) / DECISIONS_FILE
        self._lock = asyncio.Lock()
        self._running: set[dt.date] = set()  # nights whose run has begun and not ended
        try:
            state = load_state(self.path)
        except ValueError as exc:
            log.error("forecast.state_unreadable", path=str(self.path), error=str(exc))
            state = PersistedState({}, ())
        self._decisions = dict(state.decisions)
        self._recent = list(state.recent)

    # The control loop's side: cheap, synchronous, never blocks.

    def cloudy_for(self, date: dt.date) -> bool | None:
        """The decision for the night of `date`: True charge, False don't, None not decided yet."""
        decision = self._decisions.get(date)
        return None if decision is None else decision.cloudy

    def decision_for(self, date: dt.date) -> ForecastDecision | None:
        return self._decisions.get(date)

    def weather_type(self, date: dt.date) -> int | None:
        """IPMA's idWeatherType for `date` in the newest forecast fetched that has it (an issue holds up to
        5 days), None when none has it or it carries no information (-99, 0)."""
        for good in self._recent:  # newest first
            day = good.daily.day(date)
            if day is not None:
                return None if day.id_weather_type in NO_INFORMATION else int(day.id_weather_type)
        return None

    def running(self, date: dt.date) -> bool:
        """Whether a run for the night of `date` has begun and not ended."""
        return date in self._running

    @property
    def latest(self) -> ForecastDecision | None:
        """The decision of the newest night decided so far."""
        return self._decisions[max(self._decisions)] if self._decisions else None

    @property
    def setpoints(self) -> Setpoints:
        return self._setpoints

    def update_setpoints(self, setpoints: Setpoints) -> None:
        """Take live-edited setpoints (cloudy set, night times) for the next decision."""
        self._setpoints = setpoints

    def now(self) -> dt.datetime:
        """The injected clock, as UTC (arithmetic on local aware times is off by the DST shift)."""
        return self._clock().astimezone(dt.UTC)

    def night_date(self, now: dt.datetime | None = None) -> dt.date:
        """The night running at `now` (until its end time), or else the next one."""
        return coming_night_date(self.now() if now is None else now, self._setpoints.night_charge, self._tz)

    def window(self, date: dt.date) -> NightWindow:
        return night_window(date, self._setpoints.night_charge, self._tz)

    # The job's side.

    def due(self, now: dt.datetime | None = None) -> NightWindow | None:
        """The night whose decision is due at `now`: its decision time has passed, its window still runs,
        and it is neither decided nor being decided. None when there is none."""
        now = self.now() if now is None else now.astimezone(dt.UTC)
        window = self.window(self.night_date(now))
        if not window.decision <= now < window.end:
            return None
        if window.date in self._decisions or window.date in self._running:
            return None
        return window

    async def run_due(self, now: dt.datetime | None = None, *, trigger: str) -> ForecastDecision | None:
        """Decide the night that is due at `now` (`due`), once: whichever of the daily job and the clock
        check comes first runs it, the other finds it decided or running and does nothing (None)."""
        window = self.due(now)
        if window is None:
            return None
        return await self.run(window.date, trigger=trigger)

    async def run(self, date: dt.date, *, trigger: str = "direct") -> ForecastDecision:
        """Fetch (with retries until the night's charge start), decide, log and persist; never raises
        for network or data problems.

        trigger : what started the run, in the log line: ``schedule`` (the daily job), ``clock-check``
            (`clockcheck.ClockCheck`, after a wall-clock step), ``missed-run`` (at start-up).
        """
        self._running.add(date)  # before the first await: `due` sees it at once
        try:
            async with self._lock:
                decision, attempts = await self._decide_with_retries(date)
                self._decisions[date] = decision
                log.info(
                    "forecast.decision",
                    **{k: v for k, v in decision.to_json().items() if v is not None},
                    attempts=attempts,
                    trigger=trigger,
                )
                if not self._read_only:
                    await self._persist()
        finally:
            self._running.discard(date)
        if self._on_decision is not None:
            try:
                self._on_decision(decision)
            except Exception:  # a broken observer must not cost the night its decision
                log.exception("forecast.on_decision_failed", date=date.isoformat())
        return decision

    async def run_missed(self, now: dt.datetime | None = None) -> ForecastDecision | None:
        """At start-up: decide now if tonight's decision time has passed, its window still runs and no
        decision is persisted for it. Returns the new decision, or None when there was nothing to do.

        A persisted decision is kept (a restart during the night resumes an armed charge), except one
        that fell back while the charge has not started yet: that one is tried again, as the job would
        have kept retrying until the charge start had the daemon not stopped.
        """
        now = self.now() if now is None else now.astimezone(dt.UTC)
        date = self.night_date(now)
        window = self.window(date)
        if not window.decision <= now < window.end:
            return None
        if self.running(date):  # the daily job or the clock check is at it already
            return None
        known = self._decisions.get(date)
        if known is not None and not (known.fallback_used and now < window.start):
            log.info("forecast.restored", date=date.isoformat(), cloudy=known.cloudy, reason=known.reason)
            return None
        log.info(
            "forecast.missed_run",
            date=date.isoformat(),
            decision_time=iso_or_none(window.decision),
            retried_fallback=known is not None,
        )
        return await self.run(date, trigger="missed-run")

    async def _decide_with_retries(self, date: dt.date) -> tuple[ForecastDecision, int]:
        fc = self._forecast
        window = self.window(date)
        deadline = window.start
        # what was had before this run, and was fresh when it was fetched
        fallback = FallbackState(fc.fallback, fresh_when_fetched(tuple(self._recent), fc.max_age_h, self._tz))
        attempt = 0
        while True:
            attempt += 1
            source = await self._fetch()
            now = self.now()
            if isinstance(source, IpmaDaily):
                source = self._screen(source, date, window, now)
            if isinstance(source, IpmaDaily):  # a stale answer is never kept for the last-good fallback
                self._remember(GoodForecast(now, source))
            decision = decide_night(source, date, self._setpoints, fallback, fetched_at=now)
            if not decision.fallback_used or attempt > fc.retries:
                break
            delay = min(fc.backoff_initial_s * 2.0 ** (attempt - 1), fc.backoff_max_s)
            if now + dt.timedelta(seconds=delay + fc.timeout_s) > deadline:
                log.warning(
                    "forecast.retries_stopped",
                    date=date.isoformat(),
                    attempt=attempt,
                    reason=decision.reason,
                    charge_start=iso_or_none(deadline),
                )
                break
            log.warning(
                "forecast.attempt_failed",
                date=date.isoformat(),
                attempt=attempt,
                reason=decision.reason,
                retry_in_s=delay,
            )
            await self._sleep(delay)
        return replace(decision, decided_at=self.now()), attempt

    async def _fetch(self) -> IpmaDaily | ForecastError:
        fc = self._forecast
        try:  # on the event loop, under one deadline: cancelled at once when the daemon stops
            return await fetch_daily(fc.base_url, fc.location_id, fc.timeout_s)
        except ForecastError as exc:
            return exc
        except Exception as exc:  # a bug must not cost the night its decision: fall back, loudly
            log.exception("forecast.fetch_crashed")
            return ForecastError(ForecastErrorKind.INTERNAL, f"{type(exc).__name__}: {short(str(exc))}")

    def _screen(
        self, daily: IpmaDaily, date: dt.date, window: NightWindow, fetched_at: dt.datetime
    ) -> IpmaDaily | ForecastError:
        """`daily`, or the `stale` error that refuses it (logged as ``forecast.stale``)."""
        max_age_h = self._forecast.max_age_h
        reference, at = age_reference(window.decision, fetched_at)
        stale = stale_error(daily.data_update, reference, max_age_h, self._tz, at=at)
        if stale is None:
            return daily
        log.warning(
            "forecast.stale",
            date=date.isoformat(),
            data_update=None if daily.data_update is None else short(daily.data_update, 40),
            age_h=stale_age_h(daily.data_update, reference, self._tz),
            max_age_h=max_age_h,
            reference=iso_or_none(reference),
            reason=stale.reason,
        )
        return stale

    def _remember(self, good: GoodForecast) -> None:
        # the same issue fetched again (a retry) replaces its copy rather than pushing older issues out
        self._recent = [g for g in self._recent if g.daily.data_update != good.daily.data_update]
        self._recent.insert(0, good)
        del self._recent[KEEP_FORECASTS:]

    async def _persist(self) -> None:
        text = dump_state(PersistedState(dict(self._decisions), tuple(self._recent)))
        try:
            await asyncio.to_thread(write_atomic, self.path, text)
        except OSError as exc:
            log.error("forecast.persist_failed", path=str(self.path), error=str(exc))
        # keep memory as bounded as the file
        for date in sorted(self._decisions)[:-KEEP_DECISIONS]:
            del self._decisions[date]


async def decide_now(
    config: Config,
    date: dt.date | None = None,
    *,
    clock: Clock = utc_now,
) -> ForecastDecision:
    """Query the forecast once and decide the night of `date` now, writing nothing (`vrfb-ems forecast`).

    date : the night, named by the local date of its decision time; by default the night running now
        (until its end time) or else the coming one.

    One attempt, no retries (an operator is waiting); the last-good fallback reads the daemon's persisted
    forecasts if the data folder is readable. Network and data problems, and a stale forecast
    (`freshness`), give a decision with ``fallback_used`` true and the reason.
    """
    fc, tz = config.forecast, config.site.tz
    night_charge = config.setpoints.night_charge
    night = date if date is not None else coming_night_date(clock(), night_charge, tz)
    try:
        recent = load_state(Path(config.daemon.data_dir) / DECISIONS_FILE).recent
    except ValueError:
        recent = ()
    source: IpmaDaily | ForecastError
    try:
        source = await fetch_daily(fc.base_url, fc.location_id, fc.timeout_s)
    except ForecastError as exc:
        source = exc
    fetched_at = clock()
    if isinstance(source, IpmaDaily):  # the daemon's stale-data rule, as the night's run would apply it
        reference, at = age_reference(night_window(night, night_charge, tz).decision, fetched_at)
        source = stale_error(source.data_update, reference, fc.max_age_h, tz, at=at) or source
    fallback = FallbackState(fc.fallback, fresh_when_fetched(recent, fc.max_age_h, tz))
    return decide_night(source, night, config.setpoints, fallback, fetched_at=fetched_at)
