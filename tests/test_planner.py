"""The planner's LP (controller/planner): its decisions, its constraints, its errors; a brute-force check."""

from __future__ import annotations

import datetime as dt
import json
import zoneinfo
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from config.loader import load_config
from controller.planner import REFERENCE_SITE_CURVE, EfficiencyCurve, Plan, PlanError, PlanInputs, solve
from controller.planner.inputs import inputs_from_config, step_prices, step_pv, step_starts
from controller.pvforecast.base import PvForecast
from controller.tariff.calendar import TariffCalendar

ROOT = Path(__file__).resolve().parents[1]
BI_DAILY = ROOT / "config" / "examples" / "tariff-pt-bi-daily.yaml"
LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
DEADLINE_S = 30.0  # generous: nothing here is timed
E_NOM_WH = 66_500.0 / 0.85


def make(steps: int = 96, **over: Any) -> PlanInputs:
    """A plan input on the reference battery; `over` replaces any field."""
    t = 1_798_156_800.0 + 900.0 * np.arange(steps)  # 2026-12-25 00:00 UTC
    hours = (t / 3600.0) % 24
    fields: dict[str, Any] = {
        "t_utc": t,
        "load_w": 700.0 + 1500.0 * ((hours >= 18) & (hours < 22)),
        "pv_w": np.clip(3000.0 * np.sin((hours - 8) / 9 * np.pi), 0, None),
        "import_price": np.full(steps, 0.15),
        "export_price": np.zeros(steps),
        "soc_now": 0.40,
        "capacity_wh": 66_500.0,
        "capacity_soc_span": 0.85,
        "soc_min": 0.20,
        "soc_max": 0.70,
        "soc_reserve": 0.05,
        "charge_power_max_w": 5000.0,
        "discharge_power_max_w": 5000.0,
        "standby_w": 30.0,
        "curve": REFERENCE_SITE_CURVE,
    }
    fields.update(over)
    return PlanInputs(**fields)


def residual_w(q: PlanInputs, p: Plan) -> np.ndarray:
    """load + standby - pv - (import - export + discharge - charge - curtail) per step [W]."""
    supply = p.import_w - p.export_w + p.discharge_w - p.charge_w - p.curtail_w
    return np.asarray(q.load_w + q.standby_w - q.pv_w - supply)


def replayed_soc(q: PlanInputs, p: Plan) -> np.ndarray:
    """The SOC the plan's powers give through the curve's piecewise gain, step by step (not the LP's rows)."""
    cs = q.curve.charge_segments(q.charge_power_max_w)
    ds = q.curve.discharge_segments(q.discharge_power_max_w)
    cx = np.concatenate([[0.0], np.cumsum(cs.width_w)])
    cy = np.concatenate([[0.0], np.cumsum(cs.width_w * cs.efficiency)])
    dx = np.concatenate([[0.0], np.cumsum(ds.width_w)])
    dy = np.concatenate([[0.0], np.cumsum(ds.width_w / ds.efficiency)])
    e_nom = q.capacity_wh / q.capacity_soc_span
    delta = (np.interp(p.charge_w, cx, cy) - np.interp(p.discharge_w, dx, dy)) * q.step_s / 3600.0 / e_nom
    return np.asarray(q.soc_now + np.cumsum(delta))


def check_physics(q: PlanInputs, p: Plan) -> None:
    """What every plan must satisfy: balance, the SOC's dynamics, limits, no simultaneous flows."""
    assert np.abs(residual_w(q, p)).max() < 1e-6
    np.testing.assert_allclose(p.soc, replayed_soc(q, p), atol=1e-7)
    assert (p.charge_w <= q.charge_power_max_w + 1e-6).all()
    assert (p.discharge_w <= q.discharge_power_max_w + 1e-6).all()
    for a in (p.charge_w, p.discharge_w, p.import_w, p.export_w, p.curtail_w):
        assert (a >= -1e-9).all()
    assert (p.curtail_w <= q.pv_w + 1e-6).all()
    assert (np.minimum(p.charge_w, p.discharge_w) <= 1.0).all()
    assert (np.minimum(p.import_w, p.export_w) <= 1.0).all()


# -- decisions


def test_a_flat_price_charges_nothing_from_the_grid() -> None:
    q = make(192)
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.status == "optimal" and p.binary_steps == 0
    assert p.grid_charge_w.max() < 1.0
    assert p.charge_w.max() > 100.0  # it does store the PV surplus


def bi_daily_48h(curve: EfficiencyCurve, throughput: float) -> tuple[PlanInputs, np.ndarray]:
    """48 h from 22:00 tonight on the bi-horário daily tariff, a cloudy tomorrow and day after, an empty
    battery; and which steps are vazio."""
    config = load_config(BI_DAILY)
    assert config.tariff is not None
    calendar = TariffCalendar(config.tariff, config.site.timezone)
    start = dt.datetime(2026, 12, 22, 22, 0, tzinfo=LISBON).timestamp()
    t = step_starts(start, 192)
    imp, exp_ = step_prices(calendar, t)
    hours = ((t - start) / 3600.0 + 22.0) % 24
    pv = np.clip(600.0 * np.sin((hours - 8.5) / 9 * np.pi), 0, None)  # cloudy: 0.6 kW at noon
    load = 900.0 + 1200.0 * ((hours >= 18) & (hours < 22)) + 600.0 * ((hours >= 7) & (hours < 9))
    q = inputs_from_config(
        config, t_utc=t, load_w=load, pv_w=pv, import_price=imp, export_price=exp_,
        soc_now=config.battery.soc_min + config.setpoints.ramp_control.soc_reserve, curve=curve,
        throughput_eur_per_kwh=throughput,
    )  # fmt: skip
    return q, imp < 0.1


@pytest.mark.parametrize(
    ("factor", "throughput"),
    [(1.0, 0.0), (1.0, 0.002), (1.0, 0.01), (0.9, 0.0), (0.95, 0.0), (1.05, 0.0)],
)
def test_bi_horario_charges_in_vazio_exactly_when_the_round_trip_pays(
    factor: float, throughput: float
) -> None:
    curve = REFERENCE_SITE_CURVE.scaled(factor)
    q, vazio = bi_daily_48h(curve, throughput)
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    # by hand: 1 kWh bought in vazio (0.0958) comes back as rt kWh in fora de vazio (0.1815), each kWh
    # through the inverter paying the throughput cost once
    rt = curve.best_round_trip()
    pays = rt * (0.1815 - throughput) - (0.0958 + throughput) > 0
    grid_charge_wh = float(p.grid_charge_w[vazio].sum() * 0.25)
    assert (grid_charge_wh > 100.0) == pays, (rt, grid_charge_wh)
    if pays:  # what it bought it spends in fora de vazio, not in vazio
        assert p.discharge_w[vazio].sum() < 1.0
        assert p.discharge_w[~vazio].sum() * 0.25 > 0.5 * rt * grid_charge_wh


def test_the_plan_keeps_to_the_soc_window_and_does_not_dump_at_the_end() -> None:
    q, _ = bi_daily_48h(REFERENCE_SITE_CURVE, 0.0)
    p = solve(q, DEADLINE_S)
    lo, hi = q.window
    assert (p.soc >= lo - 1e-9).all() and (p.soc <= hi + 1e-9).all()
    assert p.warnings == ()
    # a full battery in the last hours is not emptied into the grid to "use it up"
    full = make(48, soc_now=0.65, pv_w=np.zeros(48), load_w=np.full(48, 300.0))
    p = solve(full, DEADLINE_S)
    assert p.export_w.max() < 1.0
    assert p.soc[-1] > 0.5  # the stored energy is worth the mean price: held, not sold for nothing


def test_a_start_outside_the_window_returns_to_it() -> None:
    q = make(96, soc_now=0.21, import_price=np.full(96, 0.15))
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.soc[-1] >= q.window[0] - 1e-9
    assert p.soc_outside_window[0] > 0 and p.soc_outside_window[-1] < 1e-9
    assert any("outside its window" in w for w in p.warnings)


# -- caps


def test_caps_are_respected_when_they_can_be() -> None:
    q = make(96, import_cap_w=1500.0, export_cap_w=300.0, soc_now=0.5)
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.import_w.max() <= 1500.0 + 1e-6
    assert p.export_w.max() <= 300.0 + 1e-6
    assert p.import_over_cap_w.max() < 1e-6 and p.warnings == ()


def test_an_export_cap_is_held_by_charging_then_curtailing() -> None:
    pv = np.full(96, 6000.0)
    q = make(96, pv_w=pv, load_w=np.full(96, 500.0), export_cap_w=1000.0, export_price=np.full(96, 0.05))
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.export_w.max() <= 1000.0 + 1e-6
    assert p.curtail_w.sum() > 0 and p.charge_w[:4].min() > 1000.0
    assert p.soc[-1] == pytest.approx(q.window[1])  # stored what it could


def test_an_import_cap_below_the_load_with_an_empty_battery_is_soft_and_said() -> None:
    # documented choice (docs/planner.md): a cap nothing can hold is exceeded at a penalty, with a warning
    load, pv = np.full(16, 4000.0), np.zeros(16)
    q = make(16, load_w=load, pv_w=pv, import_cap_w=1000.0, soc_now=0.20)  # at soc_min: empty
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.import_over_cap_w.max() > 2500.0 and p.charge_w.max() < 1.0  # no charging over the cap
    assert p.warnings[0].startswith("the import cap of 1000 W cannot be held: up to 3030 W over it")
    over_when_empty = p.import_over_cap_w.sum()
    # at the window's low end the ramp reserve is spent before the cap is exceeded, never below soc_min
    q = make(16, load_w=load, pv_w=pv, import_cap_w=1000.0, soc_now=0.25)
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert (
        p.soc.min() == pytest.approx(0.20, abs=1e-9) and p.import_over_cap_w.sum() < over_when_empty - 1000.0
    )
    assert [w.split(" in ")[0] for w in p.warnings] == ["the import cap of 1000 W cannot be held: up to 3030 W over it",
                                                        "the SOC is outside its window 0.25..0.65"]  # fmt: skip
    # with energy in the battery the same cap holds
    p = solve(make(16, load_w=load, pv_w=pv, import_cap_w=1000.0, soc_now=0.5), DEADLINE_S)
    assert p.import_w.max() <= 1000.0 + 1e-6 and p.warnings == ()


# -- exactness of the LP (no binaries needed) and the binaries where it would not be


def test_random_realistic_instances_need_no_binaries() -> None:
    rng = np.random.default_rng(20)
    for _ in range(10):
        n = 192
        imp = rng.uniform(0.05, 0.35, n)
        q = make(n, import_price=imp, export_price=imp * rng.uniform(0.0, 1.0, n),
                 load_w=rng.uniform(200, 4000, n), pv_w=rng.uniform(0, 6000, n),
                 soc_now=float(rng.uniform(0.25, 0.65)), throughput_eur_per_kwh=float(rng.uniform(0, 0.02)))  # fmt: skip
        p = solve(q, DEADLINE_S)
        check_physics(q, p)
        assert p.binary_steps == 0 and p.status == "optimal"


def test_negative_import_prices_do_not_buy_charge_and_discharge_at_once() -> None:
    imp = np.where(np.arange(96) % 24 < 8, -0.05, 0.2)  # paid to consume: wasting in the losses would pay
    q = make(96, import_price=imp, soc_now=0.6)
    p = solve(q, DEADLINE_S)
    assert np.abs(residual_w(q, p)).max() < 1e-6
    assert (np.minimum(p.charge_w, p.discharge_w) <= 1.0).all()
    assert (np.minimum(p.import_w, p.export_w) <= 1.0).all()
    assert p.discharge_w[imp < 0].max() < 1e-9  # a rule: paid to import, it does not discharge
    # and with export unpaid, a surplus is curtailed, not exported: no binaries needed
    assert p.export_w[imp < 0].max() < 1e-9 and p.binary_steps == 0
    assert (p.curtail_w[imp < 0] > 100.0).any()
    assert p.charge_w[imp < 0].max() > 1000.0  # it does take the paid energy
    # where it would pay to burn energy beyond the curve, the planned SOC is below what the powers give:
    # on the safe side for the loop that follows it (docs/planner.md)
    assert (p.soc <= replayed_soc(q, p) + 1e-7).all()


def test_an_export_price_above_the_import_price_does_not_import_to_export() -> None:
    imp = np.full(96, 0.10)
    q = make(96, import_price=imp, export_price=np.full(96, 0.20), soc_now=0.5)
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert (np.minimum(p.import_w, p.export_w) <= 1.0).all()


# -- an independent optimum: dynamic programming over a discretised SOC


def dp_optimum(q: PlanInputs, levels: np.ndarray) -> float:
    """The least cost over SOC paths on `levels` (the same objective as the LP, without its slack)."""
    cs = q.curve.charge_segments(q.charge_power_max_w)
    ds = q.curve.discharge_segments(q.discharge_power_max_w)
    cx = np.concatenate([[0.0], np.cumsum(cs.width_w)])
    cy = np.concatenate([[0.0], np.cumsum(cs.width_w * cs.efficiency)])
    dx = np.concatenate([[0.0], np.cumsum(ds.width_w)])
    dy = np.concatenate([[0.0], np.cumsum(ds.width_w / ds.efficiency)])
    e_nom = q.capacity_wh / q.capacity_soc_span
    dt_h = q.step_s / 3600.0
    delta = levels[None, :] - levels[:, None]  # from row to column
    rate = delta * e_nom / dt_h  # SOC energy per hour [W]
    charge = np.where(rate > 0, np.interp(rate, cy, cx), 0.0)
    discharge = np.where(rate < 0, np.interp(-rate, dy, dx), 0.0)
    feasible = (rate <= cy[-1] + 1e-9) & (-rate <= dy[-1] + 1e-9)
    tie = 1e-4
    value = np.where(np.isclose(levels, q.soc_now), 0.0, np.inf)
    for t in range(q.steps):
        net = q.load_w[t] + q.standby_w - q.pv_w[t] + charge - discharge  # [W], + = import
        cost = np.where(net > 0, (q.import_price[t] + tie) * net, (q.export_price[t] - tie) * net)
        cost = (cost + (q.throughput_eur_per_kwh + 3 * tie) * (charge + discharge)) * dt_h / 1000.0
        cost = np.where(feasible, cost, np.inf)
        value = (value[:, None] + cost).min(axis=0)
    terminal = max(q.import_price.mean(), 0.0) * e_nom / 1000.0 * ds.efficiency[0]
    return float((value - terminal * levels).min())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_lp_optimum_is_the_dynamic_programme_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    imp = rng.uniform(0.05, 0.35, n)
    q = make(
        n, capacity_wh=3000.0, soc_now=0.45, import_price=imp, export_price=imp * rng.uniform(0, 0.8, n),
        load_w=rng.uniform(300, 3500, n), pv_w=rng.choice([0.0, 1500.0, 5000.0], n),
        throughput_eur_per_kwh=0.004,
    )  # fmt: skip
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    lo, hi = q.window
    levels = np.round(np.arange(lo, hi + 1e-9, 0.00025), 10)
    best = dp_optimum(q, levels)
    # the LP's optimum is the exact one; the DP's lies above it by its discretisation alone
    assert p.objective_eur <= best + 1e-7
    assert best - p.objective_eur < 2e-3
    assert abs(p.objective_eur) > 0.05  # the instance is not trivial


def test_the_milp_optimum_with_export_above_import_is_the_dynamic_programme_s() -> None:
    # a feed-in price above the import price at some steps: the meter's netting needs binaries there
    imp = np.array([0.04, 0.03, 0.25, 0.30, 0.05, 0.20])
    q = make(
        6, capacity_wh=3000.0, soc_now=0.45, import_price=imp, export_price=np.full(6, 0.06),
        load_w=np.array([800.0, 1200.0, 2500.0, 3000.0, 600.0, 1500.0]),
        pv_w=np.array([0.0, 4000.0, 5000.0, 1500.0, 3000.0, 0.0]), throughput_eur_per_kwh=0.004,
    )  # fmt: skip
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.binary_steps == 3
    lo, hi = q.window
    best = dp_optimum(q, np.round(np.arange(lo, hi + 1e-9, 0.00025), 10))
    assert p.objective_eur <= best + 1e-3  # the MILP stops within mip_abs_gap (0.001 EUR) of its bound
    assert best - p.objective_eur < 2e-3


def test_a_milp_at_its_time_limit_gives_its_best_plan_with_the_gap(monkeypatch: pytest.MonkeyPatch) -> None:
    # the MILP starts from the LP's plan with export prices cut to import: it always has one to give
    from controller.planner import lp

    imp = np.repeat(np.random.default_rng(3).normal(0.08, 0.05, 24), 4)
    q = make(96, import_price=imp, export_price=np.full(96, 0.06), soc_now=0.4)
    optimal = solve(q, DEADLINE_S)
    assert optimal.status.startswith("optimal, ") and optimal.binary_steps > 0
    monkeypatch.setattr(lp, "MILP_SHARE", 1e-9)  # no time at all for the branch and bound
    p = solve(q, DEADLINE_S)
    check_physics(q, p)
    assert p.status.startswith(f"feasible, {optimal.binary_steps} steps with binaries, ")
    assert p.status.endswith(" (time limit)")
    assert p.objective_eur >= optimal.objective_eur - 1e-6


# -- errors


def test_garbage_is_refused_in_one_line() -> None:
    n = 8
    cases: list[tuple[dict[str, Any], str]] = [
        ({"load_w": np.full(n, np.nan)}, "load_w has 8 NaN"),
        ({"import_price": np.array([0.1] * 7 + [np.nan])}, "import_price has 1 NaN"),
        ({"pv_w": np.zeros(n - 1)}, "pv_w has 7 steps"),
        ({"load_w": np.full(n, -5.0)}, "load_w must be in"),
        ({"import_price": np.full(n, 233.6)}, "EUR/MWh"),
        ({"soc_now": 1.5}, "soc_now must be a number in 0..1"),
        ({"soc_now": float("nan")}, "soc_now"),
        ({"t_utc": np.arange(n) * 600.0}, "spaced by step_s"),
        ({"soc_reserve": 0.3}, "no SOC window"),
        ({"curve": "best"}, "must be an EfficiencyCurve"),
        ({"charge_power_max_w": 0.0}, "charge_power_max_w"),
        ({"import_cap_w": -1.0}, "import_cap_w"),
        ({"load_w": "lots"}, "load_w"),
        ({"load_w": np.zeros((2, 4))}, "1-D"),
    ]
    for over, says in cases:
        with pytest.raises(PlanError, match=says) as exc:
            solve(make(n, **over), DEADLINE_S)
        assert "\n" not in str(exc.value)
    with pytest.raises(PlanError, match="expected PlanInputs"):
        solve({"load_w": [1.0]}, DEADLINE_S)  # type: ignore[arg-type]
    with pytest.raises(PlanError, match="deadline"):
        solve(make(n), -1.0)
    # negative prices are real (paid to consume): allowed
    solve(make(n, import_price=np.full(n, -0.02), export_price=np.full(n, -0.05)), DEADLINE_S)


def test_a_deadline_that_expires_is_an_error() -> None:
    with pytest.raises(PlanError, match=r"deadline of 1e-06 s passed"):
        solve(make(192), 1e-6)


# -- the inputs' builders


def test_inputs_from_the_tariff_and_an_hourly_forecast() -> None:
    config = load_config(BI_DAILY)
    assert config.tariff is not None
    calendar = TariffCalendar(config.tariff, config.site.timezone)
    start = dt.datetime(2026, 12, 22, 21, 40, tzinfo=LISBON).timestamp()
    t = step_starts(start, 8)
    assert t[0] == dt.datetime(2026, 12, 22, 21, 30, tzinfo=LISBON).timestamp()
    imp, exp_ = step_prices(calendar, t)
    assert imp.tolist() == [0.1815, 0.1815] + [0.0958] * 6 and exp_.tolist() == [0.0] * 8
    hourly = t[0] - 1800.0 + 3600.0 * np.arange(4)
    forecast = PvForecast(hourly, np.array([0.0, 100.0, 200.0, 300.0]), 3600.0, "test",
                          dt.datetime(2026, 12, 22, tzinfo=dt.UTC))  # fmt: skip
    assert step_pv(forecast, t).tolist() == [0.0, 0.0, 100.0, 100.0, 100.0, 100.0, 200.0, 200.0]
    with pytest.raises(PlanError, match="does not cover"):
        step_pv(forecast, step_starts(start, 20))
    q = inputs_from_config(config, t_utc=t, load_w=np.full(8, 500.0), pv_w=step_pv(forecast, t),
                           import_price=imp, export_price=exp_, soc_now=0.4)  # fmt: skip
    assert q.window == pytest.approx((0.25, 0.65))
    assert q.import_cap_w is config.setpoints.grid.import_limit_w


def test_plan_soc_target_interpolates_within_steps() -> None:
    q = make(4, soc_now=0.4)
    p = solve(q, DEADLINE_S)
    assert p.soc_target(q.t_utc[0]) == pytest.approx(0.4)
    mid = p.soc_target(q.t_utc[1] + 450.0)
    assert mid == pytest.approx((p.soc[0] + p.soc[1]) / 2)
    assert p.soc_target(q.t_utc[-1] + 1e6) == pytest.approx(p.soc[-1])
    assert [p.step_at(q.t_utc[0] + dt_s) for dt_s in (-1.0, 0.0, 899.9, 900.0, 3599.0, 3600.0)] == [
        None, 0, 0, 1, 3, None,
    ]  # fmt: skip
    assert p.step_at(float("nan")) is None
    table = p.table()
    assert (
        json.loads(json.dumps(table)) == table and table["soc"] == p.soc.tolist() and len(table["t_utc"]) == 4
    )
