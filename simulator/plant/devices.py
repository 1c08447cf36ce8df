"""The plant's devices: a register map (config/devices) bound to a register image through the codec.

`DeviceRegisters` is the register store of one device: values in engineering units are encoded with the
project's one codec (`drivers.codec`) at the addresses of the map; nothing here knows an address. The
renderers turn a physics `Snapshot` into the values of each map's registers, by register name; a register
a renderer does not know keeps what was last written into it (0 at start).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from drivers.codec import decode as codec_decode
from drivers.codec import encode, garbage_words, pack
from drivers.errors import InvalidValue
from drivers.registermap import Register, RegisterMap
from simulator.plant.faults import GarbagePattern
from simulator.plant.image import RegisterImage, RegisterTable, Span
from simulator.plant.physics import Snapshot

_TYPE_RANGE: dict[str, tuple[int, int]] = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
# The raw value an "out-of-range" garbage fault sends: the largest of the type that is not a sentinel.
_OUT_OF_RANGE_RAW: dict[str, int | float] = {
    "int16": 0x7FFE,
    "uint16": 0xFFFE,
    "int32": 0x7FFFFFFE,
    "uint32": 0xFFFFFFFE,
    "float32": 3.0e38,
}
# SunSpec scale factors the plant serves, by the unit of the registers that use them.
_SF_BY_UNIT: dict[str, int] = {"V": -1, "A": -2, "Hz": -2, "%": -1, "s": 0}


class DeviceRegisters:
    """The register store of one device: its map, its image, and encode/decode by register name."""

    def __init__(self, regmap: RegisterMap, device_id: int) -> None:
        self.map = regmap
        self.device_id = device_id
        self.image = RegisterImage(
            Span(RegisterTable(r.table), r.address, r.count, r.writable) for r in regmap.registers
        )
        self._registers: dict[str, Register] = {r.name: r for r in regmap.registers}
        self._sf: dict[str, int] = _choose_scale_factors(regmap)
        self._bounds: dict[str, tuple[float, float]] = {}
        # What `render` last encoded, by register name, while the image still holds it: a tick re-encodes
        # only the values that changed. Any other write of a register forgets its entry.
        self._rendered: dict[str, float] = {}
        for reg in regmap.registers:
            if reg.constant is not None:
                self._write(reg, encode(reg.constant, reg))
            elif reg.name in self._sf:
                self._write(reg, encode(float(self._sf[reg.name]), reg))
        self.measurements = tuple(
            r for r in regmap.registers if not r.writable and not r.generated and r.constant is None
        )

    # -- by name ---------------------------------------------------------------------------------------

    def register(self, name: str) -> Register:
        return self.map.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._registers

    def scale_factor(self, reg: Register) -> int | None:
        """The scale-factor value the plant serves for `reg` (None when the register has none)."""
        return None if reg.scale_register is None else self._sf[reg.scale_register]

    def words(self, name: str) -> list[int]:
        reg = self.register(name)
        return self.image.read(RegisterTable(reg.table), reg.address, reg.count)

    def set(self, name: str, value: float) -> None:
        """Encode `value` (engineering units) into the register `name`; InvalidValue when it does not fit."""
        reg = self.register(name)
        self._write(reg, encode(value, reg, self.scale_factor(reg)))
        self._rendered.pop(name, None)

    def set_words(self, name: str, words: list[int]) -> None:
        reg = self.register(name)
        if len(words) != reg.count:
            raise InvalidValue(f"{name}: expected {reg.count} register(s), got {len(words)}")
        self._write(reg, list(words))
        self._rendered.pop(name, None)

    def get(self, name: str) -> float:
        """Decode the register `name`; InvalidValue when it holds an error pattern or an implausible value."""
        reg = self.register(name)
        return codec_decode(self.words(name), reg, self.scale_factor(reg))

    def _write(self, reg: Register, words: list[int]) -> None:
        self.image.write(RegisterTable(reg.table), reg.address, words)

    # -- whole updates -------------------------------------------------------------------------------

    def render(self, values: Mapping[str, float]) -> list[tuple[Register, list[int]]]:
        """Encode the values this map has (clamped to what each register can carry); unknown names skip."""
        out: list[tuple[Register, list[int]]] = []
        rendered = self._rendered
        for name, value in values.items():
            reg = self._registers.get(name)
            if reg is None or reg.constant is not None or rendered.get(name) == value:
                continue
            out.append((reg, self.encode_clamped(reg, value)))
        return out

    def commit(
        self, words: Iterable[tuple[Register, list[int]]], values: Mapping[str, float] | None = None
    ) -> None:
        """Write an update computed by `render` (pass its `values`) or `render_garbage` (synchronously: one
        atomic tick)."""
        if values is None:
            self._rendered.clear()
        for reg, w in words:
            self._write(reg, w)
            if values is not None and not reg.writable:
                self._rendered[reg.name] = values[reg.name]

    def encode_clamped(self, reg: Register, value: float) -> list[int]:
        sf = self.scale_factor(reg)
        bounds = self._bounds.get(reg.name)
        if bounds is None:
            bounds = self._bounds[reg.name] = self.value_bounds(reg)
        lo, hi = bounds
        v = value if math.isfinite(value) else 0.0
        v = min(max(v, lo), hi)
        return encode(v, reg, sf)

    def value_bounds(self, reg: Register) -> tuple[float, float]:
        """The engineering values the register can carry: its min/max within its type, sentinels excluded."""
        step = reg.scale * 10.0 ** (self.scale_factor(reg) or 0)
        if reg.type == "float32":
            lo_t, hi_t = -3.0e38, 3.0e38
        else:
            lo_raw, hi_raw = _TYPE_RANGE[reg.type]
            if reg.type.startswith("int"):
                lo_raw += 1  # 0x8000 / 0x80000000
            hi_raw -= 1  # 0x7FFF / 0xFFFF / ...
            lo_t, hi_t = sorted((lo_raw * step, hi_raw * step))
        lo = lo_t if reg.min is None else max(lo_t, reg.min)
        hi = hi_t if reg.max is None else min(hi_t, reg.max)
        return lo, hi

    def render_garbage(self, pattern: GarbagePattern, tick: int) -> list[tuple[Register, list[int]]]:
        """Error patterns or out-of-range raw values in every measurement register (not the rw ones)."""
        sentinel = pattern is GarbagePattern.SENTINEL or (pattern is GarbagePattern.MIXED and tick % 2 == 0)
        out: list[tuple[Register, list[int]]] = []
        for reg in self.measurements:
            words = garbage_words(reg) if sentinel else pack(_OUT_OF_RANGE_RAW[reg.type], reg)
            out.append((reg, words))
        return out


def _choose_scale_factors(regmap: RegisterMap) -> dict[str, int]:
    users: dict[str, list[Register]] = {}
    for reg in regmap.registers:
        if reg.scale_register is not None:
            users.setdefault(reg.scale_register, []).append(reg)
    out: dict[str, int] = {}
    for sf_name, regs in users.items():
        out[sf_name] = min(_SF_BY_UNIT.get(r.unit, 0) for r in regs)
    return out


# -- renderers: physics -> register values, by the names of the shipped maps ---------------------------


NOMINAL_VOLTAGE_V = 230.0
NOMINAL_FREQUENCY_HZ = 50.0
BATTERY_TEMPERATURE_C = 25.0
GRID_REACTIVE_PER_LOAD = 0.25  # the building's reactive power, var per W of load (an inductive load, PF 0.97)

# Status codes of the Ingeteam registers: the public map gives no code table, these are the plant's.
INGETEAM_STATUS_IDLE = 1
INGETEAM_STATUS_OPERATING = 2
INGETEAM_BATTERY_IDLE = 1
INGETEAM_BATTERY_CHARGING = 2
INGETEAM_BATTERY_DISCHARGING = 3
# SunSpec model 124 ChaSt and model 802 State.
SUNSPEC_CHAST_DISCHARGING = 3
SUNSPEC_CHAST_CHARGING = 4
SUNSPEC_CHAST_HOLDING = 6
SUNSPEC_BATTERY_CONNECTED = 3

POWER_DEADBAND_W = 1.0


@dataclass(frozen=True)
class MeteredValues:
    """What one single-phase power analyser measures."""

    active_w: float  # the meter's own sign convention
    reactive_var: float
    consumed_wh: float
    generated_wh: float

    @property
    def apparent_va(self) -> float:
        return math.hypot(self.active_w, self.reactive_var)

    @property
    def power_factor(self) -> float:
        s = self.apparent_va
        return 1.0 if s < 1e-9 else self.active_w / s


def circutor_values(m: MeteredValues) -> dict[str, float]:
    v = NOMINAL_VOLTAGE_V
    return {
        "voltage": v,
        "current": m.apparent_va / v,
        "active_power": m.active_w,
        "reactive_power": m.reactive_var,
        "apparent_power": m.apparent_va,
        "power_factor": m.power_factor,
        "active_energy": m.consumed_wh,
        "generated_active_energy": m.generated_wh,
    }


def pv_meter_reading(s: Snapshot, sign: float) -> MeteredValues:
    """The PV feed: `sign` = -1 serves generation as negative (what the map documents for the analyser)."""
    night_wh = 0.0  # the plant's PV profile has no separate night-consumption counter
    return MeteredValues(sign * s.pv_w, 0.0, night_wh, s.pv_wh)


def grid_meter_reading(s: Snapshot, sign: float) -> MeteredValues:
    return MeteredValues(
        sign * s.grid_w, GRID_REACTIVE_PER_LOAD * max(s.load_w, 0.0), s.grid_import_wh, s.grid_export_wh
    )


@dataclass(frozen=True)
class InverterContext:
    """The fixed facts of the inverter a renderer needs besides the snapshot."""

    device_id: int
    ocv_v: Callable[[float], float]  # stack open-circuit voltage at a SOC
    efficiency: float  # AC/DC, each way
    standby_w: float
    charge_power_max_w: float
    discharge_power_max_w: float
    battery_sign: float  # -1 when the configured endpoint inverts the battery power


def _dc_power(s: Snapshot, ctx: InverterContext) -> float:
    """DC power at the battery terminals, + = discharge (the AC power without the standby, through the
    inverter efficiency)."""
    p_ac = s.battery_w + ctx.standby_w
    if abs(p_ac) < POWER_DEADBAND_W:
        return 0.0
    return p_ac / ctx.efficiency if p_ac > 0 else p_ac * ctx.efficiency


def ingeteam_values(s: Snapshot, ctx: InverterContext) -> dict[str, float]:
    p = s.battery_w + ctx.standby_w
    operating = abs(p) >= POWER_DEADBAND_W
    if not operating:
        battery_status = INGETEAM_BATTERY_IDLE
    elif p > 0:
        battery_status = INGETEAM_BATTERY_DISCHARGING
    else:
        battery_status = INGETEAM_BATTERY_CHARGING
    return {
        "inverter_status": INGETEAM_STATUS_OPERATING if operating else INGETEAM_STATUS_IDLE,
        "battery_voltage": ctx.ocv_v(s.soc),
        "battery_power": ctx.battery_sign * s.battery_w,
        "soc": 100.0 * s.soc,
        "soh": 100.0,
        "battery_status": battery_status,
        "battery_temperature": BATTERY_TEMPERATURE_C,
        "pv_power_1": 0.0,  # the site's PV has its own inverters, metered by the PV analyser
        "pv_power_2": 0.0,
        "external_meter_power": s.grid_w,
        "total_load_power": s.load_w,
        "available_charge_power": s.charge_max_w,
        "available_discharge_power": s.discharge_max_w,
    }


def sunspec_values(s: Snapshot, ctx: InverterContext) -> dict[str, float]:
    grid = grid_meter_reading(s, 1.0)
    p_dc = _dc_power(s, ctx)
    v = ctx.ocv_v(s.soc)
    p = s.battery_w + ctx.standby_w
    if abs(p) < POWER_DEADBAND_W:
        chast = SUNSPEC_CHAST_HOLDING
    else:
        chast = SUNSPEC_CHAST_DISCHARGING if p > 0 else SUNSPEC_CHAST_CHARGING
    return {
        "common_device_address": float(ctx.device_id),
        # model 203: the site's grid connection, as the inverter's external meter sees it
        "meter_current": grid.apparent_va / NOMINAL_VOLTAGE_V,
        "meter_voltage": NOMINAL_VOLTAGE_V,
        "meter_frequency": NOMINAL_FREQUENCY_HZ,
        "meter_active_power": grid.active_w,
        "meter_apparent_power": grid.apparent_va,
        "meter_reactive_power": grid.reactive_var,
        "meter_power_factor": 100.0 * grid.power_factor,
        "meter_energy_exported": grid.generated_wh,
        "meter_energy_imported": grid.consumed_wh,
        # model 124
        "storage_max_charge_power": ctx.charge_power_max_w,
        "storage_charge_state": 100.0 * s.soc,
        "storage_charge_status": float(chast),
        # model 802
        "battery_max_charge_power": s.charge_max_w,
        "battery_max_discharge_power": s.discharge_max_w,
        "battery_soc": 100.0 * s.soc,
        "battery_soh": 100.0,
        "battery_state": float(SUNSPEC_BATTERY_CONNECTED),
        "battery_voltage": v,
        "battery_current": p_dc / v if v > 0 else 0.0,
        "battery_power": ctx.battery_sign * p_dc,
    }
