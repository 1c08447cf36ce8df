"""The PV forecast's network provider ``open-meteo``, the fallback to ``ipma-class``, and
`make_forecaster` for every spec (async I/O; the providers of `controller.pvforecast` are pure).

`OpenMeteoForecaster` GETs Open-Meteo's hourly GTI and air temperature under one total deadline a
request (`client.get_within`, as for IPMA), retries with a doubling delay
(never after HTTP 429: asking again makes a rate limit worse), validates the answer
(`openmeteo.parse_hourly`: status, JSON shape, lengths, NaN, location) and that it covers the window, then
converts it to PV power with pvlib (`controller.pvforecast.pv_from_poa`). `FallbackForecaster` asks one
provider and, on any error, another, and says which answered and why in a ``pv_forecast.fallback`` event
and in the forecast's ``fallback_reason``. The planner of scm-rr-plan asks these
(`controller.daemon.plan`); the night charge of the paper's rule does not.
"""

from __future__ import annotations

import asyncio
import datetime as dt
from collections.abc import Awaitable, Callable

import numpy as np
import numpy.typing as npt
import structlog

from config.schema import Config, OpenMeteo, Site
from controller.daemon.forecast.client import get_within
from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short
from controller.daemon.forecast.openmeteo import MAX_BODY_BYTES, OpenMeteoHourly, forecast_url, parse_hourly
from controller.pvforecast import (
    HOUR_S,
    CloudyFor,
    ForecastSpec,
    IpmaClassForecaster,
    NoisyOracleForecaster,
    OracleForecaster,
    PersistenceForecaster,
    PvForecast,
    PvForecaster,
    PvForecastError,
    Series,
    ac_limit_w,
    hourly_window,
    parse_spec,
    pv_from_poa,
)

log = structlog.get_logger("controller.daemon.forecast.pv")

Clock = Callable[[], dt.datetime]
Sleep = Callable[[float], Awaitable[None]]
HEADERS = {"Accept": "application/json", "Accept-Encoding": "identity",
           "User-Agent": "vrfb-ems (PV forecast)"}  # fmt: skip


def _utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class OpenMeteoForecaster:
    """``open-meteo``: Open-Meteo's hourly irradiance on the array's plane, as PV power with pvlib."""

    name = "open-meteo"

    def __init__(
        self,
        settings: OpenMeteo,
        site: Site,
        ac_limit_w: float,
        *,
        clock: Clock = _utc_now,
        sleep: Sleep = asyncio.sleep,
    ) -> None:
        self._settings, self._site, self._ac_limit_w = settings, site, ac_limit_w
        self._clock, self._sleep = clock, sleep

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        t = hourly_window(start, hours)
        url = forecast_url(self._settings.base_url, self._site, float(t[0]), float(t[-1]))
        attempt = 0
        while True:
            attempt += 1
            try:
                answer = await self._get(url)
                break
            except ForecastError as exc:
                if exc.kind is ForecastErrorKind.RATE_LIMITED or attempt > self._settings.retries:
                    raise
                delay = self._settings.backoff_initial_s * 2.0 ** (attempt - 1)
                log.warning("pv_forecast.attempt_failed", provider=self.name, attempt=attempt,
                            reason=exc.reason, retry_in_s=delay)  # fmt: skip
                await self._sleep(delay)
        covered = np.isin(t, answer.t_utc)
        if not covered.all():
            first = dt.datetime.fromtimestamp(t[~covered][0], dt.UTC).isoformat(timespec="minutes")
            raise ForecastError(
                ForecastErrorKind.SCHEMA,
                f"the answer lacks {int((~covered).sum())} of the {hours} hours asked, from {first}",
            )
        where = np.searchsorted(answer.t_utc, t)  # every step is there: its index in the answer
        power = await asyncio.to_thread(  # off the event loop: pvlib's first import takes about a second
            pv_from_poa, answer.gti_w_m2[where], answer.temp_air_c[where], self._site.pv, self._ac_limit_w
        )
        return PvForecast(t, power, HOUR_S, self.name, self._clock())

    async def _get(self, url: str) -> OpenMeteoHourly:
        status, phrase, _, body = await get_within(url, HEADERS, MAX_BODY_BYTES, self._settings.timeout_s)
        return parse_hourly(
            status, phrase, body, short(url), self._site, self._settings.max_location_offset_deg
        )


class FallbackForecaster:
    """Asks `primary`; on any error, `fallback`, whose forecast then carries the primary's reason.

    log_events : log ``pv_forecast.fallback`` (and ``pv_forecast.crashed``); a command that prints the
        reason itself on stdout passes False.
    """

    def __init__(self, primary: PvForecaster, fallback: PvForecaster, *, log_events: bool = True) -> None:
        self.primary, self.fallback, self._log_events = primary, fallback, log_events
        self.name = f"{primary.name}+{fallback.name}"

    async def forecast(self, start: dt.datetime, hours: int) -> PvForecast:
        try:
            return await self.primary.forecast(start, hours)
        except (ForecastError, PvForecastError) as exc:
            reason = exc.reason if isinstance(exc, ForecastError) else str(exc)
        except Exception as exc:  # a bug must not cost the planner its forecast: fall back, loudly
            if self._log_events:
                log.exception("pv_forecast.crashed", provider=self.primary.name)
            reason = f"{ForecastErrorKind.INTERNAL.value}: {type(exc).__name__}: {short(str(exc))}"
        answer = await self.fallback.forecast(start, hours)
        if self._log_events:
            log.warning("pv_forecast.fallback", primary=self.primary.name, answered=answer.source,
                        reason=reason, start=start.isoformat(), hours=hours)  # fmt: skip
        return PvForecast(answer.t_utc, answer.power_w, answer.step_s, answer.source, answer.issued, reason)


Truth = tuple[npt.ArrayLike, npt.ArrayLike]  # (t_utc [s], power [W]): a PV series


def make_forecaster(
    spec: str | ForecastSpec,
    config: Config,
    *,
    cloudy_for: CloudyFor | None = None,
    measured: Truth | None = None,
    truth: Truth | None = None,
    seed: int = 0,
    clock: Clock = _utc_now,
    sleep: Sleep = asyncio.sleep,
) -> PvForecaster:
    """The provider `spec` names (`controller.pvforecast.parse_spec`), for the site of `config`.

    cloudy_for : the IPMA class of a local date, for ``ipma-class`` (default: none known).
    measured : the site's measured PV, for ``persistence``.
    truth : the true PV, for ``oracle`` and ``noisy-oracle`` (offline only).
    seed : the seed of ``noisy-oracle``'s error.

    Raises ForecastSpecError for a bad spec, PvForecastError when a series it needs is not given.
    """
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    site, limit = config.site, ac_limit_w(config)
    if parsed.provider == "open-meteo":
        return OpenMeteoForecaster(config.forecast.open_meteo, site, limit, clock=clock, sleep=sleep)
    if parsed.provider == "ipma-class":
        return IpmaClassForecaster(site, limit, cloudy_for or (lambda _date: None), clock)
    if parsed.provider == "persistence":
        if measured is None:
            raise PvForecastError("forecast 'persistence' needs the site's measured PV series")
        return PersistenceForecaster(Series(*measured), site.tz, clock)
    if truth is None:
        raise PvForecastError(f"forecast {str(parsed)!r} needs the true PV series: offline only")
    if parsed.sigma is None:
        return OracleForecaster(Series(*truth), clock)
    return NoisyOracleForecaster(Series(*truth), parsed.sigma, seed, clock)


def default_forecaster(
    config: Config,
    cloudy_for: CloudyFor | None = None,
    *,
    clock: Clock = _utc_now,
    sleep: Sleep = asyncio.sleep,
) -> FallbackForecaster:
    """The daemon's PV forecast: ``open-meteo``, with ``ipma-class`` behind it.

    cloudy_for : the IPMA class of a local date (True cloudy, False clear, None unknown). Not
        `ForecastService.cloudy_for` as it is: a night decided by a fallback policy says "charge", not a
        class; the wiring (the planner) is to tell them apart, as `vrfb-ems forecast --pv` does.
    """
    return FallbackForecaster(
        make_forecaster("open-meteo", config, clock=clock, sleep=sleep),
        make_forecaster("ipma-class", config, cloudy_for=cloudy_for, clock=clock),
    )


async def day_pv_summary(
    config: Config, day: dt.date, provider: str, cloudy: bool | None
) -> dict[str, object]:
    """The expected PV of the local date `day` (`vrfb-ems forecast --pv`): ``open-meteo`` (with
    ``ipma-class`` behind it, as the daemon would ask; one attempt) or ``ipma-class`` alone; `cloudy` is
    the IPMA class of `day` (None: unknown)."""
    tz = config.site.tz
    start = dt.datetime.combine(day, dt.time(0), tzinfo=tz)
    hours = round((dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0), tzinfo=tz) - start)
                  .total_seconds() / HOUR_S)  # fmt: skip
    classes: CloudyFor = lambda d: cloudy if d == day else None  # noqa: E731
    ipma = make_forecaster("ipma-class", config, cloudy_for=classes)
    forecaster: PvForecaster = ipma
    if provider == "open-meteo":  # one attempt, as for IPMA: an operator is waiting
        once = config.forecast.open_meteo.model_copy(update={"retries": 0})
        primary = OpenMeteoForecaster(once, config.site, ac_limit_w(config))
        forecaster = FallbackForecaster(primary, ipma, log_events=False)  # the reason is in the line
    fc = await forecaster.forecast(start.astimezone(dt.UTC), hours)
    return {
        "date": day.isoformat(),
        "source": fc.source,
        "energy_kwh": round(fc.energy_wh() / 1000.0, 2),
        "peak_w": round(float(fc.power_w.max()), 1),
        "fallback_reason": fc.fallback_reason,
    }
