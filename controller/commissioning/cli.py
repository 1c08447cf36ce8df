"""The `vrfb-ems probe` handler: parsed arguments in, exit code out.

Exit codes as every command: 0 done (every register read and decoded); 2 bad input (the configuration,
the device name), one line; 1 otherwise (a device that cannot be reached, a register that failed), with
one line on stderr saying which.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from config.schema import DeviceEndpoint

__all__ = ["DEVICES", "device_arg", "run_probe_cli"]

# The devices as the commands name them -> their key in the configuration's `devices:` section.
DEVICES = {"pv-meter": "pv_meter", "grid-meter": "grid_meter", "battery-inverter": "battery_inverter"}
PROBE_DEADLINE_S = 120.0  # a hang guard: every request has its own timeout already
MAX_LINE = 240


def device_arg(text: str) -> str:
    """argparse type: a device name (pv-meter or pv_meter ...) -> its configuration key."""
    key = text.strip().replace("-", "_")
    if key not in DEVICES.values():
        shown = text if len(text) <= 40 else text[:35] + "[...]"
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(DEVICES)}, got {shown!r}")
    return key


def _label(key: str) -> str:
    return key.replace("_", "-")


def _short(text: object) -> str:
    one = " ".join(str(text).split())
    return one if len(one) <= MAX_LINE else one[: MAX_LINE - 5] + "[...]"


def _fail(command: str, message: object, code: int) -> int:
    print(f"vrfb-ems {command}: {_short(message)}", file=sys.stderr, flush=True)
    return code


def _quiet_logging() -> None:
    """The drivers log faults for the daemon's journal; here the printed lines say it all."""
    from controller.daemon.logging import configure_logging

    configure_logging(logging.CRITICAL, json=False, stream=sys.stderr)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


# -- probe ---------------------------------------------------------------------------------------------


def run_probe_cli(args: argparse.Namespace) -> int:
    """`vrfb-ems probe DEVICE [--config FILE]`: every register of the device's map, raw and decoded."""
    from config import ConfigError, load_config
    from drivers.errors import DriverError
    from drivers.modbus import ModbusDriver
    from drivers.probe import ProbeError, format_probe, probe
    from drivers.registermap import load_register_map

    key: str = args.device
    try:
        config = load_config(args.config)
        endpoint: DeviceEndpoint = getattr(config.devices, key)
        rmap = load_register_map(endpoint.map)
    except ConfigError as exc:
        return _fail("probe", exc, 2)
    except DriverError as exc:  # the map cannot be found or is invalid
        return _fail("probe", f"devices.{key}.map: {exc}", 2)
    _quiet_logging()
    # A short backoff: after a register that times out, the next request goes out at once.
    driver = ModbusDriver(endpoint, rmap, backoff_initial_s=0.01, backoff_max_s=0.01)

    async def main() -> list[Any]:
        try:
            async with asyncio.timeout(PROBE_DEADLINE_S):
                return await probe(driver)
        finally:
            await driver.close()

    try:
        results = asyncio.run(main())
    except ProbeError as exc:
        return _fail("probe", f"cannot read {_label(key)}: {exc}", 1)
    except TimeoutError:
        return _fail("probe", f"{driver.name}: no end within {PROBE_DEADLINE_S:g} s", 1)
    except DriverError as exc:  # no SunSpec marker, a map that does not match the device
        return _fail("probe", f"{_label(key)}: {exc}", 1)
    print(f"probe: {_label(key)}  {driver.name}  map {driver.register_map.device}  (read only)")
    for line in format_probe(results):
        print(line)
    failed = sum(not r.ok for r in results)
    if failed:
        print(f"probe: {failed} of {len(results)} registers failed (ERROR above)", flush=True)
        return 1
    print(f"probe: all {len(results)} registers read and decoded", flush=True)
    return 0
