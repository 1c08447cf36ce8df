"""A HIL run of the three-inverter site (config/examples/three-inverters.yaml): the plant and the daemon as
processes, one battery behind three single-phase units, one unit taken out by a silent fault half-way;
compared with the offline simulation of the same site."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

import pytest

from config import Strategy
from controller.daemon.telemetry import read_cycles
from simulator.hil import HilSpec, run_hil
from simulator.plant.truth import read_truth

ROOT = Path(__file__).resolve().parents[1]
THREE = str(ROOT / "config" / "examples" / "three-inverters.yaml")
START = dt.datetime(2018, 1, 3, 10, 0, tzinfo=dt.UTC)


@pytest.mark.slow
def test_three_inverters_one_silent_half_way_follow_the_simulation(tmp_path: Path) -> None:
    out = tmp_path / "hil"
    spec = HilSpec(
        THREE, "stepped", Strategy.SCM_RR_WF, START, 0.2, out, faults_at=("0.1:inverter-2:silent",)
    )

    result = run_hil(spec)

    assert json.loads((out / "hil_vs_sim.json").read_text(encoding="utf-8")) == result
    assert result["telemetry_rows"] == result["cycles"] == result["expected_cycles"] == 360
    assert result["soc_mae_pp"] is not None and result["soc_mae_pp"] < 0.5
    assert result["soc_mae_pp_plant_truth"] is not None and result["soc_mae_pp_plant_truth"] < 0.5
    assert result["fault_started"] == {"inverter-2": 1}, "the unit's fault logged once, nothing else"
    assert result["faults"]["inverter-2"] == 180  # every cycle of the second half
    assert result["sim_limits_w"] == {"charge_w": 5000.0, "discharge_w": 5000.0}  # N+1: the battery's own
    units = result["units"]
    assert set(units) == {"inverter-1", "inverter-2", "inverter-3"}
    assert all(u["within_limits"] for u in units.values()), units
    assert [u["faulted"] for u in units.values()] == [False, True, False]

    truth = read_truth(out / "plant-truth.csv")
    half = len(truth) // 2
    assert truth[half + 10]["inverter-2:setpoint_effective_w"] == 0.0, "reverted by its own timeout"
    carried = [r["inverter-1:setpoint_w"] + r["inverter-3:setpoint_w"] for r in truth[half + 10 :]]
    assert max(carried) > 0.0  # the other two carry the battery's command
    rows = read_cycles(out / "telemetry.sqlite", columns=["unit_cmd_w", "faults"])
    assert all("inverter-2=out" in u for u in rows["unit_cmd_w"][half + 1 :])
    assert not any("inverter-2" in f for f in rows["faults"][:half])


def test_hil_refuses_a_fault_on_a_device_the_site_does_not_have(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "hil", "--config", THREE, "--hours", "0.1",
         "--fault-at", "0.05:inverter-4:silent", "--out", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    [line] = proc.stderr.strip().splitlines()
    assert "--fault-at: unknown device 'inverter-4'" in line and "inverter-2" in line
    assert "Traceback" not in proc.stderr


def test_the_simulated_site_is_the_battery_within_the_units_that_stay() -> None:
    from config import load_config
    from simulator.hil.compare import simulated_site

    cfg = load_config(THREE)
    same, limits = simulated_site(cfg, {"inverter-2"})
    assert same is cfg and limits == {"charge_w": 5000.0, "discharge_w": 5000.0}  # N+1: 2 x 3 kW >= 5 kW
    cut, limits = simulated_site(cfg, {"inverter-1", "inverter-2"})
    assert limits == {"charge_w": 3000.0, "discharge_w": 3000.0}
    assert (cut.battery.charge_power_max_w, cut.battery.discharge_power_max_w) == (3000.0, 3000.0)


def test_fault_started_counts_read_the_daemons_json_log() -> None:
    from simulator.hil.compare import fault_started_counts

    lines = [
        '{"event": "fault_started", "fault": "inverter-2", "detail": "no answer"}',
        '{"event": "fault_cleared", "fault": "inverter-2"}',
        "plain text that mentions fault_started",
        '{"event": "fault_started", "fault": "inverter-2"}',
        '{"event": "fault_started", "fault": "pv-meter"',  # cut short: not counted
    ]
    assert fault_started_counts(lines) == {"inverter-2": 2}
