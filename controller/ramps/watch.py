"""Live ramp watching, one reading per control cycle (the daemon's loop)."""

from __future__ import annotations

import math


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
