"""The `vrfb-ems` commands on bad input, as real processes: one line under 300 characters, a clear exit
code (2; 1 for check-config), never a traceback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

MAX_LINE = 300


def vrfb_ems(*args: str, cwd: Path | None = None, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.cli", *args],
        capture_output=True, text=True, timeout=timeout, cwd=cwd, errors="replace",
    )  # fmt: skip


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, text[-2000:]
    assert len(lines[0]) < MAX_LINE, lines[0]
    assert "Traceback" not in text
    return lines[0]


# --- check-config checks what run checks ----------------------------------------------------------------


def test_check_config_resolves_the_register_maps_and_lists_every_error(tmp_path: Path) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text(
        "devices:\n"
        "  pv_meter: {map: no-such-map, port: 5020, device_id: 1}\n"
        f"  battery_inverter: {{map: {tmp_path / 'missing.yaml'}, port: 5021}}\n",
        encoding="utf-8",
    )
    done = vrfb_ems("check-config", str(cfg))
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 2, done.stderr
    assert "devices.pv_meter.map" in lines[0] and "no register map named 'no-such-map'" in lines[0]
    assert "devices.battery_inverter.map" in lines[1] and "missing.yaml" in lines[1]
    assert all(len(ln) < MAX_LINE and ln.startswith(f"invalid: {cfg}") for ln in lines)

    run = vrfb_ems("run", "--config", str(cfg), "--max-cycles", "1")
    assert run.returncode == 2
    line = one_line(run.stderr)
    assert line.startswith("vrfb-ems run: ") and "no-such-map" in line and "[and 1 more error]" in line


def test_check_config_refuses_a_keepalive_the_inverter_would_revert_within(tmp_path: Path) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text("daemon:\n  setpoint_keepalive_s: 12\n", encoding="utf-8")  # the revert timeout is 10 s
    done = vrfb_ems("check-config", str(cfg))
    assert done.returncode == 1
    line = one_line(done.stderr)
    assert "daemon.setpoint_keepalive_s" in line and "revert timeout" in line


# --- no traceback from any command on any input ---------------------------------------------------------

HOSTILE_FILES = {
    "latin-1": "site:\n  name: \xc9vora\n".encode("latin-1"),
    "empty": b"",
    "nested": b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n",
    "oversized": b"site:\n  name: '" + b"x" * 2_000_000 + b"'\n",
}
CONFIG_COMMANDS = {
    "check-config": lambda f, out: ["check-config", f],
    "run": lambda f, out: ["run", "--config", f, "--max-cycles", "1"],
    "forecast": lambda f, out: ["forecast", "--config", f],
    "simulate": lambda f, out: [
        "simulate",
        "--config",
        f,
        "--out",
        out,
        "--no-plots",
        "--timeseries",
        "none",
    ],
    "ramps": lambda f, out: ["ramps", "--config", f, "--out", out],
    "plant": lambda f, out: ["plant", "--config", f],
    "probe": lambda f, out: ["probe", "grid-meter", "--config", f],
    "commission": lambda f, out: ["commission", "battery-inverter", "--step", "100", "--config", f],
    "hil": lambda f, out: ["hil", "--config", f, "--out", out, "--hours", "0.01"],
    "demo": lambda f, out: ["demo", "--config", f, "--out", out, "--hours", "0.01"],
}


def run_main(
    args: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> tuple[int, str]:
    """`vrfb-ems ARGS` in this process (one import for all cases); the exit code and stderr."""
    from controller.cli import main

    monkeypatch.setenv("NUMBA_DISABLE_JIT", os.environ.get("NUMBA_DISABLE_JIT", "0"))  # `run` sets it
    try:
        code = main(args)
    except SystemExit as exc:  # argparse
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("kind", list(HOSTILE_FILES))
@pytest.mark.parametrize("command", list(CONFIG_COMMANDS))
def test_every_command_refuses_a_hostile_configuration_in_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    command: str,
    kind: str,
) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_bytes(HOSTILE_FILES[kind])
    code, err = run_main(CONFIG_COMMANDS[command](str(cfg), str(tmp_path / "out")), capsys, monkeypatch)
    assert code == (1 if command == "check-config" else 2), err
    line = one_line(err)
    assert str(cfg) in line


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--pv-nameplate-w", "inf"],
        ["simulate", "--pv-nameplate-w", "nan"],
        ["simulate", "--annual-load-kwh", "1e300"],
        ["simulate", "--start", "0001-01-01T00:00:00"],
        ["ramps", "--start", "9999-12-31T23:59:59+00:00"],
        ["run", "--clock", "accelerated:inf"],
        ["run", "--clock", "accelerated:1e-300"],
        ["run", "--max-cycles", "-5"],
        ["run", "--clock", "accelerated:10", "--start", "9999-12-31T23:59:59+00:00"],
        ["run", "--until", "0001-01-01"],
        ["forecast", "--date", "9999-12-31"],
        ["forecast", "--ipma-base-url", "http://[::1"],
        ["forecast", "--ipma-base-url", "http://" + "a" * 5000 + "/x"],
        ["kpi", "--db", "x.sqlite", "--from", "0001-01-01"],
        ["plant", "--meters-port", "99999"],
        ["plant", "--control-port", "-1"],
        ["plant-fault", "pv-meter", "silent", "--port", "99999"],
        ["plant-fault", "pv-meter", "exception", "--code", "0xZZ"],
        ["hil", "--hours", "inf"],
        ["hil", "--clock", "accelerated:inf"],
        ["demo", "--clock", "accelerated:1e-300"],
        ["plant", "--clock", "accelerated:1e9"],
        ["hil", "--hours", "1e300"],
        ["hil", "--start", "0001-01-01"],
        ["demo", "--hours", "-1"],
        ["demo", "--start", "0001-01-01"],
        ["probe", "no-such-device"],
        ["probe", "x" * 5000],
        ["commission", "battery-inverter"],
        ["commission", "battery-inverter", "--step", "nan"],
        ["commission", "battery-inverter", "--step", "-100"],
        ["commission", "battery-inverter", "--step", "100", "--hold", "1e9"],
        ["commission", "battery-inverter", "--step", "100", "--t90-max", "0"],
        ["commission", "pv-meter", "--step", "100"],
        ["commission", "battery-inverter", "--step", "1e5"],
        ["no-such-command"],
        ["simulate", "--out", ""],  # before: exit 0, kpis.json written into the current folder
        ["report", "--db", "x.sqlite", "--out", " "],
        ["simulate", "--out", str(Path(__file__))],  # a file, not a folder (before: a raw [Errno 17])
    ],
    ids=lambda a: " ".join(a)[:40],
)
def test_bad_command_line_values_are_refused_in_one_line_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, args: list[str]
) -> None:
    needs_out = args[0] in ("simulate", "ramps", "hil", "demo")
    full = [*args, "--out", str(tmp_path / "out")] if needs_out else args
    code, err = run_main(full, capsys, monkeypatch)
    assert code == 2, err
    one_line(err)


def _db(path: Path, *sql: str) -> Path:
    import sqlite3

    with sqlite3.connect(path) as conn:
        for q in sql:
            conn.execute(q)
    return path


@pytest.mark.parametrize(
    "make",
    [
        lambda p: p.write_bytes(b""),
        lambda p: p.write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 20),
        lambda p: p.write_bytes("\xe9t\xe9".encode("latin-1")),
        lambda p: _db(p, "CREATE TABLE cycles (id INTEGER, t_utc REAL)"),  # no meta table
        lambda p: _db(p, "CREATE TABLE meta (key TEXT, value TEXT)", "CREATE TABLE cycles (id INTEGER)"),
    ],
    ids=["empty", "garbage", "latin-1", "no-meta", "no-columns"],
)
def test_kpi_refuses_a_hostile_database_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, make: Any
) -> None:
    db = tmp_path / "t.sqlite"
    make(db)
    code, err = run_main(["kpi", "--db", str(db)], capsys, monkeypatch)
    assert code == 2, err
    assert "internal error" not in one_line(err)


def test_kpi_refuses_a_value_of_another_type_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from controller.daemon.telemetry import TelemetryWriter

    writer = TelemetryWriter(tmp_path / "t.sqlite")
    writer.close()
    _db(
        tmp_path / "t.sqlite",
        "INSERT INTO cycles (t_utc, load_w, mode, reason) VALUES (1.0, 'abc', 'scm', 'none')",
    )
    code, err = run_main(["kpi", "--db", str(tmp_path / "t.sqlite")], capsys, monkeypatch)
    assert code == 2, err
    assert "load_w" in one_line(err)


@pytest.fixture(scope="module")
def telemetry_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A good telemetry file of the daemon's writer with the meta of the default configuration, over 1 MB
    (12000 rows at 2 s): the file the hostile ones below are made from."""
    from config.schema import Config
    from controller.daemon.telemetry import TelemetryWriter, config_meta
    from tests.test_page import synthetic_day

    db = tmp_path_factory.mktemp("telemetry") / "good.sqlite"
    with TelemetryWriter(db, meta=config_meta(Config()), retention_days=None, batch_rows=5000) as writer:
        for record in synthetic_day(12_000):
            assert writer.append(record)
        assert writer.flush(timeout_s=60.0)
    assert db.stat().st_size > 1_004_096
    return db


def _overwrite(path: Path, offset: int, data: bytes) -> Path:
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)
    return path


def _spoil_last_index_leaf(path: Path) -> Path:
    """0xff over the t_utc index's last leaf page: what MAX(t_utc) reads (dbstat names the page)."""
    import sqlite3

    conn = sqlite3.connect(path)
    try:
        (size,) = conn.execute("PRAGMA page_size").fetchone()
        (page,) = conn.execute(
            "SELECT MAX(pageno) FROM dbstat WHERE name = 'cycles_t_utc' AND pagetype = 'leaf'"
        ).fetchone()
    finally:
        conn.close()
    return _overwrite(path, (page - 1) * size, b"\xff" * size)


NULL_T_UTC = (  # a cycles table without the writer's NOT NULL, then NULL (what SQLite stores for a NaN)
    "DROP VIEW cycles_iso",
    "CREATE TABLE loose AS SELECT * FROM cycles",
    "DROP TABLE cycles",
    "ALTER TABLE loose RENAME TO cycles",
    "UPDATE cycles SET t_utc = NULL WHERE id % 10 = 0",
)
HOSTILE_TELEMETRY: dict[str, tuple[Any, str]] = {  # how to spoil the good file, and what the line names
    "infinite t_utc": (
        lambda p: _db(p, "UPDATE cycles SET t_utc = 9e999 WHERE id = (SELECT MAX(id) FROM cycles)"),
        "t_utc",
    ),
    "NaN t_utc every 10th row": (lambda p: _db(p, *NULL_T_UTC), "t_utc"),
    "t_utc -1e20 and pv_w text": (
        lambda p: _db(
            p,
            "UPDATE cycles SET pv_w = 'hello' WHERE id % 7 = 0",
            "UPDATE cycles SET t_utc = -1e20 WHERE id = 5",
        ),
        "t_utc",
    ),
    "t_utc in 2300": (lambda p: _db(p, "UPDATE cycles SET t_utc = 10471132800 WHERE id = 3"), "t_utc"),
    "meta garbage": (lambda p: _db(p, "UPDATE meta SET value = 'garbage{'"), "garbage{"),
    "meta nameplate_w nan": (
        lambda p: _db(p, "INSERT OR REPLACE INTO meta VALUES ('nameplate_w', 'nan')"),
        "nameplate_w",
    ),
    "meta control_period_s 0": (
        lambda p: _db(p, "INSERT OR REPLACE INTO meta VALUES ('control_period_s', '0')"),
        "control_period_s",
    ),
    "meta timezone unknown": (
        lambda p: _db(p, "INSERT OR REPLACE INTO meta VALUES ('timezone', 'Mars/Olympus')"),
        "timezone",
    ),
    "4096 bytes of 0xff at 1000000": (lambda p: _overwrite(p, 1_000_000, b"\xff" * 4096), "malformed"),
    "the t_utc index's last page spoilt": (_spoil_last_index_leaf, "malformed"),
}


@pytest.mark.parametrize("kind", list(HOSTILE_TELEMETRY))
@pytest.mark.parametrize("command", ["kpi", "report"])
def test_kpi_and_report_refuse_a_hostile_telemetry_file_in_one_line(
    telemetry_db: Path, tmp_path: Path, command: str, kind: str
) -> None:
    """Both commands check the file with `check_telemetry` before reading: exit 2, one line naming what is
    wrong. `report` used to loop without end over the days up to an infinite t_utc (a real process with a
    timeout here, so the old code fails instead of hanging the run)."""
    import shutil

    make, named = HOSTILE_TELEMETRY[kind]
    db = tmp_path / "t.sqlite"
    shutil.copyfile(telemetry_db, db)
    make(db)
    args = ["kpi", "--db", str(db)]
    if command == "report":
        args = ["report", "--db", str(db), "--out", str(tmp_path / "out"), "--no-plots", "--export", "none"]
    done = vrfb_ems(*args, timeout=300)
    assert done.returncode == 2, done.stderr
    line = one_line(done.stderr)
    assert "internal error" not in line and named in line, line


def test_kpi_and_report_refuse_a_file_with_only_a_text_t_utc(tmp_path: Path) -> None:
    db = _db(tmp_path / "t.sqlite", "CREATE TABLE meta (key, value)", "CREATE TABLE cycles (id, t_utc)",
             "INSERT INTO cycles VALUES (1, 'abc')")  # fmt: skip
    for args in (["kpi", "--db", str(db)], ["report", "--db", str(db), "--out", str(tmp_path / "out")]):
        done = vrfb_ems(*args)
        assert done.returncode == 2, done.stderr
        line = one_line(done.stderr)
        assert "internal error" not in line and "t_utc" in line and "'abc'" in line, line


def test_report_refuses_an_out_that_is_a_regular_file_naming_out(telemetry_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "a-file"
    out.write_text("keep me\n", encoding="utf-8")
    done = vrfb_ems("report", "--db", str(telemetry_db), "--out", str(out), "--no-plots", "--export", "none")
    assert done.returncode == 2, done.stderr
    line = one_line(done.stderr)
    assert "internal error" not in line and "--out" in line and str(out) in line, line
    assert out.read_text(encoding="utf-8") == "keep me\n"


def test_the_good_telemetry_file_is_reported(telemetry_db: Path, tmp_path: Path) -> None:
    """The check refuses none of what the daemon's writer wrote."""
    for args in (["kpi", "--db", str(telemetry_db)],
                 ["report", "--db", str(telemetry_db), "--out", str(tmp_path / "out"), "--no-plots"]):  # fmt: skip
        done = vrfb_ems(*args)
        assert done.returncode == 0, done.stderr


HOSTILE_DATA = {
    "latin-1": "time,P\n2018-01-01T00:00:00Z,1\n2018-01-01T00:00:02Z,\xe9\n".encode("latin-1"),
    "empty": b"",
    "nested": b"time,P\n" + b"[" * 100_000 + b",1\n" + b"]" * 100_000 + b",2\n",
    "oversized": b"time,P\n2018-01-01T00:00:00Z," + b"9" * 3_000_000 + b"\n2018-01-01T00:00:02Z,1\n",
}
DATA_COMMANDS = {
    "simulate --pv": lambda f, out: ["simulate", "--pv", f, "--pv-column", "P", "--out", out, "--no-plots"],
    "simulate --load": lambda f, out: [
        "simulate",
        "--load",
        f,
        "--load-column",
        "P",
        "--out",
        out,
        "--no-plots",
    ],
    "simulate --weather": lambda f, out: ["simulate", "--weather", f, "--out", out, "--no-plots"],
    "ramps --pv": lambda f, out: ["ramps", "--pv", f, "--pv-column", "P", "--out", out],
    "kpi --db": lambda f, out: ["kpi", "--db", f],
}


@pytest.mark.parametrize("kind", list(HOSTILE_DATA))
@pytest.mark.parametrize("command", list(DATA_COMMANDS))
def test_every_command_refuses_a_hostile_data_file_in_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    command: str,
    kind: str,
) -> None:
    data = tmp_path / "input.csv"
    data.write_bytes(HOSTILE_DATA[kind])
    code, err = run_main(DATA_COMMANDS[command](str(data), str(tmp_path / "out")), capsys, monkeypatch)
    assert code == 2, err
    line = one_line(err)
    assert str(data) in line and "internal error" not in line


def _commands() -> dict[str, Any]:
    import argparse

    from controller.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_option_of_every_command_says_what_it_does_its_default_and_its_values() -> None:
    import argparse

    missing = []
    commands = _commands()
    assert {"run", "check-config", "forecast", "kpi", "status", "simulate", "report", "plant", "hil",
            "demo"} <= set(commands)  # fmt: skip
    for name, parser in commands.items():
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._VersionAction):
                continue
            text = action.help or ""
            where = f"{name} {'/'.join(action.option_strings) or action.dest}"
            if not text.strip():
                missing.append(f"{where}: no help")
                continue
            takes_value = action.option_strings and action.nargs != 0
            if takes_value and not action.required and "default" not in text:
                missing.append(f"{where}: no default said")
            default = action.default
            said = str(default) in text or (isinstance(default, float) and f"{default:g}" in text)
            if default not in (None, False, argparse.SUPPRESS) and not said:
                missing.append(f"{where}: default {default!r} not in {text!r}")
            if action.choices and action.metavar is not None:
                hidden = [c for c in action.choices if str(c) not in text]
                if hidden:
                    missing.append(f"{where}: values {hidden} not shown")
    assert missing == []


@pytest.mark.parametrize("command", ["run", "status", "kpi", "report", "simulate", "plant-fault"])
def test_version_answers_everywhere(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.cli import main, version

    assert main([command, "--version"]) == 0
    assert main(["--version"]) == 0
    lines = capsys.readouterr().out.splitlines()
    first = [n for n, line in enumerate(lines) if line.startswith(f"vrfb-ems {version()} (Python ")]
    assert len(first) == 2 and lines[first[0] : first[1]] == lines[first[1] :]  # the same report twice


@pytest.mark.slow
@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("setpriv") is None,
    reason="needs root and setpriv to run a command as a user who can write neither the install nor a home",
)
def test_a_user_who_can_write_neither_the_install_nor_a_home_can_still_simulate(tmp_path: Path) -> None:
    """Before: `internal error: RuntimeError: cannot cache function '_count_samples': no locator
    available` (exit 1) for any such user: numba found no folder to cache its compiled code in."""
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="vrfb-ems-nobody-"))
    try:
        folder.chmod(0o777)
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
        env.update(HOME="/nonexistent", TMPDIR=str(folder))
        as_nobody = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", sys.executable]
        readable = subprocess.run([*as_nobody, "-c", "import controller.cli"], cwd=folder, env=env,
                                  capture_output=True, text=True, timeout=120)  # fmt: skip
        if readable.returncode != 0:  # e.g. a checkout in a folder of mode 700: nothing to test there
            pytest.skip(f"the install cannot be read by nobody: {readable.stderr.strip()[-120:]}")
        cmd = [*as_nobody, "-m", "controller.cli", "simulate", "--strategy", "scm", "--no-plots",
               "--timeseries", "none", "--out", str(folder / "out")]  # fmt: skip
        done = subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        assert (folder / "out" / "kpis.json").is_file()
        assert any(p.name.startswith("vrfb-ems-numba-") for p in folder.iterdir())
    finally:
        shutil.rmtree(folder, ignore_errors=True)
