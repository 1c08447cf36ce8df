"""The PV forecast's offline providers (persistence, oracle, noisy-oracle), ipma-class and the spec."""

from __future__ import annotations

import datetime as dt
import zoneinfo

import numpy as np
import pytest

from config.schema import Site
from controller.pvforecast import (
    CLASS_FACTORS,
    ForecastSpec,
    ForecastSpecError,
    PvForecast,
    PvForecastError,
    Series,
    clear_sky_pv,
    ipma_class_forecast,
    noisy_oracle_forecast,
    oracle_forecast,
    parse_spec,
    persistence_forecast,
)

SITE = Site()
LISBON = zoneinfo.ZoneInfo("Europe/Lisbon")
ISSUED = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)
JUNE = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)  # local midnight + 1 h (WEST)


def bell(t: np.ndarray) -> np.ndarray:
    """A PV-like day: 0 at night, 5 kW at 13:00 UTC, at any instants [W]."""
    hour = (t % 86400.0) / 3600.0
    return np.clip(5000.0 * np.cos((hour - 13.0) / 7.0 * np.pi / 2.0), 0.0, None) * (abs(hour - 13) < 7)


def two_s_series(first: dt.datetime, days: int) -> Series:
    t = first.timestamp() + np.arange(0.0, days * 86400.0, 2.0)
    return Series(t, bell(t))


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("ipma-class", ForecastSpec("ipma-class")),
        ("open-meteo", ForecastSpec("open-meteo")),
        ("persistence", ForecastSpec("persistence")),
        ("oracle", ForecastSpec("oracle")),
        ("noisy-oracle:20%", ForecastSpec("noisy-oracle", 0.2)),
        ("noisy-oracle:7.5%", ForecastSpec("noisy-oracle", 0.075)),
    ],
)
def test_the_spec_parser_reads_every_provider(text: str, spec: ForecastSpec) -> None:
    assert parse_spec(text) == spec
    assert str(parse_spec(text)) == text


@pytest.mark.parametrize(
    "text",
    [
        "",
        "ipma",
        "oracle:20%",
        "noisy-oracle",
        "noisy-oracle:20",
        "noisy-oracle:-5%",
        "noisy-oracle:250%",
        "noisy-oracle:x%",
        "open-meteo:" + "x" * 500,
    ],
)
def test_a_bad_spec_is_one_clear_line(text: str) -> None:
    with pytest.raises(ForecastSpecError) as err:
        parse_spec(text)
    message = str(err.value)
    assert message.startswith("forecast ") and "\n" not in message and len(message) < 200
    assert "ipma-class" in message or "takes no argument" in message


def test_the_oracle_is_the_true_pv_hour_by_hour() -> None:
    truth = two_s_series(JUNE, 2)
    fc = oracle_forecast(truth, JUNE + dt.timedelta(minutes=20), 24, issued=ISSUED)
    assert fc.t_utc[0] == JUNE.timestamp() and fc.step_s == 3600 and fc.source == "oracle"
    t = JUNE.timestamp() + np.arange(0.0, 86400.0, 2.0)
    assert fc.energy_wh() == pytest.approx(bell(t).sum() * 2.0 / 3600.0, rel=1e-9)
    assert fc.power_w[0] == 0.0 and fc.power_w[13] > 4500.0


def test_the_oracle_refuses_a_window_beyond_the_truth() -> None:
    truth = two_s_series(JUNE, 1)
    with pytest.raises(PvForecastError, match=r"oracle: the true PV has no samples in 12 of 36 hours"):
        oracle_forecast(truth, JUNE, 36, issued=ISSUED)


def test_the_noisy_oracle_has_the_stated_error_and_is_reproducible() -> None:
    truth = two_s_series(JUNE, 16)
    exact = oracle_forecast(truth, JUNE, 16 * 24, issued=ISSUED)
    noisy = noisy_oracle_forecast(truth, JUNE, 16 * 24, 0.2, seed=7, issued=ISSUED)
    lit = exact.power_w > 100.0
    relative = noisy.power_w[lit] / exact.power_w[lit] - 1.0
    assert lit.sum() > 150
    assert relative.std() == pytest.approx(0.2, rel=0.15)
    assert abs(relative.mean()) < 0.05
    assert np.all(noisy.power_w[~lit & (exact.power_w == 0)] == 0.0)  # no PV at night, whatever the error
    again = noisy_oracle_forecast(truth, JUNE, 16 * 24, 0.2, seed=7, issued=ISSUED)
    other = noisy_oracle_forecast(truth, JUNE, 16 * 24, 0.2, seed=8, issued=ISSUED)
    assert np.array_equal(again.power_w, noisy.power_w) and not np.array_equal(other.power_w, noisy.power_w)
    assert noisy.source == "noisy-oracle:20%"


def test_persistence_repeats_the_last_full_day_at_the_same_local_hours() -> None:
    first = dt.datetime(2026, 5, 30, tzinfo=LISBON)
    t = first.timestamp() + np.arange(0.0, 2 * 86400.0, 60.0)
    power = bell(t) * np.where(t < first.timestamp() + 86400.0, 0.5, 1.0)  # the second day is twice the first
    measured = Series(t, power)
    start = dt.datetime(2026, 6, 1, tzinfo=LISBON)
    fc = persistence_forecast(measured, start, 48, LISBON, issued=ISSUED)
    last_day = oracle_forecast(measured, dt.datetime(2026, 5, 31, tzinfo=LISBON), 24, issued=ISSUED)
    assert np.allclose(fc.power_w[:24], last_day.power_w) and np.allclose(fc.power_w[24:], last_day.power_w)


def test_persistence_skips_a_day_with_a_gap_and_says_when_there_is_none() -> None:
    first = dt.datetime(2026, 5, 30, tzinfo=LISBON)
    t = first.timestamp() + np.arange(0.0, 2 * 86400.0, 60.0)
    power = bell(t)
    power[(t > first.timestamp() + 86400.0 + 5 * 3600) & (t < first.timestamp() + 86400.0 + 7 * 3600)] = (
        np.nan
    )
    start = dt.datetime(2026, 6, 1, tzinfo=LISBON)
    fc = persistence_forecast(Series(t, power), start, 24, LISBON, issued=ISSUED)  # 30 May, not the 31st
    assert np.allclose(fc.power_w, oracle_forecast(Series(t, power), first, 24, issued=ISSUED).power_w)
    with pytest.raises(PvForecastError, match="persistence: no full day of measured PV"):
        persistence_forecast(Series(t, power), dt.datetime(2026, 5, 30, 12, tzinfo=LISBON), 24, LISBON,
                             issued=ISSUED)  # fmt: skip


def test_ipma_class_scales_the_clear_sky_by_the_class_of_each_local_day() -> None:
    start = dt.datetime(2026, 12, 21, tzinfo=LISBON)  # UTC in winter
    classes = {dt.date(2026, 12, 21): False, dt.date(2026, 12, 22): True}
    fc = ipma_class_forecast(start, 72, SITE, 6740.0, classes.get, issued=ISSUED)
    clear, cloudy, unknown = (fc.power_w[i * 24 : (i + 1) * 24].sum() for i in range(3))
    assert cloudy / clear == pytest.approx(CLASS_FACTORS["cloudy"] / CLASS_FACTORS["clear"], rel=0.01)
    assert unknown / clear == pytest.approx(CLASS_FACTORS["unknown"] / CLASS_FACTORS["clear"], rel=0.01)
    day = fc.power_w[:24]
    assert np.all(day[:7] == 0.0) and np.all(day[19:] == 0.0) and day[12] == day.max()
    assert 15_000.0 < day.sum() < 30_000.0  # Wh: a clear winter solstice day of 6.74 kWp in Évora
    assert fc.source == "ipma-class"


def test_the_clear_sky_pv_peaks_below_the_inverter_limit() -> None:
    t = dt.datetime(2026, 6, 21, tzinfo=dt.UTC).timestamp() + np.arange(0.0, 86400.0, 300.0)
    assert clear_sky_pv(t, SITE, 6740.0).max() > 4500.0
    assert clear_sky_pv(t, SITE, 4000.0).max() == 4000.0


def test_a_forecast_refuses_what_is_not_one() -> None:
    t = np.arange(3.0) * 3600.0
    with pytest.raises(ValueError, match="finite"):
        PvForecast(t, np.array([0.0, np.nan, 1.0]), 3600.0, "x", ISSUED)
    with pytest.raises(ValueError, match="equally spaced"):
        PvForecast(np.array([0.0, 3600.0, 9000.0]), np.zeros(3), 3600.0, "x", ISSUED)


def test_persistence_maps_local_hours_across_the_spring_change() -> None:
    day = dt.datetime(2026, 3, 28, tzinfo=LISBON)  # 24 h; 29 March has 23 (01:00 -> 02:00)
    t = day.timestamp() + np.arange(0.0, 86400.0, 60.0)
    local_hour = np.array([dt.datetime.fromtimestamp(s, dt.UTC).astimezone(LISBON).hour for s in t])
    measured = Series(t, 100.0 * local_hour)  # the power says the local hour it was measured at
    fc = persistence_forecast(measured, dt.datetime(2026, 3, 29, tzinfo=LISBON), 23, LISBON, issued=ISSUED)
    assert fc.power_w.tolist() == [100.0 * h for h in (0, *range(2, 24))]


def test_the_clear_sky_follows_the_season_with_pvlib_and_falls_back_to_numpy_without(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The demo week's clear days (1 and 7 January 2018, measured PV 30.4 and 32.3 kWh) against the
    clear-sky estimate: Ineichen's within 10 %; the numpy model's about 20 % below (its winter bias)."""
    import sys

    from controller.pvforecast import clearsky

    t = dt.datetime(2018, 1, 1, tzinfo=dt.UTC).timestamp() + 3600.0 * np.arange(24 * 7)
    clearsky._day.cache_clear()
    power, model = clearsky.hourly_clear_sky_pv(t, SITE, 6740.0)
    daily_kwh = power.reshape(7, 24).sum(axis=1) / 1000.0
    assert model == "ineichen"
    assert 0.9 < 30.4 / daily_kwh[0] < 1.1 and 0.9 < 32.3 / daily_kwh[6] < 1.1
    clearsky._day.cache_clear()
    monkeypatch.setitem(sys.modules, "pvlib", None)  # a daemon installed without the sim extra
    fallback, model = clearsky.hourly_clear_sky_pv(t, SITE, 6740.0)
    clearsky._day.cache_clear()
    assert model == "numpy"
    assert 0.7 < fallback.sum() / power.sum() < 0.9
