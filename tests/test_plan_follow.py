"""Strategy scm-rr-plan: the core following a plan's guidance, what the loop takes of a plan, the load
forecast, and the offline backtest with its fallback."""

from __future__ import annotations

import datetime as dt
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from config.loader import load_config
from config.schema import Battery, RampControl, Setpoints, Site, Strategy
from controller.decision import CoreState, Decision, Measurements, Mode, Reason, decide, setpoint_record
from controller.planner.follow import NO_PLAN, FollowedPlan, Guidance, apply
from controller.planner.load import LoadHistory
from controller.planner.plan import Plan
from controller.tariff.calendar import TariffCalendar

ROOT = Path(__file__).resolve().parents[1]
BI_DAILY = ROOT / "config" / "examples" / "tariff-pt-bi-daily.yaml"
DAY0 = 17532  # 2018-01-01, a Monday... and a public holiday in Portugal
SPACED_S = 60.0  # cycles this far apart are independent (no ramp between them)


def t_local(hh: int, mm: int = 0, day: int = 1) -> float:
    return (DAY0 + day) * 86400.0 + hh * 3600 + mm * 60


def plan_sp(guidance: Guidance) -> Any:
    setpoints = Setpoints(strategy=Strategy.SCM_RR_PLAN, ramp_control=RampControl(soc_reserve=0.05))
    sp = setpoint_record(setpoints, Battery(), Site())
    apply(sp, guidance)
    return sp


def one(sp: Any, pv: float, load: float, soc: float, t: float, cloudy: bool | None = None) -> Decision:
    return decide(Measurements(pv, load, soc), CoreState.fresh(64), sp, t, cloudy)


# --- the core ------------------------------------------------------------------------------------------


def test_a_plan_floor_holds_the_battery_and_scm_spends_above_it() -> None:
    sp = plan_sp(Guidance(floor_soc=0.40, charge_w=0.0, charge_soc=0.40))
    held = one(sp, pv=0.0, load=1200.0, soc=0.40, t=t_local(23))
    assert (held.command_w, held.mode, held.reason) == (0.0, Mode.SCM, Reason.PLAN_HOLD)
    spent = one(sp, pv=0.0, load=1200.0, soc=0.45, t=t_local(23))
    assert (spent.command_w, spent.mode, spent.reason) == (1200.0, Mode.SCM, Reason.NONE)
    stored = one(sp, pv=3000.0, load=1000.0, soc=0.40, t=t_local(12))  # a floor never refuses a charge
    assert (stored.command_w, stored.mode) == (-2000.0, Mode.SCM)


def test_the_floor_holds_under_the_papers_ramp_method_too() -> None:
    setpoints = Setpoints(strategy=Strategy.SCM_RR_PLAN, ramp_control=RampControl(method="paper"))
    sp = setpoint_record(setpoints, Battery(), Site())
    apply(sp, Guidance(floor_soc=0.40, charge_w=0.0, charge_soc=0.40))
    held = one(sp, pv=0.0, load=1200.0, soc=0.40, t=t_local(23))
    assert (held.command_w, held.mode, held.reason) == (0.0, Mode.SCM, Reason.PLAN_HOLD)
    assert one(sp, pv=0.0, load=1200.0, soc=0.45, t=t_local(23)).command_w == 1200.0


def test_a_planned_grid_charge_adds_to_the_surplus_and_stops_at_its_soc() -> None:
    sp = plan_sp(Guidance(floor_soc=0.30, charge_w=2000.0, charge_soc=0.35))
    night = one(sp, pv=0.0, load=800.0, soc=0.30, t=t_local(3))
    assert (night.command_w, night.mode) == (-2000.0, Mode.PLAN_CHARGE)
    sunny = one(sp, pv=2500.0, load=1000.0, soc=0.30, t=t_local(11))
    assert (sunny.command_w, sunny.mode) == (-3500.0, Mode.PLAN_CHARGE)
    reached = one(sp, pv=0.0, load=800.0, soc=0.35, t=t_local(3))
    assert (reached.command_w, reached.mode, reached.reason) == (800.0, Mode.SCM, Reason.NONE)


def test_without_a_plan_the_paper_rule_charges_on_a_cloudy_night() -> None:
    sp = plan_sp(NO_PLAN)
    state = CoreState.fresh(64)
    armed = decide(Measurements(0.0, 500.0, 0.3), state, sp, t_local(1, 30), True)  # the decision time
    charging = decide(Measurements(0.0, 500.0, 0.3), armed.state, sp, t_local(2, 30), True)
    assert charging.mode == Mode.NIGHT_CHARGE and charging.command_w < 0
    apply(sp, Guidance(0.3, 0.0, 0.3))  # a plan arrives: it decides, the paper's charge rests
    planned = decide(Measurements(0.0, 500.0, 0.3), charging.state, sp, t_local(2, 30) + SPACED_S, True)
    assert (planned.mode, planned.reason, planned.command_w) == (Mode.SCM, Reason.PLAN_HOLD, 0.0)
    apply(sp, NO_PLAN)  # and lapses: the paper's charge takes over at once, the same night
    lapsed = decide(Measurements(0.0, 500.0, 0.3), planned.state, sp, t_local(2, 30) + 2 * SPACED_S, True)
    assert lapsed.mode == Mode.NIGHT_CHARGE


def test_guidance_is_written_into_either_form_of_the_record() -> None:
    from controller.decision import plain

    record = setpoint_record(Setpoints(strategy=Strategy.SCM_RR_PLAN), Battery(), Site())
    assert math.isnan(record[0].plan_floor_soc)  # no plan until one is applied
    as_list = plain(record)
    for sp in (record, as_list):
        apply(sp, Guidance(0.31, 1500.0, 0.4))
        row = sp[0]
        assert (float(row.plan_floor_soc), float(row.plan_charge_w), float(row.plan_charge_soc)) == (
            0.31,
            1500.0,
            0.4,
        )


# --- what the loop takes of a plan ---------------------------------------------------------------------


def plan_of(soc: list[float], grid_charge_w: list[float], soc_start: float = 0.5) -> Plan:
    n = len(soc)
    z = np.zeros(n)
    charge = np.array(grid_charge_w, dtype=float)
    return Plan(
        t_utc=1_514_764_800.0 + 900.0 * np.arange(n), step_s=900.0, soc_start=soc_start,
        charge_w=charge, discharge_w=z, import_w=charge, export_w=z, curtail_w=z,
        soc=np.array(soc, dtype=float), cost_eur=z, import_over_cap_w=z, export_over_cap_w=z,
        soc_outside_window=z, objective_eur=0.0, terminal_value_eur=0.0, solve_time_s=0.0, status="optimal",
    )  # fmt: skip


def test_the_floor_is_the_lowest_soc_ahead_within_the_price_period() -> None:
    # a cheap period (hold at 0.5, then charge), then a dear one (spend down to 0.3, then hold)
    plan = plan_of([0.5, 0.55, 0.45, 0.3, 0.3, 0.35], [0, 3000, 0, 0, 0, 0])
    price = np.array([0.1, 0.1, 0.2, 0.2, 0.2, 0.1])
    f = FollowedPlan.of(plan, price, grid_charge_min_w=100.0, efficient_charge_w=2500.0)
    assert f.floor_soc.tolist() == [0.5, 0.5, 0.3, 0.3, 0.3, 0.3]
    assert f.charge_w.tolist() == [0, 3000, 0, 0, 0, 0]
    assert f.at(float(plan.t_utc[1]) + 1).charge_soc == 0.55
    assert f.at(float(plan.t_utc[0]) - 1) is NO_PLAN and f.at(float(plan.t_utc[-1]) + 900.0) is NO_PLAN


def test_a_small_grid_charge_is_dropped_and_a_low_one_runs_at_the_efficient_power() -> None:
    plan = plan_of([0.5, 0.5, 0.52], [50, 0, 800])
    f = FollowedPlan.of(plan, np.full(3, 0.1), grid_charge_min_w=100.0, efficient_charge_w=2500.0)
    assert f.charge_w.tolist() == [0.0, 0.0, 2500.0]  # and it stops at the step's SOC (0.52)
    with pytest.raises(ValueError, match="2 prices"):
        FollowedPlan.of(plan, np.full(2, 0.1))


# --- the load forecast ---------------------------------------------------------------------------------


def test_the_load_forecast_takes_the_same_quarter_of_days_of_the_same_kind() -> None:
    cal = TariffCalendar(load_config(BI_DAILY).tariff, "Europe/Lisbon")  # type: ignore[arg-type]
    h = LoadHistory(700.0, "Europe/Lisbon", cal.is_holiday)

    def noon(day: int) -> float:
        return dt.datetime(2018, 1, day, 12, tzinfo=dt.UTC).timestamp()

    assert h.forecast(np.array([noon(1)])).tolist() == [700.0]  # nothing measured: the default
    for day, load in ((1, 300.0), (2, 1000.0), (3, 1200.0), (6, 500.0), (7, 400.0)):  # Mon 1st: holiday
        h.add_series(np.array([noon(day), noon(day) + 60.0]), np.array([load, math.nan]))
    got = h.forecast(np.array([noon(8), noon(13), noon(14)]))  # Monday, Saturday, Sunday
    assert got.tolist() == [1100.0, 500.0, 350.0]  # workdays 2, 3; Saturday 6; Sunday 7 and holiday 1
    only_workdays = LoadHistory(700.0, "Europe/Lisbon", cal.is_holiday)
    only_workdays.add(noon(2), 1000.0)
    assert only_workdays.forecast(np.array([noon(6), noon(6) + 3600.0])).tolist() == [1000.0, 1000.0]


def test_the_load_forecast_follows_the_local_clock_across_daylight_saving() -> None:
    h = LoadHistory(0.0, "Europe/Lisbon")
    before = dt.datetime(2018, 3, 24, 19, tzinfo=dt.UTC).timestamp()  # 19:00 local (WET)
    h.add(before, 2000.0)
    h.add(before + 3600.0, 500.0)
    after = dt.datetime(2018, 3, 25, 18, tzinfo=dt.UTC).timestamp()  # 19:00 local (WEST)
    assert h.forecast(np.array([after])).tolist() == [2000.0]


# --- the backtest --------------------------------------------------------------------------------------


def simulate(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "controller.cli", "simulate", "--no-plots", "--out", str(tmp_path), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False, cwd=ROOT)


@pytest.fixture(scope="module")
def two_days(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plan")
    done = simulate(out, "--config", str(BI_DAILY), "--strategy", "scm,scm-rr-plan", "--forecast", "oracle",
                    "--start", "2018-01-02T00:00:00Z", "--end", "2018-01-04T00:00:00Z")  # fmt: skip
    assert done.returncode == 0, done.stderr
    return out


def test_the_backtest_charges_from_the_grid_in_vazio_only_and_spends_it_outside(two_days: Path) -> None:
    ts = pd.read_parquet(two_days / "timeseries-scm-rr-plan.parquet")
    local = pd.to_datetime(ts.t_utc, unit="s", utc=True).dt.tz_convert("Europe/Lisbon")
    vazio = (local.dt.hour >= 22) | (local.dt.hour < 8)
    charging = ts["mode"] == int(Mode.PLAN_CHARGE)
    assert charging.sum() > 0 and not (charging & ~vazio).any()
    held = ts["mode"].eq(int(Mode.SCM)) & vazio & (ts.load_w > ts.pv_w)
    discharged_in_vazio = (ts.battery_w.clip(lower=0)[vazio]).sum() * 2.0 / 3600.0
    scm = pd.read_parquet(two_days / "timeseries-scm.parquet")
    scm_in_vazio = (scm.battery_w.clip(lower=0)[vazio]).sum() * 2.0 / 3600.0
    assert held.any() and discharged_in_vazio < 0.1 * max(scm_in_vazio, 1.0)
    kpis = json.loads((two_days / "kpis.json").read_text())
    plan = kpis["scm-rr-plan"]["meta"]["plan"]
    assert plan["plans"] == 2 * 96 and plan["failures"] == 0 and plan["steps_without_plan_pct"] == 0
    assert kpis["scm-rr-plan"]["cost"]["total_eur"] < kpis["scm"]["cost"]["total_eur"]


def test_the_plans_cost_is_the_metered_grid_times_the_price(two_days: Path) -> None:
    cfg = load_config(BI_DAILY)
    assert cfg.tariff is not None
    ts = pd.read_parquet(two_days / "timeseries-scm-rr-plan.parquet")
    local = pd.to_datetime(ts.t_utc, unit="s", utc=True).dt.tz_convert("Europe/Lisbon")
    hour = local.dt.hour
    price = np.where((hour >= 22) | (hour < 8), 0.0958, 0.1815)  # the example's periods, by hand
    independent = float((ts.grid_w.clip(lower=0) * 2.0 / 3.6e6 * price).sum())
    total = json.loads((two_days / "kpis.json").read_text())["scm-rr-plan"]["cost"]["total_eur"]
    assert total == pytest.approx(independent, rel=1e-3)


def test_a_plan_that_cannot_be_made_falls_back_to_the_paper_rule_and_the_run_goes_on(tmp_path: Path) -> None:
    # a tariff in force from the 3rd only: no plan can be priced on the 2nd
    text = BI_DAILY.read_text(encoding="utf-8").replace(
        "    - type: bi-horario", "    - from: 2018-01-03\n      type: bi-horario"
    )
    assert "from: 2018-01-03" in text
    cfg = tmp_path / "late-tariff.yaml"
    cfg.write_text(text, encoding="utf-8")
    done = simulate(tmp_path / "out", "--config", str(cfg), "--strategy", "scm-rr-plan", "--timeseries", "none",
                    "--start", "2018-01-02T00:00:00Z", "--end", "2018-01-03T12:00:00Z")  # fmt: skip
    assert done.returncode == 0, done.stderr
    plan = json.loads((tmp_path / "out" / "kpis.json").read_text())["scm-rr-plan"]["meta"]["plan"]
    assert plan["failures"] > 0 and "does not price the step" in plan["first_failure"]
    assert 0 < plan["steps_without_plan_pct"] < 100 and plan["plans"] > 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--strategy", "scm-rr-plan"), "needs a tariff"),
        (("--strategy", "scm-rr-plan", "--forecast", "crystal-ball"), "--forecast"),
        (("--strategy", "scm-rr-plan", "--forecast", "open-meteo"), "live API"),
    ],
)
def test_a_plan_backtest_that_cannot_run_says_so_in_one_line(
    tmp_path: Path, args: tuple[str, ...], message: str
) -> None:
    done = simulate(tmp_path, *args, "--timeseries", "none")
    assert done.returncode == 2 and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


def test_the_cost_per_day_adds_up_to_the_runs_cost(two_days: Path) -> None:
    days = pd.read_csv(two_days / "cost_per_day.csv")
    assert days["date"].tolist() == ["2018-01-02", "2018-01-03"]
    kpis = json.loads((two_days / "kpis.json").read_text())
    for name in ("scm", "scm-rr-plan"):
        cost = kpis[name]["cost"]
        assert days[f"{name}_eur"].sum() == pytest.approx(cost["total_eur"], abs=1e-3)
        assert cost["total_less_stored_eur"] == pytest.approx(cost["total_eur"] - cost["stored_change_eur"])


def test_the_whole_array_simulation_plans_too() -> None:
    """`simulator.engine.simulate` (the HIL's reference) plans scm-rr-plan as the daemon does, rather than
    running its fallback."""
    from simulator.engine import CloudyDays
    from simulator.engine import simulate as simulate_arrays
    from simulator.profiles import Profiles, demo_week

    cfg = load_config(BI_DAILY)
    week = demo_week(2.0, cfg.site)
    day = slice(43200, 2 * 43200)  # 2 January: a workday after the holiday
    profiles = Profiles(week.t_utc[day], 2.0, week.pv_w[day], week.load_w[day], "demo", "demo")
    r = simulate_arrays(cfg, profiles, Strategy.SCM_RR_PLAN, CloudyDays("none", {}))
    assert r.meta["plan"]["plans"] == 96 and r.meta["plan"]["failures"] == 0
    assert (r.mode == int(Mode.PLAN_CHARGE)).any()


def test_the_daemons_ipma_class_of_a_date_is_its_decision_else_the_newest_issue() -> None:
    from controller.daemon.forecast.decision import ForecastDecision
    from controller.daemon.plan import ipma_classes

    today, tomorrow, later = dt.date(2018, 1, 2), dt.date(2018, 1, 3), dt.date(2018, 1, 9)

    class Service:
        def decision_for(self, date: dt.date) -> ForecastDecision | None:
            if date != today:
                return None
            return ForecastDecision(today, today, 1, cloudy=False, fallback_used=False, reason="clear")

        def weather_type(self, date: dt.date) -> int | None:
            return {today: 4, tomorrow: 4}.get(date)  # the issue's own type for today is overruled

    cloudy_for = ipma_classes(Service(), frozenset({4, 5}))
    assert (cloudy_for(today), cloudy_for(tomorrow), cloudy_for(later)) == (False, True, None)
    assert ipma_classes(None)(today) is None


def test_offline_the_ipma_class_is_known_as_a_daemon_started_with_the_run_knows_it() -> None:
    from controller.pvforecast import ForecastSpec
    from simulator.planning import OfflinePlanner

    cfg = load_config(BI_DAILY)
    cloudy = {dt.date(2018, 1, d): True for d in range(1, 12)}
    start = dt.datetime(2018, 1, 2, 10, tzinfo=dt.UTC).timestamp()  # after the 2nd's decision (01:30)
    fresh = OfflinePlanner(cfg, ForecastSpec("ipma-class"), cloudy, None, run_start_utc=start)
    steady = OfflinePlanner(cfg, ForecastSpec("ipma-class"), cloudy, None)
    at = fresh._known(start)
    assert (at(dt.date(2018, 1, 2)), at(dt.date(2018, 1, 3))) == (None, None)  # no issue fetched yet
    night = fresh._known(dt.datetime(2018, 1, 3, 1, 31, tzinfo=dt.UTC).timestamp())
    assert [night(dt.date(2018, 1, d)) for d in (2, 3, 7, 8)] == [None, True, True, None]  # 5 days
    assert (
        steady._known(start)(dt.date(2018, 1, 6)) is True
        and steady._known(start)(dt.date(2018, 1, 7)) is None
    )
