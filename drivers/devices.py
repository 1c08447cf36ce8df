"""Role adapters: the capability Protocols implemented on the generic register-map driver.

`make_meter(endpoint)` gives a PowerMeter for the Circutor map, the SunSpec map (model 203) or any map
that uses the Circutor register names; `make_inverter(endpoint)` gives a BatteryInverter for the Ingeteam
map, the SunSpec map (models 124 and 802) or any map that uses the Ingeteam register names.
`endpoint.invert_power` flips the sign of the power (and swaps the energy directions of a meter) for a
device wired or defined the other way round.

Values the controller acts on (a meter's power; an inverter's SOC and battery power) raise InvalidValue
when the device sends garbage: an error pattern (0x8000, 0xFFFF ...), a value outside the map's plausible
bounds, or a SOC outside 0..1. The message names the register and what was wrong. Secondary values
(energy counters, status, available powers) read as None instead, and the driver logs them once.
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from config.schema import DeviceEndpoint
from drivers.errors import DeviceMisconfigured, InvalidValue
from drivers.modbus import DEFAULT_SETPOINT_KEEPALIVE_S, ModbusDriver
from drivers.protocols import BatteryReading, MeterReading
from drivers.registermap import RegisterMap, load_register_map

__all__ = [
    "INVERTER_ROLES",
    "METER_ROLES",
    "InverterRegisters",
    "MeterRegisters",
    "ModbusMeter",
    "RegisterInverter",
    "SunSpecInverter",
    "make_inverter",
    "make_meter",
    "soc_register_resolution",
]


def _utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass(frozen=True, slots=True)
class MeterRegisters:
    """Which registers of a map play the meter's parts."""

    power: str
    energy_import: str | None = None
    energy_export: str | None = None


@dataclass(frozen=True, slots=True)
class InverterRegisters:
    """Which registers of a map play the battery inverter's parts."""

    soc: str
    power: str
    setpoint: str
    revert: str | None = "setpoint_revert_s"  # a revert/watchdog timeout register, where the map has one
    status: str | None = None
    available_charge: str | None = None
    available_discharge: str | None = None
    details: tuple[str, ...] = ()


METER_ROLES: dict[str, MeterRegisters] = {
    "circutor-cvm-1d": MeterRegisters("active_power", "active_energy", "generated_active_energy"),
    "sunspec": MeterRegisters("meter_active_power", "meter_energy_imported", "meter_energy_exported"),
}
INVERTER_ROLES: dict[str, InverterRegisters] = {
    "ingeteam-sun-storage": InverterRegisters(
        soc="soc",
        power="battery_power",
        setpoint="active_power_setpoint",
        status="inverter_status",
        available_charge="available_charge_power",
        available_discharge="available_discharge_power",
        details=("battery_voltage", "battery_temperature", "soh", "battery_status"),
    ),
}


def _optional(rmap: RegisterMap, name: str | None) -> str | None:
    return name if name is not None and name in rmap else None


def _soc_fraction(driver: ModbusDriver, name: str, value: float) -> float:
    """A SOC register's value as a fraction 0..1 (a register in % is divided by 100)."""
    percent = driver.register_map.get(name).unit == "%"
    fraction = value / 100.0 if percent else value
    if not 0.0 <= fraction <= 1.0:
        shown, span = (f"{value:g} %", "0..100 %") if percent else (f"{value:g}", "0..1")
        raise InvalidValue(f"{name}: SOC {shown} is outside {span}", device=driver.name)
    return fraction


class ModbusMeter:
    """A PowerMeter on a ModbusDriver."""

    def __init__(
        self,
        driver: ModbusDriver,
        registers: MeterRegisters,
        *,
        invert: bool = False,
        utc: Callable[[], dt.datetime] = _utc_now,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.driver = driver
        self._registers = registers
        self._invert = invert
        self._sign = -1.0 if invert else 1.0
        self._import: str | None = None
        self._export: str | None = None
        self._names: list[str] | None = None
        self._utc, self._monotonic = utc, monotonic

    async def _resolve(self) -> list[str]:
        """Register names, once the map is final (a SunSpec device may lack the energy counters)."""
        if self._names is None:
            rmap = await self.driver.ready_map()
            self._import = _optional(rmap, self._registers.energy_import)
            self._export = _optional(rmap, self._registers.energy_export)
            if self._invert:
                self._import, self._export = self._export, self._import
            self._names = [n for n in (self._registers.power, self._import, self._export) if n is not None]
        return self._names

    def __repr__(self) -> str:
        return f"ModbusMeter({self.driver.name})"

    async def read_power(self) -> MeterReading:
        """Active power and energy counters; InvalidValue when the power is garbage."""
        power_name = self._registers.power
        values = await self.driver.read(await self._resolve(), required=[power_name])
        power = values[power_name]
        assert power is not None  # required: garbage raised
        return MeterReading(
            power_w=self._sign * power + 0.0,
            energy_import_wh=values.get(self._import) if self._import else None,
            energy_export_wh=values.get(self._export) if self._export else None,
            t_monotonic_s=self._monotonic(),
            t_utc=self._utc(),
        )

    async def read(self, names: Iterable[str]) -> dict[str, float | None]:
        return await self.driver.read(names)

    async def close(self) -> None:
        await self.driver.close()


class RegisterInverter:
    """A BatteryInverter on a map with a SOC, a battery power and an active-power setpoint register."""

    def __init__(
        self,
        driver: ModbusDriver,
        registers: InverterRegisters,
        *,
        invert: bool = False,
        revert_s: float | None = None,
        utc: Callable[[], dt.datetime] = _utc_now,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        rmap = driver.register_map
        self.driver = driver
        self._r = registers
        # A map with a revert (watchdog) register gets the timeout written with every setpoint write and
        # keep-alive: the inverter falls back by itself when the controller stops. The Ingeteam map has
        # none (no public document names one): its fallback is the site's own configuration.
        self._revert = _optional(rmap, registers.revert) if revert_s is not None else None
        self._revert_s = revert_s
        self._status = _optional(rmap, registers.status)
        self._charge = _optional(rmap, registers.available_charge)
        self._discharge = _optional(rmap, registers.available_discharge)
        self._details = [n for n in registers.details if n in rmap]
        self._sign = -1.0 if invert else 1.0
        r = registers
        wanted = (r.soc, r.power, self._status, self._charge, self._discharge, r.setpoint)
        self._names = [n for n in wanted if n]
        for name in (registers.soc, registers.power, registers.setpoint):
            rmap.get(name)  # DeviceMisconfigured now, not in the first cycle
        self._utc, self._monotonic = utc, monotonic

    def __repr__(self) -> str:
        return f"RegisterInverter({self.driver.name})"

    async def read_state(self) -> BatteryReading:
        """SOC, battery power, status, available powers and the setpoint the device holds (read back, so
        that a second writer is seen); InvalidValue when SOC or power is garbage."""
        v = await self.driver.read(self._names, required=[self._r.soc, self._r.power])
        soc, power = v[self._r.soc], v[self._r.power]
        assert soc is not None and power is not None  # required: garbage raised
        status = v.get(self._status) if self._status else None
        held = v.get(self._r.setpoint)
        return BatteryReading(
            soc=_soc_fraction(self.driver, self._r.soc, soc),
            power_w=self._sign * power + 0.0,
            status=None if status is None else int(status),
            available_charge_w=v.get(self._charge) if self._charge else None,
            available_discharge_w=v.get(self._discharge) if self._discharge else None,
            t_monotonic_s=self._monotonic(),
            t_utc=self._utc(),
            setpoint_w=None if held is None else self._sign * held + 0.0,
        )

    async def command_power(self, watts: float) -> None:
        """Write the setpoint [W, + = discharge] when it changed or the keep-alive is due; read back. The
        revert timeout first, where the map has its register."""
        if self._revert is not None and self._revert_s is not None:
            await self.driver.write_setpoint(self._revert, self._revert_s)
        await self.driver.write_setpoint(self._r.setpoint, self._sign * watts + 0.0)

    async def read_details(self) -> dict[str, float | None]:
        return await self.driver.read(self._details) if self._details else {}

    async def read(self, names: Iterable[str]) -> dict[str, float | None]:
        return await self.driver.read(names)

    async def close(self) -> None:
        await self.driver.close()


class SunSpecInverter:
    """A BatteryInverter on SunSpec: state from model 802 (or 124), command through model 124.

    The command sets both rates of model 124 to the same signed value, the usual way to force a power
    on SunSpec storage: discharge P W -> OutWRte = P / WChaMax * 100 % and InWRte = -OutWRte, with both
    limits enabled (StorCtl_Mod = 3). Rates are capped at +-100 %. `revert_s` (if given) is written to
    InOutWRte_RvrtTms so the inverter falls back by itself if the controller stops writing.
    """

    def __init__(
        self,
        driver: ModbusDriver,
        *,
        invert: bool = False,
        revert_s: float | None = None,
        utc: Callable[[], dt.datetime] = _utc_now,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if driver.register_map.sunspec is None:
            raise DeviceMisconfigured(f"{driver.name}: SunSpecInverter needs a SunSpec map")
        self.driver = driver
        self._sign = -1.0 if invert else 1.0
        self._revert_s = revert_s
        self._w_max: float | None = None
        self._utc, self._monotonic = utc, monotonic

    def __repr__(self) -> str:
        return f"SunSpecInverter({self.driver.name})"

    async def _present(self, *names: str) -> list[str]:
        rmap = await self.driver.ready_map()
        return [n for n in names if n in rmap]

    async def read_state(self) -> BatteryReading:
        names = await self._present(
            "battery_soc", "storage_charge_state", "battery_power", "battery_state", "storage_charge_status",
            "storage_max_charge_power", "storage_discharge_rate",
        )  # fmt: skip
        v = await self.driver.read(names)
        # SOC: model 802's SoC, else model 124's ChaState; the power: model 802's W when the device has it
        soc_names = [n for n in ("battery_soc", "storage_charge_state") if n in v]
        soc_name = next((n for n in soc_names if v[n] is not None), None)
        if soc_name is None:
            why = "; ".join(self.driver.invalid.get(n, f"{n} missing") for n in soc_names)
            raise InvalidValue(f"no valid SOC: {why or 'the device has neither model 802 nor 124'}",
                               device=self.driver.name)  # fmt: skip
        soc_value = v[soc_name]
        assert soc_value is not None
        soc = _soc_fraction(self.driver, soc_name, soc_value)
        power = v.get("battery_power")
        if power is None and "battery_power" in v:
            raise InvalidValue(self.driver.invalid.get("battery_power", "battery_power invalid"),
                               device=self.driver.name)  # fmt: skip
        status = v.get("battery_state")
        if status is None:
            status = v.get("storage_charge_status")
        if v.get("storage_max_charge_power"):
            self._w_max = v["storage_max_charge_power"]
        rate = v.get("storage_discharge_rate")  # what the device holds, as the command's power
        held = None if rate is None or not self._w_max else self._sign * rate / 100.0 * self._w_max + 0.0
        return BatteryReading(
            soc=soc,
            power_w=None if power is None else self._sign * power + 0.0,
            status=None if status is None else int(status),
            available_charge_w=None,
            available_discharge_w=None,
            t_monotonic_s=self._monotonic(),
            t_utc=self._utc(),
            setpoint_w=held,
        )

    async def command_power(self, watts: float) -> None:
        """Set both model 124 rates to the signed rate for `watts` [W, + = discharge]; each register is
        written when it changed or its keep-alive is due, and read back."""
        if not math.isfinite(watts):
            raise InvalidValue(f"cannot command {watts!r} W", device=self.driver.name)
        if not self._w_max:
            if "storage_max_charge_power" not in await self.driver.ready_map():
                raise DeviceMisconfigured(f"{self.driver.name}: the device has no SunSpec storage model 124")
            w_max = (await self.driver.read(["storage_max_charge_power"]))["storage_max_charge_power"]
            if not w_max:
                raise DeviceMisconfigured(f"{self.driver.name}: WChaMax is missing or 0; cannot scale a rate")
            self._w_max = w_max
        rate = max(-100.0, min(100.0, self._sign * watts / self._w_max * 100.0)) + 0.0
        d = self.driver
        if self._revert_s is not None:
            await d.write_setpoint("storage_rate_revert_s", self._revert_s)
        await d.write_setpoint("storage_discharge_rate", rate)
        await d.write_setpoint("storage_charge_rate", -rate + 0.0)
        await d.write_setpoint("storage_control_mode", 3)

    async def read_details(self) -> dict[str, float | None]:
        names = await self._present(
            "battery_voltage", "battery_current", "battery_soh", "storage_max_charge_power"
        )
        return await self.driver.read(names)

    async def read(self, names: Iterable[str]) -> dict[str, float | None]:
        return await self.driver.read(names)

    async def close(self) -> None:
        await self.driver.close()


def _driver(
    endpoint: DeviceEndpoint, register_map: RegisterMap | None, driver_kw: dict[str, Any]
) -> ModbusDriver:
    rmap = register_map if register_map is not None else load_register_map(endpoint.map)
    return ModbusDriver(endpoint, rmap, **driver_kw)


def _stamp_clock(driver_kw: dict[str, Any]) -> Callable[[], float]:
    """The monotonic clock readings are stamped with: the driver's (`clock`), so that a reading's age is
    measured on the clock of whoever reads it (a simulated clock in HIL runs and tests)."""
    clock: Callable[[], float] = driver_kw.get("clock", time.monotonic)
    return clock


def make_meter(
    endpoint: DeviceEndpoint, *, register_map: RegisterMap | None = None, **driver_kw: Any
) -> ModbusMeter:
    """A PowerMeter for `endpoint`; `driver_kw` go to ModbusDriver (pool, backoff, clock ...)."""
    driver = _driver(endpoint, register_map, driver_kw)
    rmap = driver.register_map
    roles = METER_ROLES.get(rmap.device)
    if roles is None:
        if "active_power" not in rmap:
            raise DeviceMisconfigured(
                f"map {rmap.device!r} has no meter role: known maps are {sorted(METER_ROLES)}, "
                "or name the power register 'active_power'"
            )
        roles = METER_ROLES["circutor-cvm-1d"]
    return ModbusMeter(driver, roles, invert=endpoint.invert_power, monotonic=_stamp_clock(driver_kw))


def make_inverter(
    endpoint: DeviceEndpoint,
    *,
    register_map: RegisterMap | None = None,
    revert_s: float | None = None,
    **driver_kw: Any,
) -> RegisterInverter | SunSpecInverter:
    """A BatteryInverter for `endpoint`; `driver_kw` go to ModbusDriver (setpoint_keepalive_s, pool ...).

    `revert_s` is the inverter's revert timeout [s]: written to a SunSpec device (InOutWRte_RvrtTms); for a
    map without a revert register (Ingeteam) it is the device's own timeout, checked against the keep-alive.
    The keep-alive must be shorter than the revert timeout, or the inverter would fall back to 0 W between
    two refreshes of an unchanged setpoint: DeviceMisconfigured otherwise.
    """
    if revert_s is not None:
        if revert_s <= 0:
            raise DeviceMisconfigured(f"{endpoint.map}: revert_s must be > 0 s, got {revert_s:g}")
        keepalive = float(driver_kw.get("setpoint_keepalive_s", DEFAULT_SETPOINT_KEEPALIVE_S))
        if keepalive >= revert_s:
            raise DeviceMisconfigured(
                f"{endpoint.map}: setpoint_keepalive_s {keepalive:g} s must be below the revert timeout "
                f"{revert_s:g} s"
            )
    driver = _driver(endpoint, register_map, driver_kw)
    rmap = driver.register_map
    stamp = _stamp_clock(driver_kw)
    if rmap.sunspec is not None:
        return SunSpecInverter(driver, invert=endpoint.invert_power, revert_s=revert_s, monotonic=stamp)
    roles = INVERTER_ROLES.get(rmap.device, INVERTER_ROLES["ingeteam-sun-storage"])
    missing = [n for n in (roles.soc, roles.power, roles.setpoint) if n not in rmap]
    if missing:
        raise DeviceMisconfigured(
            f"map {rmap.device!r} has no battery-inverter role: missing registers {missing} "
            f"(known maps: {sorted(INVERTER_ROLES)} and sunspec)"
        )
    return RegisterInverter(driver, roles, invert=endpoint.invert_power, revert_s=revert_s, monotonic=stamp)


def soc_register_resolution(map_name: str) -> float | None:
    """The SOC step [0..1] of an inverter map's SOC register; None when the map's scale is dynamic
    (a SunSpec scale factor) or the map names no SOC register."""
    roles = INVERTER_ROLES.get(map_name)
    if roles is None:
        return None
    try:
        reg = load_register_map(map_name).get(roles.soc)
    except Exception:  # an unknown map is the daemon's error to report, not the simulation's
        return None
    if reg.scale_register is not None:
        return None
    step = abs(reg.scale)
    return step / 100.0 if reg.unit == "%" else step
