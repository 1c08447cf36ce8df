"""`vrfb-ems report`: the simulator's plots and KPI table for real telemetry (SQLite written by the daemon's
writer), the KPI table equal to `vrfb-ems kpi`'s, the rows exported, long periods as daily aggregates."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from controller.daemon.record import CycleRecord
from tests.test_architecture import without_sim_stack
from tests.test_page import DAY0, ROWS, synthetic_day, write_rows

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

PNG = b"\x89PNG\r\n\x1a\n"


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "controller.cli", *args], capture_output=True, text=True,
                          timeout=300, check=False)  # fmt: skip


@pytest.fixture(scope="module")
def day_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = tmp_path_factory.mktemp("report") / "telemetry.sqlite"
    write_rows(db, synthetic_day())
    return db


def test_a_days_report_has_the_plots_the_rows_and_the_kpi_table_of_vrfb_ems_kpi(
    day_db: Path, tmp_path: Path
) -> None:
    out = tmp_path / "day"
    res = cli("report", "--db", str(day_db), "--day", "2018-01-02", "--out", str(out))
    assert res.returncode == 0, res.stderr
    kpi = cli("kpi", "--db", str(day_db), "--from", "2018-01-02T00:00:00Z", "--to", "2018-01-03T00:00:00Z")
    assert kpi.returncode == 0, kpi.stderr
    assert (out / "kpi_table.txt").read_text(encoding="utf-8") == kpi.stderr, "the table vrfb-ems kpi prints"
    assert json.loads((out / "kpis.json").read_text(encoding="utf-8")) == json.loads(kpi.stdout)
    for name in ("soc.png", "ramps.png", "kpis.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    table4 = (out / "table4.txt").read_text(encoding="utf-8")
    assert table4.startswith("KPI [%]") and "SCM+RR+WF" in table4 and "paper" in table4
    rows = pq.read_table(out / "rows.parquet")
    assert rows.num_rows == ROWS and {"t_utc", "soc", "mode", "faults"} <= set(rows.column_names)
    assert "every row" in res.stdout


def day_at_60s(day: int) -> list[CycleRecord]:
    t = DAY0 + day * 86400.0 + 60.0 * np.arange(1440)
    hour = (t - t[0]) / 3600.0
    pv = np.clip((3000.0 + 500 * day) * np.sin((hour - 8.0) / 9.0 * np.pi), 0.0, None)
    bat = np.clip(900.0 - pv, -5000.0, 5000.0)
    return [CycleRecord(t_utc=float(t[i]), pv_w=float(pv[i]), load_w=900.0, grid_w=float(900.0 - pv[i] - bat[i]),
                        battery_cmd_w=float(bat[i]), battery_w=float(bat[i]), soc=0.3 + 0.01 * day, mode="scm",
                        strategy="scm") for i in range(1440)]  # fmt: skip


def test_a_long_period_is_read_a_day_at_a_time_and_drawn_as_daily_aggregates(tmp_path: Path) -> None:
    db = tmp_path / "telemetry.sqlite"
    write_rows(db, [r for day in range(9) for r in day_at_60s(day)])
    out = tmp_path / "period"
    res = cli("report", "--db", str(db), "--out", str(out), "--export", "csv")
    assert res.returncode == 0, res.stderr
    assert "daily aggregates" in res.stdout
    with open(out / "daily.csv", newline="", encoding="utf-8") as f:
        daily = list(csv.DictReader(f))
    assert [d["day"] for d in daily] == [f"2018-01-{2 + i:02d}" for i in range(9)]
    assert [int(d["rows"]) for d in daily] == [1440] * 9
    assert float(daily[8]["pv_kwh"]) > float(daily[0]["pv_kwh"])
    for name in ("daily.png", "soc.png", "kpis.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    assert not (out / "ramps.png").exists(), "no per-sample zoom over a long period"
    whole = json.loads(cli("kpi", "--db", str(db)).stdout)
    report = json.loads((out / "kpis.json").read_text(encoding="utf-8"))
    for key in ("E_pv", "E_load", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery"):
        assert report["energy_wh"][key] == pytest.approx(whole["energy_wh"][key], rel=1e-9), key
    assert report["SCR"] == pytest.approx(whole["SCR"], rel=1e-9)
    with open(out / "rows.csv", newline="", encoding="utf-8") as f:
        assert sum(1 for _ in csv.reader(f)) == 9 * 1440 + 1


def test_a_window_without_rows_or_a_file_that_is_not_telemetry_is_one_line(
    day_db: Path, tmp_path: Path
) -> None:
    res = cli("report", "--db", str(day_db), "--day", "2019-05-01", "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "no cycles" in res.stderr
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all")
    res = cli("report", "--db", str(junk), "--out", str(tmp_path / "y"))
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    res = cli(
        "report", "--db", str(day_db), "--day", "2018-01-02", "--to", "2018-01-03", "--out", str(tmp_path)
    )
    assert res.returncode == 2 and "--day" in res.stderr


def test_report_on_a_daemon_only_install_names_the_extra(day_db: Path, tmp_path: Path) -> None:
    res = without_sim_stack("report", "--db", str(day_db), "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    [line] = res.stderr.strip().splitlines()
    assert line.startswith("vrfb-ems report: needs the simulation stack") and line.endswith("'vrfb-ems[sim]'")


def test_an_out_that_holds_a_previous_report_is_refused_unless_force(day_db: Path, tmp_path: Path) -> None:
    """Before: a second report into the same --out overwrote the first without a word (exit 0)."""
    out = tmp_path / "day"
    args = ("report", "--db", str(day_db), "--day", "2018-01-02", "--no-plots", "--out", str(out))
    first = cli(*args, "--export", "csv")
    assert first.returncode == 0, first.stderr
    (out / "kpi_table.txt").write_text("the operator's annotated copy\n", encoding="utf-8")
    (out / "notes.txt").write_text("not the report's\n", encoding="utf-8")
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    again = cli(*args)
    assert again.returncode == 2, again.stderr
    [line] = again.stderr.strip().splitlines()
    assert line.startswith(f"vrfb-ems report: --out {out} holds a previous report (kpi_table.txt, "), line
    assert line.endswith("give a new or empty folder, or --force to replace it") and "Traceback" not in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before, "nothing was touched"

    forced = cli(*args, "--force")
    assert forced.returncode == 0, forced.stderr
    assert (out / "kpi_table.txt").read_text(encoding="utf-8").startswith("telemetry ")  # the new report's
    assert (out / "rows.parquet").is_file()
    assert not (out / "rows.csv").exists(), "the previous report's rows are not left beside the new ones"
    assert (out / "notes.txt").read_text(encoding="utf-8") == "not the report's\n"


def test_an_empty_folder_or_one_of_other_files_is_used_as_it_is(day_db: Path, tmp_path: Path) -> None:
    empty, other = tmp_path / "empty", tmp_path / "other"
    empty.mkdir()
    other.mkdir()
    (other / "telemetry-notes.txt").write_text("kept\n", encoding="utf-8")
    for out in (empty, other):
        res = cli("report", "--db", str(day_db), "--no-plots", "--export", "none", "--out", str(out))
        assert res.returncode == 0, res.stderr
        assert (out / "kpis.json").is_file() and res.stderr == ""
    assert (other / "telemetry-notes.txt").read_text(encoding="utf-8") == "kept\n"
