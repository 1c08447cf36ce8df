"""The daemon's side of curtailment: each cycle's PV power limit, from the shared core, to the PV inverter.

Only with `devices.pv_inverter` configured; without it the loop has no `Curtailment` and nothing of this
runs. The limit is the decision's (`controller.decision.Decision.pv_limit_w`, computed by
`controller.curtail` inside `controller.core.step`, the code the offline simulation runs): this module
only writes it (`drivers.pv_inverter.PvLimitInverter`, every write read back) and checks that the device
keeps it.

The safe behaviour (docs/ramp-control.md, "Curtailment"): curtailment stops, the battery alone holds the
ramps, until the daemon restarts, when

- the PV inverter answers an exception, times out, sends garbage or does not read back what was written
  (event ``curtailment_stopped``, fault ``pv-inverter``), or
- it ignores the limit: with a limit written in each of the last `SETTLE_CYCLES` cycles (the inverter's
  lag), the PV metered more than its tolerance (`devices.pv_inverter.tolerance_w`) above the highest of
  them, for `IGNORED_CYCLES` cycles in a row (event ``curtailment_stopped``, fault
  ``pv-inverter:ignores-limit``).

On stopping, the release (100 %, disabled) is tried once; the limit's revert time drops it anyway if the
device does not take even that. The shutdown releases it too. Nothing else changes: the battery's command,
the telemetry and the counts go on as without a PV inverter.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque

import structlog

from drivers.pv_inverter import PvLimitInverter

log = structlog.get_logger("vrfb_ems.curtailment")

SETTLE_CYCLES = 3  # a limit written this many cycles ago must be in force (the inverter's lag) ...
SETTLE_TIME_CONSTANTS = 3.0  # ... or this many of its time constants ago, whichever is longer (95 %)
IGNORED_CYCLES = 3  # the PV above the limit for this many cycles in a row: the limit is ignored
FAULT = "pv-inverter"
FAULT_IGNORED = "pv-inverter:ignores-limit"


class Curtailment:
    """Write each cycle's PV power limit to `inverter`; stop curtailing on a fault (see the module)."""

    def __init__(
        self,
        inverter: PvLimitInverter,
        *,
        tolerance_w: float,
        timeout_s: float,
        period_s: float = 2.0,
        time_constant_s: float = 0.0,
    ) -> None:
        self.inverter = inverter
        self.tolerance_w = float(tolerance_w)
        self.timeout_s = float(timeout_s)
        self.stopped: str | None = None  # why curtailment stopped (None: it runs)
        self.limit_w: float | None = None  # the limit written last (None: none)
        settle = max(SETTLE_CYCLES, math.ceil(SETTLE_TIME_CONSTANTS * time_constant_s / period_s))
        self._recent: deque[float | None] = deque(maxlen=settle)  # the limits of the last cycles
        self._above = 0  # cycles in a row the PV read above the limit in force

    @property
    def active(self) -> bool:
        return self.stopped is None

    async def cycle(self, limit_w: float | None, pv_w: float | None, faults: dict[str, str]) -> None:
        """Check the last limit against the PV metered now, then write this cycle's `limit_w`."""
        if self.stopped is not None:
            return
        if self._ignored(pv_w):
            detail = (
                f"the PV read {pv_w or 0.0:.0f} W, more than {self.tolerance_w:.0f} W above the limit "
                f"{self.limit_w or 0.0:.0f} W, for {IGNORED_CYCLES} cycles"
            )
            faults[FAULT_IGNORED] = detail
            await self._stop(FAULT_IGNORED, detail)
            return
        try:
            async with asyncio.timeout(self.timeout_s):
                await self.inverter.command_limit(limit_w)
        except Exception as exc:  # the device's answer, a timeout, garbage, a read-back that did not hold
            timed_out = isinstance(exc, TimeoutError)
            detail = f"no answer within {self.timeout_s:g} s" if timed_out else f"{type(exc).__name__}: {exc}"
            faults[FAULT] = detail
            await self._stop(FAULT, detail)
            return
        self.limit_w = limit_w
        self._recent.append(limit_w)

    def _ignored(self, pv_w: float | None) -> bool:
        """Whether the PV metered now shows the limit ignored (see the module)."""
        recent = [w for w in self._recent if w is not None]
        if pv_w is None or len(recent) < (self._recent.maxlen or SETTLE_CYCLES):
            self._above = 0
            return False
        self._above = self._above + 1 if pv_w > max(recent) + self.tolerance_w else 0
        return self._above >= IGNORED_CYCLES

    async def _stop(self, fault: str, detail: str) -> None:
        self.stopped = fault
        self.limit_w = None
        self._recent.clear()
        self.inverter.driver.retry_now()  # the release now, whatever the driver's reconnect backoff
        released = await self.release()
        log.error(
            "curtailment_stopped",
            device=self.inverter.name,
            fault=fault,
            detail=detail,
            released=released,
            action="the battery alone holds the ramps until the daemon restarts; the inverter's revert "
            "time drops a limit it still holds",
        )

    async def release(self) -> bool:
        """No limit, written now and read back (the shutdown's, and a stop's); whether it was confirmed."""
        try:
            async with asyncio.timeout(self.timeout_s):
                await self.inverter.release()
        except Exception as exc:
            error = "no answer" if isinstance(exc, TimeoutError) else f"{type(exc).__name__}: {exc}"
            log.warning("pv_limit_release_failed", device=self.inverter.name, error=error)
            return False
        self.limit_w = None
        return True

    async def close(self) -> None:
        await self.inverter.close()
