"""The stale-data rule: a forecast issued more than `forecast.max_age_h` before the night's decision time, or
with no readable `dataUpdate`, is treated as missing; over real HTTP on loopback, through the service, the
command and the configuration. And the IPMA stand-in that issues as IPMA does, twice a day."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import zoneinfo
from pathlib import Path
from typing import Any

import pytest
import structlog
from hypothesis import given, settings
from hypothesis import strategies as st

from config import ConfigError, load_config
from config.schema import Config
from controller.cli import main as vrfb_ems_main
from controller.daemon.forecast import DECISIONS_FILE, ForecastErrorKind, ForecastService, decide_now
from controller.daemon.forecast.freshness import issued_at, stale_error
from simulator.ipma_standin import latest_issue
from tests.ipma_server import IpmaServer, Reply, fixture_json

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
NIGHT = dt.date(2026, 1, 5)  # decision 2026-01-05 01:30 local (WET = UTC)
CLOUDY = "daily-2026-01-04-evening.json"  # issued 2026-01-04T19:31:02; 2026-01-05 is type 4
SEVEN_MONTHS_OLD = "2025-06-04T19:31:02"


def lisbon(*args: int) -> dt.datetime:
    return dt.datetime(*args, tzinfo=LISBON).astimezone(dt.UTC)


def issued(update: Any) -> dict[str, Any]:
    """The cloudy forecast of the night with another `dataUpdate` (deleted for None)."""
    doc = fixture_json(CLOUDY)
    if update is None:
        del doc["dataUpdate"]
    else:
        doc["dataUpdate"] = update
    return doc


def make_config(server: IpmaServer, data_dir: Path, **forecast: Any) -> Config:
    fc = {"base_url": server.base_url, "timeout_s": 2.0, "retries": 0, **forecast}
    return Config.model_validate({"forecast": fc, "daemon": {"data_dir": str(data_dir)}})


class FakeTime:
    def __init__(self, now: dt.datetime) -> None:
        self.t = now
        self.sleeps: list[float] = []

    def __call__(self) -> dt.datetime:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += dt.timedelta(seconds=seconds)


def forecast_cli(config: Path, date: str, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    assert vrfb_ems_main(["forecast", "--config", str(config), "--date", date]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    line: dict[str, Any] = json.loads(out)
    return line


# --- the fault campaign's answer ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fallback", "cloudy"), [("last-good", False), ("charge", True), ("no-charge", False)]
)
def test_a_forecast_seven_months_old_is_refused_and_the_fallback_decides(
    ipma_server: IpmaServer, tmp_path: Path, capsys: pytest.CaptureFixture[str], fallback: str, cloudy: bool
) -> None:
    # before: {"cloudy": true, "fallback_used": false, "reason": "IPMA idWeatherType 4 ... (forecast of
    # 2025-06-04T19:31:02) is in the cloudy set: charge"}
    ipma_server.daily(issued(SEVEN_MONTHS_OLD))
    cfg = tmp_path / "site.yaml"
    cfg.write_text(
        f"forecast:\n  base_url: {ipma_server.base_url}\n  fallback: {fallback}\n"
        f"daemon:\n  data_dir: {tmp_path / 'data'}\n",
        encoding="utf-8",
    )
    line = forecast_cli(cfg, "2026-01-05", capsys)
    assert list(line) == ["date", "id_weather_type", "cloudy", "fallback_used", "reason"]
    assert line["fallback_used"] is True and line["cloudy"] is cloudy and line["id_weather_type"] is None
    reason = line["reason"]
    assert reason.startswith("stale: the forecast of 2025-06-04T19:31:02 was issued 214.3 days before ")
    assert "2026-01-05T01:30+00:00, the night's decision time (forecast.max_age_h is 24 h)" in reason
    assert reason.endswith(f"fallback {fallback}" + (": no earlier forecast holds 2026-01-05, so no charge"
                                                     if fallback == "last-good" else ""))  # fmt: skip
    assert not (tmp_path / "data").exists()  # the command still writes nothing


async def test_the_daemon_logs_the_stale_answer_retries_and_never_keeps_it(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    ipma_server.daily(issued(SEVEN_MONTHS_OLD))
    clock = FakeTime(lisbon(2026, 1, 5, 1, 30))
    config = make_config(ipma_server, tmp_path, retries=2, fallback="no-charge")
    service = ForecastService(config, clock=clock, sleep=clock.sleep)
    with structlog.testing.capture_logs() as logs:
        decision = await service.run(NIGHT)
    assert ipma_server.hits() == 3 and clock.sleeps == [10.0, 20.0]  # retried like any failure
    assert (
        decision.fallback_used is True and decision.cloudy is False and decision.basis == "fallback-no-charge"
    )
    assert decision.reason.startswith("stale: ") and decision.reason.endswith("; fallback no-charge")
    stale = [e for e in logs if e["event"] == "forecast.stale"]
    assert len(stale) == 3 and stale[0]["log_level"] == "warning"
    assert {k: stale[0][k] for k in ("date", "data_update", "age_h", "max_age_h", "reference")} == {
        "date": "2026-01-05",
        "data_update": SEVEN_MONTHS_OLD,
        "age_h": 5143.0,
        "max_age_h": 24.0,
        "reference": "2026-01-05T01:30:00+00:00",
    }
    [done] = [e for e in logs if e["event"] == "forecast.decision"]
    assert done["fallback_used"] is True and done["reason"] == decision.reason
    saved = json.loads((tmp_path / DECISIONS_FILE).read_text(encoding="utf-8"))
    assert saved["recent_forecasts"] == [], "a stale answer must never serve the last-good fallback"


async def test_a_fresh_answer_on_a_retry_is_taken(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(issued(SEVEN_MONTHS_OLD), issued("2026-01-04T19:31:02"))  # a cache that caught up
    clock = FakeTime(lisbon(2026, 1, 5, 1, 30))
    service = ForecastService(make_config(ipma_server, tmp_path, retries=3), clock=clock, sleep=clock.sleep)
    decision = await service.run(NIGHT)
    assert ipma_server.hits() == 2 and decision.fallback_used is False and decision.cloudy is True


# --- where the limit lies --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("update", "fresh"),
    [
        ("2026-01-04T19:31:02", True),  # the previous evening's issue: the usual case at 01:30
        ("2026-01-04T10:31:02", True),  # the evening issue is missing: the previous morning's still counts
        ("2026-01-04T01:30:00", True),  # exactly 24 h before the decision time
        ("2026-01-04T01:29:59", False),  # a second more
        ("2026-01-03T19:31:02", False),  # two issues missing in a row: older than the previous day's
        ("2026-01-04T19:31:02Z", True),  # an explicit offset is honoured
        ("2026-01-04T01:30:00+01:00", False),  # 00:30 UTC: 25 h before
        ("2026-01-04 19:31:02", True),  # ISO 8601 with a space
        ("2026-01-05T09:00:00", True),  # issued after the decision time (a run late in the window)
    ],
)
async def test_the_limit_is_24_hours_before_the_nights_decision_time(
    ipma_server: IpmaServer, tmp_path: Path, update: str, fresh: bool
) -> None:
    ipma_server.daily(issued(update))
    # fetched at 07:00: a retry or a late run judges the answer as the 01:30 run would have
    clock = FakeTime(lisbon(2026, 1, 5, 7, 0))
    decision = await ForecastService(make_config(ipma_server, tmp_path), clock=clock).run(NIGHT)
    assert decision.fallback_used is not fresh, decision.reason
    assert decision.reason.startswith("stale: ") is not fresh


async def test_a_longer_limit_can_be_configured(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(issued("2026-01-03T19:31:02"))  # 30 h before the decision time
    for max_age_h, fresh in ((24, False), (36, True)):
        config = make_config(ipma_server, tmp_path, max_age_h=max_age_h)
        decision = await decide_now(config, NIGHT, clock=lambda: lisbon(2026, 1, 5, 1, 30))
        assert decision.fallback_used is not fresh


async def test_the_command_asked_before_the_decision_time_judges_the_age_now(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    # 14:00 on the 4th, for the coming night: the morning's issue is 3.5 h old now (it will be fetched
    # again at 01:30); an issue of the 2nd is 42 h old now
    config = make_config(ipma_server, tmp_path)
    ipma_server.daily(issued("2026-01-04T10:31:02"))
    fresh = await decide_now(config, NIGHT, clock=lambda: lisbon(2026, 1, 4, 14, 0))
    assert fresh.fallback_used is False and fresh.cloudy is True
    ipma_server.daily(issued("2026-01-02T19:31:02"))
    old = await decide_now(config, NIGHT, clock=lambda: lisbon(2026, 1, 4, 14, 0))
    assert old.fallback_used is True
    assert "was issued 42.5 h before 2026-01-04T14:00+00:00, it was fetched" in old.reason


async def test_summer_time_naive_updates_are_local(ipma_server: IpmaServer, tmp_path: Path) -> None:
    doc = issued("2026-07-01T01:40:00")  # WEST: 00:40 UTC, 23 h 50 min before 2026-07-02 01:30 WEST
    for day, date in zip(doc["data"], ("2026-07-01", "2026-07-02", "2026-07-03", "2026-07-04", "2026-07-05"),
                         strict=True):  # fmt: skip
        day["forecastDate"] = date
    ipma_server.daily(doc)
    config = make_config(ipma_server, tmp_path)
    decision = await decide_now(config, dt.date(2026, 7, 2), clock=lambda: lisbon(2026, 7, 2, 1, 30))
    assert decision.fallback_used is False  # read as UTC it would be 24 h 50 min old


# --- no readable dataUpdate -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("update", "says"),
    [
        (None, "stale: the forecast has no dataUpdate, so its age is unknown (forecast.max_age_h is 24 h)"),
        ("", "stale: the forecast has no dataUpdate, so its age is unknown"),
        (
            "yesterday evening",
            "stale: dataUpdate 'yesterday evening' is not an ISO 8601 time, so the forecast's",
        ),
        ("2026-13-45T19:31:02", "stale: dataUpdate '2026-13-45T19:31:02' is not an ISO 8601 time"),
        (1767555062, "stale: dataUpdate '1767555062' is not an ISO 8601 time"),  # seconds, not ISO
        ("0001-01-01T00:00:00+14:00", "stale: dataUpdate '0001-01-01T00:00:00+14:00' is not an ISO 8601"),
    ],
    ids=["missing", "empty", "words", "bad-date", "a-number", "out-of-range"],
)
async def test_a_missing_or_unreadable_update_is_refused_as_of_unknown_age(
    ipma_server: IpmaServer, tmp_path: Path, update: Any, says: str
) -> None:
    ipma_server.daily(issued(update))
    clock = FakeTime(lisbon(2026, 1, 5, 1, 30))
    with structlog.testing.capture_logs() as logs:
        decision = await ForecastService(
            make_config(ipma_server, tmp_path, fallback="charge"), clock=clock
        ).run(NIGHT)
    assert decision.fallback_used is True and decision.cloudy is True
    assert decision.reason.startswith(says) and decision.reason.endswith("; fallback charge")
    [stale] = [e for e in logs if e["event"] == "forecast.stale"]
    assert stale["age_h"] is None


@settings(max_examples=300, deadline=None)
@given(text=st.none() | st.text(max_size=40) | st.datetimes().map(dt.datetime.isoformat))
def test_the_rule_never_raises_whatever_the_update_says(text: str | None) -> None:
    error = stale_error(text, lisbon(2026, 1, 5, 1, 30), 24.0, LISBON)
    assert error is None or (error.kind is ForecastErrorKind.STALE and len(error.reason) < 300)
    if issued_at(text, LISBON) is None:
        assert error is not None and "age is unknown" in error.reason  # never taken as fresh


# --- the last-good fallback ---------------------------------------------------------------------------------


async def test_last_good_passes_over_a_kept_forecast_that_was_stale_when_fetched(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    """A decisions file written before the rule may hold a stale answer: last-good does not use it."""
    good = {
        "fetched_at": "2026-01-04T01:30:00+00:00",
        "forecast": fixture_json("daily-2026-01-03-evening.json"),
    }
    stale = {"fetched_at": "2026-01-04T21:00:00+00:00", "forecast": issued(SEVEN_MONTHS_OLD)}  # 01-05: type 4
    state = {"version": 1, "decisions": [], "recent_forecasts": [stale, good]}
    (tmp_path / DECISIONS_FILE).write_text(json.dumps(state), encoding="utf-8")
    ipma_server.daily(Reply.raw("down", 502))
    clock = FakeTime(lisbon(2026, 1, 5, 1, 30))
    decision = await ForecastService(make_config(ipma_server, tmp_path), clock=clock).run(NIGHT)
    assert decision.basis == "last-good" and decision.id_weather_type == 5  # from the good one, not the stale
    assert decision.data_update == "2026-01-03T19:31:02"
    via_command = await decide_now(make_config(ipma_server, tmp_path), NIGHT, clock=clock)
    assert via_command.data_update == "2026-01-03T19:31:02"


# --- the configuration ------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "-1", "121", "true", "a day", ".inf"])
def test_max_age_h_is_validated(tmp_path: Path, value: str) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text(f"forecast:\n  max_age_h: {value}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_config(cfg)
    assert "forecast.max_age_h" in str(caught.value)


def test_max_age_h_defaults_to_a_day() -> None:
    assert Config().forecast.max_age_h == 24.0


# --- the stand-in issues as IPMA does ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("now", "issue"),
    [
        (lisbon(2018, 1, 3, 1, 30), dt.datetime(2018, 1, 2, 19, 31, 2)),
        (lisbon(2018, 1, 3, 10, 31, 1), dt.datetime(2018, 1, 2, 19, 31, 2)),
        (lisbon(2018, 1, 3, 10, 31, 2), dt.datetime(2018, 1, 3, 10, 31, 2)),
        (lisbon(2018, 1, 3, 23, 59), dt.datetime(2018, 1, 3, 19, 31, 2)),
        (lisbon(2026, 7, 1, 1, 30), dt.datetime(2026, 6, 30, 19, 31, 2)),  # local wall time in summer too
    ],
)
def test_the_stand_in_knows_ipmas_latest_issue(now: dt.datetime, issue: dt.datetime) -> None:
    assert latest_issue(now.timestamp(), LISBON) == issue


def test_the_stand_in_serves_the_issue_of_its_clocks_time(ipma_server: IpmaServer, tmp_path: Path) -> None:
    weather = {dt.date(2018, 1, 1) + dt.timedelta(days=i): t for i, t in enumerate((3, 4, 14, 4, 5, 1, 2))}
    now = [lisbon(2018, 1, 3, 1, 30).timestamp()]
    ipma_server.daily_as_issued(weather, lambda: now[0], LISBON)
    config = make_config(ipma_server, tmp_path)
    for night, cloudy in (
        (dt.date(2018, 1, 3), True),
        (dt.date(2018, 1, 6), False),
        (dt.date(2018, 1, 7), False),
    ):
        now[0] = lisbon(night.year, night.month, night.day, 1, 30).timestamp()
        decision = asyncio.run(
            decide_now(config, night, clock=lambda: dt.datetime.fromtimestamp(now[0], dt.UTC))
        )
        assert decision.fallback_used is False and decision.cloudy is cloudy, decision.reason
        assert decision.reason.endswith(f"(forecast of {night - dt.timedelta(days=1)}T19:31:02) is "
                                        f"{'' if cloudy else 'not '}in the cloudy set: "
                                        f"{'charge' if cloudy else 'no charge'}")  # fmt: skip


def test_the_stand_ins_own_trouble_is_an_http_error(ipma_server: IpmaServer, tmp_path: Path) -> None:
    def broken_clock() -> float:
        raise ConnectionError("the plant is gone")

    ipma_server.daily_as_issued({dt.date(2018, 1, 3): 4}, broken_clock, LISBON)
    decision = asyncio.run(decide_now(make_config(ipma_server, tmp_path), dt.date(2018, 1, 3)))
    assert decision.fallback_used and decision.reason.startswith("http-status: HTTP 503")
    assert "the plant is gone" in decision.reason
