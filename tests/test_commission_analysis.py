"""The commissioning analysis on synthetic step responses: first-order lags of known time constant, dead
time, a gain error, and each of the wrong signs a site can have, told apart."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.commissioning.analysis import (
    Limits,
    Sample,
    StepResponse,
    analyse_step,
    crossing_time,
    format_verdict,
    judge,
    step_checks,
)

STANDBY_W = -30.0  # what the inverter reads at 0 W
LOAD_W = 1000.0


def hold(
    from_w: float,
    to_w: float,
    *,
    tau_s: float,
    hold_s: float,
    sample_s: float = 0.1,
    dead_s: float = 0.0,
    gain: float = 1.0,
    battery_sign: float = 1.0,
    grid_sign: float = 1.0,
    setpoint_sign: float = 1.0,
    noise_w: float = 0.0,
    seed: int = 1,
) -> list[Sample]:
    """Samples of a hold after the command moved from `from_w` to `to_w` at t = 0, through a first-order
    lag; the `*_sign` arguments reverse what a wrongly configured site reverses."""
    rng = random.Random(seed)
    out = []
    t = sample_s * rng.random()
    while t < hold_s:
        reached = 0.0 if t < dead_s else -math.expm1(-(t - dead_s) / tau_s) if tau_s > 0 else 1.0
        true_w = setpoint_sign * (from_w + gain * (to_w - from_w) * reached) + STANDBY_W
        grid_w = LOAD_W - true_w
        out.append(Sample(t, battery_sign * true_w + rng.gauss(0, noise_w), grid_sign * grid_w))
        t += sample_s
    return out


def step(
    from_w: float = 0.0, to_w: float = -1000.0, *, tau_s: float = 1.0, hold_s: float = 10.0, **kw: float
) -> StepResponse:
    before = hold(from_w, from_w, tau_s=tau_s, hold_s=hold_s, **kw)
    during = hold(from_w, to_w, tau_s=tau_s, hold_s=hold_s, **kw)
    return analyse_step("charge" if to_w < from_w else "discharge", from_w, to_w, hold_s, before, during)


@pytest.mark.parametrize("tau_s", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("to_w", [-1000.0, 1000.0])
def test_a_first_order_lag_gives_its_time_constant_and_passes(tau_s: float, to_w: float) -> None:
    r = step(0.0, to_w, tau_s=tau_s, hold_s=12 * tau_s, sample_s=0.05 * tau_s)
    assert r.t63_s == pytest.approx(tau_s, rel=0.02)
    assert r.t90_s == pytest.approx(tau_s * math.log(10.0), rel=0.02)
    assert r.battery_change_w == pytest.approx(to_w, rel=1e-3)
    assert r.before_battery_w == pytest.approx(STANDBY_W)  # the standby offset cancels out of the change
    assert abs(r.error_pct) < 0.1
    assert all(c.passed for c in step_checks(r, Limits(t90_max_s=10 * tau_s))), step_checks(r, Limits())


@settings(max_examples=60, deadline=None)
@given(
    tau_s=st.floats(0.1, 5.0),
    sample_share=st.floats(0.02, 0.2),
    size_w=st.floats(100.0, 5000.0),
    discharge=st.booleans(),
    seed=st.integers(0, 10_000),
)
def test_t63_is_the_time_constant_whatever_the_sampling(
    tau_s: float, sample_share: float, size_w: float, discharge: bool, seed: int
) -> None:
    """Sampled every 2 to 20 % of the time constant at a random phase, with 0.5 % of noise: t63 within 10 %."""
    to_w = size_w if discharge else -size_w
    r = step(0.0, to_w, tau_s=tau_s, hold_s=10 * tau_s, sample_s=sample_share * tau_s,
             noise_w=0.005 * size_w, seed=seed)  # fmt: skip
    assert r.t63_s is not None and abs(r.t63_s - tau_s) <= 0.10 * tau_s


def test_dead_time_adds_to_the_response_time() -> None:
    r = step(tau_s=1.0, dead_s=0.4)
    assert r.t63_s == pytest.approx(1.4, rel=0.03)
    assert r.t90_s == pytest.approx(0.4 + math.log(10.0), rel=0.03)
    assert [c.passed for c in step_checks(r, Limits())] == [True, True, True, True]
    slow = step_checks(r, Limits(t90_max_s=2.0))[2]
    assert not slow.passed and "t90 2.7" in slow.detail and "at most 2 s" in slow.detail


def test_a_gain_error_fails_the_steady_state_check_with_its_figures() -> None:
    r = step(to_w=1000.0, gain=0.8)
    assert r.error_w == pytest.approx(-200.0, abs=1.0) and r.error_pct == pytest.approx(-20.0, abs=0.1)
    assert r.t63_s == pytest.approx(1.0, rel=0.03)  # timed on the change it made, not on the command
    checks = step_checks(r, Limits())
    assert [c.passed for c in checks] == [True, True, True, False]
    assert "error -200 W, -20.0 % of the step (at most 10 %)" in checks[3].detail


def test_a_battery_reading_of_the_other_sign_is_told_from_a_reversed_setpoint() -> None:
    reading = step_checks(step(to_w=1000.0, battery_sign=-1.0), Limits())
    assert [c.passed for c in reading] == [False, True, False, False]
    assert "battery power register reads with the other sign" in reading[0].detail

    setpoint = step_checks(step(to_w=1000.0, setpoint_sign=-1.0), Limits())
    assert [c.passed for c in setpoint] == [False, False, False, False]
    assert "the setpoint's sign is reversed" in setpoint[0].detail


def test_a_grid_meter_of_the_other_sign_is_pointed_out() -> None:
    checks = step_checks(step(to_w=-1000.0, grid_sign=-1.0), Limits())
    assert [c.passed for c in checks] == [True, False, True, True]
    assert "moved with the command" in checks[1].detail and "grid_meter.invert_power" in checks[1].detail


def test_an_inverter_that_does_not_follow_fails_every_check() -> None:
    r = step(to_w=-1000.0, gain=0.0)
    assert r.t63_s is None and r.t90_s is None
    checks = step_checks(r, Limits())
    assert not any(c.passed for c in checks)
    assert "too little" in checks[0].detail and "does not see the step" in checks[1].detail
    assert "not reached" in checks[2].detail


def test_crossing_time_interpolates_between_samples() -> None:
    ramp = [Sample(0.5 * k, 100.0 * k, 0.0) for k in range(1, 11)]  # 200 W/s from 0 at t = 0
    assert crossing_time(ramp, 0.0, 1000.0, 0.63) == pytest.approx(3.15)
    assert crossing_time(ramp, 0.0, 1000.0, 0.9) == pytest.approx(4.5)
    assert crossing_time(ramp, 0.0, -1000.0, 0.5) is None  # never reached the other way
    assert crossing_time(ramp, 0.0, 0.0, 0.5) is None


def test_the_verdict_lists_every_check_with_its_figures() -> None:
    charge = step(0.0, -1000.0, tau_s=1.0)
    discharge = step(0.0, 1000.0, tau_s=1.0)
    v = judge([charge, discharge])
    assert v.passed and v.lag_s == pytest.approx(1.0, rel=0.02)
    lines = format_verdict(v, offset_w=STANDBY_W)
    assert lines[-1] == "verdict: PASS (all 8 checks)"
    lag = lines[-2].removeprefix("lag (t63, the first-order time constant): ")
    assert float(lag.split(" s;")[0]) == pytest.approx(1.0, rel=0.02) and "reads -30 W" in lag
    assert sum("  pass  " in line for line in lines) == 8
    assert not any("-0 W" in line or "-0.0 %" in line for line in lines)
    failed = judge([charge, step(0.0, 1000.0, battery_sign=-1.0)])
    assert not failed.passed
    assert format_verdict(failed)[-1] == "verdict: FAIL (3 of 8 checks failed)"
