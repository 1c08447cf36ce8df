#!/usr/bin/env python3
"""What the control period buys at the grid: the ramp violations a utility's meter counts (the change over
any 60 s window) at 2 s, 1 s, 0.5 s and 0.2 s, on the demo week (SCM+RR+WF) and the HOPE Melpitz hour of
1 s irradiance (sensor_2, SCM+RR), for the real loop's lagged response and for the physical floor: the
`oracle` response, a controller that sees the coming sample (no measurement delay) with the same inverter
lag, limits and battery.

    python benchmarks/ramp_periods.py                 # every period, both datasets (a minute or two)
    python benchmarks/ramp_periods.py --periods 2,1   # some periods only

One JSON line per run: the violating samples and events of the grid exchange and of raw PV (sliding 60 s,
counted here on the written time series, apart from the project's KPI code), their share, the largest
one-step change of the grid, of PV and of the net load, and the self-sufficiency ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import yaml

ROOT = Path(__file__).resolve().parents[1]
MELPITZ = ROOT / "tests" / "data" / "hope_melpitz_2013-09-08_1s_ghi.csv"
LIMIT_PCT, NAMEPLATE_W, WINDOW_S = 10.0, 6740.0, 60.0


def sliding(x: np.ndarray, n: int, limit_w: float) -> tuple[int, int]:
    """Samples t with |x(t) - x(t - n steps)| >= limit, and events (runs closer than n steps are one)."""
    if len(x) <= n:
        return 0, 0
    bad = np.flatnonzero(np.abs(x[n:] - x[:-n]) >= limit_w)
    return int(bad.size), 0 if bad.size == 0 else 1 + int((np.diff(bad) >= n).sum())


def run(dataset: str, period_s: float, response: str, out: Path) -> dict[str, object]:
    doc: dict[str, object] = {}
    args = ["--strategy", "scm-rr-wf"]
    if dataset == "melpitz":
        doc = yaml.safe_load((ROOT / "config" / "examples" / "melpitz-hope.yaml").read_text(encoding="utf-8"))
        args = ["--pv", str(MELPITZ), "--pv-column", "sensor_2", "--pv-kind", "irradiance",
                "--weather", "oracle", "--strategy", "scm-rr"]  # fmt: skip
    doc.setdefault("setpoints", {})["control_period_s"] = period_s  # type: ignore[index]
    cfg = out / f"{dataset}-{period_s:g}.yaml"
    cfg.write_text(yaml.safe_dump(doc), encoding="utf-8")
    folder = out / f"{dataset}-{period_s:g}-{response}"
    cmd = [sys.executable, "-m", "controller.cli", "simulate", "--config", str(cfg), *args,
           "--response", response, "--no-plots", "--timeseries", "parquet", "--out", str(folder)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    (series,) = folder.glob("timeseries-*.parquet")
    t = pq.read_table(series, columns=["pv_w", "load_w", "grid_w"]).to_pydict()
    pv, load, grid = (np.asarray(t[c], dtype=float) for c in ("pv_w", "load_w", "grid_w"))
    n = round(WINDOW_S / period_s)
    limit = LIMIT_PCT / 100.0 * NAMEPLATE_W * WINDOW_S / 60.0
    g, ge = sliding(grid, n, limit)
    p, pe = sliding(pv, n, limit)
    kpis = json.loads((folder / "kpis.json").read_text(encoding="utf-8"))
    (strategy,) = kpis
    return {
        "bench": "ramp_periods", "dataset": dataset, "strategy": strategy, "period_s": period_s,
        "response": response, "grid_sliding_samples": g, "grid_sliding_events": ge, "pv_sliding_samples": p,
        "pv_sliding_events": pe, "grid_share_of_pv": round(g / p, 4) if p else None,
        "largest_step_w": {"grid": round(float(np.abs(np.diff(grid)).max()), 1),
                           "pv": round(float(np.abs(np.diff(pv)).max()), 1),
                           "net_load": round(float(np.abs(np.diff(load - pv)).max()), 1)},
        "SSR": round(float(kpis[strategy]["SSR"]), 5),
    }  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--periods", default="2,1,0.5,0.2", help="control periods [s], comma-separated")
    parser.add_argument("--datasets", default="demo,melpitz", help="demo, melpitz, comma-separated")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-ramp-periods-") as tmp:
        for dataset in args.datasets.split(","):
            for period in (float(p) for p in args.periods.split(",")):
                for response in ("lagged", "oracle"):
                    print(json.dumps(run(dataset, period, response, Path(tmp))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
