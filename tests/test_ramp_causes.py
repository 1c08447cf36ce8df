"""The cause of each sliding-window violation of the grid (`controller.ramps.causes`), on loops built here:
a controller that measures, then commands, and an inverter that follows with a first-order lag."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller import ramps

DT, PN, LIMIT = 2.0, 6740.0, 10.0  # 674 W over 60 s
STANDBY, TAU = 30.0, 1.0
LOOP = ramps.Loop(soc_min=0.2, soc_max=0.7, standby_w=STANDBY, period_s=DT, time_constant_s=TAU)
N = 400


def inverter(command: np.ndarray, tau: float = TAU) -> np.ndarray:
    """The metered power of an inverter that moves toward each command with a first-order lag, read at
    the start of each step, before that step's command acts (+ = discharge, standby drawn); it starts
    settled on the first command."""
    keep = math.exp(-DT / tau) if tau > 0 else 0.0
    power, metered = float(command[0]), np.empty(command.size)
    for k, c in enumerate(command):
        metered[k] = power - STANDBY
        power = c + (power - c) * keep
    return metered


def causes(net: np.ndarray, command: np.ndarray | None, battery: np.ndarray, soc: float = 0.45,
           discharge_w: float = 5000.0) -> ramps.CauseCounts:  # fmt: skip
    """The causes `count_ramps` gives the grid exchange ``net - battery``."""
    counts = ramps.count_ramps(
        np.zeros(N), DT, PN, LIMIT, definition="sliding-window", grid_w=net - battery, battery_w=battery,
        load_w=net, charge_avail_w=np.full(N, 5000.0), discharge_avail_w=np.full(N, discharge_w),
        standby_w=STANDBY, battery_cmd_w=command, soc=np.full(N, soc), loop=LOOP,
    )  # fmt: skip
    assert counts.causes is not None and counts.series is not None
    grid = counts.series["grid"]
    assert sum(counts.causes.samples.values()) == grid.sliding_window
    assert sum(counts.causes.events.values()) == grid.sliding_events
    return counts.causes


def step(height: float, at: int = 100) -> np.ndarray:
    return np.where(np.arange(N) >= at, height, 0.0)


def test_a_step_the_loop_answers_one_sample_late_is_delay() -> None:
    """The load rises 1500 W between two samples: the grid sees it at the sample that shows it (the
    controller has not answered yet) and, a window later, compares with that sample."""
    net = step(1500.0)
    command = net.copy()  # the controller holds the grid: it commands the net load, at once
    c = causes(net, command, inverter(command))
    assert c.samples == {"delay": 2, "soc-limit": 0, "power-limit": 0, "controller": 0}  # samples 100, 130
    assert c.events["delay"] == 2  # a window apart: two events
    # the same battery answering within the sample (the ideal response): nothing to attribute
    ideal = ramps.count_ramps(np.zeros(N), DT, PN, LIMIT, grid_w=net - (command - STANDBY))
    assert ideal.series is not None and ideal.series["grid"].sliding_window == 0


def test_without_the_command_no_violation_is_delay() -> None:
    net = step(1500.0)
    c = causes(net, None, inverter(net.copy()))
    assert c.samples == {"delay": 0, "soc-limit": 0, "power-limit": 0, "controller": 2}


def test_a_step_beyond_the_available_power_is_power_limit() -> None:
    """A 6000 W step with 3000 W of discharge available: the grid rises by 3000 W and stays there (power);
    the first sample also saw the 3000 W the battery gave a sample later, and the window after it compares
    with that sample (delay)."""
    net = step(6000.0)
    command = np.minimum(net, 3000.0)
    c = causes(net, command, inverter(command), discharge_w=3000.0)
    assert c.samples == {"delay": 1, "soc-limit": 0, "power-limit": 30, "controller": 0}  # 100-129; 130
    assert c.events == {"delay": 0, "soc-limit": 0, "power-limit": 1, "controller": 0}


def test_a_step_the_soc_window_forbids_is_soc_limit() -> None:
    """At soc_min the controller may not discharge: a load step reaches the grid whole."""
    net = 2000.0 + step(1500.0)
    command = np.zeros(N)
    c = causes(net, command, inverter(command), soc=0.2)
    assert c.samples == {"delay": 0, "soc-limit": 30, "power-limit": 0, "controller": 0}
    assert c.events["soc-limit"] == 1


def test_what_the_soc_window_allows_and_the_controller_did_not_do_is_the_controller() -> None:
    """At soc_min the PV rises 1500 W under a 3000 W load: the battery could have charged to hold the
    grid, the controller (self-consumption, no ramp control) did not."""
    net = 3000.0 - step(1500.0)
    command = np.zeros(N)
    c = causes(net, command, inverter(command), soc=0.2)
    assert c.samples == {"delay": 0, "soc-limit": 0, "power-limit": 0, "controller": 30}


def test_a_battery_the_controller_steps_is_the_controller() -> None:
    """The controller's own 2000 W step, with the load flat: the inverter delivers it from sample 101
    (controller, 101-129); a window after sample 100, which the step had not reached yet, the grid
    compares with what the command had been there (delay, 130)."""
    net = np.full(N, 1000.0)
    command = 1000.0 + step(2000.0)
    c = causes(net, command, inverter(command))
    assert c.samples == {"delay": 1, "soc-limit": 0, "power-limit": 0, "controller": 29}
    assert c.events == {"delay": 0, "soc-limit": 0, "power-limit": 0, "controller": 1}


def test_an_inverter_that_does_not_follow_is_no_delay() -> None:
    """The controller answers a load step, the inverter stays where it was (frozen): past the lag of one
    period plus three time constants the violation is no longer the loop's delay."""
    net = step(1500.0)
    command = net.copy()
    frozen = np.full(N, -STANDBY)
    c = causes(net, command, frozen)
    assert c.samples == {"delay": 1, "soc-limit": 0, "power-limit": 0, "controller": 29}
    assert c.events["controller"] == 1


def test_the_delay_lasts_one_period_plus_three_time_constants() -> None:
    share = [LOOP.lag_share(k * DT) for k in range(5)]
    np.testing.assert_allclose(share, [1.0, math.exp(-2.0), math.exp(-4.0), 0.0, 0.0])
    assert LOOP.horizon_s == DT + 3 * TAU
    instant = ramps.Loop(0.2, 0.7, time_constant_s=0.0)
    assert (instant.lag_share(0.0), instant.lag_share(2.0)) == (1.0, 0.0)


@pytest.mark.parametrize("cuts", [[], [100], [99, 100, 101, 129, 130, 131], list(range(7, N, 13))])
def test_causes_do_not_depend_on_the_chunks(cuts: list[int]) -> None:
    net = step(6000.0) + 700.0 * np.sin(np.arange(N) / 9.0)
    command = np.minimum(net, 3000.0)
    battery = inverter(command)
    soc = np.linspace(0.25, 0.19, N)
    whole = ramps.count_ramps(
        np.zeros(N), DT, PN, LIMIT, grid_w=net - battery, battery_w=battery, load_w=net,
        charge_avail_w=np.full(N, 5000.0), discharge_avail_w=np.full(N, 3000.0), standby_w=STANDBY,
        battery_cmd_w=command, soc=soc, loop=LOOP,
    )  # fmt: skip
    assert whole.causes is not None and sum(whole.causes.samples.values()) > 40
    counter = ramps.RampCounter(DT, PN, LIMIT, standby_w=STANDBY, loop=LOOP)
    edges = [0, *cuts, N]
    for a, b in itertools.pairwise(edges):
        counter.add(np.zeros(b - a), grid_w=(net - battery)[a:b], battery_w=battery[a:b], load_w=net[a:b],
                    available=lambda at: (np.full(at.size, 5000.0), np.full(at.size, 3000.0)),
                    battery_cmd_w=command[a:b], soc=soc[a:b])  # fmt: skip
    assert counter.counts() == whole


def test_counts_add_up_and_read_back() -> None:
    a = ramps.CauseCounts({"delay": 1, "soc-limit": 2, "power-limit": 3, "controller": 4},
                          {"delay": 1, "soc-limit": 0, "power-limit": 1, "controller": 0})  # fmt: skip
    assert (a + ramps.CauseCounts.zero()) == a
    assert ramps.CauseCounts.from_dict(a.as_dict()) == a
    tally = ramps.EventTally(gap=3)
    assert [tally.add(p, c) for p, c in ((0, 2), (1, 1), (2, 1), (9, 3))] == [None, None, None, 1]
    assert tally.close() == 3 and tally.events.tolist() == [0, 1, 0, 1]


def test_the_daemons_watch_counts_what_the_offline_count_does() -> None:
    """Cycle by cycle, `SlidingWatch` (the daemon's) gives each violation the cause `count_ramps` gives
    it over the whole series, and groups them into the same events."""
    rng = np.random.default_rng(11)
    n = 6000
    net = (
        2000.0 + np.cumsum(rng.normal(0.0, 20.0, n)) + np.where(rng.random(n) < 0.01, 1.0, 0.0).cumsum() * 900
    )
    net = np.where((np.arange(n) // 700) % 3 == 1, net + 2500.0, net)  # steps beyond the power, at times
    command = np.clip(net, -5000.0, 3000.0)
    command[rng.random(n) < 0.002] += 3000.0  # the controller's own steps
    battery = inverter(command)
    battery[(np.arange(n) // 500) % 7 == 3] = -STANDBY  # an inverter that stops following, at times
    soc = np.clip(0.45 + 0.3 * np.sin(np.arange(n) / 500.0), 0.15, 0.75)  # both ends of the window
    discharge = np.full(n, 3000.0)
    offline = ramps.count_ramps(
        np.zeros(n), DT, PN, LIMIT, grid_w=net - battery, battery_w=battery, load_w=net,
        charge_avail_w=np.full(n, 5000.0), discharge_avail_w=discharge, standby_w=STANDBY,
        battery_cmd_w=command, soc=soc, loop=LOOP,
    )  # fmt: skip
    assert offline.causes is not None and min(offline.causes.samples.values()) > 0, offline.causes
    watch, tally = ramps.SlidingWatch(), ramps.EventTally(gap=60.0 - 0.25 * DT)
    samples = dict.fromkeys(ramps.CAUSES, 0)
    events = 0
    t0 = 1.5e9
    for k in range(n):
        got = watch.update(t0 + DT * k + rng.uniform(-0.05, 0.05), float(net[k] - battery[k]), float(battery[k]),
                           float(command[k]), float(soc[k]), 5000.0, float(discharge[k]), nameplate_w=PN,
                           limit_pct_per_min=LIMIT, loop=LOOP)  # fmt: skip
        if got.cause is not None:
            samples[got.cause] += 1
            events += got.new_event
            tally.add(t0 + DT * k, ramps.CAUSES.index(got.cause))
    tally.close()
    assert samples == offline.causes.samples
    assert events == sum(offline.causes.events.values())
    assert dict(zip(ramps.CAUSES, tally.events.tolist(), strict=True)) == offline.causes.events
