"""PV, load and weather profiles for the offline simulator: everything the engine consumes, as a
`Profiles` on a uniform grid of the control period.

- `base`: `Profiles`, `ProfileError`, the input limits;
- `csv_reader`: the one strict CSV reader (timestamps, steps, gaps; one-line errors naming the line);
- `resample`: onto the control period's grid;
- `load`: the standard load profile, working days and holidays;
- `pv`: PV AC power from irradiance with pvlib, and the clear sky;
- `weather`, `oracle`: the day-ahead weather, from a weather-type file or from each day's own PV;
- `demo`: the embedded demo week;
- `build`: the simulation's profiles from files and the site (`build_profiles`).

pandas and pvlib are imported only by the functions that need them, so that loading the demo week stays
fast.
"""

from simulator.profiles.base import (
    MAX_GAP_S,
    MAX_NAN_RUN_S,
    ProfileError,
    Profiles,
)
from simulator.profiles.build import build_profiles
from simulator.profiles.csv_reader import read_series_csv
from simulator.profiles.demo import demo_weather_path, demo_week
from simulator.profiles.load import (
    DEFAULT_ANNUAL_LOAD_KWH,
    portuguese_holidays,
    standard_load,
    standard_load_15min,
)
from simulator.profiles.oracle import DEFAULT_CLOUDY_THRESHOLD, OracleDay, oracle_weather
from simulator.profiles.pv import clear_sky_irradiance, clear_sky_pv, pv_from_irradiance
from simulator.profiles.resample import resample
from simulator.profiles.weather import read_weather_file

__all__ = [
    "DEFAULT_ANNUAL_LOAD_KWH",
    "DEFAULT_CLOUDY_THRESHOLD",
    "MAX_GAP_S",
    "MAX_NAN_RUN_S",
    "OracleDay",
    "ProfileError",
    "Profiles",
    "build_profiles",
    "clear_sky_irradiance",
    "clear_sky_pv",
    "demo_weather_path",
    "demo_week",
    "oracle_weather",
    "portuguese_holidays",
    "pv_from_irradiance",
    "read_series_csv",
    "read_weather_file",
    "resample",
    "standard_load",
    "standard_load_15min",
]
