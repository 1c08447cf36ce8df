"""Build the embedded demo week (simulator/demo/demo_week_pv.npz) from real measured irradiance.

Run from the repository root::

    python -m simulator.demo.build_demo_week            # writes simulator/demo/demo_week_pv.npz
    python -m simulator.demo.build_demo_week --list-days  # the Payerne day statistics behind the choice

The week is 2018-01-01 00:00 to 2018-01-08 00:00 local Évora time (Europe/Lisbon = UTC in January) at
2 s for the 6.74 kWp array of the reference site. Its cloud transients are real:

1. minute scale: the clear-sky index k* = GHI / GHI_clear of seven days of the BSRN Payerne 1-min month
   (June 2016), GHI_clear from pvlib's Ineichen model with its Linke turbidity climatology; each
   Payerne day is mapped onto one Évora day by true solar time (the Évora instant takes the k* of the
   Payerne instant with the same solar time), which keeps the time scale of the clouds unchanged; the
   Évora January day (about 9.6 h) thus uses the central hours of the long June day, where the sun is
   high and k* is well defined;
2. second scale: the 1-s HOPE Melpitz pyranometers (2013-09-08, broken clouds), as each sensor's k*
   relative to the linear interpolation of its own 1-min means (a multiplicative residual whose 1-min
   mean is 1); sensors are taken in turn, one hour each, in a seeded random order (a new order every
   pass), joined by 30-s cross-fades, averaged over each 2-s step; sensors with a gross fault (k* below
   0.45 at some second) are left out;
3. the residual is weighted by how variable the Payerne sky is at that minute: w = min(1, v / v_ref),
   with v the RMS of the 1-min k* increments over the 5 minutes around it and v_ref the median of the
   same statistic over the HOPE sensors, so a clear or steadily overcast minute gets no second-scale
   flicker and a broken-cloud minute gets the full HOPE flicker;
4. k*(t) = k*_Payerne(t) * (1 + w (r_HOPE(t) - 1)), GHI = k* GHI_clear,Évora, then pvlib to AC power
   (`simulator.profiles.pv_from_irradiance`: Erbs, Hay-Davies, SAPM/Prilliman, PVWatts) with an air
   temperature following a fixed Évora January day (4.5 degC at 07:30, 13.5 degC at 15:00);
5. AC power rounded to whole watts (as the site's power meters report it) and stored as int16.

The source days were chosen so that the week is as variable as the paper's week, not more (see
simulator/demo/README.md for the figures): days 2-5 are cloudy days (clear-sky index well below the
oracle's 0.75) with broken-cloud spells, day 6 is a clear day, days 1 and 7 are bright days with some
cumulus. The most variable days of the Payerne month (convective June afternoons) were left out: a week
made of them counts two to four times the paper's violating ramps (`--list-days` prints the statistics
of every source day). The sources are the copies in tests/data (see tests/data/README.md for their
attribution).

The same run writes simulator/demo/weather.csv, the IPMA weather type of each day: cloudy types (in the
default cloudy set 4, 5, 14) exactly on the days whose PV is cloudy (days 2-5), as a perfect day-ahead
forecast would have it; `--check` rebuilds and compares with the stored files.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from config.schema import Site
from simulator.profiles import csv_reader, demo
from simulator.profiles import pv as pv_model

FloatArray = NDArray[np.float64]

REPO = Path(__file__).resolve().parents[2]
SOURCES = REPO / "tests" / "data"
BSRN_FILE = "bsrn_payerne_2016-06_1min.csv"
HOPE_FILE = "hope_melpitz_2013-09-08_1s_ghi.csv"
SEED = 20180101

PAYERNE = {"latitude_deg": 46.815, "longitude_deg": 6.944, "altitude_m": 491.0}
MELPITZ = {"latitude_deg": 51.525, "longitude_deg": 12.928, "altitude_m": 87.0}

# Évora day -> Payerne source day (June 2016), with the IPMA weather type written to demo/weather.csv.
SOURCE_DAYS: dict[int, str] = {
    1: "2016-06-10",  # bright, a few cumulus (weather type 3, sunny intervals)
    2: "2016-06-07",  # cloudy with bright spells: the most variable of the four cloudy days (4, cloudy)
    3: "2016-06-11",  # dull and wet, a few breaks (14, intermittent heavy rain)
    4: "2016-06-13",  # overcast, some breaks (4, cloudy)
    5: "2016-06-08",  # overcast with broken spells (5, cloudy with high cloud)
    6: "2016-06-24",  # clear sky (1)
    7: "2016-06-22",  # bright, scattered cumulus (2, partly cloudy)
}
WEATHER_TYPES: dict[int, int] = {1: 3, 2: 4, 3: 14, 4: 4, 5: 5, 6: 1, 7: 2}

CENTRAL_HOURS = 9.6  # length of the Évora January day that the Payerne day is mapped onto [h]
HOPE_FAULT_KSTAR = 0.45
CROSSFADE_S = 30
VARIABILITY_WINDOW_MIN = 5
AIR_TEMPERATURE_C = ((0.0, 6.0), (7.5, 4.5), (15.0, 13.5), (24.0, 6.0))  # (local hour, degC)


def _site(coords: dict[str, float]) -> Site:
    return Site.model_validate({"name": "source", "timezone": "UTC", **coords})


def _equation_of_time_min(day: dt.date) -> float:
    import pvlib

    doy = day.timetuple().tm_yday
    return float(pvlib.solarposition.equation_of_time_spencer71(doy))


def _kstar(t: FloatArray, ghi: FloatArray, coords: dict[str, float], min_clear: float = 50.0) -> FloatArray:
    clear, _, _ = pv_model.clear_sky_irradiance(t, _site(coords))
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(clear > min_clear, ghi / clear, np.nan)
    return k


def _variability(k: FloatArray, window: int = VARIABILITY_WINDOW_MIN) -> FloatArray:
    """RMS of the 1-min increments of k* over `window` minutes centred on each minute [-]."""
    inc = np.diff(k, prepend=k[:1]) ** 2
    inc = np.nan_to_num(inc, nan=0.0)
    kernel = np.ones(window) / window
    return np.sqrt(np.convolve(inc, kernel, mode="same"))


def payerne_minutes(sources: Path) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Payerne: minute centres [s], k*, its local variability, and GHI [W/m2]."""
    t, ghi = csv_reader.read_series_csv(sources / BSRN_FILE, "ghi")
    centres = t + 30.0  # BSRN 1-min means, taken as centred in their minute
    k = _kstar(centres, ghi, PAYERNE)
    valid = np.isfinite(k)
    k_filled = np.interp(centres, centres[valid], k[valid])
    return centres, k_filled, _variability(k_filled), ghi


def hope_residuals(sources: Path) -> tuple[dict[str, FloatArray], float, list[str]]:
    """HOPE: the 1-s residual of each sound sensor, the reference variability, the faulty sensors."""
    table = csv_reader.open_csv(sources / HOPE_FILE, tz=None, max_gap_s=900.0)
    t = table.t_utc[:3600]
    minute_centres = t[::60] + 29.5
    residuals: dict[str, FloatArray] = {}
    variability: list[FloatArray] = []
    faulty: list[str] = []
    for name in table.value_columns:
        ghi = table.values(name, max_nan_run_s=900.0)[:3600]
        k = _kstar(t, ghi, MELPITZ)
        if np.nanmin(k) < HOPE_FAULT_KSTAR:
            faulty.append(name)
            continue
        k_min = k.reshape(60, 60).mean(axis=1)
        residuals[name] = k / np.interp(t, minute_centres, k_min)
        variability.append(_variability(k_min))
    v_ref = float(np.median(np.concatenate(variability)))
    return residuals, v_ref, faulty


def residual_timeline(
    residuals: dict[str, FloatArray], seconds: int, seed: int
) -> tuple[FloatArray, list[str]]:
    """Sensors in turn, one hour each, seeded order (new each pass), joined by cross-fades; 1-s values."""
    rng = np.random.default_rng(seed)
    names = sorted(residuals, key=lambda s: int(s.split("_")[1]))
    block = len(next(iter(residuals.values())))
    stride = block - CROSSFADE_S
    out = np.ones(seconds + block)
    fade = np.linspace(0.0, 1.0, CROSSFADE_S + 2)[1:-1]
    order: list[str] = []
    pos = 0
    while pos < seconds:
        for j in rng.permutation(len(names)):
            if pos >= seconds:
                break
            r = residuals[names[j]]
            if pos == 0:
                out[:block] = r
            else:
                head = slice(pos, pos + CROSSFADE_S)
                out[head] = out[head] * (1 - fade) + r[:CROSSFADE_S] * fade
                out[pos + CROSSFADE_S : pos + block] = r[CROSSFADE_S:]
            order.append(names[j])
            pos += stride
    return out[:seconds], order


def air_temperature(t_utc: FloatArray) -> FloatArray:
    """The fixed Évora January diurnal air temperature [degC] (local time = UTC in January)."""
    hours = np.mod(t_utc, 86400.0) / 3600.0
    knots = np.array(AIR_TEMPERATURE_C)
    return np.asarray(np.interp(hours, knots[:, 0], knots[:, 1]), dtype=np.float64)


def build(
    sources: Path = SOURCES, seed: int = SEED, source_days: dict[int, str] | None = None
) -> tuple[NDArray[np.int16], dict[str, object]]:
    """The demo week's AC PV power at 2 s [W] (int16) and its metadata."""
    source_days = SOURCE_DAYS if source_days is None else source_days
    site = Site.model_validate({})  # the reference site: Évora, 6.74 kWp, 35 deg, south
    assert site.pv.nameplate_w == demo.DEMO_NAMEPLATE_W
    t = demo.DEMO_START_UTC + np.arange(demo.DEMO_SAMPLES, dtype=np.float64) * demo.DEMO_PERIOD_S

    centres, k_pay, v_pay, _ = payerne_minutes(sources)
    residuals, v_ref, faulty = hope_residuals(sources)
    weight = np.clip(v_pay / v_ref, 0.0, 1.0)

    # minute scale: Payerne k* and weight at the instant of equal true solar time
    k_min = np.empty_like(t)
    w = np.empty_like(t)
    seconds_per_day = round(86400 / demo.DEMO_PERIOD_S)
    lon_shift_s = (site.longitude_deg - PAYERNE["longitude_deg"]) / 15.0 * 3600.0
    for day, source in source_days.items():
        evora = dt.date(2018, 1, day)
        src = dt.date.fromisoformat(source)
        eot_shift_s = (_equation_of_time_min(evora) - _equation_of_time_min(src)) * 60.0
        sl = slice((day - 1) * seconds_per_day, day * seconds_per_day)
        since_midnight = t[sl] - demo.DEMO_START_UTC - (day - 1) * 86400.0
        src_midnight = dt.datetime(src.year, src.month, src.day, tzinfo=dt.UTC).timestamp()
        src_t = src_midnight + since_midnight + lon_shift_s + eot_shift_s
        k_min[sl] = np.interp(src_t, centres, k_pay)
        w[sl] = np.interp(src_t, centres, weight)

    # second scale: HOPE residuals, averaged over each 2-s step as the site's power meter reports it
    timeline, order = residual_timeline(residuals, demo.DEMO_DAYS * 86400, seed)
    r = timeline.reshape(-1, round(demo.DEMO_PERIOD_S)).mean(axis=1)
    kstar = np.clip(k_min * (1.0 + w * (r - 1.0)), 0.0, None)

    # clear sky of Évora on a 60-s grid, interpolated to 2 s
    coarse = demo.DEMO_START_UTC + np.arange(0, demo.DEMO_DAYS * 86400 + 60, 60, dtype=np.float64)
    clear_coarse, _, _ = pv_model.clear_sky_irradiance(coarse, site)
    ghi = kstar * np.interp(t, coarse, clear_coarse)

    pv = pv_model.pv_from_irradiance(t, ghi, site, temp_air=air_temperature(t))
    pv_int = np.round(pv).astype(np.int16)
    import pvlib

    meta: dict[str, object] = {
        "start": "2018-01-01T00:00:00Z",
        "period_s": demo.DEMO_PERIOD_S,
        "nameplate_w": demo.DEMO_NAMEPLATE_W,
        "unit": "W (AC, rounded)",
        "source_days": source_days,
        "weather_types": WEATHER_TYPES,
        "seed": seed,
        "hope_sensor_order": order,
        "hope_sensors_left_out": faulty,
        "hope_reference_variability": round(v_ref, 4),
        "pvlib": pvlib.__version__,
        "numpy": np.__version__,
    }
    return pv_int, meta


def day_statistics(pv_w: FloatArray, period_s: float = demo.DEMO_PERIOD_S) -> list[dict[str, float]]:
    """Per demo day: energy [kWh], ramp violations (paper's definition, 10 %/min), sum of |dP| [kW]."""
    per_day = round(86400 / period_s)
    out = []
    for d in range(demo.DEMO_DAYS):
        p = pv_w[d * per_day : (d + 1) * per_day]
        dp = np.diff(p)
        rr = np.abs(dp) / demo.DEMO_NAMEPLATE_W / (period_s / 60.0) * 100.0
        out.append(
            {
                "kwh": float(np.clip(p, 0, None).sum() * period_s / 3.6e6),
                "ramps": int(np.sum(rr >= 10.0)),
                "abs_dp_kw": float(np.abs(dp).sum() / 1000.0),
            }
        )
    return out


def list_days(sources: Path) -> None:
    """Print the statistics of each Payerne day over the central hours that are mapped."""
    centres, k, _, ghi = payerne_minutes(sources)
    import pvlib

    print("day        k*_energy  rms_dk   n(|dk|>0.1)")
    for day in range(1, 31):
        date = dt.date(2016, 6, day)
        noon = (
            dt.datetime(2016, 6, day, 12, tzinfo=dt.UTC).timestamp()
            - PAYERNE["longitude_deg"] / 15.0 * 3600.0
            - float(pvlib.solarposition.equation_of_time_spencer71(date.timetuple().tm_yday)) * 60.0
        )
        sel = np.abs(centres - noon) < CENTRAL_HOURS / 2 * 3600.0
        clear, _, _ = pv_model.clear_sky_irradiance(centres[sel], _site(PAYERNE))
        index = np.nansum(ghi[sel]) / clear.sum()
        dk = np.diff(k[sel])
        print(f"{date}  {index:9.3f}  {np.sqrt(np.mean(dk**2)):6.3f}  {int(np.sum(np.abs(dk) > 0.1)):11d}")


PAPER_AVERAGING_COUNTS = {2: 5716, 10: 5751, 20: 5660, 60: 5039, 300: 364, 900: 0}
"""Violating 2-s samples (10 %/min) of the paper's week after each moving average, Fig. 4(b)."""


def averaging_counts(pv_w: FloatArray) -> dict[int, int]:
    """The week's violating samples (paper definition, 10 %/min) raw and after each moving average."""
    from controller import ramps

    out = {}
    for window in PAPER_AVERAGING_COUNTS:
        n = round(window / demo.DEMO_PERIOD_S)
        series = pv_w if n == 1 else ramps.moving_average(pv_w, n)
        out[window] = ramps.count_violations(series, demo.DEMO_PERIOD_S, demo.DEMO_NAMEPLATE_W, 10.0, "paper")
    return out


def weather_csv() -> str:
    """The text of demo/weather.csv."""
    rows = ["date,idWeatherType"]
    rows += [f"2018-01-{day:02d},{kind}" for day, kind in sorted(WEATHER_TYPES.items())]
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sources", type=Path, default=SOURCES, help="folder of the source CSV files")
    parser.add_argument("--out", type=Path, default=demo.DEMO_PV_FILE, help="output .npz file")
    parser.add_argument(
        "--weather-out", type=Path, default=demo.DEMO_WEATHER_FILE, help="output weather-type CSV file"
    )
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--list-days", action="store_true", help="print Payerne day statistics and exit")
    parser.add_argument(
        "--check", action="store_true", help="rebuild and compare with the stored files; write nothing"
    )
    args = parser.parse_args(argv)
    if args.list_days:
        list_days(args.sources)
        return 0
    pv, meta = build(args.sources, args.seed)
    if args.check:
        with np.load(args.out) as stored:
            same_pv = np.array_equal(stored["pv_w"], pv)
        same_weather = args.weather_out.read_text(encoding="utf-8") == weather_csv()
        print(f"{args.out.name}: {'identical' if same_pv else 'DIFFERS'}")
        print(f"{args.weather_out.name}: {'identical' if same_weather else 'DIFFERS'}")
        return 0 if same_pv and same_weather else 1
    np.savez_compressed(
        args.out,
        pv_w=pv,
        start_utc=np.float64(demo.DEMO_START_UTC),
        period_s=np.float64(demo.DEMO_PERIOD_S),
        nameplate_w=np.float64(demo.DEMO_NAMEPLATE_W),
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    args.weather_out.write_text(weather_csv(), encoding="utf-8")
    stats = day_statistics(pv.astype(np.float64))
    total = sum(s["kwh"] for s in stats)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB), {len(pv)} samples, {total:.1f} kWh")
    print(f"wrote {args.weather_out}")
    for d, s in enumerate(stats, start=1):
        print(
            f"day {d} ({SOURCE_DAYS[d]}, type {WEATHER_TYPES[d]:2d}): {s['kwh']:5.1f} kWh, "
            f"{s['ramps']:5d} ramps, sum|dP| {s['abs_dp_kw']:.0f} kW"
        )
    counts = averaging_counts(pv.astype(np.float64))
    paper = PAPER_AVERAGING_COUNTS.values()
    print("violating samples (10 %/min)   window: " + "  ".join(f"{w:>5d} s" for w in counts))
    print("  this week                           " + "  ".join(f"{c:7d}" for c in counts.values()))
    print("  paper, Fig. 4(b)                    " + "  ".join(f"{c:7d}" for c in paper))
    return 0


if __name__ == "__main__":
    sys.exit(main())
