"""Live ramp watching, one reading per control cycle (the daemon's loop): `RampWatch`, the slope to the
last cycle; `SlidingWatch`, the change over any window and the cause of each violation."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from controller.ramps.causes import CAUSES, Loop, classify, lagging
from controller.ramps.definitions import DEFAULT_WINDOW_S


class RampWatch:
    """A measured series, one value per control cycle: does its slope to the previous value violate the
    limit (Eq. 1, as the core tests the PV)? For the daemon's metered grid exchange, live."""

    def __init__(self) -> None:
        self._t: float | None = None
        self._x: float | None = None

    def update(
        self, t_s: float, x: float | None, nameplate_w: float, limit_pct_per_min: float, max_gap_s: float
    ) -> bool:
        """Take the value at `t_s` [s]; True when it violates against the previous one (at most
        `max_gap_s` earlier). A missing value (None or not finite) breaks the series."""
        prev_t, prev_x = self._t, self._x
        if x is None or not math.isfinite(x):
            self._t = self._x = None
            return False
        self._t, self._x = t_s, x
        if prev_t is None or prev_x is None or not 0.0 < t_s - prev_t <= max_gap_s:
            return False
        rr = (x - prev_x) / nameplate_w / ((t_s - prev_t) / 60.0) * 100.0
        return abs(rr) >= limit_pct_per_min


TIME_TOLERANCE = 0.25
"""A reading within this share of a control period of ``t - window`` is the one a window earlier."""
GAP_PERIODS = 3.0
"""Readings more than this many periods apart are not consecutive (the command's change is unknown)."""


@dataclass(frozen=True, slots=True)
class Sliding:
    """One cycle's sliding-window verdict on the metered grid exchange.

    cause : the cause of its violation (`controller.ramps.causes.CAUSES`), None when it does not violate
    new_event : the violation starts an event (none in the window before it)
    """

    cause: str | None = None
    new_event: bool = False


@dataclass(frozen=True, slots=True)
class _Reading:
    t: float
    grid: float  # NaN: missing
    net: float  # grid + battery
    command: float  # the command, or what the battery delivered where it is not known
    deviation: float  # command - what the battery delivered
    expected: float  # the deviation the command's recent changes explain


class SlidingWatch:
    """The metered grid exchange against its reading a window earlier, each cycle, and the cause of each
    violation: `controller.ramps.series` and `controller.ramps.causes` live, for the daemon.

    It keeps the readings of the last window (a 60 s ring: 30 at 2 s) and the command's changes of the
    last `Loop.horizon_s`. The reading compared is the one nearest ``t - window``, within
    `TIME_TOLERANCE` of a period (a cycle that was skipped leaves that sample uncompared); on readings
    one period apart it gives the counts of `controller.ramps.RampCounter` on the same series.
    """

    def __init__(self, window_s: float = DEFAULT_WINDOW_S) -> None:
        self.window_s = float(window_s)
        self._ring: deque[_Reading] = deque()
        self._changes: deque[tuple[float, float]] = deque()  # (t, |change of the command|)
        self._last: _Reading | None = None
        self._last_bad: float | None = None

    def update(
        self,
        t_s: float,
        grid_w: float | None,
        battery_w: float | None,
        command_w: float | None,
        soc: float | None,
        charge_avail_w: float | None,
        discharge_avail_w: float | None,
        *,
        nameplate_w: float,
        limit_pct_per_min: float,
        loop: Loop,
    ) -> Sliding:
        """Take the cycle at `t_s` [s]: the metered grid exchange and battery power, the command the
        inverter was given (None: none was), the SOC and the available power (None: not known)."""
        grid, battery = _number(grid_w), _number(battery_w)
        delivered = battery + loop.standby_w
        command = _number(command_w)
        command = command if math.isfinite(command) else delivered
        last = self._last
        consecutive = last is not None and 0.0 < t_s - last.t <= GAP_PERIODS * loop.period_s
        before = last.command if last is not None and consecutive else delivered
        change = abs(command - before)
        self._changes.append((t_s, change if math.isfinite(change) else 0.0))
        while self._changes and t_s - self._changes[0][0] > loop.horizon_s + 1e-9:
            self._changes.popleft()
        expected = sum(loop.lag_share(t_s - t) * c for t, c in self._changes)
        now = _Reading(t_s, grid, grid + battery, command, command - delivered, expected)
        self._last = now
        tolerance = TIME_TOLERANCE * loop.period_s
        target = t_s - self.window_s
        ring = self._ring
        while ring and ring[0].t < target - tolerance:
            ring.popleft()
        # the ring is in time order from the first reading at or after target - tolerance: the nearest
        # to the target is that one or the next
        nearest = [ring[0], ring[1]] if len(ring) > 1 else list(ring)
        earlier = min(nearest, key=lambda r: abs(r.t - target), default=None)
        ring.append(now)
        if earlier is None or abs(earlier.t - target) > tolerance:
            return Sliding()
        if not (math.isfinite(grid) and math.isfinite(earlier.grid)):  # a reading is missing
            return Sliding()
        span_s = t_s - earlier.t
        rr = (grid - earlier.grid) / nameplate_w / (span_s / 60.0) * 100.0
        if not abs(rr) >= limit_pct_per_min:
            return Sliding()
        limit_w = limit_pct_per_min / 100.0 * nameplate_w * span_s / 60.0
        lagged = lagging([now.deviation, earlier.deviation], [now.expected, earlier.expected], limit_w)
        code = classify(
            [grid - earlier.grid], [(now.net - now.command) - (earlier.net - earlier.command)],
            [(now.net - now.command) - (earlier.grid - loop.standby_w)], [bool(lagged.all())],
            [now.net - earlier.net + earlier.command], [_number(soc)],
            [_number(charge_avail_w)], [_number(discharge_avail_w)], limit_w, loop,
        )[0]  # fmt: skip
        new_event = self._last_bad is None or t_s - self._last_bad >= self.window_s - tolerance
        self._last_bad = t_s
        return Sliding(CAUSES[int(code)], new_event)


def _number(x: float | None) -> float:
    return math.nan if x is None else float(x)
