"""The daily job under a simulated clock (`driven.CycleScheduler`, as in HIL runs and the demo): the production
trigger and job on the daemon's time, run from the cycle start; over real HTTP on loopback, no patching."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
import zoneinfo
from pathlib import Path

import pytest
import structlog

from controller.daemon.forecast import ForecastService
from controller.daemon.forecast.clockcheck import ClockCheck
from controller.daemon.forecast.driven import CycleScheduler
from controller.daemon.forecast.schedule import (
    FORECAST_JOB_ID,
    DailyLocalTimeTrigger,
    make_scheduler,
    start_forecast_schedule,
)
from controller.timeutil import local_instant
from simulator.plant import PlantPorts
from tests.ipma_server import IpmaServer, Reply
from tests.ports import refused_port
from tests.test_daemon import config_doc, daemon, ipma_document, wait_for, write_yaml
from tests.test_forecast_clock import events, forecast_for, make_config

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
WAIT_S = 30.0  # the longest any wait here may take on a loaded machine; nothing asserts on speed


class SimClock:
    """A simulated clock: UTC seconds that move only when told to."""

    def __init__(self, start: dt.datetime) -> None:
        self.t = start.timestamp()

    def __call__(self) -> dt.datetime:
        return dt.datetime.fromtimestamp(self.t, dt.UTC)

    def at(self, when: dt.datetime) -> None:
        self.t = when.timestamp()


def utc(*args: int) -> dt.datetime:
    return dt.datetime(*args, tzinfo=dt.UTC)


@pytest.mark.parametrize(
    ("night", "fires"),
    [
        (dt.date(2026, 1, 5), utc(2026, 1, 5, 1, 30)),
        (dt.date(2026, 3, 29), utc(2026, 3, 29, 1, 0)),  # 02:00 WEST, the end of the gap
        (dt.date(2026, 10, 25), utc(2026, 10, 25, 0, 30)),  # the first 01:30
    ],
    ids=["winter", "spring-forward", "fall-back"],
)
async def test_a_stepped_clock_runs_the_production_job_once_in_the_first_cycle_at_its_fire_time(
    ipma_server: IpmaServer, tmp_path: Path, night: dt.date, fires: dt.datetime
) -> None:
    """What the daemon does at each cycle start on the plant's clock: run what is due and wait for it, then
    the clock check; 2 s cycles from 00:00 UTC to an hour after the fire time."""
    ipma_server.daily(forecast_for(night))
    config = make_config(ipma_server, tmp_path)
    clock = SimClock(utc(night.year, night.month, night.day))
    service = ForecastService(config, clock=clock)
    scheduler = CycleScheduler(config.site.tz, clock)
    check = ClockCheck(service, scheduler, monotonic=lambda: clock.t)
    try:
        with structlog.testing.capture_logs() as logs:
            job = start_forecast_schedule(scheduler, service, config)
            seen: list[float] = []  # the cycles that saw the night decided
            while clock.t < fires.timestamp() + 3600.0:
                await scheduler.run_pending(wait_s=WAIT_S)
                await check.check()
                if service.cloudy_for(night) is not None:
                    seen.append(clock.t)
                clock.t += 2.0
    finally:
        scheduler.shutdown(wait=False)
    assert isinstance(job.trigger, DailyLocalTimeTrigger)
    [scheduled] = events(logs, "forecast.scheduled")
    assert scheduled["next_run"] == fires.astimezone(LISBON).isoformat()
    assert (scheduled["trigger"], scheduled["timer"]) == ("DailyLocalTimeTrigger", "CycleScheduler")
    assert seen[0] == fires.timestamp(), "decided in the first cycle at its fire time, before it went on"
    [decided] = events(logs, "forecast.decision")
    assert decided["trigger"] == "schedule" and decided["decided_at"] == fires.isoformat()
    assert ipma_server.hits() == 1 and not events(logs, "forecast.caught_up")
    next_night = local_instant(night + dt.timedelta(days=1), dt.time(1, 30), LISBON)
    assert job.next_run_time.astimezone(dt.UTC) == next_night


async def test_the_job_on_a_simulated_clock_is_the_one_production_schedules(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    """`start_forecast_schedule` gives a real AsyncIOScheduler on the system clock and a CycleScheduler the
    same job: function, arguments, options, and a trigger of the same class and fields."""
    config = make_config(ipma_server, tmp_path)
    service = ForecastService(config)
    real = make_scheduler(config)
    cycle = CycleScheduler(config.site.tz, lambda: dt.datetime.now(dt.UTC))
    try:
        production = start_forecast_schedule(real, service, config)
        simulated = start_forecast_schedule(cycle, service, config)
        assert real.running and cycle.running
        assert simulated.func is production.func and list(simulated.args) == list(production.args)
        options = ("id", "name", "misfire_grace_time", "coalesce", "max_instances")
        assert [getattr(simulated, o) for o in options] == [getattr(production, o) for o in options]
        assert type(simulated.trigger) is type(production.trigger) is DailyLocalTimeTrigger
        assert str(simulated.trigger) == str(production.trigger) and simulated.trigger.timezone == LISBON
        for now in (utc(2026, 1, 5, 0, 0), utc(2026, 3, 29, 0, 59), utc(2026, 10, 25, 0, 31)):
            ask = (None, now.astimezone(LISBON))
            assert simulated.trigger.get_next_fire_time(*ask) == production.trigger.get_next_fire_time(*ask)
    finally:
        real.shutdown(wait=False)
        cycle.shutdown(wait=False)
        await asyncio.sleep(0)


async def test_fire_times_passed_in_one_step_are_coalesced_into_one_run(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    """An accelerated run stalled for two days: the three 01:30s it passed give one run, for tonight."""
    night = dt.date(2026, 1, 7)
    ipma_server.daily(forecast_for(night))
    config = make_config(ipma_server, tmp_path)
    clock = SimClock(utc(2026, 1, 5, 1, 0))
    service = ForecastService(config, clock=clock)
    scheduler = CycleScheduler(config.site.tz, clock)
    try:
        with structlog.testing.capture_logs() as logs:
            job = start_forecast_schedule(scheduler, service, config)
            await scheduler.run_pending(wait_s=WAIT_S)
            assert ipma_server.hits() == 0  # 01:00: nothing due
            clock.at(utc(2026, 1, 7, 1, 35))
            await scheduler.run_pending(wait_s=WAIT_S)
    finally:
        scheduler.shutdown(wait=False)
    [decided] = events(logs, "forecast.decision")
    assert decided["date"] == night.isoformat() and decided["trigger"] == "schedule"
    assert ipma_server.hits() == 1 and not events(logs, "forecast.job_missed")
    assert job.next_run_time.astimezone(dt.UTC) == utc(2026, 1, 8, 1, 30)


async def test_a_run_later_than_the_misfire_grace_is_skipped(ipma_server: IpmaServer, tmp_path: Path) -> None:
    """The grace is the charge window (01:30 to 08:00): a first cycle after 08:00 runs nothing."""
    ipma_server.daily(forecast_for(dt.date(2026, 1, 5)))
    config = make_config(ipma_server, tmp_path)
    clock = SimClock(utc(2026, 1, 5, 1, 0))
    service = ForecastService(config, clock=clock)
    scheduler = CycleScheduler(config.site.tz, clock)
    try:
        with structlog.testing.capture_logs() as logs:
            job = start_forecast_schedule(scheduler, service, config)
            clock.at(utc(2026, 1, 5, 8, 30))
            await scheduler.run_pending(wait_s=WAIT_S)
    finally:
        scheduler.shutdown(wait=False)
    [missed] = events(logs, "forecast.job_missed")
    assert missed["job"] == FORECAST_JOB_ID and missed["late_s"] == 7 * 3600.0
    assert missed["scheduled"] == "2026-01-05T01:30:00+00:00"
    assert ipma_server.hits() == 0 and not events(logs, "forecast.decision")
    assert job.next_run_time.astimezone(dt.UTC) == utc(2026, 1, 6, 1, 30)


async def test_a_run_under_way_is_not_started_again_and_the_wait_has_a_deadline() -> None:
    """max_instances 1 on the production trigger; the cycle waits `wait_s` at most for a run that hangs."""
    clock = SimClock(utc(2026, 1, 5, 1, 29))
    scheduler = CycleScheduler(LISBON, clock)
    release = asyncio.Event()
    runs: list[dt.datetime] = []

    async def hangs() -> None:
        runs.append(clock())
        await release.wait()

    trigger = DailyLocalTimeTrigger(dt.time(1, 30), LISBON)
    job = scheduler.add_job(hangs, trigger, id="hangs", misfire_grace_time=60, max_instances=1)
    scheduler.start()
    try:
        with structlog.testing.capture_logs() as logs:
            clock.at(utc(2026, 1, 5, 1, 30))
            await scheduler.run_pending(wait_s=0.05)  # returns with the run still under way
            assert runs == [utc(2026, 1, 5, 1, 30)] and len(job.running) == 1
            clock.at(utc(2026, 1, 6, 1, 30))
            await scheduler.run_pending(wait_s=0.05)
        [refused] = events(logs, "forecast.job_max_instances")
        assert refused["scheduled"] == "2026-01-06T01:30:00+00:00" and len(runs) == 1
        assert job.next_run_time == utc(2026, 1, 7, 1, 30)
        release.set()
        [task] = job.running
        await asyncio.wait_for(task, WAIT_S)
        assert not job.running
    finally:
        scheduler.shutdown(wait=False)


async def test_shutdown_cancels_a_run_under_way(ipma_server: IpmaServer, tmp_path: Path) -> None:
    gate = threading.Event()  # IPMA never answers while the test runs
    ipma_server.daily(Reply.json(forecast_for(dt.date(2026, 1, 5)), gate=gate))
    config = make_config(ipma_server, tmp_path)
    clock = SimClock(utc(2026, 1, 5, 1, 30))
    service = ForecastService(config, clock=clock)
    scheduler = CycleScheduler(config.site.tz, clock)
    try:
        job = start_forecast_schedule(scheduler, service, config)
        await scheduler.run_pending()  # an accelerated clock's: the run goes on in the background
        await asyncio.to_thread(ipma_server.requested.wait, WAIT_S)
        [task] = job.running
        assert service.running(dt.date(2026, 1, 5))
        scheduler.shutdown(wait=False)
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(task, WAIT_S)
        assert not scheduler.running and service.decision_for(dt.date(2026, 1, 5)) is None
        await scheduler.run_pending()  # a stopped scheduler runs nothing
        assert not job.running
    finally:
        gate.set()


def test_a_taken_id_is_refused_unless_replaced() -> None:
    scheduler = CycleScheduler(LISBON, lambda: utc(2026, 1, 5, 0, 0))
    trigger = DailyLocalTimeTrigger(dt.time(1, 30), LISBON)

    async def job() -> None:
        return None

    scheduler.add_job(job, trigger, id="a")
    with pytest.raises(ValueError, match="'a'"):
        scheduler.add_job(job, trigger, id="a")
    scheduler.start()
    later = DailyLocalTimeTrigger(dt.time(1, 10), LISBON)
    replaced = scheduler.add_job(job, later, id="a", replace_existing=True)
    assert scheduler.get_jobs() == [replaced] and replaced.next_run_time == utc(2026, 1, 5, 1, 10)


# --- in the daemon ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # a real daemon process
async def test_an_accelerated_clock_decides_the_night_through_the_production_trigger_and_job(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    """As the demo and real-time HIL runs drive it: the daily job is the production trigger and job on the
    daemon's clock, run by the loop's timer in the background (the devices refuse: the fallback covers it)."""
    ipma_server.daily(ipma_document(dt.datetime(2018, 1, 2, 19, 31, 2)))  # the issue of the evening before
    with refused_port() as port:
        doc = config_doc(PlantPorts(port, port, port), tmp_path / "data", ipma_server.base_url, "scm-rr-wf")
        doc["devices"]["battery_inverter"]["device_id"] = 3  # one port for all: each its own id
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        start = "2018-01-03T01:29:40+00:00"  # Lisbon is on UTC in January
        async with daemon(cfg, tmp_path / "daemon.log", "--start", start, clock="accelerated:10") as d:
            await wait_for("the decision", lambda: bool(d.events("forecast.decision")), d)
            # no device answers: the stop cannot confirm 0 W at the inverter, and says so (exit 1)
            assert await d.stop() == 1, d.log_text()
            assert d.events("shutdown_setpoint_unconfirmed")
    [scheduled] = d.events("forecast.scheduled")
    assert scheduled["next_run"] == "2018-01-03T01:30:00+00:00", "on the daemon's clock, not the system's"
    assert (scheduled["trigger"], scheduled["timer"]) == ("DailyLocalTimeTrigger", "CycleScheduler")
    [decided] = d.events("forecast.decision")
    assert decided["trigger"] == "schedule" and decided["date"] == "2018-01-03"
    assert decided["decided_at"] >= "2018-01-03T01:30:00+00:00" and decided["fallback_used"] is False
    assert not d.events("forecast.missed_run") and ipma_server.hits() == 1
