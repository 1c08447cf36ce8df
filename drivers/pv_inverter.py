"""The curtailable PV inverter (`devices.pv_inverter`): its active-power limit, written through the map.

`make_pv_inverter(endpoint)` gives a `PvLimitInverter` for the SunSpec map `sunspec-pv-inverter` (model 123
`WMaxLimPct` in % of model 121's `WMax`, `WMaxLimPct_RvrtTms`, `WMaxLim_Ena`) or any map that uses its
register names: `pv_limit_pct` and `pv_limit_enable` (required), `pv_limit_revert_s` and
`pv_inverter_w_max` (optional). Every write goes through `ModbusDriver.write_setpoint`: on the wire when
the value changed or the keep-alive fell due, read back, so a limit in force is refreshed before its
revert time and a device that does not take it raises DeviceRejected.

- A limit of P W: the revert time first (where the map has it), then WMaxLimPct = P / WMax (within
  0..100 %), then WMaxLim_Ena = 1. WMax is the device's own (model 121) when it reports one, else the
  configured rated power; with neither, DeviceMisconfigured.
- No limit: WMaxLimPct = 100 % and WMaxLim_Ena = 0, written once and then left alone (no keep-alive: a
  disabled limit needs none), until a fault clears what the driver knows.
- `release()` writes the release whatever was written before, read back: the shutdown's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from typing import Any

from config.curtailment import PvInverter
from drivers.errors import DeviceMisconfigured, InvalidValue
from drivers.modbus import DEFAULT_SETPOINT_KEEPALIVE_S, ModbusDriver
from drivers.registermap import RegisterMap, load_register_map

__all__ = ["PV_LIMIT_REGISTERS", "PvLimitInverter", "make_pv_inverter"]

PCT, ENABLE, REVERT, W_MAX, POWER = (
    "pv_limit_pct", "pv_limit_enable", "pv_limit_revert_s", "pv_inverter_w_max", "pv_inverter_power",
)  # fmt: skip
PV_LIMIT_REGISTERS = (PCT, ENABLE)
"""The registers a PV inverter map must have."""


class PvLimitInverter:
    """A PV inverter whose active power is limited by `command_limit` [W] (None: no limit)."""

    def __init__(
        self,
        driver: ModbusDriver,
        *,
        rated_w: float | None,
        revert_s: float | None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        rmap = driver.register_map
        if driver.register_map.sunspec is None:  # a SunSpec map is checked once its models are found
            for name in (*PV_LIMIT_REGISTERS, *((REVERT,) if revert_s else ())):
                rmap.get(name)  # DeviceMisconfigured now, not in the first cycle
        self.driver = driver
        self.name = driver.name
        self._rated_w = rated_w
        self._revert_s = revert_s
        self._w_max: float | None = None
        self._released = False  # the release was written and read back since the last fault
        self._monotonic = monotonic

    def __repr__(self) -> str:
        return f"PvLimitInverter({self.driver.name})"

    async def w_max(self) -> float:
        """WMax [W], the 100 % of WMaxLimPct: the configured rated power when there is one (it overrides a
        device that reports a wrong WMax or scale factor), else the device's (model 121)."""
        if self._w_max is None:
            rmap = await self.driver.ready_map()
            missing = [n for n in PV_LIMIT_REGISTERS if n not in rmap]
            if missing:
                raise DeviceMisconfigured(f"no PV power limit (SunSpec model 123): {missing} missing",
                                          device=self.driver.name)  # fmt: skip
            w_max = self._rated_w
            if not w_max and W_MAX in rmap:
                w_max = (await self.driver.read([W_MAX]))[W_MAX]
            if not w_max:
                raise DeviceMisconfigured("WMax is missing or 0 and no rated_power_w is configured; cannot "
                                          "scale a limit", device=self.driver.name)  # fmt: skip
            self._w_max = float(w_max)
        return self._w_max

    async def command_limit(self, watts: float | None) -> None:
        """Limit the output to `watts` [W] (None: no limit). A limit is written when it changed or its
        keep-alive is due; the release once."""
        if watts is None:
            if not self._released:
                await self._release(force=False)
            return
        if not math.isfinite(watts):
            raise InvalidValue(f"cannot limit the PV to {watts!r} W", device=self.driver.name)
        pct = max(0.0, min(100.0, watts / await self.w_max() * 100.0)) + 0.0
        self._released = False
        d = self.driver
        try:
            if self._revert_s and REVERT in d.register_map:
                await d.write_setpoint(REVERT, self._revert_s)
            await d.write_setpoint(PCT, pct)
            await d.write_setpoint(ENABLE, 1.0)
        except BaseException:
            d.forget_setpoints()  # what the device holds is not known: the next cycle writes it all again
            raise

    async def release(self) -> None:
        """No limit, written and read back now whatever was written before (the shutdown's)."""
        await self._release(force=True)

    async def _release(self, *, force: bool) -> None:
        d = self.driver
        self._released = False
        try:
            if force:
                d.forget_setpoints()
            await d.write_setpoint(PCT, 100.0)
            await d.write_setpoint(ENABLE, 0.0)
        except BaseException:
            d.forget_setpoints()
            raise
        self._released = True

    async def read_power(self) -> float | None:
        """The AC power the inverter reports [W] (model 103 W), None where the map or the device has none."""
        rmap = await self.driver.ready_map()
        return (await self.driver.read([POWER]))[POWER] if POWER in rmap else None

    async def read(self, names: Iterable[str]) -> dict[str, float | None]:
        return await self.driver.read(names)

    async def close(self) -> None:
        await self.driver.close()


def make_pv_inverter(
    endpoint: PvInverter,
    *,
    register_map: RegisterMap | None = None,
    **driver_kw: Any,
) -> PvLimitInverter:
    """A PvLimitInverter for `endpoint` (`devices.pv_inverter`); `driver_kw` go to ModbusDriver (pool,
    setpoint_keepalive_s, clock ...). The keep-alive must be below the endpoint's revert time
    (WMaxLimPct_RvrtTms), or the inverter would drop the limit between two refreshes: DeviceMisconfigured
    otherwise."""
    keepalive = float(driver_kw.get("setpoint_keepalive_s", DEFAULT_SETPOINT_KEEPALIVE_S))
    if endpoint.revert_s and keepalive >= endpoint.revert_s:
        raise DeviceMisconfigured(
            f"{endpoint.map}: setpoint_keepalive_s {keepalive:g} s must be below the PV inverter's revert "
            f"time revert_s {endpoint.revert_s:g} s"
        )
    rmap = register_map if register_map is not None else load_register_map(endpoint.map)
    driver = ModbusDriver(endpoint, rmap, **driver_kw)
    # not the array's (DC) nameplate: the inverter scales WMaxLimPct by its own AC rating
    rated = endpoint.rated_power_w
    clock: Callable[[], float] = driver_kw.get("clock", time.monotonic)
    return PvLimitInverter(driver, rated_w=rated, revert_s=endpoint.revert_s or None, monotonic=clock)
