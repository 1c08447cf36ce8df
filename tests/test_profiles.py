"""Profiles: the strict CSV reader, resampling, pvlib on real irradiance, the standard load, the weather
inputs, the embedded demo week, and one specific one-line reason for each bad input."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest

from config.schema import Setpoints, Site
from controller import ramps
from simulator import profiles as P
from simulator.profiles import ProfileError, Profiles, demo

DATA = Path(__file__).parent / "data"
HOPE = DATA / "hope_melpitz_2013-09-08_1s_ghi.csv"
BSRN = DATA / "bsrn_payerne_2016-06_1min.csv"

EVORA = Site.model_validate({})
MELPITZ = Site.model_validate(
    {"name": "Melpitz", "latitude_deg": 51.525, "longitude_deg": 12.928, "altitude_m": 87, "timezone": "UTC"}
)
PAYERNE = Site.model_validate(
    {"name": "Payerne", "latitude_deg": 46.815, "longitude_deg": 6.944, "altitude_m": 491, "timezone": "UTC"}
)
T0 = dt.datetime(2018, 1, 1, tzinfo=dt.UTC).timestamp()


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def series_csv(
    path: Path, t_utc: np.ndarray, values: np.ndarray, fmt: str = "z", column: str = "pv_w"
) -> Path:
    """A two-column CSV; fmt: z = ISO with Z, offset = +01:00 local, naive = naive UTC, unix = seconds."""
    lines = [f"timestamp,{column}"]
    for t, v in zip(t_utc, values, strict=True):
        when = dt.datetime.fromtimestamp(float(t), dt.UTC)
        if fmt == "z":
            stamp = when.isoformat().replace("+00:00", "Z")
        elif fmt == "offset":
            stamp = when.astimezone(dt.timezone(dt.timedelta(hours=1))).isoformat()
        elif fmt == "naive":
            stamp = when.replace(tzinfo=None).isoformat(sep=" ")
        else:
            stamp = f"{t:.3f}"
        lines.append(f"{stamp},{'' if math.isnan(v) else repr(float(v))}")
    return write(path, "\n".join(lines) + "\n")


def reason(exc: pytest.ExceptionInfo[ProfileError]) -> str:
    text = str(exc.value)
    assert "\n" not in text, "a ProfileError reason must be one line"
    return text


# --- the CSV reader --------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["z", "offset", "naive", "unix"])
def test_timestamps_with_and_without_offset_read_as_the_same_instants(tmp_path: Path, fmt: str) -> None:
    t = T0 + np.arange(5) * 60.0
    v = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    got_t, got_v = P.read_series_csv(series_csv(tmp_path / "s.csv", t, v, fmt), "pv_w")
    np.testing.assert_allclose(got_t, t, atol=1e-3)
    np.testing.assert_allclose(got_v, v)


def test_naive_timestamps_are_read_in_the_given_zone(tmp_path: Path) -> None:
    path = write(tmp_path / "s.csv", "time,pv_w\n2018-07-01 12:00:00,1\n2018-07-01 12:01:00,2\n")
    t, _ = P.read_series_csv(path, "pv_w", tz="Europe/Lisbon")  # UTC+1 in summer
    assert t[0] == dt.datetime(2018, 7, 1, 11, 0, tzinfo=dt.UTC).timestamp()


def test_column_names_match_ignoring_case_and_the_only_value_column_is_the_default(tmp_path: Path) -> None:
    path = write(tmp_path / "s.csv", "Timestamp,PV_W\n2018-01-01T00:00:00Z,1\n2018-01-01T00:01:00Z,2\n")
    assert list(P.read_series_csv(path, "pv_w")[1]) == [1.0, 2.0]
    assert list(P.read_series_csv(path, None)[1]) == [1.0, 2.0]


def test_short_nan_runs_are_interpolated(tmp_path: Path) -> None:
    t = T0 + np.arange(6) * 60.0
    v = np.array([0.0, np.nan, np.nan, 30.0, 40.0, 50.0])
    _, got = P.read_series_csv(series_csv(tmp_path / "s.csv", t, v), "pv_w", max_nan_run_s=180)
    np.testing.assert_allclose(got, [0, 10, 20, 30, 40, 50])


def test_small_negative_pv_at_night_is_normal_data(tmp_path: Path) -> None:
    t = T0 + np.arange(0, 86400, 900.0)  # a day at 15 min: night at both ends
    hour = (t - T0) / 3600
    pv = np.where((hour > 8) & (hour < 17), 3000 * np.sin(np.pi * (hour - 8) / 9), -4.0)
    path = series_csv(tmp_path / "pv.csv", t, pv)
    profiles = P.build_profiles(EVORA, 2.0, pv_path=path, end=dt.datetime(2018, 1, 1, 23, 45))
    assert profiles.pv_w.min() == pytest.approx(-4.0)
    assert profiles.pv_w[0] == pytest.approx(-4.0)


# --- resampling ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("step_s", [1.0, 2.0, 10.0, 60.0, 300.0, 900.0])
def test_steps_from_1_s_to_15_min_resample_to_the_control_period(tmp_path: Path, step_s: float) -> None:
    t = T0 + np.arange(0, 7200 + step_s, step_s)
    v = 1000.0 + 500.0 * np.sin(2 * np.pi * (t - T0) / 7200.0)
    path = series_csv(tmp_path / "pv.csv", t, v)
    profiles = P.build_profiles(
        EVORA, 2.0, pv_path=path, start=dt.datetime(2018, 1, 1), end=dt.datetime(2018, 1, 1, 2)
    )
    assert len(profiles) == 3600
    np.testing.assert_allclose(np.diff(profiles.t_utc), 2.0)
    assert profiles.t_utc[0] == T0
    # the mean power over the two hours is kept (trapezoid of the input within a few watts)
    exact = 1000.0
    assert profiles.pv_w.mean() == pytest.approx(exact, abs=0.02 * exact if step_s >= 300 else 2.0)
    if step_s == 2.0:
        np.testing.assert_array_equal(profiles.pv_w, v[:3600])  # own grid: unchanged
    assert ("averaged" in profiles.pv_source) == (step_s < 2.0)
    assert ("interpolated" in profiles.pv_source) == (step_s > 2.0)


def test_downsampling_takes_the_mean_and_upsampling_interpolates() -> None:
    t = T0 + np.arange(6) * 1.0
    grid, out = P.resample(t, [0, 2, 4, 6, 8, 10], 2.0, T0, T0 + 6)
    np.testing.assert_array_equal(grid, T0 + np.array([0.0, 2.0, 4.0]))
    np.testing.assert_allclose(out, [1, 5, 9])
    grid, out = P.resample(T0 + np.array([0.0, 60.0]), [0.0, 60.0], 20.0, T0, T0 + 60)
    np.testing.assert_allclose(out, [0, 20, 40])


def test_resample_refuses_a_span_the_series_does_not_cover() -> None:
    with pytest.raises(ProfileError) as exc:
        P.resample(T0 + np.arange(10.0), np.zeros(10), 2.0, T0, T0 + 3600)
    assert "not the requested" in reason(exc)


@pytest.mark.parametrize(
    ("path", "columns"),
    [(BSRN, ["ghi", "dni", "dhi", "temp_air"]), (HOPE, ["sensor_2", "sensor_7"])],
    ids=["payerne-1min", "melpitz-1s"],
)
def test_the_reader_gives_the_same_values_whatever_its_block_size(
    monkeypatch: pytest.MonkeyPatch, path: Path, columns: list[str]
) -> None:
    """The file is read in blocks; holes of missing values (the nights of the BSRN file) and the steps'
    median cross the blocks' edges and come out the same."""
    from simulator.profiles import csv_reader

    def read() -> list[np.ndarray]:
        table = csv_reader.open_csv(path, tz=None, max_gap_s=900.0)
        values = [table.values(c, max_nan_run_s=900.0, required=c in ("ghi", "sensor_2")) for c in columns]
        return [table.t_utc, np.array([table.step_s]), *values]

    whole = read()
    if path == BSRN:
        assert np.isnan(whole[3]).any() and not np.isnan(whole[2]).any()  # dni keeps its long night holes
    for block in (1024, 7777):
        monkeypatch.setattr(csv_reader, "BLOCK_BYTES", block)
        for got, expected in zip(read(), whole, strict=True):
            np.testing.assert_array_equal(got, expected)


def test_short_rows_read_as_missing_values_and_trailing_blank_lines_are_ignored(tmp_path: Path) -> None:
    path = write(tmp_path / "s.csv", "timestamp,pv_w,x\n2018-01-01T00:00:00Z,1,a\n2018-01-01T00:01:00Z\n"
                 "2018-01-01T00:02:00Z,,\n2018-01-01T00:03:00Z,4,b\n\n   \n")  # fmt: skip
    t, v = P.read_series_csv(path, "pv_w")
    assert len(t) == 4 and list(v) == [1.0, 2.0, 3.0, 4.0]
    with pytest.raises(ProfileError) as exc:
        P.read_series_csv(write(tmp_path / "b.csv", "timestamp,pv_w\n2018-01-01T00:00:00Z,1\n  \n"
                                "2018-01-01T00:02:00Z,2\n"), "pv_w")  # fmt: skip
    assert "empty timestamp in column 'timestamp' at line 3" in reason(exc)


# --- pvlib on real irradiance ----------------------------------------------------------------------------


def test_hope_1s_ghi_to_ac_power_for_a_6_74_kwp_array() -> None:
    profiles = P.build_profiles(MELPITZ, 2.0, pv_path=HOPE, pv_column="sensor_2", pv_kind="irradiance")
    _, ghi = P.read_series_csv(HOPE, "sensor_2")
    assert len(profiles) == 1800  # one hour at 2 s
    assert profiles.pv_w.min() > 0 and profiles.pv_w.max() <= 6740.0
    # late morning, 35 deg south-facing: AC power per unit GHI of a 6.74 kWp array, after losses
    assert 5.5 < profiles.pv_w.mean() / ghi.mean() < 8.5
    # the 1-s cloud transients survive: the PV follows the irradiance step by step
    ghi_2s = ghi[:3600].reshape(-1, 2).mean(axis=1)
    assert np.corrcoef(ghi_2s, profiles.pv_w)[0, 1] > 0.95  # not 1: Erbs, transposition, clipping
    assert ramps.count_violations(profiles.pv_w, 2.0, 6740.0, 10.0, "paper") > 100
    assert "pvlib" in profiles.pv_source and "6740 Wp" in profiles.pv_source


def test_bsrn_payerne_1min_irradiance_with_dni_dhi_and_temperature() -> None:
    profiles = P.build_profiles(
        PAYERNE,
        2.0,
        pv_path=BSRN,
        pv_column="ghi",
        pv_kind="irradiance",
        start=dt.datetime(2016, 6, 23),
        end=dt.datetime(2016, 6, 25),
    )
    assert len(profiles) == 2 * 43200
    assert profiles.pv_w.min() >= 0.0 and profiles.pv_w.max() <= 6740.0
    assert "'dni'+'dhi'+'temp_air'" in profiles.pv_source
    day_kwh = profiles.pv_w[:43200].sum() * 2.0 / 3.6e6
    assert 35.0 < day_kwh < 50.0  # a clear June day at 46.8 N on 6.74 kWp: about 6 full-load hours
    night = (profiles.t_utc % 86400) < 2 * 3600  # 00:00-02:00 UTC
    assert np.all(profiles.pv_w[night] == 0.0)


def test_the_nameplate_option_scales_the_array() -> None:
    small = P.build_profiles(
        MELPITZ, 2.0, pv_path=HOPE, pv_column="sensor_2", pv_kind="irradiance", pv_nameplate_w=3370.0
    )
    full = P.build_profiles(MELPITZ, 2.0, pv_path=HOPE, pv_column="sensor_2", pv_kind="irradiance")
    assert small.pv_w.mean() == pytest.approx(full.pv_w.mean() / 2, rel=1e-3)


# --- the standard load -----------------------------------------------------------------------------------


def test_standard_load_sums_to_the_annual_consumption() -> None:
    t, load = P.standard_load_15min(2018, 12_345.0, "Europe/Lisbon")
    assert len(t) == 35040
    assert load.sum() * 0.25 / 1000 == pytest.approx(12_345.0, rel=1e-12)
    year = dt.datetime(2018, 1, 1, tzinfo=EVORA.tz).timestamp()
    grid = year + np.arange(0, 365 * 86400, 60.0)
    at_1min = P.standard_load(grid, 12_345.0, "Europe/Lisbon")
    assert at_1min.sum() * 60 / 3.6e6 == pytest.approx(12_345.0, rel=1e-3)


def test_standard_load_shape_follows_local_working_days_and_holidays() -> None:
    def mean_kw(day: int, hour: float) -> float:
        t = dt.datetime(2018, 1, day, tzinfo=dt.UTC).timestamp() + hour * 3600.0
        return float(P.standard_load(np.array([t]), 17_500.0, "Europe/Lisbon")[0]) / 1000.0

    assert mean_kw(2, 11) > 2 * mean_kw(2, 3)  # Tuesday: office hours far above the night
    assert mean_kw(1, 11) < 0.6 * mean_kw(2, 11)  # New Year's Day counts as a Sunday
    assert mean_kw(7, 11) < 0.6 * mean_kw(2, 11)  # Sunday


def test_an_annual_load_replaces_the_default() -> None:
    a = P.build_profiles(EVORA, 60.0, annual_load_kwh=10_000.0)
    b = P.build_profiles(EVORA, 60.0, annual_load_kwh=20_000.0)
    np.testing.assert_allclose(b.load_w, 2 * a.load_w)
    assert "10,000 kWh/year" in a.load_source


def test_a_load_file_is_resampled_onto_the_pv_grid(tmp_path: Path) -> None:
    t = T0 + np.arange(0, 86400 + 900, 900.0)
    load = series_csv(tmp_path / "load.csv", t, np.full(len(t), 1500.0), column="load_w")
    profiles = P.build_profiles(EVORA, 2.0, load_path=load, end=dt.datetime(2018, 1, 2))
    assert len(profiles) == 43200
    np.testing.assert_allclose(profiles.load_w, 1500.0)


# --- weather ---------------------------------------------------------------------------------------------


def test_weather_file_reads_date_and_weather_type(tmp_path: Path) -> None:
    path = write(tmp_path / "w.csv", "date,idWeatherType,extra\n2018-01-01,3,x\n2018-01-02,4,y\n\n")
    assert P.read_weather_file(path) == {dt.date(2018, 1, 1): 3, dt.date(2018, 1, 2): 4}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("day,type\n2018-01-01,3\n", "need the columns date,idWeatherType"),
        ("date,idWeatherType\n2018-01-01,3\n2018-01-01,4\n", "date 2018-01-01 repeated at line 3"),
        ("date,idWeatherType\n2018-01-01,31\n", "unknown IPMA weather type 31 at line 2"),
        ("date,idWeatherType\n2018-01-01,cloudy\n", "weather type 'cloudy' at line 2 is not an integer"),
        ("date,idWeatherType\n01/01/2018,4\n", "unparsable date '01/01/2018' at line 2"),
        ("date,idWeatherType\n", "no weather rows"),
    ],
)
def test_bad_weather_files_are_refused_with_a_reason(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(ProfileError) as exc:
        P.read_weather_file(write(tmp_path / "w.csv", text))
    assert expected in reason(exc)


def test_oracle_classifies_a_clear_day_clear_and_a_cloudy_day_cloudy() -> None:
    profiles = P.build_profiles(
        PAYERNE,
        60.0,
        pv_path=BSRN,
        pv_column="ghi",
        pv_kind="irradiance",
        start=dt.datetime(2016, 6, 23),
        end=dt.datetime(2016, 6, 26),
    )
    days = P.oracle_weather(profiles, PAYERNE)
    assert sorted(days) == [dt.date(2016, 6, d) for d in (23, 24, 25)]
    clear, cloudy = days[dt.date(2016, 6, 23)], days[dt.date(2016, 6, 25)]
    assert not clear.cloudy and clear.clear_sky_index > 0.9
    assert cloudy.cloudy and cloudy.clear_sky_index < 0.75
    assert "cloudy" in cloudy.source and "not cloudy" in clear.source


def test_oracle_skips_days_with_too_little_daylight_covered() -> None:
    week = P.demo_week(60.0).window(dt.datetime(2018, 1, 1, 12), dt.datetime(2018, 1, 2, 22))
    days = P.oracle_weather(week, EVORA)
    assert list(days) == [dt.date(2018, 1, 1), dt.date(2018, 1, 2)]
    night_only = P.demo_week(60.0).window(dt.datetime(2018, 1, 1, 20), dt.datetime(2018, 1, 2, 6))
    assert P.oracle_weather(night_only, EVORA) == {}


def test_the_oracles_clear_sky_is_kept_for_the_same_site_and_grid_only() -> None:
    # a sweep's cases share the site: the second accumulator reuses the clear sky, and its verdicts are
    # those of a fresh computation; another site (or grid) is computed afresh
    from simulator.profiles import oracle

    week = P.demo_week(60.0)
    first = P.oracle_weather(week, EVORA)
    oracle._CLEAR_SKY_DAYS.clear()
    fresh = P.oracle_weather(week, EVORA)
    assert len(oracle._CLEAR_SKY_DAYS) == 1
    assert P.oracle_weather(week, EVORA) == fresh == first
    north = EVORA.model_copy(update={"latitude_deg": 60.0})
    far = P.oracle_weather(week, north)
    assert len(oracle._CLEAR_SKY_DAYS) == 2
    day = dt.date(2018, 1, 3)
    assert far[day].clear_sky_kwh < 0.8 * fresh[day].clear_sky_kwh  # January at 60 N: far less sun


# --- the embedded demo week ------------------------------------------------------------------------------


def test_demo_week_is_seven_days_at_2_s_within_the_nameplate() -> None:
    week = P.demo_week()
    assert len(week) == 302_400
    assert week.period_s == 2.0
    assert week.t_utc[0] == T0 and week.end_utc == T0 + 7 * 86400
    assert week.pv_w.min() >= 0.0 and week.pv_w.max() <= 6740.0
    assert week.tz == "Europe/Lisbon"
    assert week.load_w.min() > 0
    assert week.load_kwh / week.pv_kwh == pytest.approx(2.7, abs=0.1)  # the paper's SCR / SSR
    assert demo.DEMO_PV_FILE.stat().st_size < 300_000


def test_demo_week_ramp_variability_is_of_the_papers_order() -> None:
    pv = P.demo_week().pv_w
    paper = {2: 5716, 20: 5660, 60: 5039, 300: 364}
    for window_s, count in paper.items():
        n = round(window_s / 2)
        series = pv if n == 1 else ramps.moving_average(pv, n)
        ours = ramps.count_violations(series, 2.0, 6740.0, 10.0, "paper")
        assert count / 2 < ours < 2 * count, (window_s, ours, count)


def test_demo_weather_covers_each_day_and_agrees_with_the_oracle() -> None:
    week = P.demo_week()
    types = P.read_weather_file(P.demo_weather_path())
    days = [dt.date(2018, 1, d) for d in range(1, 8)]
    assert sorted(types) == days
    cloudy_set = Setpoints.model_validate({}).cloudy_weather_types
    by_file = {d for d, kind in types.items() if kind in cloudy_set}
    oracle = P.oracle_weather(week, EVORA)
    assert sorted(oracle) == days
    assert by_file == {d for d, o in oracle.items() if o.cloudy}
    assert by_file == {dt.date(2018, 1, d) for d in (2, 3, 4, 5)}  # the paper's night-charge days


def test_demo_week_resampled_keeps_its_energy_and_scales_to_another_array() -> None:
    week = P.demo_week()
    minute = P.demo_week(60.0)
    assert len(minute) == 10_080
    assert minute.pv_kwh == pytest.approx(week.pv_kwh, rel=1e-9)
    half = P.demo_week(
        2.0, EVORA.model_copy(update={"pv": EVORA.pv.model_copy(update={"nameplate_w": 3370})})
    )
    assert half.pv_kwh == pytest.approx(week.pv_kwh / 2, rel=1e-9)


def test_build_profiles_without_files_is_the_demo_week_and_windows_it() -> None:
    profiles = P.build_profiles(EVORA, 2.0, start=dt.datetime(2018, 1, 2), end=dt.datetime(2018, 1, 3))
    assert len(profiles) == 43200
    week = P.demo_week()
    np.testing.assert_array_equal(profiles.pv_w, week.pv_w[43200:86400])
    np.testing.assert_allclose(profiles.load_w, week.load_w[43200:86400])
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, start=dt.datetime(2018, 2, 1), end=dt.datetime(2018, 2, 2))
    assert "the demo week" in reason(exc)


def test_profiles_window_selects_steps_and_refuses_an_empty_window() -> None:
    week = P.demo_week(60.0)
    day = week.window(dt.datetime(2018, 1, 3), dt.datetime(2018, 1, 4))
    assert len(day) == 1440 and day.t_utc[0] == T0 + 2 * 86400
    with pytest.raises(ProfileError) as exc:
        week.window(dt.datetime(2019, 1, 1), None)
    assert "selects no step" in reason(exc)


def test_profiles_refuse_a_non_uniform_grid() -> None:
    with pytest.raises(ValueError, match="uniform grid"):
        Profiles(np.array([0.0, 2.0, 5.0]), 2.0, np.zeros(3), np.zeros(3), "pv", "load")


# --- bad input: one specific line each -------------------------------------------------------------------

GOOD_HEAD = "timestamp,pv_w\n"


def stamps(n: int, step: float = 60.0) -> list[str]:
    return [
        dt.datetime.fromtimestamp(T0 + i * step, dt.UTC).isoformat().replace("+00:00", "Z") for i in range(n)
    ]


def rows(times: list[str], values: list[str] | None = None) -> str:
    values = values or ["100"] * len(times)
    return GOOD_HEAD + "".join(f"{t},{v}\n" for t, v in zip(times, values, strict=True))


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        pytest.param(rows(stamps(5)).replace("pv_w", "power_kw"), "no column 'pv_w'", id="missing-column"),
        pytest.param(
            rows([stamps(5)[i] for i in (0, 1, 3, 2, 4)]),
            "timestamps not sorted: line 5 ('2018-01-01T00:02:00Z') is earlier than line 4",
            id="unsorted",
        ),
        pytest.param(
            rows([stamps(5)[i] for i in (0, 1, 2, 2, 3)]),
            "duplicated timestamp '2018-01-01T00:02:00Z' at line 5 (same instant as line 4)",
            id="duplicated",
        ),
        pytest.param(
            rows([*stamps(3), stamps(40)[39]]),
            "gap of 2220 s between line 4 ('2018-01-01T00:02:00Z') and line 5",
            id="gap",
        ),
        pytest.param(
            rows(stamps(40), ["100"] * 5 + [""] * 20 + ["100"] * 15),
            "column 'pv_w' has 20 missing value(s) at lines 7..26",
            id="nan-run",
        ),
        pytest.param(
            rows(stamps(40), ["100"] * 5 + ["NaN"] * 20 + ["100"] * 15),
            "a hole of 1260 s, longer than max_nan_run_s=900",
            id="nan-text-run",
        ),
        pytest.param(
            rows(stamps(5), ["100", "1O0", "100", "100", "100"]), "unparsable value '1O0'", id="value"
        ),
        pytest.param(
            rows(stamps(5), ["100", "inf", "100", "100", "100"]), "non-finite value 'inf'", id="inf"
        ),
        pytest.param(
            rows(["2018-01-01T00:00:00Z", "yesterday", "2018-01-01T00:02:00Z"]),
            "unparsable timestamp 'yesterday' in column 'timestamp' at line 3",
            id="timestamp",
        ),
        pytest.param(
            rows(["2018-01-01T00:00:00Z", "2018-01-01T00:01:00", "2018-01-01T00:02:00Z"]),
            "has no UTC offset, unlike line 2",
            id="mixed-offsets",
        ),
        pytest.param(
            rows(stamps(5, 0.5)), "the series' step is 0.5 s, outside 1 s .. 900 s", id="step-too-short"
        ),
        pytest.param(
            rows(stamps(5, 3600)), "the series' step is 3600 s, outside 1 s .. 900 s", id="step-too-long"
        ),
        pytest.param("", "empty file", id="empty"),
        pytest.param(",\n1,2\n3,4\n", "has no column names", id="nameless-header"),  # was "empty file"
        pytest.param(  # was Arrow's "straddling object straddles two block boundaries"
            GOOD_HEAD + "2018-01-01T00:00:00Z,1\n2018-01-01T00:01:00Z," + "1" * (9 << 20) + "\n",
            "a line longer than 4 MiB",
            id="huge-number",
        ),
        pytest.param(GOOD_HEAD + "2018-01-01T00:00:00Z,1\n", "fewer than 2 data rows", id="one-row"),
        pytest.param("2018-01-01T00:00:00Z,1\n2018-01-01T00:01:00Z,2\n", "no header row", id="no-header"),
        pytest.param("timestamp;pv_w\n2018-01-01T00:00:00Z;1\n", "only one column", id="semicolons"),
        pytest.param(
            "Lorem ipsum, dolor sit amet\nconsectetur adipiscing\nelit, sed, do, eiusmod\ntempor\n",
            "not a readable CSV file (Error tokenizing data",
            id="prose",
        ),
        pytest.param(
            "hello,world\nfoo,bar\nbaz,qux\n", "unparsable timestamp 'foo' in column 'hello'", id="words"
        ),
    ],
)
def test_bad_csv_is_refused_with_a_one_line_specific_reason(
    tmp_path: Path, content: str, expected: str
) -> None:
    path = write(tmp_path / "pv.csv", content)
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, pv_path=path, pv_column="pv_w")
    text = reason(exc)
    assert expected in text
    assert text.startswith(str(path))


def test_a_binary_file_is_not_csv(tmp_path: Path) -> None:
    path = tmp_path / "pv.parquet"
    path.write_bytes(b"PAR1\x15\x04\x15\x00\x00\x8c\xff\xfe" * 100)
    with pytest.raises(ProfileError) as exc:
        P.read_series_csv(path, "pv_w")
    assert "binary content, not a CSV text file" in reason(exc)


def test_a_non_utf8_file_is_not_csv(tmp_path: Path) -> None:
    path = tmp_path / "pv.csv"
    path.write_bytes(b"timestamp,pv_w\n2018-01-01T00:00:00Z,1\n" + bytes(range(0x80, 0xC0)))
    with pytest.raises(ProfileError) as exc:
        P.read_series_csv(path, "pv_w")
    assert "not UTF-8 text" in reason(exc)


def test_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, pv_path=tmp_path / "nope.csv")
    assert "no such file" in reason(exc)


def test_a_folder_or_a_pipe_is_named_for_what_it_is_and_never_read(tmp_path: Path) -> None:
    import os

    folder = tmp_path / "pv.csv"
    folder.mkdir()
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, pv_path=folder)
    assert "a folder, not a CSV file" in reason(exc)
    pipe = tmp_path / "pv-pipe.csv"
    os.mkfifo(pipe)  # before: "no such file"; opening it would wait for a writer forever
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, pv_path=pipe)
    assert "not a regular file" in reason(exc)


def test_the_nan_and_gap_limits_are_settable(tmp_path: Path) -> None:
    t = T0 + np.arange(10) * 60.0
    v = np.array([1.0, np.nan, np.nan, np.nan, 5, 6, 7, 8, 9, 10])
    path = series_csv(tmp_path / "s.csv", t, v)
    with pytest.raises(ProfileError) as exc:
        P.read_series_csv(path, "pv_w", max_nan_run_s=120)
    assert "longer than max_nan_run_s=120" in reason(exc)
    assert P.read_series_csv(path, "pv_w", max_nan_run_s=240)[1][2] == pytest.approx(3.0)
    with pytest.raises(ProfileError) as exc:
        P.read_series_csv(path, "pv_w", max_gap_s=30)
    assert "longer than max_gap_s=30" in reason(exc)


def test_a_load_file_that_does_not_cover_the_pv_span(tmp_path: Path) -> None:
    t = T0 + np.arange(0, 3600 + 900, 900.0)
    load = series_csv(tmp_path / "load.csv", t, np.full(len(t), 1500.0), column="load_w")
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, load_path=load, end=dt.datetime(2018, 1, 2))
    assert "not the simulated" in reason(exc)


def test_inconsistent_arguments(tmp_path: Path) -> None:
    load = series_csv(tmp_path / "load.csv", T0 + np.arange(3) * 900.0, np.ones(3), column="load_w")
    with pytest.raises(ProfileError, match="either a load file or an annual consumption"):
        P.build_profiles(EVORA, 2.0, load_path=load, annual_load_kwh=1000.0)
    with pytest.raises(ProfileError, match="nameplate must be positive"):
        P.build_profiles(EVORA, 2.0, pv_nameplate_w=0.0)
    with pytest.raises(ProfileError, match="annual load must be positive"):
        P.build_profiles(EVORA, 2.0, annual_load_kwh=-5.0)
    with pytest.raises(ProfileError, match="span is empty"):
        P.build_profiles(EVORA, 2.0, start=dt.datetime(2018, 1, 3), end=dt.datetime(2018, 1, 2))


def test_the_cli_exits_non_zero_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.cli import main

    path = write(tmp_path / "pv.csv", rows([stamps(5)[i] for i in (0, 1, 2, 2, 3)]))
    code = main(["simulate", "--pv", str(path), "--out", str(tmp_path / "out"), "--timeseries", "none"])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1
    assert "duplicated timestamp" in err and str(path) in err


# --- hostile and physically absurd input: refused with the line, in one bounded line ----------------------


def _minutes(n: int, values: dict[int, str], column: str = "pv_w", base: str = "1000") -> str:
    return f"timestamp,{column}\n" + "".join(f"{t},{values.get(i, base)}\n" for i, t in enumerate(stamps(n)))


@pytest.mark.parametrize(
    ("kind", "content", "expected"),
    [
        pytest.param("pv", _minutes(60, {50: "1e30"}), "line 52", id="pv-1e30"),
        pytest.param("pv", _minutes(60, {10: "-1e9"}), "line 12", id="pv-negative"),
        pytest.param(
            "pv", _minutes(60, {3: "20000"}), "2 x site.pv.nameplate_w", id="pv-three-times-nameplate"
        ),
        pytest.param("ghi", _minutes(60, {7: "1e6"}, "ghi", "500"), "line 9", id="ghi-1e6"),
        pytest.param("load", _minutes(60 * 24 * 8, {40: "1e12"}, "load_w", "800"), "line 42", id="load-1e12"),
        pytest.param(
            "pv",
            "timestamp,pv_w\n0001-01-01T00:00:00Z,1\n0001-01-01T00:01:00Z,2\n",
            "years 1900",
            id="year-1",
        ),
        pytest.param(
            "pv", "timestamp,pv_w\n-99999999999,1\n-99999999940,2\n", "years 1900", id="unix-ancient"
        ),
        pytest.param("pv", "timestamp,pv_w\n1e300,1\n2e300,2\n", "years 1900", id="unix-1e300"),
        pytest.param("pv", _minutes(5, {2: "9" * 100_000}), "unparsable value", id="huge-value"),
        pytest.param(
            "pv",
            "timestamp,pv_w\n" + "2018-01-01T00:00:00Z" + "0" * 100_000 + ",1\n2018-01-01T00:01:00Z,2\n",
            "timestamp",
            id="huge-timestamp",
        ),
        pytest.param(
            "pv",
            "timestamp,"
            + ",".join(f"c{i}" for i in range(20_000))
            + "\n"
            + "2018-01-01T00:00:00Z,1\n2018-01-01T00:01:00Z,1\n",
            "no column 'pv_w'",
            id="huge-header",
        ),
    ],
)
def test_absurd_or_hostile_profiles_are_refused_with_the_line(
    tmp_path: Path, kind: str, content: str, expected: str
) -> None:
    path = write(tmp_path / "in.csv", content)
    with pytest.raises(ProfileError) as exc:
        if kind == "load":
            P.build_profiles(EVORA, 2.0, load_path=path, load_column="load_w")
        elif kind == "ghi":
            P.build_profiles(EVORA, 2.0, pv_path=path, pv_column="ghi", pv_kind="irradiance")
        else:
            P.build_profiles(EVORA, 2.0, pv_path=path, pv_column="pv_w")
    text = reason(exc)
    assert expected in text, text
    assert len(text) < 300, text


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"pv_nameplate_w": math.inf}, "positive and finite"),
        ({"annual_load_kwh": 1e300}, "at most"),
    ],
)
def test_absurd_arguments_are_refused(kwargs: dict[str, float], expected: str) -> None:
    with pytest.raises(ProfileError) as exc:
        P.build_profiles(EVORA, 2.0, **kwargs)  # type: ignore[arg-type]
    assert expected in reason(exc)


def test_a_weather_file_with_a_huge_field_is_refused_in_one_line(tmp_path: Path) -> None:
    path = write(tmp_path / "weather.csv", "date,idWeatherType\n2018-01-01," + "4" * 200_000 + "\n")
    with pytest.raises(ProfileError) as exc:
        P.read_weather_file(path)
    assert "not a readable CSV file" in reason(exc) and len(reason(exc)) < 300
