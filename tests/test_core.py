"""The decision core, cycle by cycle: inputs in, expected command, mode and reason out."""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
import pytest

from config.schema import Battery, NightCharge, RampControl, Setpoints, Site, Strategy
from controller import core
from controller.decision import (
    CoreState,
    Measurements,
    Mode,
    NightPhase,
    Reason,
    decide,
    setpoint_record,
)
from controller.timeutil import night_date

NOON = 17532 * 86400.0 + 12 * 3600.0  # 2018-01-01 12:00 local
NAMEPLATE = 6740.0
# 10 %/min of 6740 W is 674 W/min: 22.47 W between two samples 2 s apart.
LIMIT_STEP_W = 0.10 * NAMEPLATE * 2.0 / 60.0


def sp_for(
    strategy: Strategy = Strategy.SCM_RR, method: str = "limiter", reserve: float = 0.05, **night: object
) -> core.Record:
    setpoints = Setpoints(
        strategy=strategy,
        night_charge=NightCharge(**night),  # type: ignore[arg-type]
        ramp_control=RampControl(method=method, soc_reserve=reserve),  # type: ignore[arg-type]
    )
    return setpoint_record(setpoints, Battery(), Site())


def paper_sp(strategy: Strategy = Strategy.SCM_RR) -> core.Record:
    return sp_for(strategy, method="paper")


@dataclass
class Cycle:
    pv: float | None
    load: float | None
    soc: float | None
    command: float
    mode: Mode
    reason: Reason = Reason.NONE
    violation: bool = False
    controlled: bool = False
    charge_avail: float | None = None
    discharge_avail: float | None = None
    forecast: bool | None = None
    dt_s: float = 2.0


def run(cycles: list[Cycle], sp: core.Record, t0: float = NOON, spacing_s: float | None = None) -> None:
    """Run the cycles in order; `spacing_s` > 3 periods makes every sample independent (no ramp)."""
    state = CoreState.fresh(int(sp[0].ma_samples))
    t = t0
    for i, c in enumerate(cycles):
        before = state.copy()
        d = decide(
            Measurements(c.pv, c.load, c.soc, c.charge_avail, c.discharge_avail), state, sp, t, c.forecast
        )
        assert state.record.tobytes() == before.record.tobytes(), "decide must not mutate its state"
        assert np.array_equal(state.ring, before.ring), "decide must not mutate its ring"
        got = (round(d.command_w, 6), d.mode, d.reason, d.ramp_violation, d.ramp_controlled)
        want = (round(c.command, 6), c.mode, c.reason, c.violation, c.controlled)
        assert got == want, f"cycle {i}: got {got}, want {want}"
        state = d.state
        t += c.dt_s if spacing_s is None else spacing_s


def test_scm_covers_deficit_and_absorbs_surplus() -> None:
    run(
        [
            Cycle(pv=1000, load=1800, soc=0.5, command=800, mode=Mode.SCM),
            Cycle(pv=1010, load=500, soc=0.5, command=-510, mode=Mode.SCM),
            Cycle(pv=1010, load=1010, soc=0.5, command=0, mode=Mode.SCM),
        ],
        sp_for(Strategy.SCM),
    )


def test_soc_window_is_the_right_way_round() -> None:
    """Charge only while SOC is below the upper limit, discharge only while above the lower limit."""
    run(
        [
            Cycle(pv=0, load=900, soc=0.20, command=0, mode=Mode.SCM, reason=Reason.SOC_LOW),
            Cycle(pv=0, load=900, soc=0.21, command=900, mode=Mode.SCM),
            Cycle(pv=3000, load=500, soc=0.20, command=-2500, mode=Mode.SCM),
            Cycle(pv=3000, load=500, soc=0.70, command=0, mode=Mode.SCM, reason=Reason.SOC_HIGH),
            Cycle(pv=3000, load=4000, soc=0.70, command=1000, mode=Mode.SCM),
        ],
        sp_for(Strategy.SCM),
        spacing_s=60,
    )


def test_available_power_and_inverter_limit_clip() -> None:
    run(
        [
            Cycle(pv=0, load=7000, soc=0.5, command=5000, mode=Mode.SCM, reason=Reason.POWER_LIMIT),
            Cycle(
                pv=0,
                load=3000,
                soc=0.5,
                command=1200,
                mode=Mode.SCM,
                reason=Reason.POWER_LIMIT,
                discharge_avail=1200,
            ),
            Cycle(
                pv=4000,
                load=0,
                soc=0.5,
                command=-800,
                mode=Mode.SCM,
                reason=Reason.POWER_LIMIT,
                charge_avail=800,
            ),
        ],
        sp_for(Strategy.SCM),
        spacing_s=60,
    )


def test_paper_ramp_up_is_smoothed_by_the_moving_average() -> None:
    """Corrected Eq. (2): P_battery = MA - P_PV, so PV + battery follows the moving average."""
    steady = [Cycle(pv=1000, load=1000, soc=0.5, command=0, mode=Mode.SCM) for _ in range(10)]
    # the MA over the last 10 samples after a 1000 -> 2000 W step: (9 * 1000 + 2000) / 10 = 1100 W
    jump = Cycle(
        pv=2000, load=1000, soc=0.5, command=1100 - 2000, mode=Mode.RAMP, violation=True, controlled=True
    )
    # the next sample has no violating slope: back to SCM
    after = Cycle(pv=2000, load=1000, soc=0.5, command=-1000, mode=Mode.SCM)
    run([*steady, jump, after], paper_sp())


def test_paper_ramp_down_discharges() -> None:
    steady = [Cycle(pv=3000, load=3000, soc=0.5, command=0, mode=Mode.SCM) for _ in range(10)]
    drop = Cycle(
        pv=1000, load=3000, soc=0.5, command=2800 - 1000, mode=Mode.RAMP, violation=True, controlled=True
    )
    run([*steady, drop], paper_sp())


def test_paper_ramp_threshold_is_greater_or_equal_per_eq_1() -> None:
    sp = paper_sp()
    base = 2000.0
    below = Cycle(pv=base + LIMIT_STEP_W * 0.99, load=0, soc=0.5, command=0, mode=Mode.SCM)
    below.command = -below.pv  # type: ignore[operator]
    run([Cycle(pv=base, load=0, soc=0.5, command=-base, mode=Mode.SCM), below], sp)
    state = CoreState.fresh(10)
    d1 = decide(Measurements(base, 0, 0.5), state, sp, NOON, None)
    d2 = decide(Measurements(base + LIMIT_STEP_W * 1.0001, 0, 0.5), d1.state, sp, NOON + 2, None)
    assert d2.ramp_violation and d2.mode is Mode.RAMP


def test_scm_strategy_flags_violations_but_never_controls_them() -> None:
    steady = [Cycle(pv=1000, load=1000, soc=0.5, command=0, mode=Mode.SCM) for _ in range(3)]
    jump = Cycle(pv=3000, load=1000, soc=0.5, command=-2000, mode=Mode.SCM, violation=True)
    run([*steady, jump], sp_for(Strategy.SCM))


def test_paper_infeasible_ramp_falls_back_to_scm() -> None:
    """A down-ramp needs a discharge; at the lower SOC limit the battery cannot give it."""
    steady = [Cycle(pv=3000, load=1000, soc=0.2, command=-2000, mode=Mode.SCM) for _ in range(5)]
    drop = Cycle(
        pv=500, load=1000, soc=0.2, command=0, mode=Mode.SCM, reason=Reason.RAMP_INFEASIBLE, violation=True
    )
    run([*steady, drop], paper_sp())


def test_paper_partially_feasible_ramp_is_smoothed_as_far_as_possible_but_not_counted() -> None:
    steady = [Cycle(pv=3000, load=3000, soc=0.5, command=0, mode=Mode.SCM) for _ in range(10)]
    drop = Cycle(
        pv=0,
        load=3000,
        soc=0.5,
        command=1000,
        mode=Mode.RAMP,
        reason=Reason.POWER_LIMIT,
        violation=True,
        discharge_avail=1000,
    )
    run([*steady, drop], paper_sp())


def test_paper_moving_average_warms_up_and_restarts_after_a_gap() -> None:
    sp = paper_sp()
    state = CoreState.fresh(10)
    d = decide(Measurements(1000, 0, 0.5), state, sp, NOON, None)
    assert d.moving_average_w == 1000
    d = decide(Measurements(1010, 0, 0.5), d.state, sp, NOON + 2, None)
    assert d.moving_average_w == pytest.approx(1005)
    # 60 s without a sample: the next one starts the filter afresh and is not compared with the old one
    d = decide(Measurements(4000, 0, 0.5), d.state, sp, NOON + 62, None)
    assert d.moving_average_w == 4000 and not d.ramp_violation


def test_ramp_rate_uses_the_real_time_step() -> None:
    """A 30 W rise violates over 2 s (13.4 %/min) but not over 4 s after a lost sample (6.7 %/min)."""
    sp = sp_for(Strategy.SCM_RR)
    d = decide(Measurements(1000, 0, 0.5), CoreState.fresh(10), sp, NOON, None)
    d2 = decide(Measurements(1030, 0, 0.5), d.state, sp, NOON + 2, None)
    assert d2.ramp_violation
    d3 = decide(Measurements(1030, 0, 0.5), d.state, sp, NOON + 4, None)
    assert not d3.ramp_violation


def test_missing_measurements_give_the_fallback() -> None:
    run(
        [
            Cycle(pv=None, load=1000, soc=0.5, command=0, mode=Mode.FALLBACK, reason=Reason.MISSING_PV),
            Cycle(pv=100, load=None, soc=0.5, command=0, mode=Mode.FALLBACK, reason=Reason.MISSING_LOAD),
            Cycle(pv=100, load=1000, soc=None, command=0, mode=Mode.FALLBACK, reason=Reason.MISSING_SOC),
            Cycle(pv=100, load=1000, soc=0.5, command=900, mode=Mode.SCM),
        ],
        sp_for(Strategy.SCM_RR),
    )


def _night_t(hh: int, mm: int, day: int = 0) -> float:
    return (17532 + day) * 86400.0 + hh * 3600 + mm * 60


def test_night_charge_armed_by_a_cloudy_forecast() -> None:
    sp = sp_for(Strategy.SCM_RR_WF)
    state = CoreState.fresh(10)
    seq = [
        # (time, soc, forecast, expected mode, expected command, expected phase)
        (_night_t(1, 0), 0.3, None, Mode.SCM, 500.0, NightPhase.WAITING),
        (_night_t(1, 30), 0.3, True, Mode.SCM, 500.0, NightPhase.ARMED),
        (_night_t(2, 0), 0.3, True, Mode.NIGHT_CHARGE, -2700.0, NightPhase.CHARGING),
        (_night_t(4, 0), 0.49, True, Mode.NIGHT_CHARGE, -2700.0, NightPhase.CHARGING),
        (_night_t(4, 1), 0.50, True, Mode.SCM, 500.0, NightPhase.DONE),  # target reached
        (_night_t(5, 0), 0.49, True, Mode.SCM, 500.0, NightPhase.DONE),  # no restart the same night
    ]
    for t, soc, fc, mode, cmd, phase in seq:
        d = decide(Measurements(0.0, 500.0, soc), state, sp, t, fc)
        assert (d.mode, d.command_w, d.night_phase) == (mode, cmd, phase), dt.timedelta(seconds=t % 86400)
        state = d.state


def test_night_charge_stops_at_window_end_and_rearms_next_night() -> None:
    sp = sp_for(Strategy.SCM_RR_WF)
    state = CoreState.fresh(10)
    for t, expect in [
        (_night_t(2, 30), Mode.NIGHT_CHARGE),
        (_night_t(7, 59), Mode.NIGHT_CHARGE),
        (_night_t(8, 0), Mode.SCM),
        (_night_t(2, 30, day=1), Mode.NIGHT_CHARGE),
    ]:
        d = decide(Measurements(0.0, 500.0, 0.3), state, sp, t, True)
        assert d.mode is expect
        state = d.state


def test_clear_forecast_means_no_charge_and_unknown_waits() -> None:
    sp = sp_for(Strategy.SCM_RR_WF)
    d = decide(Measurements(0.0, 500.0, 0.3), CoreState.fresh(10), sp, _night_t(2, 30), False)
    assert d.mode is Mode.SCM and d.night_phase is NightPhase.DONE
    d = decide(Measurements(0.0, 500.0, 0.3), CoreState.fresh(10), sp, _night_t(2, 30), None)
    assert d.mode is Mode.SCM and d.night_phase is NightPhase.WAITING
    # the forecast arrives late, within the window: the charge starts then
    d = decide(Measurements(0.0, 500.0, 0.3), d.state, sp, _night_t(3, 0), True)
    assert d.mode is Mode.NIGHT_CHARGE


def test_low_soc_trigger_arms_without_a_cloudy_forecast() -> None:
    sp = sp_for(Strategy.SCM_RR_WF, low_soc_trigger=0.22)
    d = decide(Measurements(0.0, 500.0, 0.21), CoreState.fresh(10), sp, _night_t(1, 30), False)
    assert d.night_phase is NightPhase.ARMED
    d = decide(Measurements(0.0, 500.0, 0.21), d.state, sp, _night_t(2, 0), False)
    assert d.mode is Mode.NIGHT_CHARGE


def test_restart_during_the_window_resumes_the_charge() -> None:
    """A fresh state at 03:00 with the persisted cloudy decision charges straight away."""
    sp = sp_for(Strategy.SCM_RR_WF)
    d = decide(Measurements(0.0, 500.0, 0.3), CoreState.fresh(10), sp, _night_t(3, 0), True)
    assert d.mode is Mode.NIGHT_CHARGE and d.command_w == -2700


def test_night_charge_respects_the_soc_window_and_power() -> None:
    sp = sp_for(Strategy.SCM_RR_WF, target_soc=0.9)
    d = decide(Measurements(0.0, 500.0, 0.70), CoreState.fresh(10), sp, _night_t(3, 0), True)
    assert d.mode is Mode.NIGHT_CHARGE and d.command_w == 0 and d.reason is Reason.SOC_HIGH
    d = decide(Measurements(0.0, 500.0, 0.4, 1000.0, None), CoreState.fresh(10), sp, _night_t(3, 0), True)
    assert d.command_w == -1000 and d.reason is Reason.POWER_LIMIT


def test_night_charge_only_in_the_wf_strategy() -> None:
    for strategy in (Strategy.SCM, Strategy.SCM_RR):
        d = decide(Measurements(0.0, 500.0, 0.3), CoreState.fresh(10), sp_for(strategy), _night_t(3, 0), True)
        assert d.mode is Mode.SCM


def test_window_across_midnight() -> None:
    sp = sp_for(
        Strategy.SCM_RR_WF,
        decision_time=dt.time(22, 0),
        start_time=dt.time(23, 0),
        end_time=dt.time(5, 0),
    )
    d = decide(Measurements(0.0, 500.0, 0.3), CoreState.fresh(10), sp, _night_t(23, 30), True)
    assert d.mode is Mode.NIGHT_CHARGE
    d = decide(Measurements(0.0, 500.0, 0.3), d.state, sp, _night_t(4, 59, day=1), True)
    assert d.mode is Mode.NIGHT_CHARGE
    assert night_date(_night_t(4, 59, day=1), float(sp[0].night_decision_s)) == dt.date(2018, 1, 1)


def test_garbage_numbers_are_not_trusted() -> None:
    """NaN in the compiled core is 'missing'; infinities are the caller's to reject, but must not crash."""
    sp = sp_for(Strategy.SCM_RR)
    d = decide(Measurements(math.nan, 100, 0.5), CoreState.fresh(10), sp, NOON, None)
    assert d.mode is Mode.FALLBACK
