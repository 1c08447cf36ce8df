"""Prometheus metrics and /healthz over real HTTP on loopback, fed by the control loop's sink."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import re
import socket
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from config import Config
from config.schema import Observability, Strategy
from controller import ramps
from controller.daemon.forecast import ForecastDecision
from controller.daemon.loop import ControlLoop
from controller.daemon.metrics import (
    Health,
    Metrics,
    MetricsServer,
    MetricsSink,
    device_error_kinds,
    max_age_for_period,
    start_metrics_server,
)
from controller.daemon.record import CycleRecord
from tests.fakes import FakeClock, FakeInverter, FakeMeter
from tests.test_loop import still_fakes


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def record(**kw: Any) -> CycleRecord:
    base: dict[str, Any] = dict(
        t_utc=1_514_808_000.0,
        pv_w=1200.0,
        load_w=800.0,
        grid_w=-300.0,
        battery_cmd_w=-100.0,
        battery_w=-100.0,
        soc=0.452,
        mode="scm",
        reason="none",
        ramp_violation=False,
        ramp_controlled=False,
        faults=(),
        cycle_ms=1.5,
        forecast_cloudy=None,
    )
    base.update(kw)
    return CycleRecord(**base)


@pytest.fixture
def served() -> Iterator[tuple[Metrics, Health, Clock, MetricsServer]]:
    clock = Clock()
    metrics, health = Metrics(), Health(max_age_s=10.0, clock=clock)
    server = MetricsServer(metrics, health, "127.0.0.1", 0).start()
    try:
        yield metrics, health, clock, server
    finally:
        server.close()


def get(url: str) -> tuple[int, str, str]:
    try:
        with urllib.request.urlopen(url, timeout=10) as resp:
            return resp.status, resp.headers.get("Content-Type", ""), resp.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.headers.get("Content-Type", ""), err.read().decode()


def scrape(server: MetricsServer) -> dict[str, list[tuple[dict[str, str], float]]]:
    status, ctype, text = get(f"{server.url}/metrics")
    assert status == 200 and ctype.startswith("text/plain")
    samples: dict[str, list[tuple[dict[str, str], float]]] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            samples.setdefault(s.name, []).append((s.labels, s.value))
    return samples


def value(samples: dict[str, list[tuple[dict[str, str], float]]], name: str, **labels: str) -> float:
    found = [v for lab, v in samples[name] if all(lab.get(k) == x for k, x in labels.items())]
    assert len(found) == 1, (name, labels, samples.get(name))
    return found[0]


def test_a_scrape_shows_cycle_times_overruns_powers_soc_mode_and_errors(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served
    sink = MetricsSink(metrics, health)
    sink.cycle(record(cycle_ms=1.5), None)
    sink.cycle(
        record(cycle_ms=30.0, mode="ramp", ramp_violation=True, ramp_controlled=True, overrun=True), None
    )
    sink.cycle(
        record(
            pv_w=None,
            load_w=None,
            faults=("pv-meter", "pv-meter:frozen", "inverter-write"),
            forecast_cloudy=True,
            mode="fallback",
        ),
        None,
    )
    s = scrape(server)

    assert value(s, "vrfb_ems_cycle_duration_seconds_count") == 3
    assert value(s, "vrfb_ems_cycle_duration_seconds_sum") == pytest.approx(0.0015 + 0.030 + 0.0015)
    assert value(s, "vrfb_ems_cycle_duration_seconds_bucket", le="0.002") == 2
    assert value(s, "vrfb_ems_cycle_duration_seconds_bucket", le="+Inf") == 3
    assert value(s, "vrfb_ems_cycles_total") == 3
    assert value(s, "vrfb_ems_cycle_overruns_total") == 1
    assert value(s, "vrfb_ems_device_errors_total", device="pv-meter", kind="frozen") == 1
    assert value(s, "vrfb_ems_device_errors_total", device="inverter", kind="write") == 1
    assert not [lab for lab, _ in s["vrfb_ems_device_errors_total"] if lab.get("kind") == "error"]
    assert value(s, "vrfb_ems_soc_ratio") == pytest.approx(0.452)
    assert value(s, "vrfb_ems_grid_power_watts") == -300.0
    assert value(s, "vrfb_ems_battery_command_watts") == -100.0
    pv = value(s, "vrfb_ems_pv_power_watts")
    assert pv != pv  # missing is NaN, not the last good value
    assert value(s, "vrfb_ems_mode", mode="fallback") == 1
    assert value(s, "vrfb_ems_mode", mode="scm") == 0
    assert value(s, "vrfb_ems_mode_cycles_total", mode="ramp") == 1
    assert value(s, "vrfb_ems_ramp_violations_total", series="pv") == 1
    assert value(s, "vrfb_ems_ramp_violations_commanded_total") == 1
    assert value(s, "vrfb_ems_ramp_violations_unseen_at_grid_total") == 1  # the grid stayed within
    assert value(s, "vrfb_ems_ramp_violations_total", series="grid") == 0
    assert value(s, "vrfb_ems_device_up", device="pv-meter") == 0  # it did not answer the last cycle
    assert value(s, "vrfb_ems_device_up", device="inverter") == 0  # its write failed
    assert value(s, "vrfb_ems_device_up", device="grid-meter") == 1
    assert not [name for name in s if name.endswith("_created")], "no _created series"


def test_the_loop_counts_the_ramps_of_the_metered_grid_exchange(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    """The outcome at the grid meter, cycle by cycle (paper Eq. 1 on the metered grid exchange): what the
    meter shows, whatever the controller meant."""
    metrics, health, clock, server = served
    base = Config()
    config = base.model_copy(update={
        "daemon": base.daemon.model_copy(update={"stale_after_s": 1e9}),
        "setpoints": base.setpoints.model_copy(update={"strategy": Strategy.SCM}),
    })  # fmt: skip
    fake = FakeClock()
    pv, grid, inv = FakeMeter(fake, 1000.0), FakeMeter(fake, 500.0), FakeInverter(fake, soc=0.3)
    loop = ControlLoop(config, pv_meter=pv, grid_meter=grid, inverter=inv, clock=fake,
                       sinks=[MetricsSink(metrics, health)])  # fmt: skip
    for grid_w in (500.0, 510.0, 900.0, 905.0, 300.0):  # 22.5 W in 2 s is the limit: two violations
        grid.power_w = grid_w
        asyncio.run(loop.run(asyncio.Event(), max_cycles=loop.stats.cycles + 1))
    grid.fail = True  # a missing reading breaks the series: no violation against a stale value
    asyncio.run(loop.run(asyncio.Event(), max_cycles=loop.stats.cycles + 1))
    grid.fail, grid.power_w = False, 5000.0
    asyncio.run(loop.run(asyncio.Event(), max_cycles=loop.stats.cycles + 1))
    assert value(scrape(server), "vrfb_ems_ramp_violations_total", series="grid") == 2


def test_the_loop_counts_the_grids_sliding_window_violations_by_cause(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    """The metered grid exchange steps by 1000 W and stays: the 30 cycles of the next 60 s each differ
    from the reading 60 s earlier by more than 674 W, one event. The inverter keeps 0 W whatever it is
    told: not the loop's delay, the controller's side (a device that does not do what it was told)."""
    metrics, health, clock, server = served
    base = Config()
    config = base.model_copy(update={
        "daemon": base.daemon.model_copy(update={"stale_after_s": 1e9}),
        "setpoints": base.setpoints.model_copy(update={"strategy": Strategy.SCM}),
    })  # fmt: skip
    fake = FakeClock()
    pv, grid = FakeMeter(fake, 1000.0), FakeMeter(fake, 500.0)
    inv = FakeInverter(fake, soc=0.3, follow=False)
    loop = ControlLoop(config, pv_meter=pv, grid_meter=grid, inverter=inv, clock=fake,
                       sinks=[MetricsSink(metrics, health)])  # fmt: skip
    asyncio.run(loop.run(asyncio.Event(), max_cycles=35))
    grid.power_w = 1500.0
    asyncio.run(loop.run(asyncio.Event(), max_cycles=75))
    s = scrape(server)
    by_cause = {c: value(s, "vrfb_ems_grid_ramp_violations_sliding_total", cause=c) for c in ramps.CAUSES}
    assert by_cause == {"delay": 0, "soc-limit": 0, "power-limit": 0, "controller": 30}
    assert value(s, "vrfb_ems_grid_ramp_events_sliding_total") == 1


def test_forecast_decision_and_telemetry_state_are_exported(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served

    class Stats:
        queue_length, dropped_rows, written_rows, failing = 7, 2, 1000, True

    metrics.bind_telemetry(Stats())
    metrics.bind_health(health)
    decision = ForecastDecision(
        date=dt.date(2026, 1, 5),
        forecast_date=dt.date(2026, 1, 5),
        id_weather_type=None,
        cloudy=False,
        fallback_used=True,
        reason="HTTP 500; fallback no-charge",
        decided_at=dt.datetime.fromtimestamp(1_767_576_600.0, dt.UTC),
    )
    metrics.set_forecast(decision, night_utc=1_767_576_600.0 - 60.0)
    s = scrape(server)
    assert value(s, "vrfb_ems_forecast_cloudy") == 0
    assert value(s, "vrfb_ems_forecast_fallback_used") == 1
    assert value(s, "vrfb_ems_forecast_decision_timestamp_seconds") == 1_767_576_600.0
    assert value(s, "vrfb_ems_forecast_night_timestamp_seconds") == 1_767_576_540.0
    assert value(s, "vrfb_ems_forecast_basis", basis="fallback-no-charge") == 1
    assert sum(v for _, v in s["vrfb_ems_forecast_basis"]) == 1
    weather = value(s, "vrfb_ems_forecast_weather_type")
    assert weather != weather  # none
    labels = {k for name, family in s.items() if "forecast" in name for lab, _ in family for k in lab}
    assert labels == {"basis"}, "a bounded label only: no free-text reason, no per-day date"

    metrics.set_forecast(None)  # a new night not decided yet
    s = scrape(server)
    assert value(s, "vrfb_ems_forecast_cloudy") == -1 and value(s, "vrfb_ems_forecast_fallback_used") == -1
    assert sum(v for _, v in s["vrfb_ems_forecast_basis"]) == 0
    assert value(s, "vrfb_ems_telemetry_queue_rows") == 7
    assert value(s, "vrfb_ems_telemetry_dropped_rows_total") == 2
    assert value(s, "vrfb_ems_telemetry_write_failing") == 1
    age = value(s, "vrfb_ems_last_cycle_age_seconds")
    assert age != age  # no cycle yet


def test_healthz_is_200_while_cycles_are_recent_and_503_otherwise(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served
    url = f"{server.url}/healthz"
    status, ctype, body = get(url)
    assert (status, json.loads(body)["status"]) == (503, "starting")
    assert ctype == "application/json"

    health.cycle_done()
    clock.t += 9.0
    status, _, body = get(url)
    assert status == 200
    report = json.loads(body)
    assert report["status"] == "ok" and report["last_cycle_age_s"] == 9.0 and report["cycles"] == 1

    clock.t += 2.0  # 11 s without a cycle: the loop hangs
    status, _, body = get(url)
    assert (status, json.loads(body)["status"]) == (503, "stale")

    health.cycle_done()
    assert get(url)[0] == 200


def test_healthz_turns_503_when_a_device_stays_faulty(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served
    url = f"{server.url}/healthz"
    health.cycle_done(faults=("grid-meter",))
    clock.t += 2.0
    health.cycle_done()  # one failed read, then clean: no flapping
    for _ in range(5):
        clock.t += 2.0
        health.cycle_done(faults=("grid-meter",))
    assert get(url)[0] == 200  # faulty for 8 s of the 10 s allowed
    for _ in range(2):
        clock.t += 2.0
        health.cycle_done(faults=("grid-meter",))
    status, _, body = get(url)
    report = json.loads(body)
    assert status == 503
    assert (
        report["status"] == "degraded"
        and report["faults"] == ["grid-meter"]
        and report["faulty_for_s"] == 12.0
    )
    clock.t += 2.0
    health.cycle_done()
    assert get(url)[0] == 200


def test_unknown_paths_are_404_and_head_has_no_body(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    _, _, _, server = served
    assert get(f"{server.url}/nope")[0] == 404
    req = urllib.request.Request(f"{server.url}/metrics", method="HEAD")
    with urllib.request.urlopen(req, timeout=10) as resp:
        assert resp.status == 200 and resp.read() == b""


def test_the_control_loop_feeds_the_metrics_through_the_sink(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served
    config = still_fakes(Config())
    fake = FakeClock()
    pv, grid, inv = FakeMeter(fake, 1000.0), FakeMeter(fake, 500.0), FakeInverter(fake, soc=0.3)
    loop = ControlLoop(
        config, pv_meter=pv, grid_meter=grid, inverter=inv, clock=fake, sinks=[MetricsSink(metrics, health)]
    )
    asyncio.run(loop.run(asyncio.Event(), max_cycles=12))
    s = scrape(server)
    assert value(s, "vrfb_ems_cycles_total") == 12
    assert value(s, "vrfb_ems_cycle_duration_seconds_count") == 12
    assert value(s, "vrfb_ems_soc_ratio") == pytest.approx(0.3)
    assert value(s, "vrfb_ems_pv_power_watts") == 1000.0
    assert value(s, "vrfb_ems_forecast_cloudy") == -1
    assert sum(v for _, v in s["vrfb_ems_mode"]) == 1
    assert get(f"{server.url}/healthz")[0] == 200


def test_device_error_kinds_from_fault_names() -> None:
    assert device_error_kinds(["grid-meter"]) == [("grid-meter", "error")]
    assert device_error_kinds(["pv-meter", "pv-meter:implausible", "pv-meter:frozen"]) == [
        ("pv-meter", "implausible"),
        ("pv-meter", "frozen"),
    ]
    assert device_error_kinds(["inverter:soc", "inverter-write", ""]) == [
        ("inverter", "soc"),
        ("inverter", "write"),
    ]


def test_two_metric_sets_do_not_share_state() -> None:
    a, b = Metrics(), Metrics()
    a.overruns.inc()
    assert b.overruns._value.get() == 0  # each daemon (or test) has its own registry


def test_configuration_port_zero_is_off_and_a_taken_port_fails_loudly() -> None:
    metrics, health = Metrics(), Health()
    assert start_metrics_server(Observability(metrics_port=0), metrics, health) is None
    with MetricsServer(metrics, health, "127.0.0.1", 0) as first:
        taken = Observability(metrics_host="127.0.0.1", metrics_port=first.port)
        with pytest.raises(OSError, match=f"cannot serve /metrics on 127.0.0.1 port {first.port}"):
            start_metrics_server(taken, metrics, health)
    with pytest.raises(ValueError, match="max_age_s"):
        Health(max_age_s=0)
    assert max_age_for_period(2.0) == 10.0 and max_age_for_period(4.0) == 20.0
    assert Health.for_period(0.1).max_age_s == 10.0


def test_a_socket_passed_by_the_service_manager_is_served_under_the_same_loopback_rule() -> None:
    metrics, health = Metrics(), Health()
    with socket.socket() as s:  # bound and listening before the server exists, as systemd passes it
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        off = Observability(metrics_port=0)  # the configured port does not matter then
        server = start_metrics_server(off, metrics, health, sock=s)
        assert server is not None and server.port == port
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
                assert reply.status == 200 and b"vrfb_ems_" in reply.read()
        finally:
            server.close()
    with socket.socket() as wide:  # beyond loopback without allow_remote and a token: refused
        wide.bind(("0.0.0.0", 0))
        wide.listen()
        with pytest.raises(OSError, match=re.escape("bound to 0.0.0.0, beyond loopback")):
            start_metrics_server(Observability(), metrics, health, sock=wide)


def test_listen_fds_are_taken_only_when_they_are_this_process_s() -> None:
    from controller.daemon.systemd import listen_fds

    assert listen_fds({"LISTEN_PID": "42", "LISTEN_FDS": "1"}, pid=42) == [3]
    assert listen_fds({"LISTEN_PID": "42", "LISTEN_FDS": "2"}, pid=42) == [3, 4]
    assert listen_fds({"LISTEN_PID": "41", "LISTEN_FDS": "1"}, pid=42) == []  # inherited from a parent
    assert listen_fds({"LISTEN_FDS": "1"}, pid=42) == []
    assert listen_fds({"LISTEN_PID": "42", "LISTEN_FDS": "x"}, pid=42) == []
    assert listen_fds({}, pid=42) == []


def test_energy_counters_integrate_each_record_until_the_next_and_skip_missing_and_gaps(
    served: tuple[Metrics, Health, Clock, MetricsServer],
) -> None:
    metrics, health, clock, server = served
    sink = MetricsSink(metrics, health)
    t0 = 1_514_808_000.0
    # 2 s steps; then a missing PV reading; then a 600 s gap (counted as one 2 s period); then the end
    rows = [
        record(t_utc=t0, pv_w=3000.0, load_w=1000.0, grid_w=-500.0, battery_w=-1500.0),
        record(t_utc=t0 + 2.0, pv_w=0.0, load_w=1000.0, grid_w=200.0, battery_w=800.0),
        record(t_utc=t0 + 4.0, pv_w=None, load_w=None, grid_w=200.0, battery_w=800.0),
        record(t_utc=t0 + 6.0, pv_w=-20.0, load_w=500.0, grid_w=520.0, battery_w=0.0),
        record(t_utc=t0 + 606.0, pv_w=100.0, load_w=100.0, grid_w=0.0, battery_w=0.0),
    ]
    for row in rows:
        sink.cycle(row, None)
    s = scrape(server)

    def joules(flow: str) -> float:
        return value(s, "vrfb_ems_energy_joules_total", flow=flow)

    assert joules("pv") == 3000.0 * 2  # the missing row adds nothing; negative PV is load
    assert joules("load") == 1000.0 * 2 + 1000.0 * 2 + (500.0 + 20.0) * 2
    assert joules("battery_charge") == 1500.0 * 2
    assert joules("battery_discharge") == 800.0 * 2
    assert joules("grid_import") == 200.0 * 2 + 520.0 * 2  # load - pv - battery
    assert joules("grid_export") == 500.0 * 2
    assert metrics.energy_totals_j()["grid_export"] == 1000.0


ROOT = Path(__file__).resolve().parents[1]
GRAFANA = ROOT / "deploy" / "grafana"


def exported_names() -> set[str]:
    """Every sample name the daemon's registry exports once the loop and its parts are bound."""

    class Stats:
        queue_length, dropped_rows, written_rows, failing = 0, 0, 0, False

    metrics, health = Metrics(), Health()
    metrics.bind_telemetry(Stats())
    metrics.bind_health(health)
    sink = MetricsSink(metrics, health)
    sink.cycle(record(), None)
    sink.cycle(record(t_utc=1_514_808_002.0, faults=("grid-meter",)), None)  # device errors appear with one
    text = metrics.exposition()[0].decode()
    return {s.name for family in text_string_to_metric_families(text) for s in family.samples}


def dashboard_queries(node: Any) -> list[str]:
    if isinstance(node, dict):
        found = [v for k, v in node.items() if k in ("expr", "definition") and isinstance(v, str)]
        query = node.get("query")
        if isinstance(query, dict) and isinstance(query.get("query"), str):
            found.append(query["query"])
        return found + [q for k, v in node.items() for q in dashboard_queries(v)]
    if isinstance(node, list):
        return [q for v in node for q in dashboard_queries(v)]
    return []


def test_every_query_of_the_grafana_dashboard_names_a_metric_the_daemon_exports() -> None:
    dashboard = json.loads((GRAFANA / "vrfb-ems-dashboard.json").read_text(encoding="utf-8"))
    queries = dashboard_queries(dashboard)
    assert len(queries) >= 20
    exported = exported_names()
    named = {q: set(re.findall(r"\b(vrfb_ems_[a-z0-9_]+)\b", q)) for q in queries}
    assert all(named.values()), [q for q, names in named.items() if not names]
    unknown = sorted({n for names in named.values() for n in names} - exported)
    assert unknown == []
    assert any("vrfb_ems_energy_joules_total" in q and "increase" in q for q in queries), "kWh per day"


def test_the_prometheus_scrape_example_targets_the_default_endpoint() -> None:
    doc = yaml.safe_load((GRAFANA / "prometheus-scrape.yml").read_text(encoding="utf-8"))
    [job] = doc["scrape_configs"]
    default = Observability()
    assert job["metrics_path"] == "/metrics"
    assert job["static_configs"][0]["targets"] == [f"{default.metrics_host}:{default.metrics_port}"]


def test_a_watched_part_that_fails_makes_the_health_degraded_and_names_it() -> None:
    from controller.daemon.metrics import Health

    failing: list[str | None] = ["OperationalError: database or disk is full"]
    health = Health(10.0, clock=lambda: 100.0)
    health.watch("telemetry", lambda: failing[0])
    health.cycle_done(100.0)
    code, body = health.report()
    assert code == 503 and body["status"] == "degraded"
    assert body["degraded"] == {"telemetry": "OperationalError: database or disk is full"}
    failing[0] = None  # space came back
    code, body = health.report()
    assert code == 200 and body["status"] == "ok" and body["degraded"] == {}
