"""Benchmark: the daemon's control loop against the software plant over Modbus TCP on loopback.

The plant (`vrfb-ems plant --clock realtime`) and the daemon (`vrfb-ems run --clock realtime --max-cycles N`)
run as separate processes, as in production, once at the 2 s period and once at 0.1 s. Prints one JSON
line per period:

{"bench": "control_loop", "period_s": 2.0, "cycles": 60, "telemetry_rows": 60, "warmup_cycles": 1,
 "first_cycle_ms": ..., "cycle_p50_ms": ..., "cycle_p99_ms": ..., "cycle_max_ms": ..., "jitter_p99_ms": ...,
 "jitter_max_ms": ..., "overruns": 0, "cpu_pct": ..., "cpu_pct_with_warmup": ..., "rss_mb": ...,
 "rss_peak_mb": ..., "faults": {}, "wall_s": ...}

- cycle latency: the `cycle_ms` column of the daemon's telemetry (read, decide, write of one cycle);
- start jitter: |t_utc[k] - (t_utc[0] + n_k * period)| of each cycle's start, n_k the slot it ran in;
- both without the first `--warmup` cycles (default 1: the first cycle pays one-off costs), which is
  reported on its own as `first_cycle_ms`;
- overruns: from the daemon's run summary (written at exit);
- CPU and RSS: /proc/<pid>/stat and /proc/<pid>/status of the daemon, sampled every 0.25 s: CPU
  seconds over wall seconds in % of one core from the first cycle after the warm-up to the last
  (`cpu_pct`; `cpu_pct_with_warmup` from the first cycle on), VmRSS at the last sample and VmHWM (the
  peak since the process started).

Targets: p99 cycle latency < 10 ms and jitter p99 < 5 ms at both periods, no overruns in 10,000 cycles at
0.1 s, CPU < 2 % of a core and RSS < 150 MB at 2 s. The defaults (60 cycles at 2 s, 10,000 at 0.1 s) take
about 20 minutes; `--quick` runs 15 and 600 cycles. CPU and RSS are read from /proc: Linux only.

`--page` measures the live page's cost instead: the 2 s period twice, with the HTTP endpoint on and the
telemetry holding a day of 2 s rows (43,000 rows of the day the daemon's clock is in: `accelerated:1`,
starting so that the run ends before midnight), first with nobody reading the page, then with
`--page-clients` browsers polling it as the page does (/api/status every 2 s, /api/today every 30 s;
`--page-reload`: the whole page, every 2 s). One line each ("page": false / true, with the requests made
and their latency), then {"bench": "control_loop_page", "cycle_p99_ms_without": ..., "cycle_p99_ms_with":
..., "p99_ratio": ...}. Target: the ratio within 1.1.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import math
import os
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from config import ConfigError, load_config
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import TelemetryWriter, read_cycles
from simulator.hil import (
    DEFAULT_START,
    HilError,
    HilSpec,
    IpmaServer,
    cli_command,
    ipma_daily_document,
    plant_process,
    run_config,
    run_process,
    wait_for_plant,
)

ROOT = Path(__file__).resolve().parents[1]
SLOW_PERIOD_S = 2.0
FAST_PERIOD_S = 0.1
SAMPLE_EVERY_S = 0.25
F64 = npt.NDArray[np.float64]
START_TIMEOUT_S = 180.0  # the daemon's first start may compile numba code on a loaded machine


class BenchError(RuntimeError):
    """A run that could not be carried out (a process failed to start or died)."""


# --- /proc -----------------------------------------------------------------------------------------------


def _clock_ticks() -> int:
    return int(os.sysconf("SC_CLK_TCK"))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s], from /proc/<pid>/stat."""
    text = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) ": fields from 3 (state) on
    utime, stime = int(fields[11]), int(fields[12])  # fields 14 and 15 of proc(5)
    return (utime + stime) / _clock_ticks()


def memory_kb(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process [kB], from /proc/<pid>/status."""
    out: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/status").read_text(encoding="ascii").splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out


@dataclass
class ProcSampler:
    """CPU time and memory of one process, sampled while it is alive."""

    pid: int
    samples: list[tuple[float, float]] = field(default_factory=list)  # (wall time [s UTC], CPU [s])
    mem_last: dict[str, int] = field(default_factory=dict)

    def sample(self) -> None:
        try:
            t, cpu, mem = time.time(), cpu_seconds(self.pid), memory_kb(self.pid)
        except (OSError, ValueError, IndexError):  # the process just exited: keep the previous sample
            return
        self.samples.append((t, cpu))
        if "VmRSS" in mem:  # a process that has exited but is not yet reaped (a zombie) has no memory lines
            self.mem_last = mem

    def cpu_pct(self, since_utc: float | None = None) -> float | None:
        """CPU seconds over wall seconds [% of one core], from the first sample at or after `since_utc`
        to the last sample; None when fewer than two samples span that window."""
        window = [s for s in self.samples if since_utc is None or s[0] >= since_utc]
        if len(window) < 2 or window[-1][0] - window[0][0] <= 0:
            return None
        (t0, cpu0), (t1, cpu1) = window[0], window[-1]
        return 100.0 * (cpu1 - cpu0) / (t1 - t0)


# --- figures ---------------------------------------------------------------------------------------------


def start_jitter_ms(t_utc: F64, period_s: float) -> F64:
    """|start - (first start + n * period)| of each cycle [ms], n the schedule slot nearest to the start.

    The nearest slot (not the cycle's index) is used because the loop skips the slots an overrun missed;
    so a start more than half a period late reads as that much early of the next slot (at 0.1 s, jitter
    figures saturate at 50 ms; the overrun count catches the starts a whole period late).
    """
    if t_utc.size == 0:
        return np.zeros(0)
    rel = np.asarray(t_utc, dtype=np.float64) - float(t_utc[0])
    slot = np.rint(rel / period_s)
    jitter: F64 = np.abs(rel - slot * period_s) * 1000.0
    return jitter


def _pct(values: F64, q: float) -> float | None:
    finite = values[np.isfinite(values)]
    return round(float(np.percentile(finite, q)), 3) if finite.size else None


def _max(values: F64) -> float | None:
    finite = values[np.isfinite(values)]
    return round(float(finite.max()), 3) if finite.size else None


def _round2(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, 2)


def _mb(kb: int | None) -> float | None:
    return None if kb is None else round(kb / 1024.0, 1)


# --- the live page ---------------------------------------------------------------------------------------

PAGE_DAY = dt.date(2018, 1, 3)  # the day the daemon's clock is in for --page (any day would do)
POLL_S, TODAY_S = 2.0, 30.0  # as page.js polls
PAGE_FILES = ("/", "/page.css", "/page.js", "/api/config", "/api/today")


@dataclass
class PageLoad:
    """Who reads the page during a run: `clients` browsers, polling as the page does or reloading it."""

    clients: int = 1
    reload: bool = False


class PagePoller:
    """`clients` threads that read the daemon's page as a browser tab does, timing each request."""

    def __init__(self, url: str, load: PageLoad) -> None:
        self.url, self.load = url, load
        self.stop = threading.Event()
        self.latency_ms: dict[str, list[float]] = {}
        self.errors = 0
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._client, daemon=True) for _ in range(load.clients)]

    def __enter__(self) -> PagePoller:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=10.0)

    def _get(self, path: str) -> None:
        req = urllib.request.Request(self.url + path, headers={"Accept-Encoding": "gzip"})
        t0 = time.perf_counter()
        try:
            with urllib.request.urlopen(req, timeout=5.0) as reply:
                reply.read()
        except OSError:
            with self._lock:
                self.errors += 1
            return
        with self._lock:
            self.latency_ms.setdefault(path, []).append((time.perf_counter() - t0) * 1000.0)

    def _client(self) -> None:
        for path in PAGE_FILES:  # the page opens
            self._get(path)
        last_today = time.monotonic()
        while not self.stop.wait(POLL_S):
            if self.load.reload:
                for path in PAGE_FILES:
                    self._get(path)
            elif time.monotonic() - last_today >= TODAY_S:
                self._get("/api/today")
                last_today = time.monotonic()
            self._get("/api/status")

    def figures(self) -> dict[str, Any]:
        def p(values: list[float], q: float) -> float:
            return round(float(np.percentile(values, q)), 2)

        return {
            "clients": self.load.clients,
            "reload": self.load.reload,
            "requests": sum(len(v) for v in self.latency_ms.values()),
            "errors": self.errors,
            "latency_ms": {
                k: {"n": len(v), "p50": p(v, 50), "p99": p(v, 99)} for k, v in sorted(self.latency_ms.items())
            },
        }


def seed_day(db: Path, start_utc: float, period_s: float) -> int:
    """Rows of `PAGE_DAY` at `period_s` from its UTC midnight up to `start_utc` (the page's 'today'): PV by
    day with cloud steps, a night charge, the SOC following the battery. Returns the rows written."""
    day0 = dt.datetime.combine(PAGE_DAY, dt.time(0), dt.UTC).timestamp()
    t = np.arange(day0, start_utc - 1e-6, period_s)
    hour = (t - day0) / 3600.0
    pv = np.clip(5000.0 * np.sin((hour - 8.0) / 9.0 * np.pi), 0.0, None) * (
        1.0 - 0.6 * (np.sin(hour * 9.0) > 0.7)
    )
    load = 900.0 + 300.0 * np.sin(hour / 24.0 * 2 * np.pi)
    night = (hour >= 2.0) & (hour < 6.0)
    bat = np.where(night, -2700.0, np.clip(load - pv, -5000.0, 5000.0))
    soc = np.clip(0.3 + np.cumsum(-bat) * period_s / 3600.0 / 120_000.0, 0.2, 0.7)
    with TelemetryWriter(db, retention_days=None, batch_rows=10_000) as writer:
        for i in range(t.size):
            writer.append(CycleRecord(
                t_utc=float(t[i]), pv_w=float(pv[i]), load_w=float(load[i]),
                grid_w=float(load[i] - pv[i] - bat[i]), battery_cmd_w=float(bat[i]), battery_w=float(bat[i]),
                soc=float(soc[i]),
                mode="night-charge" if night[i] else "scm", reason="none", cycle_ms=3.0,
                ramp_violation=bool(i % 97 == 0 and pv[i] > 0),
            ))  # fmt: skip
        if not writer.flush(timeout_s=120.0):
            raise BenchError("could not write the day of telemetry rows")
    return int(t.size)


# --- one run ---------------------------------------------------------------------------------------------


def _first_cycle_seen(log_path: Path) -> bool:
    """The daemon logs `daemon_started` just before its first cycle."""
    with contextlib.suppress(OSError):
        return b'"daemon_started"' in log_path.read_bytes()
    return False


def run_period(
    config_path: str | None,
    period_s: float,
    cycles: int,
    out: Path,
    warmup: int = 1,
    daemon_python: str | None = None,
    *,
    page: PageLoad | None = None,
    with_page: bool = False,
) -> dict[str, Any]:
    """Plant + daemon at `period_s` for `cycles` cycles in folder `out`; the figures of the run.

    Latency and jitter percentiles leave out the first `warmup` cycles (the first one opens the Modbus
    connections); `first_cycle_ms` reports the first on its own. Overruns count every cycle. `with_page`:
    the endpoint on and a day of rows in the telemetry (`seed_day`); `page`: read by a `PagePoller` too.
    `daemon_python`: the interpreter of another environment to run the daemon with (a daemon-only install).
    """
    from simulator.profiles import demo_weather_path, read_weather_file

    base = load_config(config_path)
    start = dt.datetime.fromisoformat(DEFAULT_START)
    spec = HilSpec(
        config_path=config_path,
        clock="realtime",
        strategy=base.setpoints.strategy,
        start=start,
        hours=cycles * period_s / 3600.0,
        out=out,
    )
    out.mkdir(parents=True, exist_ok=True)
    site = base.site
    weather = read_weather_file(demo_weather_path())
    document = ipma_daily_document(weather, base.forecast.location_id, site.latitude_deg, site.longitude_deg)
    with IpmaServer() as ipma:
        ipma.daily(document, location_id=base.forecast.location_id)
        plant_log, daemon_log = out / "plant.log", out / "daemon.log"
        plant_doc = run_config(base, spec, ipma.base_url)
        plant_doc["setpoints"]["control_period_s"] = period_s
        plant_args = ["--clock", "realtime", "--start", start.isoformat()]
        with plant_process(plant_doc, out, plant_args, plant_log) as (plant, ports):
            doc = run_config(base, spec, ipma.base_url, ports)
            doc["setpoints"]["control_period_s"] = period_s
            clock = ["--clock", "realtime"]
            run_start = None
            seeded = 0
            if with_page:
                from simulator.hil import free_port

                doc["observability"]["metrics_port"] = free_port()
                midnight = dt.datetime.combine(
                    PAGE_DAY + dt.timedelta(days=1), dt.time(0), dt.UTC
                ).timestamp()
                run_start = midnight - (cycles + 30) * period_s - 60.0
                seeded = seed_day(out / "telemetry.sqlite", run_start, period_s)
                clock = [
                    "--clock",
                    "accelerated:1",
                    "--start",
                    dt.datetime.fromtimestamp(run_start, dt.UTC).isoformat(),
                ]
            cfg_path = out / "bench-config.yaml"
            cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
            cfg = load_config(cfg_path)  # validates the derived configuration
            wait_for_plant(plant, f"http://127.0.0.1:{cfg.plant.control_port}", plant_log)
            daemon_cmd = cli_command("run", "--config", str(cfg_path), *clock, "--max-cycles", str(cycles))
            if daemon_python is not None:
                daemon_cmd[0] = daemon_python
            poller = None
            with run_process(daemon_cmd, daemon_log) as daemon, contextlib.ExitStack() as reading:
                sampler = ProcSampler(daemon.pid)
                deadline = time.monotonic() + START_TIMEOUT_S
                while daemon.poll() is None and not _first_cycle_seen(daemon_log):
                    if time.monotonic() > deadline:
                        raise BenchError(f"the daemon did not start within {START_TIMEOUT_S:g} s")
                    time.sleep(0.05)
                if page is not None:
                    url = f"http://127.0.0.1:{cfg.observability.metrics_port}"
                    poller = reading.enter_context(PagePoller(url, page))
                wall0 = time.monotonic()
                while daemon.poll() is None:
                    sampler.sample()
                    if plant.poll() is not None:
                        raise BenchError(f"the plant died during the run (code {plant.returncode})")
                    time.sleep(SAMPLE_EVERY_S)
                wall_s = time.monotonic() - wall0
                reading.close()  # the page's reader stops with the daemon (no failed requests at its exit)
                if daemon.returncode != 0:
                    tail = daemon_log.read_text(encoding="utf-8", errors="replace")[-3000:]
                    raise BenchError(f"the daemon exited with code {daemon.returncode}:\n{tail}")

    tel = read_cycles(out / "telemetry.sqlite", start=run_start, columns=["cycle_ms"])
    summary = json.loads((out / "daemon-data" / "run-summary.json").read_text(encoding="utf-8"))
    jitter = start_jitter_ms(tel["t_utc"], period_s)
    steady = slice(min(warmup, max(0, tel["t_utc"].size - 1)), None)
    cpu_all = sampler.cpu_pct()
    cpu = sampler.cpu_pct(float(tel["t_utc"][steady.start])) if tel["t_utc"].size else None
    return {
        "bench": "control_loop",
        "period_s": period_s,
        "cycles": int(summary["cycles"]),
        "telemetry_rows": int(tel["t_utc"].size),
        "warmup_cycles": steady.start,
        "first_cycle_ms": _max(tel["cycle_ms"][:1]),
        "cycle_p50_ms": _pct(tel["cycle_ms"][steady], 50),
        "cycle_p99_ms": _pct(tel["cycle_ms"][steady], 99),
        "cycle_max_ms": _max(tel["cycle_ms"][steady]),
        "jitter_p99_ms": _pct(jitter[steady], 99),
        "jitter_max_ms": _max(jitter[steady]),
        "overruns": int(summary["overruns"]),
        "cpu_pct": _round2(cpu),
        "cpu_pct_with_warmup": _round2(cpu_all),
        "rss_mb": _mb(sampler.mem_last.get("VmRSS")),
        "rss_peak_mb": _mb(sampler.mem_last.get("VmHWM")),
        "faults": summary.get("faults", {}),
        "wall_s": round(wall_s, 1),
        **(
            {"page": poller.figures() if poller else False, "telemetry_rows_today": seeded}
            if with_page
            else {}
        ),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config", metavar="FILE", help="site configuration YAML (default: embedded defaults)"
    )
    parser.add_argument("--cycles-slow", type=int, default=60, metavar="N", help="cycles at 2 s (default 60)")
    parser.add_argument(
        "--cycles-fast", type=int, default=10_000, metavar="N", help="cycles at 0.1 s (default 10000)"
    )
    parser.add_argument(
        "--warmup", type=int, default=1, metavar="N", help="first cycles left out of the percentiles (1)"
    )
    parser.add_argument("--quick", action="store_true", help="15 cycles at 2 s and 600 at 0.1 s")
    parser.add_argument("--only", choices=["slow", "fast"], help="run one period only")
    parser.add_argument("--keep", metavar="DIR", help="keep the run folders (logs, telemetry) under DIR")
    parser.add_argument(
        "--plan",
        action="store_true",
        help="strategy scm-rr-plan on config/examples/tariff-pt-bi-daily.yaml (ipma-class, a plan every "
        "5 min, the first at start): the loop while the planner solves beside it (instead of --config)",
    )
    parser.add_argument(
        "--page",
        action="store_true",
        help="the live page's cost: 2 s period twice, without and with the page read (see above)",
    )
    parser.add_argument(
        "--page-clients", type=int, default=1, metavar="N", help="browsers reading the page (1)"
    )
    parser.add_argument(
        "--page-reload", action="store_true", help="each client reloads the whole page every 2 s"
    )
    args = parser.parse_args(argv)
    slow, fast = (15, 600) if args.quick else (args.cycles_slow, args.cycles_fast)
    if slow < 2 or fast < 2:
        parser.error("each run needs at least 2 cycles")
    if args.warmup < 0:
        parser.error("--warmup must not be negative")
    runs = [(SLOW_PERIOD_S, slow, "slow"), (FAST_PERIOD_S, fast, "fast")]
    code = 0
    with contextlib.ExitStack() as stack:
        root = Path(args.keep) if args.keep else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        if args.plan:
            args.config = str(plan_config(root))
        if args.page:
            return page_runs(args, root, slow)
        for period, cycles, name in runs:
            if args.only not in (None, name):
                continue
            try:
                result = run_period(args.config, period, cycles, root / f"period-{period:g}s", args.warmup)
            except (BenchError, HilError, ConfigError) as exc:
                print(f"control_loop: period {period:g} s: {exc}", file=sys.stderr)
                code = 1
                continue
            print(json.dumps(result), flush=True)
    return code


def plan_config(root: Path) -> Path:
    """The `--plan` configuration: the bi-horário example under scm-rr-plan, planned every 5 min."""
    doc = yaml.safe_load(
        (ROOT / "config" / "examples" / "tariff-pt-bi-daily.yaml").read_text(encoding="utf-8")
    )
    doc.setdefault("setpoints", {}).update(
        {"strategy": "scm-rr-plan", "plan": {"forecast": "ipma-class", "replan_min": 5}}
    )
    root.mkdir(parents=True, exist_ok=True)
    path = root / "plan-config.yaml"
    path.write_text(yaml.safe_dump(doc, allow_unicode=True), encoding="utf-8")
    return path


def page_runs(args: argparse.Namespace, root: Path, cycles: int) -> int:
    """The 2 s period without, then with the page read; both lines and their ratio."""
    load = PageLoad(clients=max(1, args.page_clients), reload=args.page_reload)
    p99: list[float | None] = []
    for name, reading in (("without", None), ("with", load)):
        try:
            result = run_period(args.config, SLOW_PERIOD_S, cycles, root / f"page-{name}", args.warmup,
                                page=reading, with_page=True)  # fmt: skip
        except (BenchError, HilError, ConfigError) as exc:
            print(f"control_loop: page {name}: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(result), flush=True)
        p99.append(result["cycle_p99_ms"])
    without, with_page = p99
    ratio = None if not without or with_page is None else round(with_page / without, 3)
    print(json.dumps({"bench": "control_loop_page", "period_s": SLOW_PERIOD_S, "cycles": cycles,
                      "cycle_p99_ms_without": without, "cycle_p99_ms_with": with_page, "p99_ratio": ratio,
                      "target_ratio": 1.1}), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
