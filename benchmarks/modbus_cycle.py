"""Benchmark: the Modbus I/O of one control cycle against the software plant on loopback.

One cycle = read the PV meter, the grid meter and the battery inverter (concurrently, as the daemon's
read phase does), then write the inverter's setpoint (a new value every cycle, so every cycle really
writes and reads back). Drivers are the project's own (drivers.devices make_meter / make_inverter).

Prints JSON lines:
{"bench": "modbus_cycle", "plant": "subprocess", "cycles": 5000, "p50_ms": ..., "p99_ms": ...,
 "max_ms": ..., "target_p99_ms": 5.0}
{"bench": "modbus_cycle_stepped", "plant": "subprocess", "cycles": 5000, "cycles_per_s": ...,
 "tick_p50_ms": ..., "tick_p99_ms": ..., "target_cycles_per_s": 500}

The second line is the cycles per second a stepped plant sustains: each cycle is one tick of the plant
(POST /tick through the daemon's PlantSteppedClock) followed by the I/O above. The plant runs as its own
process by default (`vrfb-ems plant --clock stepped` on free ports), as in a HIL run; `--in-process`
serves it from the benchmark's own event loop instead.

    python benchmarks/modbus_cycle.py [--cycles N] [--in-process]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from config.schema import Config  # noqa: E402
from controller.daemon.clock import PlantSteppedClock  # noqa: E402
from drivers.devices import make_inverter, make_meter  # noqa: E402
from drivers.modbus import ConnectionPool  # noqa: E402

WARMUP_CYCLES = 200
HOST = "127.0.0.1"


def percentile(sorted_values: list[float], q: float) -> float:
    """The q-quantile (0..1) by the nearest-rank method."""
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q * len(sorted_values) + 0.5) - 1))
    return sorted_values[k]


@contextlib.asynccontextmanager
async def plant_subprocess() -> AsyncIterator[tuple[int, int, int]]:
    folder = tempfile.mkdtemp(prefix="vrfb-ems-bench-")
    ports_file = Path(folder) / "ports.json"
    args = [
        "-m", "controller.cli", "plant", "--clock", "stepped", "--start", "2018-01-03T10:00:00",
        "--meters-port", "0", "--inverter-port", "0", "--control-port", "0", "--ports-file", str(ports_file),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, *args, cwd=ROOT, stdout=asyncio.subprocess.PIPE, env=env
    )
    try:
        assert proc.stdout is not None
        while not (line := await proc.stdout.readline()).startswith(b"plant: clock"):
            if not line:
                raise RuntimeError(f"the plant did not start (exit code {await proc.wait()})")
        bound = json.loads(ports_file.read_text(encoding="utf-8"))  # written before the lines are printed
        yield bound["meters"], bound["inverter"], bound["control"]
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.communicate(), 30)
            except TimeoutError:
                proc.kill()
                await proc.communicate()
        shutil.rmtree(folder, ignore_errors=True)


@contextlib.asynccontextmanager
async def plant_in_process() -> AsyncIterator[tuple[int, int, int]]:
    from simulator.plant import Plant

    async with Plant(
        Config(), "stepped", start="2018-01-03T10:00:00", meters_port=0, inverter_port=0, control_port=0
    ) as plant:
        assert plant.ports.control is not None
        yield plant.ports.meters, plant.ports.inverter, plant.ports.control


async def bench(cycles: int, in_process: bool) -> list[dict[str, Any]]:
    config = Config()
    devs = config.devices
    serve = plant_in_process if in_process else plant_subprocess
    where = "in-process" if in_process else "subprocess"
    async with serve() as (meters_port, inverter_port, control_port):
        pool = ConnectionPool()
        pv = make_meter(devs.pv_meter.model_copy(update={"host": HOST, "port": meters_port}), pool=pool)
        grid = make_meter(devs.grid_meter.model_copy(update={"host": HOST, "port": meters_port}), pool=pool)
        inverter = make_inverter(
            devs.battery_inverter.model_copy(update={"host": HOST, "port": inverter_port}), pool=pool
        )
        clock = PlantSteppedClock(HOST, control_port, config.setpoints.control_period_s)
        await clock.start()

        async def cycle(i: int) -> None:
            await asyncio.gather(pv.read_power(), grid.read_power(), inverter.read_state())
            await inverter.command_power(-1000.0 if i % 2 else 1000.0)

        try:
            for i in range(WARMUP_CYCLES):
                await cycle(i)
            latencies = []
            for i in range(cycles):
                t0 = time.perf_counter()
                await cycle(i)
                latencies.append((time.perf_counter() - t0) * 1e3)

            ticks = []
            t_start = time.perf_counter()
            for i in range(cycles):
                t0 = time.perf_counter()
                await clock.sleep_until(clock.monotonic() + config.setpoints.control_period_s)
                ticks.append((time.perf_counter() - t0) * 1e3)
                await cycle(i)
            wall = time.perf_counter() - t_start
        finally:
            for device in (pv, grid, inverter):
                await device.close()
            pool.close()
    latencies.sort()
    ticks.sort()
    return [
        {
            "bench": "modbus_cycle", "plant": where, "cycles": cycles,
            "p50_ms": round(percentile(latencies, 0.50), 3), "p99_ms": round(percentile(latencies, 0.99), 3),
            "max_ms": round(latencies[-1], 3), "target_p99_ms": 5.0,
        },
        {
            "bench": "modbus_cycle_stepped", "plant": where, "cycles": cycles,
            "cycles_per_s": round(cycles / wall, 1), "tick_p50_ms": round(percentile(ticks, 0.50), 3),
            "tick_p99_ms": round(percentile(ticks, 0.99), 3), "target_cycles_per_s": 500,
        },
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--cycles", type=int, default=5000, help="measured cycles (at least 2000)")
    parser.add_argument("--in-process", action="store_true", help="serve the plant from this process")
    args = parser.parse_args(argv)
    if args.cycles < 2000:
        parser.error("--cycles must be at least 2000 for a meaningful p99")
    for line in asyncio.run(bench(args.cycles, args.in_process)):
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
