"""The daemon's commands: `run`, `check-config`, `forecast`, `kpi`, `status` (argument parsing and
printing).

They import no part of the simulator: a daemon-only install runs them. Each handler takes the parsed
arguments and returns the exit code; a problem with what the user gave is a `UserError` (one line).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from typing import Any

from controller import cliargs
from controller.errors import UserError, as_user_error
from controller.timeutil import ClockKind


def register(sub: Any) -> None:
    """Add the daemon's commands to the `vrfb-ems` sub-parsers."""
    p = sub.add_parser("run", help="the control daemon")
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument(
        "--clock",
        type=cliargs.clock(ClockKind.REALTIME, ClockKind.ACCELERATED, ClockKind.STEPPED),
        default="realtime",
        metavar="realtime|stepped|accelerated:N",
        help="realtime: the system clock (production; 'system' is taken too); stepped: the software plant "
        "sets the pace (POST /tick); accelerated:N: N times real time from --start (default: realtime)",
    )
    p.add_argument(
        "--start",
        type=cliargs.instant("--start"),
        metavar="ISO",
        help="accelerated clock: the instant it starts at, ISO 8601 (default: now)",
    )
    p.add_argument(
        "--max-cycles",
        type=cliargs.COUNT,
        metavar="N",
        help="stop after N cycles (default: run until stopped)",
    )
    p.add_argument(
        "--until",
        type=cliargs.instant("--until"),
        metavar="ISO",
        help="stop at the first cycle at or after this instant, ISO 8601 (default: run until stopped)",
    )
    p.add_argument(
        "--log-level",
        choices=["debug", "info", "warning", "error"],
        help="log level (default: observability.log_level of the configuration, info)",
    )
    p.add_argument(
        "--shadow",
        action="store_true",
        help="never write to the inverter: the commands it would send are logged and in telemetry",
    )
    p.set_defaults(handler=run)

    p = sub.add_parser(
        "doctor",
        help="the versions of vrfb-ems and its key dependencies; exit 1 when an installed version differs "
        "from the lock this environment was made from",
    )
    p.set_defaults(handler=doctor)

    p = sub.add_parser("check-config", help="validate a configuration file without running")
    p.add_argument("file", metavar="FILE", help="the site configuration YAML to check")
    p.set_defaults(handler=check_config)

    p = sub.add_parser("probe", help="read every register of a device's map once, raw and decoded")
    p.add_argument(
        "device",
        type=_device,
        metavar="DEVICE",
        help="pv-meter, grid-meter, battery-inverter, or a unit by its name (inverter-2)",
    )
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.set_defaults(handler=probe)

    p = sub.add_parser(
        "commission", help="daemon stopped: a charge and a discharge step; sign, response time, error"
    )
    p.add_argument(
        "inverter",
        type=_device,
        metavar="INVERTER",
        help="battery-inverter, or an inverter unit by its name (inverter-2)",
    )
    p.add_argument(
        "--step", type=cliargs.positive("W", 1e6), required=True, metavar="W", help="step size [W]"
    )
    p.add_argument(
        "--hold", type=cliargs.number(float, 1.0, 600.0, "1 to 600 s"), default=10.0, metavar="S",
        help="each command held this long [s] (default 10)",
    )  # fmt: skip
    p.add_argument(
        "--t90-max", type=cliargs.positive("s", 600.0), default=5.0, metavar="S",
        help="response check: 90 %% of the step within this [s] (default 5)",
    )  # fmt: skip
    p.add_argument(
        "--error-max-pct", type=cliargs.positive("%", 100.0), default=10.0, metavar="P",
        help="steady-state check: error within this share of the step [%%] (default 10)",
    )  # fmt: skip
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.set_defaults(handler=commission)

    p = sub.add_parser("forecast", help="query the forecast and decide the night charge now (writes nothing)")
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument(
        "--ipma-base-url",
        metavar="URL",
        help="IPMA open-data base URL (default: forecast.base_url of the configuration)",
    )
    p.add_argument(
        "--date",
        type=cliargs.local_date,
        metavar="YYYY-MM-DD",
        help="the night's local date, the day prepared for (default: the night running now or the next)",
    )
    p.add_argument(
        "--pv",
        choices=("open-meteo", "ipma-class"),
        metavar="open-meteo|ipma-class",
        help="also the expected PV of the day, as pv in the JSON line: open-meteo (with ipma-class behind "
        "it, as the daemon would) or ipma-class alone; the night charge does not use it (default: none)",
    )
    p.set_defaults(handler=forecast)

    p = sub.add_parser("kpi", help="the paper's KPIs from the daemon's telemetry")
    p.add_argument("--db", required=True, metavar="FILE", help="the daemon's telemetry.sqlite")
    p.add_argument(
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
    p.set_defaults(handler=kpi)

    p = sub.add_parser(
        "status",
        help="the state in force from the running daemon (its HTTP endpoint)",
        description="Ask the running daemon for the state in force: health, mode, SOC, the last cycle, the "
        "night-charge decision in force, the devices, uptime.",
        epilog="Exit codes: 0 healthy; 1 the daemon answers but is not healthy (starting, stale, degraded); "
        "3 no usable answer within --timeout (not running, endpoint off, refused); 2 bad input.",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="site configuration YAML: where the endpoint is (observability.metrics_host/metrics_port) and "
        "its token (default: embedded defaults, http://127.0.0.1:9108)",
    )
    p.add_argument(
        "--url", metavar="URL", help="the endpoint, e.g. http://127.0.0.1:9108 (default: found from --config)"
    )
    p.add_argument(
        "--timeout",
        type=cliargs.positive("seconds", 600.0),
        default=5.0,
        metavar="S",
        help="deadline for the whole request [s] (default: 5)",
    )
    p.add_argument("--json", action="store_true", help="print the daemon's JSON instead of the summary")
    p.add_argument(
        "--show-config",
        action="store_true",
        help="also print the configuration in force (JSON, secrets masked)",
    )
    p.set_defaults(handler=status)


def run(args: argparse.Namespace) -> int:
    # The daemon runs the decision core's source as plain Python (about 8 us a call, with plain records:
    # controller.decision.plain): numba's compiled code pays off over a simulated year, not for one step
    # every 2 s, where it would cost ~60 MB of memory and a first cycle of up to 1.5 s spent compiling.
    os.environ.setdefault("NUMBA_DISABLE_JIT", "1")
    from controller.daemon.app import run_daemon

    return run_daemon(
        args.config,
        args.clock,
        start=args.start,
        max_cycles=args.max_cycles,
        until=args.until,
        log_level=args.log_level,
        shadow=args.shadow,
    )


def _device(text: str) -> str:
    from controller.commissioning.cli import device_arg

    return device_arg(text)


def probe(args: argparse.Namespace) -> int:
    from controller.commissioning.cli import run_probe

    return run_probe(args.device, args.config)


def commission(args: argparse.Namespace) -> int:
    from controller.commissioning.cli import run_commission

    return run_commission(args.inverter, args.config, args.step, args.hold, args.t90_max, args.error_max_pct)


def check_config(args: argparse.Namespace) -> int:
    from config import ConfigError, load_config
    from controller.daemon.app import check_devices

    try:
        cfg = load_config(args.file)
        check_devices(cfg, args.file)
    except ConfigError as exc:
        for line in exc.lines():  # every error of the file, one line each
            print(f"invalid: {line}", file=sys.stderr)
        return 1
    sp = cfg.setpoints
    rc = sp.ramp_control
    print(
        f"ok: {args.file}: strategy {sp.strategy.value}, period {sp.control_period_s:g} s, "
        f"ramp limit {sp.ramp_limit_pct_per_min:g} %/min of {cfg.site.pv.nameplate_w:g} W, "
        f"ramp control {rc.method}" + (f" (SOC reserve {rc.soc_reserve:g})" if rc.method == "limiter" else "")
    )
    return 0


def forecast(args: argparse.Namespace) -> int:
    """Print the decision as one JSON line; only a bad configuration is an error (exit 2)."""
    from config import ConfigError, load_config
    from config.schema import Forecast
    from controller.daemon.forecast import decide_now

    with as_user_error(ConfigError):
        config = load_config(args.config)
    if args.ipma_base_url is not None:
        try:
            overridden = Forecast.model_validate(
                {**config.forecast.model_dump(), "base_url": args.ipma_base_url}
            )
        except ValueError as exc:
            raise UserError(f"--ipma-base-url: {_first_error(exc)}") from exc
        config = config.model_copy(update={"forecast": overridden})
    decision = asyncio.run(decide_now(config, args.date))
    line = decision.summary()
    if args.pv is not None:
        from controller.daemon.forecast.pv import day_pv_summary

        known = decision.basis in ("forecast", "last-good")  # a fallback policy is not a weather class
        cloudy = decision.cloudy if known else None
        line["pv"] = asyncio.run(day_pv_summary(config, decision.forecast_date, args.pv, cloudy))
    print(json.dumps(line, ensure_ascii=False), flush=True)
    return 0


def kpi(args: argparse.Namespace) -> int:
    """The KPIs as one JSON line on stdout, the table on stderr."""
    from controller.daemon.telemetry import TelemetryError, check_telemetry, read_cycles
    from controller.telemetry_kpis import KPI_COLUMNS, format_kpis, no_usable_rows, telemetry_kpis
    from controller.timeutil import parse_instant

    start = None if not args.from_iso else parse_instant(args.from_iso, "--from").timestamp()
    end = None if not args.to_iso else parse_instant(args.to_iso, "--to").timestamp()
    if start is not None and end is not None and not start < end:
        raise UserError(f"--from ({args.from_iso}) must be before --to ({args.to_iso})")
    with as_user_error(TelemetryError):
        meta = check_telemetry(args.db).meta
        data = read_cycles(args.db, start, end, columns=KPI_COLUMNS)
    if data["t_utc"].size == 0:
        window = (
            f" between {args.from_iso or 'the start'} and {args.to_iso or 'the end'}" if start or end else ""
        )
        raise UserError(f"{args.db}: no cycles{window}")
    with as_user_error(ValueError):
        result = telemetry_kpis(data, meta)
    empty = no_usable_rows(result, str(args.db))
    if empty is not None:
        raise UserError(empty)
    result["meta"]["db"] = str(args.db)
    print(format_kpis(result, str(args.db)), file=sys.stderr)
    print(json.dumps(result, allow_nan=False, ensure_ascii=False, separators=(",", ":")))
    return 0


STATUS_UNREACHABLE = 3


def status(args: argparse.Namespace) -> int:
    """The state in force from the running daemon; exit 0 healthy, 1 unhealthy, 3 unreachable."""
    from config import ConfigError, load_config
    from controller.daemon.page.client import Unreachable, fetch, format_status

    with as_user_error(ConfigError):
        config = load_config(args.config)
    obs = config.observability
    token = None if obs.token is None else obs.token.get_secret_value()
    url = args.url
    if url is None:
        if obs.metrics_port == 0:
            raise UserError("the daemon's HTTP endpoint is off (observability.metrics_port: 0)", exit_code=2)
        host = obs.metrics_host.strip("[]")
        if host in ("", "0.0.0.0", "::"):  # bound to every interface: ask through loopback
            host = "::1" if host == "::" else "127.0.0.1"
        url = f"http://[{host}]:{obs.metrics_port}" if ":" in host else f"http://{host}:{obs.metrics_port}"
    url = url.rstrip("/")
    try:
        state = fetch(url, "/api/status", token=token, timeout_s=args.timeout)
        shown = fetch(url, "/api/config", token=token, timeout_s=args.timeout) if args.show_config else None
    except Unreachable as exc:
        print(f"vrfb-ems status: unreachable: {exc}", file=sys.stderr)
        return STATUS_UNREACHABLE
    if args.json:
        print(json.dumps(state.doc, ensure_ascii=False))
    else:
        print(format_status(url, state))
    if shown is not None:
        print(json.dumps(shown.doc, indent=2, ensure_ascii=False))
    other = _another_daemon(state.doc, args.config, asked_url=args.url is not None)
    if other is not None:
        print(f"vrfb-ems status: {other}", file=sys.stderr)
        return 1
    return 0 if state.healthy else 1


def _another_daemon(doc: dict[str, Any], config_path: str | None, *, asked_url: bool) -> str | None:
    """Why the daemon that answered is not the one `--config` names (None when it is, or cannot be
    told): its endpoint came from that file, but another instance holds the port."""
    if asked_url or "pid" not in doc:
        return None
    from pathlib import Path

    runs = doc.get("config_path")
    given = None if config_path is None else str(Path(config_path).resolve())
    if runs == given:
        return None
    return (
        f"the daemon that answered (PID {doc.get('pid')}) runs {runs or 'the embedded defaults'}, "
        f"not {given or 'the embedded defaults'}: another instance holds this endpoint"
    )


def _first_error(exc: ValueError) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        first = errors()[0]
        return str(first.get("msg", exc))
    return str(exc)


def doctor(args: argparse.Namespace) -> int:
    from controller.versions import print_versions

    return 0 if print_versions() is None else 1
