"""The offline simulation: the decision core and the VRFB model, step by step, over PV and load profiles.

The loop is compiled with numba and calls `controller.core.step`, the very function the daemon calls each
cycle, so a strategy exists once. How the battery answers is a `Response`: ``ideal`` (the command is
delivered within its step, the paper's assumption) or ``lagged`` (the default: measure, then act, through
the inverter's first-order lag, as the daemon lives it; see docs/ramp-control.md).
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numba
import numpy as np
import numpy.typing as npt

from config.schema import Config, Strategy
from controller import core, curtail, limiter_history
from controller.decision import CoreState, setpoint_record
from controller.timeutil import EPOCH, OFFSET_STEP_S, local_days, night_calendar, offset_calendar
from drivers.devices import soc_register_resolution
from simulator import vrfb
from simulator.profiles import Profiles

if TYPE_CHECKING:
    from simulator.planning import OfflinePlanner

F64 = npt.NDArray[np.float64]
Calendar = tuple[int, npt.NDArray[Any]]  # (first quarter hour or night since the epoch, one value each)

CHUNK_STEPS = 43_200  # one simulated day at 2 s: the unit of progress reporting
PLAN_STEP_S = 900.0  # scm-rr-plan: the plan's guidance changes on the quarter hour


@numba.njit(cache=True, inline="always")
def _quantised(soc: float, per_unit: float) -> float:
    """The SOC as a register with `per_unit` counts per unit SOC reads it (rounded half away from zero,
    as `drivers.codec.encode` writes it); `per_unit` 0 = exact."""
    if per_unit > 0.0:
        return math.floor(soc * per_unit + 0.5) / per_unit
    return soc


@numba.njit(cache=True, nogil=True)
def _simulate(
    pv_w: F64,
    load_w: F64,
    t_utc: F64,
    offsets: Calendar,
    nights: Calendar,
    sp: core.Record,
    state: core.Record,
    ring: F64,
    tables: F64,
    soc: float,
    p_inverter: float,
    metered: float,
    lagged: bool,
    lookahead: bool,
    lag_mean: float,
    lag_end: float,
    soc_per_unit: float,
    dt_s: float,
    start: int,
    stop: int,
    out_cmd: F64,
    out_battery: F64,
    out_soc: F64,
    out_mode: npt.NDArray[np.int8],
    out_flags: npt.NDArray[np.int8],
    pv_limit: F64,
    out_pv: F64,
) -> tuple[float, float, float]:
    """Steps `start` .. `stop` of the arrays; (soc, p_inverter, metered) in and out carry the battery
    across calls, so any split of a run into calls gives the same steps.

    A curtailable PV inverter (`pv_limit` of 3: its limit in force [W, inf = none], its rated power [W] and
    its lag over a step; empty: none) delivers min(the profile's PV, the limit): the meters read that at the
    start of the step, into `out_pv`, and the new limit follows with the lag (`_pv_inverter`)."""
    offset_first, offset_table = offsets
    night_first, night_table = nights
    decision_s = sp[0].night_decision_s
    standby = tables[0, vrfb.H_STANDBY_W]
    for k in range(start, stop):
        quarter = int(math.floor(t_utc[k] / OFFSET_STEP_S))  # noqa: RUF046 - an int index in numba too
        t_local = t_utc[k] + offset_table[quarter - offset_first]
        night = int(math.floor((t_local - decision_s) / 86400.0))  # noqa: RUF046
        cloudy = night_table[night - night_first]
        p_charge, p_discharge = vrfb.available_power(soc, tables)
        if lagged:
            metered = vrfb.idle_or(p_inverter) - standby
        seen = k + 1 if lookahead and k + 1 < len(pv_w) else k  # the oracle sees the coming sample
        pv_seen = pv_w[seen] if len(pv_limit) == 0 else min(pv_w[seen], pv_limit[0])
        cmd, mode, _reason, flags, limit = core.step(
            pv_seen, load_w[seen], _quantised(soc, soc_per_unit), p_charge, p_discharge, metered, cloudy,
            t_local, sp, state, ring,
        )  # fmt: skip
        if len(pv_limit) != 0:
            out_pv[k] = _pv_inverter(pv_w[k], limit, lagged, pv_limit)
        out_soc[k] = soc
        if lagged:
            # The meters read at the start of the step, before the command; over the step the inverter
            # moves toward the command (clipped to what the battery gives) with a first-order lag.
            out_battery[k] = metered
            target = min(max(cmd, -p_charge), p_discharge)
            soc, _ = vrfb.advance(soc, target + (p_inverter - target) * lag_mean, dt_s, tables)
            p_inverter = target + (p_inverter - target) * lag_end
        else:  # delivered within the step; the next step's meters see this one's power
            soc, metered = vrfb.advance(soc, cmd, dt_s, tables)
            out_battery[k] = metered
            p_inverter = metered + standby
        out_cmd[k] = cmd
        out_mode[k] = mode
        out_flags[k] = flags
    return soc, p_inverter, metered


@numba.njit(cache=True, inline="always")
def _pv_inverter(available: float, limit: float, lagged: bool, inverter: F64) -> float:
    """The PV delivered over a step, and the inverter's limit in force after it (`inverter`: the limit in
    force [W, inf = none], the rated power [W], the lag's factor over a step). Lagged: the meters read the
    PV at the start of the step, within the limit in force, and the limit then moves toward the new one
    (released: toward the rated power, then none) with a first-order lag, starting from the output. Ideal:
    the new limit applies over the step it is given in."""
    in_force, rated, lag_end = inverter[0], inverter[1], inverter[2]
    if not lagged:
        inverter[0] = limit if limit == limit else math.inf
        return min(available, inverter[0])
    delivered = min(available, in_force)
    target = limit if limit == limit else rated
    if in_force == math.inf:
        if limit != limit:
            return delivered
        in_force = delivered  # a new limit: the output moves from where it is
    in_force = target + (in_force - target) * lag_end
    if limit != limit and in_force >= rated - 0.5:
        in_force = math.inf  # released: the inverter has its whole power again
    inverter[0] = in_force
    return delivered


def drop_stale_cache(folder: Path, stem: str, sources: Iterable[Path]) -> bool:
    """Delete numba's cached machine code ``<stem>.*.nbi/nbc`` in `folder` unless `sources` are unchanged.

    numba keys a cached function on its own source file only: after an edit of `controller.core` or
    `simulator.vrfb`, `_simulate` would otherwise load the machine code of the old decision core and
    battery model, silently. A fingerprint of the sources, kept beside the cache, decides. Returns
    whether it deleted (or found nothing to keep); a read-only folder is left alone.
    """
    digest = hashlib.sha256()
    for source in sources:
        digest.update(source.read_bytes())
    stamp = folder / f"{stem}.deps.sha256"
    try:
        if stamp.is_file() and stamp.read_text(encoding="ascii") == digest.hexdigest():
            return False
        for stale in folder.glob(f"{stem}.*.nb[ic]"):
            stale.unlink(missing_ok=True)
        stamp.write_text(digest.hexdigest(), encoding="ascii")
    except OSError:  # a read-only install: numba does not cache there either
        return False
    return True


_cache_folder = getattr(getattr(_simulate, "_cache", None), "cache_path", None)
if _cache_folder is not None:  # None: numba's JIT disabled
    drop_stale_cache(
        Path(_cache_folder),
        Path(__file__).stem,
        [Path(str(m.__file__)) for m in (core, curtail, limiter_history, vrfb, sys.modules[__name__])],
    )


@dataclass(frozen=True)
class Response:
    """How the simulated battery answers the controller.

    ``ideal`` is the paper's assumption: the battery delivers each command over the step it is given in,
    and the meters see it there. ``lagged`` is the real loop, as the daemon lives it against the plant or
    the devices: the meters read at the start of a step, the command follows, and the inverter moves
    toward it with a first-order lag of `time_constant_s`; the controller reads the SOC as the
    inverter's register gives it (`soc_resolution`).
    """

    kind: Literal["ideal", "lagged", "oracle"] = "lagged"
    time_constant_s: float = 1.0
    soc_resolution: float = 0.0  # [0..1] per count of the SOC register; 0 = exact

    def describe(self) -> str:
        if self.kind == "ideal":
            return "ideal (the command is delivered within its step)"
        if self.kind == "oracle":
            lag = f"{self.time_constant_s:g} s"
            return f"oracle (lagged, {lag}, but the controller sees the coming sample's PV and load: a floor)"
        step = 100.0 * self.soc_resolution
        res = f"SOC read in steps of {step:g} %" if step else "SOC exact"
        return f"lagged (measure, then act; first-order lag {self.time_constant_s:g} s; {res})"

    @classmethod
    def for_site(cls, config: Config, kind: str = "lagged") -> Response:
        """The response of the configured site: the plant's inverter lag, the inverter map's SOC step."""
        if kind not in ("ideal", "lagged", "oracle"):
            raise ValueError(f"unknown battery response {kind!r}; expected ideal, lagged or oracle")
        if kind == "ideal":
            return cls("ideal", 0.0, 0.0)
        return cls(
            "oracle" if kind == "oracle" else "lagged",
            float(config.plant.response_time_constant_s),
            soc_register_resolution(config.devices.inverters()[0].map) or 0.0,
        )


@dataclass(frozen=True)
class CloudyDays:
    """Per local date, whether the day is forecast cloudy, and where that came from."""

    source: str  # "file:<name>", "oracle" or "none"
    cloudy: Mapping[dt.date, bool]
    detail: Mapping[str, Any] = field(default_factory=dict)  # ISO date -> what decided it


@dataclass
class RunResult:
    """One strategy's simulated time series (one row per control step) and its KPIs."""

    strategy: Strategy
    t_utc: F64
    pv_w: F64  # the PV delivered: the profile's, less what a PV inverter was limited to
    load_w: F64
    battery_cmd_w: F64
    battery_w: F64
    soc: F64  # at the start of each step
    mode: npt.NDArray[np.int8]
    flags: npt.NDArray[np.int8]
    soc_end: float
    stored_energy_delta_wh: float
    kpis: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    pv_available_w: F64 | None = None  # the profile's PV, where a PV inverter curtailed it (else None)

    @property
    def pv_raw_w(self) -> F64:
        """The PV the sky gave: the profile's, whatever a PV inverter delivered of it."""
        return self.pv_w if self.pv_available_w is None else self.pv_available_w

    @property
    def grid_w(self) -> F64:
        return self.load_w - self.pv_w - self.battery_w

    @property
    def ramp_violation(self) -> npt.NDArray[np.bool_]:
        return np.asarray((self.flags & core.FLAG_RAMP_VIOLATION) != 0, dtype=np.bool_)

    @property
    def ramp_controlled(self) -> npt.NDArray[np.bool_]:
        return np.asarray((self.flags & core.FLAG_RAMP_CONTROLLED) != 0, dtype=np.bool_)


@functools.lru_cache(maxsize=8)
def battery_model(params: vrfb.VrfbParams) -> vrfb.VrfbModel:
    """The VRFB model of these parameters; its tables are built once per process (they are read-only)."""
    return vrfb.VrfbModel(params)


@dataclass
class StepOutputs:
    """What the loop records for a run of steps (one row per control step)."""

    battery_cmd_w: F64
    battery_w: F64  # metered at the start of each step (lagged) or delivered over it (ideal)
    soc: F64  # at the start of each step
    mode: npt.NDArray[np.int8]
    flags: npt.NDArray[np.int8]
    pv_w: F64 | None = None  # the PV delivered, where a PV inverter may curtail (None: the profile's)

    @classmethod
    def empty(cls, n: int, *, curtail: bool = False) -> StepOutputs:
        return cls(
            np.empty(n), np.empty(n), np.empty(n), np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int8),
            np.empty(n) if curtail else None,
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.soc)

    def head(self, n: int) -> StepOutputs:
        """The first `n` steps (views)."""
        return StepOutputs(
            self.battery_cmd_w[:n], self.battery_w[:n], self.soc[:n], self.mode[:n], self.flags[:n],
            None if self.pv_w is None else self.pv_w[:n],
        )  # fmt: skip

    def delivered_pv(self, pv_w: F64) -> F64:
        """The PV delivered over these steps, given the profile's `pv_w` (the same steps)."""
        return pv_w if self.pv_w is None else self.pv_w


class StrategyRun:
    """One strategy's simulation over a span of steps, advanced a chunk of steps at a time.

    Everything the loop carries from one step to the next lives here between chunks: the decision core's
    state (its record and the paper method's ring), the SOC, the inverter's power and what its meter
    reads. Any split of the span into chunks therefore gives the same steps as one call (what
    `simulate` does with whole arrays). The calendars (UTC offsets, nights' forecasts) are built for the
    whole span at the start, so a chunk costs nothing but its steps.

    Parameters
    ----------
    config : Config
        The site, battery and setpoints (the strategy and period are set from the arguments).
    strategy : Strategy
        The strategy run.
    forecast : CloudyDays
        The nights' forecasts.
    first_utc, last_utc : float
        Start of the first and of the last step of the whole span [s UTC].
    period_s : float
        Control period [s].
    response : Response, optional
        Default: the site's lagged response (`Response.for_site`).
    """

    def __init__(
        self,
        config: Config,
        strategy: Strategy,
        forecast: CloudyDays,
        first_utc: float,
        last_utc: float,
        period_s: float,
        *,
        response: Response | None = None,
        planner: OfflinePlanner | None = None,
    ) -> None:
        self.response = Response.for_site(config) if response is None else response
        self.planner = planner  # scm-rr-plan: plans on the simulated clock (simulator.planning)
        self.strategy = strategy
        setpoints = config.setpoints.model_copy(update={"strategy": strategy, "control_period_s": period_s})
        pv_inverter = config.devices.pv_inverter
        self._sp = setpoint_record(setpoints, config.battery, config.site, pv_inverter)
        # the limiter's history holds what this run's meters read: the command itself when the battery
        # delivers it within its step (ideal), the power metered at the start of the step otherwise
        self._sp[0]["hist_commanded"] = int(self.response.kind == "ideal")
        self._sp[0]["soc_step"] = self.response.soc_resolution
        self.model = battery_model(vrfb.VrfbParams.from_battery(config.battery))
        span = np.array([first_utc, last_utc], dtype=np.float64)
        self._offsets = offset_calendar(span, config.site.tz)
        self._nights = night_calendar(
            span, self._offsets, float(self._sp[0].night_decision_s), dict(forecast.cloudy)
        )
        self._state = CoreState.fresh(setpoints.ring_samples)
        self.soc0 = self.soc = float(config.battery.initial_soc)
        self._p_inverter = 0.0
        self._metered = vrfb.idle_or(0.0) - float(self.model.tables[0, vrfb.H_STANDBY_W])
        self.dt_s = float(period_s)
        tau = self.response.time_constant_s
        self._lag_end = math.exp(-self.dt_s / tau) if tau > 0 else 0.0
        self._lag_mean = tau / self.dt_s * (1.0 - self._lag_end) if tau > 0 else 0.0
        self._per_unit = 1.0 / self.response.soc_resolution if self.response.soc_resolution > 0 else 0.0
        # the PV inverter: its limit in force (none), its rated power, its lag's factor over a step
        self.curtail = pv_inverter is not None
        self._pv_inverter = np.empty(0)
        if pv_inverter is not None:
            tau_pv = pv_inverter.response_time_constant_s
            lag = math.exp(-self.dt_s / tau_pv) if tau_pv > 0 else 0.0
            self._pv_inverter = np.array([math.inf, float(self._sp[0].pv_rated_w), lag])
        self.steps = 0
        self.engine_s = 0.0  # CPU time of the compiled loop [s] (its thread's: not another's share)

    def advance(
        self,
        t_utc: F64,
        pv_w: F64,
        load_w: F64,
        out: StepOutputs | None = None,
        start: int = 0,
        stop: int | None = None,
    ) -> StepOutputs:
        """Simulate steps `start` .. `stop` of the arrays (default all), writing into `out` at the same
        indices (default: new arrays of the arrays' length); the steps must follow the previous ones."""
        n = len(t_utc)
        stop = n if stop is None else stop
        if out is None:
            out = StepOutputs.empty(n, curtail=self.curtail)
        if self.curtail and (out.pv_w is None or len(out.pv_w) < stop):
            raise ValueError(
                "a run with a PV inverter needs outputs with pv_w: StepOutputs.empty(curtail=True)"
            )
        out_pv = out.pv_w if self.curtail and out.pv_w is not None else np.empty(0)
        if self.planner is None:
            self._steps(t_utc, pv_w, load_w, out, out_pv, start, stop)
            return out
        k = start  # scm-rr-plan: a quarter hour at a time, the plan's guidance set before each
        while k < stop:
            t = float(t_utc[k])
            boundary = (math.floor(t / PLAN_STEP_S) + 1) * PLAN_STEP_S
            end = k + int(np.searchsorted(t_utc[k:stop], boundary))
            guidance = self.planner.before(t, _quantised(self.soc, self._per_unit), self._sp)
            self._steps(t_utc, pv_w, load_w, out, out_pv, k, end)
            pv_seen = out_pv[k:end] if len(out_pv) else pv_w[k:end]
            self.planner.observe(t_utc[k:end], pv_seen, load_w[k:end], guidance.in_force)
            k = end
        return out

    def _steps(self, t_utc: F64, pv_w: F64, load_w: F64, out: StepOutputs, out_pv: F64, start: int,
               stop: int) -> None:  # fmt: skip
        t0 = time.thread_time()
        self.soc, self._p_inverter, self._metered = _simulate(
            pv_w, load_w, t_utc, self._offsets, self._nights, self._sp, self._state.record, self._state.ring,
            self.model.tables, self.soc, self._p_inverter, self._metered, self.response.kind != "ideal",
            self.response.kind == "oracle", self._lag_mean, self._lag_end, self._per_unit, self.dt_s,
            start, stop,
            out.battery_cmd_w, out.battery_w, out.soc, out.mode, out.flags, self._pv_inverter, out_pv,
        )  # fmt: skip
        self.engine_s += time.thread_time() - t0
        self.steps += stop - start

    @property
    def stored_energy_delta_wh(self) -> float:
        """Stored energy now minus at the start [Wh]."""
        return self.model.stored_energy_wh(self.soc) - self.model.stored_energy_wh(self.soc0)

    def meta(self, config: Config, pv_source: str, load_source: str, weather_source: str) -> dict[str, Any]:
        """The run's description for kpis.json."""
        return {
            "period_s": self.dt_s,
            "steps": self.steps,
            "pv_source": pv_source,
            "load_source": load_source,
            "weather_source": weather_source,
            "initial_soc": self.soc0,
            "response": self.response.describe(),
            "ramp_method": config.setpoints.ramp_control.method if self.strategy != Strategy.SCM else None,
            **({} if self.planner is None else {"plan": self.planner.stats.summary()}),
        }


def simulate(
    config: Config,
    profiles: Profiles,
    strategy: Strategy,
    forecast: CloudyDays,
    *,
    response: Response | None = None,
    progress: Callable[[int], None] | None = None,
) -> RunResult:
    """Run one strategy over the profiles; `progress(n_steps_done)` is called after each chunk.

    `response` defaults to the site's lagged response (`Response.for_site`). scm-rr-plan plans as the daemon
    does with ``setpoints.plan.forecast: ipma-class``, started with the run: the IPMA classes of `forecast`
    from its first night decision on, the load measured in the run, a horizon that does not know the run's
    end (`simulator.planning`).
    """
    n = len(profiles.t_utc)
    t_utc = np.ascontiguousarray(profiles.t_utc, dtype=np.float64)
    planner = None
    if strategy == Strategy.SCM_RR_PLAN:  # planned as the daemon plans: ipma-class, the load measured so far
        from controller.pvforecast import ForecastSpec
        from simulator.planning import OfflinePlanner

        planner = OfflinePlanner(config, ForecastSpec("ipma-class"), dict(forecast.cloudy), None,
                                 run_start_utc=float(t_utc[0]))  # fmt: skip
    run = StrategyRun(config, strategy, forecast, float(t_utc[0]), float(t_utc[-1]), profiles.period_s,
                      response=response, planner=planner)  # fmt: skip
    pv = np.ascontiguousarray(profiles.pv_w, dtype=np.float64)
    load = np.ascontiguousarray(profiles.load_w, dtype=np.float64)
    out = StepOutputs.empty(n, curtail=run.curtail)
    for start in range(0, n, CHUNK_STEPS):
        stop = min(n, start + CHUNK_STEPS)
        run.advance(t_utc, pv, load, out, start, stop)
        if progress is not None:
            progress(stop - start)
    return RunResult(
        strategy=strategy,
        t_utc=profiles.t_utc,
        pv_w=out.delivered_pv(pv),
        load_w=load,
        battery_cmd_w=out.battery_cmd_w,
        battery_w=out.battery_w,
        soc=out.soc,
        mode=out.mode,
        flags=out.flags,
        soc_end=float(run.soc),
        stored_energy_delta_wh=run.stored_energy_delta_wh,
        meta=run.meta(config, profiles.pv_source, profiles.load_source, forecast.source),
        pv_available_w=None if out.pv_w is None else pv,
    )


def simulate_all(
    config: Config,
    profiles: Profiles,
    strategies: Iterable[Strategy],
    forecast: CloudyDays,
    *,
    progress: Callable[[int], None] | None = None,
) -> dict[str, RunResult]:
    return {s.value: simulate(config, profiles, s, forecast, progress=progress) for s in strategies}


def nights_charged(result: RunResult, tz: dt.tzinfo) -> list[dt.date]:
    """Local dates on which the battery night-charged at least once."""
    charging = result.mode == core.MODE_NIGHT_CHARGE
    if not charging.any():
        return []
    days = np.unique(local_days(result.t_utc[charging], tz))
    return [EPOCH + dt.timedelta(days=int(d)) for d in days]


def finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
