"""The `vrfb-ems` commands on bad input, as real processes: one line under 300 characters, a clear exit
code (2; 1 for check-config), never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
