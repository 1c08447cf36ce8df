"""The simulator's commands: `simulate`, `sweep`, `ramps`, `report`, `plant`, `plant-fault`, `hil`, `demo`.

`report` reads the daemon's telemetry (`controller.daemon.telemetry`) but draws with the simulation stack's
matplotlib: it lives here, so that the daemon's install stays without it (a daemon-only install answers
``vrfb-ems report`` with the extra to install); the live page draws today's curves without it.

Registered with `vrfb-ems` through the entry-point group ``vrfb_ems.commands`` (pyproject.toml), so the
daemon's command line never imports the simulator. This module imports nothing heavy: the handlers
import the simulation stack (numba, pandas, pvlib, matplotlib) when they run, and where it is not
installed (a daemon-only install) the command line names the extra that brings it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from controller import cliargs
from controller.errors import UserError, as_user_error
from controller.timeutil import ClockKind, parse_instant

HIL_CLOCKS = (ClockKind.STEPPED, ClockKind.REALTIME, ClockKind.ACCELERATED)
PLOT_FORMATS = ("png", "pdf", "svg")


def register(sub: Any) -> None:
    """Add the simulator's commands to the `vrfb-ems` sub-parsers."""
    p = sub.add_parser("simulate", help="offline simulation of the strategies; KPI table, kpis.json, plots")
    _profile_args(p)
    p.add_argument("--load", metavar="FILE", help="load CSV (default: the standard BTN B profile)")
    p.add_argument(
        "--load-column",
        metavar="COL",
        help="value column of the load CSV (default: its only value column, or one named like a load)",
    )
    p.add_argument(
        "--annual-load-kwh",
        type=cliargs.positive("kWh", 1e8),
        metavar="N",
        help="scale the standard load profile to this yearly consumption [kWh] (default: the profile's own)",
    )
    p.add_argument(
        "--weather",
        metavar="FILE|oracle",
        help="per-day IPMA idWeatherType CSV, or oracle: the clear-sky index of each day's own PV (default: "
        "the demo week's file with the demo PV, else oracle)",
    )
    p.add_argument(
        "--strategy",
        default="scm,scm-rr,scm-rr-wf",
        metavar="S[,S...]",
        help="comma-separated strategies among scm, scm-rr, scm-rr-wf and scm-rr-plan (the planner; it needs "
        "a tariff) (default: the paper's three, scm,scm-rr,scm-rr-wf)",
    )
    p.add_argument(
        "--forecast",
        default="ipma-class",
        metavar="F",
        help="the PV and load forecast of scm-rr-plan: ipma-class (default: the PV from the IPMA classes of "
        "--weather, the load from the load simulated so far), persistence, oracle (the true PV and load) "
        "or noisy-oracle:S%% (the truth with a seeded error of S %%)",
    )
    p.add_argument(
        "--timeseries",
        choices=["parquet", "csv", "none"],
        default="parquet",
        help="per-step output: parquet, csv or none (default: parquet)",
    )
    p.add_argument(
        "--timeseries-columns",
        metavar="COL,...",
        help="keep only these time-series columns (t_utc always; default: all)",
    )
    p.add_argument(
        "--timeseries-every",
        type=cliargs.positive("s", 366 * 86400.0),
        metavar="S",
        help="write a resampled view, one row per S seconds (a multiple of the control period): means of "
        "the powers and SOC, the mode held longest, a flag if any step had it (default: every step)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the plots (default: write them)")
    p.add_argument(
        "--plot-format",
        default="png",
        metavar="png,pdf,svg",
        help="file formats of the plots, comma-separated (default: png)",
    )
    p.add_argument(
        "--response",
        choices=["lagged", "ideal", "oracle"],
        default="lagged",
        help="how the battery answers: lagged (default: measure, then act, through the inverter's lag, "
        "as the daemon lives it), ideal (the command is delivered within its step, as in the paper) or "
        "oracle (lagged, but the controller sees the coming sample: the physical floor of a controller)",
    )
    p.add_argument(
        "--ramp-method",
        metavar="limiter,paper",
        help="ramp control of the ramp strategies: limiter, paper, or both comma-separated to run side by "
        "side (default: setpoints.ramp_control.method of the configuration, limiter)",
    )
    p.set_defaults(handler=simulate)

    p = sub.add_parser("sweep", help="simulate a grid of cases (parameters, strategies, files); KPI table")
    p.add_argument("sweep_file", metavar="SWEEP.yaml", help="what varies (base, grid, cases)")
    p.add_argument(
        "--out",
        metavar="DIR",
        required=True,
        type=cliargs.folder,
        help="output folder (a rerun resumes there)",
    )
    p.add_argument(
        "--workers",
        type=cliargs.number(int, 1, 1024, "a number of processes 1..1024"),
        metavar="N",
        help="local processes (default: the CPU count)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on the Dask distributed cluster of this scheduler (tcp://host:port) instead (default: "
        "none, the local processes)",
    )
    p.add_argument(
        "--scheduler-timeout",
        type=cliargs.positive("s", 3600.0),
        metavar="S",
        help="deadline for reaching the --scheduler and hearing it answer [s] (default: 30)",
    )
    p.add_argument("--retry-failed", action="store_true", help="rerun the cases recorded as failed")
    p.add_argument("--no-plots", action="store_true", help="skip the plots of the KPIs")
    p.set_defaults(handler=sweep)

    p = sub.add_parser("ramps", help="ramp-rate study of a PV profile (Table 1, Fig. 4b)")
    _profile_args(p)
    p.set_defaults(handler=ramps)

    p = sub.add_parser(
        "report",
        help="the simulator's plots and KPI table for the daemon's telemetry, and the rows",
        description="Plots (SOC, PV vs delivered vs grid with the ramp events, KPI bars), the KPI table of "
        "vrfb-ems kpi and the paper-style table, kpis.json and the rows, for a window of the daemon's "
        "telemetry. Periods longer than --daily-after days are read a day at a time and drawn as daily "
        "aggregates (daily.csv, daily.png).",
    )
    p.add_argument("--db", required=True, metavar="FILE", help="the daemon's telemetry.sqlite (required)")
    window = p.add_mutually_exclusive_group()
    window.add_argument(
        "--day",
        type=cliargs.local_date,
        metavar="YYYY-MM-DD",
        help="one local day of the site (default: the whole telemetry, or --from/--to)",
    )
    window.add_argument(
        "--from",
        dest="from_iso",
        type=cliargs.instant("--from"),
        metavar="ISO",
        help="window start, ISO 8601 (default: the first row)",
    )
    p.add_argument(
        "--to",
        dest="to_iso",
        type=cliargs.instant("--to"),
        metavar="ISO",
        help="window end, excluded, ISO 8601 (default: after the last row)",
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, type=cliargs.folder, help="output folder (required)"
    )
    p.add_argument("--force", action="store_true", help="replace a report already in --out (default: refuse)")
    p.add_argument(
        "--export",
        choices=["parquet", "csv", "none"],
        default="parquet",
        help="the rows of the window: parquet, csv or none (default: parquet)",
    )
    p.add_argument(
        "--daily-after",
        type=cliargs.positive("days", 3660.0),
        default=7.0,
        metavar="DAYS",
        help="longer periods are read a day at a time and drawn as daily aggregates (default: 7)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (default: write them)")
    p.set_defaults(handler=report)

    p = sub.add_parser("plant", help="the software plant: Modbus servers standing in for the devices")
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument(
        "--clock",
        type=cliargs.clock(ClockKind.REALTIME, ClockKind.ACCELERATED, ClockKind.STEPPED),
        default="realtime",
        metavar="realtime|accelerated:N|stepped",
        help="how plant time advances: realtime; accelerated:N, N times faster; stepped, one control period "
        "per POST /tick (default: realtime)",
    )
    p.add_argument(
        "--start",
        type=cliargs.instant("--start"),
        metavar="ISO",
        help="the profile instant the plant starts at, ISO 8601 (default: the first sample of the demo week)",
    )
    p.add_argument(
        "--truth",
        metavar="FILE",
        help="log the true state each step: CSV, or SQLite by .sqlite (default: none)",
    )
    p.add_argument(
        "--meters-port",
        type=cliargs.PORT,
        metavar="PORT",
        help="meters' gateway port, 0 = any free one (default: plant.meters_port, 5020)",
    )
    p.add_argument(
        "--inverter-port",
        type=cliargs.PORT,
        metavar="PORT",
        help="inverter port, 0 = any free one (default: plant.inverter_port, 5021)",
    )
    p.add_argument(
        "--control-port",
        type=cliargs.PORT,
        metavar="PORT",
        help="control HTTP port, 0 = any free one (default: plant.control_port, 5029)",
    )
    p.add_argument(
        "--ports-file",
        metavar="FILE",
        help="write the bound ports there as JSON once serving (default: none)",
    )
    p.add_argument(
        "--fault-at",
        action="append",
        metavar="H:DEVICE:KIND",
        help="switch a fault on by itself at H hours of plant time, e.g. 0.5:inverter-2:silent (repeatable; "
        "default: none)",
    )
    p.set_defaults(handler=plant)

    p = sub.add_parser("plant-fault", help="inject a fault into a running plant")
    p.add_argument(
        "device",
        metavar="DEVICE",
        help="pv-meter, grid-meter, inverter, a unit's name on a site with several (inverter-2), or all",
    )
    p.add_argument(
        "kind",
        choices=["silent", "drop", "exception", "freeze", "garbage", "clear"],
        help="silent: no answer; drop: close the connection; exception: a Modbus exception (--code); freeze: "
        "the values stop; garbage: wrong values (--pattern); clear: back to normal",
    )
    p.add_argument(
        "--port", type=cliargs.REMOTE_PORT, default=5029, help="the plant's control port (default: 5029)"
    )
    p.add_argument("--host", default="127.0.0.1", help="the plant's control host (default: 127.0.0.1)")
    p.add_argument(
        "--code",
        type=cliargs.CODE,
        metavar="N",
        help="kind exception: the Modbus exception code, e.g. 4 or 0x0B (default: 0x0B for a meter behind "
        "the gateway, 0x04 for the inverter)",
    )
    p.add_argument(
        "--pattern",
        choices=["sentinel", "out-of-range", "mixed"],
        help="kind garbage: sentinel (0x8000 / 0xFFFF), out-of-range or mixed (default: mixed)",
    )
    p.set_defaults(handler=plant_fault)

    p = sub.add_parser("hil", help="hardware-in-the-loop run: plant + daemon processes vs the simulation")
    _hil_args(p, hours=3.0, start="2018-01-03T10:00:00+00:00", start_says="")
    p.add_argument(
        "--out", metavar="DIR", required=True, type=cliargs.folder, help="the run folder (required)"
    )
    p.add_argument(
        "--fault-at", action="append", metavar="H:DEVICE:KIND",
        help="a plant fault at H hours into the run, e.g. 0.5:inverter-2:silent (repeatable; default: none)",
    )  # fmt: skip
    p.set_defaults(handler=hil)

    p = sub.add_parser("demo", help="plant + daemon on the demo week, as fast as they go, live status, KPIs")
    _hil_args(p, hours=24.0, start="2018-01-02T00:00:00+00:00", start_says=", a cloudy day")
    p.add_argument(
        "--out",
        metavar="DIR",
        default="vrfb-ems-demo",
        type=cliargs.folder,
        help="the run folder (default: vrfb-ems-demo)",
    )
    p.add_argument(
        "--page-port",
        type=cliargs.PORT,
        default=0,
        metavar="PORT",
        help="serve the daemon's live page (and /metrics) on 127.0.0.1:PORT while it runs; 0: a free port "
        "(default: 0)",
    )
    p.set_defaults(handler=demo)


def _hil_args(p: argparse.ArgumentParser, *, hours: float, start: str, start_says: str) -> None:
    """The options `hil` and `demo` share: the site, the clock, the strategy, the window replayed."""
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument(
        "--clock",
        type=cliargs.clock(*HIL_CLOCKS),
        default="stepped",
        metavar="stepped|realtime|accelerated:N",
        help="stepped: the plant advances one period per daemon cycle, as fast as both go; realtime; "
        "accelerated:N (default: stepped)",
    )
    p.add_argument(
        "--strategy",
        default="scm-rr-wf",
        metavar="S",
        help="scm, scm-rr, scm-rr-wf or scm-rr-plan (it needs a tariff) (default: scm-rr-wf)",
    )
    p.add_argument(
        "--start",
        type=cliargs.instant("--start"),
        metavar="ISO",
        default=start,
        help=f"first instant of the demo week replayed (default: {start}{start_says})",
    )
    p.add_argument(
        "--hours",
        type=cliargs.positive("hours", cliargs.HOURS_MAX),
        default=hours,
        metavar="H",
        help=f"plant hours to run (default: {hours:g})",
    )


def _profile_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument("--pv", metavar="FILE", help="PV CSV (default: the embedded demo week)")
    p.add_argument(
        "--pv-column",
        metavar="COL",
        help="value column of the PV CSV (default: its only value column, or one named like PV power)",
    )
    p.add_argument(
        "--pv-kind",
        choices=["power", "irradiance"],
        default="power",
        help="what the PV column holds (default: power)",
    )
    p.add_argument(
        "--pv-nameplate-w",
        type=cliargs.positive("W", 1e9),
        metavar="W",
        help="PV array size [W] (default: site.pv.nameplate_w of the configuration, 6740)",
    )
    p.add_argument(
        "--start",
        type=cliargs.instant("--start"),
        metavar="ISO",
        help="first instant simulated, ISO 8601 (default: the profile's first)",
    )
    p.add_argument(
        "--end",
        type=cliargs.instant("--end"),
        metavar="ISO",
        help="end of the period, exclusive, ISO 8601 (default: the profile's end)",
    )
    p.add_argument(
        "--ramp-definition",
        choices=["sliding-window", "paper", "interval-average"],
        default="sliding-window",
        help="how the outcome's ramps (CRR, ...) are counted: sliding-window (any 60 s, a utility's view; "
        "the default), paper (Eq. 1 per sample), interval-average (60 s averages); kpis.json has all",
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, type=cliargs.folder, help="output folder (required)"
    )


def _needs_files(args: argparse.Namespace) -> None:
    """Options about an input file given without the file (they would be ignored without a word)."""
    if args.pv is None and (args.pv_kind != "power" or args.pv_column is not None):
        option = "--pv-kind irradiance" if args.pv_kind != "power" else "--pv-column"
        raise UserError(f"{option} needs --pv FILE (the embedded demo week is PV power)")
    if getattr(args, "load", None) is None and getattr(args, "load_column", None) is not None:
        raise UserError("--load-column needs --load FILE")


def _inputs(args: argparse.Namespace, *, with_load: bool) -> Any:
    from config import ConfigError
    from simulator.profiles import ProfileError
    from simulator.runs import load_inputs

    _needs_files(args)
    with as_user_error(ConfigError, ProfileError):
        return load_inputs(
            args.config,
            pv=args.pv,
            pv_column=args.pv_column,
            pv_kind=args.pv_kind,
            pv_nameplate_w=args.pv_nameplate_w,
            load=args.load if with_load else None,
            load_column=args.load_column if with_load else None,
            annual_load_kwh=args.annual_load_kwh if with_load else None,
            start=args.start,
            end=args.end,
        )


def _csv_list(text: str, known: tuple[str, ...], option: str) -> list[str]:
    out = [x.strip() for x in text.split(",") if x.strip()]
    for x in out:
        if x not in known:
            raise UserError(f"{option}: unknown value {x!r} (known: {', '.join(known)})")
    if not out:
        raise UserError(f"{option}: give at least one of {', '.join(known)}")
    return out


def _outputs(args: argparse.Namespace, period_s: float) -> Any:
    """The outputs the options ask for, checked before anything runs."""
    from simulator.report.timeseries import TIMESERIES_COLUMNS
    from simulator.stream import Outputs, every_steps

    columns: tuple[str, ...] = TIMESERIES_COLUMNS
    if args.timeseries_columns is not None:
        columns = ("t_utc", *_csv_list(args.timeseries_columns, TIMESERIES_COLUMNS, "--timeseries-columns"))
    with as_user_error(ValueError):
        every_steps(args.timeseries_every, period_s)
    return Outputs(
        timeseries=args.timeseries,
        columns=columns,
        every_s=args.timeseries_every,
        plots=not args.no_plots,
        plot_formats=_csv_list(args.plot_format, PLOT_FORMATS, "--plot-format"),
    )


def simulate(args: argparse.Namespace) -> int:
    from config import ConfigError
    from config.schema import Strategy
    from controller.planner import PlanError
    from controller.pvforecast import ForecastSpecError, parse_spec
    from simulator import report
    from simulator.engine import Response
    from simulator.profiles import ProfileError, demo_weather_path
    from simulator.progress import Progress
    from simulator.runs import cases, file_forecast, open_inputs, parse_methods, parse_strategies
    from simulator.stream import simulate_streaming

    strategies = parse_strategies(args.strategy)
    try:
        plan_forecast = parse_spec(args.forecast)
    except ForecastSpecError as exc:
        raise UserError(f"--forecast: {exc}") from None
    if plan_forecast.provider == "open-meteo":
        raise UserError("--forecast open-meteo is the daemon's live API: offline, give ipma-class, "
                        "persistence, oracle or noisy-oracle:S%")  # fmt: skip
    _needs_files(args)
    progress = Progress()
    with as_user_error(ConfigError, ProfileError):
        cfg, source = open_inputs(
            args.config, pv=args.pv, pv_column=args.pv_column, pv_kind=args.pv_kind,
            pv_nameplate_w=args.pv_nameplate_w, load=args.load, load_column=args.load_column,
            annual_load_kwh=args.annual_load_kwh, start=args.start, end=args.end, progress=progress,
        )  # fmt: skip
    with source:
        methods = parse_methods(args.ramp_method, cfg)
        outputs = _outputs(args, source.period_s)
        weather = args.weather
        if weather is None and args.pv is None:
            weather = str(demo_weather_path())
        with as_user_error(ConfigError, ProfileError, ValueError):
            response = Response.for_site(cfg, args.response)
            forecast = None if weather in (None, "oracle") else file_forecast(weather, cfg)
        out = Path(args.out)
        with as_user_error(OSError):
            out.mkdir(parents=True, exist_ok=True)
        runs = cases(strategies, methods, cfg)
        if Strategy.SCM_RR_PLAN in strategies and cfg.tariff is None:
            raise UserError("--strategy scm-rr-plan plans against prices: the configuration needs a tariff "
                            "section (e.g. --config config/examples/tariff-pt-bi-daily.yaml)")  # fmt: skip
        with as_user_error(ProfileError, PlanError), as_user_error(OSError, exit_code=1):  # OSError: writing
            streamed = simulate_streaming(
                source, runs, forecast, out, config=cfg, response=response, definition=args.ramp_definition,
                outputs=outputs, progress=progress, plan_forecast=plan_forecast,
            )  # fmt: skip
            report.write_kpis_json(streamed.runs, out / "kpis.json")
    print(report.format_table(streamed.runs))
    from simulator.report.cost import format_cost_table

    if (cost := format_cost_table(streamed.runs)) is not None:
        print("\n" + cost)
    weather_source = next(iter(streamed.runs.values())).meta.get("weather_source")
    print(
        f"\n{streamed.steps:,} steps of {streamed.period_s:g} s x {len(runs)} runs "
        f"in {streamed.simulate_s:.2f} s (engine {streamed.engine_s:.2f} s); weather: {weather_source}; "
        f"outputs in {out}/"
    )
    return 0


def sweep(args: argparse.Namespace) -> int:
    import os
    import sys

    from simulator.sweep import (
        SCHEDULER_TIMEOUT_S,
        check_shared_inputs,
        load_sweep,
        run_dask,
        run_local,
        run_sweep,
    )

    if args.scheduler is not None and args.workers is not None:
        raise UserError("--workers and --scheduler: give one (the cluster has its own workers)")
    plan = load_sweep(args.sweep_file)
    check_shared_inputs(plan)
    if args.scheduler_timeout is not None and args.scheduler is None:
        raise UserError("--scheduler-timeout goes with --scheduler")
    if args.scheduler:
        runner = run_dask(args.scheduler, args.scheduler_timeout or SCHEDULER_TIMEOUT_S)
    else:
        runner = run_local(args.workers or os.cpu_count() or 1)
    out = Path(args.out)
    with as_user_error(OSError):
        out.mkdir(parents=True, exist_ok=True)
        done = run_sweep(plan, out, runner, retry_failed=args.retry_failed, plots=not args.no_plots)
    where = (
        f"Dask scheduler {args.scheduler}"
        if args.scheduler
        else f"{args.workers or os.cpu_count()} processes"
    )
    print(
        f"{done.total} cases: {done.skipped} already done, {done.ran} run on {where} in {done.wall_s:.1f} s, "
        f"{done.failed} failed; results in {out}/results.parquet and results.csv"
    )
    if done.not_ok:  # recorded, the others ran: the exit code still says the sweep is not all there
        print(
            f"vrfb-ems sweep: {done.not_ok} of {done.total} cases failed (their error is in the error column "
            f"of {out}/results.csv; --retry-failed reruns them)",
            file=sys.stderr,
        )
        return 1
    return 0


def ramps(args: argparse.Namespace) -> int:
    from simulator.ramp_study import format_study, run_ramp_study

    cfg, profiles = _inputs(args, with_load=False)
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
    print(format_study(study))
    print(f"\noutputs in {out}/")
    return 0


def report(args: argparse.Namespace) -> int:
    from controller.daemon.telemetry import TelemetryError
    from simulator.report.telemetry import ReportError, check_out, resolve_window, write_telemetry_report

    if args.day is not None and args.to_iso is not None:
        raise UserError("--day and --to do not go together: give --day, or --from and --to")
    start = None if not args.from_iso else parse_instant(args.from_iso, "--from").timestamp()
    end = None if not args.to_iso else parse_instant(args.to_iso, "--to").timestamp()
    with as_user_error(TelemetryError, ReportError):
        check_out(args.out, force=args.force)  # before the telemetry is read
        window = resolve_window(args.db, args.day, start, end)
        files = write_telemetry_report(
            args.db,
            window,
            args.out,
            export=args.export,
            plots=not args.no_plots,
            full_resolution_days=args.daily_after,
            force=args.force,
        )
    shown = ", ".join(sorted(path.name for path in files.values()))
    how = "daily aggregates" if window.days > args.daily_after else "every row"
    print(f"report of {args.db} ({how}, {window.days:.2f} days) in {args.out}/: {shown}")
    print(Path(files["kpi_table"]).read_text(encoding="utf-8").rstrip())
    return 0


def plant(args: argparse.Namespace) -> int:
    from simulator.plant.cli import serve_plant

    return serve_plant(
        args.config,
        args.clock,
        args.start,
        meters_port=args.meters_port,
        inverter_port=args.inverter_port,
        control_port=args.control_port,
        truth=args.truth,
        ports_file=args.ports_file,
        faults_at=args.fault_at,
    )


def plant_fault(args: argparse.Namespace) -> int:
    from simulator.plant.cli import switch_fault

    return switch_fault(
        args.device, args.kind, args.port, host=args.host, code=args.code, pattern=args.pattern
    )


def _hil_spec(args: argparse.Namespace, *, live: bool) -> Any:
    from config import Strategy
    from simulator.hil import HilSpec

    try:
        strategy = Strategy(args.strategy)
    except ValueError:
        known = ", ".join(s.value for s in Strategy)
        raise UserError(f"--strategy: unknown strategy {args.strategy!r} (known: {known})") from None
    page_port = None
    if live:
        from simulator.hil import free_port

        page_port = args.page_port or free_port()
    return HilSpec(
        config_path=args.config,
        clock=args.clock,
        strategy=strategy,
        start=parse_instant(args.start, "--start"),
        hours=args.hours,
        out=Path(args.out),
        live_status=live,
        faults_at=tuple(getattr(args, "fault_at", None) or ()),
        page_port=page_port,
    )


def hil(args: argparse.Namespace) -> int:
    from config import ConfigError
    from simulator.hil import HilError, format_result, run_hil

    spec = _hil_spec(args, live=False)
    with as_user_error(HilError, ConfigError):
        result = run_hil(spec)
    if "stopped_early" not in result:
        print(format_result(result))
        print(f"outputs in {spec.out}/: telemetry.sqlite, kpis.json, kpis-sim.json, hil_vs_sim.json")
    return _verdict("hil", result)


def _verdict(command: str, result: dict[str, Any]) -> int:
    """The run's verdict as its last line: PASS (exit 0), or FAIL and why, on stderr (exit 1)."""
    import sys

    from simulator.hil import format_verdict

    line = format_verdict(result["verdict"])
    if result["verdict"]["pass"]:
        print(line, flush=True)
        return 0
    print(f"vrfb-ems {command}: {line}", file=sys.stderr, flush=True)
    return 1


def demo(args: argparse.Namespace) -> int:
    """The README's first command: plant + daemon on the demo week, live status, KPIs at the end."""
    from config import ConfigError
    from controller.telemetry_kpis import format_kpis
    from simulator.hil import HilError, format_result, run_hil

    spec = _hil_spec(args, live=True)
    print(
        f"vrfb-ems demo: software plant + daemon ({spec.strategy.value}) over Modbus TCP on loopback, "
        f"{spec.hours:g} h of the demo week from {spec.start.isoformat()}, {spec.clock} clock",
        flush=True,
    )
    with as_user_error(HilError, ConfigError):
        result = run_hil(spec)
    if "stopped_early" not in result:
        kpis = json.loads((spec.out / "kpis.json").read_text(encoding="utf-8"))[spec.strategy.value]
        print(format_kpis(kpis, str(spec.out / "telemetry.sqlite")))
        print()
        print(format_result(result))
        print(f"outputs in {spec.out}/")
    return _verdict("demo", result)
