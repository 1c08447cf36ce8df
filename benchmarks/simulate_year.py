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
"""

from __future__ import annotations

import datetime as dt
import json
import resource
import time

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


def main() -> None:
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
