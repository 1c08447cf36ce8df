"""`run_hil`: a HIL run from start to end. The run folder and its configuration, the IPMA stand-in,
the plant and daemon processes (`simulator.hil.processes`), then the simulation of the same window and
the comparison (`simulator.hil.compare`), written as kpis.json, kpis-sim.json and hil_vs_sim.json."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from config import Config, Strategy, load_config
from simulator.hil.compare import (
    HIL_RAMP_DEFINITIONS,
    OUTCOME_DEFINITION,
    RunRecord,
    Simulated,
    fault_started_counts,
    hil_vs_sim,
    resting_levels,
    simulated_site,
    unit_limits_report,
    verdict,
)
from simulator.hil.processes import (
    HilError,
    cli_command,
    get_json,
    plant_process,
    run_process,
    wait_for_plant,
)
from simulator.hil.watch import Progress, RunWatch
from simulator.ipma_standin import IpmaServer
from simulator.plant.faults import FaultError, FaultKind, ScheduledFault, parse_device
from simulator.plant.plant import PlantPorts

DEFAULT_START = "2018-01-03T10:00:00+00:00"


@dataclass(frozen=True)
class HilSpec:
    config_path: str | None
    clock: str  # stepped | realtime | accelerated:N
    strategy: Strategy
    start: dt.datetime
    hours: float
    out: Path
    live_status: bool = False
    faults_at: tuple[str, ...] = ()  # plant faults H:DEVICE:KIND, H hours into the run
    page_port: int | None = None  # the daemon's endpoint (the live page, /metrics); None: off


def run_config(base: Config, spec: HilSpec, ipma_url: str, ports: PlantPorts | None = None) -> dict[str, Any]:
    """The site's configuration with the run folder, the loopback IPMA and, once the plant serves, its
    loopback ports for the daemon's devices (`plant_process` starts the plant on ports it picks)."""
    doc = base.model_dump(mode="json")
    doc["plant"]["gateway_host"] = "127.0.0.1"
    devs = base.devices
    if ports is not None:
        doc["plant"].update(meters_port=ports.meters, inverter_port=ports.inverter,
                            control_port=ports.control or 0)  # fmt: skip
        fallback = {"pv_meter": ports.meters, "grid_meter": ports.meters, "battery_inverter": ports.inverter}
        for role, units in _roles(devs):
            for i, unit in enumerate(units):
                port = ports.devices.get(str(unit.name), fallback[role])  # where the plant serves it
                _unit_doc(doc, devs.unit_field(role, i)).update(host="127.0.0.1", port=port, transport="tcp")
    if base.plant.inverter_map == "sunspec":
        for i, _ in enumerate(devs.inverters()):
            _unit_doc(doc, devs.unit_field("battery_inverter", i))["map"] = "sunspec"
    doc["observability"]["metrics_port"] = spec.page_port or 0
    doc["daemon"]["data_dir"] = str((spec.out / "daemon-data").resolve())
    doc["telemetry"]["database"] = str((spec.out / "telemetry.sqlite").resolve())
    doc["forecast"]["base_url"] = ipma_url
    doc["setpoints"]["strategy"] = spec.strategy.value
    return doc


def _roles(devs: Any) -> list[tuple[str, tuple[Any, ...]]]:
    return [("pv_meter", devs.meters("pv_meter")), ("grid_meter", devs.meters("grid_meter")),
            ("battery_inverter", devs.inverters())]  # fmt: skip


def _unit_doc(doc: dict[str, Any], field: str) -> dict[str, Any]:
    """The mapping of a unit in a dumped configuration, by its path under `devices`."""
    name, _, index = field.partition(".")
    node = doc["devices"][name]
    unit: dict[str, Any] = node[int(index)] if index else node
    return unit


def check_faults_at(config: Config, faults_at: tuple[str, ...]) -> list[ScheduledFault]:
    """The run's scheduled faults, each on a device the site has; HilError naming the bad one."""
    names = [str(u.name) for _, units in _roles(config.devices) for u in units]
    out = []
    for text in faults_at:
        try:
            fault = ScheduledFault.parse(text)
            parse_device(fault.device, names)
        except FaultError as exc:
            raise HilError(f"--fault-at: {exc}") from None
        out.append(fault)
    return out


def _status_line(state: dict[str, Any], tz: dt.tzinfo, progress: Progress, done: float, wall_s: float) -> str:
    """The plant's state, the daemon's mode and faults (its telemetry), the share of the run done and an
    estimate of the wall time left."""
    t = dt.datetime.fromtimestamp(float(state.get("t_utc", 0.0)), tz=dt.UTC).astimezone(tz)

    def w(key: str) -> str:
        v = state.get(key)
        return "   n/a" if v is None else f"{float(v):6.0f}"

    soc = state.get("soc")
    soc_text = "n/a" if soc is None else f"{100.0 * float(soc):5.1f} %"
    left = "" if done <= 0.01 else f", {_duration(wall_s * (1.0 - done) / done)} left"
    return (
        f"{t:%Y-%m-%d %H:%M} local  SOC {soc_text}  PV {w('pv_w')} W  load {w('load_w')} W  "
        f"battery {w('battery_w')} W  grid {w('grid_w')} W  mode {progress.mode or 'n/a'}  "
        f"faults {progress.faults or 'none'}  {100.0 * done:3.0f} %{left}"
    )


def _duration(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min" if s < 5400 else f"{s / 3600:.1f} h"


def _clock_args(clock: str, start_iso: str) -> tuple[list[str], list[str]]:
    """(plant args, daemon args) for a HIL clock."""
    if clock == "stepped":
        return ["--clock", "stepped"], ["--clock", "stepped"]
    if clock == "realtime":
        return ["--clock", "realtime"], ["--clock", "accelerated:1", "--start", start_iso]
    if clock.startswith("accelerated:"):
        return ["--clock", clock], ["--clock", clock, "--start", start_iso]
    raise HilError(f"--clock: expected stepped, realtime or accelerated:N, got {clock!r}")


def run_hil(spec: HilSpec) -> dict[str, Any]:
    """Run plant + daemon, then the simulation; write the run folder; return hil_vs_sim."""
    from simulator.profiles import demo_weather_path, read_weather_file

    base = load_config(spec.config_path)
    tz = base.site.tz
    period = base.setpoints.control_period_s
    spec.out.mkdir(parents=True, exist_ok=True)
    for stale in ("telemetry.sqlite", "telemetry.sqlite-wal", "telemetry.sqlite-shm", "plant-truth.csv"):
        (spec.out / stale).unlink(missing_ok=True)
    with contextlib.suppress(FileNotFoundError):
        for f in (spec.out / "daemon-data").iterdir():
            f.unlink()
    steps = round(spec.hours * 3600.0 / period)
    if steps < 2:
        raise HilError("--hours is shorter than two control periods")
    check_faults_at(base, spec.faults_at)
    start_iso = spec.start.isoformat()
    end = spec.start + dt.timedelta(seconds=steps * period)

    weather = read_weather_file(demo_weather_path())
    site = base.site
    with IpmaServer() as ipma:
        plant_clock, daemon_clock = _clock_args(spec.clock, start_iso)
        truth = spec.out / "plant-truth.csv"
        plant_args = [*plant_clock, "--start", start_iso, "--truth", str(truth)]
        for fault in spec.faults_at:
            plant_args += ["--fault-at", fault]
        wall0 = time.perf_counter()
        plant_doc = run_config(base, spec, ipma.base_url)
        with plant_process(plant_doc, spec.out, plant_args, spec.out / "plant.log") as (plant, ports):
            cfg_path = spec.out / "hil-config.yaml"
            doc = run_config(base, spec, ipma.base_url, ports)
            cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
            cfg = load_config(cfg_path)
            control_url = f"http://127.0.0.1:{cfg.plant.control_port}"
            wait_for_plant(plant, control_url, spec.out / "plant.log")
            # IPMA as it was at the plant's time: each night's decision gets the previous evening's issue
            ipma.daily_as_issued(
                weather, lambda: float(get_json(f"{control_url}/state")["t_utc"]), tz,
                location_id=base.forecast.location_id, lat=site.latitude_deg, lon=site.longitude_deg,
            )  # fmt: skip
            daemon_cmd = cli_command("run", "--config", str(cfg_path), *daemon_clock)
            daemon_cmd += (
                ["--max-cycles", str(steps)] if spec.clock == "stepped" else ["--until", end.isoformat()]
            )
            watch = RunWatch(spec.out / "telemetry.sqlite", steps, first_fault_utc(base, spec))
            with run_process(daemon_cmd, spec.out / "daemon.log") as daemon, contextlib.closing(watch):
                if spec.live_status and spec.page_port:
                    print(f"live page: http://127.0.0.1:{spec.page_port}/ (while the run lasts)", flush=True)
                last = 0.0
                while daemon.poll() is None:
                    time.sleep(0.2)
                    if plant.poll() is not None:
                        raise HilError(
                            f"the plant died during the run (code {plant.returncode}); see plant.log"
                        )
                    if time.monotonic() - last < 1.0:
                        continue
                    last = time.monotonic()
                    progress = watch.poll()
                    hopeless = watch.hopeless()
                    if hopeless is not None:
                        if spec.live_status:
                            _print_status("")
                        return stopped_early(spec, steps, progress, hopeless, time.perf_counter() - wall0)
                    if spec.live_status:
                        t0 = spec.start.timestamp()
                        done = 0.0 if progress.t_utc is None else (progress.t_utc - t0) / (steps * period)
                        with contextlib.suppress(OSError, ValueError):
                            state = get_json(f"{control_url}/state")
                            _print_status(
                                _status_line(state, tz, progress, done, time.perf_counter() - wall0)
                            )
                if spec.live_status:
                    _print_status("")
                if daemon.returncode != 0 and not _stopped_unconfirmed(spec.out, daemon.returncode):
                    tail = (spec.out / "daemon.log").read_text(encoding="utf-8", errors="replace")[-3000:]
                    raise HilError(f"the daemon exited with code {daemon.returncode}:\n{tail}")
        wall_s = time.perf_counter() - wall0
    return evaluate_run(cfg, spec, steps, wall_s)


def _stopped_unconfirmed(out: Path, code: int) -> bool:
    """The daemon ran to its end, but its stop could not confirm 0 W (exit 1, said in its summary): a
    finding of the run, for its verdict, not a failure to run it."""
    try:
        summary = json.loads((out / "daemon-data" / "run-summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return code == 1 and isinstance(summary, dict) and summary.get("shutdown_confirmed") is False


def stopped_early(spec: HilSpec, steps: int, progress: Progress, why: str, wall_s: float) -> dict[str, Any]:
    """The result of a run stopped because it could no longer pass: its verdict, no comparison."""
    result: dict[str, Any] = {
        "strategy": spec.strategy.value,
        "clock": spec.clock,
        "start": spec.start.isoformat(),
        "hours": spec.hours,
        "stopped_early": why,
        "telemetry_rows": progress.rows,
        "expected_cycles": steps,
        "fallback_cycles_judged": progress.fallback_judged,
        "fallback_faults": progress.faults_seen,
        "wall_s": round(wall_s, 2),
        "verdict": {"pass": False, "problems": [f"stopped after {progress.rows} of {steps} cycles: {why}"]},
    }
    write_json(spec.out / "hil_vs_sim.json", result)
    return result


def _print_status(text: str) -> None:
    """One status line: rewritten in place on a terminal, appended otherwise; "" ends it."""
    if sys.stdout.isatty():
        sys.stdout.write("\r" + text.ljust(110) if text else "\n")
    elif text:
        sys.stdout.write(text + "\n")
    sys.stdout.flush()


def evaluate_run(cfg: Config, spec: HilSpec, steps: int, wall_s: float) -> dict[str, Any]:
    """The offline simulation of the run's window, the run's folder read back, and the comparison.

    The simulation runs the site's lagged response (measure, then act, through the plant's inverter lag,
    the SOC read as the inverter's register gives it), as the daemon lives it against the plant. Writes
    kpis-sim.json, kpis.json (from telemetry, with the simulator's KPI code) and hil_vs_sim.json.
    """
    from controller.daemon.telemetry import read_cycles, read_meta
    from controller.telemetry_kpis import telemetry_kpis
    from simulator.engine import Response, simulate
    from simulator.profiles import demo_week
    from simulator.report import write_kpis_json
    from simulator.runs import evaluate, load_forecast

    period = cfg.setpoints.control_period_s
    start = spec.start
    end = start + dt.timedelta(seconds=steps * period)
    profiles = demo_week(period, cfg.site).window(start, end)
    forecast = load_forecast(None, cfg, profiles, demo=True)
    response = Response.for_site(cfg)
    units_out = {f.device for f in check_faults_at(cfg, spec.faults_at) if f.kind is not FaultKind.CLEAR}
    sim_cfg, sim_limits = simulated_site(cfg, units_out)
    sim = simulate(sim_cfg, profiles, spec.strategy, forecast, response=response)
    sim_kpis = {d: evaluate(sim, cfg, d, response) for d in HIL_RAMP_DEFINITIONS}
    sim.kpis = sim_kpis[OUTCOME_DEFINITION]
    write_kpis_json({spec.strategy.value: sim}, spec.out / "kpis-sim.json")

    db = spec.out / "telemetry.sqlite"
    tel, meta = read_cycles(db), read_meta(db)
    hil_kpis = {d: telemetry_kpis(tel, meta, definition=d) for d in HIL_RAMP_DEFINITIONS}
    write_json(spec.out / "kpis.json", {spec.strategy.value: hil_kpis[OUTCOME_DEFINITION]})
    summary: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        summary = json.loads((spec.out / "daemon-data" / "run-summary.json").read_text(encoding="utf-8"))

    truth = read_truth(spec.out / "plant-truth.csv")
    run = RunRecord(tel, hil_kpis, truth, summary)
    log_lines: list[str] = []
    with contextlib.suppress(OSError):
        log_lines = (spec.out / "daemon.log").read_text(encoding="utf-8", errors="replace").splitlines()
    simulated = Simulated(np.asarray(sim.soc), float(sim.soc_end), sim_kpis, float(profiles.t_utc[0]), period,
                          response.soc_resolution)  # fmt: skip
    result: dict[str, Any] = {
        "strategy": spec.strategy.value,
        "ramp_method": cfg.setpoints.ramp_control.method,
        "clock": spec.clock,
        "start": start.isoformat(),
        "hours": spec.hours,
        "period_s": period,
        "simulated_response": response.describe(),
        **hil_vs_sim(run, simulated, resting_levels(cfg, spec.strategy), steps, first_fault_utc(cfg, spec)),
        "wall_s": round(wall_s, 2),
    }
    if len(cfg.devices.inverters()) > 1 or spec.faults_at:
        result.update({
            "faults_at": list(spec.faults_at),
            "fault_started": fault_started_counts(log_lines),
            "sim_limits_w": sim_limits,
            "units": unit_limits_report(truth, cfg, units_out),
        })  # fmt: skip
    result["verdict"] = verdict(result)
    write_json(spec.out / "hil_vs_sim.json", result)
    return result


def first_fault_utc(cfg: Config, spec: HilSpec) -> float | None:
    """The instant of the run's first scheduled fault (not a `clear`); None without one."""
    at = [f.at_s for f in check_faults_at(cfg, spec.faults_at) if f.kind is not FaultKind.CLEAR]
    return spec.start.timestamp() + min(at) if at else None


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def read_truth(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    wanted = ["t_utc", "soc", *(c for c in rows[0] if ":" in c)]  # and each unit's columns
    return {c: np.array([float(r[c]) if r[c] != "" else np.nan for r in rows]) for c in wanted}
