"""Safety at the edges, each case against real processes: one controller per device whatever its data
folder, a second writer seen and left alone, a stop during an inverter outage that still confirms 0 W, a
start on a full disk and on a corrupt telemetry file (the daemon controls all the same)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient

from config import Config
from simulator.plant import Plant
from tests.ipma_server import IpmaServer
from tests.plant_helpers import T0_UTC, ramp_profiles
from tests.ports import listening_socket
from tests.test_daemon import (
    START_PV_S,
    WAIT_S,
    config_doc,
    daemon,
    ipma_document,
    rows,
    sunny_plant,
    wait_for,
    write_yaml,
)

pytestmark = pytest.mark.slow  # real processes: left out by `tasks.py test --fast`

SETPOINT = 200  # the Ingeteam map's active_power_setpoint, holding, int16 W


@pytest.fixture
def ipma(ipma_server: IpmaServer) -> IpmaServer:
    ipma_server.daily(ipma_document())
    return ipma_server


@pytest.fixture
def lock_dirs(tmp_path: Path) -> dict[str, str]:
    """The lock folders of this test alone (every process of the test shares them)."""
    folder = tmp_path / "locks"
    folder.mkdir()
    return {"VRFB_EMS_LOCK_DIRS": str(folder)}


@contextlib.asynccontextmanager
async def realtime_plant() -> AsyncIterator[Plant]:
    """The sunny ramp on the wall clock (the daemon on its own system clock, as in production)."""
    profiles = ramp_profiles(pv_w_per_s=2.0, load_w=1000.0, hours=2.0)
    async with Plant(Config(), "realtime", profiles=profiles, start=T0_UTC + START_PV_S, meters_port=0,
                     inverter_port=0, control_port=0) as plant:  # fmt: skip
        yield plant


# --- one controller per device ---------------------------------------------------------------------------


async def test_a_second_controller_of_one_inverter_is_refused_whatever_its_data_folder(
    tmp_path: Path, ipma: IpmaServer, lock_dirs: dict[str, str]
) -> None:
    """Before: both started and fought (the grid swung 51 <-> 1,249 W every few seconds)."""
    async with sunny_plant() as plant:
        first = write_yaml(tmp_path / "a.yaml", config_doc(plant, tmp_path / "data-a", ipma.base_url))
        second = write_yaml(tmp_path / "b.yaml", config_doc(plant, tmp_path / "data-b", ipma.base_url))
        async with daemon(first, tmp_path / "a.log", env=lock_dirs) as a:
            await wait_for("the first daemon's cycles", lambda: plant.state.tick >= 5, a)
            async with daemon(second, tmp_path / "b.log", env=lock_dirs) as b:
                async with asyncio.timeout(10.0):
                    code = await b.proc.wait()
            out = (tmp_path / "b.log").read_text(encoding="utf-8")
            port = plant.ports.inverter
            commission = await asyncio.to_thread(
                subprocess.run,
                [sys.executable, "-m", "controller.cli", "commission", "battery-inverter", "--step", "500",
                 "--config", str(second)],
                capture_output=True, text=True, timeout=60, env={**os.environ, **lock_dirs},
            )  # fmt: skip
            assert a.proc.returncode is None, "the first one runs on"
            assert await a.stop() == 0, a.log_text()
    assert code == 1, out
    assert (
        f"the inverter at 127.0.0.1:{port} unit 1 is commanded by another vrfb-ems (PID {a.proc.pid}" in out
    )
    assert str(tmp_path / "data-a") in out, "the holder's data folder is named"
    assert not (tmp_path / "data-b" / "telemetry.sqlite").exists(), "refused before anything was opened"
    assert commission.returncode == 1
    lines = commission.stderr.strip().splitlines()
    assert len(lines) == 1 and f"is commanded by another vrfb-ems (PID {a.proc.pid}" in lines[0], lines


async def test_a_foreign_writer_is_seen_within_10_s_and_the_daemon_stops_commanding(
    tmp_path: Path, ipma: IpmaServer, lock_dirs: dict[str, str]
) -> None:
    """Another client writes the setpoint register every second (as `mbpoll` on a loop would)."""
    data = tmp_path / "data"
    async with realtime_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        async with daemon(cfg, tmp_path / "daemon.log", env=lock_dirs, clock="realtime") as d:
            await wait_for("the daemon charging", lambda: plant.state.setpoint_w < -500.0, d)
            client = AsyncModbusTcpClient("127.0.0.1", port=plant.ports.inverter, timeout=2.0)
            assert await client.connect()
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            seen: list[float] = []

            async def foreign() -> None:
                while True:
                    await client.write_register(SETPOINT, 1234, device_id=1)
                    await asyncio.sleep(1.0)

            writer = asyncio.create_task(foreign())
            try:
                await wait_for("foreign_writer", lambda: bool(d.events("foreign_writer")), d)
                seen.append(loop.time() - t0)
                await asyncio.sleep(4.0)  # the daemon leaves the inverter to the other writer
                held = plant.state.setpoint_w
            finally:
                writer.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await writer
                client.close()
            assert await d.stop() == 0, d.log_text()
    print(f"foreign writer seen {seen[0]:.1f} s after its first write")
    assert seen[0] < 10.0, f"seen after {seen[0]:.1f} s"
    assert held == 1234.0, "nothing of this daemon's reached the inverter since"
    (event,) = d.events("foreign_writer")
    assert "another writer commands it" in event["detail"]
    telemetry = rows(data / "telemetry.sqlite")
    after = [r for r in telemetry if "inverter:foreign-writer" in (r["faults"] or "")]
    assert len(after) >= 3 and all(r["battery_cmd_w"] is None for r in after)
    assert [e["fault"] for e in d.events("fault_started")].count("inverter:foreign-writer") == 1


# --- a stop that holds -----------------------------------------------------------------------------------


async def test_sigterm_in_an_inverter_outage_confirms_zero_once_it_answers(
    tmp_path: Path, ipma: IpmaServer, lock_dirs: dict[str, str]
) -> None:
    """The inverter silent for the first 5 s of the 10 s stop budget. Before: one 0.5 s attempt
    (`shutdown_setpoint_failed`), exit after 2.7 s, the inverter left at 1,253 W until its own revert."""
    data = tmp_path / "data"
    async with realtime_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        async with daemon(cfg, tmp_path / "daemon.log", env=lock_dirs, clock="realtime") as d:
            await wait_for("the daemon charging", lambda: plant.state.setpoint_w < -500.0, d)
            plant.inject("inverter", "silent")
            await wait_for("the outage seen", lambda: any(e["fault"] == "inverter" for e in
                                                          d.events("fault_started")), d)  # fmt: skip
            before = plant.state.setpoint_w
            d.proc.send_signal(15)
            await asyncio.sleep(5.0)
            assert d.proc.returncode is None, "still trying to tell the inverter"
            plant.clear("inverter")
            async with asyncio.timeout(WAIT_S):
                code = await d.proc.wait()
            after = plant.state.setpoint_w
    assert before < -500.0
    assert code == 0, d.log_text()
    assert after == 0.0, "0 W reached the inverter before the daemon exited"
    (written,) = d.events("shutdown_setpoint_written")
    assert written["confirmed"] is True and written["attempts"] > 1
    assert d.events("daemon_stopped")[0]["shutdown_confirmed"] is True


# --- control does not depend on telemetry ---------------------------------------------------------------


@contextlib.contextmanager
def tiny_filesystem(path: Path, size: str = "256k") -> Iterator[Path]:
    """A tmpfs of `size` at `path` (root only; the test is skipped elsewhere)."""
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, text=True, check=False)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()[:100]}): needs root")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, check=False)


def fill(folder: Path) -> Path:
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"\0" * 4096)
    finally:
        os.close(fd)
    return filler


def written(db: Path) -> bool:
    try:
        return db.is_file() and bool(rows(db))
    except sqlite3.Error:  # being made
        return False


def healthz(port: int) -> dict[str, Any]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as reply:
            doc: dict[str, Any] = json.load(reply)
    except urllib.error.HTTPError as exc:  # 503: the body still says why
        doc = json.load(exc)
    except (OSError, ValueError):
        return {}
    return doc


@pytest.mark.skipif(shutil.which("mount") is None, reason="no mount command")
async def test_a_daemon_started_on_a_full_disk_controls_and_says_telemetry_is_degraded(
    tmp_path: Path, ipma: IpmaServer, lock_dirs: dict[str, str]
) -> None:
    """Before: `No space left on device` at start, exit 1: after a reboot with the disk full, no
    controller at all."""
    with tiny_filesystem(tmp_path / "disk") as disk:
        data = disk / "data"
        data.mkdir()
        filler = fill(disk)
        async with sunny_plant() as plant, contextlib.AsyncExitStack() as stack:
            listen = stack.enter_context(listening_socket())
            port = listen.getsockname()[1]
            doc = config_doc(plant, data, ipma.base_url)
            doc["observability"]["metrics_port"] = port
            cfg = write_yaml(tmp_path / "site.yaml", doc)
            async with daemon(cfg, tmp_path / "daemon.log", env=lock_dirs, listen=listen) as d:
                await wait_for("cycles with the disk full", lambda: plant.state.tick >= 20, d)
                charging = plant.state.setpoint_w
                full = await asyncio.to_thread(healthz, port)
                filler.unlink()  # space comes back
                await wait_for("the telemetry written", lambda: written(data / "telemetry.sqlite"), d)
                await wait_for("healthy again", lambda: healthz(port).get("status") == "ok", d)
                assert await d.stop() == 0, d.log_text()
            telemetry = rows(data / "telemetry.sqlite")
    assert charging < -500.0, "the daemon commanded the battery while its disk was full"
    assert full.get("status") == "degraded" and "telemetry" in full.get("degraded", {}), full
    assert d.events("data_dir_unavailable") or d.events("data_dir_lock_without_pid")
    assert len(telemetry) >= 20, "the rows kept in memory were written once space came back"


async def test_a_corrupt_telemetry_file_is_moved_aside_and_a_new_one_started(
    tmp_path: Path, ipma: IpmaServer, lock_dirs: dict[str, str]
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "telemetry.sqlite").write_bytes(b"this is not an SQLite file\n" * 100)
    async with sunny_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        async with daemon(cfg, tmp_path / "daemon.log", env=lock_dirs) as d:
            await wait_for("10 cycles", lambda: plant.state.tick >= 10, d)
            assert await d.stop() == 0, d.log_text()
    aside = [p for p in data.iterdir() if p.name.startswith("telemetry.sqlite.corrupt-")]
    assert len(aside) == 1 and aside[0].read_bytes().startswith(b"this is not an SQLite file")
    assert len(rows(data / "telemetry.sqlite")) >= 10
    assert "moved aside" in d.log_text()
