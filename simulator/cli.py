"""`vrfb-ems simulate` and `vrfb-ems ramps`."""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from pathlib import Path
from typing import Any

from config import Config, ConfigError, Strategy, load_config
from controller import ramps
from controller.kpi import compute_kpis
from controller.timeutil import parse_instant
from simulator.engine import Forecast, Response, RunResult, battery_model, nights_charged, simulate
from simulator.profiles import (
    ProfileError,
    Profiles,
    build_profiles,
    demo_weather_path,
    oracle_weather,
    read_weather_file,
)
from simulator.vrfb import VrfbParams

RAMP_METHODS = ("limiter", "paper")


class UserError(Exception):
    """Bad input: printed as one line, exit code 2."""


def _time(value: str | None, name: str) -> dt.datetime | None:
    if value is None:
        return None
    try:
        return parse_instant(value, name)
    except ValueError as exc:
        raise UserError(str(exc)) from exc


def _strategies(text: str) -> list[Strategy]:
    out = []
    for name in text.split(","):
        try:
            out.append(Strategy(name.strip()))
        except ValueError as exc:
            known = ", ".join(s.value for s in Strategy)
            raise UserError(f"--strategy: unknown strategy {name.strip()!r} (known: {known})") from exc
    return out


def load_inputs(args: argparse.Namespace) -> tuple[Config, Profiles]:
    cfg = load_config(args.config)
    profiles = build_profiles(
        cfg.site,
        cfg.setpoints.control_period_s,
        pv_path=args.pv,
        pv_column=args.pv_column,
        pv_kind=args.pv_kind,
        pv_nameplate_w=args.pv_nameplate_w,
        load_path=getattr(args, "load", None),
        load_column=getattr(args, "load_column", None),
        annual_load_kwh=getattr(args, "annual_load_kwh", None),
        start=_time(args.start, "--start"),
        end=_time(args.end, "--end"),
    )
    if args.pv_nameplate_w is not None:
        pv = cfg.site.pv.model_copy(update={"nameplate_w": args.pv_nameplate_w})
        cfg = cfg.model_copy(update={"site": cfg.site.model_copy(update={"pv": pv})})
    if len(profiles.t_utc) < 2:
        raise UserError("the selected period holds fewer than two control steps")
    return cfg, profiles


def load_forecast(weather: str | None, cfg: Config, profiles: Profiles, demo: bool) -> Forecast:
    """The per-day forecast: a weather-type file, or the oracle; the demo week brings its own file."""
    if weather is None and demo:
        weather = str(demo_weather_path())
    if weather is None or weather == "oracle":
        days = oracle_weather(profiles, cfg.site)
        return Forecast(
            source="oracle (clear-sky index of the day's own PV)",
            cloudy={d: o.cloudy for d, o in days.items()},
            detail={d.isoformat(): round(o.clear_sky_index, 3) for d, o in days.items()},
        )
    types = read_weather_file(weather)
    cloudy_set = cfg.setpoints.cloudy_weather_types
    return Forecast(
        source=f"file {Path(weather).name} (IPMA idWeatherType; cloudy = {sorted(cloudy_set)})",
        cloudy={d: t in cloudy_set for d, t in types.items()},
        detail={d.isoformat(): t for d, t in types.items()},
    )


def evaluate(result: RunResult, cfg: Config, definition: str) -> dict[str, Any]:
    """The kpis.json entry of one run: KPIs from the same code the daemon's telemetry uses."""
    sp = cfg.setpoints
    model = battery_model(VrfbParams.from_battery(cfg.battery))
    charge_avail, discharge_avail = model.available_power_series(result.soc)
    counts = ramps.count_ramps(
        result.pv_w,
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
    )
    k = compute_kpis(
        result.pv_w,
        result.load_w,
        result.battery_w,
        result.meta["period_s"],
        ramps=counts,
        stored_energy_change_wh=result.stored_energy_delta_wh,
    )
    k["meta"] = dict(result.meta)
    k["meta"]["nights_charged"] = [d.isoformat() for d in nights_charged(result, cfg.site.tz)]
    k["meta"]["soc_end"] = round(result.soc_end, 5)
    result.kpis = k
    return k


def _progress(total: int) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="step", unit_scale=True, delay=1.0, file=sys.stderr, leave=False)


def _methods(text: str | None, cfg: Config) -> list[str]:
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


def run_simulate(args: argparse.Namespace) -> int:
    from simulator import report

    try:
        strategies = _strategies(args.strategy)
        cfg, profiles = load_inputs(args)
        methods = _methods(args.ramp_method, cfg)
        response = Response.for_site(cfg, args.response)
        forecast = load_forecast(args.weather, cfg, profiles, demo=args.pv is None)
    except (ConfigError, ProfileError, UserError, ValueError) as exc:
        print(f"vrfb-ems simulate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict[str, RunResult] = {}
    runs = cases(strategies, methods, cfg)
    with _progress(len(profiles.t_utc) * len(runs)) as bar:
        for name, (s, run_cfg) in runs.items():
            results[name] = simulate(run_cfg, profiles, s, forecast, response=response, progress=bar.update)
    for name, r in results.items():
        evaluate(r, runs[name][1], args.ramp_definition)
        r.meta["forecast_detail"] = {str(k): v for k, v in forecast.detail.items()}
    elapsed = time.perf_counter() - t0
    report.write_kpis_json(results, out / "kpis.json")
    if args.timeseries != "none":
        for name, r in results.items():
            report.write_timeseries(r, out / f"timeseries-{name}.{args.timeseries}", args.timeseries)
    if not args.no_plots:
        report.write_plots(
            results, out, nameplate_w=cfg.site.pv.nameplate_w,
            limit_pct_per_min=cfg.setpoints.ramp_limit_pct_per_min,
        )  # fmt: skip
    print(report.format_table(results))
    print(
        f"\n{len(profiles.t_utc):,} steps of {profiles.period_s:g} s x {len(strategies)} strategies "
        f"in {elapsed:.2f} s; weather: {forecast.source}; outputs in {out}/"
    )
    return 0


def run_ramps(args: argparse.Namespace) -> int:
    from simulator.ramp_study import run_ramp_study

    args.load = None
    try:
        cfg, profiles = load_inputs(args)
    except (ConfigError, ProfileError, UserError) as exc:
        print(f"vrfb-ems ramps: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    study = run_ramp_study(
        profiles.t_utc,
        profiles.pv_w,
        profiles.period_s,
        cfg.site.pv.nameplate_w,
        cfg.setpoints.ramp_limit_pct_per_min,
        out,
    )
    from simulator.ramp_study import format_study

    print(format_study(study))
    print(f"\noutputs in {out}/")
    return 0
