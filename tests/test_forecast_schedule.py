"""The forecast service (retries, fallback, persistence, missed runs) and the 01:30 job across DST."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import threading
import zoneinfo
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import structlog
from apscheduler.events import EVENT_JOB_ERROR, EVENT_JOB_EXECUTED, EVENT_JOB_MISSED
from apscheduler.schedulers.asyncio import AsyncIOScheduler
from apscheduler.triggers.cron import CronTrigger

from config.schema import Config
from controller import decision as core_api
from controller import timeutil
from controller.daemon.forecast import (
    DECISIONS_FILE,
    KEEP_DECISIONS,
    ForecastService,
    night_window,
)
from controller.daemon.forecast.schedule import (
    FORECAST_JOB_ID,
    DailyLocalTimeTrigger,
    make_scheduler,
    misfire_grace_s,
    run_forecast_job,
    start_forecast_schedule,
)
from controller.timeutil import local_instant
from tests.ipma_server import IpmaServer, Reply, fixture_json

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
UTC = dt.UTC
NIGHT = dt.date(2026, 1, 5)
CLOUDY = "daily-2026-01-04-evening.json"


def lisbon(*args: int) -> dt.datetime:
    return dt.datetime(*args, tzinfo=LISBON).astimezone(UTC)


def utc(*args: int) -> dt.datetime:
    return dt.datetime(*args, tzinfo=UTC)


class FakeTime:
    """The injected clock and sleep: sleeping moves the clock, instantly."""

    def __init__(self, now: dt.datetime) -> None:
        self.t = now
        self.sleeps: list[float] = []

    def __call__(self) -> dt.datetime:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += dt.timedelta(seconds=seconds)


def make_config(server: IpmaServer, data_dir: Path, **forecast: Any) -> Config:
    fc = {"base_url": server.base_url, "timeout_s": 0.5, **forecast}
    return Config.model_validate({"forecast": fc, "daemon": {"data_dir": str(data_dir)}})


def service_at(config: Config, now: dt.datetime) -> tuple[ForecastService, FakeTime]:
    clock = FakeTime(now)
    return ForecastService(config, clock=clock, sleep=clock.sleep), clock


def saved(data_dir: Path) -> dict[str, Any]:
    result: dict[str, Any] = json.loads((data_dir / DECISIONS_FILE).read_text(encoding="utf-8"))
    return result


def files_in(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# --- the service ------------------------------------------------------------------------------------------


async def test_a_cloudy_night_is_decided_logged_once_and_persisted(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    service, _ = service_at(make_config(ipma_server, tmp_path), lisbon(2026, 1, 5, 1, 30))
    assert service.cloudy_for(NIGHT) is None  # not decided yet: the loop passes -1
    with structlog.testing.capture_logs() as logs:
        decision = await service.run(NIGHT)
    assert (decision.cloudy, decision.fallback_used, decision.id_weather_type) == (True, False, 4)
    assert decision.decided_at == lisbon(2026, 1, 5, 1, 30)
    assert service.cloudy_for(NIGHT) is True and service.latest == decision
    assert service.cloudy_for(dt.date(2026, 1, 6)) is None
    events = [e for e in logs if e["event"] == "forecast.decision"]
    assert len(events) == 1 and len(logs) == 1
    assert events[0]["date"] == "2026-01-05" and events[0]["cloudy"] is True and events[0]["attempts"] == 1
    state = saved(tmp_path)
    assert state["decisions"][0]["date"] == "2026-01-05" and state["decisions"][0]["cloudy"] is True
    assert state["recent_forecasts"][0]["forecast"]["dataUpdate"] == "2026-01-04T19:31:02"
    assert files_in(tmp_path) == [DECISIONS_FILE]  # no temp file left behind


async def test_each_decision_is_handed_to_the_observer(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    seen: list[Any] = []

    def broken(decision: Any) -> None:
        seen.append(decision)
        raise RuntimeError("metrics down")

    clock = FakeTime(lisbon(2026, 1, 5, 1, 30))
    service = ForecastService(make_config(ipma_server, tmp_path), tmp_path, clock=clock, on_decision=broken)
    with structlog.testing.capture_logs() as logs:
        decision = await service.run(NIGHT)
    assert seen == [decision] and service.cloudy_for(NIGHT) is True
    assert [e["event"] for e in logs] == ["forecast.decision", "forecast.on_decision_failed"]
    assert saved(tmp_path)["decisions"][0]["cloudy"] is True


async def test_a_clear_night_is_not_charged(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json("daily-2026-01-04-evening-clear.json"))
    service, _ = service_at(make_config(ipma_server, tmp_path), lisbon(2026, 1, 5, 1, 30))
    decision = await service.run(NIGHT)
    assert (decision.cloudy, decision.fallback_used, decision.id_weather_type) == (False, False, 1)
    assert service.cloudy_for(NIGHT) is False


async def test_retries_with_exponential_backoff_then_success(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(
        Reply.raw("busy", 503), Reply.raw("oops", 500), Reply.raw("<html>", 200), fixture_json(CLOUDY)
    )
    service, clock = service_at(make_config(ipma_server, tmp_path), lisbon(2026, 1, 5, 1, 30))
    with structlog.testing.capture_logs() as logs:
        decision = await service.run(NIGHT)
    assert ipma_server.hits() == 4 and clock.sleeps == [10.0, 20.0, 40.0]
    assert decision.cloudy is True and decision.fallback_used is False
    failed = [e for e in logs if e["event"] == "forecast.attempt_failed"]
    assert [e["attempt"] for e in failed] == [1, 2, 3] and failed[0]["reason"].startswith("http-status")


async def test_retries_are_capped_and_exhausted_then_the_fallback_decides(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(Reply.raw("oops", 500))
    config = make_config(ipma_server, tmp_path, retries=4, backoff_max_s=25, fallback="charge")
    service, clock = service_at(config, lisbon(2026, 1, 5, 1, 30))
    decision = await service.run(NIGHT)
    assert ipma_server.hits() == 5 and clock.sleeps == [10.0, 20.0, 25.0, 25.0]
    assert decision.fallback_used is True and decision.cloudy is True
    assert decision.reason.startswith("http-status: HTTP 500") and decision.reason.endswith("fallback charge")


async def test_retrying_stops_in_time_for_the_charge_start(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(Reply.raw("oops", 500))
    config = make_config(ipma_server, tmp_path, retries=6, backoff_initial_s=400, backoff_max_s=3600)
    service, clock = service_at(config, lisbon(2026, 1, 5, 1, 30))
    with structlog.testing.capture_logs() as logs:
        decision = await service.run(NIGHT)
    # 01:30:00, 01:36:40, 01:50:00; the next one (+1600 s) would land after the 02:00 start
    assert ipma_server.hits() == 3 and clock.sleeps == [400.0, 800.0]
    assert decision.decided_at is not None and decision.decided_at < lisbon(2026, 1, 5, 2, 0)
    assert decision.fallback_used is True
    assert any(e["event"] == "forecast.retries_stopped" for e in logs)


async def test_missing_date_no_information_and_empty_data_are_retried(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(
        fixture_json("daily-2026-01-04-evening-missing-today.json"),
        fixture_json("daily-2026-01-04-evening-no-information.json"),
        fixture_json("daily-empty.json"),
        fixture_json(CLOUDY),
    )
    service, clock = service_at(make_config(ipma_server, tmp_path), lisbon(2026, 1, 5, 1, 30))
    decision = await service.run(NIGHT)
    assert ipma_server.hits() == 4 and decision.cloudy is True and not decision.fallback_used


async def test_real_timeouts_fall_back(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(Reply.json(fixture_json(CLOUDY), delay_s=0.5))
    config = make_config(ipma_server, tmp_path, timeout_s=0.1, retries=1, fallback="no-charge")
    service, clock = service_at(config, lisbon(2026, 1, 5, 1, 30))
    decision = await service.run(NIGHT)
    # two attempts, one retry delay between them; the stand-in sees at most both (a request that times
    # out within 0.1 s may not have reached it yet, or at all, on a loaded machine)
    assert clock.sleeps == [10.0] and ipma_server.hits() <= 2
    assert decision.fallback_used is True and decision.cloudy is False
    assert decision.reason.startswith("timeout: ") and decision.reason.endswith("fallback no-charge")


async def test_the_request_does_not_block_the_event_loop(ipma_server: IpmaServer, tmp_path: Path) -> None:
    # IPMA answers only once a task of this event loop has opened the gate: a fetch that blocked the loop
    # would wait for its timeout and fall back instead.
    gate = threading.Event()
    ipma_server.daily(Reply.json(fixture_json(CLOUDY), gate=gate))
    service, _ = service_at(
        make_config(ipma_server, tmp_path, timeout_s=10.0, retries=0), lisbon(2026, 1, 5, 1, 30)
    )

    async def open_gate_once_the_request_waits() -> None:
        assert await asyncio.to_thread(ipma_server.requested.wait, 10.0)
        gate.set()  # on the event loop, while the request waits

    opener = asyncio.create_task(open_gate_once_the_request_waits())
    decision = await service.run(NIGHT)
    await opener
    assert decision.fallback_used is False and decision.cloudy is True


async def test_restart_during_a_night_charge_resumes_it(ipma_server: IpmaServer, tmp_path: Path) -> None:
    config = make_config(ipma_server, tmp_path)
    ipma_server.daily(fixture_json(CLOUDY))
    first, _ = service_at(config, lisbon(2026, 1, 5, 1, 30))
    await first.run(NIGHT)
    assert ipma_server.hits() == 1

    # the daemon dies at 02:40 during the charge and is back at 03:00; IPMA is now down
    ipma_server.daily(Reply.raw("oops", 500))
    now = lisbon(2026, 1, 5, 3, 0)
    second, _ = service_at(config, now)
    with structlog.testing.capture_logs() as logs:
        assert await second.run_missed() is None  # already decided: nothing to fetch
    assert ipma_server.hits() == 1
    assert [e["event"] for e in logs] == ["forecast.restored"]

    sp = core_api.config_setpoint_record(config)
    t_local = timeutil.local_seconds(now, LISBON)
    night = timeutil.night_date(t_local, float(sp[0].night_decision_s))
    assert night == NIGHT and second.cloudy_for(night) is True
    # the core starts afresh after the restart, too; at 03:00 it charges straight away
    fresh = core_api.CoreState.fresh(config.setpoints.moving_average_samples)
    cycle = core_api.decide(
        core_api.Measurements(pv_w=0.0, load_w=400.0, soc=0.30), fresh, sp, t_local, second.cloudy_for(night)
    )
    assert cycle.mode is core_api.Mode.NIGHT_CHARGE and cycle.command_w == -2700.0
    assert cycle.night_phase is core_api.NightPhase.CHARGING


async def test_the_last_good_forecast_survives_a_restart(ipma_server: IpmaServer, tmp_path: Path) -> None:
    config = make_config(ipma_server, tmp_path, retries=0)  # fallback: last-good (the default)
    ipma_server.daily(fixture_json("daily-2026-01-03-evening.json"))
    yesterday, _ = service_at(config, lisbon(2026, 1, 4, 1, 30))
    assert (await yesterday.run(dt.date(2026, 1, 4))).cloudy is False  # 2026-01-04: clear

    ipma_server.daily(Reply.raw("oops", 500))
    tonight, _ = service_at(config, lisbon(2026, 1, 5, 1, 30))  # a new process
    decision = await tonight.run(NIGHT)
    assert (decision.cloudy, decision.fallback_used, decision.id_weather_type) == (True, True, 5)
    assert "fallback last-good" in decision.reason and "2026-01-03T19:31:02" in decision.reason
    assert tonight.cloudy_for(NIGHT) is True
    assert [d["date"] for d in saved(tmp_path)["decisions"]] == ["2026-01-04", "2026-01-05"]


async def test_last_good_without_an_earlier_forecast_does_not_charge(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(fixture_json("daily-2026-01-04-evening-no-information.json"))
    service, _ = service_at(make_config(ipma_server, tmp_path, retries=0), lisbon(2026, 1, 5, 1, 30))
    decision = await service.run(NIGHT)
    assert decision.fallback_used is True and decision.cloudy is False and decision.id_weather_type == -99
    assert decision.reason.endswith("no earlier forecast holds 2026-01-05, so no charge")


async def test_the_file_keeps_the_last_nights_and_one_copy_per_forecast(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    service, clock = service_at(make_config(ipma_server, tmp_path, retries=0), lisbon(2026, 1, 5, 1, 30))
    nights = [NIGHT + dt.timedelta(days=i) for i in range(KEEP_DECISIONS + 3)]
    for night in nights:
        clock.t = night_window(night, service.setpoints.night_charge, LISBON).decision
        await service.run(night)
    state = saved(tmp_path)
    assert [d["date"] for d in state["decisions"]] == [n.isoformat() for n in nights[-KEEP_DECISIONS:]]
    assert len(state["recent_forecasts"]) == 1  # the same issue fetched 33 times
    assert files_in(tmp_path) == [DECISIONS_FILE]
    assert service.cloudy_for(nights[0]) is None and service.cloudy_for(nights[-1]) is not None


@pytest.mark.parametrize(
    "damage",
    [
        b'{"version": 1, "decisions": [{"date": "2026-01-0',
        b"[" * 100_000 + b"]" * 100_000,  # RecursionError in json
        b"\xff\xfe not UTF-8",
        b'{"version": 1, "decisions": [{"date": "99999-01-01", "cloudy": true}], "recent_forecasts": 5}',
        b'{"version": 1, "decisions": {"a": 1}, "recent_forecasts": [{"fetched_at": 3, "forecast": []}]}',
    ],
    ids=["truncated", "nested", "not-utf-8", "bad-date", "wrong-types"],
)
async def test_a_damaged_file_is_reported_and_replaced(
    ipma_server: IpmaServer, tmp_path: Path, damage: bytes
) -> None:
    (tmp_path / DECISIONS_FILE).write_bytes(damage)
    ipma_server.daily(fixture_json(CLOUDY))
    with structlog.testing.capture_logs() as logs:
        service, _ = service_at(make_config(ipma_server, tmp_path), lisbon(2026, 1, 5, 1, 30))
    assert logs[0]["event"] == "forecast.state_unreadable" and logs[0]["log_level"] == "error"
    assert service.cloudy_for(NIGHT) is None
    await service.run(NIGHT)
    assert saved(tmp_path)["decisions"][0]["cloudy"] is True


async def test_the_data_folder_is_created(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    service, _ = service_at(make_config(ipma_server, tmp_path / "var" / "vrfb"), lisbon(2026, 1, 5, 1, 30))
    await service.run(NIGHT)
    assert (tmp_path / "var" / "vrfb" / DECISIONS_FILE).is_file()


@pytest.mark.parametrize(
    ("now", "runs"),
    [
        (lisbon(2026, 1, 5, 1, 0), False),  # before the decision time: the job will run
        (lisbon(2026, 1, 5, 1, 45), True),  # down at 01:30, back before the start: retries still allowed
        (lisbon(2026, 1, 5, 2, 30), True),  # back during the window
        (lisbon(2026, 1, 5, 8, 0), False),  # the window is over
        (lisbon(2026, 1, 5, 12, 0), False),
    ],
    ids=["01:00", "01:45", "02:30", "08:00", "12:00"],
)
async def test_run_missed_runs_only_while_the_window_is_still_useful(
    ipma_server: IpmaServer, tmp_path: Path, now: dt.datetime, runs: bool
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    service, _ = service_at(make_config(ipma_server, tmp_path), now)
    decision = await service.run_missed(now)
    assert (decision is not None) is runs and ipma_server.hits() == int(runs)
    if decision is not None:
        assert decision.date == NIGHT and service.cloudy_for(NIGHT) is True


@pytest.mark.parametrize(
    ("restart", "refetched"),
    [(lisbon(2026, 1, 5, 1, 45), True), (lisbon(2026, 1, 5, 2, 30), False)],
    ids=["before-the-start", "after-the-start"],
)
async def test_a_fallback_decision_is_retried_after_a_restart_only_before_the_start(
    ipma_server: IpmaServer, tmp_path: Path, restart: dt.datetime, refetched: bool
) -> None:
    config = make_config(ipma_server, tmp_path, retries=0, fallback="charge")
    ipma_server.daily(Reply.raw("oops", 500))
    first, _ = service_at(config, lisbon(2026, 1, 5, 1, 30))
    assert (await first.run(NIGHT)).fallback_used

    ipma_server.daily(fixture_json("daily-2026-01-04-evening-clear.json"))  # IPMA is back
    second, _ = service_at(config, restart)
    decision = await second.run_missed()
    assert ipma_server.hits() == 1 + int(refetched)
    if refetched:  # the charge had not started: the real forecast replaces the fallback
        assert decision is not None and not decision.fallback_used
        assert second.cloudy_for(NIGHT) is False
        assert saved(tmp_path)["decisions"][0]["fallback_used"] is False
    else:  # the fallback may already be charging: it stands
        assert decision is None and second.cloudy_for(NIGHT) is True


async def test_run_missed_after_the_charge_start_tries_once(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(Reply.raw("oops", 500))
    service, clock = service_at(
        make_config(ipma_server, tmp_path, fallback="charge"), lisbon(2026, 1, 5, 3, 0)
    )
    decision = await service.run_missed()
    assert decision is not None and decision.fallback_used and decision.cloudy
    assert ipma_server.hits() == 1 and clock.sleeps == []


# --- the 01:30 trigger across daylight-saving changes -------------------------------------------------------


def fire_times(trigger: Any, start: dt.datetime, end: dt.datetime) -> list[dt.datetime]:
    """What the scheduler would run: each next fire time computed from the previous one."""
    times: list[dt.datetime] = []
    previous, now = None, start
    while True:
        fire = trigger.get_next_fire_time(previous, now)
        if fire is None or fire >= end:
            return times
        times.append(fire)
        previous = now = fire


def test_spring_forward_runs_once_at_the_end_of_the_gap() -> None:
    # 2026-03-29 01:00 UTC: Lisbon jumps from 01:00 WET to 02:00 WEST, so 01:30 local does not exist.
    assert local_instant(dt.date(2026, 3, 29), dt.time(1, 30), LISBON) == utc(2026, 3, 29, 1, 0)
    fires = fire_times(DailyLocalTimeTrigger(dt.time(1, 30), LISBON), utc(2026, 3, 26), utc(2026, 4, 2))
    local = [f.astimezone(LISBON) for f in fires]
    assert [t.date() for t in local] == [dt.date(2026, 3, d) for d in range(26, 32)] + [dt.date(2026, 4, 1)]
    assert [f.astimezone(UTC) for f in fires] == [
        utc(2026, 3, 26, 1, 30),
        utc(2026, 3, 27, 1, 30),
        utc(2026, 3, 28, 1, 30),
        utc(2026, 3, 29, 1, 0),  # 02:00 WEST, the first instant after the gap; the charge starts then too
        utc(2026, 3, 30, 0, 30),
        utc(2026, 3, 31, 0, 30),
        utc(2026, 4, 1, 0, 30),
    ]


def test_fall_back_runs_once_at_the_first_0130() -> None:
    # 2026-10-25 01:00 UTC: Lisbon goes back from 02:00 WEST to 01:00 WET, so 01:30 local occurs twice.
    fires = fire_times(DailyLocalTimeTrigger(dt.time(1, 30), LISBON), utc(2026, 10, 22), utc(2026, 10, 29))
    assert [f.astimezone(UTC) for f in fires] == [
        utc(2026, 10, 22, 0, 30),
        utc(2026, 10, 23, 0, 30),
        utc(2026, 10, 24, 0, 30),
        utc(2026, 10, 25, 0, 30),  # 01:30 WEST; not again at 01:30 WET (01:30 UTC)
        utc(2026, 10, 26, 1, 30),
        utc(2026, 10, 27, 1, 30),
        utc(2026, 10, 28, 1, 30),
    ]
    assert all(f.astimezone(LISBON).time() == dt.time(1, 30) for f in fires)


def test_stock_crontrigger_gets_both_changes_wrong() -> None:
    """Why DailyLocalTimeTrigger exists. If this fails, APScheduler changed and the subclass may go."""
    cron = CronTrigger(hour=1, minute=30, timezone=LISBON)
    march = fire_times(cron, utc(2026, 3, 29), utc(2026, 3, 30))
    assert [f.astimezone(UTC) for f in march] == [utc(2026, 3, 29, 1, 30)]  # 02:30 WEST, after the start
    october = fire_times(cron, utc(2026, 10, 25), utc(2026, 10, 26))
    assert [f.astimezone(UTC) for f in october] == [utc(2026, 10, 25, 0, 30), utc(2026, 10, 25, 1, 30)]


def test_exactly_one_run_per_local_day_for_a_whole_year() -> None:
    fires = fire_times(DailyLocalTimeTrigger(dt.time(1, 30), LISBON), utc(2026, 1, 1), utc(2027, 1, 1))
    local = [f.astimezone(LISBON) for f in fires]
    assert [t.date() for t in local] == [dt.date(2026, 1, 1) + dt.timedelta(days=i) for i in range(365)]
    off = {t.date(): t.time() for t in local if t.time() != dt.time(1, 30)}
    assert off == {dt.date(2026, 3, 29): dt.time(2, 0)}


def test_trigger_after_a_restart_inside_or_around_the_changes() -> None:
    trigger = DailyLocalTimeTrigger(dt.time(1, 30), LISBON)

    def next_utc(previous: dt.datetime | None, now: dt.datetime) -> dt.datetime:
        # compared as UTC instants: Python's == is False between zones for a time in a repeated hour
        fire = trigger.get_next_fire_time(previous, now)
        assert fire is not None and fire.tzinfo is LISBON
        return fire.astimezone(UTC)

    # started in the repeated hour after the first 01:30 (run_missed covers that night): next is tomorrow
    assert next_utc(None, utc(2026, 10, 25, 1, 10)) == utc(2026, 10, 26, 1, 30)
    # started in the repeated hour before the first 01:30
    assert next_utc(None, utc(2026, 10, 25, 0, 10)) == utc(2026, 10, 25, 0, 30)
    # started just before the gap
    assert next_utc(None, utc(2026, 3, 29, 0, 50)) == utc(2026, 3, 29, 1, 0)
    # the loop stalled across the gap: the run is late (a misfire within the grace time), not lost
    assert next_utc(utc(2026, 3, 28, 1, 30), utc(2026, 3, 29, 1, 15)) == utc(2026, 3, 29, 1, 0)


def test_the_night_window_across_the_changes() -> None:
    nc = Config().setpoints.night_charge
    spring = night_window(dt.date(2026, 3, 29), nc, LISBON)
    assert (spring.decision, spring.start, spring.end) == (
        utc(2026, 3, 29, 1, 0),
        utc(2026, 3, 29, 1, 0),
        utc(2026, 3, 29, 7, 0),
    )
    autumn = night_window(dt.date(2026, 10, 25), nc, LISBON)
    assert (autumn.decision, autumn.start, autumn.end) == (
        utc(2026, 10, 25, 0, 30),
        utc(2026, 10, 25, 2, 0),
        utc(2026, 10, 25, 8, 0),
    )


# --- the scheduler ---------------------------------------------------------------------------------------------


async def test_the_job_decides_the_night_whose_decision_time_just_passed(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    service, clock = service_at(make_config(ipma_server, tmp_path, retries=0), utc(2026, 3, 29, 1, 0))
    await run_forecast_job(service)  # fired at the end of the spring gap
    assert service.latest is not None and service.latest.date == dt.date(2026, 3, 29)
    clock.t = utc(2026, 10, 25, 0, 30, 1)
    await run_forecast_job(service)
    assert service.latest.date == dt.date(2026, 10, 25)


async def test_start_forecast_schedule_configures_and_runs_the_job(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    config = make_config(ipma_server, tmp_path, retries=0)
    service, _ = service_at(config, lisbon(2026, 1, 5, 1, 30))
    scheduler = make_scheduler(config)
    try:
        job = start_forecast_schedule(scheduler, service, config)
        assert scheduler.running and job.id == FORECAST_JOB_ID
        assert isinstance(job.trigger, DailyLocalTimeTrigger) and job.trigger.timezone == LISBON
        assert job.misfire_grace_time == misfire_grace_s(config.setpoints.night_charge) == 6 * 3600 + 1800
        assert job.coalesce is True and job.max_instances == 1
        expected = job.trigger.get_next_fire_time(None, dt.datetime.now(UTC))
        assert job.next_run_time == expected and job.next_run_time.astimezone(LISBON).time() == dt.time(1, 30)

        # after a live edit: replaced, not doubled
        again = start_forecast_schedule(scheduler, service, config)
        assert [j.id for j in scheduler.get_jobs()] == [FORECAST_JOB_ID] and again.id == job.id

        # make it due now: the scheduler runs the coroutine on this loop and the decision appears
        scheduler.modify_job(FORECAST_JOB_ID, next_run_time=dt.datetime.now(LISBON))
        for _ in range(200):
            if service.cloudy_for(NIGHT) is not None:
                break
            await asyncio.sleep(0.01)
        assert service.cloudy_for(NIGHT) is True and ipma_server.hits() == 1
    finally:
        scheduler.shutdown(wait=False)
        await asyncio.sleep(0)


def forecast_from(first: dt.date) -> dict[str, Any]:
    """The cloudy fixture moved to start at `first` (its second day is type 4), issued that evening."""
    doc = fixture_json(CLOUDY)
    doc["dataUpdate"] = f"{first.isoformat()}T19:31:02"
    for i, day in enumerate(doc["data"]):
        day["forecastDate"] = (first + dt.timedelta(days=i)).isoformat()
    return doc


@pytest.mark.parametrize(
    ("night", "expected"),
    [
        (dt.date(2026, 3, 29), utc(2026, 3, 29, 1, 0)),  # 02:00 WEST, the end of the gap
        (dt.date(2026, 10, 25), utc(2026, 10, 25, 0, 30)),  # the first 01:30 (WEST), not the second
    ],
    ids=["spring-forward", "fall-back"],
)
async def test_a_running_asyncio_scheduler_decides_once_across_the_change(
    ipma_server: IpmaServer,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    night: dt.date,
    expected: dt.datetime,
) -> None:
    """The real AsyncIOScheduler and executor on this loop, their clock moved by hand through the night.

    APScheduler reads the time through `datetime.now` in two modules; only that is replaced.
    """
    ipma_server.daily(forecast_from(night - dt.timedelta(days=1)))
    config = make_config(ipma_server, tmp_path, retries=0)
    service, clock = service_at(config, utc(night.year, night.month, night.day) - dt.timedelta(hours=2))
    scheduler_clock = SimpleNamespace(now=lambda tz=None: clock.t.astimezone(tz))
    monkeypatch.setattr("apscheduler.schedulers.base.datetime", scheduler_clock)
    monkeypatch.setattr("apscheduler.executors.base.datetime", scheduler_clock)

    runs: list[dt.datetime] = []  # the clock when a run ended
    misfires: list[Any] = []
    scheduler = make_scheduler(config)
    scheduler.add_listener(lambda event: runs.append(clock.t), EVENT_JOB_EXECUTED)
    scheduler.add_listener(misfires.append, EVENT_JOB_MISSED | EVENT_JOB_ERROR)
    try:
        start_forecast_schedule(scheduler, service, config)
        await asyncio.sleep(0)
        # two hours before midnight to four hours after the change, a minute at a time
        while clock.t < utc(night.year, night.month, night.day, 5, 0):
            clock.t += dt.timedelta(minutes=1)
            scheduler.wakeup()
            await asyncio.sleep(0)
            for _ in range(500):  # a run fetches over real HTTP: let it end before moving the clock on
                if not scheduler.get_job(FORECAST_JOB_ID) or not _running(scheduler):
                    break
                await asyncio.sleep(0.01)
        job = scheduler.get_job(FORECAST_JOB_ID)
        assert job is not None
        assert job.next_run_time.astimezone(UTC) == local_instant(
            night + dt.timedelta(days=1), dt.time(1, 30), LISBON
        )
    finally:
        scheduler.shutdown(wait=False)
        await asyncio.sleep(0)
    assert misfires == []
    assert runs == [expected] and ipma_server.hits() == 1
    decision = service.decision_for(night)
    assert decision is not None and decision.cloudy is True and not decision.fallback_used
    assert decision.decided_at == expected


def _running(scheduler: AsyncIOScheduler) -> bool:
    executor: Any = scheduler._lookup_executor("default")
    return bool(executor._instances.get(FORECAST_JOB_ID))


def test_the_scheduler_type_is_the_asyncio_one(tmp_path: Path) -> None:
    assert isinstance(make_scheduler(Config()), AsyncIOScheduler)
