"""Live configuration: every subscriber hears of an edit, a failing one does not stop the others, and the
01:30 job follows an edit of the decision time."""

from __future__ import annotations

import asyncio
import datetime as dt
from pathlib import Path

import structlog

from config import Config
from controller.daemon.forecast import ForecastService
from controller.daemon.forecast.schedule import (
    FORECAST_JOB_ID,
    make_scheduler,
    reschedule_on_edit,
    start_forecast_schedule,
)
from controller.daemon.live_config import LiveConfig


def with_night(config: Config, **night: object) -> Config:
    sp = config.setpoints
    edited = sp.night_charge.model_copy(update=night)
    return config.model_copy(update={"setpoints": sp.model_copy(update={"night_charge": edited})})


def test_every_subscriber_hears_an_edit_in_order_and_a_failing_one_stops_no_other() -> None:
    old = Config()
    new = with_night(old, power_w=800.0)
    live = LiveConfig(old)
    heard: list[tuple[str, float, float]] = []

    def broken(before: Config, after: Config) -> None:
        raise RuntimeError("a gauge that cannot be set")

    live.subscribe("loop", lambda a, b: heard.append(("loop", a.setpoints.night_charge.power_w,
                                                      b.setpoints.night_charge.power_w)))  # fmt: skip
    live.subscribe("metrics", broken)
    live.subscribe(
        "telemetry", lambda a, b: heard.append(("telemetry", 0.0, b.setpoints.night_charge.power_w))
    )
    with structlog.testing.capture_logs() as logs:
        failed = live.publish(new)
    assert failed == ("metrics",)
    assert heard == [("loop", 2700.0, 800.0), ("telemetry", 0.0, 800.0)]
    assert live.current is new
    assert [(e["event"], e["subscriber"]) for e in logs] == [("config.subscriber_failed", "metrics")]
    assert live.subscribers == ("loop", "metrics", "telemetry")


async def test_the_daily_job_follows_an_edit_of_the_decision_time(tmp_path: Path) -> None:
    base = Config()
    config = base.model_copy(update={"daemon": base.daemon.model_copy(update={"data_dir": str(tmp_path)})})
    tz = config.site.tz
    service = ForecastService(config, data_dir=tmp_path)
    scheduler = make_scheduler(config)
    live = LiveConfig(config)
    live.subscribe("forecast", lambda old, new: service.update_setpoints(new.setpoints))
    try:
        start_forecast_schedule(scheduler, service, config)
        live.subscribe("scheduler", reschedule_on_edit(scheduler, service))
        await asyncio.sleep(0)

        def next_run() -> dt.datetime:
            job = scheduler.get_job(FORECAST_JOB_ID)
            assert job is not None
            when: dt.datetime = job.next_run_time
            return when.astimezone(tz)

        assert next_run().time() == dt.time(1, 30)
        assert live.publish(with_night(config, power_w=900.0)) == ()  # not a time: the job stays
        assert next_run().time() == dt.time(1, 30)

        edited = with_night(config, decision_time=dt.time(0, 45))
        assert live.publish(edited) == ()
        now = dt.datetime.now(tz)
        assert next_run().time() == dt.time(0, 45)
        assert now < next_run() <= now + dt.timedelta(hours=25)
        assert len(scheduler.get_jobs()) == 1  # replaced, not added
    finally:
        scheduler.shutdown(wait=False)
        await asyncio.sleep(0)
