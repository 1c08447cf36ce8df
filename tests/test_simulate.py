"""`vrfb-ems simulate` and `vrfb-ems ramps` end to end: the acceptance properties of the core issue on the
embedded demo week and on real measured irradiance, and the files each run writes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from config import Strategy, load_config
from controller import core, ramps
from controller.cli import main
from simulator.engine import CloudyDays, simulate
from simulator.profiles import Profiles, demo_weather_path, read_weather_file

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
PAYERNE = ROOT / "config" / "examples" / "payerne-bsrn.yaml"
MELPITZ = ROOT / "config" / "examples" / "melpitz-hope.yaml"
STRATEGIES = ("scm", "scm-rr", "scm-rr-wf")


def _kpis(out: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((out / "kpis.json").read_text(encoding="utf-8"))
    return doc


def _check_energy_properties(doc: dict[str, Any]) -> None:
    """The energy identities the paper's Table 4 shows, which any run must keep."""
    for k in doc.values():
        e = k["energy_wh"]
        sources = e["E_pv"] + e["E_from_grid"] + e["E_from_battery"]
        sinks = e["E_load"] + e["E_to_grid"] + e["E_to_battery"]
        assert abs(sources - sinks) <= 1e-3 * e["E_load"]  # the AC balance closes within 0.1 % of the load
        assert k["GRF"] == pytest.approx(k["FGU"] + k["TGU"], rel=1e-9)
        assert k["EG"] == pytest.approx(k["FGU"] / k["GRF"], rel=1e-9)
        r = k["ramps"]
        assert (
            r["controlled"] + r["infeasible"] <= r["original"]
        )  # what no battery could hold reached the grid
        for name in ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU", "CRR", "CRR_commanded"):
            assert -1e-9 <= k[name] <= 1.0 + 1e-9, name  # fractions, up to rounding


def _check_the_limiter(ideal: dict[str, Any], lagged_60s: dict[str, Any]) -> None:
    """Issue 7's acceptance, on the grid exchange: with the ideal response the limiter leaves at most 2 % of
    the raw-PV violations to the grid (SCM+RR+WF), SCM+RR no more than SCM, at an SCR within 2 points of
    SCM's; with the real loop's lagged response, on 60 s interval averages, at most 10 %."""
    scm, rr, wf = (ideal[s] for s in ("scm", "scm-rr-limiter", "scm-rr-wf-limiter"))
    assert wf["ramps"]["grid_violations"] <= 0.02 * wf["ramps"]["original"]
    assert rr["ramps"]["grid_violations"] <= scm["ramps"]["grid_violations"]
    for k in (rr, wf):
        assert abs(k["SCR"] - scm["SCR"]) <= 0.02
    wf60 = lagged_60s["scm-rr-wf"]["ramps"]
    assert wf60["definition"] == "interval-average" and wf60["original"] > 0
    assert wf60["grid_violations"] <= 0.10 * wf60["original"]
    assert lagged_60s["scm-rr"]["ramps"]["grid_violations"] <= lagged_60s["scm"]["ramps"]["grid_violations"]


def _simulate(out: Path, *args: str) -> dict[str, Any]:
    assert main(["simulate", "--timeseries", "none", "--no-plots", "--out", str(out), *args]) == 0
    return _kpis(out)


def test_the_demo_week_keeps_the_papers_properties(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    assert main(["simulate", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "SCM+RR+WF" in table and "CRR_commanded" in table and "grid exchange" in table
    assert "battery response: lagged" in table
    doc = _kpis(out)
    assert set(STRATEGIES) == doc.keys()
    _check_energy_properties(doc)
    # night charging only before the days the weather file forecasts cloudy
    cloudy_ids = load_config().setpoints.cloudy_weather_types
    weather = read_weather_file(demo_weather_path())
    cloudy_days = sorted(d.isoformat() for d, t in weather.items() if t in cloudy_ids)
    assert doc["scm-rr-wf"]["meta"]["nights_charged"] == cloudy_days
    assert doc["scm"]["meta"]["nights_charged"] == doc["scm-rr"]["meta"]["nights_charged"] == []
    for name in ("soc.png", "ramps.png", "kpis.png"):
        assert (out / name).stat().st_size > 10_000
    series = pq.read_table(out / "timeseries-scm-rr.parquet")
    assert series.num_rows == 7 * 43_200
    assert {"t_utc", "pv_w", "load_w", "grid_w", "battery_cmd_w", "battery_w", "soc", "mode"} <= set(
        series.column_names
    )
    grid = series.column("grid_w").to_numpy()
    assert doc["scm-rr"]["ramps"]["grid_violations"] == ramps.count_violations(
        grid, 2.0, 6740.0, 10.0, "sliding-window"
    )  # the outcome's default definition


def test_the_limiter_controls_the_ramps_the_grid_sees_on_the_demo_week(tmp_path: Path) -> None:
    ideal = _simulate(tmp_path / "ideal", "--response", "ideal", "--ramp-method", "limiter,paper")
    _check_energy_properties(ideal)
    lagged = _simulate(tmp_path / "lagged", "--ramp-definition", "interval-average")
    _check_the_limiter(ideal, lagged)
    # the paper's flowchart is kept as it was: its commanded count reproduces the earlier figures exactly
    assert ideal["scm-rr-paper"]["CRR_commanded"] == pytest.approx(7048 / 9508, abs=1e-9)
    assert ideal["scm-rr-wf-paper"]["CRR_commanded"] == pytest.approx(8077 / 9508, abs=1e-9)
    # ... and it adds to the ramps the grid sees, which is what the limiter mends
    assert ideal["scm-rr-paper"]["ramps"]["grid_violations"] > ideal["scm"]["ramps"]["grid_violations"]


def test_real_irradiance_converted_with_pvlib_keeps_the_properties(tmp_path: Path) -> None:
    inputs = [
        "--config", str(PAYERNE), "--pv", str(DATA / "bsrn_payerne_2016-06_1min.csv"),
        "--pv-column", "ghi", "--pv-kind", "irradiance", "--pv-nameplate-w", "6740", "--weather", "oracle",
        "--start", "2016-06-01T00:00:00+00:00", "--end", "2016-06-08T00:00:00+00:00",
    ]  # fmt: skip
    out = tmp_path / "payerne"
    assert main(["simulate", *inputs, "--timeseries", "csv", "--no-plots", "--out", str(out)]) == 0
    doc = _kpis(out)
    _check_energy_properties(doc)
    meta = doc["scm-rr-wf"]["meta"]
    assert "oracle" in meta["weather_source"]
    cloudy = sorted(d for d, index in meta["forecast_detail"].items() if index < 0.75)
    assert meta["nights_charged"] == cloudy  # the oracle calls the dull days cloudy, and only those charge
    assert (out / "timeseries-scm.csv").read_text(encoding="utf-8").startswith('"t_utc"')
    ideal = _simulate(tmp_path / "ideal", *inputs, "--response", "ideal", "--ramp-method", "limiter")
    ideal = {("scm" if k == "scm" else f"{k}-limiter"): v for k, v in ideal.items()}
    lagged = _simulate(tmp_path / "lagged", *inputs, "--ramp-definition", "interval-average")
    _check_the_limiter(ideal, lagged)


def test_the_ramp_study_runs_on_real_one_second_irradiance(tmp_path: Path) -> None:
    out = tmp_path / "ramps"
    code = main([
        "ramps", "--config", str(MELPITZ), "--pv", str(DATA / "hope_melpitz_2013-09-08_1s_ghi.csv"),
        "--pv-column", "sensor_2", "--pv-kind", "irradiance", "--out", str(out),
    ])  # fmt: skip
    assert code == 0
    study = json.loads((out / "ramp_study.json").read_text(encoding="utf-8"))
    text = json.dumps(study)
    assert "900" in text and "300" in text  # Fig. 4(b)'s averaging windows
    assert (out / "averaging_counts.png").stat().st_size > 5_000


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["--strategy", "scm,nope"], "unknown strategy 'nope'"),
        (["--pv", "missing.csv"], "no such file"),
        (["--start", "yesterday"], "not an ISO 8601 time"),
        (["--start", "2030-01-01"], "ends before it starts"),  # before: "the file covers ..., not ..."
        (["--end", "2000-01-01"], "ends before it starts"),
        (["--pv-kind", "irradiance"], "needs --pv FILE"),  # before: ignored, the demo week's power simulated
        (["--load-column", "x"], "needs --load FILE"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], reason: str
) -> None:
    assert main(["simulate", "--out", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert reason in err and "\n" not in err


def _flat(n: int, pv: float, load: float, t0: float = 1514764800.0) -> Profiles:
    t = t0 + 2.0 * np.arange(n, dtype=np.float64)
    return Profiles(t, 2.0, np.full(n, pv), np.full(n, load), "flat", "flat")


def test_the_simulator_runs_the_cores_decision_step_by_step() -> None:
    """The battery delivers what the core commands; SCM covers the deficit until the SOC window's floor."""
    cfg = load_config()
    r = simulate(cfg, _flat(4000, 0.0, 3000.0), Strategy.SCM, CloudyDays("none", {}))
    running = r.mode == core.MODE_SCM
    assert running.all()
    assert r.battery_cmd_w[0] == pytest.approx(3000.0)
    assert np.all(np.diff(r.soc) <= 0.0)  # discharging only
    assert r.soc[-1] < r.soc[0]


def test_a_changed_core_or_model_drops_the_simulators_cached_machine_code(tmp_path: Path) -> None:
    """numba keys its cache on the defining file only; the simulator's loop compiles the core and the
    VRFB model in, so their sources are fingerprinted beside the cache."""
    from simulator.engine import drop_stale_cache

    core_py, model_py = tmp_path / "core.py", tmp_path / "vrfb.py"
    core_py.write_text("a = 1\n")
    model_py.write_text("b = 1\n")
    cached = [tmp_path / "engine._simulate-43.py311.nbi", tmp_path / "engine._simulate-43.py311.1.nbc"]
    other = tmp_path / "vrfb.advance-589.py311.nbi"
    for f in (*cached, other):
        f.write_bytes(b"machine code")
    assert drop_stale_cache(tmp_path, "engine", [core_py, model_py])  # no fingerprint yet: dropped
    assert not any(f.exists() for f in cached) and other.exists()
    for f in cached:
        f.write_bytes(b"machine code")
    assert not drop_stale_cache(tmp_path, "engine", [core_py, model_py])  # unchanged: kept
    assert all(f.exists() for f in cached)
    core_py.write_text("a = 2\n")  # an edit of the decision core
    assert drop_stale_cache(tmp_path, "engine", [core_py, model_py])
    assert not any(f.exists() for f in cached)


@pytest.mark.slow
def test_ctrl_c_during_a_long_simulation_says_so_and_leaves_no_time_series_that_looks_complete(
    tmp_path: Path,
) -> None:
    """Before: exit 130 with nothing on stderr, and timeseries-*.parquet under their final names holding
    only the steps before the interruption (kpis.json missing the only sign)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    minutes = np.arange(0, 180 * 1440)  # half a year of 1-min PV power
    pv = np.clip(4000.0 * np.sin(np.pi * ((minutes % 1440) / 1440.0 * 2.0 - 0.5)), 0.0, None)
    stamps = np.datetime64("2019-01-01T00:00") + minutes.astype("timedelta64[m]")
    lines = [f"{s}Z,{p:.1f}" for s, p in zip(stamps.astype(str), pv, strict=True)]
    csv = tmp_path / "pv.csv"
    csv.write_text("timestamp_utc,pv_w\n" + "\n".join(lines) + "\n")
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller.cli", "simulate", "--pv", str(csv), "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120.0
        while not list(out.glob("timeseries-*.parquet")) and proc.poll() is None:
            assert time.monotonic() < deadline, "the simulation never started writing"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGINT)  # mid-simulation: the first row groups are being written
        _, err = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
    assert proc.returncode == 130
    assert err.strip().splitlines() == ["vrfb-ems simulate: interrupted"]
    names = sorted(p.name for p in out.iterdir())
    assert not any(n.endswith(".parquet") for n in names), names
    assert "timeseries-scm.parquet.partial" in names and "kpis.json" not in names
    partial = pq.read_table(out / "timeseries-scm.parquet.partial")
    assert 0 < partial.num_rows < 180 * 43_200  # valid, and only the steps before the interruption
