"""`vrfb-ems run --shadow`: the whole loop, telemetry and logs, and not one write to the inverter.

The wrapper alone (fakes), the loop running unchanged over it, telemetry's `shadow` column (and files made
before it), and the daemon as a real process against the software plant for 100 cycles: the plant's
truth log shows its setpoint untouched while telemetry holds the commands that would have been sent."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from config import Config
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from controller.daemon.shadow import ShadowInverter
from controller.daemon.telemetry import TelemetryWriter, read_cycles
from simulator.plant import Plant
from simulator.plant.truth import read_truth
from tests.fakes import FakeClock, FakeInverter, FakeMeter
from tests.plant_helpers import flat_profiles
from tests.plant_site import run_command, site_doc, write_site
from tests.test_loop import Recorder, still_fakes

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

CYCLES = 100


async def test_the_shadow_withholds_every_command_and_records_what_would_have_gone_on_the_wire() -> None:
    clock = FakeClock()
    inner = FakeInverter(clock)
    shadow = ShadowInverter(inner, keepalive_s=4.0, clock=clock.monotonic)
    with capture_logs() as logs:
        for t, watts in [(0, -1500.0), (2, -1500.0), (4, -1500.0), (6, -1200.0), (8, -1200.0), (10, -1200.0)]:
            clock.t = float(t)
            await shadow.command_power(watts)
    assert inner.commands == []  # nothing reached the inverter
    assert shadow.last_w == -1200.0
    # what the driver would have written: a change, or an unchanged value once the keep-alive is due
    writes = [(e["power_w"], e["cause"]) for e in logs if e["event"] == "shadow_write"]
    assert writes == [(-1500.0, "changed"), (-1500.0, "keep-alive"), (-1200.0, "changed"),
                      (-1200.0, "keep-alive")]  # fmt: skip
    assert (shadow.withheld, shadow.keepalives) == (4, 2)
    reading = await shadow.read_state()  # reads pass through
    assert reading.soc == inner.soc


async def test_the_loop_runs_unchanged_over_the_shadow_and_records_the_command_it_withheld() -> None:
    config = still_fakes(Config.model_validate({"setpoints": {"strategy": "scm"}}))
    clock = FakeClock()
    pv, grid, inner = FakeMeter(clock, 3000.0), FakeMeter(clock, -1970.0), FakeInverter(clock, power_w=-30.0)
    inner.follow = False
    rec = Recorder()
    shadow = ShadowInverter(inner, keepalive_s=config.daemon.setpoint_keepalive_s, clock=clock.monotonic)
    loop = ControlLoop(config, pv_meter=pv, grid_meter=grid, inverter=shadow, clock=clock, sinks=[rec])
    await loop.run(asyncio.Event(), max_cycles=5)
    clamp = await loop.command_shutdown(0.0)
    assert inner.commands == []
    commands = [r.battery_cmd_w for r in rec.records]
    assert commands[-1] == pytest.approx(-2000.0)  # SCM: the PV surplus (grid + battery) would be charged
    assert shadow.last_w == 0.0 and clamp.written_w == 0.0  # the shutdown setpoint was withheld too


def test_telemetry_marks_shadow_rows_and_reads_a_file_made_before_the_column(tmp_path: Path) -> None:
    db = tmp_path / "telemetry.sqlite"
    conn = sqlite3.connect(db)  # the table as the first release made it: no shadow column
    conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    conn.execute(
        "CREATE TABLE cycles (id INTEGER PRIMARY KEY, t_utc REAL NOT NULL, pv_w REAL, load_w REAL, "
        "grid_w REAL, battery_cmd_w REAL, battery_w REAL, soc REAL, mode TEXT, reason TEXT, "
        "ramp_violation INTEGER NOT NULL DEFAULT 0, ramp_controlled INTEGER NOT NULL DEFAULT 0, "
        "overrun INTEGER NOT NULL DEFAULT 0, faults TEXT NOT NULL DEFAULT '', cycle_ms REAL, strategy TEXT, "
        "p_charge_avail_w REAL, p_discharge_avail_w REAL, forecast_cloudy INTEGER)"
    )
    conn.execute("INSERT INTO cycles (t_utc, battery_cmd_w) VALUES (1000.0, -500.0)")
    conn.commit()
    conn.close()
    assert read_cycles(db)["shadow"].tolist() == [False]  # read as it is, untouched
    with TelemetryWriter(db) as writer:  # a writer adds the column; the old rows take its default
        writer.append(CycleRecord(t_utc=1002.0, battery_cmd_w=-700.0, shadow=True))
        assert writer.flush(timeout_s=30)
    data = read_cycles(db)
    assert data["shadow"].tolist() == [False, True]
    assert data["battery_cmd_w"].tolist() == [-500.0, -700.0]


# --- the daemon as a process against the plant -------------------------------------------------------------


def events(out: str, name: str) -> list[dict[str, Any]]:
    found = []
    for line in out.splitlines():
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict) and event.get("event") == name:
            found.append(event)
    return found


def shadow_plant(truth: Path) -> Plant:
    """3 kW of PV over a 1 kW load all along: a command of about -2 kW (charge the surplus) every cycle."""
    profiles = flat_profiles(pv_w=3000.0, load_w=1000.0)
    return Plant(Config(), "stepped", profiles=profiles, meters_port=0, inverter_port=0, control_port=0,
                 truth=truth)  # fmt: skip


async def run_daemon(plant: Plant, tmp_path: Path, *args: str) -> tuple[int, str, str, Path]:
    data = tmp_path / "data"
    doc = site_doc(plant, data, setpoints={"strategy": "scm"}, forecast={"base_url": "http://127.0.0.1:1"})
    cfg = write_site(tmp_path / "site.yaml", doc)
    code, out, err = await run_command(
        "run", "--config", str(cfg), "--clock", "plant-stepped", "--log-level", "debug", *args
    )
    return code, out, err, data / "telemetry.sqlite"


async def test_a_shadow_run_of_100_cycles_leaves_the_plant_setpoint_untouched(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    async with shadow_plant(truth) as plant:
        code, out, err, db = await run_daemon(plant, tmp_path, "--shadow", "--max-cycles", str(CYCLES))
        state = plant.state
    assert code == 0, (out + err)[-3000:]
    assert state.tick == CYCLES  # the daemon ran its cycles against this plant
    assert state.setpoint_age_s is None  # no client ever wrote the setpoint register

    rows = read_truth(truth)  # one row at the start and one per tick
    assert len(rows) == CYCLES + 1
    assert {r["setpoint_w"] for r in rows} == {0.0}
    assert {r["setpoint_effective_w"] for r in rows} == {0.0}
    assert max(abs(r["inverter_w"]) for r in rows) == 0.0

    data = read_cycles(db)
    assert len(data["t_utc"]) == CYCLES and data["shadow"].all()
    commands = data["battery_cmd_w"]
    assert (abs(commands[5:] - -2000.0) < 5.0).all(), commands  # what it would have sent: the surplus
    # the battery idle at its standby draw under a would-be -2 kW: not frozen, since nothing was sent
    assert not any(data["faults"]), sorted(set(data["faults"]))

    assert events(out, "daemon_started")[0]["shadow"] is True
    assert len(events(out, "shadow_mode")) == 1
    writes = events(out, "shadow_write")
    assert {w["cause"] for w in writes} == {"changed", "keep-alive"}  # the keep-alives, recorded, not sent
    assert events(out, "shutdown_setpoint_withheld") and not events(out, "shutdown_setpoint_written")
    summary = events(out, "shadow_summary")[0]
    assert summary["writes_withheld"] == len(writes) and summary["keepalives"] > 0


async def test_without_shadow_the_same_run_writes_the_setpoint(tmp_path: Path) -> None:
    """The control for the test above: the same run, not in shadow, does move the plant's setpoint."""
    truth = tmp_path / "truth.csv"
    async with shadow_plant(truth) as plant:
        code, out, err, db = await run_daemon(plant, tmp_path, "--max-cycles", "10")
    assert code == 0, (out + err)[-3000:]
    rows = read_truth(truth)
    assert min(r["setpoint_w"] for r in rows) < -1900.0
    assert not read_cycles(db)["shadow"].any()
