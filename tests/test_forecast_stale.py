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

from config.schema import Config
from controller.cli import main as vrfb_ems_main
from controller.daemon.forecast import decide_now
from simulator.ipma_standin import latest_issue
from tests.ipma_server import IpmaServer, fixture_json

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
