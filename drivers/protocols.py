"""The capabilities the controller needs from devices: small Protocols and the readings they return.

Conventions (docs/architecture.md): power in W; battery power positive = discharge; grid power positive =
import; SOC a fraction 0..1; a value the device did not give, or gave as garbage, is None. Every reading
carries the monotonic time (for staleness: compare with the loop's monotonic clock) and the UTC time (for
telemetry) at which it was taken.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = [
    "BatteryDetails",
    "BatteryInverter",
    "BatteryReading",
    "Closeable",
    "MeterReading",
    "PowerMeter",
    "RegisterReader",
]


@dataclass(frozen=True, slots=True)
class MeterReading:
    """One reading of a power meter."""

    power_w: (
        float | None
    )  # active power [W]; sign as the meter's role defines (grid: + = import, PV: + = generation)
    energy_import_wh: float | None  # counter of energy in the positive direction [Wh]; None when not mapped
    energy_export_wh: float | None  # counter of energy in the negative direction [Wh]; None when not mapped
    t_monotonic_s: float  # monotonic clock when the reading completed [s]
    t_utc: dt.datetime  # UTC wall-clock time of the reading (timezone-aware)


@dataclass(frozen=True, slots=True)
class BatteryReading:
    """One reading of a battery inverter."""

    soc: float | None  # state of charge [0..1]
    power_w: float | None  # AC battery power [W], + = discharge
    status: int | None  # the device's status code (device-specific meaning)
    available_charge_w: float | None  # charge power the inverter can take now [W, >= 0]; None if not reported
    available_discharge_w: float | None  # discharge power it can give now [W, >= 0]; None if not reported
    t_monotonic_s: float  # monotonic clock when the reading completed [s]
    t_utc: dt.datetime  # UTC wall-clock time of the reading (timezone-aware)
    setpoint_w: float | None = None  # the setpoint the device holds now [W, + = discharge]; None if unread


@runtime_checkable
class PowerMeter(Protocol):
    """A meter: active power (and energy counters, where the device has them)."""

    async def read_power(self) -> MeterReading: ...


@runtime_checkable
class BatteryInverter(Protocol):
    """A battery inverter: its state, and an active-power command."""

    async def read_state(self) -> BatteryReading: ...

    async def command_power(self, watts: float) -> None:
        """Command the AC battery power [W], + = discharge. Unchanged commands may be skipped on the wire
        until the keep-alive interval requires a refresh."""
        ...


@runtime_checkable
class BatteryDetails(Protocol):
    """Optional: further battery values (voltage, temperature, SOH ...) by register name, None if invalid."""

    async def read_details(self) -> dict[str, float | None]: ...


@runtime_checkable
class RegisterReader(Protocol):
    """Optional: raw access to named registers of the device's map (diagnostics, telemetry)."""

    async def read(self, names: Iterable[str]) -> dict[str, float | None]: ...


@runtime_checkable
class Closeable(Protocol):
    """Optional: release connections at shutdown."""

    async def close(self) -> None: ...
