"""The IPMA client and the night-charge decision, over real HTTP on loopback; `vrfb-ems forecast`."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import subprocess
import sys
import zoneinfo
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from config.schema import Config, Setpoints
from controller.cli import main as vrfb_ems_main
from controller.daemon.forecast import (
    DECISIONS_FILE,
    NO_INFORMATION,
    FallbackState,
    ForecastError,
    ForecastErrorKind,
    ForecastService,
    GoodForecast,
    IpmaDaily,
    coming_night_date,
    decide_night,
    decide_now,
    fetch_daily,
    forecast_date_for,
    parse_daily,
)
from tests.ipma_server import EVORA, IpmaServer, Reply, daily_path, fixture_bytes, fixture_json
from tests.ports import refused_port

LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
NIGHT = dt.date(2026, 1, 5)  # the night being prepared: decision 2026-01-05 01:30 local
CLOUDY = "daily-2026-01-04-evening.json"
CLEAR = "daily-2026-01-04-evening-clear.json"
SP = Setpoints()


def lisbon(*args: int) -> dt.datetime:
    return dt.datetime(*args, tzinfo=LISBON).astimezone(dt.UTC)


def daily(name: str) -> IpmaDaily:
    return IpmaDaily.model_validate(fixture_json(name))


def make_config(server: IpmaServer | None, data_dir: Path, **forecast: Any) -> Config:
    fc = {"base_url": server.base_url if server else "http://127.0.0.1:9/open-data", "timeout_s": 0.5}
    return Config.model_validate({"forecast": {**fc, **forecast}, "daemon": {"data_dir": str(data_dir)}})


# --- fetch_daily ----------------------------------------------------------------------------------------


def test_fetch_daily_gets_and_validates_the_forecast(ipma_server: IpmaServer) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    forecast = asyncio.run(fetch_daily(ipma_server.base_url, EVORA, 1.0))
    assert ipma_server.requests == [daily_path(EVORA)]
    assert forecast.global_id_local == EVORA
    assert forecast.data_update == "2026-01-04T19:31:02"
    assert [d.forecast_date for d in forecast.data] == [dt.date(2026, 1, d) for d in range(4, 9)]
    day = forecast.day(NIGHT)
    assert day is not None and day.id_weather_type == 4 and day.precipita_prob == "20.0"
    assert forecast.data[3].class_prec_int == 1


def test_fetch_daily_tolerates_extra_and_missing_optional_fields(ipma_server: IpmaServer) -> None:
    doc = fixture_json(CLOUDY)
    doc["newTopLevelField"] = {"x": 1}
    doc["data"][1]["uvIndex"] = "3.0"
    del doc["data"][1]["tMin"]
    doc["data"][1]["tMax"] = 12.8  # a number where IPMA sends a string
    ipma_server.daily(doc)
    forecast = asyncio.run(fetch_daily(ipma_server.base_url + "/", EVORA, 1.0))  # a trailing slash is fine
    day = forecast.day(NIGHT)
    assert day is not None and day.t_min is None and day.t_max == "12.8"
    raw = forecast.raw()
    assert raw["newTopLevelField"] == {"x": 1} and raw["data"][1]["uvIndex"] == "3.0"
    assert IpmaDaily.model_validate(raw) == forecast  # what is persisted reads back the same


@pytest.mark.parametrize(
    ("reply", "kind", "fragment"),
    [
        (Reply.json(fixture_json(CLOUDY), delay_s=0.6), ForecastErrorKind.TIMEOUT, "within 0.15 s"),
        (Reply.raw("Internal Server Error", 500), ForecastErrorKind.HTTP_STATUS, "HTTP 500"),
        (Reply.raw("", 503), ForecastErrorKind.HTTP_STATUS, "HTTP 503"),
        (Reply.raw(fixture_bytes("maintenance.html")), ForecastErrorKind.NOT_JSON, "(text/html)"),
        (Reply(body=fixture_bytes("daily-truncated.json")), ForecastErrorKind.NOT_JSON, "not JSON"),
        (Reply(body=b""), ForecastErrorKind.NOT_JSON, "not JSON"),
        (Reply.json(fixture_json("daily-schema-mismatch.json")), ForecastErrorKind.SCHEMA, "forecastDate"),
        (Reply.json([fixture_json(CLOUDY)]), ForecastErrorKind.SCHEMA, "top level is list"),
        # dataUpdate is not among them: a missing one is the stale rule's business (test_forecast_stale.py)
        (Reply.json({"owner": "IPMA"}), ForecastErrorKind.SCHEMA, "[and 2 more]"),
        (Reply.json({**fixture_json(CLOUDY), "globalIdLocal": 1010500}), ForecastErrorKind.SCHEMA, "1010500"),
        (Reply.json(fixture_json("daily-empty.json")), ForecastErrorKind.EMPTY, "no days"),
    ],
    ids=[
        "timeout",
        "http-500",
        "http-503",
        "html",
        "truncated",
        "empty-body",
        "schema",
        "list",
        "missing",
        "wrong-location",
        "empty-data",
    ],
)
def test_fetch_daily_translates_failures(
    ipma_server: IpmaServer, reply: Reply, kind: ForecastErrorKind, fragment: str
) -> None:
    ipma_server.daily(reply)
    # a short deadline only where the timeout is the point: any other answer must not race it on a
    # loaded machine
    timeout_s = 0.15 if kind is ForecastErrorKind.TIMEOUT else 10.0
    with pytest.raises(ForecastError) as caught:
        asyncio.run(fetch_daily(ipma_server.base_url, EVORA, timeout_s))
    assert caught.value.kind is kind
    assert fragment in caught.value.reason
    assert caught.value.reason.startswith(f"{kind.value}: ")


def test_fetch_daily_unknown_location_is_an_http_error(ipma_server: IpmaServer) -> None:
    with pytest.raises(ForecastError) as caught:
        asyncio.run(fetch_daily(ipma_server.base_url, 9999999, 1.0))
    assert caught.value.kind is ForecastErrorKind.HTTP_STATUS and "HTTP 404" in caught.value.reason


def test_fetch_daily_network_tls_and_url_errors(ipma_server: IpmaServer) -> None:
    with refused_port() as port, pytest.raises(ForecastError) as caught:
        asyncio.run(fetch_daily(f"http://127.0.0.1:{port}/open-data", EVORA, 0.5))
    assert caught.value.kind is ForecastErrorKind.NETWORK
    assert isinstance(caught.value.__cause__, Exception)  # raised from the original

    ipma_server.daily(fixture_json(CLOUDY))
    with pytest.raises(ForecastError) as caught:  # TLS spoken to a plain-HTTP server
        asyncio.run(fetch_daily(ipma_server.base_url.replace("http://", "https://"), EVORA, 0.5))
    assert caught.value.kind is ForecastErrorKind.TLS

    for url in ("ftp://127.0.0.1/open-data", "no scheme at all"):
        with pytest.raises(ForecastError) as caught:
            asyncio.run(fetch_daily(url, EVORA, 0.5))
        assert caught.value.kind is ForecastErrorKind.BAD_URL


# --- decide (pure) --------------------------------------------------------------------------------------

NO_CHARGE = FallbackState("no-charge")


def test_decide_takes_the_entry_of_the_night_never_the_first() -> None:
    cloudy = decide_night(daily(CLOUDY), NIGHT, SP, NO_CHARGE)  # first entry (2026-01-04) is type 1, clear
    assert (cloudy.id_weather_type, cloudy.cloudy, cloudy.fallback_used) == (4, True, False)
    assert cloudy.date == cloudy.forecast_date == NIGHT
    assert cloudy.data_update == "2026-01-04T19:31:02"
    assert "idWeatherType 4 for 2026-01-05" in cloudy.reason and cloudy.reason.endswith(": charge")

    clear = decide_night(daily(CLEAR), NIGHT, SP, NO_CHARGE)  # first entry is type 4, cloudy
    assert (clear.id_weather_type, clear.cloudy, clear.fallback_used) == (1, False, False)
    assert clear.reason.endswith("not in the cloudy set: no charge")


def test_decide_uses_the_cloudy_set_of_the_setpoints() -> None:
    sp = Setpoints(cloudy_weather_types=frozenset({1}))
    assert decide_night(daily(CLEAR), NIGHT, sp, NO_CHARGE).cloudy is True
    assert decide_night(daily(CLOUDY), NIGHT, sp, NO_CHARGE).cloudy is False


@pytest.mark.parametrize("no_info", [-99, 0])
@pytest.mark.parametrize(("policy", "cloudy"), [("charge", True), ("no-charge", False), ("last-good", False)])
def test_decide_no_information_types_fall_back(no_info: int, policy: Any, cloudy: bool) -> None:
    doc = fixture_json("daily-2026-01-04-evening-no-information.json")
    doc["data"][1]["idWeatherType"] = no_info
    decision = decide_night(IpmaDaily.model_validate(doc), NIGHT, SP, FallbackState(policy))
    assert decision.fallback_used is True and decision.cloudy is cloudy
    assert decision.id_weather_type == no_info  # what IPMA said, for the record
    assert f"idWeatherType {no_info} for 2026-01-05 means no information" in decision.reason
    assert f"fallback {policy}" in decision.reason


def test_decide_missing_date_and_errors_fall_back() -> None:
    missing = decide_night(
        daily("daily-2026-01-04-evening-missing-today.json"), NIGHT, SP, FallbackState("charge")
    )
    assert missing.fallback_used and missing.cloudy and missing.id_weather_type is None
    assert "no entry for 2026-01-05" in missing.reason and "covers 2026-01-06..2026-01-09" in missing.reason

    error = ForecastError(ForecastErrorKind.HTTP_STATUS, "HTTP 500 Internal Server Error from x")
    failed = decide_night(error, NIGHT, SP, NO_CHARGE)
    assert failed.fallback_used and not failed.cloudy and failed.id_weather_type is None
    assert failed.reason == "http-status: HTTP 500 Internal Server Error from x; fallback no-charge"


def test_decide_last_good_takes_the_newest_earlier_forecast_holding_the_date() -> None:
    error = ForecastError(ForecastErrorKind.TIMEOUT, "no answer")
    older = GoodForecast(lisbon(2026, 1, 4, 1, 30), daily("daily-2026-01-03-evening.json"))  # 01-05: type 5
    useless = GoodForecast(  # newer, but -99 for the night: skipped
        lisbon(2026, 1, 4, 21, 0), daily("daily-2026-01-04-evening-no-information.json")
    )
    decision = decide_night(error, NIGHT, SP, FallbackState("last-good", (useless, older)))
    assert (decision.id_weather_type, decision.cloudy, decision.fallback_used) == (5, True, True)
    assert decision.data_update == "2026-01-03T19:31:02" and decision.fetched_at == older.fetched_at
    assert decision.reason.startswith(
        "timeout: no answer; fallback last-good: idWeatherType 5 for 2026-01-05"
    )

    clear_before = GoodForecast(lisbon(2026, 1, 4, 1, 30), daily(CLEAR))
    assert decide_night(error, NIGHT, SP, FallbackState("last-good", (clear_before,))).cloudy is False

    none = decide_night(error, NIGHT, SP, FallbackState("last-good", (useless,)))
    assert (none.cloudy, none.fallback_used, none.id_weather_type) == (False, True, None)
    assert none.reason.endswith("fallback last-good: no earlier forecast holds 2026-01-05, so no charge")


def test_a_night_decided_before_midnight_prepares_for_the_next_date() -> None:
    sp = Setpoints.model_validate(
        {"night_charge": {"decision_time": "23:00", "start_time": "23:30", "end_time": "06:00"}}
    )
    night = dt.date(2026, 1, 4)
    assert forecast_date_for(night, sp.night_charge) == NIGHT
    decision = decide_night(daily(CLOUDY), night, sp, NO_CHARGE)
    assert (decision.date, decision.forecast_date, decision.id_weather_type) == (night, NIGHT, 4)


def test_the_coming_night_is_today_until_the_end_time_then_tomorrow() -> None:
    nc = SP.night_charge
    cases = [
        (lisbon(2026, 1, 4, 23, 0), NIGHT),
        (lisbon(2026, 1, 5, 0, 30), NIGHT),
        (lisbon(2026, 1, 5, 3, 0), NIGHT),
        (lisbon(2026, 1, 5, 7, 59), NIGHT),
        (lisbon(2026, 1, 5, 8, 0), dt.date(2026, 1, 6)),
        (lisbon(2026, 7, 1, 7, 59), dt.date(2026, 7, 1)),  # summer time: 06:59 UTC
        (lisbon(2026, 7, 1, 8, 0), dt.date(2026, 7, 2)),
    ]
    for now, night in cases:
        assert coming_night_date(now, nc, LISBON) == night, now


# --- `vrfb-ems forecast` --------------------------------------------------------------------------------


def test_forecast_command_prints_the_decision(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    result = asyncio.run(decide_now(make_config(ipma_server, tmp_path), NIGHT)).summary()
    assert list(result) == ["date", "id_weather_type", "cloudy", "fallback_used", "reason"]
    assert result["date"] == "2026-01-05" and result["id_weather_type"] == 4
    assert result["cloudy"] is True and result["fallback_used"] is False
    assert "idWeatherType 4" in result["reason"]
    assert not any(tmp_path.iterdir())  # the command writes nothing


def test_forecast_command_default_date(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json(CLEAR))
    config = make_config(ipma_server, tmp_path)
    result = asyncio.run(decide_now(config, clock=lambda: lisbon(2026, 1, 4, 21, 0))).summary()
    assert result["date"] == "2026-01-05" and result["cloudy"] is False and not result["fallback_used"]


@pytest.mark.parametrize(
    ("reply", "kind"),
    [
        (Reply.raw("oops", 500), "http-status"),
        (Reply.raw(fixture_bytes("maintenance.html")), "not-json"),
        (Reply.json(fixture_json(CLOUDY), delay_s=0.5), "timeout"),
        (Reply.json(fixture_json("daily-empty.json")), "empty"),
    ],
    ids=["http-500", "html", "timeout", "empty"],
)
def test_forecast_command_never_raises_for_network_or_data_problems(
    ipma_server: IpmaServer, tmp_path: Path, reply: Reply, kind: str
) -> None:
    ipma_server.daily(reply)
    timeout_s = 0.1 if kind == "timeout" else 10.0  # as above: only the timeout case races its deadline
    config = make_config(ipma_server, tmp_path, timeout_s=timeout_s, fallback="charge")
    result = asyncio.run(decide_now(config, NIGHT)).summary()
    assert result["fallback_used"] is True and result["cloudy"] is True
    assert result["reason"].startswith(f"{kind}: ") and result["reason"].endswith("fallback charge")


async def test_forecast_command_reads_the_daemons_last_good_forecast(
    ipma_server: IpmaServer, tmp_path: Path
) -> None:
    config = make_config(ipma_server, tmp_path, retries=0)
    ipma_server.daily(fixture_json("daily-2026-01-03-evening.json"))
    service = ForecastService(config, clock=lambda: lisbon(2026, 1, 4, 1, 30))
    await service.run(dt.date(2026, 1, 4))
    saved = (tmp_path / DECISIONS_FILE).read_bytes()

    ipma_server.daily(Reply.raw("down", 502))
    result = (await decide_now(config, NIGHT)).summary()
    assert result["fallback_used"] is True and result["cloudy"] is True and result["id_weather_type"] == 5
    assert "fallback last-good" in result["reason"]
    assert (tmp_path / DECISIONS_FILE).read_bytes() == saved  # read, never written


def _write_config(path: Path, text: str) -> str:
    path.write_text(text, encoding="utf-8")
    return str(path)


def run_forecast_cli(config: str, base_url: str | None, date: str | None) -> int:
    """`vrfb-ems forecast --config CONFIG [--ipma-base-url URL] [--date DATE]`, in this process."""
    argv = ["forecast", "--config", config]
    argv += ["--ipma-base-url", base_url] if base_url is not None else []
    argv += ["--date", date] if date is not None else []
    return vrfb_ems_main(argv)


def test_run_forecast_cli_prints_one_json_line(
    ipma_server: IpmaServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    cfg = _write_config(
        tmp_path / "site.yaml",
        f"forecast:\n  base_url: {ipma_server.base_url}\n  timeout_s: 0.5\n"
        f"daemon:\n  data_dir: {tmp_path / 'data'}\n",
    )
    assert run_forecast_cli(cfg, None, "2026-01-05") == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert json.loads(out) == {
        "date": "2026-01-05",
        "id_weather_type": 4,
        "cloudy": True,
        "fallback_used": False,
        "reason": json.loads(out)["reason"],
    }

    ipma_server.daily(Reply.raw("oops", 500))
    assert run_forecast_cli(cfg, None, "2026-01-05") == 0
    line = json.loads(capsys.readouterr().out)
    assert line["fallback_used"] is True and line["cloudy"] is False  # the default fallback: last-good
    assert "no earlier forecast" in line["reason"]


def test_run_forecast_cli_fails_only_on_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _write_config(tmp_path / "bad.yaml", "forecast:\n  timeout_s: -1\n")
    assert run_forecast_cli(bad, None, None) == 2
    assert "forecast.timeout_s" in capsys.readouterr().err

    good = _write_config(tmp_path / "good.yaml", f"daemon:\n  data_dir: {tmp_path}\n")
    assert run_forecast_cli(good, None, "05/01/2026") == 2
    assert "YYYY-MM-DD" in capsys.readouterr().err
    assert run_forecast_cli(good, "api.ipma.pt/open-data", "2026-01-05") == 2
    assert "--ipma-base-url" in capsys.readouterr().err

    # an unreachable service is not a configuration error
    with refused_port() as port:
        assert run_forecast_cli(good, f"http://127.0.0.1:{port}/open-data", "2026-01-05") == 0
    line = json.loads(capsys.readouterr().out)
    assert line["fallback_used"] is True and line["reason"].startswith("network: ")


def _vrfb_ems(*args: str) -> subprocess.CompletedProcess[str]:
    """`vrfb-ems ARGS` in a child process, as an operator runs it."""
    return subprocess.run(
        [sys.executable, "-m", "controller.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
        check=False,
    )


def test_vrfb_ems_forecast_in_a_child_process(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(fixture_json(CLOUDY))
    cfg = _write_config(tmp_path / "site.yaml", f"daemon:\n  data_dir: {tmp_path / 'data'}\n")
    done = _vrfb_ems(
        "forecast", "--config", cfg, "--ipma-base-url", ipma_server.base_url, "--date", "2026-01-05"
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 1
    line = json.loads(lines[0])
    assert list(line) == ["date", "id_weather_type", "cloudy", "fallback_used", "reason"]
    assert (line["date"], line["id_weather_type"], line["cloudy"], line["fallback_used"]) == (
        "2026-01-05",
        4,
        True,
        False,
    )
    assert ipma_server.requests == [daily_path(EVORA)]
    assert not (tmp_path / "data").exists()  # the command writes nothing

    ipma_server.daily(Reply.raw("Internal Server Error", 500))
    failed = _vrfb_ems(
        "forecast", "--config", cfg, "--ipma-base-url", ipma_server.base_url, "--date", "2026-01-05"
    )
    assert failed.returncode == 0, failed.stderr
    line = json.loads(failed.stdout)
    assert line["fallback_used"] is True and line["cloudy"] is False and line["id_weather_type"] is None
    assert line["reason"].startswith("http-status: HTTP 500")

    bad = _write_config(tmp_path / "bad.yaml", "forecast:\n  location_id: Evora\n")
    refused = _vrfb_ems("forecast", "--config", bad)
    assert refused.returncode == 2 and refused.stdout == ""
    assert "forecast.location_id" in refused.stderr


# --- the shared IPMA samples ------------------------------------------------------------------------------


def test_the_shared_sample_response_validates_and_decides(ipma_server: IpmaServer) -> None:
    ipma_server.daily(Reply(body=fixture_bytes("daily-1070500-example.json")))
    forecast = asyncio.run(fetch_daily(ipma_server.base_url, EVORA, 1.0))
    assert forecast.data_update == "2018-01-01T19:31:02" and len(forecast.data) == 5
    by_night = {
        night: decide_night(forecast, night, SP, NO_CHARGE)
        for night in (dt.date(2018, 1, 2), dt.date(2018, 1, 5), dt.date(2018, 1, 6))
    }
    cloudy, heavy_rain, sentinel = by_night.values()
    assert (cloudy.id_weather_type, cloudy.cloudy, cloudy.fallback_used) == (4, True, False)
    # 11 (heavy rain) is one of Table 3's italic types, outside the default (bold) set
    assert (heavy_rain.id_weather_type, heavy_rain.cloudy) == (11, False)
    # a "-99.0" precipitation probability is IPMA's no-data sentinel in another field: the type still counts
    assert forecast.data[4].precipita_prob == "-99.0"
    assert (sentinel.id_weather_type, sentinel.cloudy, sentinel.fallback_used) == (3, False, False)


def test_the_cloudy_set_and_the_no_information_types_match_ipmas_list() -> None:
    names = {
        e["idWeatherType"]: e["descWeatherTypeEN"].strip()
        for e in fixture_json("weather-type-classe.json")["data"]
    }
    assert names[-99] == "--" and names[0] == "No information"
    assert {k for k in names if k <= 0} == NO_INFORMATION
    assert SP.cloudy_weather_types <= names.keys()
    assert {names[k] for k in SP.cloudy_weather_types} == {
        "Cloudy",
        "Cloudy (High cloud)",
        "Intermittent heavy rain",
        "Mist",
        "Fog",
        "Snow",
    }


# --- every wait has a deadline ----------------------------------------------------------------------------


@pytest.mark.parametrize("headers", [False, True], ids=["body", "headers"])
def test_vrfb_ems_forecast_returns_within_its_deadline_from_a_server_that_trickles(
    ipma_server: IpmaServer, tmp_path: Path, headers: bool
) -> None:
    # 2 bytes/s: the 2 kB forecast would take about 20 minutes; each read gets bytes well within its timeout
    ipma_server.daily(Reply.trickle(fixture_json(CLOUDY), 2.0, headers=headers))
    cfg = _write_config(
        tmp_path / "site.yaml",
        f"forecast:\n  timeout_s: 1.0\n  fallback: charge\ndaemon:\n  data_dir: {tmp_path / 'data'}\n",
    )
    # the limit: the 1 s deadline plus the start of a Python process on a loaded machine
    done = subprocess.run(
        [sys.executable, "-m", "controller.cli", "forecast", "--config", cfg,
         "--ipma-base-url", ipma_server.base_url, "--date", "2026-01-05"],
        capture_output=True, text=True, timeout=40, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    line = json.loads(done.stdout)
    assert line["fallback_used"] is True and line["cloudy"] is True
    assert line["reason"].startswith("timeout: ") and "within 1 s" in line["reason"]


# --- the parser raises only its own error, whatever the JSON ---------------------------------------------

_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=30,
)
_KEYS = ["owner", "country", "data", "globalIdLocal", "dataUpdate"]
_DAY_KEYS = ["forecastDate", "idWeatherType", "precipitaProb", "tMin", "tMax", "classWindSpeed", "latitude"]


@st.composite
def _ipma_like(draw: st.DrawFn) -> Any:
    """The real forecast with some of its fields (top level and per day) replaced by arbitrary JSON."""
    doc = fixture_json(CLOUDY)
    for key in draw(st.lists(st.sampled_from(_KEYS), max_size=2)):
        doc[key] = draw(_JSON)
    if isinstance(doc.get("data"), list) and doc["data"] and isinstance(doc["data"][0], dict):
        day = doc["data"][0]
        for key in draw(st.lists(st.sampled_from(_DAY_KEYS), min_size=1, max_size=3)):
            day[key] = draw(
                _JSON | st.sampled_from(["2026-13-45", "0000-01-01", "9999-12-31", "-99", "1e400"])
            )
    return doc


@settings(max_examples=300, deadline=None)
@given(doc=_JSON | _ipma_like())
def test_parse_daily_raises_only_forecast_error_for_any_json(doc: Any) -> None:
    body = json.dumps(doc).encode()
    try:
        daily = parse_daily(200, "OK", "application/json", body, "http://ipma.test/x.json", EVORA)
    except ForecastError as exc:
        assert len(exc.reason) < 300 and "\n" not in exc.reason
    else:
        assert daily.global_id_local == EVORA


@pytest.mark.parametrize(
    "body",
    [
        b"[" * 100_000 + b"]" * 100_000,
        b'{"a":' * 50_000 + b"1" + b"}" * 50_000,
        b"9" * 10_000,
        b'"' + b"x" * 500_000 + b'"',
        bytes(range(256)),
    ],
    ids=["deep-lists", "deep-objects", "huge-number", "huge-string", "binary"],
)
def test_parse_daily_refuses_hostile_bodies_in_one_bounded_line(body: bytes) -> None:
    with pytest.raises(ForecastError) as caught:
        parse_daily(200, "OK", "application/json", body, "http://ipma.test/x.json", EVORA)
    assert len(caught.value.reason) < 300
