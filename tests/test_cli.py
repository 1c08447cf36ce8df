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
            takes_value = action.option_strings and not isinstance(action, argparse._StoreTrueAction)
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
    assert capsys.readouterr().out.splitlines() == [f"vrfb-ems {version()}"] * 2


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
        cmd = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", sys.executable, "-m",
               "controller.cli", "simulate", "--strategy", "scm", "--no-plots", "--timeseries", "none",
               "--out", str(folder / "out")]  # fmt: skip
        done = subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        assert (folder / "out" / "kpis.json").is_file()
        assert any(p.name.startswith("vrfb-ems-numba-") for p in folder.iterdir())
    finally:
        shutil.rmtree(folder, ignore_errors=True)
