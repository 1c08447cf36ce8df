"""A site configuration pointed at a running software plant, and `vrfb-ems` commands run against it as
real processes (the plant serves from the test's own event loop meanwhile)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import yaml

from config import Config
from simulator.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 120.0  # a hang guard for a loaded 2-core machine; nothing here asserts on speed


def site_doc(plant: Plant, data_dir: Path, **sections: dict[str, Any]) -> dict[str, Any]:
    """The plant's configuration with the devices, the plant section and the data folder pointed at it."""
    doc = plant.config.model_dump(mode="json")
    ports = plant.ports
    doc["plant"].update(meters_port=ports.meters, inverter_port=ports.inverter)
    if ports.control is not None:
        doc["plant"]["control_port"] = ports.control
    for name, port in (("pv_meter", ports.meters), ("grid_meter", ports.meters),
                       ("battery_inverter", ports.inverter)):  # fmt: skip
        doc["devices"][name].update(host="127.0.0.1", port=port)
    doc["observability"]["metrics_port"] = 0
    doc["daemon"]["data_dir"] = str(data_dir)
    for section, values in sections.items():
        for key, value in values.items():
            if isinstance(value, dict):
                doc[section].setdefault(key, {}).update(value)
            else:
                doc[section][key] = value
    Config.model_validate(doc)
    return doc


def write_site(path: Path, doc: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


async def start_command(*args: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "controller.cli", *args,
        cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip


async def finish(proc: asyncio.subprocess.Process, timeout_s: float = WAIT_S) -> tuple[int, str, str]:
    try:
        async with asyncio.timeout(timeout_s):
            out, err = await proc.communicate()
    except TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        out, err = await proc.communicate()
        raise AssertionError(
            f"the command did not end within {timeout_s:g} s: {err.decode()[-2000:]}"
        ) from None
    assert proc.returncode is not None
    return proc.returncode, out.decode(errors="replace"), err.decode(errors="replace")


async def run_command(*args: str, timeout_s: float = WAIT_S) -> tuple[int, str, str]:
    """`vrfb-ems ARGS` as a process: exit code, stdout, stderr."""
    return await finish(await start_command(*args), timeout_s)


@contextlib.asynccontextmanager
async def killed_on_exit(proc: asyncio.subprocess.Process) -> AsyncIterator[asyncio.subprocess.Process]:
    try:
        yield proc
    finally:
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
