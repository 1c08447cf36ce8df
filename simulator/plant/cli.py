"""Serving the software plant until it is stopped, and switching a running plant's faults (what `vrfb-ems
plant` and `plant-fault` run); problems are `UserError`s."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from controller.errors import UserError
from simulator.plant.control_http import ControlClient, ControlError
from simulator.plant.faults import FaultError, FaultKind, ScheduledFault, parse_fault

if TYPE_CHECKING:
    from simulator.plant.plant import PlantPorts


def serve_plant(
    config_path: str | Path | None,
    clock: str = "realtime",
    start_iso: str | None = None,
    *,
    meters_port: int | None = None,
    inverter_port: int | None = None,
    control_port: int | None = None,
    truth: str | Path | None = None,
    ports_file: str | Path | None = None,
    faults_at: list[str] | None = None,
    duration_s: float | None = None,
    out: TextIO | None = None,
) -> int:
    """Serve the plant until SIGINT / SIGTERM (or for `duration_s` wall seconds); returns the exit code.

    Ports default to config.plant; 0 picks a free port (the printed lines say which, and `ports_file`, when
    given, receives them as JSON once they are bound: ``{"meters": .., "inverter": .., "control": ..}``,
    written whole or not at all, with every served device's port under ``"devices"``). `truth` names the
    truth log (CSV, or SQLite for .sqlite/.sqlite3/.db), flushed when the plant stops. `faults_at`:
    faults the plant switches on by itself, each ``H:DEVICE:KIND`` (at H hours of plant time). Exit
    codes: 0 after a clean stop, 2 for an invalid configuration, clock, start or fault schedule, 1 when a
    port or the truth log cannot be served or written.
    """
    from config import ConfigError, load_config
    from simulator.plant.clock import ClockSpecError, plant_clock
    from simulator.plant.plant import Plant, PlantError

    stream = out if out is not None else sys.stdout
    try:
        config = load_config(config_path)
        spec = plant_clock(clock)
        plant = Plant(
            config,
            spec,
            start=start_iso,
            meters_port=meters_port,
            inverter_port=inverter_port,
            control_port=control_port,
            truth=truth,
            faults_at=[ScheduledFault.parse(f) for f in faults_at or ()],
        )
    except (ConfigError, ClockSpecError, PlantError, FaultError) as exc:
        raise UserError(exc) from exc

    async def serve() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):  # before anything is printed: a stop is never missed
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        try:
            await plant.start()
        except PlantError as exc:
            raise UserError(exc, exit_code=1) from exc
        try:
            if ports_file is not None:
                _write_ports(Path(ports_file), plant.ports)
            for line in plant.describe():
                print(f"plant: {line}", file=stream)
            stream.flush()
            if duration_s is None:
                await stop.wait()
            else:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), duration_s)
        finally:
            await plant.stop()
        if plant.truth_error is not None:
            print("plant: stopped", file=stream)
            raise UserError(plant.truth_error, exit_code=1)
        print("plant: stopped", file=stream)
        return 0

    return asyncio.run(serve())


def _write_ports(path: Path, ports: PlantPorts) -> None:
    """The bound ports as JSON, renamed into place so that a reader never sees half a file."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps({"meters": ports.meters, "inverter": ports.inverter,
                                   "control": ports.control, "devices": ports.devices}),
                       encoding="utf-8")  # fmt: skip
    partial.replace(path)


def switch_fault(
    device: str,
    kind: str,
    port: int | None = None,
    *,
    host: str = "127.0.0.1",
    code: int | None = None,
    pattern: str | None = None,
    config_path: str | Path | None = None,
    out: TextIO | None = None,
) -> int:
    """Switch a fault of a running plant through its control interface; prints the faults in force.

    `port` defaults to config.plant.control_port (of `config_path`, or the embedded defaults). Exit codes:
    0 done, 2 invalid request (refused locally or by the plant), 1 no plant answering.
    """
    stream = out if out is not None else sys.stdout
    try:  # the kind, code and pattern here; the device by the plant, which knows what it serves
        if device.strip().lower() != "all":
            parse_fault(kind, code, pattern, inverter=True, pv_inverter=True)  # the plant knows the role
        else:
            FaultKind(kind.strip().lower())
    except (FaultError, ValueError) as exc:
        raise UserError(exc) from exc
    if port is None:
        from config import ConfigError, load_config

        try:
            port = load_config(config_path).plant.control_port
        except ConfigError as exc:
            raise UserError(exc) from exc
    try:
        answer = ControlClient(host, port).inject(device, kind, code=code, pattern=pattern)
    except ControlError as exc:
        raise UserError(f"the plant refused: {exc}") from exc
    except ConnectionError as exc:
        raise UserError(exc, exit_code=1) from exc
    faults = answer.get("faults", {})
    parts = [f"{name}={'ok' if not f else _fault_text(f)}" for name, f in faults.items()]
    print("plant faults: " + ", ".join(parts), file=stream)
    return 0


def _fault_text(f: dict[str, object]) -> str:
    kind = str(f.get("kind"))
    if "code" in f and isinstance(f["code"], int):
        return f"{kind}(0x{f['code']:02X})"
    if "pattern" in f:
        return f"{kind}({f['pattern']})"
    return kind if kind else json.dumps(f)
