"""Shadow mode (`vrfb-ems run --shadow`): the whole daemon, but nothing is ever written to the inverter.

The daemon wraps the raw inverter in a `ShadowInverter` before the control loop wraps it in its last
guard (`controller.daemon.guard`), so the loop runs unchanged: it reads every device, decides, passes the
command through the guard, and the shadow records it instead of writing it. Every path that writes goes
through `command_power` (the cycle's command, the fallback, the night charge, the shutdown setpoint), so
none reaches the device, and neither does the driver's keep-alive or a SunSpec revert timer: the driver is
never asked to write. The telemetry rows hold the would-be command in `battery_cmd_w` and `shadow = 1`.

What the driver would have put on the wire is logged (debug level, `shadow_write`): a command that
changed, or an unchanged one when the keep-alive (`daemon.setpoint_keepalive_s`) falls due, as the
driver's `write_setpoint` does; the counts are logged at stop (`shadow_summary`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import structlog

from drivers.protocols import BatteryInverter, BatteryReading

log = structlog.get_logger("vrfb_ems.shadow")


class ShadowInverter:
    """A BatteryInverter that reads the real inverter and withholds every command."""

    def __init__(self, inverter: BatteryInverter, *, keepalive_s: float, clock: Callable[[], float]) -> None:
        self.inner = inverter
        self.keepalive_s = keepalive_s
        self._clock = clock
        self._sent: tuple[float, float] | None = None  # (watts, when) of the last would-be write
        self.last_w: float | None = None  # the latest command received
        self.withheld = 0  # would-be writes: changed commands and keep-alives
        self.keepalives = 0  # ... of which keep-alives of an unchanged command

    def __repr__(self) -> str:
        return f"ShadowInverter({self.inner!r})"

    async def read_state(self) -> BatteryReading:
        """The inverter's reading, without the setpoint it holds: nothing this run sent is in it, so the
        guard must not take it for a second writer's."""
        return dataclasses.replace(await self.inner.read_state(), setpoint_w=None)

    async def command_power(self, watts: float) -> None:
        """Record the command; never write it."""
        now = self._clock()
        self.last_w = watts
        sent = self._sent
        if sent is None or watts != sent[0]:
            cause = "changed"
        elif now - sent[1] >= self.keepalive_s:
            cause = "keep-alive"
            self.keepalives += 1
        else:
            return  # the driver would skip it too
        self._sent = (watts, now)
        self.withheld += 1
        log.debug("shadow_write", power_w=watts, cause=cause)

    async def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if close is not None:
            await close()
