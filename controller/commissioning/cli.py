"""`vrfb-ems probe` and `vrfb-ems commission`: the values the command line parsed in, exit code out.

Exit codes as every command: 0 done (probe: every register read and decoded; commission: every check
passed); 2 bad input (the configuration, the device name, a command-line value), one line; 130 after
Ctrl-C (SIGINT), once the inverter is back at 0 W ("interrupted", the command line's own line); 1
otherwise (a device that cannot be reached, a register that failed, a check that failed, a run stopped
by SIGTERM or an error, an inverter that did not take 0 W at the end, the daemon running), with one line
on stderr saying which (a `UserError`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from config.schema import DEVICE_ROLES
from controller.errors import UserError, one_line

if TYPE_CHECKING:
    from config import Config
    from config.schema import DeviceEndpoint
    from controller.commissioning.analysis import Limits
    from controller.commissioning.procedure import Plan

__all__ = ["DEVICES", "Target", "device_arg", "run_commission", "run_probe", "target"]

# The roles as the commands name them -> their key in the configuration's `devices:` section.
DEVICES = {"pv-meter": "pv_meter", "grid-meter": "grid_meter", "battery-inverter": "battery_inverter"}
PROBE_DEADLINE_S = 120.0  # a hang guard: every request has its own timeout already
NAME_MAX = 40


def device_arg(text: str) -> str:
    """argparse type: a device as the command line names it: a role (pv-meter, battery_inverter, ...) or
    a unit's name (inverter-2); which device it is is known once the configuration is read (`target`)."""
    name = text.strip()
    if not name or len(name) > NAME_MAX or not all(c.isalnum() or c in "-_" for c in name):
        shown = text if len(text) <= NAME_MAX else text[:35] + "[...]"
        raise argparse.ArgumentTypeError(
            f"expected a role ({', '.join(DEVICES)}) or a unit's name, got {shown!r}"
        )
    key = name.replace("-", "_")
    return key if key in DEVICES.values() else name


@dataclass(frozen=True)
class Target:
    """The one device a command works on: its label, its place in the configuration, its endpoint."""

    label: str  # as printed: the role (battery-inverter) or the unit's name (inverter-2)
    field: str  # its path in the configuration: devices.battery_inverter, devices.battery_inverters.2
    role: str  # pv_meter | grid_meter | battery_inverter
    endpoint: DeviceEndpoint
    units: int  # how many devices the role has


def target(config: Config, name: str) -> Target:
    """The device `name` (from `device_arg`) names in `config`; UserError (exit 2) naming the devices there
    when it names none, or names a role of several units."""
    devs = config.devices
    known: list[str] = []
    for role, (plural, _, _) in DEVICE_ROLES.items():
        units = devs.inverters() if role == "battery_inverter" else devs.meters(role)
        single = getattr(devs, role) is not None
        if name == role:
            if single:
                return Target(_label(role), f"devices.{role}", role, units[0], 1)
            names = ", ".join(str(getattr(u, "name", "")) for u in units)
            raise UserError(f"devices.{plural} has {len(units)} units: name one of {names}", exit_code=2)
        for i, unit in enumerate(units):
            if getattr(unit, "name", None) == name:
                field = f"devices.{role}" if single else f"devices.{plural}.{i}"
                return Target(name, field, role, unit, len(units))
        known += [_label(role)] if single else [str(getattr(u, "name", "")) for u in units]
    raise UserError(f"no device {name!r} in this configuration (it has {', '.join(known)})", exit_code=2)


def _label(key: str) -> str:
    return key.replace("_", "-")


def _quiet_logging() -> None:
    """The drivers log faults for the daemon's journal; here the printed lines say it all."""
    from controller.daemon.logging import configure_logging

    configure_logging(logging.CRITICAL, json=False, stream=sys.stderr)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


# -- probe ---------------------------------------------------------------------------------------------


def run_probe(name: str, config_path: str | None) -> int:
    """`vrfb-ems probe DEVICE [--config FILE]`: every register of the device's map, raw and decoded."""
    from config import ConfigError, load_config
    from drivers.errors import DriverError
    from drivers.modbus import ModbusDriver
    from drivers.probe import ProbeError, format_probe, probe
    from drivers.registermap import load_register_map

    try:
        config = load_config(config_path)
    except ConfigError as exc:
        raise UserError(exc, exit_code=2) from exc
    device = target(config, name)
    endpoint, key = device.endpoint, device.label
    try:
        rmap = load_register_map(endpoint.map)
    except DriverError as exc:  # the map cannot be found or is invalid
        raise UserError(f"{device.field}.map: {exc}", exit_code=2) from exc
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
        raise UserError(f"cannot read {key}: {exc}", exit_code=1) from exc
    except TimeoutError:
        raise UserError(f"{driver.name}: no end within {PROBE_DEADLINE_S:g} s", exit_code=1) from None
    except DriverError as exc:  # no SunSpec marker, a map that does not match the device
        raise UserError(f"{key}: {exc}", exit_code=1) from exc
    print(f"probe: {key}  {driver.name}  map {driver.register_map.device}  (read only)")
    for line in format_probe(results):
        print(line)
    failed = sum(not r.ok for r in results)
    if failed:
        print(f"probe: {failed} of {len(results)} registers failed (ERROR above)", flush=True)
        return 1
    print(f"probe: all {len(results)} registers read and decoded", flush=True)
    return 0


# -- commission ----------------------------------------------------------------------------------------


def run_commission(
    inverter: str,
    config_path: str | None,
    step_w: float,
    hold_s: float,
    t90_max_s: float,
    error_max_pct: float,
) -> int:
    """`vrfb-ems commission INVERTER --step W [--hold S]`: with the daemon stopped, a charge then a
    discharge step; sign, response time and steady-state error; 0 W at the end whatever happens."""
    from config import ConfigError, load_config
    from controller.commissioning.analysis import Limits
    from controller.commissioning.procedure import Plan
    from controller.daemon.app import check_devices
    from controller.daemon.lock import DataDirInUse, DataDirLock, DeviceInUse, DeviceLock, written_devices

    try:
        config = load_config(config_path)
        check_devices(config, config_path or "embedded defaults")
    except ConfigError as exc:
        raise UserError(exc, exit_code=2) from exc
    unit = target(config, inverter)
    if unit.role != "battery_inverter":
        raise UserError(
            f"{unit.label} is not an inverter: expected battery-inverter or a unit's name", exit_code=2
        )
    limits_w = _unit_limits(config, unit)
    step = float(step_w)
    for what, limit in zip(("charge", "discharge"), limits_w, strict=True):
        if step > limit:
            whose = f"battery.{what}_power_max_w" if unit.units == 1 else f"the {what} limit of {unit.label}"
            why = f"--step {step:g} W exceeds {whose} ({limit:g} W)"
            raise UserError(why, exit_code=2)
    plan = Plan(step_w=step, hold_s=float(hold_s))
    limits = Limits(t90_max_s=float(t90_max_s), error_max_pct=float(error_max_pct))

    data_dir = Path(config.daemon.data_dir)
    try:  # held to the end: no daemon starts meanwhile, whatever its data folder
        devices = DeviceLock(written_devices(config), data_dir=data_dir)
    except DeviceInUse as exc:
        raise UserError(f"{exc} (systemctl stop vrfb-ems)", exit_code=1) from exc
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        lock = DataDirLock(data_dir)
    except DataDirInUse as exc:
        devices.release()
        raise UserError(f"{exc} (systemctl stop vrfb-ems)", exit_code=1) from exc
    except OSError as exc:
        devices.release()
        raise UserError(
            f"cannot lock the data folder {data_dir}: {exc.strerror or exc}", exit_code=1
        ) from exc
    _quiet_logging()
    try:
        return asyncio.run(_commission(config, unit, plan, limits))
    except _Interrupted:
        # Ctrl-C, the inverter back at 0 W: what the command line answers every Ctrl-C with
        # ("interrupted", exit 130), raised outside the event loop
        raise KeyboardInterrupt from None
    finally:
        lock.release()
        devices.release()


class _Interrupted(Exception):
    """SIGINT stopped the run and 0 W was commanded."""


def _name(device: Any) -> str:
    """A device's driver name, or its units' names for a group."""
    driver = getattr(device, "driver", None)
    if driver is not None:
        return str(driver.name)
    return ", ".join(str(unit.name) for unit, _ in getattr(device, "units", ())) or "group"


def _say(line: str) -> None:
    print(f"commission: {line}", flush=True)


def _unit_limits(config: Config, unit: Target) -> tuple[float, float]:
    """(charge, discharge) limits of the inverter commissioned [W]: the battery's, or the unit's own."""
    from config.schema import InverterUnit

    bat = config.battery
    if isinstance(unit.endpoint, InverterUnit) and unit.units > 1:
        charge, discharge = unit.endpoint.limits_w(bat, unit.units)
        return min(charge, bat.charge_power_max_w), min(discharge, bat.discharge_power_max_w)
    return bat.charge_power_max_w, bat.discharge_power_max_w


async def _commission(config: Config, unit: Target, plan: Plan, limits: Limits) -> int:
    from controller.commissioning.analysis import format_verdict, judge
    from controller.commissioning.procedure import commission
    from controller.daemon.app import make_devices, make_unit
    from controller.daemon.guard import CommandLimits, GuardedInverter

    stop = asyncio.Event()
    stopped_by: list[str] = []

    def on_signal(sig: signal.Signals) -> None:
        if not stopped_by:
            stopped_by.append(sig.name)
        stop.set()

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, on_signal, sig)

    # The whole site's devices (the grid meter may be a group of one per phase), then the one inverter
    # commissioned: with several units, that unit alone (the others keep their 0 W or revert to it).
    pv, grid, site_inverter = make_devices(config)  # no I/O until used; the PV meter is not used
    raw_inverter = site_inverter if unit.units == 1 else make_unit(config, "battery_inverter", unit.endpoint)
    bat = config.battery
    charge_w, discharge_w = _unit_limits(config, unit)
    inverter = GuardedInverter(  # the daemon's last guard, on every write of the run
        raw_inverter,
        CommandLimits(charge_w, discharge_w, bat.soc_min, bat.soc_max),
        soc_max_age_s=config.daemon.stale_after_s,
        clock=time.monotonic,
    )
    grid_timeout_s = max(u.timeout_s for u in config.devices.meters("grid_meter"))
    io_timeout_s = config.daemon.read_timeout_s + max(unit.endpoint.timeout_s, grid_timeout_s)
    _say(f"{unit.label} {raw_inverter.driver.name}, grid meter {_name(grid)}")
    _say(
        f"step {plan.step_w:g} W, hold {plan.hold_s:g} s: 0 W, charge, 0 W, discharge, then 0 W "
        "(also on any error, Ctrl-C or SIGTERM)"
    )
    try:
        out = await commission(
            inverter, grid, plan, config.battery, stop, io_timeout_s=io_timeout_s, report=_say
        )
    finally:
        for device in {id(d): d for d in (pv, grid, site_inverter, raw_inverter)}.values():
            with contextlib.suppress(Exception):
                await device.close()

    if out.revert_error is None and out.segments:
        _say("0 W commanded: the inverter is back at 0 W")
    elif out.revert_error is not None:
        _say(
            f"could not command 0 W ({one_line(out.revert_error)}): the inverter falls back to 0 W by itself "
            f"after its revert timeout ({config.plant.setpoint_timeout_s:g} s)"
        )
    if out.stopped:
        why = stopped_by[0] if stopped_by else "a stop request"
        where = f"during the {out.segments[-1].name} hold" if out.segments else "before the first step"
        if out.revert_error is not None:  # a Ctrl-C too: 130 would say the run ended as it should
            raise UserError(f"stopped by {why} {where}: the inverter did not take 0 W", exit_code=1)
        if why == signal.SIGINT.name:
            raise _Interrupted
        raise UserError(f"stopped by {why} {where}: no verdict", exit_code=1)
    if out.error is not None:
        raise UserError(out.error, exit_code=1)
    verdict = judge(out.steps(), limits)
    for line in format_verdict(verdict, out.offset_w):
        print(line)
    sys.stdout.flush()
    if out.revert_error is not None:
        raise UserError("the inverter did not take 0 W at the end", exit_code=1)
    if not verdict.passed:
        failed = [c.name for c in verdict.checks if not c.passed]
        why = f"{len(failed)} of {len(verdict.checks)} checks failed: {', '.join(failed)}"
        raise UserError(why, exit_code=1)
    return 0
