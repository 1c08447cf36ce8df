"""Curtailment through the decision core and the offline engine: a curtailable PV inverter holds the grid's
ramp and its export cap where the battery cannot (its SOC at the window's top), the energy held back is a
KPI, and a run without the device is what it was before curtailment existed, bit for bit."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from config import Config, Strategy
from config.curtailment import PvInverter
from config.schema import PAPER_STRATEGIES
from controller.decision import CoreState, Decision, Measurements, decide, setpoint_record
from simulator.engine import CloudyDays, Response, RunResult, simulate
from simulator.profiles.base import Profiles

DT = 2.0
T0 = 1514800000.0
NOON = 17532 * 86400.0 + 12 * 3600.0  # 2018-01-01 12:00 local
LIMIT_60S_W = 0.10 * 6740.0  # the ramp limit over 60 s: 10 %/min of the nameplate
SLOPE_W = 0.5 * LIMIT_60S_W * DT / 60.0  # the limiter's slope over one period (half the limit)


def site(soc0: float = 0.70, *, pv_inverter: dict[str, object] | None = None, **setpoints: object) -> Config:
    doc: dict[str, object] = {"battery": {"initial_soc": soc0}, "setpoints": setpoints}
    if pv_inverter is not None:
        doc["devices"] = {"pv_inverter": pv_inverter}
    return Config.model_validate(doc)


def clear_sky_up_ramp(n: int = 3600, top_w: float = 6000.0) -> tuple[np.ndarray, np.ndarray]:
    """A cloud bank clears: the PV climbs from 1 kW to its clear-sky 6 kW in two minutes (2,500 W/min, 37 %
    of the nameplate a minute) and stays there, under an 800 W load."""
    pv = np.full(n, 1000.0)
    pv[600:660] = np.linspace(1000.0, top_w, 60)
    pv[660:] = top_w
    return pv, np.full(n, 800.0)


def engine(config: Config, pv: np.ndarray, load: np.ndarray, **kw: object) -> RunResult:
    t = T0 + DT * np.arange(len(pv))
    strategy = kw.pop("strategy", Strategy.SCM_RR)
    assert isinstance(strategy, Strategy)
    response = kw.pop("response", None)
    assert response is None or isinstance(response, Response)
    profiles = Profiles(t, DT, pv, load, "test", "test")
    return simulate(config, profiles, strategy, CloudyDays("none", {}), response=response)


def window_changes(x: np.ndarray, n: int = 30) -> np.ndarray:
    """|x(t) - x(t - 60 s)| at every sample (written out here, apart from the project's code)."""
    return np.abs(x[n:] - x[:-n])


def curtailed_wh(run: RunResult) -> float:
    return float(np.sum(run.pv_raw_w - run.pv_w) * DT / 3600.0)


# --- the acceptance: a clear-sky up-ramp with the battery full ---------------------------------------------------


@pytest.mark.parametrize("kind", ["lagged", "ideal", "oracle"])
def test_a_clear_sky_up_ramp_at_soc_max_stays_within_the_limit_at_the_grid(kind: str) -> None:
    pv, load = clear_sky_up_ramp()
    without = engine(site(), pv, load, response=Response.for_site(site(), kind))
    config = site(pv_inverter={})
    run = engine(config, pv, load, response=Response.for_site(config, kind))

    assert window_changes(without.grid_w).max() > 3 * LIMIT_60S_W, "the battery, full, cannot hold it"
    assert (window_changes(without.grid_w) >= LIMIT_60S_W).sum() > 50
    assert curtailed_wh(without) == 0.0

    changes = window_changes(run.grid_w)
    assert changes.max() < LIMIT_60S_W, f"{changes.max():.0f} W over 60 s, the limit {LIMIT_60S_W:.0f} W"
    assert np.abs(np.diff(run.grid_w)).max() <= 2 * SLOPE_W + 1.0
    assert 300.0 < curtailed_wh(run) < 1000.0
    assert run.soc.max() <= config.battery.soc_max + 1e-9
    assert np.all(run.pv_w <= run.pv_raw_w), "a PV inverter delivers no more than the sky gives"
    # the limit is ramped away at the limiter's slope: by the end the PV delivered is all there is
    np.testing.assert_allclose(run.pv_w[-300:], pv[-300:])


def test_the_kpis_report_the_energy_curtailed_and_its_share_of_the_pv() -> None:
    from simulator.report.table import format_kpi_table
    from simulator.runs import evaluate

    pv, load = clear_sky_up_ramp()
    config = site(pv_inverter={})
    run = engine(config, pv, load)
    k = evaluate(run, config, "paper")
    assert k["curtailed_wh"] == pytest.approx(curtailed_wh(run), rel=1e-9)
    available_wh = float(np.sum(pv) * DT / 3600.0)
    assert k["curtailed_pct_of_pv"] == pytest.approx(100.0 * k["curtailed_wh"] / available_wh, rel=1e-9)
    assert k["energy_wh"]["E_pv"] == pytest.approx(available_wh - k["curtailed_wh"], rel=1e-9)
    assert k["ramps"]["original"] > 0, "the raw PV's ramps are the available PV's, curtailed or not"
    table = format_kpi_table({"scm-rr": run})
    line = next(r for r in table.splitlines() if r.startswith("curtailed "))
    assert f"{k['curtailed_wh'] / 1000:.2f}" in line
    assert "curtailed [%]" in table

    plain = engine(site(), pv, load)
    k_plain = evaluate(plain, site(), "paper")
    assert "curtailed_wh" not in k_plain and "curtailed_pct_of_pv" not in k_plain
    assert "curtailed" not in format_kpi_table({"scm-rr": plain})


# --- nothing changes without the device ------------------------------------------------------------------


def test_a_run_without_the_device_is_bit_for_bit_what_it_was_before_curtailment() -> None:
    """The digest of a demo day, every strategy, lagged and ideal, as the commit before curtailment gave it
    (without the PV feed-forward, which came after)."""
    from simulator.profiles import demo_week

    config = Config.model_validate({"setpoints": {"ramp_control": {"pv_feedforward": 0.0}}})
    week = demo_week(DT, config.site)
    day = slice(43200, 2 * 43200)
    profiles = Profiles(week.t_utc[day], DT, week.pv_w[day], week.load_w[day], "demo", "demo")
    digest = hashlib.sha256()
    for strategy in PAPER_STRATEGIES:  # the strategies there were
        for kind in ("lagged", "ideal"):
            response = Response.for_site(config, kind)
            r = simulate(config, profiles, strategy, CloudyDays("none", {}), response=response)
            assert r.pv_available_w is None
            for a in (r.pv_w, r.battery_cmd_w, r.battery_w, r.soc, r.mode, r.flags):
                digest.update(np.ascontiguousarray(a).tobytes())
    assert digest.hexdigest() == "bb18e6bd79821126e4817f3c0c4141ed6d0ea6d15285e63f5d0f295d7afea2ba"


def test_the_device_changes_nothing_while_the_battery_can_take_the_ramps() -> None:
    """With room in the battery (and no cap), the run with a PV inverter is the run without, bit for bit (to
    6 kW the surplus would be beyond the battery's 5 kW: a ramp the device is for)."""
    pv, load = clear_sky_up_ramp(top_w=5000.0)
    without = engine(site(0.40), pv, load)
    run = engine(site(0.40, pv_inverter={}), pv, load)
    for name in ("pv_w", "battery_cmd_w", "battery_w", "soc", "mode", "flags"):
        np.testing.assert_array_equal(getattr(run, name), getattr(without, name), err_msg=name)
    assert curtailed_wh(run) == 0.0


# --- the export cap ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("strategy", [Strategy.SCM, Strategy.SCM_RR])
def test_an_export_cap_is_held_by_curtailing_when_the_battery_is_full(strategy: Strategy) -> None:
    n = 900
    pv, load = np.full(n, 6000.0), np.full(n, 500.0)
    cap = {"grid": {"export_limit_w": 2000.0}}
    without = engine(site(**cap), pv, load, strategy=strategy)
    assert without.grid_w[60:].min() < -5000.0, "full, the battery cannot hold the cap"
    run = engine(site(pv_inverter={}, **cap), pv, load, strategy=strategy)
    settled = run.grid_w[60:]  # the limiter starts from the exchange as it finds it, then ramps to the cap
    assert settled.min() >= -2000.0 - 1.0
    standby = run.battery_w[-1]  # the battery's own draw, which the core's command does not count
    assert standby < 0.0
    assert settled[-100:].max() <= -2000.0 + 100.0 - standby + 1.0, "the cap less its margin, no more"
    assert curtailed_wh(run) > 0.0


# --- the core, cycle by cycle ---------------------------------------------------------------------------------


def drive(config: Config, series: list[Measurements]) -> list[Decision]:
    sp = setpoint_record(config.setpoints, config.battery, config.site, config.devices.pv_inverter)
    state = CoreState.fresh(config.setpoints.ring_samples)
    out = []
    for k, m in enumerate(series):
        d = decide(m, state, sp, NOON + DT * k, None)
        out.append(d)
        state = d.state
    return out


def test_a_pv_held_at_its_limit_is_released_at_the_limiters_slope() -> None:
    """The PV reads what the limit lets through (the sky gives more): the limit rises one period of the
    limiter's slope above it each cycle, so the grid's export rises at the slope."""
    config = site(pv_inverter={})
    pv = 1000.0
    ds = []
    state = CoreState.fresh(config.setpoints.ring_samples)
    sp = setpoint_record(config.setpoints, config.battery, config.site, config.devices.pv_inverter)
    for k in range(30):
        d = decide(Measurements(pv, 800.0, 0.70, battery_w=0.0), state, sp, NOON + DT * k, None)
        ds.append(d)
        state = d.state
        assert d.pv_limit_w is not None, "the battery full: a standing limit"
        pv = d.pv_limit_w  # the inverter delivers its limit
    steps = np.diff([d.pv_limit_w for d in ds[5:]])
    np.testing.assert_allclose(steps, SLOPE_W, rtol=1e-9)


def test_without_the_device_or_with_a_measurement_missing_there_is_no_limit() -> None:
    full = Measurements(6000.0, 500.0, 0.70, battery_w=0.0)
    assert all(d.pv_limit_w is None for d in drive(site(), [full] * 10))
    with_device = site(pv_inverter={})
    for missing in (Measurements(None, 500.0, 0.70), Measurements(6000.0, None, 0.70),
                    Measurements(6000.0, 500.0, None)):  # fmt: skip
        ds = drive(with_device, [full] * 5 + [missing])
        assert ds[4].pv_limit_w is not None and ds[5].pv_limit_w is None, missing
    paper = site(pv_inverter={}, ramp_control={"method": "paper"})
    assert all(d.pv_limit_w is None for d in drive(paper, [full] * 10))


def test_a_limit_at_the_rated_power_is_none() -> None:
    """A limit released at the slope from 1 kW reaches a 1,050 W inverter's rating in five cycles: none."""
    config = site(pv_inverter={"rated_power_w": 1050.0})
    sp = setpoint_record(config.setpoints, config.battery, config.site, config.devices.pv_inverter)
    state = CoreState.fresh(config.setpoints.ring_samples)
    pv, limits = 1000.0, []
    for k in range(10):
        d = decide(Measurements(pv, 800.0, 0.70, battery_w=0.0), state, sp, NOON + DT * k, None)
        state, pv = d.state, d.pv_limit_w or pv
        limits.append(d.pv_limit_w)
    assert limits[0] is not None and limits[3] is not None and limits[3] < 1050.0
    assert limits[-1] is None


# --- the configuration ----------------------------------------------------------------------------------------


def test_the_pv_inverter_is_optional_and_validated_like_the_other_devices() -> None:
    assert Config().devices.pv_inverter is None
    pvi = PvInverter()
    assert (pvi.map, pvi.port, pvi.name) == ("sunspec-pv-inverter", 5022, "pv-inverter")
    assert pvi.rated_w(6740.0) == 6740.0 and pvi.tolerance(6740.0) == pytest.approx(134.8)
    with pytest.raises(ValidationError, match="rated_power_w"):
        Config.model_validate({"devices": {"pv_inverter": {"rated_power_w": 0}}})
    with pytest.raises(ValidationError, match="name"):
        Config.model_validate({"devices": {"pv_inverter": {"name": "PV Inverter!"}}})
    # on the meters' gateway with the PV meter's id: refused, as for any two devices on one link
    with pytest.raises(ValidationError, match="device id 1"):
        Config.model_validate({"devices": {"pv_inverter": {"port": 5020, "device_id": 1}}})
    with pytest.raises(ValidationError, match="own name"):
        Config.model_validate({"devices": {"pv_inverter": {"name": "inverter"}}})
    assert math.isclose(site(pv_inverter={"tolerance_w": 50.0}).devices.pv_inverter.tolerance(1.0), 50.0)  # type: ignore[union-attr]


# --- the streamed simulation (`vrfb-ems simulate`) -------------------------------------------------------------


def test_the_streamed_simulation_curtails_as_the_whole_array_one(tmp_path: Path) -> None:
    """A small battery that self-consumption fills on the demo week's sunny days: the streamed run (in chunks that split the
    days anywhere) holds back what the whole-array run does, and its time series' PV is the PV delivered."""
    from controller.ramps import DEFAULT_DEFINITION
    from simulator.profiles import build_profiles
    from simulator.profiles.source import open_profiles
    from simulator.runs import cases, evaluate
    from simulator.stream import Outputs, simulate_streaming

    cfg = Config.model_validate({"battery": {"initial_soc": 0.69, "capacity_wh": 6000.0},
                                 "setpoints": {"ramp_control": {"soc_reserve": 0.0}},
                                 "devices": {"pv_inverter": {}}})  # fmt: skip
    forecast = CloudyDays("none", {})
    profiles = build_profiles(cfg.site, DT)
    whole = simulate(cfg, profiles, Strategy.SCM_RR, forecast, response=Response.for_site(cfg))
    evaluate(whole, cfg, DEFAULT_DEFINITION)  # the streamed outcome's default definition
    runs = cases([Strategy.SCM_RR], ["limiter"], cfg)
    with open_profiles(cfg.site, DT) as source:
        streamed = simulate_streaming(source, runs, forecast, tmp_path, config=cfg, chunk_steps=7001,
                                      outputs=Outputs(timeseries="csv", plots=False))  # fmt: skip
    got = streamed.runs["scm-rr"].kpis
    assert whole.kpis["curtailed_wh"] > 1000.0
    for key in ("curtailed_wh", "curtailed_pct_of_pv"):
        assert got[key] == pytest.approx(whole.kpis[key], rel=1e-9), key
    assert got["energy_wh"]["E_pv"] == pytest.approx(whole.kpis["energy_wh"]["E_pv"], rel=1e-9)
    assert got["ramps"] == whole.kpis["ramps"]
    series = np.loadtxt(tmp_path / "timeseries-scm-rr.csv", delimiter=",", skiprows=1, usecols=(1,))
    np.testing.assert_allclose(series, whole.pv_w)
