"""The ``open-meteo`` PV forecast over real HTTP on loopback (a stand-in server answering the recorded
shape of tests/fixtures/open-meteo), its hostile answers, and the fallback to ``ipma-class``."""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from config.schema import Config, OpenMeteo, Site
from controller.daemon.forecast import ForecastError, ForecastErrorKind
from controller.daemon.forecast.openmeteo import FORECAST_PATH, forecast_url, open_meteo_azimuth
from controller.daemon.forecast.pv import (
    FallbackForecaster,
    OpenMeteoForecaster,
    default_forecaster,
    make_forecaster,
)
from controller.pvforecast import CLASS_FACTORS, ForecastSpecError, PvForecastError
from tests.ipma_server import EVORA, IpmaServer, Reply, ipma_daily_document
from tests.ports import refused_port

FIXTURE = Path(__file__).parent / "fixtures" / "open-meteo" / "forecast-evora-2026-06-01.json"
JUNE_1 = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)
SITE = Site()
RATED_W = 6740.0


def answer() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text(encoding="utf-8"))


def settings(server: IpmaServer | None = None, **fields: Any) -> OpenMeteo:
    base = f"http://127.0.0.1:{server.port}" if server is not None else "http://127.0.0.1:9"
    return OpenMeteo(**{"base_url": base, "timeout_s": 2.0, "retries": 0, **fields})


def config_for(server: IpmaServer, **fields: Any) -> Config:
    return Config.model_validate({"forecast": {"open_meteo": settings(server, **fields).model_dump()}})


async def no_sleep(_s: float) -> None:
    return None


def forecaster(server: IpmaServer, **fields: Any) -> OpenMeteoForecaster:
    return OpenMeteoForecaster(settings(server, **fields), SITE, RATED_W, sleep=no_sleep)


async def test_the_answer_becomes_plausible_pv_power(ipma_server: IpmaServer) -> None:
    ipma_server.reply_json(FORECAST_PATH, answer())
    fc = await forecaster(ipma_server).forecast(JUNE_1, 24)
    assert fc.source == "open-meteo" and fc.fallback_reason is None and fc.step_s == 3600
    assert fc.t_utc[0] == JUNE_1.timestamp() and fc.t_utc.size == 24
    night = np.r_[0:5, 21:24]  # UTC hours; Évora's sun is up about 05:15-20:10 UTC in June
    assert np.all(fc.power_w[night] == 0.0)
    assert fc.power_w.max() < RATED_W and fc.power_w.max() > 4000.0
    assert 30_000.0 < fc.energy_wh() < 50_000.0  # a clear June day of 6.74 kWp at 35 deg in Évora [Wh]
    assert int(np.argmax(fc.power_w)) in (12, 13)  # the hour 12:00-13:00 UTC holds solar noon (12:32)


async def test_the_request_names_the_site_array_and_window() -> None:
    url = forecast_url(
        "https://api.open-meteo.com/", SITE, JUNE_1.timestamp(), JUNE_1.timestamp() + 23 * 3600
    )
    assert url == (
        "https://api.open-meteo.com/v1/forecast?latitude=38.5701&longitude=-7.9104"
        "&hourly=global_tilted_irradiance,temperature_2m&tilt=35&azimuth=0&timeformat=unixtime"
        "&start_date=2026-06-01&end_date=2026-06-02"
    )
    assert [open_meteo_azimuth(a) for a in (180.0, 90.0, 270.0, 0.0)] == [0.0, -90.0, 90.0, -180.0]


async def test_a_window_beyond_the_answer_is_refused(ipma_server: IpmaServer) -> None:
    ipma_server.reply_json(FORECAST_PATH, answer())
    with pytest.raises(ForecastError, match=r"lacks 25 of the 72 hours asked, from 2026-06-02T23:00") as err:
        await forecaster(ipma_server).forecast(JUNE_1, 72)
    assert err.value.kind is ForecastErrorKind.SCHEMA


def hostile(edit: str) -> dict[str, Any]:
    doc = answer()
    hourly = doc["hourly"]
    if edit == "nan":
        hourly["global_tilted_irradiance"][12] = None
    elif edit == "short":
        hourly["temperature_2m"] = hourly["temperature_2m"][:-1]
    elif edit == "elsewhere":
        doc["latitude"], doc["longitude"] = 41.15, -8.61  # Porto
    elif edit == "error-200":
        doc = {"error": True, "reason": "Cannot initialize WeatherVariable from invalid String value"}
    elif edit == "strings":
        hourly["global_tilted_irradiance"] = [str(v) for v in hourly["global_tilted_irradiance"]]
    elif edit == "no-hourly":
        del doc["hourly"]
    elif edit == "huge":
        hourly["global_tilted_irradiance"][12] = 1e6
    elif edit == "negative":
        hourly["global_tilted_irradiance"][12] = -1e9
    elif edit == "overflow":  # an integer no float can hold, as JSON allows
        hourly["global_tilted_irradiance"][12] = 10**400
    elif edit == "overflow-latitude":
        doc["latitude"] = 10**400
    return doc


@pytest.mark.parametrize(
    ("edit", "kind", "words"),
    [
        ("nan", "schema", "hourly.global_tilted_irradiance: 1 of 48 values missing (null or NaN)"),
        ("short", "schema", "hourly lengths differ: time 48, global_tilted_irradiance 48, temperature_2m 47"),
        ("elsewhere", "schema", "the answer is for 41.1500, -8.6100, not the site's 38.5701, -7.9104"),
        ("error-200", "schema", "an error answer with HTTP 200: 'Cannot initialize"),
        ("strings", "schema", "hourly.global_tilted_irradiance: not a list of numbers"),
        ("no-hourly", "schema", "hourly: missing or not an object"),
        ("huge", "schema", "hourly.global_tilted_irradiance: 1e+06 W/m2"),
        ("negative", "schema", "hourly.global_tilted_irradiance: -1e+09 W/m2"),
        ("overflow", "schema", "hourly.global_tilted_irradiance: a number out of range"),
        ("overflow-latitude", "schema", "latitude: expected a number"),
    ],
)
async def test_a_hostile_answer_is_a_clear_error(
    ipma_server: IpmaServer, edit: str, kind: str, words: str
) -> None:
    ipma_server.reply_json(FORECAST_PATH, hostile(edit))
    with pytest.raises(ForecastError) as err:
        await forecaster(ipma_server).forecast(JUNE_1, 24)
    assert err.value.kind.value == kind
    assert words in err.value.reason and "\n" not in err.value.reason


async def test_a_nan_literal_is_refused_too(ipma_server: IpmaServer) -> None:
    body = FIXTURE.read_text(encoding="utf-8").replace("-0.3", "NaN")
    ipma_server.reply_raw(FORECAST_PATH, body, content_type="application/json")
    with pytest.raises(ForecastError, match="1 of 48 values missing"):
        await forecaster(ipma_server).forecast(JUNE_1, 24)


async def test_a_negative_gti_at_night_is_clipped(ipma_server: IpmaServer) -> None:
    doc = answer()
    assert doc["hourly"]["global_tilted_irradiance"][3] < 0
    ipma_server.reply_json(FORECAST_PATH, doc)
    fc = await forecaster(ipma_server).forecast(JUNE_1, 24)
    assert fc.power_w[2] == 0.0  # the value stamped 03:00 is the step from 02:00


@pytest.mark.parametrize(
    ("reply", "kind", "words"),
    [
        (Reply.json({"error": True, "reason": "Daily API request limit exceeded"}, 429), "rate-limited",
         "HTTP 429 from"),
        (Reply.raw("<html>oops</html>", 500), "http-status", "HTTP 500"),
        (Reply.json({"error": True, "reason": "Latitude must be in range of -90 to 90"}, 400), "http-status",
         "'Latitude must be in range"),
        (Reply.raw("{not json", 200, "application/json"), "not-json", "is not JSON"),
        (Reply.raw("[1, 2]", 200, "application/json"), "schema", "the top level is list"),
    ],
)  # fmt: skip
async def test_an_http_failure_is_a_clear_error(
    ipma_server: IpmaServer, reply: Reply, kind: str, words: str
) -> None:
    ipma_server.reply(FORECAST_PATH, reply)
    with pytest.raises(ForecastError) as err:
        await forecaster(ipma_server).forecast(JUNE_1, 24)
    assert err.value.kind.value == kind and words in err.value.reason


async def test_a_server_that_never_answers_meets_the_deadline(ipma_server: IpmaServer) -> None:
    ipma_server.reply(FORECAST_PATH, Reply.json(answer(), gate=threading.Event()))  # never set
    with pytest.raises(ForecastError, match=r"no complete answer from .* within 0.3 s") as err:
        await forecaster(ipma_server, timeout_s=0.3).forecast(JUNE_1, 24)
    assert err.value.kind is ForecastErrorKind.TIMEOUT


async def test_a_body_trickled_out_meets_the_deadline(ipma_server: IpmaServer) -> None:
    ipma_server.reply(FORECAST_PATH, Reply.trickle(answer(), bytes_per_s=50.0))
    with pytest.raises(ForecastError) as err:
        await forecaster(ipma_server, timeout_s=0.3).forecast(JUNE_1, 24)
    assert err.value.kind is ForecastErrorKind.TIMEOUT


async def test_a_refused_connection_is_a_network_error() -> None:
    with refused_port() as port:
        om = OpenMeteo(base_url=f"http://127.0.0.1:{port}", timeout_s=2.0, retries=0)
        with pytest.raises(ForecastError) as err:
            await OpenMeteoForecaster(om, SITE, RATED_W).forecast(JUNE_1, 24)
    assert err.value.kind is ForecastErrorKind.NETWORK


async def test_a_failed_request_is_retried_with_a_doubling_delay(ipma_server: IpmaServer) -> None:
    ipma_server.reply(FORECAST_PATH, Reply.raw("busy", 503), Reply.raw("busy", 503), Reply.json(answer()))
    delays: list[float] = []

    async def sleep(s: float) -> None:
        delays.append(s)

    om = settings(ipma_server, retries=2, backoff_initial_s=5.0)
    with capture_logs() as logs:
        fc = await OpenMeteoForecaster(om, SITE, RATED_W, sleep=sleep).forecast(JUNE_1, 24)
    assert fc.source == "open-meteo" and ipma_server.hits(FORECAST_PATH) == 3 and delays == [5.0, 10.0]
    failed = [e for e in logs if e["event"] == "pv_forecast.attempt_failed"]
    assert [e["attempt"] for e in failed] == [1, 2] and "HTTP 503" in failed[0]["reason"]


async def test_a_rate_limit_is_not_retried(ipma_server: IpmaServer) -> None:
    ipma_server.reply(FORECAST_PATH, Reply.raw("Too many requests", 429), Reply.json(answer()))
    with pytest.raises(ForecastError) as err:
        await forecaster(ipma_server, retries=3).forecast(JUNE_1, 24)
    assert err.value.kind is ForecastErrorKind.RATE_LIMITED and ipma_server.hits(FORECAST_PATH) == 1


@pytest.mark.parametrize(
    "reply",
    [
        Reply.json({"error": True, "reason": "Daily API request limit exceeded"}, 429),
        Reply.json(hostile("nan")),
        Reply.json(hostile("short")),
        Reply.json(hostile("elsewhere")),
        Reply.raw("<html>Bad Gateway</html>", 502),
    ],
)
async def test_the_daemon_forecast_falls_back_to_ipma_class_with_the_reason(
    ipma_server: IpmaServer, reply: Reply
) -> None:
    ipma_server.reply(FORECAST_PATH, reply)
    config = config_for(ipma_server)
    cloudy = {dt.date(2026, 6, 1): True}
    composite = default_forecaster(config, cloudy.get, sleep=no_sleep)
    with capture_logs() as logs:
        fc = await composite.forecast(JUNE_1, 24)
    assert fc.source == "ipma-class" and fc.fallback_reason is not None
    [event] = [e for e in logs if e["event"] == "pv_forecast.fallback"]
    assert event["primary"] == "open-meteo" and event["answered"] == "ipma-class"
    assert event["reason"] == fc.fallback_reason and event["log_level"] == "warning"
    ipma = await make_forecaster("ipma-class", config, cloudy_for=cloudy.get).forecast(JUNE_1, 24)
    assert np.array_equal(fc.power_w, ipma.power_w) and fc.energy_wh() > 0.0  # the cloudy class, scaled


async def test_the_fallback_is_unused_when_open_meteo_answers(ipma_server: IpmaServer) -> None:
    ipma_server.reply_json(FORECAST_PATH, answer())
    with capture_logs() as logs:
        fc = await default_forecaster(config_for(ipma_server)).forecast(JUNE_1, 24)
    assert fc.source == "open-meteo" and fc.fallback_reason is None
    assert not [e for e in logs if e["event"] == "pv_forecast.fallback"]


async def test_a_crashing_provider_falls_back_too() -> None:
    class Broken:
        name = "broken"

        async def forecast(self, start: dt.datetime, hours: int) -> Any:
            raise KeyError("bug")

    ipma = make_forecaster("ipma-class", Config())
    with capture_logs() as logs:
        fc = await FallbackForecaster(Broken(), ipma).forecast(JUNE_1, 24)
    assert fc.source == "ipma-class" and fc.fallback_reason == "internal: KeyError: 'bug'"
    assert [e["event"] for e in logs] == ["pv_forecast.crashed", "pv_forecast.fallback"]
    unknown = CLASS_FACTORS["unknown"]
    assert unknown > 0 and fc.energy_wh() > 0.0


async def test_make_forecaster_builds_every_spec_and_says_what_is_missing() -> None:
    config = Config()
    t = JUNE_1.timestamp() + np.arange(-2 * 86400.0, 3 * 86400.0, 60.0)
    series = (t, np.full(t.size, 1000.0))
    assert make_forecaster("open-meteo", config).name == "open-meteo"
    assert make_forecaster("ipma-class", config).name == "ipma-class"
    assert (
        await make_forecaster("oracle", config, truth=series).forecast(JUNE_1, 24)
    ).energy_wh() == 24_000.0
    noisy = make_forecaster("noisy-oracle:20%", config, truth=series, seed=1)
    assert noisy.name == "noisy-oracle:20%" and (await noisy.forecast(JUNE_1, 24)).energy_wh() != 24_000.0
    persistence = await make_forecaster("persistence", config, measured=series).forecast(JUNE_1, 24)
    assert persistence.energy_wh() == 24_000.0
    with pytest.raises(PvForecastError, match="'oracle' needs the true PV series: offline only"):
        make_forecaster("oracle", config)
    with pytest.raises(PvForecastError, match="'persistence' needs the site's measured PV"):
        make_forecaster("persistence", config)
    with pytest.raises(ForecastSpecError, match="forecast 'sunny'"):
        make_forecaster("sunny", config)


def test_the_open_meteo_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="expected an http:// or https:// URL"):
        OpenMeteo(base_url="ftp://example.org")
    with pytest.raises(ValueError, match="max_location_offset_deg"):
        Config.model_validate({"forecast": {"open_meteo": {"max_location_offset_deg": 5}}})
    assert Config().forecast.open_meteo.base_url == "https://api.open-meteo.com"


@pytest.fixture
def without_pvlib(monkeypatch: pytest.MonkeyPatch) -> None:
    """pvlib made unimportable, as on a daemon-only install (no `sim` extra)."""
    import builtins

    real_import = builtins.__import__

    def no_pvlib(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.split(".")[0] == "pvlib":
            raise ModuleNotFoundError("No module named 'pvlib'", name="pvlib")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pvlib)


@pytest.mark.usefixtures("without_pvlib")
def test_without_pvlib_the_open_meteo_forecast_says_what_to_install() -> None:
    from controller.pvforecast import PVLIB_MISSING, pv_from_poa

    with pytest.raises(PvForecastError) as err:
        pv_from_poa(np.zeros(3), np.zeros(3), SITE.pv, RATED_W)
    assert (
        str(err.value) == PVLIB_MISSING == "the open-meteo forecast needs pvlib: pip install 'vrfb-ems[sim]'"
    )


@pytest.mark.usefixtures("without_pvlib")
async def test_without_pvlib_ipma_class_answers_with_the_reason(ipma_server: IpmaServer) -> None:
    ipma_server.reply_json(FORECAST_PATH, answer())
    fc = await default_forecaster(config_for(ipma_server), {dt.date(2026, 6, 1): False}.get).forecast(
        JUNE_1, 24
    )
    assert (
        fc.source == "ipma-class"
        and fc.fallback_reason == "the open-meteo forecast needs pvlib: pip install 'vrfb-ems[sim]'"
    )
    assert 25_000.0 < fc.energy_wh() < 50_000.0  # a clear June day, from the numpy-only clear sky


# --- `vrfb-ems forecast --pv` ---------------------------------------------------------------------------


def forecast_cli(server: IpmaServer, tmp_path: Path, pv: str) -> dict[str, Any]:
    from controller.cli import main

    cfg = tmp_path / "site.yaml"
    cfg.write_text(
        f"forecast:\n  base_url: {server.base_url}\n  timeout_s: 2\n"
        f"  open_meteo:\n    base_url: http://127.0.0.1:{server.port}\n    timeout_s: 2\n"
        f"daemon:\n  data_dir: {tmp_path / 'data'}\n",
        encoding="utf-8",
    )
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["forecast", "--config", str(cfg), "--date", "2026-06-01", "--pv", pv]) == 0
    assert out.getvalue().count("\n") == 1
    line: dict[str, Any] = json.loads(out.getvalue())
    return line


def test_the_forecast_command_prints_the_days_pv(ipma_server: IpmaServer, tmp_path: Path) -> None:
    ipma_server.daily(ipma_daily_document({dt.date(2026, 6, 1): 1}, EVORA, 38.57, -7.91))  # 1: clear
    ipma_server.reply_json(FORECAST_PATH, answer())
    line = forecast_cli(ipma_server, tmp_path, "open-meteo")
    assert line["cloudy"] is False and line["pv"]["source"] == "open-meteo"
    assert line["pv"]["date"] == "2026-06-01" and 30.0 < line["pv"]["energy_kwh"] < 50.0
    assert line["pv"]["fallback_reason"] is None and 4000.0 < line["pv"]["peak_w"] < RATED_W

    ipma_server.reply(FORECAST_PATH, Reply.raw("Too many requests", 429))
    line = forecast_cli(ipma_server, tmp_path, "open-meteo")
    assert line["pv"]["source"] == "ipma-class" and line["pv"]["fallback_reason"].startswith("rate-limited: ")
    clear = forecast_cli(ipma_server, tmp_path, "ipma-class")["pv"]
    assert clear["energy_kwh"] == line["pv"]["energy_kwh"] and clear["fallback_reason"] is None
    assert ipma_server.hits(FORECAST_PATH) == 2  # one attempt each: an operator is waiting
