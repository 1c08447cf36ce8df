"""Hardware-in-the-loop runs: the software plant and the daemon as separate processes over Modbus TCP on
loopback, on the plant's stepped clock, compared with the offline simulation of the same window."""

from __future__ import annotations

import datetime as dt
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from config import Strategy
from controller.daemon.telemetry import read_cycles
from simulator.hil import HilSpec, run_hil

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

START = dt.datetime(2018, 1, 3, 10, 0, tzinfo=dt.UTC)


def test_stepped_half_hour_matches_the_simulation(tmp_path: Path) -> None:
    out = tmp_path / "hil"
    spec = HilSpec(None, "stepped", Strategy.SCM_RR_WF, START, 0.5, out)

    result = run_hil(spec)

    written = json.loads((out / "hil_vs_sim.json").read_text(encoding="utf-8"))
    assert written == result
    assert result["expected_cycles"] == 900  # 0.5 h at the 2 s control period
    assert result["telemetry_rows"] == result["cycles"] == result["expected_cycles"]
    assert result["telemetry_rows_equal_cycles"] is True
    assert result["overruns"] == 0
    for key in ("soc_mae_pp", "soc_mae_pp_off_limits", "soc_mae_pp_plant_truth"):
        assert result[key] is not None and result[key] < 0.3, key
    assert result["steps_off_limits"] > 0
    # the ramps the daemon's grid meter saw, against the lagged simulation: within 15 % or 5 counts
    for definition in ("sliding-window", "paper", "interval-average"):
        hil, sim = result["grid_violations_hil"][definition], result["grid_violations_sim"][definition]
        assert abs(hil - sim) <= max(0.15 * max(hil, sim), 5), (definition, hil, sim)
        assert result["grid_violations_agree"][definition] is True
    assert result["grid_violations_hil"]["paper"] > 0  # a cloudy half hour: something to count
    assert result["grid_sliding_events_agree"] is True
    hil_causes, sim_causes = result["grid_causes_hil"]["samples"], result["grid_causes_sim"]["samples"]
    assert sum(hil_causes.values()) == result["grid_violations_hil"]["sliding-window"]
    assert hil_causes["controller"] == sim_causes["controller"] == 0, (hil_causes, sim_causes)
    assert result["crr_hil"] is not None and result["crr_sim"] is not None
    raw = result["ramps_hil"]["paper"]["original"]
    assert abs(result["crr_hil"] - result["crr_sim"]) <= max(0.03, 1.0 / raw) + 1e-9, "within a sample"
    assert result["faults"] == {}, "a steady, healthy plant shows no fault"
    assert result["energy_counters_max_rel_diff"] < 0.005, "the counters' kWh are the telemetry's"
    assert result["fallback_cycles"] == 0 and result["verdict"] == {"pass": True, "problems": []}

    rows = read_cycles(out / "telemetry.sqlite")
    assert len(rows["t_utc"]) == 900
    assert rows["t_utc"][0] == START.timestamp()
    assert set(json.loads((out / "kpis.json").read_text(encoding="utf-8"))) == {"scm-rr-wf"}


def test_stepped_night_charge_follows_the_simulation(tmp_path: Path) -> None:
    out = tmp_path / "night"
    start = dt.datetime(2018, 1, 3, 1, 50, tzinfo=dt.UTC)  # the cloudy 3 January: the night charge runs
    # 02:00 start: the limiter ramps the grid from SCM's discharge into the 2700 W charge for a few minutes
    result = run_hil(HilSpec(None, "stepped", Strategy.SCM_RR_WF, start, 0.5, out))

    # the limiter ramps the grid into the 2,700 W charge at half the limit: about 8 minutes, then night-charge
    assert result["telemetry_rows"] == result["cycles"] == result["expected_cycles"] == 900
    assert result["overruns"] == 0 and result["faults"] == {}
    assert result["soc_mae_pp"] is not None and result["soc_mae_pp"] < 0.3
    assert result["soc_mae_pp_plant_truth"] is not None and result["soc_mae_pp_plant_truth"] < 0.3
    assert abs(result["soc_end_plant_truth"] - result["soc_end_sim"]) <= 0.002
    modes = set(read_cycles(out / "telemetry.sqlite", columns=["mode"])["mode"])
    assert "night-charge" in modes


def test_hil_command_writes_the_run_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "hil", "--hours", "0.1", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )

    assert proc.returncode == 0, proc.stderr
    assert "180 cycles, 180 telemetry rows, 0 overruns" in proc.stdout
    assert proc.stdout.rstrip().splitlines()[-1] == "verdict: PASS"
    assert "None" not in proc.stdout
    for name in ("telemetry.sqlite", "kpis.json", "hil_vs_sim.json"):
        assert (out / name).is_file(), name
    result = json.loads((out / "hil_vs_sim.json").read_text(encoding="utf-8"))
    assert result["cycles"] == result["telemetry_rows"] == 180
    kpis = json.loads((out / "kpis.json").read_text(encoding="utf-8"))["scm-rr-wf"]
    assert "CRR" in kpis


def test_hil_command_refuses_a_window_shorter_than_two_periods(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "hil", "--hours", "0.0001", "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=120,
    )

    assert proc.returncode == 2
    assert "shorter than two control periods" in proc.stderr


def log_events(path: Path, name: str) -> list[dict[str, object]]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("{") and f'"event": "{name}"' in line:
            out.append(json.loads(line))
    return out


def test_a_night_charge_to_its_target_is_logged_and_the_energy_counters_match_the_telemetry(
    tmp_path: Path,
) -> None:
    """The operator's lines of a night (start, end, the summary of the day so far at the stop) and the
    energy counters against the telemetry's totals."""
    config = tmp_path / "site.yaml"
    config.write_text("battery:\n  initial_soc: 0.485\n", encoding="utf-8")  # near the 50 % target
    start = dt.datetime(2018, 1, 3, 1, 50, tzinfo=dt.UTC)  # the cloudy 3 January
    out = tmp_path / "night"
    result = run_hil(HilSpec(str(config), "stepped", Strategy.SCM_RR_WF, start, 1.2, out))

    log = out / "daemon.log"
    [started] = log_events(log, "night_charge_started")
    [ended] = log_events(log, "night_charge_ended")
    [summary] = log_events(log, "daily_summary")
    assert started["at_utc"] == "2018-01-03T02:00:00Z" and started["armed_by"] == "forecast"
    assert ended["why"] == "target-reached" and ended["soc_after"] == 0.5
    assert 0.5 < float(ended["charged_kwh"]) < 3.0  # type: ignore[arg-type]
    assert summary["complete"] is False and summary["cycles"] == result["cycles"] == 2160
    kpis = json.loads((out / "kpis.json").read_text(encoding="utf-8"))["scm-rr-wf"]
    assert summary["energy_kwh"]["grid_import"] == round(kpis["energy_wh"]["E_from_grid"] / 1000, 3)  # type: ignore[index]
    assert result["energy_counters_max_rel_diff"] < 0.005
    counters, telemetry = result["energy_counters_kwh"], result["energy_telemetry_kwh"]
    assert counters["battery_charge"] == pytest.approx(telemetry["battery_charge"], rel=0.005)


def test_a_run_whose_device_never_answers_fails_in_one_line(tmp_path: Path) -> None:
    """The inverter silent from the first cycle to the last: the daemon stays in fallback, the run exits 1
    with its verdict (before: exit 0 and `mean abs error None pp`)."""
    out = tmp_path / "silent"
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "hil", "--hours", "0.02", "--fault-at", "0:inverter:silent",
         "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert re.match(
        r"vrfb-ems hil: verdict: FAIL: the daemon was out of fallback for only [0-4] of 36 cycles "
        r"\(faults inverter",
        lines[0],
    ), lines[0]
    assert "None" not in proc.stdout
    assert json.loads((out / "hil_vs_sim.json").read_text(encoding="utf-8"))["verdict"]["pass"] is False


def test_a_plant_faulted_for_the_whole_run_stops_it_early_with_a_failed_verdict(tmp_path: Path) -> None:
    """Every device silent from before the daemon's first cycle (a fault nobody scheduled): the run stops
    once the daemon has not left fallback for 30 s, rather than wait out a day of timeouts."""
    import threading
    import time
    import urllib.request

    out = tmp_path / "dead"
    faulted = threading.Event()

    def fault_everything() -> None:
        ports = out / "plant-ports.json"
        for _ in range(1200):
            if ports.is_file():
                try:
                    control = json.loads(ports.read_text(encoding="utf-8"))["control"]
                except (ValueError, KeyError):
                    continue
                body = json.dumps({"device": "all", "kind": "silent"}).encode()
                request = urllib.request.Request(
                    f"http://127.0.0.1:{control}/fault", data=body, method="POST"
                )
                with urllib.request.urlopen(request, timeout=10):
                    faulted.set()
                return
            time.sleep(0.05)

    injector = threading.Thread(target=fault_everything, daemon=True)
    injector.start()
    t0 = time.monotonic()
    result = run_hil(HilSpec(None, "stepped", Strategy.SCM_RR_WF, START, 24.0, out))
    injector.join(timeout=5)
    assert faulted.is_set()
    assert time.monotonic() - t0 < 180, "stopped early, not after 43,200 cycles of timeouts"
    assert result["verdict"]["pass"] is False
    (problem,) = result["verdict"]["problems"]
    assert problem.startswith("stopped after ") and "has not left fallback for 3" in problem
    assert "pv-meter" in problem or "inverter" in problem


def test_a_stepped_run_decides_the_night_through_the_production_schedule(tmp_path: Path) -> None:
    """From before 01:30 to after the 02:00 start: the production trigger and job (`DailyLocalTimeTrigger`,
    `run_forecast_job`) on the plant's clock, run from the cycle start by the loop's timer (`driven`), not
    a shortcut of the loop; the IPMA stand-in issuing as IPMA does."""
    out = tmp_path / "night"
    start = dt.datetime(2018, 1, 3, 1, 20, tzinfo=dt.UTC)  # Lisbon is on UTC in January; 3 January cloudy
    result = run_hil(HilSpec(None, "stepped", Strategy.SCM_RR_WF, start, 0.75, out))

    assert result["verdict"] == {"pass": True, "problems": []}
    log = out / "daemon.log"
    [scheduled] = log_events(log, "forecast.scheduled")
    assert scheduled["next_run"] == "2018-01-03T01:30:00+00:00", "the job is scheduled on the plant's time"
    assert (scheduled["trigger"], scheduled["timer"]) == ("DailyLocalTimeTrigger", "CycleScheduler")
    [decided] = log_events(log, "forecast.decision")
    assert decided["trigger"] == "schedule" and decided["decided_at"] == "2018-01-03T01:30:00+00:00"
    assert decided["cloudy"] is True and decided["fallback_used"] is False
    assert decided["data_update"] == "2018-01-02T19:31:02"  # the previous evening's issue: fresh
    assert not log_events(log, "forecast.caught_up") and not log_events(log, "forecast.job_skipped")
    [started] = log_events(log, "night_charge_started")
    assert started["at_utc"] == "2018-01-03T02:00:00Z" and started["resumed"] is False
    rows = read_cycles(out / "telemetry.sqlite", columns=["t_utc", "forecast_cloudy"])
    decided_rows = rows["t_utc"][rows["forecast_cloudy"] == 1]
    assert decided_rows[0] == dt.datetime(2018, 1, 3, 1, 30, tzinfo=dt.UTC).timestamp()  # in that cycle
