"""The day-ahead forecast that arms night charging: the IPMA client, the decision and the 01:30 job.

One concern a module:

- `errors`: `ForecastError` and its kinds (timeout, TLS, network, HTTP status, non-JSON body, schema,
  empty data), messages bounded to one line;
- `ipma`: the daily city forecast's data and the validation of an answer (`parse_daily`, pure);
- `client`: `fetch_daily` (async): one GET under one total deadline (connection, headers and body,
  however slowly they come), cancelled at once on shutdown;
- `nights`: the instants of a night in the site's local time, across daylight-saving changes (pure);
- `decision`: `decide_night` (pure): the decision for one night from a forecast or an error, the setpoints and
  the fallback policy; it takes the entry whose ``forecastDate`` is the local date prepared for, never
  "the first entry"; ``idWeatherType`` -99 and 0 mean "no information";
- `freshness`: the stale-data rule (pure): a forecast issued more than ``forecast.max_age_h`` before the
  night's decision time, or with no readable issue time, is a ``stale`` error, so the fallback decides;
- `store`: the decisions file, written atomically, so a daemon restarted during the night resumes an
  armed charge;
- `service`: `ForecastService` (async): retries with exponential backoff until the charge start,
  refuses stale answers, decides, logs one event, persists; answers the control loop's ``cloudy_for(date)``;
- `schedule`: the daily job at the decision time, on a trigger that is right across both daylight-saving
  changes (APScheduler's own cron trigger fires twice or late);
- `clockcheck`: `ClockCheck`, beside the job: a step of the wall clock is caught and a due decision run
  at once (APScheduler sleeps its waits on the monotonic clock); job and check decide a night once;
- `driven`: `CycleScheduler`, the timer under a simulated clock (HIL, demo): the same trigger and job,
  run from the control loop's cycle start on the daemon's time.
- `openmeteo`, `pv`: the PV forecast's network provider ``open-meteo`` (the request and the validation
  of an answer, pure; the forecaster, async) and its fallback to ``ipma-class``, and `make_forecaster`
  (docs/forecast.md, section 8); the night charge does not use them.

Dates. A *night* is named by the local date of its decision time (`controller.timeutil.night_date`), and
the service keys its decisions by that date: ``cloudy_for(night_date(t_local_s, decision_s))`` is what the
control loop passes to the core. The forecast entry used is the local date of the night's ``end_time``:
the day the charge prepares for. With the default times (decision 01:30, start 02:00, end 08:00) both
are the same date.

What the daemon does (all inside its running event loop)::

    service = ForecastService(config, data_dir, on_decision=metrics_callback)  # reads persisted decisions
    await service.run_missed(now)                       # at start-up: a 01:30 run missed while down
    scheduler = make_scheduler(config)
    start_forecast_schedule(scheduler, service, config)  # the daily job at the decision time
    asyncio.create_task(ClockCheck(service, scheduler).run())  # every 30 s: catches a clock step
    ControlLoop(config, ..., forecast=service)           # the loop calls service.cloudy_for(date)
    # live edits (controller.daemon.live_config): the service and the job subscribe
    live.subscribe("forecast", lambda old, new: service.update_setpoints(new.setpoints))
    live.subscribe("scheduler", reschedule_on_edit(scheduler, service))
"""

from controller.daemon.forecast.client import fetch_daily
from controller.daemon.forecast.decision import FallbackState, ForecastDecision, GoodForecast, decide_night
from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind
from controller.daemon.forecast.ipma import NO_INFORMATION, IpmaDaily, IpmaDay, parse_daily
from controller.daemon.forecast.nights import NightWindow, coming_night_date, forecast_date_for, night_window
from controller.daemon.forecast.service import ForecastService, decide_now
from controller.daemon.forecast.store import DECISIONS_FILE, KEEP_DECISIONS, KEEP_FORECASTS

__all__ = [
    "DECISIONS_FILE",
    "KEEP_DECISIONS",
    "KEEP_FORECASTS",
    "NO_INFORMATION",
    "FallbackState",
    "ForecastDecision",
    "ForecastError",
    "ForecastErrorKind",
    "ForecastService",
    "GoodForecast",
    "IpmaDaily",
    "IpmaDay",
    "NightWindow",
    "coming_night_date",
    "decide_night",
    "decide_now",
    "fetch_daily",
    "forecast_date_for",
    "night_window",
    "parse_daily",
]
