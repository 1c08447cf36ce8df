"""The night's decision across wall-clock steps (the clock check), once per night whoever runs it, over real
HTTP on loopback. The daily job under a simulated clock is `tests/test_forecast_driven.py`'s."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
import zoneinfo
from pathlib import Path
from typing import Any

import structlog
from apscheduler.events import EVENT_JOB_EXECUTED

from config.schema import Config
from controller.daemon.forecast import ForecastService
from controller.daemon.forecast.clockcheck import JUMP_S, ClockCheck
from controller.daemon.forecast.schedule import (
    FORECAST_JOB_ID,
    make_scheduler,
    run_forecast_job,
    start_forecast_schedule,
)
from tests.ipma_server import IpmaServer, Reply, fixture_json

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
NIGHT = dt.date(2026, 1, 5)
DECISION = dt.datetime(2026, 1, 5, 1, 30, tzinfo=dt.UTC)  # 01:30 WET
WAIT_S = 30.0  # the longest any wait here may take on a loaded machine; nothing asserts on speed


def forecast_for(night: dt.date) -> dict[str, Any]:
    """The cloudy fixture moved so that `night` is its second day (type 4), issued the evening before."""
    doc = fixture_json("daily-2026-01-04-evening.json")
    first = night - dt.timedelta(days=1)
    doc["dataUpdate"] = f"{first.isoformat()}T19:31:02"
    for i, day in enumerate(doc["data"]):
        day["forecastDate"] = (first + dt.timedelta(days=i)).isoformat()
    return doc


def make_config(server: IpmaServer, data_dir: Path) -> Config:
    fc = {"base_url": server.base_url, "timeout_s": 5.0, "retries": 0}
    return Config.model_validate({"forecast": fc, "daemon": {"data_dir": str(data_dir)}})


class Clocks:
    """A wall clock that can be stepped, and a monotonic clock that cannot."""

    def __init__(self, wall: dt.datetime) -> None:
        self.wall, self.mono = wall, 1000.0

    def __call__(self) -> dt.datetime:
        return self.wall

    def monotonic(self) -> float:
        return self.mono

    def advance(self, seconds: float) -> None:
        self.wall += dt.timedelta(seconds=seconds)
        self.mono += seconds

    def step(self, seconds: float) -> None:  # NTP, an operator: the wall clock alone moves
        self.wall += dt.timedelta(seconds=seconds)


def events(logs: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [e for e in logs if e["event"] == name]


# --- the check, on its own -----------------------------------------------------------------------------------


async def test_a_forward_step_across_the_decision_time_is_decided_at_the_next_check(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(forecast_for(NIGHT))
    clocks = Clocks(DECISION - dt.timedelta(minutes=30))  # 01:00
    service = ForecastService(make_config(ipma_server, tmp_path), clock=clocks)
    check = ClockCheck(service, monotonic=clocks.monotonic, period_s=30.0)
    assert await check.check() is None  # 01:00: nothing due
    clocks.advance(30.0)
    clocks.step(2 * 3600.0)  # 01:00:30 becomes 03:00:30
    with structlog.testing.capture_logs() as logs:
        decision = await check.check()
    assert decision is not None and decision.date == NIGHT and decision.cloudy is True
    assert decision.decided_at == DECISION + dt.timedelta(hours=1, minutes=30, seconds=30)  # at once
    [jump] = events(logs, "forecast.clock_jump")
    assert jump["step_s"] == 7200.0 and jump["log_level"] == "warning"
    [caught] = events(logs, "forecast.caught_up")
    assert caught["after"] == "a wall-clock step" and caught["late_s"] == 5430.0
    [done] = events(logs, "forecast.decision")
    assert done["trigger"] == "clock-check"
    clocks.advance(30.0)
    assert await check.check() is None and ipma_server.hits() == 1  # decided: once


async def test_without_a_step_the_check_leaves_the_decision_to_the_job_for_one_period(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(forecast_for(NIGHT))
    clocks = Clocks(DECISION - dt.timedelta(seconds=10))
    service = ForecastService(make_config(ipma_server, tmp_path), clock=clocks)
    check = ClockCheck(service, monotonic=clocks.monotonic, period_s=30.0)
    for _ in range(4):  # 01:29:50 .. 01:30:20: due from 01:30:00, but the job's for a period
        assert await check.check() is None
        clocks.advance(10.0)
    with structlog.testing.capture_logs() as logs:
        decision = (
            await check.check()
        )  # 01:30:30: the job has not run (a lost timer, a stall): the check does
    assert decision is not None and ipma_server.hits() == 1
    assert events(logs, "forecast.caught_up")[0]["after"] == "no run by the daily job"
    assert not events(logs, "forecast.clock_jump")


async def test_a_backward_step_is_logged_and_nothing_runs_early(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(forecast_for(NIGHT))
    clocks = Clocks(DECISION + dt.timedelta(minutes=10))  # 01:40, decided already
    service = ForecastService(make_config(ipma_server, tmp_path), clock=clocks)
    await service.run(NIGHT)
    check = ClockCheck(service, monotonic=clocks.monotonic)
    await check.check()
    clocks.advance(30.0)
    clocks.step(-JUMP_S * 2)
    with structlog.testing.capture_logs() as logs:
        assert await check.check() is None
    assert events(logs, "forecast.clock_jump")[0]["step_s"] == -4.0
    assert ipma_server.hits() == 1


async def test_two_triggers_at_once_decide_the_night_once(ipma_server: IpmaServer, tmp_path: Path) -> None:
    gate = threading.Event()  # IPMA answers once both have started
    ipma_server.daily(Reply.json(forecast_for(NIGHT), gate=gate))
    clocks = Clocks(DECISION + dt.timedelta(seconds=1))
    service = ForecastService(make_config(ipma_server, tmp_path), clock=clocks)
    job = asyncio.create_task(run_forecast_job(service))
    await asyncio.to_thread(ipma_server.requested.wait, WAIT_S)
    assert service.running(NIGHT) and service.due() is None
    with structlog.testing.capture_logs() as logs:
        assert await service.run_due(trigger="clock-check") is None
        await run_forecast_job(service)  # the job again (a live edit, APScheduler after a wakeup)
    gate.set()
    await asyncio.wait_for(job, WAIT_S)
    assert ipma_server.hits() == 1 and service.cloudy_for(NIGHT) is True
    assert [e["why"] for e in events(logs, "forecast.job_skipped")] == ["being decided"]


async def test_at_start_up_the_missed_run_decides_and_the_check_gives_way(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    gate = threading.Event()
    ipma_server.daily(Reply.json(forecast_for(NIGHT), gate=gate))
    clocks = Clocks(DECISION + dt.timedelta(minutes=15))  # started at 01:45, nothing decided
    service = ForecastService(make_config(ipma_server, tmp_path), clock=clocks)
    check = ClockCheck(service, monotonic=clocks.monotonic)
    assert await check.check() is None  # its bearings only, although the night is overdue
    missed = asyncio.create_task(service.run_missed())
    await asyncio.to_thread(ipma_server.requested.wait, WAIT_S)
    clocks.advance(30.0)
    assert await check.check() is None  # being decided
    assert await service.run_missed() is None  # a second start-up run (a restart) gives way too
    gate.set()
    decision = await asyncio.wait_for(missed, WAIT_S)
    assert decision is not None and ipma_server.hits() == 1


# --- the real scheduler beside the check ---------------------------------------------------------------------


async def test_after_a_forward_step_the_check_decides_and_the_real_schedulers_job_gives_way(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    """The production AsyncIOScheduler and job on this event loop and the real clock, beside the check as the
    daemon runs them; the wall clock the service and the check read is stepped 2 h forward at 01:00.
    Nothing of APScheduler is replaced: its job is made due through its public `modify_job`."""
    ipma_server.daily(forecast_for(NIGHT))
    loop = asyncio.get_running_loop()
    offset = [(DECISION - dt.timedelta(minutes=30)).timestamp() - loop.time()]  # the wall clock: 01:00

    def wall() -> dt.datetime:
        return dt.datetime.fromtimestamp(loop.time() + offset[0], dt.UTC)

    config = make_config(ipma_server, tmp_path)
    service = ForecastService(config, clock=wall)
    scheduler = make_scheduler(config)
    ran = asyncio.Event()
    scheduler.add_listener(lambda event: loop.call_soon_threadsafe(ran.set), EVENT_JOB_EXECUTED)
    check = ClockCheck(service, scheduler, monotonic=loop.time)
    try:
        with structlog.testing.capture_logs() as logs:
            start_forecast_schedule(scheduler, service, config)
            assert await check.check() is None  # its bearings, at 01:00
            offset[0] += 2 * 3600.0  # 01:00 becomes 03:00
            decision = await check.check()  # woken, the real scheduler finds nothing due on its clock
            assert decision is not None and decision.decided_at is not None
            assert decision.decided_at < DECISION + dt.timedelta(hours=2)  # at once, not at 03:30
            scheduler.modify_job(FORECAST_JOB_ID, next_run_time=dt.datetime.now(config.site.tz))
            async with asyncio.timeout(WAIT_S):
                await ran.wait()  # the job, run by the scheduler's own timer and executor
        assert [e["trigger"] for e in events(logs, "forecast.decision")] == ["clock-check"]
        assert [e["why"] for e in events(logs, "forecast.job_skipped")] == ["decided"]
        assert events(logs, "forecast.clock_jump")[0]["step_s"] == 7200.0
        assert ipma_server.hits() == 1
        job = scheduler.get_job(FORECAST_JOB_ID)  # and on to the next decision time of the real clock
        now = dt.datetime.now(dt.UTC)
        assert now < job.next_run_time <= now + dt.timedelta(hours=25)
    finally:
        scheduler.shutdown(wait=False)
        await asyncio.sleep(0)
