"""The software plant: Modbus TCP servers standing in for the site's devices, with fault injection.

    from simulator.plant import Plant
    async with Plant(config, clock="stepped", meters_port=0, inverter_port=0, control_port=0) as plant:
        plant.tick(); plant.state; plant.inject("inverter", "silent")

See docs/plant.md. Names are imported on first use, so `vrfb-ems plant-fault` starts without pymodbus.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from simulator.plant.clock import ClockKind, ClockSpec, ClockSpecError
    from simulator.plant.control_http import ControlClient, ControlError
    from simulator.plant.faults import DeviceName, Fault, FaultError, FaultKind, GarbagePattern
    from simulator.plant.plant import Plant, PlantError, PlantPorts, PlantState, ServedDevice

_WHERE = {
    "ClockSpecError": "clock",
    "ClockKind": "clock",
    "ClockSpec": "clock",
    "ControlClient": "control_http",
    "ControlError": "control_http",
    "DeviceName": "faults",
    "Fault": "faults",
    "FaultError": "faults",
    "FaultKind": "faults",
    "GarbagePattern": "faults",
    "Plant": "plant",
    "PlantError": "plant",
    "PlantPorts": "plant",
    "PlantState": "plant",
    "ServedDevice": "plant",
}

__all__ = [
    "ClockKind",
    "ClockSpec",
    "ClockSpecError",
    "ControlClient",
    "ControlError",
    "DeviceName",
    "Fault",
    "FaultError",
    "FaultKind",
    "GarbagePattern",
    "Plant",
    "PlantError",
    "PlantPorts",
    "PlantState",
    "ServedDevice",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
