"""How the inverter of each map takes its commands: which writes are setpoints, and what a revert resets.

Ingeteam (site-specific EMS interface): `active_power_setpoint` in W, + = discharge; any write of it, even
of the same value, refreshes the revert timeout. `minimum_soc` is honoured: no discharge at or below it.

SunSpec model 124: the battery's AC power is kept inside a window set by StorCtl_Mod (bit 0 enables the
charge limit InWRte, bit 1 the discharge limit OutWRte, both in % of WChaMax); within the window the
inverter holds 0 W. A negative rate forces the other direction, so a setpoint P is written as
OutWRte = P / WChaMax, InWRte = -P / WChaMax, StorCtl_Mod = 3 (the common reading of model 124, as
Fronius and others implement it). InOutWRte_RvrtTms, when non-zero, is the revert timeout.
"""

from __future__ import annotations

import math
from typing import Protocol

from drivers.errors import InvalidValue
from drivers.registermap import Register
from simulator.plant.devices import DeviceRegisters
from simulator.plant.image import RegisterTable

EXC_ILLEGAL_VALUE = 0x03


class Command:
    """The outcome of a client write: a new setpoint, a new discharge floor, or neither."""

    __slots__ = ("floor_soc", "setpoint_w", "timeout_s")

    def __init__(
        self, setpoint_w: float | None = None, timeout_s: float | None = None, floor_soc: float | None = None
    ) -> None:
        self.setpoint_w = setpoint_w
        self.timeout_s = timeout_s
        self.floor_soc = floor_soc


class InverterControls(Protocol):
    def initialise(self, regs: DeviceRegisters) -> None:
        """Write the initial values of the writable registers."""

    def on_write(self, regs: DeviceRegisters, table: RegisterTable, address: int, count: int) -> Command:
        """Interpret a client write already in the image; raise InvalidValue to refuse it."""

    def revert(self, regs: DeviceRegisters) -> None:
        """The setpoint timed out: reset the command registers (what a read-back shows after a revert)."""


def _touches(reg: Register, table: RegisterTable, address: int, count: int) -> bool:
    return reg.table == table.value and reg.address < address + count and address < reg.end


class IngeteamControls:
    SETPOINT = "active_power_setpoint"
    MINIMUM_SOC = "minimum_soc"
    MAX_CHARGE_CURRENT = "max_charge_current"

    def __init__(self, max_charge_current_a: float) -> None:
        self.max_charge_current_a = max_charge_current_a

    def initialise(self, regs: DeviceRegisters) -> None:
        regs.set(self.SETPOINT, 0.0)
        if self.MINIMUM_SOC in regs:
            regs.set(self.MINIMUM_SOC, 0.0)
        if self.MAX_CHARGE_CURRENT in regs:
            regs.set(self.MAX_CHARGE_CURRENT, self.max_charge_current_a)

    def on_write(self, regs: DeviceRegisters, table: RegisterTable, address: int, count: int) -> Command:
        cmd = Command()
        if _touches(regs.register(self.SETPOINT), table, address, count):
            cmd.setpoint_w = regs.get(self.SETPOINT)
        if self.MINIMUM_SOC in regs and _touches(regs.register(self.MINIMUM_SOC), table, address, count):
            cmd.floor_soc = regs.get(self.MINIMUM_SOC) / 100.0
        return cmd

    def revert(self, regs: DeviceRegisters) -> None:
        regs.set(self.SETPOINT, 0.0)


class SunSpecControls:
    MODE = "storage_control_mode"
    CHARGE_RATE = "storage_charge_rate"
    DISCHARGE_RATE = "storage_discharge_rate"
    REVERT = "storage_rate_revert_s"
    W_CHA_MAX = "storage_max_charge_power"
    CHARGE_LIMIT_BIT = 0x1
    DISCHARGE_LIMIT_BIT = 0x2

    def __init__(self, w_cha_max_w: float, timeout_s: float) -> None:
        self.w_cha_max_w = w_cha_max_w
        self.timeout_s = timeout_s

    def initialise(self, regs: DeviceRegisters) -> None:
        regs.set(self.W_CHA_MAX, self.w_cha_max_w)
        self.revert(regs)
        regs.set(self.REVERT, float(math.ceil(self.timeout_s)))

    def on_write(self, regs: DeviceRegisters, table: RegisterTable, address: int, count: int) -> Command:
        command_regs = (self.MODE, self.CHARGE_RATE, self.DISCHARGE_RATE)
        touched = [
            n for n in (*command_regs, self.REVERT) if _touches(regs.register(n), table, address, count)
        ]
        if not touched:
            return Command()
        mode = int(regs.get(self.MODE))
        if mode & ~(self.CHARGE_LIMIT_BIT | self.DISCHARGE_LIMIT_BIT):
            raise InvalidValue(f"{self.MODE}: unknown bits in 0x{mode:04X}")
        revert_s = regs.get(self.REVERT)
        if not any(n in command_regs for n in touched):
            return Command()  # a new revert time applies from the next command
        timeout = revert_s if revert_s > 0 else self.timeout_s
        return Command(setpoint_w=self.setpoint_of(regs), timeout_s=timeout)

    def setpoint_of(self, regs: DeviceRegisters) -> float:
        mode = int(regs.get(self.MODE))
        w_max = regs.get(self.W_CHA_MAX)
        lo, hi = -math.inf, math.inf
        if mode & self.CHARGE_LIMIT_BIT:
            lo = -regs.get(self.CHARGE_RATE) / 100.0 * w_max
        if mode & self.DISCHARGE_LIMIT_BIT:
            hi = regs.get(self.DISCHARGE_RATE) / 100.0 * w_max
        return min(max(0.0, lo), hi)

    def revert(self, regs: DeviceRegisters) -> None:
        regs.set(self.MODE, 0.0)
        regs.set(self.CHARGE_RATE, 100.0)
        regs.set(self.DISCHARGE_RATE, 100.0)
