"""The PV forecast: the expected PV power of the coming hours, from several providers (pure).

- `base`: `PvForecast` (hourly steps, their UTC start times and expected PV power [W], the source that
  answered, when it was issued), `PvForecaster` (one async method, ``forecast(start, hours)``) and
  `PvForecastError`;
- `power`: PV AC power from plane-of-array irradiance with pvlib (imported lazily: the ``sim`` extra), and
  a clear-sky PV of numpy alone;
- `ipma_class`: ``ipma-class``, the paper's IPMA class of the day as an energy estimate;
- `offline`: ``persistence`` (the last full day measured), and offline only ``oracle`` (the true PV) and
  ``noisy-oracle:S%`` (the true PV with a seeded error);
- `spec`: the spec grammar and its parser.

The network provider ``open-meteo``, the fallback to ``ipma-class`` and `make_forecaster` are the daemon's
(`controller.daemon.forecast.pv`): they do I/O. docs/forecast.md describes them all.
"""

from controller.pvforecast.base import HOUR_S, PvForecast, PvForecaster, PvForecastError, hourly_window
from controller.pvforecast.ipma_class import (
    CLASS_FACTORS,
    CloudyFor,
    IpmaClassForecaster,
    ipma_class_forecast,
)
from controller.pvforecast.offline import (
    NoisyOracleForecaster,
    OracleForecaster,
    PersistenceForecaster,
    Series,
    noisy_oracle_forecast,
    oracle_forecast,
    persistence_forecast,
)
from controller.pvforecast.power import PVLIB_MISSING, ac_limit_w, clear_sky_pv, pv_from_poa
from controller.pvforecast.spec import OFFLINE_ONLY, PROVIDERS, ForecastSpec, ForecastSpecError, parse_spec

__all__ = [
    "CLASS_FACTORS",
    "HOUR_S",
    "OFFLINE_ONLY",
    "PROVIDERS",
    "PVLIB_MISSING",
    "CloudyFor",
    "ForecastSpec",
    "ForecastSpecError",
    "IpmaClassForecaster",
    "NoisyOracleForecaster",
    "OracleForecaster",
    "PersistenceForecaster",
    "PvForecast",
    "PvForecastError",
    "PvForecaster",
    "Series",
    "ac_limit_w",
    "clear_sky_pv",
    "hourly_window",
    "ipma_class_forecast",
    "noisy_oracle_forecast",
    "oracle_forecast",
    "parse_spec",
    "persistence_forecast",
    "pv_from_poa",
]
