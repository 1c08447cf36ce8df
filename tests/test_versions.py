"""`vrfb-ems --version` and `vrfb-ems doctor`: the installed versions against the environment's lock."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from controller import cli, versions


def test_version_names_the_project_and_its_key_dependencies() -> None:
    done = subprocess.run([sys.executable, "-m", "controller.cli", "--version"], capture_output=True,
                          text=True, timeout=60, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith(f"vrfb-ems {metadata.version('vrfb-ems')} (Python ")
    for name in ("pymodbus", "numpy", "numba", "pydantic", "apscheduler", "pvlib"):
        assert any(line.split()[:2] == [name, metadata.version(name)] for line in lines), name
    assert len(done.stderr.splitlines()) <= 1  # a drift warning is one line


def lock_with(tmp_path: Path, **changed: str) -> Path:
    have = versions.installed()
    pins = {**have, **changed}
    path = tmp_path / "vrfb-ems.lock"
    path.write_text("# a lock\n" + "".join(f"{n}=={v}\n" for n, v in sorted(pins.items())), encoding="utf-8")
    return path


def test_doctor_passes_when_every_package_is_at_its_locked_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    lock = lock_with(tmp_path)
    monkeypatch.setattr(versions, "environment_lock", lambda: lock)
    assert cli.main(["doctor"]) == 0
    out, err = capsys.readouterr()
    assert f"{lock}: every package at its locked version" in out and err == ""


def test_doctor_warns_in_one_line_and_fails_on_drift(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    lock = lock_with(tmp_path, pymodbus="3.16.1", **{"not-installed-pkg": "1.0"})
    monkeypatch.setattr(versions, "environment_lock", lambda: lock)
    assert cli.main(["doctor"]) == 1
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: 2 installed package(s) differ from the lock")
    assert f"pymodbus {metadata.version('pymodbus')} (locked 3.16.1)" in lines[0]
    assert "not-installed-pkg missing (locked 1.0)" in lines[0]
    with pytest.raises(SystemExit) as stop:  # --version warns the same and still exits 0
        cli.build_parser().parse_args(["--version"])
    assert stop.value.code == 0
    assert "pymodbus" in capsys.readouterr().err


def test_an_environment_without_a_lock_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(versions, "environment_lock", lambda: None)
    assert cli.main(["doctor"]) == 0
    assert "none recorded for this environment" in capsys.readouterr().out
