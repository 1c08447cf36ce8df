"""`vrfb-ems simulate` on the demo week: kpis.json's counts under every definition are those of a count
written here, from the time series the run wrote (what the world sees), with nothing of the project's
ramp code."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from controller.cli import main

STRATEGIES = ("scm", "scm-rr", "scm-rr-wf")
NAMEPLATE_W, LIMIT_PCT = 6740.0, 10.0


def independent_counts(x: np.ndarray, dt_s: float) -> dict[str, Any]:
    """Every definition of one series, counted directly on the samples (a hair of slack at the limit:
    the file holds 32-bit floats)."""
    n = round(60.0 / dt_s)
    per_minute_w = LIMIT_PCT / 100.0 * NAMEPLATE_W * (1.0 - 1e-9)

    def interval(y: np.ndarray) -> int:
        means = y[: y.size // n * n].reshape(-1, n).mean(axis=1)
        return int((np.abs(np.diff(means)) >= per_minute_w).sum())

    bad = np.flatnonzero(np.abs(x[n:] - x[:-n]) >= per_minute_w)
    return {
        "per_sample": int((np.abs(np.diff(x)) >= per_minute_w * dt_s / 60.0).sum()),
        "interval_average": interval(x),
        "interval_average_worst": max(interval(x[k:]) for k in range(n)),
        "sliding_window": {
            "samples": int(bad.size),
            "events": 0 if bad.size == 0 else 1 + int((np.diff(bad) >= n).sum()),
        },
        "largest_step_w": float(np.abs(np.diff(x)).max()),
        "max_w": float(x.max()),
        "min_w": float(x.min()),
    }


def simulate(out: Path, *args: str) -> dict[str, Any]:
    assert main(["simulate", "--no-plots", "--out", str(out), *args]) == 0
    doc: dict[str, Any] = json.loads((out / "kpis.json").read_text(encoding="utf-8"))
    return doc


@pytest.mark.slow
def test_the_demo_weeks_counts_are_those_of_an_independent_count_of_its_time_series(tmp_path: Path) -> None:
    doc = simulate(tmp_path / "demo")
    for name in STRATEGIES:
        ramps = doc[name]["ramps"]
        assert ramps["definition"] == "sliding-window", "the outcome counts any 60 s by default"
        table = pq.read_table(tmp_path / "demo" / f"timeseries-{name}.parquet",
                              columns=["t_utc", "pv_w", "battery_w", "grid_w"])  # fmt: skip
        d = {c: np.asarray(table.column(c).to_numpy(), dtype=np.float64) for c in table.column_names}
        dt_s = float(np.median(np.diff(d["t_utc"])))
        seen = {"pv": d["pv_w"], "grid": d["grid_w"], "output": d["pv_w"] + d["battery_w"]}
        for series, x in seen.items():
            got, expected = dict(ramps["series"][series]), independent_counts(x, dt_s)
            for extreme in ("largest_step_w", "max_w", "min_w"):  # the file holds 32-bit floats
                assert got.pop(extreme) == pytest.approx(expected.pop(extreme), abs=0.2), (name, extreme)
            assert got.pop("window_s") == 60.0
            assert got == expected, (name, series)
        grid = ramps["series"]["grid"]["sliding_window"]
        assert ramps["grid_violations"] == grid["samples"]
        assert ramps["original"] == ramps["series"]["pv"]["sliding_window"]["samples"]
        causes = ramps["causes"]
        assert sum(causes["samples"].values()) == grid["samples"], name
        assert sum(causes["events"].values()) == grid["events"], name
    for name in ("scm-rr", "scm-rr-wf"):  # what the limiter leaves: the loop's measure-then-act delay alone
        causes = doc[name]["ramps"]["causes"]
        assert causes["samples"]["delay"] == sum(causes["samples"].values()) > 0, (name, causes)
    scm = doc["scm"]["ramps"]["causes"]["samples"]
    assert scm["soc-limit"] > 0 and scm["controller"] > 0, "plain SCM empties the battery and holds no ramp"


@pytest.mark.slow
def test_with_the_ideal_response_the_limiter_leaves_no_violation_over_any_60_s(tmp_path: Path) -> None:
    doc = simulate(tmp_path / "ideal", "--response", "ideal", "--timeseries", "none")
    for name in ("scm-rr", "scm-rr-wf"):
        grid = doc[name]["ramps"]["series"]["grid"]
        assert grid["sliding_window"] == {"samples": 0, "events": 0} and grid["interval_average_worst"] == 0
    assert doc["scm"]["ramps"]["causes"]["samples"]["delay"] == 0, "nothing lags an ideal battery"
