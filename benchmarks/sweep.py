"""Benchmark: `vrfb-ems sweep` throughput, cases per second on 1 worker and on every core, and the scaling
efficiency (cases/s on N workers / (N x cases/s on one)).

The sweep is `--cases` cases (default 8) of the synthetic 1-min PV power of `simulate_year.py`, a
quarter of a year each (2019-01-01 .. 2019-04-01, 3.9 M steps at 2 s), strategy SCM+RR with the oracle's
forecast, the battery size varied; each case reads its CSV, makes the oracle's pass and simulates (no
time series, no plots). Each worker count runs `vrfb-ems sweep --workers N --no-plots` as a process of
its own in a fresh folder; its wall time includes the command's start and its pool's (the fork server's
imports), the same for one worker as for several. One JSON line per worker count, then the efficiency:
{"bench": "sweep", "workers": 1, "cases": 8, "wall_s": ..., "cases_per_s": ...}
{"bench": "sweep", "workers": 2, "cases": 8, "wall_s": ..., "cases_per_s": ...}
{"bench": "sweep_scaling", "workers": 2, "efficiency": ..., "cpu_count": 2}
The results of the runs are checked to be the same.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simulate_year import write_year_csv


def sweep_file(folder: Path, csv: Path, cases: int) -> Path:
    sizes = [20_000 + 5_000 * i for i in range(cases)]
    path = folder / "sweep.yaml"
    path.write_text(
        f"base: {{pv: {csv.name}, weather: oracle, strategy: scm-rr, "
        f'start: "2019-01-01T00:00:00+00:00", end: "2019-04-01T00:00:00+00:00"}}\n'
        f"grid: {{battery.capacity_wh: {sizes}}}\n",
        encoding="utf-8",
    )
    return path


def run(path: Path, out: Path, workers: int) -> tuple[float, list[dict[str, object]]]:
    """`vrfb-ems sweep` on `workers` local processes, as a process of its own (its start, the pool's
    fork server and workers, the cases, the table): wall time and the rows (less their timings)."""
    import pyarrow.parquet as pq

    cmd = [sys.executable, "-m", "controller.cli", "sweep", str(path), "--out", str(out), "--workers",
           str(workers), "--no-plots"]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    table = pq.read_table(out / "results.parquet")
    assert set(table.column("status").to_pylist()) == {"ok"}, "a case failed"
    return wall, table.drop_columns(["wall_s", "engine_s"]).to_pylist()


def main() -> None:
    parser = argparse.ArgumentParser(description="sweep throughput on 1 and N workers")
    parser.add_argument("--cases", type=int, default=8, help="cases in the sweep (default: 8)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="N (default: the CPUs)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-bench-") as tmp:
        folder = Path(tmp)
        csv = folder / "pv-1y.csv"
        write_year_csv(csv, 1)
        path = sweep_file(folder, csv, args.cases)
        rates = {}
        seen = None
        for workers in sorted({1, args.workers}):
            wall, rows = run(path, folder / f"out-{workers}", workers)
            assert seen is None or rows == seen, "the results depend on the number of workers"
            seen = rows
            rates[workers] = args.cases / wall
            line = {"bench": "sweep", "workers": workers, "cases": args.cases, "wall_s": round(wall, 2),
                    "cases_per_s": round(rates[workers], 3)}  # fmt: skip
            print(json.dumps(line), flush=True)
        n = args.workers
        efficiency = rates[n] / (n * rates[1])
        print(json.dumps({"bench": "sweep_scaling", "workers": n, "efficiency": round(efficiency, 3),
                          "cpu_count": os.cpu_count()}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
