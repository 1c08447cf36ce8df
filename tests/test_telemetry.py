"""Telemetry on real SQLite files: one row per cycle, WAL, batching, disk failure, retention, the KPI CLI."""

from __future__ import annotations

import asyncio
import dataclasses
import datetime as dt
import json
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from config import Config
from controller import ramps
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from controller.daemon.telemetry import (
    COLUMNS,
    TelemetryError,
    TelemetrySink,
    TelemetryWriter,
    config_meta,
    database_path,
    read_cycles,
    read_meta,
)
from controller.kpi import KPI_NAMES, compute_kpis
from controller.telemetry_kpis import ramp_segments, step_durations
from tests.fakes import FakeClock, FakeInverter, FakeMeter
from tests.test_loop import still_fakes

REPO = Path(__file__).resolve().parents[1]
T0 = 1_514_808_000.0  # 2018-01-01 12:00 UTC


class RecordingLogger:
    """Stands in for the structlog logger the writer is given: keeps (level, event, fields)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def _add(self, level: str, event: str, **kw: Any) -> None:
        self.events.append((level, event, kw))

    def info(self, event: str, **kw: Any) -> None:
        self._add("info", event, **kw)

    def warning(self, event: str, **kw: Any) -> None:
        self._add("warning", event, **kw)

    def error(self, event: str, **kw: Any) -> None:
        self._add("error", event, **kw)

    def exception(self, event: str, **kw: Any) -> None:
        self._add("exception", event, **kw)

    def named(self, text: str) -> list[tuple[str, str, dict[str, Any]]]:
        return [e for e in self.events if text in e[1]]


def count_rows(path: Path) -> int:
    with sqlite3.connect(path) as conn:
        (n,) = conn.execute("SELECT COUNT(*) FROM cycles").fetchone()
    return int(n)


def wait_until(predicate: Any, limit_s: float = 10.0) -> bool:
    """Poll a condition that a background thread makes true (a bound, not a timing assertion)."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


@pytest.fixture
def writers() -> Iterator[list[TelemetryWriter]]:
    """Writers a test opens are closed at its end, so no writer thread outlives its test."""
    made: list[TelemetryWriter] = []
    yield made
    for w in made:
        w.close(timeout_s=5.0)


def row(k: int, **kw: Any) -> CycleRecord:
    base: dict[str, Any] = dict(
        t_utc=T0 + 2.0 * k,
        pv_w=1000.0 + k,
        load_w=800.0,
        grid_w=-200.0,
        battery_cmd_w=0.0,
        battery_w=0.0,
        soc=0.5,
        mode="scm",
        reason="none",
        faults=(),
    )
    base.update(kw)
    return CycleRecord(**base)


# --- the writer ----------------------------------------------------------------------------------------


def test_rows_equal_cycles_of_the_control_loop_with_every_record_field(
    tmp_path: Path, writers: list[TelemetryWriter]
) -> None:
    config = still_fakes(Config())
    writer = TelemetryWriter.from_config(config, tmp_path / "data")
    writers.append(writer)
    clock = FakeClock()
    pv, grid, inv = FakeMeter(clock, 1000.0), FakeMeter(clock, 500.0), FakeInverter(clock, soc=0.45)
    inv.available_charge_w, inv.available_discharge_w = 4000.0, 4500.0
    loop = ControlLoop(
        config, pv_meter=pv, grid_meter=grid, inverter=inv, clock=clock, sinks=[TelemetrySink(writer)]
    )
    asyncio.run(loop.run(asyncio.Event(), max_cycles=25))
    grid.fail = True  # a faulty cycle is a row too, with its faults
    asyncio.run(loop.run(asyncio.Event(), max_cycles=30))
    assert writer.close()

    path = tmp_path / "data" / config.telemetry.database
    assert database_path(config, tmp_path / "data") == path
    assert count_rows(path) == loop.stats.cycles == 30
    data = read_cycles(path)
    assert set(data) == set(COLUMNS)
    assert np.all(np.diff(data["t_utc"]) == 2.0)
    assert data["t_utc"][0] == pytest.approx(clock.origin)
    assert np.all(data["pv_w"] == 1000.0)
    assert np.all(data["soc"] == 0.45)
    assert np.all(data["p_charge_avail_w"] == 4000.0)
    assert np.all(data["p_discharge_avail_w"] == 4500.0)
    assert np.all(np.isnan(data["forecast_cloudy"]))  # no forecast source: NULL, not "clear"
    assert set(data["mode"]) <= {"scm", "ramp", "night-charge", "fallback"}
    assert np.all(data["faults"][:25] == "")
    assert all("grid-meter" in f for f in data["faults"][25:])
    assert np.all(np.isnan(data["grid_w"][25:])) and np.all(np.isnan(data["load_w"][25:]))
    assert set(data["strategy"]) == {config.setpoints.strategy.value}
    meta = read_meta(path)
    assert meta["nameplate_w"] == repr(config.site.pv.nameplate_w)
    assert meta["schema_version"] == "1"


def test_the_database_is_in_wal_mode(tmp_path: Path, writers: list[TelemetryWriter]) -> None:
    path = tmp_path / "t.sqlite"
    writer = TelemetryWriter(path)
    writers.append(writer)
    writer.append(row(0))
    assert writer.flush(timeout_s=10)
    with sqlite3.connect(path) as conn:
        (mode,) = conn.execute("PRAGMA journal_mode").fetchone()
    assert mode == "wal"
    assert (tmp_path / "t.sqlite-wal").exists()


def test_rows_are_batched_and_close_writes_everything(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    # Nothing would be written for a minute, nor before 10,000 rows: only close() writes these.
    writer = TelemetryWriter(path, flush_interval_s=60.0, batch_rows=10_000)
    for k in range(1234):
        assert writer.append(row(k))
    assert count_rows(path) == 0
    assert writer.queue_length == 1234
    assert writer.close(timeout_s=10)
    assert count_rows(path) == 1234
    assert writer.batches_written == 1  # one transaction, not one per row
    assert not writer.append(row(2000))  # closed: refused and counted, not raised
    assert writer.dropped_rows == 1


def test_a_full_batch_is_written_without_waiting_for_the_interval(
    tmp_path: Path, writers: list[TelemetryWriter]
) -> None:
    path = tmp_path / "t.sqlite"
    writer = TelemetryWriter(path, flush_interval_s=3600.0, batch_rows=100)
    writers.append(writer)
    for k in range(100):
        writer.append(row(k))
    assert wait_until(lambda: writer.written_rows == 100)
    assert count_rows(path) == 100


def test_a_locked_database_keeps_rows_queued_and_writes_them_after(
    tmp_path: Path, writers: list[TelemetryWriter]
) -> None:
    path = tmp_path / "t.sqlite"
    logger = RecordingLogger()
    writer = TelemetryWriter(
        path,
        flush_interval_s=0.01,
        busy_timeout_s=0.05,
        retry_initial_s=0.02,
        retry_max_s=0.05,
        logger=logger,
    )
    writers.append(writer)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")  # another process holds the write lock: every insert fails
    sink = TelemetrySink(writer)
    try:
        for k in range(10):
            writer.append(row(k))
        assert wait_until(lambda: writer.failing)
        assert not writer.flush(timeout_s=0.3)  # cannot be written now: False, the rows stay queued
        record = CycleRecord(
            t_utc=T0 + 20.0,
            pv_w=1.0,
            load_w=2.0,
            grid_w=1.0,
            battery_cmd_w=0.0,
            battery_w=0.0,
            soc=0.5,
            mode="scm",
            reason="none",
            ramp_violation=False,
            ramp_controlled=False,
            faults=(),
            cycle_ms=1.0,
        )
        sink.cycle(record, None)  # what the loop calls: queued, nothing raised
        assert writer.queue_length == 11
        assert len(logger.named("write failed")) == 1  # logged once, not on every retry
    finally:
        other.execute("COMMIT")
        other.close()
    assert writer.flush(timeout_s=10)
    assert not writer.failing
    assert count_rows(path) == 11
    assert np.array_equal(read_cycles(path)["t_utc"], T0 + 2.0 * np.arange(11))
    assert len(logger.named("recovered")) == 1


def test_the_queue_is_bounded_while_the_disk_fails(tmp_path: Path, writers: list[TelemetryWriter]) -> None:
    path = tmp_path / "t.sqlite"
    logger = RecordingLogger()
    writer = TelemetryWriter(
        path,
        flush_interval_s=0.01,
        busy_timeout_s=0.05,
        retry_initial_s=0.02,
        retry_max_s=0.05,
        max_queue_rows=5,
        logger=logger,
    )
    writers.append(writer)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        accepted = [writer.append(row(k)) for k in range(8)]
        assert accepted == [True] * 5 + [False] * 3
        assert writer.dropped_rows == 3
        assert wait_until(lambda: bool(logger.named("queue full")))
    finally:
        other.execute("COMMIT")
        other.close()
    assert writer.flush(timeout_s=10)
    assert count_rows(path) == 5


def test_a_database_that_cannot_be_opened_fails_at_start(tmp_path: Path) -> None:
    (tmp_path / "dir.sqlite").mkdir()
    with pytest.raises(TelemetryError, match=r"dir\.sqlite"):
        TelemetryWriter(tmp_path / "dir.sqlite")
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with TelemetryWriter(tmp_path / "junk.sqlite") as writer:  # not ours to write: moved aside, a new one
        writer.append(row(0))
    (aside,) = tmp_path.glob("junk.sqlite.corrupt-*")
    assert aside.read_bytes().startswith(b"not a database at all")
    assert read_cycles(tmp_path / "junk.sqlite")["t_utc"].size == 1


def test_a_non_finite_timestamp_is_refused_with_a_clear_error(
    tmp_path: Path, writers: list[TelemetryWriter]
) -> None:
    writer = TelemetryWriter(tmp_path / "t.sqlite")
    writers.append(writer)
    with pytest.raises(ValueError, match="t_utc"):
        writer.append(row(0, t_utc=float("nan")))
    writer.append(row(1, pv_w=float("inf"), soc=float("nan")))  # non-finite measurements are stored as NULL
    assert writer.flush(timeout_s=10)
    data = read_cycles(tmp_path / "t.sqlite")
    assert data["t_utc"].size == 1 and np.isnan(data["pv_w"][0]) and np.isnan(data["soc"][0])


def test_retention_prunes_rows_older_than_the_setting(tmp_path: Path, writers: list[TelemetryWriter]) -> None:
    path = tmp_path / "t.sqlite"
    now = T0 + 10 * 86400.0
    old = [CycleRecord(t_utc=now - 3 * 86400.0 + k) for k in range(7)]  # 3 days old
    recent = [CycleRecord(t_utc=now - 0.5 * 86400.0 + k) for k in range(4)]  # half a day old
    writer = TelemetryWriter(path, retention_days=1.0, retention_chunk_rows=3, wall_clock=lambda: now)
    writers.append(writer)
    for r in old + recent:
        writer.append(r)
    assert writer.flush(timeout_s=10)
    assert count_rows(path) == 11
    assert writer.enforce_retention(timeout_s=10) == 7  # in chunks of 3 rows, all of them
    assert np.array_equal(read_cycles(path)["t_utc"], [r.t_utc for r in recent])


def test_retention_comes_from_the_configuration(tmp_path: Path, writers: list[TelemetryWriter]) -> None:
    config = Config.model_validate({"telemetry": {"retention_days": 2}})
    now = T0
    writer = TelemetryWriter.from_config(config, tmp_path, wall_clock=lambda: now)
    writers.append(writer)
    writer.append(CycleRecord(t_utc=now - 3 * 86400.0))
    writer.append(CycleRecord(t_utc=now - 0.5 * 86400.0))
    assert writer.flush(timeout_s=10)
    assert writer.enforce_retention(timeout_s=10) == 1
    assert read_meta(tmp_path / "telemetry.sqlite")["retention_days"] == "2.0"


def test_retention_measures_age_from_the_newest_row_on_a_simulated_clock(
    tmp_path: Path, writers: list[TelemetryWriter]
) -> None:
    """A HIL run replaying 2018 keeps its rows; only rows older than the newest by the retention go."""
    path = tmp_path / "t.sqlite"
    writer = TelemetryWriter(path, retention_days=1.0)  # the real wall clock: years after T0
    writers.append(writer)
    assert writer.enforce_retention(timeout_s=10) == 0  # no row yet: nothing to measure from
    for k in range(100):
        writer.append(row(k))
    writer.append(CycleRecord(t_utc=T0 - 2 * 86400.0))
    assert writer.flush(timeout_s=10)
    assert writer.enforce_retention(timeout_s=10) == 1
    assert count_rows(path) == 100


def test_read_cycles_takes_a_half_open_window(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    with TelemetryWriter(path) as writer:
        for k in reversed(range(10)):  # written out of order: read back in time order
            writer.append(row(k))
    data = read_cycles(path, T0 + 4.0, T0 + 10.0)
    assert np.array_equal(data["t_utc"], T0 + np.array([4.0, 6.0, 8.0]))
    aware = dt.datetime.fromtimestamp(T0 + 4.0, dt.UTC)
    assert read_cycles(path, aware, None)["t_utc"].size == 8
    assert read_cycles(path, None, T0)["t_utc"].size == 0
    assert set(read_cycles(path, columns=["soc"])) == {"t_utc", "soc"}
    with pytest.raises(ValueError, match="naive"):
        read_cycles(path, dt.datetime(2018, 1, 1), None)
    with pytest.raises(ValueError, match="unknown telemetry columns: nope"):
        read_cycles(path, columns=["nope"])
    with pytest.raises(TelemetryError, match="no telemetry database"):
        read_cycles(tmp_path / "missing.sqlite")


def test_step_durations_do_not_bridge_a_gap() -> None:
    t = np.concatenate([T0 + 2.0 * np.arange(5), T0 + 3600.0 + 2.0 * np.arange(3)])
    dt_s, gap, nominal = step_durations(t)
    assert nominal == 2.0
    assert dt_s.tolist() == [2.0] * 8  # the hour without records counts one period, not an hour
    assert np.flatnonzero(gap).tolist() == [4]


def test_ramp_segments_skip_gaps_and_overruns_and_follow_a_period_edit() -> None:
    t = np.concatenate(
        [
            T0 + 2.0 * np.arange(6),  # rows 0..5 at 2 s
            T0 + 14.0 + 2.0 * np.arange(3),  # an overrun skipped one slot (10 -> 14 s), rows 6..8
            T0 + 3600.0 + 2.0 * np.arange(3),  # a gap, rows 9..11
            T0 + 3604.5 + 0.5 * np.arange(5),  # the period edited to 0.5 s, rows 12..16
        ]
    )
    assert ramp_segments(t, 2.0) == [(0, 6, 2.0), (6, 9, 2.0), (9, 12, 2.0), (11, 17, 0.5)]
    assert ramp_segments(t[:1], 2.0) == []
    assert ramp_segments(T0 + 2.0 * np.arange(4) + np.array([0.0, 0.004, -0.003, 0.001]), 2.0) == [
        (0, 4, 2.0)
    ]


# --- the KPI command -----------------------------------------------------------------------------------


def synthetic(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    pv = np.clip(3000.0 + np.cumsum(rng.normal(0.0, 40.0, n)), 0.0, 6740.0)
    pv[rng.random(n) < 0.05] += 600.0  # spikes: violating ramps
    load = 1500.0 + rng.normal(0.0, 300.0, n)
    steps = np.where((np.arange(n) // 400) % 2 == 1, 800.0, 0.0)  # the battery's own steps: grid violations
    bat = np.clip(load - pv + rng.normal(0.0, 50.0, n) + steps, -5000.0, 5000.0)
    soc = np.clip(0.4 - np.cumsum(bat) * 2.0 / 3600.0 / 66500.0, 0.0, 1.0)
    return {
        "pv_w": pv,
        "load_w": load,
        "battery_w": bat,
        "grid_w": load - pv - bat,
        "soc": soc,
        "ramp_controlled": rng.random(n) < 0.5,
        "mode": np.where(rng.random(n) < 0.3, "ramp", "scm"),
    }


def write_db(path: Path, t: np.ndarray, d: dict[str, np.ndarray]) -> None:
    with TelemetryWriter(path, meta=config_meta(Config())) as writer:
        for k in range(t.size):
            writer.append(
                CycleRecord(
                    t_utc=float(t[k]),
                    pv_w=float(d["pv_w"][k]),
                    load_w=float(d["load_w"][k]),
                    grid_w=float(d["grid_w"][k]),
                    battery_cmd_w=float(d["battery_w"][k]),
                    battery_w=float(d["battery_w"][k]),
                    soc=float(d["soc"][k]),
                    mode=str(d["mode"][k]),
                    reason="none",
                    ramp_controlled=bool(d["ramp_controlled"][k]),
                    ramp_violation=False,
                )
            )


def kpi_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.cli", "kpi", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def assert_same_kpis(got: dict[str, Any], expected: dict[str, Any]) -> None:
    for name in KPI_NAMES:
        assert got[name] == pytest.approx(expected[name], rel=1e-9, abs=1e-12), name
    for key, value in expected["energy_wh"].items():
        if value is None:
            assert got["energy_wh"][key] is None, key
        else:
            assert got["energy_wh"][key] == pytest.approx(value, rel=1e-9, abs=1e-9), key
    assert got["ramps"] == expected["ramps"]


def counts_of(d: dict[str, np.ndarray], lo: int, hi: int, step_s: float = 2.0) -> ramps.RampCounts:
    """The ramp counts `vrfb-ems kpi` must give for rows lo..hi (no available-power column: the limits)."""
    cfg = Config()
    part = slice(lo, hi)
    n = hi - lo
    return ramps.count_ramps(
        d["pv_w"][part],
        step_s,
        cfg.site.pv.nameplate_w,
        cfg.setpoints.ramp_limit_pct_per_min,
        grid_w=d["grid_w"][part],
        battery_w=d["battery_w"][part],
        load_w=d["load_w"][part],
        charge_avail_w=np.full(n, cfg.battery.charge_power_max_w),
        discharge_avail_w=np.full(n, cfg.battery.discharge_power_max_w),
        standby_w=cfg.battery.standby_w,
        ramp_controlled=d["ramp_controlled"][part],
        battery_cmd_w=d["battery_w"][part],  # as `write_db` writes it
        soc=d["soc"][part],
        loop=dataclasses.replace(ramps.Loop.from_config(cfg), period_s=step_s),
    )


def expected_kpis(d: dict[str, np.ndarray], dt_s: Any, counts: ramps.RampCounts) -> dict[str, Any]:
    cfg = Config()
    stored = (float(d["soc"][-1]) - float(d["soc"][0])) * cfg.battery.capacity_wh
    return compute_kpis(
        d["pv_w"], d["load_w"], d["battery_w"], dt_s, ramps=counts, stored_energy_change_wh=stored
    )


def test_kpi_cli_gives_the_kpis_of_compute_kpis_on_the_same_arrays(tmp_path: Path) -> None:
    n = 3000
    d = synthetic(n, seed=1)
    t = T0 + 2.0 * np.arange(n)
    path = tmp_path / "t.sqlite"
    write_db(path, t, d)
    counts = counts_of(d, 0, n)
    assert counts.original > 50 and counts.commanded is not None and counts.original_paper is not None
    assert 0 < counts.commanded < counts.original_paper
    assert counts.controlled is not None and counts.grid_violations  # a test with something to count
    assert counts.causes is not None and counts.causes.samples["controller"] > 0
    expected = expected_kpis(d, 2.0, counts)

    done = kpi_cli("--db", str(path))
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)  # stdout is exactly one JSON document
    assert_same_kpis(got, expected)
    assert got["meta"]["rows"] == n and got["meta"]["gaps"] == 0
    assert "SCR" in done.stderr  # the readable table goes to the terminal, not into the JSON


def test_kpi_cli_window_and_a_gap_while_the_daemon_was_down(tmp_path: Path) -> None:
    n1, n2 = 1500, 1500
    d = synthetic(n1 + n2, seed=2)
    t = np.concatenate([T0 + 2.0 * np.arange(n1), T0 + 2.0 * n1 + 5400.0 + 2.0 * np.arange(n2)])
    path = tmp_path / "t.sqlite"
    write_db(path, t, d)

    # The whole record: 90 min without rows integrate as one period, and no ramp spans the gap.
    joined = counts_of(d, 0, n1) + counts_of(d, n1, n1 + n2)
    expected = expected_kpis(d, np.full(n1 + n2, 2.0), joined)
    done = kpi_cli("--db", str(path))
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    assert_same_kpis(got, expected)
    assert got["energy_wh"]["E_load"] == pytest.approx(
        float(np.sum(np.maximum(d["load_w"], 0))) * 2.0 / 3600.0
    )
    assert got["meta"]["gaps"] == 1 and got["meta"]["gap_s"] == pytest.approx(5402.0)

    # A window: rows 100 .. 999 only (ISO times, the end excluded).
    lo, hi = 100, 1000
    iso = [dt.datetime.fromtimestamp(float(t[i]), dt.UTC).isoformat() for i in (lo, hi)]
    sub = {k: v[lo:hi] for k, v in d.items()}
    expected = expected_kpis(sub, 2.0, counts_of(d, lo, hi))
    done = kpi_cli("--db", str(path), "--from", iso[0], "--to", iso[1])
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    assert got["meta"]["rows"] == hi - lo
    assert_same_kpis(got, expected)


def test_kpi_cli_counts_ramps_with_the_step_of_each_period(tmp_path: Path) -> None:
    n1, n2 = 1000, 1500  # 2 s, then the period edited live to 1 s
    d = synthetic(n1 + n2, seed=3)
    t = np.concatenate([T0 + 2.0 * np.arange(n1), T0 + 2.0 * n1 + 1.0 * np.arange(n2)])
    path = tmp_path / "t.sqlite"
    write_db(path, t, d)
    nominal = 1.0  # the median step
    segments = ramp_segments(t, nominal)
    assert segments == [(0, n1 + 1, 2.0), (n1, n1 + n2, 1.0)]
    joined = counts_of(d, 0, 0, nominal)
    for lo, hi, step in segments:
        joined += counts_of(d, lo, hi, step)
    dt_s = np.concatenate([np.full(n1, 2.0), np.full(n2, 1.0)])
    done = kpi_cli("--db", str(path))
    assert done.returncode == 0, done.stderr
    assert_same_kpis(json.loads(done.stdout), expected_kpis(d, dt_s, joined))


def test_kpi_cli_refuses_bad_input_with_one_line(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite"
    with TelemetryWriter(path) as writer:
        writer.append(row(0))
    cases = [
        (["--db", str(tmp_path / "missing.sqlite")], "no telemetry database"),
        (["--db", str(path), "--from", "yesterday"], "--from: not an ISO 8601"),
        (["--db", str(path), "--from", "2018-01-02", "--to", "2018-01-01"], "must be before"),
        (["--db", str(path), "--from", "2019-01-01"], "no cycles between"),
    ]
    for args, message in cases:
        done = kpi_cli(*args)
        assert done.returncode == 2, args
        assert message in done.stderr
        assert done.stdout == ""
        assert "Traceback" not in done.stderr


def test_kpi_on_telemetry_without_a_usable_row_fails_in_one_line(tmp_path: Path) -> None:
    """A day of fallback (every measurement missing): before, every KPI n/a and exit 0."""
    path = tmp_path / "t.sqlite"
    with TelemetryWriter(path) as writer:
        for k in range(30):
            writer.append(row(k, pv_w=None, load_w=None, grid_w=None, battery_w=None, soc=None,
                              mode="fallback", reason="missing-pv", faults=("pv-meter",)))  # fmt: skip
    done = kpi_cli("--db", str(path))
    assert done.returncode == 2 and done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "none of the 30 cycles in the window has the measured powers" in lines[0]
    report = subprocess.run([sys.executable, "-m", "controller.cli", "report", "--db", str(path), "--out",
                             str(tmp_path / "report")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert report.returncode == 2, report.stdout
    lines = report.stderr.strip().splitlines()
    assert len(lines) == 1 and "none of the 30 cycles" in lines[0] and "Traceback" not in report.stderr
