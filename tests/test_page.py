"""The live page over real HTTP on loopback: its JSON, today's curves downsampled from a real SQLite day of
2 s rows, the state in force, the token and the guards of a read-only endpoint."""

from __future__ import annotations

import datetime as dt
import http.client
import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from config import Config
from controller.daemon.forecast import ForecastDecision
from controller.daemon.metrics import Health, Metrics, MetricsServer, MetricsSink
from controller.daemon.page import MAX_POINTS, DayCurves, LiveView, make_page
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import TelemetryWriter
from controller.ramps import Loop, RampWatch, SlidingWatch

DAY0 = dt.datetime(2018, 1, 2, tzinfo=dt.UTC).timestamp()  # Lisbon is on UTC in January
ROWS = 43_200  # a day at 2 s
TOKEN = "a-token-long-enough-0123"


def synthetic_day(n: int = ROWS, start: float = DAY0) -> list[CycleRecord]:
    """A day of 2 s records: PV by day with a few steps, a night charge 02:00-05:00, a fault at noon."""
    t = start + 2.0 * np.arange(n)
    hour = (t - DAY0) / 3600.0
    pv = np.clip(5000.0 * np.sin((hour - 8.0) / 9.0 * np.pi), 0.0, None)
    pv[(hour > 13.0) & (hour < 13.2)] *= 0.3  # a cloud: two steep ramps
    load = 900.0 + 300.0 * np.sin(hour / 24.0 * 2 * np.pi)
    night = (hour >= 2.0) & (hour < 5.0)
    bat = np.where(night, -2700.0, np.clip(load - pv, -5000.0, 5000.0))
    soc = 0.3 + np.cumsum(-bat) * 2.0 / 3600.0 / 150_000.0
    out = []
    for i in range(n):
        fault = 12.0 <= hour[i] < 12.01
        out.append(CycleRecord(
            t_utc=float(t[i]), pv_w=None if fault else float(pv[i]), load_w=None if fault else float(load[i]),
            grid_w=float(load[i] - pv[i] - bat[i]), battery_cmd_w=float(bat[i]), battery_w=float(bat[i]),
            soc=float(soc[i]), mode="night-charge" if night[i] else "scm", reason="none",
            ramp_violation=bool(13.0 < hour[i] < 13.2 and i % 50 == 0), faults=("pv-meter",) if fault else (),
            cycle_ms=3.0, strategy="scm-rr-wf",
        ))  # fmt: skip
    return out


def write_rows(db: Path, records: list[CycleRecord]) -> None:
    with TelemetryWriter(db, retention_days=None, batch_rows=5000) as writer:
        for r in records:
            assert writer.append(r)
        assert writer.flush(timeout_s=60.0)


@pytest.fixture(scope="module")
def day_db(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[CycleRecord]]:
    db = tmp_path_factory.mktemp("page") / "telemetry.sqlite"
    records = synthetic_day()
    write_rows(db, records)
    return db, records


def get(url: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, dict(resp.headers), resp.read()
    except urllib.error.HTTPError as err:
        return err.code, dict(err.headers), err.read()


def get_json(url: str, headers: dict[str, str] | None = None) -> tuple[int, Any]:
    status, _, body = get(url, headers)
    return status, json.loads(body)


class Decisions:
    """Decisions by night date, as `ForecastService.decision_for` answers."""

    def __init__(self) -> None:
        self.by_date: dict[dt.date, ForecastDecision] = {}

    def decision_for(self, date: dt.date) -> ForecastDecision | None:
        return self.by_date.get(date)


def decision(date: dt.date, cloudy: bool = True) -> ForecastDecision:
    return ForecastDecision(date=date, forecast_date=date, id_weather_type=5 if cloudy else 1, cloudy=cloudy,
                            fallback_used=False, reason=f"IPMA idWeatherType 5 for {date}: charge",
                            data_update="2018-01-01T20:00:00",
                            decided_at=dt.datetime(2018, 1, 2, 1, 30, tzinfo=dt.UTC))  # fmt: skip


# --- today's curves ---------------------------------------------------------------------------------------


def test_today_is_a_bounded_downsample_of_a_day_of_2s_rows(day_db: tuple[Path, list[CycleRecord]]) -> None:
    db, records = day_db
    curves = DayCurves(db, Config())
    doc = curves.today(records[-1].t_utc)
    n = len(doc["t"])
    assert n == MAX_POINTS and doc["bucket_s"] == 120.0 and doc["day"] == "2018-01-02"
    assert sum(doc["rows"]) == ROWS
    per = 60  # rows a bucket
    soc = np.array([r.soc for r in records]).reshape(n, per).mean(axis=1)
    assert np.allclose(doc["soc"], soc, atol=1e-4)
    pv = np.array([np.nan if r.pv_w is None else r.pv_w for r in records]).reshape(n, per)
    assert doc["pv_max"] == [round(x) for x in np.nanmax(pv, axis=1)]
    assert sum(doc["pv_ramps"]) == sum(r.ramp_violation for r in records)
    watch, cfg = RampWatch(), Config()
    grid_hits = [watch.update(r.t_utc, r.grid_w, cfg.site.pv.nameplate_w, cfg.setpoints.ramp_limit_pct_per_min, 6.0)
                 for r in records]  # fmt: skip
    assert sum(doc["grid_ramps"]) == sum(grid_hits) > 0, "the loop's own count of the grid's ramps"
    sliding, limits = SlidingWatch(), Loop.from_config(cfg)
    over_60s = [sliding.update(r.t_utc, r.grid_w, r.battery_w, r.battery_cmd_w, r.soc, None, None,
                               nameplate_w=cfg.site.pv.nameplate_w,
                               limit_pct_per_min=cfg.setpoints.ramp_limit_pct_per_min, loop=limits).cause
                for r in records]  # fmt: skip
    hits = [b for b, n in enumerate(doc["grid_sliding"]) if n]
    assert sum(doc["grid_sliding"]) == sum(c is not None for c in over_60s) > 0, "the loop's, over any 60 s"
    assert (hits[0], hits[-1]) == (60, 150), "the night charge's start and end, 02:00 and 05:00"
    charging = [b for b, flag in enumerate(doc["night_charge"]) if flag]
    assert (charging[0], charging[-1]) == (60, 149), "02:00 .. 05:00 in 2-minute buckets"
    assert doc["faulty"][360] == 60 * 0 + sum(1 for r in records[360 * 60 : 361 * 60] if r.faults)
    assert doc["night_windows"] == [[DAY0 + 2 * 3600.0, DAY0 + 8 * 3600.0]]
    assert doc["soc_window"] == [0.2, 0.7] and doc["soc_reserve"] == 0.05
    assert len(json.dumps(doc)) < 150_000, "a day is a small answer"


def test_polling_reads_only_the_newest_rows_and_gives_the_full_answer(tmp_path: Path) -> None:
    db = tmp_path / "telemetry.sqlite"
    records = synthetic_day(3000)
    write_rows(db, records[:2000])
    curves = DayCurves(db, Config())
    first = curves.today(records[1999].t_utc)
    assert sum(first["rows"]) == 2000 and curves.reads == 1
    write_rows(db, records[2000:])
    again = curves.today(records[-1].t_utc)
    fresh = DayCurves(db, Config()).today(records[-1].t_utc)
    assert again == fresh and sum(again["rows"]) == 3000
    assert curves.reads == 2


def test_a_missing_database_is_an_error_in_the_answer_not_an_exception(tmp_path: Path) -> None:
    doc = DayCurves(tmp_path / "none.sqlite", Config()).today(DAY0 + 3600.0)
    assert doc["t"] == [] and "no telemetry database" in doc["error"]


# --- the state in force ---------------------------------------------------------------------------------


def test_the_view_tracks_devices_and_the_decision_in_force_across_nights() -> None:
    decisions = Decisions()
    decisions.by_date[dt.date(2018, 1, 2)] = decision(dt.date(2018, 1, 2))
    seen: list[tuple[ForecastDecision | None, float | None]] = []
    view = LiveView(Config(), decisions, on_forecast=lambda d, t: seen.append((d, t)))
    t = DAY0 + 14 * 3600.0
    view.cycle(CycleRecord(t_utc=t, soc=0.41, mode="scm", faults=("grid-meter", "pv-meter:frozen")), None)
    view.cycle(CycleRecord(t_utc=t + 2.0, soc=0.41, mode="scm", faults=("pv-meter:frozen",)), None)
    now = view.now()
    assert now["cycle"]["soc"] == 0.41 and now["cycles"] == 2
    assert now["devices"]["grid-meter"] == {"up": True, "faults": [], "since_utc": None, "faulty_cycles": 1}
    assert now["devices"]["pv-meter"]["faults"] == ["frozen"] and now["devices"]["pv-meter"]["since_utc"] == t
    forecast = now["forecast"]
    assert (
        forecast["night"] == "2018-01-02" and forecast["charge"] is True and forecast["basis"] == "forecast"
    )
    assert seen == [(decisions.by_date[dt.date(2018, 1, 2)], DAY0 + 1.5 * 3600.0)], "told once"

    view.cycle(CycleRecord(t_utc=DAY0 + 86400.0 + 1.5 * 3600.0, soc=0.4), None)  # 01:30 the next night
    assert view.now()["forecast"] == {"night": "2018-01-03", "window_utc": [DAY0 + 86400.0 + 7200.0,
                                      DAY0 + 86400.0 + 8 * 3600.0], "decided": False}  # fmt: skip
    assert seen[-1] == (None, None)


# --- over HTTP --------------------------------------------------------------------------------------------


@pytest.fixture
def page_server(day_db: tuple[Path, list[CycleRecord]]) -> Iterator[tuple[MetricsServer, Metrics]]:
    db, records = day_db
    metrics, health = Metrics(), Health(max_age_s=1e9)
    decisions = Decisions()
    decisions.by_date[dt.date(2018, 1, 2)] = decision(dt.date(2018, 1, 2))
    cfg = Config()
    page = make_page(cfg, db, decisions, metrics, health)
    sink = MetricsSink(metrics, health)
    for r in records[-3:]:
        sink.cycle(r, None)
        page.view.cycle(r, None)
    server = MetricsServer(metrics, health, "127.0.0.1", 0, routes=page.routes).start()
    try:
        yield server, metrics
    finally:
        server.close()
        page.close()


def test_the_page_and_its_json_over_http(page_server: tuple[MetricsServer, Metrics]) -> None:
    server, metrics = page_server
    status, headers, body = get(f"{server.url}/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    assert b'<script src="page.js"' in body and b"<script>" not in body, "no inline script: the CSP holds"
    for asset, kind in (("page.js", "javascript"), ("page.css", "css")):
        status, headers, body = get(f"{server.url}/{asset}")
        assert status == 200 and kind in headers["Content-Type"] and len(body) > 1000

    status, now = get_json(f"{server.url}/api/status")
    assert status == 200 and now["health"]["status"] == "ok"
    assert now["cycle"]["t_utc"] == DAY0 + 2.0 * (ROWS - 1)
    assert now["forecast"]["charge"] is True and now["forecast"]["reason"].startswith("IPMA")
    assert now["strategy"] == "scm-rr-wf" and now["period_s"] == 2.0 and now["cycles"] == 3

    status, today = get_json(f"{server.url}/api/today")
    assert status == 200 and len(today["t"]) == MAX_POINTS

    status, headers, body = get(f"{server.url}/api/today", {"Accept-Encoding": "gzip"})
    assert headers.get("Content-Encoding") == "gzip" and len(body) < 40_000

    status, cfg = get_json(f"{server.url}/api/config")
    assert cfg["config"]["battery"]["soc_min"] == 0.2 and cfg["config_version"] == 0

    scrape = get(f"{server.url}/metrics")[2].decode()
    assert "vrfb_ems_forecast_cloudy 1.0" in scrape, "the decision in force reached the gauges"


def test_the_endpoint_is_read_only_and_answers_only_for_this_machine(
    page_server: tuple[MetricsServer, Metrics],
) -> None:
    server, _ = page_server
    host, port = server.address
    for method in ("POST", "PUT", "DELETE"):
        conn = http.client.HTTPConnection(host, port, timeout=10)
        conn.request(method, "/api/config", body=b"{}")
        reply = conn.getresponse()
        assert reply.status == 405 and reply.getheader("Allow") == "GET, HEAD"
        conn.close()
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.request("GET", "/api/now", headers={"Host": "evil.example:9108"})  # a DNS name rebound to loopback
    assert conn.getresponse().status == 421
    conn.close()
    assert get(f"http://localhost:{port}/healthz")[0] == 200


def test_a_token_guards_every_path_when_set(day_db: tuple[Path, list[CycleRecord]]) -> None:
    db, _ = day_db
    metrics, health = Metrics(), Health()
    page = make_page(Config(), db, Decisions(), metrics, health)
    with MetricsServer(metrics, health, "127.0.0.1", 0, routes=page.routes, token=TOKEN) as server:
        for path in ("/", "/metrics", "/healthz", "/api/status", "/api/today"):
            status, headers, _ = get(f"{server.url}{path}")
            assert status == 401 and headers["WWW-Authenticate"] == "Bearer", path
            assert get(f"{server.url}{path}", {"Authorization": "Bearer wrong-token-0123456"})[0] == 401
        assert get(f"{server.url}/metrics", {"Authorization": f"Bearer {TOKEN}"})[0] == 200
        assert get(f"{server.url}/?token={TOKEN}")[0] == 200
        assert get_json(f"{server.url}/api/now", {"Authorization": f"Bearer {TOKEN}"})[1]["cycle"] is None
    page.close()
