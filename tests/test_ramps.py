"""Ramp-violation counting: the three definitions on constructed series, the counts at the grid, the moving
average."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from config.schema import Battery, RampControl, Setpoints, Site, Strategy
from controller import core, ramps
from controller.decision import CoreState, setpoint_record

PN = 6740.0
DT = 2.0
LIMIT = 10.0


def step_series(n: int = 600, at: int = 300, height: float = 1000.0) -> np.ndarray:
    p = np.zeros(n)
    p[at:] = height
    return p


# --- the paper's definition ----------------------------------------------------------------------------


def test_paper_single_step_is_one_violation() -> None:
    p = step_series()
    mask = ramps.violations(p, DT, PN, LIMIT)
    assert np.flatnonzero(mask).tolist() == [300]
    rr = ramps.ramp_rates(p, DT, PN)
    assert np.isnan(rr[0])
    assert rr[300] == pytest.approx(1000.0 / PN / (DT / 60.0) * 100.0)


def test_paper_limit_is_inclusive() -> None:
    # 20 W in 2 s against 6000 W is exactly 10 %/min
    assert ramps.ramp_rates([0.0, 20.0], 2.0, 6000.0)[1] == 10.0
    assert ramps.count_violations([0.0, 20.0], 2.0, 6000.0, 10.0) == 1
    assert ramps.count_violations([0.0, 19.99], 2.0, 6000.0, 10.0) == 0
    assert ramps.count_violations([20.0, 0.0], 2.0, 6000.0, 10.0) == 1  # down-ramps count too


def test_slow_ramp_below_the_limit_is_no_violation() -> None:
    # 0 -> P_N in 20 min is 5 %/min: below 10 %/min under every definition
    n = int(20 * 60 / DT)
    p = np.concatenate((np.zeros(100), np.linspace(0.0, PN, n), np.full(100, PN)))
    for definition in ramps.DEFINITIONS:
        assert ramps.count_violations(p, DT, PN, LIMIT, definition) == 0, definition
    # ... and the same ramp in 5 min (20 %/min) violates under the windowed definitions
    fast = np.concatenate((np.zeros(100), np.linspace(0.0, PN, int(300 / DT)), np.full(100, PN)))
    assert ramps.count_violations(fast, DT, PN, LIMIT, "sliding-window") > 0
    assert ramps.count_violations(fast, DT, PN, LIMIT, "interval-average") > 0
    # per 2 s sample it is 20 %/min too
    assert ramps.count_violations(fast, DT, PN, LIMIT, "paper") > 0


def test_900_s_average_gives_no_violation() -> None:
    rng = np.random.default_rng(5)
    night = np.zeros(450)  # the series starts at night, as the paper's week does
    day = rng.choice([0.0, PN], size=20_000) * rng.uniform(0.2, 1.0, 20_000)  # worst-case flicker
    p = np.concatenate((night, day, night))
    assert ramps.count_violations(p, DT, PN, LIMIT) > 5000
    avg = ramps.moving_average(p, int(900 / DT))
    assert ramps.count_violations(avg, DT, PN, LIMIT) == 0
    # a 15 min average moves at most P_N per 15 min: 6.7 %/min
    assert np.nanmax(np.abs(ramps.ramp_rates(avg, DT, PN))) <= 100.0 / 15.0 + 1e-9
    # 300 s averaging can still violate (up to 20 %/min)
    assert ramps.count_violations(ramps.moving_average(p, 150), DT, PN, LIMIT) > 0


def test_paper_definition_agrees_with_the_core_flags() -> None:
    setpoints = Setpoints(strategy=Strategy.SCM_RR, ramp_control=RampControl(method="paper"))
    sp = setpoint_record(setpoints, Battery(), Site())
    state = CoreState.fresh(int(sp[0].ma_samples))
    rng = np.random.default_rng(2)
    pv = np.clip(3000 + np.cumsum(rng.normal(0, 30, 3000)), 0, PN)
    pv[rng.integers(0, 3000, 40)] += rng.uniform(-2000, 2000, 40)
    pv = np.clip(pv, 0, PN)
    t0 = 17532 * 86400.0 + 12 * 3600.0
    violation = np.zeros(pv.size, dtype=bool)
    controlled = np.zeros(pv.size, dtype=bool)
    for k, p in enumerate(pv):
        _, _, _, flags, _ = core.step(
            p, 1500.0, 0.45, np.nan, np.nan, np.nan, -1, t0 + DT * k, sp, state.record, state.ring
        )
        violation[k] = bool(flags & core.FLAG_RAMP_VIOLATION)
        controlled[k] = bool(flags & core.FLAG_RAMP_CONTROLLED)
    mask = ramps.violations(pv, DT, float(sp[0].nameplate_w), float(sp[0].ramp_limit_pct_per_min))
    np.testing.assert_array_equal(mask, violation)
    counts = ramps.count_ramps(pv, DT, PN, LIMIT, definition="paper", ramp_controlled=controlled)
    assert counts.original == int(violation.sum()) > 0
    assert counts.commanded == int(controlled.sum()) > 0


# --- sliding window ------------------------------------------------------------------------------------


def test_sliding_window_single_step() -> None:
    p = step_series(height=1000.0)  # 14.8 % of P_N
    mask = ramps.violations(p, DT, PN, LIMIT, "sliding-window")
    # every sample whose 60 s look-back straddles the step: t = 300 .. 329
    assert np.flatnonzero(mask).tolist() == list(range(300, 330))
    assert ramps.count_violations(step_series(height=600.0), DT, PN, LIMIT, "sliding-window") == 0


def test_sliding_window_threshold_is_limit_percent_of_nameplate() -> None:
    p = np.zeros(100)
    p[50:] = 0.10 * 1000.0  # exactly 10 % of a 1000 W nameplate
    assert ramps.count_violations(p, 60.0, 1000.0, 10.0, "sliding-window", window_s=60.0) == 1
    # a longer window scales the threshold: 10 %/min over 120 s is 20 % of P_N
    assert ramps.count_violations(p, 60.0, 1000.0, 10.0, "sliding-window", window_s=120.0) == 0


# --- interval average ----------------------------------------------------------------------------------


def test_interval_average_single_step() -> None:
    at_boundary = step_series(n=900, at=300)  # 300 samples = 10 whole minutes
    mask = ramps.violations(at_boundary, DT, PN, LIMIT, "interval-average")
    assert np.flatnonzero(mask).tolist() == [300]  # first sample of the later interval
    mid = step_series(n=900, at=315, height=PN)  # mid-minute: two half-steps of 50 % each
    assert np.flatnonzero(ramps.violations(mid, DT, PN, LIMIT, "interval-average")).tolist() == [300, 330]
    np.testing.assert_allclose(ramps.interval_averages(mid, DT)[9:12], [0.0, PN / 2, PN])


def test_interval_average_drops_incomplete_interval_and_nan() -> None:
    p = np.zeros(95)
    p[30:60] = np.nan
    avg = ramps.interval_averages(p, DT)
    assert avg.size == 3 and np.isnan(avg[1])
    assert ramps.count_violations(p, DT, PN, LIMIT, "interval-average") == 0


# --- CRR counting ----------------------------------------------------------------------------------------


def three_steps() -> np.ndarray:
    p = np.zeros(20)
    p[5:] = 1000.0
    p[10:] = 0.0
    p[15:] = 2000.0  # violations at 5, 10, 15
    return p


def test_commanded_counts_the_flags_at_raw_violations() -> None:
    p = three_steps()
    flags = np.zeros(20, dtype=bool)
    flags[[5, 15, 17]] = True  # 17 is not a violation of the raw PV: not counted
    c = ramps.count_ramps(p, DT, PN, LIMIT, definition="paper", ramp_controlled=flags)
    assert (c.definition, c.original, c.commanded) == ("paper", 3, 2)
    assert c.crr_commanded == pytest.approx(2 / 3)
    assert c.controlled is None and c.crr is None  # no grid series: the outcome cannot be counted
    assert c.window_s is None
    d = c.as_dict()
    assert d["definition"] == "paper" and d["unit"] == "samples" and d["limit_pct_per_min"] == LIMIT
    assert ramps.count_ramps(np.zeros(20), DT, PN, LIMIT).crr is None


def test_crr_counts_what_the_grid_saw_not_what_was_commanded() -> None:
    """Load 3000 W. The battery absorbs the first PV step, keeps charging one sample too long at the second
    (the grid sees the drop, then the battery's own step back, as when the paper's flowchart snaps back to
    SCM), and misses the third."""
    pv = three_steps()
    battery = np.zeros(20)
    battery[5:11] = -1000.0
    grid = 3000.0 - pv - battery
    flags = np.zeros(20, dtype=bool)
    flags[[5, 10, 15]] = True  # "commanded" at every raw violation
    c = ramps.count_ramps(pv, DT, PN, LIMIT, definition="paper", grid_w=grid, battery_w=battery,
                          ramp_controlled=flags)  # fmt: skip
    assert (c.original, c.commanded, c.controlled) == (3, 3, 1)
    assert c.crr == pytest.approx(1 / 3) and c.crr_commanded == 1.0
    np.testing.assert_array_equal(np.flatnonzero(ramps.violations(grid, DT, PN, LIMIT)), [10, 11, 15])
    assert c.grid_violations == 3  # the one the battery made (11) included
    assert c.output_violations == ramps.count_violations(pv + battery, DT, PN, LIMIT) == 3


def smoothed_step() -> tuple[np.ndarray, np.ndarray]:
    """A 1000 W PV step at sample 300, and a battery that makes PV + battery ramp over 10 min."""
    pv = step_series(n=1200, at=300, height=1000.0)
    target = np.clip((np.arange(1200) - 300) / 300.0, 0.0, 1.0) * 1000.0  # 100 W/min = 1.5 %/min
    return pv, target - pv


@pytest.mark.parametrize("definition", ["sliding-window", "interval-average"])
def test_crr_windowed_counts_the_grid_exchange(definition: str) -> None:
    pv, battery = smoothed_step()
    grid = 2000.0 - pv - battery
    c = ramps.count_ramps(pv, DT, PN, LIMIT, definition=definition, grid_w=grid, battery_w=battery)
    assert c.original > 0
    assert (c.grid_violations, c.output_violations, c.controlled, c.crr) == (0, 0, c.original, 1.0)
    assert c.definition == definition and c.window_s == 60.0
    bare = ramps.count_ramps(pv, DT, PN, LIMIT, definition=definition, grid_w=2000.0 - pv)
    assert (bare.grid_violations, bare.controlled) == (bare.original, 0)


def test_ramps_the_battery_makes_are_counted_too() -> None:
    pv = np.zeros(600)
    battery = np.zeros(600)
    battery[200:] = 2000.0  # a battery that makes a ramp where the PV had none
    c = ramps.count_ramps(pv, DT, PN, LIMIT, definition="sliding-window", grid_w=1000.0 - battery,
                          battery_w=battery)  # fmt: skip
    assert c.original == 0 and c.grid_violations == c.output_violations > 0
    assert c.controlled == 0 and c.crr is None


@pytest.mark.parametrize("definition", ramps.DEFINITIONS)
def test_a_violation_beyond_the_available_power_is_infeasible(definition: str) -> None:
    """A 4000 W PV drop with 1500 W of discharge available: no command could have held the grid."""
    n = 1200
    pv = np.where(np.arange(n) < 600, 5000.0, 1000.0)
    load = np.full(n, 1000.0)
    grid = load - pv  # the battery did nothing
    ch, dis = np.full(n, 5000.0), np.full(n, 1500.0)
    hard = ramps.count_ramps(pv, DT, PN, LIMIT, definition=definition, grid_w=grid, load_w=load,
                             charge_avail_w=ch, discharge_avail_w=dis)  # fmt: skip
    assert hard.original >= 1 and hard.infeasible == hard.original and hard.controlled == 0
    easy = ramps.count_ramps(pv, DT, PN, LIMIT, definition=definition, grid_w=grid, load_w=load,
                             charge_avail_w=ch, discharge_avail_w=np.full(n, 5000.0))  # fmt: skip
    assert easy.infeasible == 0


def test_counts_of_two_periods_add_up() -> None:
    pv = three_steps()
    a = ramps.count_ramps(pv[:12], DT, PN, LIMIT, definition="paper", grid_w=1000.0 - pv[:12])
    b = ramps.count_ramps(pv[12:], DT, PN, LIMIT, definition="paper", grid_w=1000.0 - pv[12:])
    total = a + b
    assert (total.original, total.grid_violations, total.controlled) == (3, 3, 0)
    assert total.commanded is None  # not counted in either
    with pytest.raises(ValueError):
        _ = a + ramps.count_ramps(pv, DT, PN, 5.0)


# --- moving average, helpers -----------------------------------------------------------------------------


def test_moving_average_trailing_and_shorter_at_the_start() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_allclose(ramps.moving_average(x, 3), [1.0, 1.5, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_array_equal(ramps.moving_average(x, 1), x)
    np.testing.assert_allclose(ramps.moving_average(x, 100), np.cumsum(x) / np.arange(1, 7))
    with pytest.raises(ValueError):
        ramps.moving_average(x, 0)


def test_moving_average_skips_nan() -> None:
    x = np.array([np.nan, 2.0, np.nan, np.nan, np.nan, 6.0])
    np.testing.assert_allclose(ramps.moving_average(x, 2), [np.nan, 2.0, 2.0, np.nan, np.nan, 6.0])


def test_moving_average_matches_a_naive_one() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(0, PN, 3000)
    for n in (2, 10, 450, 2999, 3001):
        naive = np.array([x[max(0, k - n + 1) : k + 1].mean() for k in range(x.size)])
        np.testing.assert_allclose(ramps.moving_average(x, n), naive, rtol=1e-12, atol=1e-9)


def test_window_samples_and_definition_errors() -> None:
    assert ramps.window_samples(60.0, 2.0) == 30
    with pytest.raises(ValueError):
        ramps.window_samples(61.0, 2.0)
    with pytest.raises(ValueError):
        ramps.window_samples(1.0, 2.0)
    with pytest.raises(ValueError, match="unknown ramp definition"):
        ramps.violations(np.zeros(3), DT, PN, LIMIT, "daily")
    with pytest.raises(ValueError):
        ramps.count_ramps(np.zeros(3), DT, PN, LIMIT, ramp_controlled=np.zeros(4, dtype=bool))


# --- counting in chunks ----------------------------------------------------------------------------------


def _random_series(n: int, seed: int) -> dict[str, np.ndarray]:
    """PV with steps and noise, a load, a battery that partly answers, NaN holes: every branch of the counts."""
    rng = np.random.default_rng(seed)
    pv = (
        np.cumsum(rng.normal(0.0, 15.0, n))
        + np.where(rng.random(n) < 0.02, rng.normal(0, 400, n), 0).cumsum()
    )
    pv[rng.random(n) < 0.01] = np.nan
    load = 1500.0 + 300.0 * rng.standard_normal(n)
    battery = np.clip(-np.diff(np.concatenate(([0.0], np.nan_to_num(pv)))) * rng.random(n) * 3, -5000, 5000)
    grid = load - pv - battery
    weak = np.repeat(rng.random(n // 100 + 1) < 0.5, 100)[:n]  # stretches where the battery has little
    ch, dis = (rng.uniform(0, 5000, n) * np.where(weak, 0.01, 1.0) for _ in range(2))
    command = battery + 30.0 + np.where(rng.random(n) < 0.3, rng.normal(0, 300, n), 0.0)
    command[rng.random(n) < 0.01] = np.nan
    soc = np.clip(0.45 + np.cumsum(rng.normal(0.0, 0.004, n)), 0.1, 0.8)  # reaches both ends of the window
    return {"pv": pv, "load": load, "battery": battery, "grid": grid, "ch": ch, "dis": dis,
            "flags": rng.random(n) < 0.5, "cmd": command, "soc": soc}  # fmt: skip


LOOP = ramps.Loop(soc_min=0.2, soc_max=0.7, standby_w=30.0, discharge_max_w=4000.0, soc_resolution=0.01)


def _chunked(s: dict[str, np.ndarray], cuts: list[int], counter: ramps.RampCounter) -> ramps.RampCounts:
    edges = [0, *cuts, len(s["pv"])]
    for a, b in itertools.pairwise(edges):
        ch, dis = s["ch"][a:b], s["dis"][a:b]
        counter.add(s["pv"][a:b], grid_w=s["grid"][a:b], battery_w=s["battery"][a:b], load_w=s["load"][a:b],
                    available=lambda at, ch=ch, dis=dis: (ch[at], dis[at]), ramp_controlled=s["flags"][a:b],
                    bucket=np.arange(a, b) // 997, battery_cmd_w=s["cmd"][a:b], soc=s["soc"][a:b])  # fmt: skip
    return counter.counts()


@pytest.mark.parametrize("definition", ramps.DEFINITIONS)
@pytest.mark.parametrize("window_s", [60.0, 14.0])
def test_counting_in_chunks_gives_the_whole_series_counts_exactly(definition: str, window_s: float) -> None:
    s = _random_series(20_000, seed=3)
    whole = ramps.count_ramps(
        s["pv"], DT, PN, LIMIT, definition=definition, window_s=window_s, grid_w=s["grid"],
        battery_w=s["battery"], load_w=s["load"], charge_avail_w=s["ch"], discharge_avail_w=s["dis"],
        standby_w=30.0, ramp_controlled=s["flags"], battery_cmd_w=s["cmd"], soc=s["soc"], loop=LOOP,
    )  # fmt: skip
    assert whole.original > 20 and whole.infeasible and whole.controlled and whole.output_violations
    assert whole.causes is not None and all(n > 0 for n in whole.causes.samples.values()), whole.causes
    rng = np.random.default_rng(1)
    for cuts in ([], [1], [5, 6, 7, 19_999], sorted(rng.choice(20_000, 80, replace=False).tolist())):
        counter = ramps.RampCounter(DT, PN, LIMIT, definition=definition, window_s=window_s, standby_w=30.0,
                                    loop=LOOP)  # fmt: skip
        assert _chunked(s, cuts, counter) == whole, cuts
        per_bucket = counter.bucket_counts()
        assert per_bucket[:, ramps.ORIGINAL].sum() == whole.original and len(per_bucket) >= 20_000 // 997


def test_counting_in_chunks_without_grid_or_battery_leaves_those_counts_out() -> None:
    s = _random_series(3000, seed=4)
    counter = ramps.RampCounter(DT, PN, LIMIT)
    for a in range(0, 3000, 700):
        counter.add(s["pv"][a : a + 700])
    assert counter.counts() == ramps.count_ramps(s["pv"], DT, PN, LIMIT)
    assert counter.counts().controlled is None and counter.counts().infeasible is None
    with pytest.raises(ValueError, match="same series"):
        counter.add(s["pv"][:10], grid_w=s["grid"][:10])
