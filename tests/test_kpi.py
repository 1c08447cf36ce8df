"""Energy-flow decomposition and KPIs on cases computed by hand."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from controller import kpi
from controller.ramps import RampCounts

# Six one-hour steps (dt = 3600 s, so W and Wh are the same numbers), each exercising one path:
#   0 day surplus, battery charging         pv 3000, load 1000, battery -1500
#   1 day surplus, battery idle (full)      pv 2000, load  500, battery     0
#   2 evening deficit, battery discharging  pv  200, load 1500, battery +1000
#   3 discharge beyond the load, to grid    pv  500, load  800, battery +1000
#   4 night charge from the grid, PV < 0    pv  -20, load  600, battery -2700
#   5 PV charges part, the grid the rest    pv 1500, load 1000, battery -2000
PV = np.array([3000.0, 2000.0, 200.0, 500.0, -20.0, 1500.0])
LOAD = np.array([1000.0, 500.0, 1500.0, 800.0, 600.0, 1000.0])
BATTERY = np.array([-1500.0, 0.0, 1000.0, 1000.0, -2700.0, -2000.0])
HAND_FLOWS = {  # per step [W]
    "pv_to_load": [1000, 500, 200, 500, 0, 1000],
    "pv_to_battery": [1500, 0, 0, 0, 0, 500],
    "pv_to_grid": [500, 1500, 0, 0, 0, 0],
    "grid_to_load": [0, 0, 300, 0, 620, 0],  # step 4: 600 W load + 20 W inverter night consumption
    "grid_to_battery": [0, 0, 0, 0, 2700, 1500],
    "battery_to_load": [0, 0, 1000, 300, 0, 0],
    "battery_to_grid": [0, 0, 0, 700, 0, 0],
}
# Totals [Wh]
E_PV = 7200.0  # 3000 + 2000 + 200 + 500 + 0 + 1500 (the -20 W is load)
E_LOAD = 5420.0  # 1000 + 500 + 1500 + 800 + 620 + 1000
E_FROM_GRID = 5120.0  # 300 + 3320 + 1500
E_TO_GRID = 2700.0  # 500 + 1500 + 700
E_TO_BATTERY = 6200.0  # 1500 + 2700 + 2000
E_FROM_BATTERY = 2000.0


def test_step_flows_by_hand() -> None:
    flows = kpi.step_flows(PV, LOAD, BATTERY)
    assert set(flows) == set(kpi.FLOW_NAMES)
    for name, expected in HAND_FLOWS.items():
        np.testing.assert_allclose(flows[name], expected, atol=1e-9, err_msg=name)
        assert (flows[name] >= 0).all()


def test_step_flows_close_per_step() -> None:
    rng = np.random.default_rng(7)
    pv = rng.uniform(-50, 7000, 10_000)
    load = rng.uniform(-30, 5000, 10_000)
    bat = rng.uniform(-5000, 5000, 10_000)
    f = kpi.step_flows(pv, load, bat)
    grid = f["grid_to_load"] + f["grid_to_battery"] - f["pv_to_grid"] - f["battery_to_grid"]
    np.testing.assert_allclose(grid, load - pv - bat, atol=1e-9)
    np.testing.assert_allclose(f["pv_to_battery"] + f["grid_to_battery"], np.maximum(-bat, 0), atol=1e-9)
    np.testing.assert_allclose(f["battery_to_load"] + f["battery_to_grid"], np.maximum(bat, 0), atol=1e-9)
    # a step never imports and exports at once
    imp = f["grid_to_load"] + f["grid_to_battery"]
    exp = f["pv_to_grid"] + f["battery_to_grid"]
    assert not np.any((imp > 1e-9) & (exp > 1e-9))


def test_energy_totals_and_balance_by_hand() -> None:
    flows = kpi.energy_flows(PV, LOAD, BATTERY, 3600.0, stored_energy_change_wh=3000.0)
    assert flows.e_pv_wh == pytest.approx(E_PV)
    assert flows.e_load_wh == pytest.approx(E_LOAD)
    assert flows.e_from_grid_wh == pytest.approx(E_FROM_GRID)
    assert flows.e_to_grid_wh == pytest.approx(E_TO_GRID)
    assert flows.e_to_battery_wh == pytest.approx(E_TO_BATTERY)
    assert flows.e_from_battery_wh == pytest.approx(E_FROM_BATTERY)
    for name, expected in HAND_FLOWS.items():
        assert flows.flows_wh[name] == pytest.approx(sum(expected)), name
    assert flows.losses_wh == pytest.approx(6200.0 - 2000.0 - 3000.0)
    assert flows.balance_error == pytest.approx(0.0, abs=1e-12)
    assert (flows.steps, flows.steps_missing) == (6, 0)
    kpi.check_balance(flows)


def test_kpis_by_hand() -> None:
    k = kpi.compute_kpis(PV, LOAD, BATTERY, 3600.0)
    expected = {
        "SCR": (3200 + 2000) / E_PV,
        "SSR": 1 - E_FROM_GRID / E_LOAD,
        "GRF": (E_FROM_GRID + E_TO_GRID) / E_LOAD,
        "BCR": E_TO_BATTERY / (E_TO_BATTERY + E_FROM_BATTERY),
        "EG": E_FROM_GRID / (E_FROM_GRID + E_TO_GRID),
        "FGU": E_FROM_GRID / E_LOAD,
        "TGU": E_TO_GRID / E_LOAD,
        "FBU": E_FROM_BATTERY / E_LOAD,
        "TBU": E_TO_BATTERY / E_LOAD,
    }
    for name, value in expected.items():
        assert k[name] == pytest.approx(value), name
    assert k["CRR"] is None and k["ramps"] is None
    assert k["energy_wh"]["losses_wh"] is None
    assert list(k)[:10] == list(kpi.KPI_NAMES)


def test_time_step_scales_energies() -> None:
    hourly = kpi.energy_flows(PV, LOAD, BATTERY, 3600.0)
    two_s = kpi.energy_flows(PV, LOAD, BATTERY, 2.0)
    assert two_s.e_load_wh == pytest.approx(hourly.e_load_wh * 2.0 / 3600.0)
    per_step = kpi.energy_flows(PV, LOAD, BATTERY, np.full(6, 3600.0))
    assert per_step.e_to_battery_wh == pytest.approx(E_TO_BATTERY)
    irregular = kpi.energy_flows(PV, LOAD, BATTERY, [3600.0, 0, 0, 0, 0, 0])
    assert irregular.e_pv_wh == pytest.approx(3000.0)


def test_negative_load_counts_as_generation() -> None:
    f = kpi.energy_flows([0.0], [-100.0], [0.0], 3600.0)
    assert f.e_pv_wh == pytest.approx(100.0)
    assert f.e_load_wh == 0.0
    assert f.e_to_grid_wh == pytest.approx(100.0)


def test_missing_steps_are_left_out() -> None:
    pv, load, bat = PV.copy(), LOAD.copy(), BATTERY.copy()
    pv[1] = np.nan
    bat[4] = np.nan
    f = kpi.energy_flows(pv, load, bat, 3600.0)
    assert (f.steps, f.steps_missing) == (4, 2)
    assert f.e_load_wh == pytest.approx(E_LOAD - 500.0 - 620.0)
    assert f.balance_error == pytest.approx(0.0, abs=1e-12)


def test_measured_grid_balance_check() -> None:
    grid = LOAD - PV - BATTERY
    f = kpi.energy_flows(PV, LOAD, BATTERY, 3600.0, grid_w=grid)
    assert f.balance_error == pytest.approx(0.0, abs=1e-12)
    bad = grid.copy()
    bad[2] += 100.0  # a meter reads 100 W too much import for one hour
    f = kpi.energy_flows(PV, LOAD, BATTERY, 3600.0, grid_w=bad)
    assert f.e_from_grid_wh == pytest.approx(E_FROM_GRID + 100.0)
    assert f.balance_error == pytest.approx(100.0 / E_LOAD)
    with pytest.raises(kpi.BalanceError):
        kpi.check_balance(f)
    kpi.check_balance(f, tolerance=0.02)


def test_zero_denominators_give_none() -> None:
    zeros = np.zeros(10)
    k = kpi.compute_kpis(zeros, zeros, zeros, 2.0)
    for name in kpi.KPI_NAMES:
        assert k[name] is None, name
    assert k["energy_wh"]["balance_error"] is None
    json.dumps(k, allow_nan=False)  # strict JSON: no NaN anywhere
    kpi.check_balance(kpi.energy_flows(zeros, zeros, zeros, 2.0))
    # no PV but a load: SCR undefined, the rest defined; no battery use: BCR undefined
    k = kpi.compute_kpis(zeros, np.full(10, 500.0), zeros, 2.0)
    assert k["SCR"] is None and k["BCR"] is None
    assert k["SSR"] == 0.0 and k["FGU"] == 1.0 and k["EG"] == 1.0 and k["GRF"] == 1.0
    k = kpi.compute_kpis([], [], [], 2.0)
    assert k["SCR"] is None and k["energy_wh"]["steps"] == 0


def test_paper_identities_hold() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 500
        k = kpi.compute_kpis(
            rng.uniform(-20, 6740, n), rng.uniform(200, 4000, n), rng.uniform(-5000, 5000, n), 2.0
        )
        assert k["GRF"] == pytest.approx(k["FGU"] + k["TGU"])
        assert k["EG"] == pytest.approx(k["FGU"] / k["GRF"])
        assert k["SSR"] == pytest.approx(1.0 - k["FGU"])
        # the text's BCR is the charge share; the complement is what the paper's Table 4 shows
        assert 1.0 - k["BCR"] == pytest.approx(k["FBU"] / (k["FBU"] + k["TBU"]))
        assert 0.0 <= k["SCR"] <= 1.0


def test_balance_on_a_long_random_series() -> None:
    rng = np.random.default_rng(11)
    n = 2_500_000  # more than two chunks
    pv = np.clip(rng.normal(2000, 2500, n), -30, 6740)
    load = rng.uniform(100, 6000, n)
    bat = rng.uniform(-5000, 5000, n)
    f = kpi.energy_flows(pv, load, bat, 2.0)
    assert abs(f.balance_error or 0.0) < 1e-12
    assert sum(f.flows_wh[n] for n in ("pv_to_load", "pv_to_battery", "pv_to_grid")) == pytest.approx(
        f.e_pv_wh
    )
    to_load = f.flows_wh["pv_to_load"] + f.flows_wh["grid_to_load"] + f.flows_wh["battery_to_load"]
    assert to_load == pytest.approx(f.e_load_wh)


def test_crr_and_ramps_entry() -> None:
    counts = RampCounts("paper", original=8, controlled=6, grid_violations=3, output_violations=3,
                        infeasible=1, commanded=7, limit_pct_per_min=10.0, nameplate_w=6740.0, dt_s=2.0,
                        window_s=None)  # fmt: skip
    k = kpi.compute_kpis(PV, LOAD, BATTERY, 3600.0, ramps=counts)
    assert k["CRR"] == pytest.approx(0.75) and k["CRR_commanded"] == pytest.approx(7 / 8)
    assert k["ramps"]["definition"] == "paper"
    r = k["ramps"]
    assert (r["original"], r["controlled"], r["grid_violations"], r["infeasible"], r["commanded"]) == (
        8,
        6,
        3,
        1,
        7,
    )
    none = RampCounts("paper", 0, 0, 0, 0, 0, 0, 10.0, 6740.0, 2.0, None)
    assert kpi.compute_kpis(PV, LOAD, BATTERY, 3600.0, ramps=none)["CRR"] is None


def test_shape_and_step_errors() -> None:
    with pytest.raises(ValueError):
        kpi.energy_flows([1.0, 2.0], [1.0], [0.0, 0.0], 2.0)
    with pytest.raises(ValueError):
        kpi.energy_flows([1.0], [1.0], [0.0], 0.0)
    with pytest.raises(ValueError):
        kpi.energy_flows([1.0], [1.0], [0.0], [2.0, 2.0])
    assert math.isnan(kpi.step_flows([np.nan], [1.0], [0.0])["pv_to_load"][0])


def test_the_running_step_totals_integrate_to_the_energy_totals() -> None:
    """`step_totals_w` (the daemon's energy counters, one cycle at a time) and `energy_flows` (telemetry,
    `vrfb-ems kpi`) give the same six totals, negative PV and load folded the same way."""
    rng = np.random.default_rng(7)
    n = 2000
    pv = np.clip(rng.normal(1500.0, 2000.0, n), -40.0, None)
    load = rng.normal(900.0, 700.0, n)
    bat = rng.normal(0.0, 2500.0, n)
    dt_s = rng.uniform(1.5, 2.5, n)
    totals = kpi.energy_flows(pv, load, bat, dt_s).as_dict()
    running = dict.fromkeys(kpi.TOTAL_NAMES, 0.0)
    for p, lw, b, d in zip(pv, load, bat, dt_s, strict=True):
        for name, watts in kpi.step_totals_w(float(p), float(lw), float(b)).items():
            running[name] += watts * d / 3600.0
    for name in kpi.TOTAL_NAMES:
        assert running[name] == pytest.approx(totals[name], rel=1e-9), name


def test_energy_in_chunks_matches_the_whole_series() -> None:
    rng = np.random.default_rng(8)
    n = 50_000
    pv = np.clip(rng.normal(2000, 1500, n), -20, None)
    load = rng.normal(1500, 400, n)
    battery = rng.normal(0, 2000, n)
    pv[rng.random(n) < 0.001] = np.nan
    whole = kpi.energy_flows(pv, load, battery, 2.0, stored_energy_change_wh=-50.0)
    for cuts in ([], [1, 2, 3], sorted(rng.choice(n, 40, replace=False).tolist())):
        acc = kpi.EnergyAccumulator(2.0)
        edges = [0, *cuts, n]
        for a, b in itertools.pairwise(edges):
            acc.add(pv[a:b], load[a:b], battery[a:b], bucket=np.arange(a, b) // 3600)
        got = acc.flows(stored_energy_change_wh=-50.0)
        assert (got.steps, got.steps_missing) == (whole.steps, whole.steps_missing)
        for name, value in got.as_dict().items():
            expected = whole.as_dict()[name]
            if isinstance(value, dict):
                for flow, wh in value.items():
                    assert wh == pytest.approx(expected[flow], rel=1e-12), flow
            elif isinstance(value, float):
                assert value == pytest.approx(expected, rel=1e-9, abs=1e-12), name
        per_hour = acc.bucket_energies_wh()
        assert per_hour.shape[1] == len(kpi.ACCUMULATED) and len(per_hour) >= n // 3600
        assert per_hour[:, kpi.ACCUMULATED.index("E_load")].sum() == pytest.approx(whole.e_load_wh, rel=1e-12)
    measured = kpi.EnergyAccumulator(2.0)
    measured.add(pv, load, battery, grid_w=load - pv - battery + 5.0)
    assert measured.flows().e_from_grid_wh == pytest.approx(
        kpi.energy_flows(pv, load, battery, 2.0, grid_w=load - pv - battery + 5.0).e_from_grid_wh, rel=1e-12
    )
