"""The `vrfb-ems` command: one entry point, one sub-command per job.

Heavy modules (numba, pvlib, pymodbus, matplotlib) are imported inside each handler so that
`vrfb-ems check-config` and `--help` answer at once.

Exit codes: 0 done; 2 bad input (a configuration, a file, a command-line value), with one line on stderr
(`check-config` exits 1 for an invalid file); 1 a run that could not start or failed at run time, or an
internal error (a bug), with one line too. No command ends with a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence

MAX_LINE = 240  # characters of a message quoted from the input or an exception
HOURS_MAX = 24.0 * 366  # hil / demo: at most a year of plant time


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def _short(text: object, limit: int = MAX_LINE) -> str:
    one = " ".join(str(text).split())
    return one if len(one) <= limit else one[: limit - 5] + "[...]"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`vrfb-ems run: argument --max-cycles: ...`), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {_short(message)} (see --help)\n")


def _number(kind: Callable[[str], float], lo: float, hi: float, what: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {_short(repr(text), 40)}") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"expected {what}, got {_short(repr(text), 40)}")
        return value

    return parse


def _positive(what: str, hi: float = 1e12) -> Callable[[str], float]:
    return _number(float, sys.float_info.min, hi, f"a positive number of {what} up to {hi:g}")


_PORT = _number(int, 0, 65535, "a TCP port 0..65535 (0: any free one)")
_REMOTE_PORT = _number(int, 1, 65535, "a TCP port 1..65535")
_COUNT = _number(int, 1, 10**12, "a positive whole number")
_CODE = _number(lambda v: int(v, 0), 0, 255, "an exception code such as 4 or 0x0B")


def _hil_clock(text: str) -> str:
    """stepped, realtime or accelerated:N with N in the plant's range (checked here: one line, exit 2)."""
    from simulator.plant.clock import ClockError, ClockSpec

    try:
        ClockSpec.parse(text)
    except ClockError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _instant(name: str) -> Callable[[str], str]:
    """Check an ISO 8601 instant here (one line, exit 2, for every command); the handler parses it."""

    def check(text: str) -> str:
        from controller.timeutil import parse_instant

        try:
            parse_instant(text, name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{name}: ")) from None
        return text

    return check


def _simulate(args: argparse.Namespace) -> int:
    from simulator.cli import run_simulate

    return run_simulate(args)


def _ramps(args: argparse.Namespace) -> int:
    from simulator.cli import run_ramps

    return run_ramps(args)


def _check_config(args: argparse.Namespace) -> int:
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
    print(
        f"ok: {args.file}: strategy {sp.strategy.value}, period {sp.control_period_s:g} s, "
        f"ramp limit {sp.ramp_limit_pct_per_min:g} %/min of {cfg.site.pv.nameplate_w:g} W"
    )
    return 0


def _forecast(args: argparse.Namespace) -> int:
    from controller.daemon.forecast import run_forecast_cli

    return run_forecast_cli(args.config, args.ipma_base_url, args.date)


def _kpi(args: argparse.Namespace) -> int:
    from controller.daemon.telemetry import run_kpi_cli

    return run_kpi_cli(args.db, args.from_iso, args.to_iso)


def _plant(args: argparse.Namespace) -> int:
    from simulator.plant.cli import run_plant_cli

    return run_plant_cli(
        args.config,
        args.clock,
        args.start,
        meters_port=args.meters_port,
        inverter_port=args.inverter_port,
        control_port=args.control_port,
        truth=args.truth,
        ports_file=args.ports_file,
    )


def _plant_fault(args: argparse.Namespace) -> int:
    from simulator.plant.cli import run_plant_fault_cli

    return run_plant_fault_cli(
        args.device, args.kind, args.port, host=args.host, code=args.code, pattern=args.pattern
    )


def _run(args: argparse.Namespace) -> int:
    # The daemon runs the decision core's source as plain Python (about 8 us a call, with plain records:
    # controller.decision.plain): numba's compiled code pays off over a simulated year, not for one step
    # every 2 s, where it would cost ~60 MB of memory and a first cycle of up to 1.5 s spent compiling.
    # The offline simulator keeps it compiled.
    os.environ.setdefault("NUMBA_DISABLE_JIT", "1")
    from controller.daemon.app import run_daemon_cli

    return run_daemon_cli(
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


def _probe(args: argparse.Namespace) -> int:
    from controller.commissioning.cli import run_probe_cli

    return run_probe_cli(args)


def _commission(args: argparse.Namespace) -> int:
    from controller.commissioning.cli import run_commission_cli

    return run_commission_cli(args)


def _hil(args: argparse.Namespace) -> int:
    from simulator.hil import run_hil_cli

    return run_hil_cli(args)


def _demo(args: argparse.Namespace) -> int:
    from simulator.hil import run_demo_cli

    return run_demo_cli(args)


def _add_profile_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument("--pv", metavar="FILE", help="PV CSV (default: the embedded demo week)")
    p.add_argument("--pv-column", metavar="COL", help="value column of the PV CSV")
    p.add_argument("--pv-kind", choices=["power", "irradiance"], default="power")
    p.add_argument("--pv-nameplate-w", type=_positive("W", 1e9), metavar="W", help="PV array size [W]")
    p.add_argument(
        "--start", type=_instant("--start"), metavar="ISO", help="first instant simulated (ISO 8601)"
    )
    p.add_argument(
        "--end", type=_instant("--end"), metavar="ISO", help="end of the period (ISO 8601, exclusive)"
    )
    p.add_argument(
        "--ramp-definition",
        choices=["paper", "sliding-window", "interval-average"],
        default="paper",
        help="how violating ramps are counted (default: the paper's)",
    )
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vrfb-ems",
        description="Energy management for PV + vanadium redox flow battery: SCM, ramp-rate control, "
        "forecast night charging.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="offline simulation of the strategies; KPI table, kpis.json, plots")
    _add_profile_args(p)
    p.add_argument("--load", metavar="FILE", help="load CSV (default: standard profile)")
    p.add_argument("--load-column", metavar="COL")
    p.add_argument(
        "--annual-load-kwh", type=_positive("kWh", 1e8), metavar="N", help="scale the standard load profile"
    )
    p.add_argument("--weather", metavar="FILE|oracle", help="per-day idWeatherType CSV, or 'oracle'")
    p.add_argument("--strategy", default="scm,scm-rr,scm-rr-wf", help="comma-separated strategies")
    p.add_argument("--timeseries", choices=["parquet", "csv", "none"], default="parquet")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--response",
        choices=["lagged", "ideal"],
        default="lagged",
        help="how the battery answers: lagged (default: measure, then act, through the inverter's lag, "
        "as the daemon lives it) or ideal (the command is delivered within its step, as in the paper)",
    )
    p.add_argument(
        "--ramp-method",
        metavar="limiter,paper",
        help="ramp control of the ramp strategies (default: setpoints.ramp_control.method); two methods "
        "run side by side",
    )
    p.set_defaults(handler=_simulate)

    p = sub.add_parser("ramps", help="ramp-rate study of a PV profile (Table 1, Fig. 4b)")
    _add_profile_args(p)
    p.set_defaults(handler=_ramps)

    p = sub.add_parser("check-config", help="validate a configuration file without running")
    p.add_argument("file", metavar="FILE")
    p.set_defaults(handler=_check_config)

    p = sub.add_parser("forecast", help="query the forecast and decide the night charge now")
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.add_argument("--ipma-base-url", metavar="URL", help="overrides forecast.base_url")
    p.add_argument(
        "--date",
        metavar="YYYY-MM-DD",
        help="the night's local date, the day prepared for (default: the night running now or the next)",
    )
    p.set_defaults(handler=_forecast)

    p = sub.add_parser("kpi", help="the paper's KPIs from the daemon's telemetry")
    p.add_argument("--db", required=True, metavar="FILE")
    p.add_argument("--from", dest="from_iso", type=_instant("--from"), metavar="ISO")
    p.add_argument("--to", dest="to_iso", type=_instant("--to"), metavar="ISO")
    p.set_defaults(handler=_kpi)

    p = sub.add_parser("plant", help="the software plant: Modbus servers standing in for the devices")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--clock", default="realtime", metavar="realtime|accelerated:N|stepped")
    p.add_argument(
        "--start", type=_instant("--start"), metavar="ISO", help="profile instant the plant starts at"
    )
    p.add_argument("--truth", metavar="FILE", help="log the true state each step (CSV or .sqlite)")
    p.add_argument("--meters-port", type=_PORT, metavar="PORT", help="meters' gateway port (0 = any free)")
    p.add_argument("--inverter-port", type=_PORT, metavar="PORT", help="inverter port (0 = any free)")
    p.add_argument("--control-port", type=_PORT, metavar="PORT", help="control HTTP port (0 = any free)")
    p.add_argument("--ports-file", metavar="FILE", help="write the bound ports there as JSON once serving")
    p.set_defaults(handler=_plant)

    p = sub.add_parser("plant-fault", help="inject a fault into a running plant")
    p.add_argument("device", choices=["pv-meter", "grid-meter", "inverter", "all"])
    p.add_argument("kind", choices=["silent", "drop", "exception", "freeze", "garbage", "clear"])
    p.add_argument("--port", type=_REMOTE_PORT, default=5029, help="the plant's control port")
    p.add_argument("--host", default="127.0.0.1", help="the plant's control host")
    p.add_argument("--code", type=_CODE, metavar="N", help="exception code (kind exception)")
    p.add_argument(
        "--pattern", choices=["sentinel", "out-of-range", "mixed"], help="what garbage sends (kind garbage)"
    )
    p.set_defaults(handler=_plant_fault)

    p = sub.add_parser("run", help="the control daemon")
    p.add_argument("--config", metavar="FILE")
    p.add_argument(
        "--clock",
        default="system",
        metavar="system|plant-stepped|accelerated:N",
        help="system (production); plant-stepped: the software plant sets the pace; accelerated:N",
    )
    p.add_argument("--start", type=_instant("--start"), metavar="ISO", help="accelerated clock: the start")
    p.add_argument("--max-cycles", type=_COUNT, metavar="N", help="stop after N cycles")
    p.add_argument(
        "--until", type=_instant("--until"), metavar="ISO", help="stop at the first cycle at or after this"
    )
    p.add_argument(
        "--log-level", choices=["debug", "info", "warning", "error"], help="default: observability.log_level"
    )
    p.add_argument(
        "--shadow",
        action="store_true",
        help="never write to the inverter: the commands it would send are logged and in telemetry",
    )
    p.set_defaults(handler=_run)

    p = sub.add_parser("probe", help="read every register of a device's map once, raw and decoded")
    p.add_argument("device", type=_device, metavar="DEVICE", help="pv-meter, grid-meter or battery-inverter")
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.set_defaults(handler=_probe)

    p = sub.add_parser(
        "commission", help="daemon stopped: a charge and a discharge step; sign, response time, error"
    )
    p.add_argument("inverter", type=_device, metavar="INVERTER", help="battery-inverter")
    p.add_argument("--step", type=_positive("W", 1e6), required=True, metavar="W", help="step size [W]")
    p.add_argument(
        "--hold", type=_number(float, 1.0, 600.0, "1 to 600 s"), default=10.0, metavar="S",
        help="each command held this long [s] (default 10)",
    )  # fmt: skip
    p.add_argument(
        "--t90-max", type=_positive("s", 600.0), default=5.0, metavar="S",
        help="response check: 90 %% of the step within this [s] (default 5)",
    )  # fmt: skip
    p.add_argument(
        "--error-max-pct", type=_positive("%", 100.0), default=10.0, metavar="P",
        help="steady-state check: error within this share of the step [%%] (default 10)",
    )  # fmt: skip
    p.add_argument("--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)")
    p.set_defaults(handler=_commission)

    p = sub.add_parser("hil", help="hardware-in-the-loop run: plant + daemon processes vs the simulation")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--clock", type=_hil_clock, default="stepped", metavar="stepped|realtime|accelerated:N")
    p.add_argument("--strategy", default="scm-rr-wf")
    p.add_argument("--start", type=_instant("--start"), metavar="ISO", default="2018-01-03T10:00:00+00:00")
    p.add_argument("--hours", type=_positive("hours", HOURS_MAX), default=3.0)
    p.add_argument("--out", metavar="DIR", required=True)
    p.set_defaults(handler=_hil)

    p = sub.add_parser("demo", help="plant + daemon on the demo week, as fast as they go, live status, KPIs")
    p.add_argument("--config", metavar="FILE")
    p.add_argument(
        "--clock",
        type=_hil_clock,
        default="stepped",
        metavar="stepped|realtime|accelerated:N",
        help="stepped (default): the plant advances one period per daemon cycle, as fast as both go",
    )
    p.add_argument("--strategy", default="scm-rr-wf")
    p.add_argument("--hours", type=_positive("hours", HOURS_MAX), default=24.0)
    p.add_argument(
        "--start", type=_instant("--start"), metavar="ISO", default="2018-01-02T00:00:00+00:00",
        help="(a cloudy day)",
    )  # fmt: skip
    p.add_argument("--out", metavar="DIR", default="vrfb-ems-demo")
    p.set_defaults(handler=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, its line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        code: int = args.handler(args)
    except CliError as exc:
        print(f"vrfb-ems {args.command}: {_short(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except (Exception, RecursionError) as exc:  # the last net: a bug is one line too, never a traceback
        print(
            f"vrfb-ems {args.command}: internal error: {type(exc).__name__}: {_short(exc, 160)}",
            file=sys.stderr,
        )
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
