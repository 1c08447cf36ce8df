"""The cost in kpis.json: `vrfb-ems simulate --config` with the two example tariffs end to end, its cost
equal to one computed here from the written time series (grid power x 2 s x the period's price, the
periods from the facts' tables with pandas' time zones: not the project's cost code); the accumulator's
arithmetic on series whose cost is known; telemetry priced with the tariff the daemon recorded."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from config import Config, load_config
from config.tariff import Tariff
from controller.cli import main
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import TelemetryWriter, config_meta, read_cycles, read_meta
from controller.tariff import CostAccumulator, TariffCalendar, cost_of
from controller.tariff.cost import add_costs
from controller.telemetry_kpis import format_kpis, telemetry_kpis
from tests.test_tariff_calendar import WEEKLY
from tests.test_tariff_config import BI_DAILY, TRI_WEEKLY

STRATEGIES = ("scm", "scm-rr", "scm-rr-wf")
TOLERANCE = 1e-3  # the acceptance: within 0.1 %


def bi_daily_prices(local: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Vazio 22:00-08:00 every day (the brief's and the facts' table)."""
    hour = local.dt.hour.to_numpy()
    vazio = (hour >= 22) | (hour < 8)
    return np.where(vazio, 0.0958, 0.1815), np.where(vazio, "vazio", "fora_vazio")


def tri_weekly_prices(local: pd.Series, utc: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """The weekly cycle of the facts' table: the day of the week, and summer = the clock an hour ahead."""
    price = {"ponta": 0.2336, "cheias": 0.1710, "vazio": 0.1073}
    summer = (local.dt.tz_localize(None) - utc.dt.tz_localize(None)).dt.total_seconds().to_numpy() > 0
    wall = local.dt.strftime("%H:%M").to_numpy()
    weekday = local.dt.day_of_week.to_numpy()
    names = np.empty(len(local), dtype=object)
    for i, (w, d, s) in enumerate(zip(wall, weekday, summer, strict=True)):
        kind = "weekday" if d < 5 else ("sat" if d == 5 else "sun")
        for lo, hi, period in WEEKLY[(kind, "summer" if s else "winter")]:
            if lo <= w < hi or (hi == "24:00" and w >= lo):
                names[i] = period
                break
    return np.array([price[p] for p in names]), names.astype(str)


def independent_cost(path: Path, prices: Any) -> dict[str, Any]:
    ts = pq.read_table(path).to_pandas()
    utc = pd.Series(pd.to_datetime(ts["t_utc"].to_numpy(), unit="s", utc=True))
    local = utc.dt.tz_convert("Europe/Lisbon")
    price, names = prices(local) if prices is bi_daily_prices else prices(local, utc)
    step_s = float(np.median(np.diff(ts["t_utc"].to_numpy())))
    assert step_s == 2.0
    grid = ts["grid_w"].to_numpy(np.float64)
    kwh = grid * step_s / 3.6e6
    nb_kwh = (ts["load_w"].to_numpy(np.float64) - ts["pv_w"].to_numpy(np.float64)) * step_s / 3.6e6
    imp = np.clip(kwh, 0, None) * price  # export earns 0 in both examples
    by_period = {p: float(imp[names == p].sum()) for p in np.unique(names)}
    return {"import_eur": float(imp.sum()), "no_battery_eur": float((np.clip(nb_kwh, 0, None) * price).sum()),
            "import_kwh": float(np.clip(kwh, 0, None).sum()), "by_period": by_period}  # fmt: skip


@pytest.mark.parametrize(("config", "prices"), [(BI_DAILY, bi_daily_prices), (TRI_WEEKLY, tri_weekly_prices)])
def test_simulate_with_an_example_tariff_the_cost_equals_the_time_series_priced_independently(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: Path, prices: Any
) -> None:
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(config), "--out", str(out), "--no-plots"]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "kpis.json").read_text(encoding="utf-8"))
    assert set(doc) == set(STRATEGIES)
    totals = []
    for name in STRATEGIES:
        cost = doc[name]["cost"]
        mine = independent_cost(out / f"timeseries-{name}.parquet", prices)
        assert cost["export_eur"] == 0.0 and cost["standing_eur"] == 0.0
        assert cost["total_eur"] == pytest.approx(cost["import_eur"] - cost["export_eur"])
        for key in ("import_eur", "no_battery_eur", "import_kwh"):
            assert math.isclose(cost[key], mine[key], rel_tol=TOLERANCE), (name, key, cost[key], mine[key])
        assert set(cost["by_period"]) == set(mine["by_period"])
        for period, eur in mine["by_period"].items():
            assert math.isclose(cost["by_period"][period]["total_eur"], eur, rel_tol=TOLERANCE), period
        assert cost["steps"] == 302_400 and cost["steps_unpriced"] == 0 and cost["steps_missing"] == 0
        totals.append(cost["total_eur"])
    nb = {doc[n]["cost"]["no_battery_eur"] for n in STRATEGIES}
    assert len({round(x, 9) for x in nb}) == 1, "the same load and PV in every strategy"
    assert all(t < next(iter(nb)) for t in totals), "the battery saves in every strategy"
    assert "cost [EUR]" in printed and "no battery" in printed and "energy cost" in printed
    table = printed[printed.index("cost [EUR]") :]
    assert f"{totals[0]:.2f}" in table.splitlines()[2]


def test_without_a_tariff_kpis_json_and_the_summary_have_no_cost(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    args = ["simulate", "--out", str(out), "--no-plots", "--strategy", "scm", "--timeseries", "none",
            "--start", "2018-01-03T00:00:00Z", "--end", "2018-01-04T00:00:00Z"]  # fmt: skip
    assert main(args) == 0
    assert "cost" not in json.loads((out / "kpis.json").read_text(encoding="utf-8"))["scm"]
    assert "cost [" not in capsys.readouterr().out


FLAT = Tariff.model_validate({"schedules": [
    {"type": "flat", "import_eur_per_kwh": 0.2, "export_eur_per_kwh": 0.05, "standing_eur_per_day": 0.36},
]})  # fmt: skip


def test_the_accumulator_on_series_whose_cost_is_known() -> None:
    t = 1_767_225_600.0 + 2.0 * np.arange(3600)  # 2026-01-01 00:00 UTC, two hours at 2 s
    grid = np.where(np.arange(3600) < 1800, 1000.0, -500.0)  # 1 kWh in, then 0.5 kWh out
    nb = np.full(3600, 800.0)  # 1.6 kWh in without the battery
    cost = cost_of(FLAT, "Europe/Lisbon", t, grid, 2.0, no_battery_w=nb)
    assert cost["import_kwh"] == pytest.approx(1.0) and cost["export_kwh"] == pytest.approx(0.5)
    assert cost["import_eur"] == pytest.approx(0.2) and cost["export_eur"] == pytest.approx(0.025)
    assert cost["total_eur"] == pytest.approx(0.175)
    assert cost["standing_eur"] == pytest.approx(0.36 / 12), "two hours of 0.36 EUR/day, apart"
    assert cost["no_battery_eur"] == pytest.approx(0.32) and cost["savings_eur"] == pytest.approx(0.145)
    assert cost["by_period"] == {"flat": pytest.approx({"import_kwh": 1.0, "export_kwh": 0.5, "import_eur": 0.2,
                                                        "export_eur": 0.025, "total_eur": 0.175,
                                                        "no_battery_eur": 0.32})}  # fmt: skip
    # in chunks, one step at a time, or halves added up: the same
    cal = TariffCalendar(FLAT, "Europe/Lisbon")
    chunked, stepped = CostAccumulator(cal), CostAccumulator(cal)
    for lo in range(0, 3600, 1000):
        chunked.add(t[lo : lo + 1000], grid[lo : lo + 1000], 2.0, no_battery_w=nb[lo : lo + 1000])
    codes = cal.lookup(t)
    for i in range(3600):
        stepped.add_step(int(codes[i]), float(grid[i]), 2.0, float(nb[i]))
    halves = add_costs(cost_of(FLAT, "Europe/Lisbon", t[:1800], grid[:1800], 2.0, no_battery_w=nb[:1800]),
                       cost_of(FLAT, "Europe/Lisbon", t[1800:], grid[1800:], 2.0, no_battery_w=nb[1800:]))  # fmt: skip
    for other in (chunked.result(), stepped.result(), halves):
        for key in ("total_eur", "import_eur", "export_eur", "standing_eur", "no_battery_eur", "steps"):
            assert other[key] == pytest.approx(cost[key], rel=1e-12), key


def test_missing_steps_and_steps_before_the_first_schedule_are_counted_apart() -> None:
    dated = Tariff.model_validate(
        {"schedules": [{"from": "2026-01-02", "type": "flat", "import_eur_per_kwh": 0.2}]}
    )
    t = 1_767_312_000.0 - 3600.0 + 2.0 * np.arange(3600)  # 2026-01-01 23:00 UTC (Lisbon: UTC), two hours
    grid = np.full(3600, 1000.0)
    grid[2000:2100] = np.nan  # a hundred cycles without a grid reading
    cost = cost_of(dated, "Europe/Lisbon", t, grid, 2.0)
    assert cost["steps_unpriced"] == 1800 and cost["unpriced_kwh"]["import"] == pytest.approx(1.0)
    assert cost["steps_missing"] == 100 and cost["steps"] == 1700
    assert cost["import_kwh"] == pytest.approx(1700 * 2.0 * 1000.0 / 3.6e6)
    assert cost["import_eur"] == pytest.approx(0.2 * cost["import_kwh"])


def records(n: int, t0: float) -> list[CycleRecord]:
    """Cycles every 2 s across 22:00 local (January: UTC), PV 0, the battery idle: the grid carries the load."""
    load = 600.0 + 400.0 * np.sin(np.arange(n) / 300.0)
    return [CycleRecord(t_utc=t0 + 2.0 * i, pv_w=0.0, load_w=float(load[i]), grid_w=float(load[i]),
                        battery_cmd_w=0.0, battery_w=0.0, soc=0.5, mode="scm", strategy="scm")
            for i in range(n)]  # fmt: skip


def test_telemetry_is_priced_with_the_tariff_the_daemon_recorded(tmp_path: Path) -> None:
    cfg = load_config(BI_DAILY)
    db = tmp_path / "telemetry.sqlite"
    t0 = 1_514_930_400.0  # 2018-01-02 22:00 UTC = local: vazio from here on
    rows = records(3600, t0 - 3600.0)  # 21:00 .. 23:00
    with TelemetryWriter(db, meta=config_meta(cfg), retention_days=None, batch_rows=5000) as writer:
        for r in rows:
            assert writer.append(r)
        assert writer.flush(timeout_s=60.0)
    meta = read_meta(db)
    result = telemetry_kpis(read_cycles(db), meta)
    cost = result["cost"]
    load = np.array([r.load_w for r in rows])
    fora, vazio = load[:1800].sum() * 2.0 / 3.6e6, load[1800:].sum() * 2.0 / 3.6e6
    assert cost["by_period"]["fora_vazio"]["import_eur"] == pytest.approx(fora * 0.1815, rel=1e-9)
    assert cost["by_period"]["vazio"]["import_eur"] == pytest.approx(vazio * 0.0958, rel=1e-9)
    assert cost["no_battery_eur"] == pytest.approx(cost["total_eur"], rel=1e-9), "the battery was idle"
    table = format_kpis(result, str(db))
    assert f"energy {cost['total_eur']:.2f} = import" in table and "fora_vazio" in table
    # a damaged entry: the KPIs are there, the cost says why it is not
    damaged = telemetry_kpis(read_cycles(db), {**meta, "tariff": meta["tariff"].replace("0.1815", "233.6")})
    assert damaged["SCR"] == result["SCR"] and damaged["energy_wh"] == result["energy_wh"]
    assert damaged["cost"]["error"].startswith("the tariff recorded with the telemetry cannot be read")
    assert "cost: not computed" in format_kpis(damaged, str(db))
    # without a tariff recorded: no cost entry, as before
    assert "cost" not in telemetry_kpis(read_cycles(db), {**meta, "tariff": ""})
    assert "cost" not in telemetry_kpis(read_cycles(db), config_meta(Config()))
