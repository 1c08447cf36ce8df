"""The one time vocabulary: instants, local time across daylight saving, nights, clock specifications."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from config.schema import Battery, NightCharge, Setpoints, Site, Strategy
from controller import timeutil as tu
from controller.decision import CoreState, Measurements, NightPhase, decide, setpoint_record

LISBON = "Europe/Lisbon"


def test_local_seconds_follow_daylight_saving() -> None:
    winter = dt.datetime(2026, 1, 5, 1, 30, tzinfo=dt.UTC)
    summer = dt.datetime(2026, 7, 5, 0, 30, tzinfo=dt.UTC)  # 01:30 local (UTC+1)
    assert tu.local_seconds(winter, LISBON) % 86400 == 5400
    assert tu.local_seconds(summer, LISBON) % 86400 == 5400
    with pytest.raises(ValueError):
        tu.local_seconds(dt.datetime(2026, 1, 5), LISBON)


def test_offsets_follow_daylight_saving_to_the_quarter_hour() -> None:
    before = dt.datetime(2018, 3, 25, 0, 45, tzinfo=dt.UTC).timestamp()  # Lisbon springs forward at 01:00 UTC
    after = dt.datetime(2018, 3, 25, 1, 0, tzinfo=dt.UTC).timestamp()
    assert tu.utc_offsets_s(np.array([before, after]), LISBON).tolist() == [0.0, 3600.0]
    # Lord Howe Island moves by half an hour, at 02:00 local = 15:30 UTC (+10:30 -> +11), a half hour of UTC
    t = dt.datetime(2018, 10, 6, 15, 15, tzinfo=dt.UTC).timestamp()
    offsets = tu.utc_offsets_s(np.array([t, t + 900.0]), "Australia/Lord_Howe")
    assert offsets.tolist() == [10.5 * 3600, 11 * 3600]


@pytest.mark.parametrize("zone", [LISBON, "America/Santiago", "Australia/Lord_Howe", "Asia/Kathmandu", "UTC"])
def test_the_offset_table_of_a_long_span_agrees_with_zoneinfo_at_every_quarter_hour(zone: str) -> None:
    # the table asks the zone every few hours and between probes that differ only: every change of
    # a decade (1970-1980: Lisbon's zone changes of the 1970s included) must still land on its quarter hour
    start = dt.datetime(1970, 1, 1, tzinfo=dt.UTC).timestamp()
    quarters = start + tu.OFFSET_STEP_S * np.arange(10 * 35_064)
    expected = [tu.utc_offset_s(float(t), zone) for t in quarters]
    assert tu.utc_offsets_s(quarters, zone).tolist() == expected


@settings(max_examples=200, deadline=None)
@given(t=st.floats(-2e9, 7e9), zone=st.sampled_from([LISBON, "America/New_York", "Asia/Kolkata", "UTC"]))
def test_the_offset_table_agrees_with_zoneinfo_at_any_instant(t: float, zone: str) -> None:
    assert tu.utc_offsets_s(np.array([t]), zone)[0] == tu.utc_offset_s(t, zone)


def test_local_instant_in_the_spring_gap_and_the_autumn_fold() -> None:
    at = dt.time(1, 30)
    gap = tu.local_instant(dt.date(2018, 3, 25), at, LISBON)  # 01:30 does not exist that night
    assert gap == dt.datetime(2018, 3, 25, 1, 0, tzinfo=dt.UTC)  # the end of the gap
    fold = tu.local_instant(dt.date(2018, 10, 28), at, LISBON)  # 01:30 happens twice
    assert fold == dt.datetime(2018, 10, 28, 0, 30, tzinfo=dt.UTC)  # the first time


def test_iso_and_parse_instant() -> None:
    assert tu.iso_utc(1514973600.0) == "2018-01-03T10:00:00.000Z"
    assert tu.iso_utc(1514973600.0, "auto") == "2018-01-03T10:00:00Z"
    assert tu.parse_instant("2018-01-03T10:00:00", "--start").tzinfo is dt.UTC
    with pytest.raises(ValueError, match="--start: not an ISO 8601 time"):
        tu.parse_instant("yesterday", "--start")
    with pytest.raises(ValueError, match="outside the years"):
        tu.parse_instant("2300-01-01", "--start")


@settings(max_examples=300, deadline=None)
@given(
    t=st.floats(17000 * 86400.0, 21000 * 86400.0),
    decision=st.sampled_from([dt.time(1, 30), dt.time(0, 0), dt.time(22, 0), dt.time(23, 59)]),
)
def test_the_cores_night_index_is_the_vocabularys(t: float, decision: dt.time) -> None:
    """The core computes its night index inline (numba); it must name the night as timeutil does."""
    start = (dt.datetime.combine(dt.date(2000, 1, 1), decision) + dt.timedelta(minutes=1)).time()
    end = (dt.datetime.combine(dt.date(2000, 1, 1), decision) + dt.timedelta(minutes=2)).time()
    night = NightCharge(decision_time=decision, start_time=start, end_time=end)
    sp = setpoint_record(Setpoints(strategy=Strategy.SCM_RR_WF, night_charge=night), Battery(), Site())
    d = decide(Measurements(0.0, 500.0, 0.5), CoreState.fresh(10), sp, t, None)
    assert d.night_phase is NightPhase.WAITING
    assert d.state.field("night_index") == tu.night_index(t, tu.seconds_of_day(decision))
    assert tu.night_date(t, tu.seconds_of_day(decision)) == tu.EPOCH + dt.timedelta(
        days=math.floor((t - tu.seconds_of_day(decision)) / 86400.0)
    )


def test_clock_specs_one_vocabulary() -> None:
    daemon = (tu.ClockKind.REALTIME, tu.ClockKind.ACCELERATED, tu.ClockKind.STEPPED)
    assert tu.ClockSpec.parse("stepped", daemon).stepped
    assert tu.ClockSpec.parse("plant-stepped", daemon).stepped  # the daemon's earlier word
    assert tu.ClockSpec.parse("accelerated:100", daemon).factor == 100.0
    assert str(tu.ClockSpec.parse(" Accelerated:2.5 ")) == "accelerated:2.5"
    assert tu.ClockSpec.parse("system", daemon).kind is tu.ClockKind.REALTIME  # its earlier word
    assert str(tu.ClockSpec.parse("realtime", daemon)) == "realtime"
    with pytest.raises(tu.ClockSpecError, match="not one of accelerated:N, stepped"):
        tu.ClockSpec.parse("realtime", daemon[1:])
    for bad in ("accelerated", "accelerated:0", "accelerated:inf", "stepped:3", "fast"):
        with pytest.raises(tu.ClockSpecError):
            tu.ClockSpec.parse(bad)
