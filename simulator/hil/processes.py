"""The processes of a HIL run: `vrfb-ems plant` and `vrfb-ems run` as children, their logs, their
start-up and their stop (SIGTERM, then SIGKILL). Every wait has a deadline."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from simulator.plant.plant import PlantPorts

START_TIMEOUT_S = 120.0  # the first start compiles the numba code: allow for a slow machine
STOP_TIMEOUT_S = 15.0


class HilError(RuntimeError):
    """A HIL run that could not be carried out (a process failed to start or died)."""


def cli_command(*args: str) -> list[str]:
    """`vrfb-ems ARGS` as a subprocess command line, with this interpreter."""
    return [sys.executable, "-m", "controller.cli", *args]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now, for a child process to bind (the demo's live page): the port is let
    go before the child binds it, so another process could take it in between; the child then fails to
    start with a clear error. Runs that must not race give the child port 0 and read its ports file."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def get_json(url: str, timeout_s: float = 2.0) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=timeout_s) as reply:
        data: dict[str, Any] = json.load(reply)
        return data


def wait_for_ports(proc: subprocess.Popen[bytes], ports_file: Path, log_path: Path) -> PlantPorts:
    """Wait until a plant started with ``--ports-file`` serves: the ports it bound. HilError if it died
    or hung."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if ports_file.is_file():
            ports = json.loads(ports_file.read_text(encoding="utf-8"))
            devices = {str(k): int(v) for k, v in (ports.get("devices") or {}).items()}
            return PlantPorts(int(ports["meters"]), int(ports["inverter"]), ports.get("control"), devices)
        if proc.poll() is not None:
            tail = log_path.read_text(encoding="utf-8", errors="replace")[-2000:]
            raise HilError(f"the plant exited with code {proc.returncode} at start-up:\n{tail}")
        time.sleep(0.1)
    raise HilError(f"the plant did not serve within {START_TIMEOUT_S:g} s (no {ports_file.name})")


@contextlib.contextmanager
def plant_process(
    doc: dict[str, Any], out: Path, args: list[str], log_path: Path
) -> Iterator[tuple[subprocess.Popen[bytes], PlantPorts]]:
    """`vrfb-ems plant` on ports it binds itself (no port is picked here and bound later by another
    process), with the configuration `doc`; yields the process and its ports once it serves."""
    plant_cfg = out / "hil-plant.yaml"
    plant_cfg.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    ports_file = out / "plant-ports.json"
    ports_file.unlink(missing_ok=True)
    cmd = cli_command("plant", "--config", str(plant_cfg), "--meters-port", "0", "--inverter-port", "0",
                      "--control-port", "0", "--ports-file", str(ports_file), *args)  # fmt: skip
    with run_process(cmd, log_path) as proc:
        yield proc, wait_for_ports(proc, ports_file, log_path)


def wait_for_plant(proc: subprocess.Popen[bytes], control_url: str, log_path: Path) -> dict[str, Any]:
    """Wait until the plant's control interface answers; its first state. HilError if it died or hung."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(encoding="utf-8", errors="replace")[-2000:]
            raise HilError(f"the plant exited with code {proc.returncode} at start-up:\n{tail}")
        with contextlib.suppress(OSError, ValueError):
            return get_json(f"{control_url}/state")
        time.sleep(0.2)
    raise HilError(f"the plant did not answer on {control_url} within {START_TIMEOUT_S:g} s")


@contextlib.contextmanager
def run_process(cmd: list[str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run `cmd` with its output in `log_path`; on leaving, SIGTERM it, SIGKILL after `STOP_TIMEOUT_S`."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=env)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
