"""The cost in the daemon: /metrics (``vrfb_ems_cost_eur_total{period,direction}``), the live page's today
so far (/api/now) and the daily summary line, counted from the cycle records as `vrfb-ems kpi` prices the
telemetry rows, and nothing of it without a tariff. The real parts: the daemon's metrics, page and event
log fed with records, the telemetry writer, the Prometheus text parser."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from structlog.testing import capture_logs

from config import Config, load_config
from controller.daemon.cost import CostMeter
from controller.daemon.events import EventLog
from controller.daemon.metrics import Health, Metrics, MetricsSink
from controller.daemon.page import make_page
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import TelemetryWriter, config_meta, read_cycles
from controller.telemetry_kpis import telemetry_kpis
from tests.test_tariff_config import BI_DAILY

T_2150 = 1_514_929_800.0  # 2018-01-02 21:50 local (Lisbon is on UTC in January): fora de vazio until 22:00


class NoDecisions:
    def decision_for(self, date: Any) -> None:
        return None


def cycles() -> list[CycleRecord]:
    """2 s cycles from 21:50 to 22:10 with a missing grid reading and a 10 min gap, then on to 00:02 (the
    next local day): the load from the grid, some PV exported, the battery charging or discharging."""
    t = np.concatenate([T_2150 + 2.0 * np.arange(600), T_2150 + 1800.0 + 2.0 * np.arange(3660)])
    i = np.arange(t.size)
    pv = np.where((i % 900 >= 150) & (i % 900 < 300), 1500.0, 0.0)
    load = 700.0 + 300.0 * np.sin(i / 120.0)
    bat = np.where(i % 700 < 200, -400.0, 250.0)
    grid = load - pv - bat
    out = []
    for k in range(t.size):
        missing = 100 <= k < 110
        out.append(CycleRecord(
            t_utc=float(t[k]), pv_w=float(pv[k]), load_w=None if missing else float(load[k]),
            grid_w=None if missing else float(grid[k]), battery_cmd_w=float(bat[k]), battery_w=float(bat[k]),
            soc=0.5, mode="scm", reason="none", strategy="scm", cycle_ms=1.0,
        ))  # fmt: skip
    return out


def samples(metrics: Metrics) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    text = metrics.exposition()[0].decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def run(config: Config, records: list[CycleRecord], db: Path) -> tuple[Metrics, Any, list[dict[str, Any]]]:
    """The records through the daemon's sinks (metrics, page, events) and its telemetry writer."""
    metrics, health = Metrics(period_s=2.0), Health()
    page = make_page(config, db, NoDecisions(), metrics, health)
    sinks = [MetricsSink(metrics, health), page.view]
    events = EventLog(config)
    with capture_logs() as logs, TelemetryWriter(db, meta=config_meta(config), retention_days=None,
                                                 batch_rows=5000) as writer:  # fmt: skip
        for r in records:
            assert writer.append(r)
            for sink in sinks:
                sink.cycle(r, None)  # type: ignore[arg-type]  # the loop's sinks take no decision here
            events.cycle(r, None)
        assert writer.flush(timeout_s=60.0)
        now = page.view.now()
        metrics.finish_energy()
        events.close()
    page.close()
    return metrics, now, [e for e in logs if e["event"] == "daily_summary"]


def test_metrics_page_and_daily_summary_count_the_cost_as_the_telemetry_is_priced(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"  # the example, with export earning 0.05 EUR/kWh
    path.write_text(
        BI_DAILY.read_text(encoding="utf-8").replace("export_eur_per_kwh: 0.0", "export_eur_per_kwh: 0.05")
    )
    config = load_config(path)
    db = tmp_path / "telemetry.sqlite"
    metrics, now, summaries = run(config, cycles(), db)
    got = samples(metrics)
    kpi = telemetry_kpis(read_cycles(db), {**config_meta(config), "schema_version": "1"})["cost"]
    for period in ("vazio", "fora_vazio"):
        for direction in ("import", "export"):
            counter = got[("vrfb_ems_cost_eur_total", (("direction", direction), ("period", period)))]
            assert counter == pytest.approx(kpi["by_period"][period][f"{direction}_eur"], rel=1e-9, abs=1e-12)
            assert counter > 0, (period, direction)
    nb = sum(got[("vrfb_ems_cost_no_battery_eur_total", (("direction", "import"), ("period", p)))]
             - got[("vrfb_ems_cost_no_battery_eur_total", (("direction", "export"), ("period", p)))]
             for p in ("vazio", "fora_vazio"))  # fmt: skip
    assert nb == pytest.approx(kpi["no_battery_eur"], rel=1e-9)
    assert got[("vrfb_ems_tariff_price_eur_per_kwh", (("direction", "import"),))] == 0.0958
    assert got[("vrfb_ems_tariff_period", (("period", "vazio"),))] == 1.0
    # the daily summaries: 2 January to midnight, then 3 January so far; together the telemetry's cost
    assert [s["day"] for s in summaries] == ["2018-01-02", "2018-01-03"]
    days = [s["cost"] for s in summaries]
    assert sum(d["total_eur"] for d in days) == pytest.approx(kpi["total_eur"], abs=2e-4)
    assert set(days[0]["by_period"]) == {"vazio", "fora_vazio"} and days[1]["by_period"]["fora_vazio"] == 0.0
    # the page: today (3 January) so far, and the price in force
    cost = now["cost"]
    assert cost["day"] == "2018-01-03" and cost["period_now"] == "vazio"
    assert (cost["import_price_now"], cost["export_price_now"]) == (0.0958, 0.05)
    assert cost["total_eur"] == pytest.approx(days[1]["total_eur"], abs=2e-4)
    assert config.tariff is not None and cost["tariff"] == config.tariff.name


def test_without_a_tariff_the_daemon_shows_no_cost(tmp_path: Path) -> None:
    metrics, now, summaries = run(Config(), cycles()[:100], tmp_path / "telemetry.sqlite")
    assert not any(name.startswith(("vrfb_ems_cost", "vrfb_ems_tariff")) for name, _ in samples(metrics))
    assert now["cost"] is None
    assert summaries and all("cost" not in s for s in summaries)


def test_a_restart_neither_loses_nor_doubles_the_days_cost(tmp_path: Path) -> None:
    """Stopped 30 s after midnight and started again 2 min later on the same telemetry file: the page's
    cost today is that of all of today's rows, as `vrfb-ems kpi` prices them; /metrics counts this run's."""
    config = load_config(BI_DAILY)
    db = tmp_path / "telemetry.sqlite"
    records = cycles()
    midnight = T_2150 + 7800.0  # 2018-01-03 00:00 local
    cut = next(k for k, r in enumerate(records) if r.t_utc >= midnight + 30.0)
    later = [dataclasses.replace(r, t_utc=r.t_utc + 120.0) for r in records[cut:]]
    run(config, records[:cut], db)
    metrics, now, _ = run(config, later, db)
    meta = {**config_meta(config), "schema_version": "1"}
    today = telemetry_kpis(read_cycles(db, start=midnight), meta)["cost"]
    assert now["cost"]["day"] == "2018-01-03"
    assert now["cost"]["total_eur"] == pytest.approx(today["total_eur"], abs=1e-4)
    assert now["cost"]["no_battery_eur"] == pytest.approx(today["no_battery_eur"], abs=1e-4)
    this_run = telemetry_kpis(read_cycles(db, start=later[0].t_utc), meta)["cost"]
    counted = samples(metrics)[("vrfb_ems_cost_eur_total", (("direction", "import"), ("period", "vazio")))]
    assert counted == pytest.approx(this_run["by_period"]["vazio"]["import_eur"], rel=1e-9)
    earlier = telemetry_kpis(read_cycles(db, start=midnight, end=later[0].t_utc), meta)["cost"]
    assert earlier["total_eur"] > 0  # the earlier run's part of today: the page has it, the counters not
    assert today["total_eur"] == pytest.approx(earlier["total_eur"] + this_run["total_eur"], rel=1e-9)


def test_an_unreadable_telemetry_file_starts_today_with_this_run(tmp_path: Path) -> None:
    db = tmp_path / "telemetry.sqlite"
    db.write_bytes(b"not a database" * 100)
    meter = CostMeter(load_config(BI_DAILY), db)
    with capture_logs() as logs:
        for r in cycles()[:20]:
            meter.cycle(r)
    assert [e["event"] for e in logs] == ["cost_resume_failed"]
    assert meter.today()["total_eur"] > 0
