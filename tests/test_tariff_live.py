"""A daemon with a tariff, end to end: `vrfb-ems run` as a process against the software plant (stepped, in
this process) across 08:00, when the bi-horário daily cycle leaves vazio. Its /metrics shows the cost by
period, its live page (in headless Chromium, where one can be had) today's cost and the price in force,
its daily summary line the cost of the run, all equal to what `vrfb-ems kpi` computes from its telemetry.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import re
import subprocess
import sys
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from config import Config
from simulator.plant import Plant
from tests.browser import Browser, browser_unusable, find_chromium
from tests.ipma_server import IpmaServer
from tests.ports import listening_socket
from tests.test_daemon import config_doc, daemon, ipma_document, wait_for, write_yaml
from tests.test_tariff_config import BI_DAILY

pytestmark = pytest.mark.slow  # real processes: left out by `tasks.py test --fast`

START = dt.datetime(2018, 1, 2, 7, 59, tzinfo=dt.UTC)  # Lisbon is on UTC in January: a minute of vazio
CHROMIUM = find_chromium()


def get(port: int, path: str) -> bytes:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as reply:
        body: bytes = reply.read()
        return body


def healthy(port: int) -> bool:
    try:
        get(port, "/healthz")
        return True
    except OSError:
        return False


def cost_counters(text: str) -> dict[tuple[str, str], float]:
    return {
        (s.labels["period"], s.labels["direction"]): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "vrfb_ems_cost_eur_total"
    }


def page_cost(port: int) -> dict[str, Any] | None:
    """The page's cost card as Chromium shows it; None where no browser can be had."""
    if CHROMIUM is None or browser_unusable(CHROMIUM) is not None:
        return None
    with Browser(CHROMIUM, width=1280, height=900) as browser:
        browser.open(f"http://127.0.0.1:{port}/")
        browser.wait_for("document.getElementById('cost').dataset.value", timeout_s=60)
        seen: dict[str, Any] = browser.evaluate(
            "({text: document.getElementById('cost').textContent, value: document.getElementById('cost')"
            ".dataset.value, sub: document.getElementById('cost-sub').textContent})"
        )
        return seen


async def test_a_daemon_prices_its_grid_exchange_on_metrics_page_and_summary(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    ipma_server.daily(ipma_document())
    data = tmp_path / "data"
    tariff = yaml.safe_load(BI_DAILY.read_text(encoding="utf-8"))["tariff"]
    async with Plant(Config(), "stepped", start=START, meters_port=0, inverter_port=0,
                     control_port=0) as plant, contextlib.AsyncExitStack() as stack:  # fmt: skip
        listen = stack.enter_context(listening_socket())
        port = listen.getsockname()[1]
        doc = config_doc(plant, data, ipma_server.base_url, "scm")
        doc["observability"]["metrics_port"] = port
        doc["battery"]["soc_min"] = 0.35  # the plant's SOC (0.30) is below it: the grid carries the load
        doc["tariff"] = tariff
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log", listen=listen) as d:
            await wait_for("two minutes of plant time", lambda: plant.state.tick >= 60, d)
            await wait_for("the endpoint", lambda: healthy(port), d)
            metrics = (await asyncio.to_thread(get, port, "/metrics")).decode()
            now = json.loads(await asyncio.to_thread(get, port, "/api/now"))
            shown = await asyncio.to_thread(page_cost, port)
            assert await d.stop() == 0, d.log_text()
    cmd = [sys.executable, "-m", "controller.cli", "kpi", "--db", str(data / "telemetry.sqlite")]
    kpi = await asyncio.to_thread(
        subprocess.run, cmd, capture_output=True, text=True, timeout=120, check=False
    )
    assert kpi.returncode == 0, kpi.stderr
    cost = json.loads(kpi.stdout)["cost"]
    assert "cost [EUR] (ERSE BTN bi-horário" in kpi.stderr
    counters = cost_counters(metrics)
    assert set(counters) == {(p, d) for p in ("fora_vazio", "vazio") for d in ("import", "export")}
    # the minute of vazio was over at the scrape: its counter is the telemetry's cost of it
    assert counters[("vazio", "import")] > 0
    assert counters[("vazio", "import")] == pytest.approx(cost["by_period"]["vazio"]["import_eur"], rel=1e-9)
    assert 0 < counters[("fora_vazio", "import")] <= cost["by_period"]["fora_vazio"]["import_eur"]
    today = now["cost"]
    assert today["day"] == "2018-01-02" and today["period_now"] == "fora_vazio"
    assert today["import_price_now"] == 0.1815 and today["total_eur"] > 0
    (summary,) = d.events("daily_summary")
    assert summary["cost"]["total_eur"] == pytest.approx(cost["total_eur"], abs=2e-4)
    assert summary["cost"]["by_period"]["vazio"] == pytest.approx(
        cost["by_period"]["vazio"]["total_eur"], abs=2e-4
    )
    if shown is not None:
        assert re.fullmatch(r"\d+\.\d\d EUR", shown["text"]), shown
        assert shown["sub"].startswith("now fora_vazio 0.1815 EUR/kWh · no battery "), shown
        assert float(shown["value"]) > 0
