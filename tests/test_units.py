"""The split of the battery command across several inverter units, and the SOC and available power of
the whole (`controller.units`): pure functions, a list of cases each."""

from __future__ import annotations

import math

import pytest

from controller.units import (
    UnitCapacity,
    combined_available,
    combined_soc,
    split_by_available,
    split_per_phase,
    unit_available,
)

THREE = [
    UnitCapacity(2500.0, 2500.0, "L1"),
    UnitCapacity(2500.0, 2500.0, "L2"),
    UnitCapacity(2500.0, 2500.0, "L3"),
]


@pytest.mark.parametrize(
    ("total", "units", "expected"),
    [
        (3000.0, THREE, [1000.0, 1000.0, 1000.0]),
        (-1500.0, THREE, [-500.0, -500.0, -500.0]),
        (0.0, THREE, [0.0, 0.0, 0.0]),
        # in proportion to the available power on the side of the command
        (3000.0, [UnitCapacity(0.0, 3000.0), UnitCapacity(5000.0, 1000.0)], [2250.0, 750.0]),
        (-3000.0, [UnitCapacity(1000.0, 3000.0), UnitCapacity(2000.0, 0.0)], [-1000.0, -2000.0]),
        # beyond the sum: every unit at its available power, never beyond
        (9000.0, THREE, [2500.0, 2500.0, 2500.0]),
        (-9000.0, [UnitCapacity(1000.0, 0.0), UnitCapacity(2000.0, 0.0)], [-1000.0, -2000.0]),
        # nothing available on that side: nothing commanded
        (1000.0, [UnitCapacity(2000.0, 0.0)], [0.0]),
        (math.nan, THREE, [0.0, 0.0, 0.0]),
    ],
)
def test_split_by_available_power_stays_within_each_unit(
    total: float, units: list[UnitCapacity], expected: list[float]
) -> None:
    shares = split_by_available(total, units)
    assert shares == pytest.approx(expected)
    for share, unit in zip(shares, units, strict=True):
        assert -unit.charge_w - 1e-9 <= share <= unit.discharge_w + 1e-9


def test_a_unit_out_gets_nothing_and_the_others_carry_its_share_within_their_limits() -> None:
    out = [UnitCapacity(2500.0, 2500.0), UnitCapacity(0.0, 0.0), UnitCapacity(2500.0, 2500.0)]
    assert split_by_available(4500.0, out) == pytest.approx([2250.0, 0.0, 2250.0])
    assert split_by_available(5000.0, out) == pytest.approx([2500.0, 0.0, 2500.0])  # N+1: the battery's 5 kW
    assert split_by_available(6000.0, out) == pytest.approx([2500.0, 0.0, 2500.0])  # the rest is unplaced


def test_split_per_phase_evens_out_the_phases_grid_exchange() -> None:
    # L1 imports 2000 W, L2 500 W, L3 exports 300 W without the battery; 3000 W of discharge to place
    shares = split_per_phase(3000.0, THREE, {"L1": 2000.0, "L2": 500.0, "L3": -300.0})
    assert shares == pytest.approx([2250.0, 750.0, 0.0])
    assert sum(shares) == pytest.approx(3000.0)  # the total stays the core's command
    # charging takes from the phase that exports first, and balances what is left
    shares = split_per_phase(-3000.0, THREE, {"L1": 2000.0, "L2": 500.0, "L3": -300.0})
    assert shares == pytest.approx([0.0, -1100.0, -1900.0])
    after = [2000.0 + 0.0, 500.0 + 1100.0, -300.0 + 1900.0]  # each phase's import after the command
    assert after[1] == pytest.approx(after[2])


def test_split_per_phase_never_charges_one_phase_while_discharging_another() -> None:
    shares = split_per_phase(500.0, THREE, {"L1": 3000.0, "L2": 0.0, "L3": -3000.0})
    assert all(s >= 0.0 for s in shares) and sum(shares) == pytest.approx(500.0)
    assert shares == pytest.approx([500.0, 0.0, 0.0])


def test_split_per_phase_within_the_limits_and_around_a_unit_out() -> None:
    units = [
        UnitCapacity(2500.0, 2500.0, "L1"),
        UnitCapacity(0.0, 0.0, "L2"),
        UnitCapacity(2500.0, 2500.0, "L3"),
    ]
    shares = split_per_phase(4000.0, units, {"L1": 3000.0, "L2": 3000.0, "L3": 300.0})
    assert shares == pytest.approx([2500.0, 0.0, 1500.0])  # L1 at its limit, L2 has no unit in service
    # two units on one phase share that phase's command by their available power
    two = [
        UnitCapacity(1000.0, 1000.0, "L1"),
        UnitCapacity(3000.0, 3000.0, "L1"),
        UnitCapacity(2000.0, 2000.0, "L2"),
    ]
    shares = split_per_phase(2000.0, two, {"L1": 4000.0, "L2": 0.0})
    assert shares == pytest.approx([500.0, 1500.0, 0.0])
    # beyond the phases' sum: each at its limit
    assert split_per_phase(9000.0, THREE, {"L1": 0.0, "L2": 0.0, "L3": 0.0}) == pytest.approx([2500.0] * 3)


@pytest.mark.parametrize(
    "phase_net",
    [None, {"L1": 100.0, "L2": 200.0}, {"L1": 100.0, "L2": 200.0, "L3": math.nan}],
    ids=["no readings", "a phase missing", "a phase not a number"],
)
def test_split_per_phase_without_every_phase_reading_splits_by_available_power(
    phase_net: dict[str, float] | None,
) -> None:
    assert split_per_phase(3000.0, THREE, phase_net) == pytest.approx([1000.0, 1000.0, 1000.0])


def test_unit_available_is_the_report_within_the_unit_limit() -> None:
    assert unit_available(1800.0, 2500.0) == 1800.0
    assert unit_available(4000.0, 2500.0) == 2500.0
    assert unit_available(None, 2500.0) == 2500.0  # a unit that reports none: its configured limit
    assert unit_available(-5.0, 2500.0) == 0.0
    assert unit_available(math.inf, 2500.0) == 2500.0


def test_combined_available_sums_the_units_and_counts_a_shared_bms_limit_once() -> None:
    assert combined_available([2500.0, 2500.0, 2500.0], [2500.0] * 3, "shared") == 7500.0
    # every unit reports less than its rating: the one BMS limits, and it is seen three times
    assert combined_available([2000.0, 2000.0, 2000.0], [2500.0] * 3, "shared") == 2000.0
    # separate batteries: each unit's own limit, summed
    assert combined_available([2000.0, 2000.0, 2000.0], [2500.0] * 3, "per-unit") == 6000.0
    # one unit at its rating: the battery gives at least that, the sum stands
    assert combined_available([3000.0, 2000.0], [3000.0, 2500.0], "shared") == 5000.0
    assert combined_available([], [], "shared") == 0.0


def test_combined_soc_median_of_one_bms_or_capacity_weighted_mean_of_several() -> None:
    assert combined_soc([0.50, 0.51, 0.90], [1 / 3] * 3, "shared") == pytest.approx(0.51)  # robust to one
    assert combined_soc([0.50, 0.52], [0.5, 0.5], "shared") == pytest.approx(0.51)
    assert combined_soc([0.40, 0.80], [0.75, 0.25], "per-unit") == pytest.approx(0.50)
    # a unit without a SOC drops out, the others' weights renormalised
    assert combined_soc([0.40, None, 0.80], [0.5, 0.25, 0.25], "per-unit") == pytest.approx(
        0.40 * 2 / 3 + 0.80 / 3
    )
    assert combined_soc([None, None], [0.5, 0.5], "shared") is None
