"""Soak: the daemon and the software plant as processes, on an accelerated clock, under random faults.

`vrfb-ems plant --clock accelerated:N` and `vrfb-ems run --clock accelerated:N --until END` run for a
simulated week (default) on the embedded demo profiles, strategy SCM+RR+WF, while a seeded random schedule
(the same for the same --seed) does, per simulated day:

- device faults on every device (pv-meter, grid-meter, inverter) of every kind the plant has (silent,
  drop, exception with a random code, freeze, garbage with each pattern): flapping bursts of a few
  seconds and long outages of minutes to hours;
- plant kills (SIGKILL) and restarts on the same ports, a few simulated minutes later;
- live edits of the daemon's configuration file: good ones (strategy, ramp limit, filter window,
  fallback power, night target, a key removed), some written slowly in two parts, and bad ones (Latin-1,
  empty, truncated, nested, binary, duplicate keys, values out of bounds), and SIGHUPs;
- the daemon's IPMA stand-in misbehaving at random per request (HTTP 500, not JSON, JSON nested
  deep, a body trickled at 2 bytes/s, no answer, a reset connection, the wrong schema), else answering
  the demo week's forecast as IPMA would have issued it last at the soak's simulated time.

At the end it prints one JSON line:

{"bench": "soak", "simulated_days": 7.0, "acceleration": 100.0, "seed": 1, "wall_s": ..., "cycles": ...,
 "telemetry_rows": ..., "rows_equal_cycles": true, "crashes": 0, "commands_outside_limits": 0,
 "truth_rows": ..., "rss_mb_start": ..., "rss_mb_end": ..., "rss_growth_pct": ..., "fds_start": ...,
 "fds_end": ..., "fds_max": ..., "overruns": ..., "faults_injected": ..., "plant_kills": ...,
 "edits_good": ..., "edits_bad": ..., "config_applied": ..., "config_refused": ..., "sighups": ...,
 "forecast_requests": ..., "forecast_misbehaved": ..., "forecast_decisions": ...}

- cycles and overruns: the daemon's run summary (written at its exit); telemetry_rows: its SQLite table;
- crashes: daemon exits other than the clean stop at the end (the daemon is restarted after one);
- commands_outside_limits: rows of the plant's truth logs (one per instance) where the last setpoint
  written is beyond the battery's charge or discharge limit, or the inverter follows a discharge with
  the true SOC below soc_min (a charge above soc_max) by more than half a point (the SOC register's
  resolution); the power limits and the SOC window are not changed by the edits;
- RSS and open fds of the daemon from /proc, sampled every second: start = the first sample after a
  tenth of the run (imports, the first telemetry batches and caches are then in place), end = the last
  sample before the stop; growth in % of the start.

Timeouts are wall-clock times that an accelerated clock does not scale: device requests get 0.05 s and a
cycle's reads 0.1 s (5 and 10 s of simulated time at N = 100, instead of 0.5 and 1 s of 2 s); a silent
device then makes that cycle overrun, which the overrun count shows.

    python benchmarks/soak.py                     # a simulated week at N = 100: about 1 h 45 min
    python benchmarks/soak.py --days 0.25         # six simulated hours: about 4 minutes
    python benchmarks/soak.py --quick             # one simulated hour: about 1 minute
    python benchmarks/soak.py --seed 7 --keep out/soak   # keep the logs, telemetry and truth logs

Linux only (/proc, SIGKILL).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import random
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import yaml

from config import Config
from simulator.hil import cli_command, ipma_daily_document
from simulator.ipma_standin import latest_issue
from simulator.plant.control_http import ControlClient, ControlError
from simulator.plant.truth import read_truth
from simulator.profiles import demo_weather_path, read_weather_file

START = dt.datetime(2018, 1, 1, tzinfo=dt.UTC)  # the demo week (Lisbon is on UTC in January)
DEVICES = ("pv-meter", "grid-meter", "inverter")
KINDS = ("silent", "drop", "exception", "freeze", "garbage")
EXCEPTION_CODES = (0x01, 0x02, 0x03, 0x04, 0x06, 0x0A, 0x0B)
PATTERNS = ("sentinel", "out-of-range", "mixed")
SOC_TOLERANCE = 0.005  # half a point: the SOC register is whole percent
START_TIMEOUT_S = 180.0


class SoakError(RuntimeError):
    """A run that could not be carried out (a process failed to start)."""


# --- the schedule --------------------------------------------------------------------------------------


@dataclass(order=True)
class Event:
    t_sim_s: float  # seconds of simulated time after the start
    action: str = field(compare=False)  # fault | clear | kill | edit-good | edit-bad | sighup
    args: dict[str, Any] = field(compare=False, default_factory=dict)


def schedule(days: float, rng: random.Random) -> list[Event]:
    """The random events of a run of `days` simulated days (per day: ~20 fault episodes per device, 2 plant
    kills, 6 good and 6 bad edits, 2 SIGHUPs)."""
    span = days * 86400.0
    events: list[Event] = []

    def times(per_day: float) -> list[float]:
        n = max(1, round(per_day * days))
        return sorted(rng.uniform(0.02 * span, 0.97 * span) for _ in range(n))

    for device in DEVICES:
        for t in times(20):
            kind = rng.choice(KINDS)
            args: dict[str, Any] = {"device": device, "kind": kind}
            if kind == "exception":
                args["code"] = rng.choice(EXCEPTION_CODES)
            if kind == "garbage":
                args["pattern"] = rng.choice(PATTERNS)
            if rng.random() < 0.6:  # flapping: on and off every few seconds for up to a minute
                t_on = t
                for _ in range(rng.randint(2, 8)):
                    events.append(Event(t_on, "fault", args))
                    t_on += rng.uniform(2.0, 8.0)
                    events.append(Event(t_on, "clear", {"device": device}))
                    t_on += rng.uniform(2.0, 8.0)
            else:  # a long outage: minutes to hours
                events.append(Event(t, "fault", args))
                events.append(Event(t + rng.uniform(300.0, 3.0 * 3600.0), "clear", {"device": device}))
    for t in times(2):
        events.append(Event(t, "kill", {"down_s": rng.uniform(10.0, 300.0)}))
    for t in times(6):
        events.append(Event(t, "edit-good", {"which": rng.randrange(1 << 30), "slow": rng.random() < 0.3}))
    for t in times(6):
        events.append(Event(t, "edit-bad", {"which": rng.randrange(1 << 30)}))
    for t in times(2):
        events.append(Event(t, "sighup"))
    return sorted(events)


GOOD_EDITS: list[Callable[[dict[str, Any]], None]] = [
    lambda d: d["setpoints"].update(strategy="scm"),
    lambda d: d["setpoints"].update(strategy="scm-rr"),
    lambda d: d["setpoints"].update(strategy="scm-rr-wf"),
    lambda d: d["setpoints"].update(ramp_limit_pct_per_min=5.0),
    lambda d: d["setpoints"].update(ramp_limit_pct_per_min=15.0),
    lambda d: d["setpoints"].update(moving_average_window_s=60.0),
    lambda d: d["setpoints"].update(moving_average_window_s=10.0),
    lambda d: d["setpoints"].update(fallback_power_w=-300.0),
    lambda d: d["setpoints"].update(fallback_power_w=0.0),
    lambda d: d["setpoints"]["night_charge"].update(target_soc=0.6),
    lambda d: d["setpoints"]["night_charge"].update(target_soc=0.5),
    lambda d: d["setpoints"].update(cloudy_weather_types=[4, 5, 8, 14, 16, 17, 18]),
    lambda d: d["setpoints"].pop("ramp_limit_pct_per_min", None),  # a key removed: back to its default
]
BAD_EDITS: list[Callable[[bytes], bytes]] = [
    lambda good: good.replace(b"name: ", b"name: \xc9", 1),  # an editor saving Latin-1
    lambda good: b"",
    lambda good: good[: len(good) // 3],  # truncated: maybe valid YAML, maybe not
    lambda good: b"setpoints: " + b"[" * 200 + b"]" * 200 + b"\n",
    lambda good: bytes(range(256)) * 8,
    lambda good: good + b"\nbattery:\n  soc_min: 0.3\n",  # a second battery block
    lambda good: good.replace(b"fallback_power_w: 0.0", b"fallback_power_w: 5900.0"),
    lambda good: good.replace(b"charge_power_max_w: 5000.0", b"charge_power_max_w: .nan", 1),
    lambda good: good.replace(b"strategy: scm-rr-wf", b"strategy: smart"),
]


# --- the misbehaving forecast server -------------------------------------------------------------------


class ForecastStandIn:
    """IPMA on loopback: the demo week's forecast, or at random (seeded) one of its failures."""

    BEHAVIOURS = ("good", "good", "good", "http-500", "not-json", "nested", "trickle", "hang", "reset",
                  "schema")  # fmt: skip

    def __init__(self, document: Callable[[], dict[str, Any]], rng: random.Random) -> None:
        stand_in = self
        self.requests = 0
        self.misbehaved = 0
        self._stop = threading.Event()
        lock = threading.Lock()

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def do_GET(self) -> None:
                with lock:
                    stand_in.requests += 1
                    how = rng.choice(ForecastStandIn.BEHAVIOURS)
                    stand_in.misbehaved += how != "good"
                try:
                    if how == "hang":
                        stand_in._stop.wait(600.0)
                        return
                    if how == "reset":
                        self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\0\0\0\0\0\0\0")
                        return
                    good = json.dumps(document()).encode()  # the issue of the soak's present
                    body = {"good": good, "http-500": b"oops", "not-json": b"<html>busy</html>",
                            "nested": b"[" * 100_000 + b"]" * 100_000, "trickle": good,
                            "schema": b'{"owner": "IPMA", "data": 7}'}[how]  # fmt: skip
                    self.send_response(500 if how == "http-500" else 200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.send_header("Connection", "close")
                    self.end_headers()
                    if how == "trickle":
                        for i in range(len(body)):
                            if stand_in._stop.wait(0.5):
                                return
                            self.wfile.write(body[i : i + 1])
                    else:
                        self.wfile.write(body)
                except OSError:
                    pass  # the daemon gave up (its deadline)
                self.close_connection = True

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, name="ipma-soak", daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/open-data"

    def __enter__(self) -> ForecastStandIn:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.server.shutdown()
        self.server.server_close()


# --- processes ------------------------------------------------------------------------------------------


def _popen(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "ab") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)


_PORT_RE = re.compile(
    r"^plant: (pv-meter|grid-meter|inverter|control)\s+\S+\s+(?:http://)?[\d.]+:(\d+)", re.MULTILINE
)


def _plant_ports(log: Path, proc: subprocess.Popen[bytes], skip: int) -> dict[str, int]:
    """The ports a plant printed (after the first `skip` bytes of its log)."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        text = log.read_text(encoding="utf-8", errors="replace")[skip:]
        ports = {m.group(1): int(m.group(2)) for m in _PORT_RE.finditer(text)}
        if {"pv-meter", "inverter", "control"} <= ports.keys():
            return ports
        if proc.poll() is not None:
            raise SoakError(f"the plant exited with {proc.returncode}: {text[-1500:]}")
        time.sleep(0.1)
    raise SoakError("the plant did not print its ports in time")


@dataclass
class Proc:
    """/proc samples of one process: RSS [kB] and open file descriptors."""

    pid: int
    samples: list[tuple[float, int, int]] = field(default_factory=list)  # (wall s, rss kB, fds)

    def sample(self) -> None:
        try:
            status = Path(f"/proc/{self.pid}/status").read_text(encoding="ascii")
            rss = next(int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmRSS:"))
            fds = len(os.listdir(f"/proc/{self.pid}/fd"))
        except (OSError, StopIteration, ValueError):
            return
        self.samples.append((time.monotonic(), rss, fds))


class Soak:
    def __init__(self, days: float, factor: float, seed: int, folder: Path) -> None:
        self.days, self.factor, self.seed, self.folder = days, factor, seed, folder
        self.rng = random.Random(seed)
        self.end = START + dt.timedelta(days=days)
        self.counts = {"faults_injected": 0, "plant_kills": 0, "edits_good": 0, "edits_bad": 0, "sighups": 0}
        self.crashes = 0
        self.truth_files: list[Path] = []
        self.samplers: list[Proc] = []
        self.config_path = folder / "site.yaml"
        self.plant_config_path = folder / "plant.yaml"

    # simulated time of the run, from the wall clock (both processes' accelerated clocks run alike)
    def sim_s(self) -> float:
        return (time.monotonic() - self.wall0) * self.factor

    def iso_now(self) -> str:
        return (START + dt.timedelta(seconds=self.sim_s())).isoformat()

    def base_doc(self, ipma_url: str, ports: dict[str, int]) -> dict[str, Any]:
        doc = Config().model_dump(mode="json")
        doc["plant"].update(meters_port=ports["pv-meter"], inverter_port=ports["inverter"],
                            control_port=ports["control"])  # fmt: skip
        for name, port in (("pv_meter", ports["pv-meter"]), ("grid_meter", ports["pv-meter"]),
                           ("battery_inverter", ports["inverter"])):  # fmt: skip
            doc["devices"][name].update(host="127.0.0.1", port=port, timeout_s=0.05)
        doc["observability"]["metrics_port"] = 0
        doc["daemon"].update(data_dir=str(self.folder / "daemon-data"), read_timeout_s=0.1)
        doc["telemetry"]["database"] = str(self.folder / "telemetry.sqlite")
        doc["forecast"].update(base_url=ipma_url, timeout_s=1.0, retries=2, backoff_initial_s=0.5,
                               backoff_max_s=2.0)  # fmt: skip
        doc["setpoints"]["strategy"] = "scm-rr-wf"
        return doc

    def start_plant(self, ports: dict[str, int] | None) -> tuple[subprocess.Popen[bytes], dict[str, int]]:
        log = self.folder / "plant.log"
        skip = log.stat().st_size if log.exists() else 0
        truth = self.folder / f"plant-truth-{len(self.truth_files) + 1}.csv"
        self.truth_files.append(truth)
        p = ports or {"pv-meter": 0, "inverter": 0, "control": 0}
        cfg = self.plant_config_path if ports else None
        cmd = cli_command(
            "plant", *(["--config", str(cfg)] if cfg else []), "--clock", f"accelerated:{self.factor:g}",
            "--start", self.iso_now() if ports else START.isoformat(), "--truth", str(truth),
            "--meters-port", str(p["pv-meter"]), "--inverter-port", str(p["inverter"]),
            "--control-port", str(p["control"]),
        )  # fmt: skip
        proc = _popen(cmd, log)
        return proc, _plant_ports(log, proc, skip)

    def start_daemon(self, first: bool) -> subprocess.Popen[bytes]:
        start = START.isoformat() if first else self.iso_now()
        cmd = cli_command("run", "--config", str(self.config_path), "--clock", f"accelerated:{self.factor:g}",
                          "--start", start, "--until", self.end.isoformat())  # fmt: skip
        proc = _popen(cmd, self.folder / "daemon.log")
        self.samplers.append(Proc(proc.pid))
        return proc

    def write_config(self, doc: dict[str, Any], *, slow: bool = False, raw: bytes | None = None) -> None:
        data = raw if raw is not None else yaml.safe_dump(doc, sort_keys=False).encode()
        if slow:  # two parts, 0.3 s apart: the daemon must not apply the first half
            with open(self.config_path, "wb") as fh:
                fh.write(data[: len(data) // 2])
                fh.flush()
                time.sleep(0.3)
                fh.write(data[len(data) // 2 :])
            return
        tmp = self.config_path.with_suffix(".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, self.config_path)

    def run(self) -> dict[str, Any]:
        weather = read_weather_file(demo_weather_path())
        site = Config().site

        def document() -> dict[str, Any]:  # what IPMA would have issued last at the soak's time
            issued = latest_issue((START + dt.timedelta(seconds=self.sim_s())).timestamp(), site.tz)
            return ipma_daily_document(weather, 1070500, site.latitude_deg, site.longitude_deg, issued)

        events = schedule(self.days, self.rng)
        with ForecastStandIn(document, random.Random(self.seed + 1)) as ipma:
            self.wall0 = time.monotonic()
            plant, ports = self.start_plant(None)
            self.wall0 = time.monotonic()  # the plant's clock started about now: count from here
            doc = self.base_doc(ipma.base_url, ports)
            self.plant_config_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
            self.write_config(doc)
            good_doc = json.loads(json.dumps(doc))
            daemon = self.start_daemon(first=True)
            control = ControlClient("127.0.0.1", ports["control"], timeout_s=2.0)
            span = self.days * 86400.0
            next_sample = 0.0
            finished = False
            try:
                while True:
                    now = time.monotonic()
                    if now >= next_sample and self.sim_s() < 0.99 * span:  # not while it stops
                        self.samplers[-1].sample()
                        next_sample = now + 1.0
                    if daemon.poll() is not None:
                        if self.sim_s() >= span - 1.0 and daemon.returncode == 0:
                            finished = True  # stopped by itself at --until
                            break
                        self.crashes += 1
                        print(f"soak: the daemon exited ({daemon.returncode}); restarted", file=sys.stderr)
                        daemon = self.start_daemon(first=False)
                    if self.sim_s() > span + 60.0 * self.factor:  # a minute of wall time past the end
                        raise SoakError("the daemon did not stop at --until")
                    if not events or events[0].t_sim_s > self.sim_s():
                        time.sleep(0.02)
                        continue
                    ev = events.pop(0)
                    if ev.t_sim_s < span:
                        plant = self.do(ev, plant, ports, control, good_doc, daemon)
            finally:  # after an error or ^C: stop both at once (SIGTERM: the truth log is flushed)
                for proc in (daemon, plant):
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGTERM)
                        try:
                            proc.wait(timeout=30)
                        except subprocess.TimeoutExpired:
                            proc.kill()
            wall = time.monotonic() - self.wall0
            if not finished:
                raise SoakError("the run was cut short")
            return self.result(wall, ipma)

    def do(
        self,
        ev: Event,
        plant: subprocess.Popen[bytes],
        ports: dict[str, int],
        control: ControlClient,
        good_doc: dict[str, Any],
        daemon: subprocess.Popen[bytes],
    ) -> subprocess.Popen[bytes]:
        a = ev.args
        if ev.action in ("fault", "clear"):
            with contextlib.suppress(ConnectionError, ControlError):  # the plant may be down
                if ev.action == "fault":
                    control.inject(a["device"], a["kind"], code=a.get("code"), pattern=a.get("pattern"))
                    self.counts["faults_injected"] += 1
                else:
                    control.inject(a["device"], "clear")
        elif ev.action == "kill":
            plant.kill()
            plant.wait()
            self.counts["plant_kills"] += 1
            time.sleep(a["down_s"] / self.factor)
            for _attempt in range(5):  # the ports may take a moment to be free again
                try:
                    plant, _ = self.start_plant(ports)
                    break
                except SoakError:
                    time.sleep(0.5)
            else:
                raise SoakError("the plant could not be restarted on its ports")
        elif ev.action == "edit-good":  # cumulative, and always a change from the file in force
            for k in range(len(GOOD_EDITS)):
                doc = json.loads(json.dumps(good_doc))
                GOOD_EDITS[(a["which"] + k) % len(GOOD_EDITS)](doc)
                if doc != good_doc:
                    break
            good_doc.clear()
            good_doc.update(doc)
            self.write_config(doc, slow=a["slow"])
            self.counts["edits_good"] += 1
        elif ev.action == "edit-bad":
            good = yaml.safe_dump(good_doc, sort_keys=False).encode()
            self.write_config(good_doc, raw=BAD_EDITS[a["which"] % len(BAD_EDITS)](good))
            self.counts["edits_bad"] += 1
        elif ev.action == "sighup" and daemon.poll() is None:
            daemon.send_signal(signal.SIGHUP)
            self.counts["sighups"] += 1
        return plant

    def result(self, wall_s: float, ipma: ForecastStandIn) -> dict[str, Any]:
        data = self.folder / "daemon-data"
        summary: dict[str, Any] = {}
        with contextlib.suppress(OSError, ValueError):
            summary = json.loads((data / "run-summary.json").read_text(encoding="utf-8"))
        db_uri = f"file:{self.folder / 'telemetry.sqlite'}?mode=ro"
        with contextlib.closing(sqlite3.connect(db_uri, uri=True)) as db:
            rows = int(db.execute("SELECT COUNT(*) FROM cycles").fetchone()[0])
        events = _events(self.folder / "daemon.log")
        outside, truth_rows = commands_outside_limits(self.truth_files, Config())
        samples = [s for p in self.samplers for s in p.samples]
        t0 = samples[0][0] if samples else 0.0
        t1 = samples[-1][0] if samples else 0.0
        warm = [s for s in samples if s[0] >= t0 + 0.1 * (t1 - t0)] or samples
        rss0, rss1 = (warm[0][1] / 1024.0, warm[-1][1] / 1024.0) if warm else (None, None)
        cycles = summary.get("cycles")
        return {
            "bench": "soak",
            "simulated_days": self.days,
            "acceleration": self.factor,
            "seed": self.seed,
            "wall_s": round(wall_s, 1),
            "cycles": cycles,
            "telemetry_rows": rows,
            "rows_equal_cycles": cycles == rows and self.crashes == 0,
            "crashes": self.crashes,
            "commands_outside_limits": outside,
            "truth_rows": truth_rows,
            "rss_mb_start": None if rss0 is None else round(rss0, 1),
            "rss_mb_end": None if rss1 is None else round(rss1, 1),
            "rss_growth_pct": None if not rss0 or rss1 is None else round(100.0 * (rss1 - rss0) / rss0, 2),
            "fds_start": warm[0][2] if warm else None,
            "fds_end": warm[-1][2] if warm else None,
            "fds_max": max(s[2] for s in warm) if warm else None,
            "overruns": summary.get("overruns"),
            **self.counts,
            "config_applied": events.get("config_applied", 0),
            "config_refused": events.get("config_refused", 0),
            "forecast_requests": ipma.requests,
            "forecast_misbehaved": ipma.misbehaved,
            "forecast_decisions": events.get("forecast.decision", 0),
            "daemon_faults_started": events.get("fault_started", 0),
            "tracebacks_in_log": _count(self.folder / "daemon.log", "Traceback"),
        }


def commands_outside_limits(files: list[Path], config: Config) -> tuple[int, int]:
    """(rows where a command broke the power limits or the SOC rule, rows read) over the truth logs."""
    bat = config.battery
    bad = n = 0
    for path in files:
        if not path.exists():
            continue
        for row in read_truth(path):
            n += 1
            setpoint, effective, soc = row["setpoint_w"], row["setpoint_effective_w"], row["soc"]
            beyond = setpoint > bat.discharge_power_max_w + 0.5 or -setpoint > bat.charge_power_max_w + 0.5
            soc_low = effective > 0.5 and soc < bat.soc_min - SOC_TOLERANCE
            soc_high = effective < -0.5 and soc > bat.soc_max + SOC_TOLERANCE
            bad += beyond or soc_low or soc_high
    return bad, n


def _events(log: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            event = json.loads(line)
            if isinstance(event, dict) and isinstance(event.get("event"), str):
                counts[event["event"]] = counts.get(event["event"], 0) + 1
    return counts


def _count(log: Path, needle: str) -> int:
    return log.read_text(encoding="utf-8", errors="replace").count(needle)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--days", type=float, default=7.0, help="simulated days (default 7)")
    parser.add_argument("--quick", action="store_true", help="one simulated hour")
    parser.add_argument("--acceleration", type=float, default=100.0, help="simulated seconds per wall second")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--keep", metavar="DIR", help="keep the run folder here (default: a temporary one)")
    args = parser.parse_args(argv)
    days = 1.0 / 24.0 if args.quick else args.days
    if not (0 < days <= 366 and 1 <= args.acceleration <= 1000):
        parser.error("--days must be in (0, 366] and --acceleration in [1, 1000]")
    with contextlib.ExitStack() as stack:
        if args.keep:
            folder = Path(args.keep).resolve()
            folder.mkdir(parents=True, exist_ok=True)
            for old in folder.glob("*"):
                if old.is_dir():
                    shutil.rmtree(old)
                else:
                    old.unlink()
        else:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="vrfb-soak-")))
        try:
            result = Soak(days, args.acceleration, args.seed, folder).run()
        except SoakError as exc:
            print(f"soak: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(result), flush=True)
    ok = (
        result["crashes"] == 0
        and result["rows_equal_cycles"]
        and result["commands_outside_limits"] == 0
        and (result["rss_growth_pct"] or 0.0) < 5.0
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
