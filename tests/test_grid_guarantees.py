"""What the limiter guarantees at the grid connection, on the series the world sees: the ramp limit over any
60 s window (against the exchange as metered), no step of its own at the ends of the SOC window, the
import and export caps, and the scope it bounds. Each through the one decision core, cycle by cycle and
through the offline engine with the VRFB model and the real loop's lagged response."""

from __future__ import annotations

import numpy as np
import pytest

from config import Config, Strategy
from config.schema import GridLimits, RampControl, Setpoints
from controller.decision import CoreState, Decision, Measurements, Mode, Reason, decide, setpoint_record
from simulator.engine import CloudyDays, RunResult, simulate
from simulator.profiles.base import Profiles

NOON = 17532 * 86400.0 + 12 * 3600.0  # 2018-01-01 12:00 local
DT = 2.0
T0 = 1514800000.0
LIMIT_60S_W = 0.10 * 6740.0  # the ramp limit over 60 s: 10 %/min of the nameplate


def drive(config: Config, series: list[Measurements], t0: float = NOON) -> list[Decision]:
    sp = setpoint_record(config.setpoints, config.battery, config.site)
    state = CoreState.fresh(config.setpoints.ring_samples)
    out = []
    for k, m in enumerate(series):
        d = decide(m, state, sp, t0 + DT * k, None)
        out.append(d)
        state = d.state
    return out


def with_setpoints(**kw: object) -> Config:
    base = Config()
    return base.model_copy(update={"setpoints": base.setpoints.model_copy(update=kw)})


def engine(
    config: Config, pv: np.ndarray, load: np.ndarray, strategy: Strategy = Strategy.SCM_RR
) -> RunResult:
    t = T0 + DT * np.arange(len(pv))
    return simulate(config, Profiles(t, DT, pv, load, "test", "test"), strategy, CloudyDays("none", {}))


def sliding(x: np.ndarray, n: int = 30) -> int:
    """Samples whose change over 60 s reaches the limit (written out here, apart from the project's code)."""
    return int((np.abs(x[n:] - x[:-n]) >= LIMIT_60S_W).sum())


# --- any 60 s window ----------------------------------------------------------------------------------------


def test_the_limiter_keeps_the_grid_within_its_band_of_what_was_metered_a_window_before() -> None:
    """The meter saw a 600 W spike (the battery was late for one cycle): 60 s later, SCM's target would put
    the grid 600 W below that sample, and a utility's sliding window would count it. The limiter keeps the
    exchange within half the limit of the metered value instead."""
    config = Config()
    steady = [Measurements(3000.0, 3000.0, 0.45, battery_w=0.0)] * 40
    spike = [Measurements(3000.0, 3000.0, 0.45, battery_w=-600.0)]  # metered grid +600 W for one cycle
    after = [Measurements(3000.0, 3000.0, 0.45, battery_w=0.0)] * 40
    ds = drive(config, steady + spike + after)
    # one window after the spike's sample, the next sample is compared with it
    k = 40 + 30 - 1
    band = config.setpoints.ramp_control.limiter_rate_fraction * LIMIT_60S_W
    assert ds[k].grid_reference_w is not None and ds[k].grid_reference_w >= 600.0 - band - 1e-6
    assert ds[k].mode is Mode.RAMP
    assert (
        ds[k + 40 - 31].grid_reference_w is not None
    )  # and it returns to SCM's target at the limiter's slope
    back = [d.grid_reference_w for d in ds[k:]]
    assert all(b is not None for b in back)
    steps = np.abs(np.diff(np.asarray(back, dtype=float)))
    slope = config.setpoints.ramp_control.limiter_rate_fraction * LIMIT_60S_W * DT / 60.0
    assert steps.max() <= slope + 1e-6


def test_the_demo_weeks_grid_keeps_the_limit_over_any_window_far_better_than_before() -> None:
    from simulator.profiles import demo_week

    config = Config()
    profiles = demo_week(DT, config.site)
    run = simulate(config, profiles, Strategy.SCM_RR, CloudyDays("none", {}))
    raw = sliding(profiles.pv_w)
    grid = sliding(run.grid_w)
    assert raw == 3979
    assert grid <= 170, "before the window-aware limiter: 546 of 3,979 (SCM+RR)"


# --- no step of our own at the ends of the SOC window ---------------------------------------------------------


@pytest.mark.parametrize("soc0", [0.200, 0.203, 0.205, 0.207, 0.210, 0.212, 0.215, 0.25])
def test_a_hold_into_the_floor_tapers_instead_of_stepping(soc0: float) -> None:
    """PV 4 kW falling to 0 within 40 s under a 4.5 kW load, the battery near its floor. Before: a 1,975 W
    step in one cycle when the reserve ran out (PV's own largest step is 200 W)."""
    n = 1800
    pv = np.full(n, 4000.0)
    pv[300:320] = np.linspace(4000.0, 0.0, 20)
    pv[320:] = 0.0
    load = np.full(n, 4500.0)
    config = Config.model_validate({"battery": {"initial_soc": soc0}})
    run = engine(config, pv, load)
    grid_step = np.abs(np.diff(run.grid_w)).max()
    own = max(np.abs(np.diff(pv)).max(), np.abs(np.diff(load - pv)).max())
    assert grid_step <= own + 1.0, (
        f"a step of {grid_step:.0f} W at the grid, the site's own at most {own:.0f} W"
    )
    assert run.soc.min() >= config.battery.soc_min - 1e-4, "below the floor by the standby draw at most"
    tapered = (run.mode == Mode.RAMP.value) & (run.battery_w > 0)
    if soc0 >= 0.25:
        assert tapered.any(), "with energy left, the limiter holds the ramp by discharging"


def test_a_hold_toward_the_top_tapers_its_charge() -> None:
    """An up-ramp held by charging near soc_max: the charge tapers, the grid never steps more than the site's
    own largest change plus one cycle of the limiter's slope (the taper goes on while PV still rises)."""
    n = 1800
    pv = np.full(n, 500.0)
    pv[300:330] = np.linspace(500.0, 6000.0, 30)
    pv[330:] = 6000.0
    load = np.full(n, 600.0)
    for soc0 in (0.66, 0.68, 0.69):
        run = engine(Config.model_validate({"battery": {"initial_soc": soc0}}), pv, load)
        own = max(np.abs(np.diff(pv)).max(), np.abs(np.diff(load - pv)).max())
        slope = Config().setpoints.ramp_control.limiter_rate_fraction * LIMIT_60S_W * DT / 60.0
        assert np.abs(np.diff(run.grid_w)).max() <= own + slope + 1.0, soc0
        assert run.soc.max() <= Config().battery.soc_max + 1e-9


# --- import and export caps ---------------------------------------------------------------------------------------


def caps(**kw: float | None) -> Config:
    return with_setpoints(grid=GridLimits(**kw))  # type: ignore[arg-type]


def test_the_night_charge_throttles_to_the_import_cap() -> None:
    config = caps(import_limit_w=4000.0)
    config = config.model_copy(update={"setpoints": config.setpoints.model_copy(
        update={"strategy": Strategy.SCM_RR_WF, "ramp_control": RampControl(method="paper")})})  # fmt: skip
    sp = setpoint_record(config.setpoints, config.battery, config.site)
    night = 17532 * 86400.0 + 3 * 3600.0  # 03:00 local: the charge window
    d = decide(
        Measurements(0.0, 3000.0, 0.30), CoreState.fresh(config.setpoints.ring_samples), sp, night, True
    )
    assert d.mode is Mode.NIGHT_CHARGE and d.reason is Reason.IMPORT_CAP
    assert d.command_w == pytest.approx(-(4000.0 - 100.0 - 3000.0)), (
        "2,700 W throttled to the cap less its margin"
    )


def test_the_battery_shaves_a_peak_with_its_whole_window_and_the_limiter_keeps_under_the_cap() -> None:
    """A 6 kW load with no PV and the SOC inside SCM's lower reserve (SCM alone would not discharge): the
    cap of 4 kW is held from the reserve; a PV drop at the cap is ramped without crossing it."""
    n = 900
    pv = np.full(n, 3000.0)
    pv[300:305] = np.linspace(3000.0, 0.0, 5)
    pv[305:] = 0.0
    load = np.full(n, 6500.0)
    config = caps(import_limit_w=4000.0).model_copy(update={"battery": Config().battery.model_copy(
        update={"initial_soc": 0.45})})  # fmt: skip
    run = engine(config, pv, load)
    grid = run.grid_w
    assert grid[20:].max() <= 4000.0 + 1.0, f"peak import {grid[20:].max():.0f} W over the 4 kW cap"
    assert (grid[20:] > 4000.0).sum() == 0
    low = Config.model_validate(
        {"battery": {"initial_soc": 0.23}, "setpoints": {"grid": {"import_limit_w": 4000.0}}}
    )
    run = engine(low, np.zeros(n), np.full(n, 5000.0))
    assert run.grid_w[20:200].max() <= 4000.0 + 1.0, "the reserve below SCM's window holds the cap too"


def test_an_export_cap_is_held_by_charging_while_the_battery_can() -> None:
    n = 900
    pv = np.full(n, 6000.0)
    load = np.full(n, 500.0)
    config = caps(export_limit_w=2000.0).model_copy(update={"battery": Config().battery.model_copy(
        update={"initial_soc": 0.66})})  # fmt: skip  # in SCM's upper reserve: SCM alone would export it all
    run = engine(config, pv, load)
    assert run.grid_w[20:].min() >= -2000.0 - 1.0


def test_caps_are_validated() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        GridLimits(import_limit_w=0.0)
    with pytest.raises(ValidationError):
        GridLimits(export_limit_w=-5.0)
    assert Setpoints().grid.import_limit_w is None and Setpoints().grid.export_limit_w is None


# --- what the limiter bounds ----------------------------------------------------------------------------------


def test_the_scope_pv_output_leaves_the_loads_changes_to_the_grid() -> None:
    """A 2 kW load step with steady PV: the grid scope smooths it with the battery (the load's change is a
    ramp of the exchange); the PV-output scope bounds PV + battery and leaves the load's step to the grid."""
    n = 600
    pv = np.full(n, 3000.0)
    load = np.full(n, 1000.0)
    load[300:] = 3000.0
    grid_scope = engine(Config.model_validate({"battery": {"initial_soc": 0.45}}), pv, load)
    output = Config.model_validate({"battery": {"initial_soc": 0.45},
                                    "setpoints": {"ramp_control": {"scope": "pv_output"}}})  # fmt: skip
    output_scope = engine(output, pv, load)
    settled = slice(200, None)  # after the start, when the limiter takes the exchange as it finds it
    # the meter sees the step for one sample before the battery answers (the loop's delay): that one only
    assert sliding(grid_scope.grid_w[settled]) <= 1
    assert sliding((output_scope.pv_w + output_scope.battery_w)[settled]) == 0
    assert sliding(output_scope.grid_w[settled]) >= 20, (
        "the load's step reaches the grid under the output scope"
    )
