"""A simulation study, from inputs to results: the configuration and profiles, the forecast, the runs of
each strategy and ramp method, and the KPIs of each run (what `vrfb-ems simulate` and the HIL call)."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from config import Config, Strategy, load_config
from controller import ramps
from controller.errors import UserError
from controller.kpi import CurtailedEnergy, compute_kpis
from controller.tariff import cost_of
from controller.timeutil import parse_instant
from simulator.engine import CloudyDays, Response, RunResult, battery_model, nights_charged
from simulator.profiles import (
    Profiles,
    build_profiles,
    demo_weather_path,
    oracle_weather,
    read_weather_file,
)
from simulator.profiles.build import PvKind
from simulator.profiles.source import ProfileSource, open_profiles
from simulator.progress import QUIET, Progress
from simulator.report.cost import add_stored_value
from simulator.vrfb import VrfbParams

RAMP_METHODS = ("limiter", "paper")


def _time(value: str | None, name: str) -> dt.datetime | None:
    if value is None:
        return None
    try:
        return parse_instant(value, name)
    except ValueError as exc:
        raise UserError(str(exc)) from exc


def parse_strategies(text: str) -> list[Strategy]:
    """`scm,scm-rr,...` -> the strategies; UserError for an unknown one."""
    out = []
    for name in text.split(","):
        try:
            out.append(Strategy(name.strip()))
        except ValueError as exc:
            known = ", ".join(s.value for s in Strategy)
            raise UserError(f"--strategy: unknown strategy {name.strip()!r} (known: {known})") from exc
    return out


def _with_nameplate(cfg: Config, nameplate_w: float | None) -> Config:
    """`cfg` with the PV array's nameplate given on the command line (--pv-nameplate-w), if any."""
    if nameplate_w is None:
        return cfg
    from pydantic import ValidationError

    from config.schema import PvArray

    try:  # validated as the YAML's would be (model_copy would take any float)
        array = PvArray.model_validate({**cfg.site.pv.model_dump(), "nameplate_w": nameplate_w})
    except ValidationError as exc:
        raise UserError(f"pv_nameplate_w {nameplate_w!r}: {exc.errors()[0]['msg']}") from exc
    return cfg.model_copy(update={"site": cfg.site.model_copy(update={"pv": array})})


def load_inputs(
    config_path: str | None,
    *,
    pv: str | None = None,
    pv_column: str | None = None,
    pv_kind: PvKind = "power",
    pv_nameplate_w: float | None = None,
    load: str | None = None,
    load_column: str | None = None,
    annual_load_kwh: float | None = None,
    start: str | None = None,
    end: str | None = None,
) -> tuple[Config, Profiles]:
    """The configuration and the profiles of a study (the demo week without a PV file).

    Raises ConfigError, ProfileError, or UserError for a period of fewer than two steps.
    """
    cfg = load_config(config_path)
    profiles = build_profiles(
        cfg.site,
        cfg.setpoints.control_period_s,
        pv_path=pv,
        pv_column=pv_column,
        pv_kind=pv_kind,
        pv_nameplate_w=pv_nameplate_w,
        load_path=load,
        load_column=load_column,
        annual_load_kwh=annual_load_kwh,
        start=_time(start, "--start"),
        end=_time(end, "--end"),
    )
    cfg = _with_nameplate(cfg, pv_nameplate_w)
    if len(profiles.t_utc) < 2:
        raise UserError("the selected period holds fewer than two control steps")
    return cfg, profiles


def open_inputs(
    config_path: str | None,
    *,
    pv: str | None = None,
    pv_column: str | None = None,
    pv_kind: PvKind = "power",
    pv_nameplate_w: float | None = None,
    load: str | None = None,
    load_column: str | None = None,
    annual_load_kwh: float | None = None,
    start: str | None = None,
    end: str | None = None,
    progress: Progress = QUIET,
    config: Config | None = None,
) -> tuple[Config, ProfileSource]:
    """`load_inputs` as a stream: the configuration and the profiles, read and converted now, resampled
    a chunk at a time later (`simulator.profiles.source.open_profiles`); the caller closes the source.
    `config` is used instead of reading `config_path` when given."""
    cfg = load_config(config_path) if config is None else config
    source = open_profiles(
        cfg.site,
        cfg.setpoints.control_period_s,
        pv_path=pv,
        pv_column=pv_column,
        pv_kind=pv_kind,
        pv_nameplate_w=pv_nameplate_w,
        load_path=load,
        load_column=load_column,
        annual_load_kwh=annual_load_kwh,
        start=_time(start, "--start"),
        end=_time(end, "--end"),
        progress=progress,
    )
    cfg = _with_nameplate(cfg, pv_nameplate_w)
    if source.steps < 2:
        source.close()
        raise UserError("the selected period holds fewer than two control steps")
    return cfg, source


def load_forecast(weather: str | None, cfg: Config, profiles: Profiles, demo: bool) -> CloudyDays:
    """The per-day forecast: a weather-type file, or the oracle; the demo week brings its own file."""
    if weather is None and demo:
        weather = str(demo_weather_path())
    if weather is None or weather == "oracle":
        days = oracle_weather(profiles, cfg.site)
        return CloudyDays(
            source="oracle (clear-sky index of the day's own PV)",
            cloudy={d: o.cloudy for d, o in days.items()},
            detail={d.isoformat(): round(o.clear_sky_index, 3) for d, o in days.items()},
        )
    return file_forecast(weather, cfg)


def file_forecast(weather: str, cfg: Config) -> CloudyDays:
    """The per-day forecast of a weather-type file (IPMA idWeatherType per day)."""
    types = read_weather_file(weather)
    cloudy_set = cfg.setpoints.cloudy_weather_types
    return CloudyDays(
        source=f"file {Path(weather).name} (IPMA idWeatherType; cloudy = {sorted(cloudy_set)})",
        cloudy={d: t in cloudy_set for d, t in types.items()},
        detail={d.isoformat(): t for d, t in types.items()},
    )


def loop_of(cfg: Config, response: Response) -> ramps.Loop:
    """What bounds the simulated battery's answer (the causes of the grid's violations): the site's
    limits, the response's inverter lag and the SOC as its register reads it."""
    return ramps.Loop.from_config(
        cfg, time_constant_s=response.time_constant_s, soc_resolution=response.soc_resolution
    )


def evaluate(
    result: RunResult, cfg: Config, definition: str, response: Response | None = None
) -> dict[str, Any]:
    """The kpis.json entry of one run: KPIs from the same code the daemon's telemetry uses. `response`:
    the battery response the run was simulated with (default: the site's lagged one)."""
    sp = cfg.setpoints
    response = Response.for_site(cfg) if response is None else response
    model = battery_model(VrfbParams.from_battery(cfg.battery))
    charge_avail, discharge_avail = model.available_power_series(result.soc)
    counts = ramps.count_ramps(
        result.pv_raw_w,  # the raw PV's ramps are the sky's, whatever a PV inverter delivered
        result.meta["period_s"],
        cfg.site.pv.nameplate_w,
        sp.ramp_limit_pct_per_min,
        definition=definition,
        grid_w=result.grid_w,
        battery_w=result.battery_w,
        load_w=result.load_w,
        charge_avail_w=charge_avail,
        discharge_avail_w=discharge_avail,
        standby_w=cfg.battery.standby_w,
        ramp_controlled=result.ramp_controlled,
        battery_cmd_w=result.battery_cmd_w,
        soc=result.soc,
        loop=loop_of(cfg, response),
    )
    k = compute_kpis(
        result.pv_w,
        result.load_w,
        result.battery_w,
        result.meta["period_s"],
        ramps=counts,
        stored_energy_change_wh=result.stored_energy_delta_wh,
    )
    if cfg.tariff is not None:  # the metered grid series, and the same load and PV with no battery
        # with no battery there is nothing to curtail for: the reference takes all the PV available
        pv_uncurtailed = result.pv_w if result.pv_available_w is None else result.pv_available_w
        dt_s, no_battery = result.meta["period_s"], result.load_w - pv_uncurtailed
        k["cost"] = cost_of(
            cfg.tariff, cfg.site.timezone, result.t_utc, result.grid_w, dt_s, no_battery_w=no_battery
        )
        add_stored_value(k["cost"], result.stored_energy_delta_wh)
    if result.pv_available_w is not None:  # a PV inverter that may curtail
        curtailed = CurtailedEnergy(result.meta["period_s"])
        curtailed.add(result.pv_available_w, result.pv_w)
        k.update(curtailed.kpis())
    k["meta"] = dict(result.meta)
    k["meta"]["nights_charged"] = [d.isoformat() for d in nights_charged(result, cfg.site.tz)]
    k["meta"]["soc_end"] = round(result.soc_end, 5)
    result.kpis = k
    return k


def parse_methods(text: str | None, cfg: Config) -> list[str]:
    """`limiter,paper` -> the ramp methods to run (default: the configuration's); UserError otherwise."""
    if text is None:
        return [cfg.setpoints.ramp_control.method]
    out = []
    for name in (n.strip() for n in text.split(",")):
        if name not in RAMP_METHODS:
            raise UserError(f"--ramp-method: unknown method {name!r} (known: {', '.join(RAMP_METHODS)})")
        if name not in out:
            out.append(name)
    return out


def cases(strategies: list[Strategy], methods: list[str], cfg: Config) -> dict[str, tuple[Strategy, Config]]:
    """The runs of a simulation: result name -> (strategy, configuration). With several ramp methods, each
    ramp-controlling strategy runs once per method and its name gains the method ("scm-rr-limiter")."""
    out: dict[str, tuple[Strategy, Config]] = {}
    for s in strategies:
        for m in methods if s != Strategy.SCM else methods[:1]:
            rc = cfg.setpoints.ramp_control.model_copy(update={"method": m})
            setpoints = cfg.setpoints.model_copy(update={"ramp_control": rc})
            run_cfg = cfg.model_copy(update={"setpoints": setpoints})
            name = s.value if len(methods) == 1 or s == Strategy.SCM else f"{s.value}-{m}"
            out[name] = (s, run_cfg)
    return out
