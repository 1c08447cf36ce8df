"""The plant's curtailable PV inverter (`devices.pv_inverter`): its physics, its registers and its commands.

The physics (`PvInverterModel`): the inverter delivers min(the profile's PV, the limit in force); a new
limit takes effect through a first-order lag of `response_time_constant_s`, from the output it has; a
limit released (or reverted) rises to the rated power the same way, and is then gone. A limit not
refreshed within its revert time (WMaxLimPct_RvrtTms, 0 = never) is dropped, as a SunSpec inverter does.
The `ignore-limit` fault makes it accept every write (the read-back holds) and deliver all the PV anyway.

The registers (`sunspec-pv-inverter` map, SunSpec models 1, 103, 121, 123): model 103's W and WH are the
PV delivered, St is 5 (throttled) while the limit holds the output below the PV, 4 (MPPT) otherwise, 2
(sleeping) at night; model 121's WMax is the rated power. The commands (`PvLimitControls`): a write of
WMaxLimPct or WMaxLim_Ena sets the limit (WMaxLimPct of WMax while WMaxLim_Ena = 1, none while 0) and
restarts its revert time; a write of WMaxLimPct_RvrtTms alone applies from the next command. WMaxLim_Ena
other than 0 or 1 is refused (Modbus exception 0x03), the image left as it was.
"""

from __future__ import annotations

import logging
import math

from config.curtailment import PvInverter
from drivers.errors import DriverError, InvalidValue
from drivers.registermap import load_register_map
from simulator.plant.devices import DeviceRegisters
from simulator.plant.image import RegisterTable
from simulator.plant.inverter_commands import EXC_ILLEGAL_VALUE
from simulator.plant.physics import Physics, Snapshot

log = logging.getLogger(__name__)

PV_INVERTER_MAP = "sunspec-pv-inverter"
ST_SLEEPING, ST_MPPT, ST_THROTTLED = 2, 4, 5  # SunSpec model 103 St
THROTTLED_W = 1.0  # the output this far below the PV: throttled
RELEASED_W = 0.5  # a released limit this close to the rated power is gone


class PvInverterModel:
    """What the PV inverter does with a limit: the physics side, advanced by `simulator.plant.physics`."""

    def __init__(self, rated_w: float, time_constant_s: float) -> None:
        self.rated_w = float(rated_w)
        self.tau_s = float(time_constant_s)
        self.limit_w: float | None = None  # the limit commanded and enabled (None: none)
        self.revert_s = 0.0  # the commanded limit is dropped this long after its last write (0: never)
        self.written_t: float | None = None  # plant time of the last write of a limit
        self.in_force_w = math.inf  # the limit the output follows, after the lag (inf: none)
        self.reverted = False
        self.ignoring = False  # the `ignore-limit` fault

    def write(self, limit_w: float | None, revert_s: float, t_s: float) -> None:
        self.limit_w = None if limit_w is None else max(float(limit_w), 0.0)
        self.revert_s = max(float(revert_s), 0.0)
        self.written_t = t_s
        self.reverted = False

    def revert_due(self, t_s: float) -> bool:
        """Drop a limit not refreshed within its revert time; whether it was dropped now."""
        if self.limit_w is None or self.revert_s <= 0.0 or self.written_t is None:
            return False
        if t_s - self.written_t < self.revert_s - 1e-9:
            return False
        self.limit_w, self.reverted = None, True
        return True

    def deliver(self, available_w: float) -> float:
        """The output now for `available_w` of PV."""
        return available_w if self.ignoring else min(available_w, self.in_force_w)

    def advance(self, available_w: float, h: float) -> None:
        """The limit in force after `h` seconds, from the output for `available_w` now."""
        limit = self.limit_w
        if self.in_force_w == math.inf:
            if limit is None:
                return
            self.in_force_w = available_w  # a new limit: the output moves from where it is
        target = self.rated_w if limit is None else limit
        lag = math.exp(-h / self.tau_s) if self.tau_s > 0 else 0.0
        self.in_force_w = target + (self.in_force_w - target) * lag
        if limit is None and self.in_force_w >= self.rated_w - RELEASED_W:
            self.in_force_w = math.inf

    @property
    def in_force(self) -> float | None:
        return None if self.in_force_w == math.inf or self.ignoring else self.in_force_w


def model_of(pv_inverter: PvInverter | None, nameplate_w: float) -> PvInverterModel | None:
    """The physics of a configured PV inverter (None: none configured)."""
    if pv_inverter is None:
        return None
    return PvInverterModel(pv_inverter.rated_w(nameplate_w), pv_inverter.response_time_constant_s)


def pv_inverter_values(s: Snapshot, device_id: int, rated_w: float) -> dict[str, float]:
    """Model 1, 103 and 121 values of a snapshot (the model 123 controls keep what was written)."""
    if s.pv_w <= 0.0:
        state = ST_SLEEPING
    elif s.pv_available_w is not None and s.pv_w < s.pv_available_w - THROTTLED_W:
        state = ST_THROTTLED
    else:
        state = ST_MPPT
    return {
        "common_device_address": float(device_id),
        "pv_inverter_power": max(s.pv_w, 0.0),
        "pv_inverter_energy": s.pv_wh,
        "pv_inverter_state": float(state),
        "pv_inverter_w_max": rated_w,
    }


class PvLimitControls:
    """Model 123's limit registers: which writes set the limit, and what a revert resets."""

    PCT = "pv_limit_pct"
    ENABLE = "pv_limit_enable"
    REVERT = "pv_limit_revert_s"

    def initialise(self, regs: DeviceRegisters) -> None:
        self.revert(regs)
        regs.set(self.REVERT, 0.0)

    def on_write(
        self, regs: DeviceRegisters, table: RegisterTable, address: int, count: int
    ) -> tuple[float | None, float] | None:
        """(the limit in % of WMax or None, its revert time [s]) for a write that commands it; None for one
        that does not (the revert time alone); InvalidValue to refuse it."""

        def touched(name: str) -> bool:
            reg = regs.register(name)
            return reg.table == table.value and reg.address < address + count and address < reg.end

        if not any(touched(n) for n in (self.PCT, self.ENABLE, self.REVERT)):
            return None
        enable = regs.get(self.ENABLE)
        if enable not in (0.0, 1.0):
            raise InvalidValue(f"{self.ENABLE}: {enable:g} is neither 0 (disabled) nor 1 (enabled)")
        if not (touched(self.PCT) or touched(self.ENABLE)):
            return None  # a new revert time applies from the next command
        pct = regs.get(self.PCT) if enable == 1.0 else None
        return pct, regs.get(self.REVERT)

    def revert(self, regs: DeviceRegisters) -> None:
        regs.set(self.ENABLE, 0.0)
        regs.set(self.PCT, 100.0)


class ServedPvInverter:
    """The PV inverter as the plant serves it: its registers, rendered from the physics, and the client
    writes of its limit passed to the physics."""

    def __init__(self, pv_inverter: PvInverter, physics: Physics, model: PvInverterModel) -> None:
        if physics.pv_inverter is not model:
            raise ValueError("the physics does not model this PV inverter")
        try:
            regmap = load_register_map(pv_inverter.map)
        except DriverError as exc:
            raise ValueError(str(exc)) from exc
        missing = [n for n in (PvLimitControls.PCT, PvLimitControls.ENABLE, PvLimitControls.REVERT)
                   if n not in regmap]  # fmt: skip
        if missing:
            raise ValueError(f"the plant cannot serve PV inverter map {regmap.device!r}: no {missing}")
        self.config, self.physics, self.model = pv_inverter, physics, model
        self.regs = DeviceRegisters(regmap, pv_inverter.device_id)
        self.controls = PvLimitControls()
        self.controls.initialise(self.regs)
        self.regs.image.on_client_write(self.on_write)
        self._reverted_applied = False

    def render(self, s: Snapshot) -> dict[str, float]:
        return pv_inverter_values(s, self.regs.device_id, self.model.rated_w)

    def on_write(self, table: RegisterTable, address: int, values: list[int]) -> int | None:
        try:
            command = self.controls.on_write(self.regs, table, address, len(values))
        except InvalidValue as exc:
            log.info("plant: the PV inverter refuses a write to %s %d: %s", table.value, address, exc)
            return EXC_ILLEGAL_VALUE
        if command is not None:
            pct, revert_s = command
            self.physics.write_pv_limit(None if pct is None else pct / 100.0 * self.model.rated_w, revert_s)
            self._reverted_applied = False
        return None

    def after_advance(self) -> None:
        """A limit the physics dropped for want of a refresh: the registers read back as reverted."""
        if self.model.reverted and not self._reverted_applied:
            self.controls.revert(self.regs)
            self._reverted_applied = True
            log.info(
                "plant: the PV inverter's limit was not refreshed within %g s: dropped", self.model.revert_s
            )
