"""The VRFB model's physics: Nernst OCV, calibration (capacity, round trip), power limits, energy balance.

Sign convention: AC power at the inverter terminals, + = discharge; the metered power includes the
standby draw (so an idle battery meters -standby).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from config.schema import Battery
from simulator import vrfb
from simulator.vrfb import VrfbModel, VrfbParams

ROOT = Path(__file__).resolve().parents[1]
P = VrfbParams()
ETA = P.ac_dc_efficiency
STANDBY = P.standby_w
PAPER_CAPACITY_WH = 66_500.0  # Foles et al., measured maximum useful capacity
PAPER_EFFICIENCY = 0.771  # Foles et al., measured battery efficiency


@pytest.fixture(scope="module")
def model() -> VrfbModel:
    return VrfbModel(P)


def _run(m: VrfbModel, soc: float, p_ac_w: float, stop_soc: float, dt_s: float = 5.0) -> tuple[float, float]:
    """Hold an AC command until the SOC crosses `stop_soc`; returns (soc, AC energy out [Wh]) at the
    inverter terminals (the metered energy with the standby added back)."""
    e_ac_wh = 0.0
    for _ in range(10_000_000):
        if (soc <= stop_soc) if p_ac_w > 0 else (soc >= stop_soc):
            return soc, e_ac_wh
        soc, p_metered = m.advance(soc, p_ac_w, dt_s)
        e_ac_wh += (p_metered + STANDBY) * dt_s / 3600.0
    raise AssertionError("the SOC never reached the stop")


# --- open-circuit voltage -------------------------------------------------------------------------------


def test_ocv_is_nernst_in_soc(model: VrfbModel) -> None:
    soc = np.linspace(0.01, 0.99, 99)
    ocv = model.ocv_v(soc)
    assert np.all(np.diff(ocv) > 0.0)
    slope = 2.0 * 8.314_462_618 * P.temperature_k / 96_485.332_12  # 2RT/F per cell
    expected = P.n_cells * (P.formal_potential_v + slope * np.log(soc / (1.0 - soc)))
    np.testing.assert_allclose(ocv, expected, rtol=1e-12)
    assert model.ocv_v(0.5) == pytest.approx(P.n_cells * P.formal_potential_v, rel=1e-12)
    # the Nernst shape: odd about SOC 0.5, steep at both ends, flat in the middle
    np.testing.assert_allclose(ocv - model.ocv_v(0.5), model.ocv_v(0.5) - model.ocv_v(1.0 - soc), atol=1e-9)
    middle = model.ocv_v(0.6) - model.ocv_v(0.4)
    assert model.ocv_v(0.99) - model.ocv_v(0.89) > 3.0 * middle
    assert 50.0 < model.ocv_v(0.1) < model.ocv_v(0.9) < 62.0  # 40 cells of about 1.25..1.55 V


def test_soc_from_ocv_inverts_the_ocv(model: VrfbModel) -> None:
    soc = np.linspace(0.001, 0.999, 500)
    np.testing.assert_allclose(model.soc_from_ocv(model.ocv_v(soc)), soc, rtol=1e-9)
    assert model.soc_from_ocv(P.n_cells * P.formal_potential_v) == pytest.approx(0.5)
    assert model.soc_from_ocv(1e6) == 1.0 and model.soc_from_ocv(-1e6) == 0.0  # no overflow


def test_stored_energy_is_the_ocv_integral(model: VrfbModel) -> None:
    assert model.stored_energy_wh(0.0) == 0.0
    soc = np.linspace(0.0, 1.0, 101)
    energy = np.array([model.stored_energy_wh(s) for s in soc])
    assert np.all(np.diff(energy) > 0.0)
    # dE/dSOC = Q * OCV(SOC), Q the charge capacity
    h = 1e-6
    for s in (0.1, 0.5, 0.9):
        derivative = (model.stored_energy_wh(s + h) - model.stored_energy_wh(s - h)) / (2 * h)
        assert derivative == pytest.approx(model.capacity_ah * model.ocv_v(s), rel=1e-6)


# --- calibration against the paper's measurements ----------------------------------------------------


def test_useful_capacity_matches_the_paper(model: VrfbModel) -> None:
    # 2.5 kW DC (half the rated power) over the 85 % depth of discharge the site uses
    soc, e_ac_wh = _run(
        model, P.capacity_test_soc_high, P.capacity_test_power_w * ETA, P.capacity_test_soc_low
    )
    e_dc_wh = e_ac_wh / ETA
    assert e_dc_wh == pytest.approx(PAPER_CAPACITY_WH, rel=0.02)
    assert P.capacity_test_soc_high - P.capacity_test_soc_low == pytest.approx(0.85)


def test_dc_round_trip_efficiency_matches_the_paper(model: VrfbModel) -> None:
    soc, e_in_ac_wh = _run(model, 0.2, -2500.0 / ETA, 0.7)  # 2.5 kW into the DC bus
    soc, e_out_ac_wh = _run(model, soc, 2500.0 * ETA, 0.2)  # 2.5 kW out of the DC bus
    e_in_dc_wh, e_out_dc_wh = -e_in_ac_wh * ETA, e_out_ac_wh / ETA
    assert e_out_dc_wh / e_in_dc_wh == pytest.approx(PAPER_EFFICIENCY, abs=0.02)
    # the AC round trip adds the inverter twice (the standby is not part of either figure)
    assert e_out_ac_wh / -e_in_ac_wh == pytest.approx(e_out_dc_wh / e_in_dc_wh * ETA**2, rel=1e-9)


def test_capacity_scales_with_the_configured_capacity() -> None:
    small = VrfbModel(VrfbParams.from_battery(Battery(capacity_wh=20_000.0)))
    p = small.params
    _, e_ac_wh = _run(small, p.capacity_test_soc_high, p.capacity_test_power_w * ETA, p.capacity_test_soc_low)
    assert e_ac_wh / ETA == pytest.approx(20_000.0, rel=0.02)


# --- energy conservation --------------------------------------------------------------------------------


def test_operating_point_power_balance_closes(model: VrfbModel) -> None:
    for soc in (0.05, 0.2, 0.5, 0.8, 0.95):
        p_ch, p_dis = model.available_power(soc)
        for p_cmd in (-p_ch, -0.5 * p_ch, -200.0, 200.0, 0.5 * p_dis, p_dis):
            op = model.operating_point(soc, p_cmd)
            assert op.p_ac_w == pytest.approx(p_cmd)
            assert op.p_metered_w == pytest.approx(p_cmd - STANDBY)
            balance = op.p_metered_w + op.losses_w
            assert op.p_chemical_w == pytest.approx(balance, rel=2e-3, abs=0.5)
            assert min(op.p_inverter_loss_w, op.p_pump_w, op.p_ohmic_w, op.p_concentration_w) >= 0.0
            assert op.p_shunt_w > 0.0  # the pumps run, so the stack has its shunt current


def test_energy_is_conserved_over_a_random_schedule(model: VrfbModel) -> None:
    """Stored-energy change = -(AC energy out at the meter + every loss), summed over the steps."""
    rng = np.random.default_rng(7)
    dt_s = 10.0
    soc = 0.45
    e_start_wh = model.stored_energy_wh(soc)
    e_metered_wh = e_losses_wh = throughput_wh = 0.0
    for p_cmd in rng.uniform(-6000.0, 6000.0, 3000) * (rng.random(3000) > 0.1):
        op = model.operating_point(soc, p_cmd)
        soc_next, p_metered = model.advance(soc, p_cmd, dt_s)
        assert p_metered == pytest.approx(op.p_metered_w)
        e_metered_wh += p_metered * dt_s / 3600.0
        e_losses_wh += op.losses_w * dt_s / 3600.0
        throughput_wh += abs(op.p_ac_w) * dt_s / 3600.0
        soc = soc_next
    assert 0.05 < soc < 0.95  # the schedule never touched a hard limit, so nothing was cut short
    delta_stored_wh = model.stored_energy_wh(soc) - e_start_wh
    assert -delta_stored_wh == pytest.approx(e_metered_wh + e_losses_wh, abs=1e-4 * throughput_wh)
    assert throughput_wh > 10_000.0


def test_idle_standby_is_metered_and_the_electrolyte_holds(model: VrfbModel) -> None:
    for soc in (0.0, 0.3, 0.5, 1.0):
        assert model.advance(soc, 0.0, 2.0) == (soc, -STANDBY)
        assert model.advance(soc, 0.0, 86_400.0) == (soc, -STANDBY)  # pumps off: no shunt loss
    assert model.operating_point(0.5, 0.0).losses_w == STANDBY
    custom = VrfbModel(VrfbParams.from_battery(Battery(standby_w=12.5)))
    assert custom.advance(0.4, 0.0, 2.0) == (0.4, -12.5)
    assert vrfb.advance(0.4, math.nan, 2.0, custom.tables) == (0.4, -12.5)  # compiled: NaN idles


def test_a_charge_smaller_than_the_pumps_draw_discharges_the_electrolyte(model: VrfbModel) -> None:
    p_pump_ac_w = P.pump_base_w / ETA
    soc, _ = model.advance(0.5, -0.5 * p_pump_ac_w, 60.0)
    assert soc < 0.5
    soc, _ = model.advance(0.5, -3.0 * p_pump_ac_w, 60.0)
    assert soc > 0.5


# --- power limits -----------------------------------------------------------------------------------------


def test_inverter_limits_in_the_middle_of_the_soc_range(model: VrfbModel) -> None:
    for soc in (0.3, 0.5, 0.7):
        assert model.available_power(soc) == (P.charge_power_max_w, P.discharge_power_max_w)


def test_power_limits_shrink_to_zero_at_the_hard_soc_limits(model: VrfbModel) -> None:
    soc = np.linspace(0.0, 1.0, 4001)
    limits = np.array([model.available_power(s) for s in soc])
    p_ch, p_dis = limits[:, 0], limits[:, 1]
    assert np.all(limits >= 0.0)
    assert np.all(np.diff(p_dis) >= -1e-9) and np.all(np.diff(p_ch) <= 1e-9)
    assert p_dis[0] == 0.0 and p_ch[-1] == 0.0
    assert 0.0 < p_dis[soc == 0.02][0] < 0.2 * P.discharge_power_max_w
    assert p_dis[soc == 0.1][0] < p_dis[soc == 0.2][0] < P.discharge_power_max_w
    assert p_ch[soc == 0.9][0] < 0.7 * P.charge_power_max_w
    last_charge_soc = soc[p_ch > 0.0].max()  # the charge stops where the OCV reaches the cut-off voltage
    assert model.ocv_v(last_charge_soc) / P.n_cells == pytest.approx(P.cell_voltage_max_v, abs=0.01)
    assert p_ch[soc == 0.0][0] == P.charge_power_max_w and p_dis[-1] == P.discharge_power_max_w


@pytest.mark.parametrize("soc", [0.03, 0.08, 0.15])
def test_discharge_limit_is_the_cut_off_voltage(model: VrfbModel, soc: float) -> None:
    _, p_dis = model.available_power(soc)
    assert 0.0 < p_dis < P.discharge_power_max_w
    op = model.operating_point(soc, p_dis)
    assert op.v_stack_v / P.n_cells == pytest.approx(P.cell_voltage_min_v, abs=0.01)


@pytest.mark.parametrize("soc", [0.85, 0.9, 0.95])
def test_charge_limit_is_the_cut_off_voltage(model: VrfbModel, soc: float) -> None:
    p_ch, _ = model.available_power(soc)
    assert 0.0 < p_ch < P.charge_power_max_w
    op = model.operating_point(soc, -p_ch)
    assert op.v_stack_v / P.n_cells == pytest.approx(P.cell_voltage_max_v, abs=0.01)


def test_command_is_clipped_to_the_available_power(model: VrfbModel) -> None:
    assert model.advance(0.5, 1e9, 2.0)[1] == P.discharge_power_max_w - STANDBY
    assert model.advance(0.5, -1e9, 2.0)[1] == -P.charge_power_max_w - STANDBY
    assert model.advance(0.5, 1234.5, 2.0)[1] == pytest.approx(1234.5 - STANDBY)
    assert model.advance(0.5, -1234.5, 2.0)[1] == pytest.approx(-1234.5 - STANDBY)
    for soc in (0.05, 0.93):
        p_ch, p_dis = model.available_power(soc)
        soc_dis, p_metered_dis = model.advance(soc, 5000.0, 2.0)
        soc_ch, p_metered_ch = model.advance(soc, -5000.0, 2.0)
        assert p_metered_dis == pytest.approx(p_dis - STANDBY)
        assert p_metered_ch == pytest.approx(-p_ch - STANDBY)
        assert soc_ch > soc > soc_dis
        # a clipped command moves the SOC exactly as the available power itself does
        assert soc_dis == model.advance(soc, p_dis, 2.0)[0]


def test_soc_stays_in_range_and_steps_are_cut_at_the_limits(model: VrfbModel) -> None:
    assert model.advance(0.0, 5000.0, 2.0) == (0.0, -STANDBY)
    assert model.advance(1.0, -5000.0, 2.0) == (1.0, -STANDBY)
    # a step long enough to empty the tank delivers only until it is empty, then idles
    soc0 = 0.02
    soc, p_metered = model.advance(soc0, 5000.0, 1e6)
    assert soc == 0.0
    p_ac = model.available_power(soc0)[1]
    e_out_wh = (p_metered + STANDBY) * 1e6 / 3600.0
    assert 0.0 < e_out_wh < p_ac * 1e6 / 3600.0
    assert e_out_wh / ETA < model.stored_energy_wh(soc0)
    rng = np.random.default_rng(3)
    for _ in range(5000):
        s, cmd, dt = rng.random(), rng.uniform(-8000.0, 8000.0), 10.0 ** rng.uniform(-2.0, 6.0)
        p_ch, p_dis = model.available_power(s)
        s_next, p_metered = model.advance(s, cmd, dt)
        assert 0.0 <= s_next <= 1.0
        assert -p_ch - STANDBY - 1e-9 <= p_metered <= p_dis - STANDBY + 1e-9
        assert (s_next <= s) if cmd > 0 else True  # discharging never raises the SOC


def test_tables_interpolate_the_exact_current(model: VrfbModel) -> None:
    rng = np.random.default_rng(11)
    for _ in range(300):
        soc = rng.uniform(0.05, 0.95)
        p_ch, p_dis = model.available_power(soc)
        p_ac = rng.uniform(-p_ch, p_dis)
        if abs(p_ac) < 1.0:
            continue
        _, i_electrolyte = vrfb.electrolyte_current(soc, p_ac, model.tables)
        p_dc = p_ac / ETA if p_ac > 0 else p_ac * ETA
        i_shunt = P.shunt_current_a * model.ocv_v(soc) / (P.n_cells * P.formal_potential_v)
        exact = model.stack_current_exact_a(soc, p_dc) + i_shunt
        assert i_electrolyte == pytest.approx(exact, rel=5e-3, abs=0.05)


# --- the compiled and the Python faces ----------------------------------------------------------------------


def test_tables_are_a_read_only_float64_array(model: VrfbModel) -> None:
    t = model.tables
    assert t.dtype == np.float64 and t.flags.c_contiguous and not t.flags.writeable
    assert t.shape == (1 + P.n_soc, vrfb.N_FIXED_COLUMNS + 2 * P.n_power)
    assert np.all(np.isfinite(t))


def test_model_methods_are_the_compiled_functions(model: VrfbModel) -> None:
    for soc in (0.0, 0.013, 0.5, 0.987, 1.0):
        assert model.available_power(soc) == vrfb.available_power(soc, model.tables)
        assert model.stored_energy_wh(soc) == vrfb.stored_energy_wh(soc, model.tables)
        for cmd in (-7000.0, -300.0, 0.0, 300.0, 7000.0):
            assert model.advance(soc, cmd, 2.0) == vrfb.advance(soc, cmd, 2.0, model.tables)


_CASES = [(s, c, dt) for s in (0.0, 0.004, 0.2, 0.5, 0.77, 0.96, 1.0) for c in (-9e3, -2e3, -5.0, 0.0, 40.0, 3e3, 9e3)
          for dt in (0.5, 2.0, 1e5)]  # fmt: skip
_SCRIPT = """
import json, sys
from simulator import vrfb
m = vrfb.VrfbModel(vrfb.VrfbParams())
out = []
for s, c, dt in json.loads(sys.argv[1]):
    out.append([*vrfb.available_power(s, m.tables), *vrfb.advance(s, c, dt, m.tables),
                vrfb.stored_energy_wh(s, m.tables)])
print(json.dumps(out))
"""


def _evaluate(disable_jit: bool) -> np.ndarray:
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1" if disable_jit else "0"}
    done = subprocess.run(
        [sys.executable, "-c", _SCRIPT, json.dumps(_CASES)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    return np.array(json.loads(done.stdout))


def test_numba_and_pure_python_agree() -> None:
    compiled, python = _evaluate(False), _evaluate(True)
    assert compiled.shape == (len(_CASES), 5)
    np.testing.assert_allclose(compiled, python, rtol=1e-12, atol=1e-9)


def test_compiled_functions_run_inside_a_compiled_loop(model: VrfbModel) -> None:
    import numba

    @numba.njit
    def loop(soc: float, tables: np.ndarray, n: int) -> tuple[float, float]:
        e = 0.0
        for k in range(n):
            p_ch, p_dis = vrfb.available_power(soc, tables)
            cmd = p_dis if k % 2 == 0 else -p_ch
            soc, p = vrfb.advance(soc, cmd, 2.0, tables)
            e += p
        return soc, e + vrfb.stored_energy_wh(soc, tables)

    soc, _ = loop(0.5, model.tables, 1000)
    expected = 0.5
    for k in range(1000):
        p_ch, p_dis = model.available_power(expected)
        expected, _ = model.advance(expected, p_dis if k % 2 == 0 else -p_ch, 2.0)
    assert soc == pytest.approx(expected, abs=1e-12)


# --- parameters and bad input ---------------------------------------------------------------------------------


def test_from_battery_takes_the_configured_battery() -> None:
    b = Battery(capacity_wh=40_000.0, charge_power_max_w=3000.0, discharge_power_max_w=4000.0,
                ac_dc_efficiency=0.9, standby_w=20.0)  # fmt: skip
    p = VrfbParams.from_battery(b)
    assert (p.capacity_wh, p.charge_power_max_w, p.discharge_power_max_w) == (40_000.0, 3000.0, 4000.0)
    assert (p.ac_dc_efficiency, p.standby_w, p.n_cells) == (0.9, 20.0, 40)
    m = VrfbModel(p)
    assert m.available_power(0.5) == (3000.0, 4000.0)
    assert VrfbParams.from_battery(Battery()) == VrfbParams()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_cells": 0}, "n_cells must be > 0"),
        ({"n_cells": 40.5}, "n_cells must be an integer"),
        ({"resistance_ohm": -0.1}, "resistance_ohm must be > 0"),
        ({"capacity_wh": math.nan}, "capacity_wh must be a finite number"),
        ({"charge_power_max_w": math.inf}, "charge_power_max_w must be a finite number"),
        ({"discharge_power_max_w": -1.0}, "power limits must be >= 0"),
        ({"ac_dc_efficiency": 1.2}, "ac_dc_efficiency must be <= 1"),
        ({"standby_w": -30.0}, "standby_w must be >= 0"),
        ({"cell_voltage_max_v": 1.3}, "cell_voltage_min_v < formal_potential_v < cell_voltage_max_v"),
        ({"capacity_test_soc_low": 0.95}, "capacity_test_soc_low < capacity_test_soc_high"),
        ({"n_power": 2}, "n_power must be >= 4"),
        ({"temperature_k": "warm"}, "temperature_k must be a finite number"),
    ],
)
def test_invalid_params_are_refused(change: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        VrfbParams(**change)  # type: ignore[arg-type]


def test_an_undeliverable_capacity_test_is_refused() -> None:
    with pytest.raises(ValueError, match="cannot deliver the capacity-test power"):
        VrfbModel(VrfbParams(capacity_test_power_w=20_000.0))


@pytest.mark.parametrize(
    ("soc", "cmd", "dt", "message"),
    [
        (1.2, 0.0, 2.0, "SOC must be a number in 0..1"),
        (math.nan, 0.0, 2.0, "SOC must be a number in 0..1"),
        (0.5, math.nan, 2.0, "command must be a finite number"),
        (0.5, 100.0, -2.0, "duration must be a finite number of s >= 0"),
        (0.5, 100.0, math.inf, "duration must be a finite number of s >= 0"),
    ],
)
def test_bad_model_input_is_refused(
    model: VrfbModel, soc: float, cmd: float, dt: float, message: str
) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        model.advance(soc, cmd, dt)


def test_bad_soc_is_refused_by_the_other_methods(model: VrfbModel) -> None:
    with pytest.raises(ValueError, match=re.escape("SOC must be a number in 0..1")):
        model.available_power(-0.1)
    with pytest.raises(ValueError, match=re.escape("SOC must be a number in 0..1")):
        model.stored_energy_wh(math.nan)
    assert vrfb.available_power(math.nan, model.tables) == (0.0, 0.0)  # compiled: defined, no power
