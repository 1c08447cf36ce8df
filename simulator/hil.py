"""Hardware-in-the-loop runs: the software plant and the daemon as separate processes over Modbus TCP on
loopback, compared with the offline simulation of the same window and strategy.

`vrfb-ems hil` and `vrfb-ems demo` both go through `run_hil`:

1. a run folder with a configuration derived from the site's: free loopback ports for the plant's
   gateway, inverter and control interface, the daemon's data in the folder, and the IPMA base URL
   pointed at a loopback HTTP server that serves the demo week's weather types as IPMA daily forecasts;
2. the plant process (`vrfb-ems plant`), which writes its true state every step (`plant-truth.csv`);
3. the daemon process (`vrfb-ems run`), on the plant's stepped clock (deterministic: the plant advances
   one control period per cycle) or on a real-time or accelerated clock;
4. the offline simulation of the same window, strategy, initial SOC and forecast;
5. `telemetry.sqlite` (the daemon's), `kpis.json` (from telemetry, with the simulator's KPI code),
   `kpis-sim.json` and `hil_vs_sim.json`: SOC mean absolute error in percentage points (telemetry and
   plant truth against the simulation), CRR of both, cycles, telemetry rows and overruns.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from config import Config, Strategy, load_config
from simulator.plant.plant import PlantPorts

START_TIMEOUT_S = 120.0  # the first start compiles the numba code: allow for a slow machine
DEFAULT_START = "2018-01-03T10:00:00+00:00"


class HilError(RuntimeError):
    """A HIL run that could not be carried out (a process failed to start or died)."""


# --- the IPMA stand-in ------------------------------------------------------------------------------------


def ipma_daily_document(
    weather: dict[dt.date, int], location_id: int, lat: float, lon: float
) -> dict[str, Any]:
    """An IPMA daily city forecast holding one entry per date of `weather` (date -> idWeatherType)."""
    data = [
        {
            "precipitaProb": "0.0",
            "tMin": "5.0",
            "tMax": "14.0",
            "predWindDir": "N",
            "idWeatherType": int(t),
            "classWindSpeed": 1,
            "longitude": f"{lon:.4f}",
            "forecastDate": d.isoformat(),
            "latitude": f"{lat:.4f}",
        }
        for d, t in sorted(weather.items())
    ]
    first = min(weather) if weather else dt.date(2018, 1, 1)
    return {
        "owner": "IPMA",
        "country": "PT",
        "data": data,
        "globalIdLocal": location_id,
        "dataUpdate": f"{first.isoformat()}T00:31:02",
    }


class IpmaStandIn:
    """A loopback HTTP server answering every GET with one IPMA daily forecast document."""

    def __init__(self, document: dict[str, Any]) -> None:
        body = json.dumps(document).encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, name="ipma-stand-in", daemon=True)

    @property
    def base_url(self) -> str:
        host, port = self.server.server_address[:2]
        return f"http://{host!s}:{port}/open-data"

    def __enter__(self) -> IpmaStandIn:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


# --- the run ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HilSpec:
    config_path: str | None
    clock: str  # stepped | realtime | accelerated:N
    strategy: Strategy
    start: dt.datetime
    hours: float
    out: Path
    live_status: bool = False


def run_config(base: Config, spec: HilSpec, ipma_url: str, ports: PlantPorts | None = None) -> dict[str, Any]:
    """The site's configuration with the run folder, the loopback IPMA and, once the plant serves, its
    loopback ports for the daemon's devices (`plant_process` starts the plant on ports it picks)."""
    doc = base.model_dump(mode="json")
    doc["plant"]["gateway_host"] = "127.0.0.1"
    if ports is not None:
        doc["plant"].update(meters_port=ports.meters, inverter_port=ports.inverter,
                            control_port=ports.control or 0)  # fmt: skip
        for name, port in (("pv_meter", ports.meters), ("grid_meter", ports.meters),
                           ("battery_inverter", ports.inverter)):  # fmt: skip
            doc["devices"][name].update(host="127.0.0.1", port=port, transport="tcp")
    if base.plant.inverter_map == "sunspec":
        doc["devices"]["battery_inverter"]["map"] = "sunspec"
    doc["observability"]["metrics_port"] = 0
    doc["daemon"]["data_dir"] = str((spec.out / "daemon-data").resolve())
    doc["telemetry"]["database"] = str((spec.out / "telemetry.sqlite").resolve())
    doc["forecast"]["base_url"] = ipma_url
    doc["setpoints"]["strategy"] = spec.strategy.value
    return doc


def cli_command(*args: str) -> list[str]:
    """`vrfb-ems ARGS` as a subprocess command line, with this interpreter."""
    return [sys.executable, "-m", "controller.cli", *args]


def _get_json(url: str, timeout_s: float = 2.0) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=timeout_s) as reply:
        data: dict[str, Any] = json.load(reply)
        return data


def wait_for_ports(proc: subprocess.Popen[bytes], ports_file: Path, log_path: Path) -> PlantPorts:
    """Wait until a plant started with ``--ports-file`` serves: the ports it bound. HilError if it died
    or hung."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if ports_file.is_file():
            ports = json.loads(ports_file.read_text(encoding="utf-8"))
            return PlantPorts(int(ports["meters"]), int(ports["inverter"]), ports.get("control"))
        if proc.poll() is not None:
            tail = log_path.read_text(encoding="utf-8", errors="replace")[-2000:]
            raise HilError(f"the plant exited with code {proc.returncode} at start-up:\n{tail}")
        time.sleep(0.1)
    raise HilError(f"the plant did not serve within {START_TIMEOUT_S:g} s (no {ports_file.name})")


@contextlib.contextmanager
def plant_process(
    doc: dict[str, Any], out: Path, args: list[str], log_path: Path
) -> Iterator[tuple[subprocess.Popen[bytes], PlantPorts]]:
    """`vrfb-ems plant` on ports it binds itself (no port is picked here and bound later by another
    process), with the configuration `doc`; yields the process and its ports once it serves."""
    plant_cfg = out / "hil-plant.yaml"
    plant_cfg.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    ports_file = out / "plant-ports.json"
    ports_file.unlink(missing_ok=True)
    cmd = cli_command("plant", "--config", str(plant_cfg), "--meters-port", "0", "--inverter-port", "0",
                      "--control-port", "0", "--ports-file", str(ports_file), *args)  # fmt: skip
    with run_process(cmd, log_path) as proc:
        yield proc, wait_for_ports(proc, ports_file, log_path)


def wait_for_plant(proc: subprocess.Popen[bytes], control_url: str, log_path: Path) -> dict[str, Any]:
    """Wait until the plant's control interface answers; its first state. HilError if it died or hung."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(encoding="utf-8", errors="replace")[-2000:]
            raise HilError(f"the plant exited with code {proc.returncode} at start-up:\n{tail}")
        with contextlib.suppress(OSError, ValueError):
            return _get_json(f"{control_url}/state")
        time.sleep(0.2)
    raise HilError(f"the plant did not answer on {control_url} within {START_TIMEOUT_S:g} s")


@contextlib.contextmanager
def run_process(cmd: list[str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run `cmd` with its output in `log_path`; on leaving, SIGTERM it (then SIGKILL after 15 s)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=env)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _status_line(state: dict[str, Any], tz: dt.tzinfo) -> str:
    t = dt.datetime.fromtimestamp(float(state.get("t_utc", 0.0)), tz=dt.UTC).astimezone(tz)

    def w(key: str) -> str:
        v = state.get(key)
        return "   n/a" if v is None else f"{float(v):6.0f}"

    soc = state.get("soc")
    soc_text = "n/a" if soc is None else f"{100.0 * float(soc):5.1f} %"
    return (
        f"{t:%Y-%m-%d %H:%M} local  SOC {soc_text}  PV {w('pv_w')} W  load {w('load_w')} W  "
        f"battery {w('battery_w')} W  grid {w('grid_w')} W"
    )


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
    start_iso = spec.start.isoformat()
    end = spec.start + dt.timedelta(seconds=steps * period)

    weather = read_weather_file(demo_weather_path())
    site = base.site
    document = ipma_daily_document(weather, base.forecast.location_id, site.latitude_deg, site.longitude_deg)
    with IpmaStandIn(document) as ipma:
        plant_clock, daemon_clock = _clock_args(spec.clock, start_iso)
        truth = spec.out / "plant-truth.csv"
        plant_args = [*plant_clock, "--start", start_iso, "--truth", str(truth)]
        wall0 = time.perf_counter()
        plant_doc = run_config(base, spec, ipma.base_url)
        with plant_process(plant_doc, spec.out, plant_args, spec.out / "plant.log") as (plant, ports):
            cfg_path = spec.out / "hil-config.yaml"
            doc = run_config(base, spec, ipma.base_url, ports)
            cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
            cfg = load_config(cfg_path)
            control_url = f"http://127.0.0.1:{cfg.plant.control_port}"
            wait_for_plant(plant, control_url, spec.out / "plant.log")
            daemon_cmd = cli_command("run", "--config", str(cfg_path), *daemon_clock)
            daemon_cmd += (
                ["--max-cycles", str(steps)] if spec.clock == "stepped" else ["--until", end.isoformat()]
            )
            with run_process(daemon_cmd, spec.out / "daemon.log") as daemon:
                last = 0.0
                while daemon.poll() is None:
                    time.sleep(0.2)
                    if plant.poll() is not None:
                        raise HilError(
                            f"the plant died during the run (code {plant.returncode}); see plant.log"
                        )
                    if spec.live_status and time.monotonic() - last >= 1.0:
                        last = time.monotonic()
                        with contextlib.suppress(OSError, ValueError):
                            _print_status(_status_line(_get_json(f"{control_url}/state"), tz))
                if spec.live_status:
                    _print_status("")
                if daemon.returncode != 0:
                    tail = (spec.out / "daemon.log").read_text(encoding="utf-8", errors="replace")[-3000:]
                    raise HilError(f"the daemon exited with code {daemon.returncode}:\n{tail}")
        wall_s = time.perf_counter() - wall0
    return compare(cfg, spec, steps, wall_s)


def _print_status(text: str) -> None:
    """One status line: rewritten in place on a terminal, appended otherwise; "" ends it."""
    if sys.stdout.isatty():
        sys.stdout.write("\r" + text.ljust(110) if text else "\n")
    elif text:
        sys.stdout.write(text + "\n")
    sys.stdout.flush()


HIL_RAMP_DEFINITIONS = ("paper", "interval-average")  # per 2 s sample, and on 60 s interval averages
AGREE_REL, AGREE_ABS = 0.15, 5  # two violation counts agree within 15 % or 5 counts, the larger


def counts_agree(a: int | None, b: int | None) -> bool | None:
    """Whether two violation counts agree within `AGREE_REL` or `AGREE_ABS`, whichever is larger."""
    if a is None or b is None:
        return None
    return abs(a - b) <= max(AGREE_REL * max(a, b), AGREE_ABS)


def _register(soc: Any, resolution: float) -> Any:
    """The SOC as the inverter's register reads it (rounded half up to its resolution; 0 = exact)."""
    return soc if not resolution else np.floor(np.asarray(soc) / resolution + 0.5) * resolution


def _mae_pp(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    err = np.abs(a - b) * 100.0
    if mask is not None:
        err = err[mask]
    return _round(float(err.mean())) if err.size else None


def compare(cfg: Config, spec: HilSpec, steps: int, wall_s: float) -> dict[str, Any]:
    """The offline simulation of the run's window, and the comparison with telemetry and plant truth.

    The simulation runs the site's lagged response (measure, then act, through the plant's inverter lag,
    the SOC read as the inverter's register gives it), as the daemon lives it against the plant. The
    daemon's SOC (the register) is compared with the simulated SOC as that register would read it; the
    plant's true SOC with the simulated SOC itself.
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
    sim = simulate(cfg, profiles, spec.strategy, forecast, response=response)
    sim_kpis = {d: evaluate(sim, cfg, d) for d in HIL_RAMP_DEFINITIONS}
    sim.kpis = sim_kpis["paper"]
    write_kpis_json({spec.strategy.value: sim}, spec.out / "kpis-sim.json")

    db = spec.out / "telemetry.sqlite"
    tel = read_cycles(db)
    meta = read_meta(db)
    hil_kpis = {d: telemetry_kpis(tel, meta, definition=d) for d in HIL_RAMP_DEFINITIONS}
    (spec.out / "kpis.json").write_text(
        json.dumps({spec.strategy.value: hil_kpis["paper"]}, indent=2, default=_json_default) + "\n",
        encoding="utf-8",
    )

    t0 = profiles.t_utc[0]
    sim_soc = np.asarray(sim.soc)
    register = _register(sim_soc, response.soc_resolution)
    idx = np.rint((tel["t_utc"] - t0) / period).astype(np.int64)
    ok = (idx >= 0) & (idx < len(sim_soc)) & np.isfinite(tel["soc"])
    tel_soc, at = tel["soc"][ok], idx[ok]
    b, rc = cfg.battery, cfg.setpoints.ramp_control
    rests = [b.soc_min, b.soc_max]
    if rc.method == "limiter" and spec.strategy != Strategy.SCM:
        rests += [b.soc_min + rc.soc_reserve, b.soc_max - rc.soc_reserve]
    parked = np.zeros(len(sim_soc), dtype=np.bool_)
    for level in rests:  # where the SOC rests on a limit, both runs agree by construction
        parked |= np.abs(sim_soc - level) <= 0.01
    truth = _read_truth(spec.out / "plant-truth.csv")
    truth_mae = truth_moving = None
    if truth is not None:
        t_idx = np.rint((truth["t_utc"] - t0) / period).astype(np.int64)
        t_ok = (t_idx >= 0) & (t_idx < len(sim_soc))
        truth_soc, t_at = truth["soc"][t_ok], t_idx[t_ok]
        truth_mae = _mae_pp(truth_soc, sim_soc[t_at])
        truth_moving = _mae_pp(truth_soc, sim_soc[t_at], ~parked[t_at])

    summary: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        summary = json.loads((spec.out / "daemon-data" / "run-summary.json").read_text(encoding="utf-8"))
    grid_hil = {d: (hil_kpis[d].get("ramps") or {}).get("grid_violations") for d in HIL_RAMP_DEFINITIONS}
    grid_sim = {d: (sim_kpis[d].get("ramps") or {}).get("grid_violations") for d in HIL_RAMP_DEFINITIONS}
    crr_hil, crr_sim = hil_kpis["paper"].get("CRR"), sim_kpis["paper"].get("CRR")
    result: dict[str, Any] = {
        "strategy": spec.strategy.value,
        "ramp_method": cfg.setpoints.ramp_control.method,
        "clock": spec.clock,
        "start": start.isoformat(),
        "hours": spec.hours,
        "period_s": period,
        "simulated_response": response.describe(),
        "cycles": int(summary.get("cycles", len(tel["t_utc"]))),
        "telemetry_rows": len(tel["t_utc"]),
        "telemetry_rows_equal_cycles": len(tel["t_utc"]) == int(summary.get("cycles", -1)),
        "expected_cycles": steps,
        "overruns": int(summary.get("overruns", int(np.count_nonzero(tel.get("overrun", np.zeros(0)))))),
        "soc_mae_pp": _mae_pp(tel_soc, register[at]),
        "soc_mae_pp_off_limits": _mae_pp(tel_soc, register[at], ~parked[at]),
        "soc_max_abs_pp": _round(float(np.max(np.abs(tel_soc - register[at])) * 100.0)) if at.size else None,
        "soc_mae_pp_plant_truth": truth_mae,
        "soc_mae_pp_plant_truth_off_limits": truth_moving,
        "steps_off_limits": int(np.count_nonzero(~parked)),
        "soc_min_plant_truth": _round(float(truth["soc"].min())) if truth is not None else None,
        "soc_end_hil": _round(float(tel_soc[-1])) if tel_soc.size else None,
        "soc_end_plant_truth": _round(float(truth["soc"][-1])) if truth is not None else None,
        "soc_end_sim": _round(float(sim.soc_end)),
        "soc_end_sim_register": _round(float(_register(sim.soc_end, response.soc_resolution))),
        "grid_violations_hil": grid_hil,
        "grid_violations_sim": grid_sim,
        "grid_violations_agree": {d: counts_agree(grid_hil[d], grid_sim[d]) for d in HIL_RAMP_DEFINITIONS},
        "crr_hil": crr_hil,
        "crr_sim": crr_sim,
        "crr_diff_pp": None if crr_hil is None or crr_sim is None else _round(100.0 * abs(crr_hil - crr_sim)),
        "ramps_hil": {d: hil_kpis[d].get("ramps") for d in HIL_RAMP_DEFINITIONS},
        "ramps_sim": {d: sim_kpis[d].get("ramps") for d in HIL_RAMP_DEFINITIONS},
        "faults": summary.get("faults", {}),
        "wall_s": round(wall_s, 2),
    }
    (spec.out / "hil_vs_sim.json").write_text(
        json.dumps(result, indent=2, default=_json_default) + "\n", "utf-8"
    )
    return result


def _round(x: float) -> float:
    return round(x, 4) if math.isfinite(x) else x


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _read_truth(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    return {
        "t_utc": np.array([float(r["t_utc"]) for r in rows]),
        "soc": np.array([float(r["soc"]) for r in rows]),
    }


# --- the commands ----------------------------------------------------------------------------------------


def format_result(r: dict[str, Any]) -> str:
    def pct(x: Any) -> str:
        return "n/a" if x is None else f"{100.0 * float(x):.1f} %"

    hil, sim = r["grid_violations_hil"], r["grid_violations_sim"]
    return "\n".join(
        [
            f"HIL {r['strategy']} ({r['clock']} clock) from {r['start']} for {r['hours']:g} h: "
            f"{r['cycles']} cycles, {r['telemetry_rows']} telemetry rows, {r['overruns']} overruns, "
            f"{r['wall_s']:.1f} s wall",
            f"SOC vs simulation: mean abs error {r['soc_mae_pp']} pp (register vs register) "
            f"(plant truth {r['soc_mae_pp_plant_truth']} pp; off the limits "
            f"{r['soc_mae_pp_off_limits']} pp), "
            f"max {r['soc_max_abs_pp']} pp; end SOC: plant {pct(r['soc_end_plant_truth'])} "
            f"(register {pct(r['soc_end_hil'])}), simulation {pct(r['soc_end_sim'])} "
            f"(register {pct(r['soc_end_sim_register'])})",
            f"grid ramp violations, HIL vs simulation: per sample {hil['paper']} vs {sim['paper']}, "
            f"60 s interval averages {hil['interval-average']} vs {sim['interval-average']}",
            f"CRR (raw-PV violations the grid did not see): HIL {pct(r['crr_hil'])}, "
            f"simulation {pct(r['crr_sim'])}",
        ]
    )
