"""Benchmark: one year at the 2 s period (15,768,000 steps) per strategy, decision core + full VRFB model.

Every strategy runs with each battery response (lagged, the default, and ideal) and each ramp-control
method of the ramp strategies (limiter, the default, and paper), `RUNS` times. Prints one JSON line per
configuration:
{"bench": "simulate_year", "strategy": "scm-rr", "ramp_method": "limiter", "response": "lagged",
 "steps": 15768000, "runs": 3, "wall_s": [...], "steps_per_s": <best run>, "steps_per_s_median": ...,
 "peak_rss_mb": ...}

The year is the embedded demo week repeated (its weather is cycled too). Before timing, the compiled
loop is warmed up on a short run (numba's one-off compilation or cache load is not the simulation) and
one full-size run touches the memory the outputs need: on a virtual machine the first touch of fresh
memory can cost more than the simulation (1.5 s for 400 MB seen here, 0.08 s the second time). The
best of the runs is the code's figure; the median shows the machine's noise.

Then the end to end (`--only end-to-end`): `vrfb-ems simulate` as a process of its own, default
outputs, on a year of 1-min PV power in a CSV file (525,600 rows, synthesised in a temporary folder from
the demo week: its 2-s PV averaged over each minute, repeated), then on ten such years. One line each:
{"bench": "simulate_end_to_end", "years": 1, "input_rows": 525600, "steps": 15768000, "runs": 3,
 "wall_s": ..., "engine_s": ..., "loop_s": ..., "wall_over_engine": ..., "cpu_s": ...,
 "cpu_over_cores_s": ..., "peak_rss_mb": ..., "output_mb": ..., "timeseries_mb_per_strategy": {...}}
wall_s is the process's, start to exit (imports, reading, the oracle's pass over the PV, simulation,
writing, plots); engine_s the compiled loop's own time summed over the runs; loop_s the streamed loop
(simulation, KPIs, time series handed to the writer thread); cpu_s the process's CPU time (user +
system, every thread), and cpu_over_cores_s that over the machine's cores: the shortest wall the same
work could take with every core busy all the time; peak_rss_mb the process's high-water mark (VmHWM,
read every 20 ms).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from config import Strategy, load_config
from simulator.engine import CloudyDays, Response, simulate
from simulator.profiles import Profiles, demo_weather_path, demo_week, read_weather_file

YEAR_STEPS = 365 * 43_200
RUNS = 3


def year_profiles() -> tuple[Profiles, CloudyDays]:
    week = demo_week(2.0)
    reps = -(-YEAR_STEPS // len(week.t_utc))
    pv = np.tile(week.pv_w, reps)[:YEAR_STEPS]
    load = np.tile(week.load_w, reps)[:YEAR_STEPS]
    t = week.t_utc[0] + 2.0 * np.arange(YEAR_STEPS, dtype=np.float64)
    weather = read_weather_file(demo_weather_path())
    cfg = load_config()
    days = sorted(weather)
    start = dt.datetime.fromtimestamp(float(t[0]), tz=dt.UTC).date()
    cloudy = {
        start + dt.timedelta(days=i): weather[days[i % len(days)]] in cfg.setpoints.cloudy_weather_types
        for i in range(366)
    }
    profiles = Profiles(
        t_utc=t, period_s=2.0, pv_w=pv, load_w=load, pv_source="demo week x 52", load_source=week.load_source
    )
    return profiles, CloudyDays(source="demo weather, cycled", cloudy=cloudy)


def write_year_csv(path: Path, years: int = 1) -> int:
    """A CSV of `years` x 525,600 minutes of PV power [W] from 2019-01-01 UTC: the demo week's 2-s PV
    averaged over each minute, repeated. Returns the rows written."""
    week = demo_week(2.0)
    minute = week.pv_w[: len(week.pv_w) // 30 * 30].reshape(-1, 30).mean(axis=1)
    n = 525_600 * years
    values = np.tile(minute, -(-n // len(minute)))[:n]
    start = np.datetime64("2019-01-01T00:00:00")
    with path.open("w", encoding="ascii") as fh:
        fh.write("timestamp_utc,pv_w\n")
        for a in range(0, n, 200_000):
            b = min(n, a + 200_000)
            stamps = np.datetime_as_string(start + np.arange(a, b).astype("timedelta64[m]"), unit="s")
            fh.write("".join(f"{s}Z,{v:.1f}\n" for s, v in zip(stamps, values[a:b], strict=True)))
    return n


STATUS = re.compile(r"([\d,]+) steps of [\d.]+ s x (\d+) runs in ([\d.]+) s \(engine ([\d.]+) s\)")


def _watch_hwm(pid: int, peak_kb: list[int], done: threading.Event) -> None:
    """The process's peak RSS (VmHWM, Linux) until it exits, read every 20 ms. Not its rusage: a child's
    ru_maxrss starts from the RSS of the parent it was forked from (here, a year of profiles)."""
    path = Path(f"/proc/{pid}/status")
    while not done.is_set():
        try:
            if b"controller.cli" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                time.sleep(0.005)  # not yet the command: the fork before its exec shares our memory
                continue
            text = path.read_text()
        except OSError:
            return
        found = re.search(r"VmHWM:\s+(\d+) kB", text)
        if found is None:  # a zombie: exited, not yet reaped
            return
        peak_kb[0] = max(peak_kb[0], int(found[1]))
        time.sleep(0.02)


def end_to_end(years: int, folder: Path) -> dict[str, object]:
    """`vrfb-ems simulate --pv <years of 1-min power>` with the default outputs, as a process of its own."""
    csv = folder / f"pv-{years}y.csv"
    rows = write_year_csv(csv, years)
    out = folder / f"out-{years}y"
    cmd = [sys.executable, "-m", "controller.cli", "simulate", "--pv", str(csv), "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    peak_kb, done = [0], threading.Event()
    watcher = threading.Thread(target=_watch_hwm, args=(proc.pid, peak_kb, done), daemon=True)
    watcher.start()
    stdout, _ = proc.communicate()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the child, reaped by communicate
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    done.set()
    watcher.join()
    text = stdout.decode()
    if proc.returncode != 0:
        raise SystemExit(f"simulate failed ({proc.returncode}): {text.strip()[-500:]}")
    found = STATUS.search(text)
    if found is None:
        raise SystemExit(f"unexpected output of simulate: {text.strip()[-300:]}")
    steps, runs = int(found[1].replace(",", "")), int(found[2])
    loop_s, engine_s = float(found[3]), float(found[4])
    sizes = {p.name: p.stat().st_size for p in out.iterdir()}
    per_strategy = {name.removeprefix("timeseries-").split(".")[0]: round(b / 1e6, 1)
                    for name, b in sizes.items() if name.startswith("timeseries-")}  # fmt: skip
    for name in sizes:
        (out / name).unlink()
    csv.unlink()
    return {
        "bench": "simulate_end_to_end", "years": years, "input_rows": rows, "steps": steps, "runs": runs,
        "wall_s": round(wall, 2), "engine_s": engine_s, "loop_s": loop_s,
        "wall_over_engine": round(wall / engine_s, 2), "cpu_s": round(cpu, 2),
        "cpu_over_cores_s": round(cpu / (os.cpu_count() or 1), 2),
        "peak_rss_mb": round(peak_kb[0] / 1024.0, 1), "output_mb": round(sum(sizes.values()) / 1e6, 1),
        "timeseries_mb_per_strategy": per_strategy,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description="one simulated year: the engine, then end to end")
    parser.add_argument("--only", choices=["engine", "end-to-end"], help="one part (default: both)")
    parser.add_argument(
        "--years", type=int, nargs="*", default=[1, 10], help="end-to-end periods [years] (default: 1 10)"
    )
    args = parser.parse_args()
    if args.only != "end-to-end":
        engine()
    if args.only != "engine":
        with tempfile.TemporaryDirectory(prefix="vrfb-ems-bench-") as folder:
            for years in args.years:
                print(json.dumps(end_to_end(years, Path(folder))), flush=True)


def engine() -> None:
    cfg = load_config()
    profiles, forecast = year_profiles()
    warm = Profiles(
        t_utc=profiles.t_utc[:1000], period_s=2.0, pv_w=profiles.pv_w[:1000], load_w=profiles.load_w[:1000],
        pv_source="", load_source="",
    )  # fmt: skip
    simulate(cfg, profiles, Strategy.SCM, forecast)  # the memory high-water mark, untimed
    for kind in ("lagged", "ideal"):
        response = Response.for_site(cfg, kind)
        for strategy in Strategy:
            for method in ("limiter", "paper") if strategy != Strategy.SCM else ("-",):
                run_cfg = cfg
                if method != "-":
                    rc = cfg.setpoints.ramp_control.model_copy(update={"method": method})
                    sp = cfg.setpoints.model_copy(update={"ramp_control": rc})
                    run_cfg = cfg.model_copy(update={"setpoints": sp})
                simulate(run_cfg, warm, strategy, forecast, response=response)
                walls = []
                for _ in range(RUNS):
                    t0 = time.perf_counter()
                    result = simulate(run_cfg, profiles, strategy, forecast, response=response)
                    walls.append(time.perf_counter() - t0)
                    steps = len(result.t_utc)
                    del result
                rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
                line = {
                    "bench": "simulate_year",
                    "strategy": strategy.value,
                    "ramp_method": None if method == "-" else method,
                    "response": kind,
                    "steps": steps,
                    "runs": RUNS,
                    "wall_s": [round(w, 3) for w in walls],
                    "steps_per_s": round(steps / min(walls)),
                    "steps_per_s_median": round(steps / float(np.median(walls))),
                    "peak_rss_mb": round(rss_mb, 1),
                }
                print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
