"""Curtailment in the decision core: the PV power limit `controller.core.step` gives as its second output.

Compiled with the core (numba, inlined into `step`); plain Python in the daemon. Only when a curtailable PV
inverter is configured (``setpoints.curtail``): otherwise the limit is NaN and nothing here runs.

The battery comes first: `step` decides its command as it always has. What the command leaves of the grid
exchange is then held to two floors by limiting the PV, each PV watt less raising the exchange by a watt:

- the limiter's: the lowest exchange its ramp allows next (its reference for this sample less one period
  of its slope, within its band of the exchange metered one window before; docs/ramp-control.md);
- the export cap's: minus the cap less its margin.

The ceiling is the PV that lands the exchange on the higher floor. It becomes the limit when it binds
(below the PV measured), when the PV is held at the last limit (measured within `pv_held_tol_w` of it, so
the sky may give more than is seen: the limit rises with the floor, at the ramp's slope), and as a standing
guard while the battery can take no charge at all (the SOC at the window's top, or no charge power
available), where a PV step would otherwise reach the grid for a cycle before anything could answer it.
Otherwise, and at or above the inverter's rated power, it is released (NaN). Missing measurements release
it too: curtailment never acts on a guess.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.jit import njit

FLAG_CURTAILED = 8  # the command's exchange was held by limiting the PV (a bit of core's FLAG_*)
DEADBAND_W = 1.0  # a ceiling less than this below the PV does not bind (rounding, not a ramp)


@njit(cache=True, inline="always")
def lowest_exchange(ref: float, slope_w: float, before: float, band_w: float) -> float:
    """The lowest exchange the limiter allows at the next sample: its reference less its slope, kept within
    its band of the value metered a window before (NaN: none metered)."""
    low = ref - slope_w
    if before == before:
        low = min(max(low, before - band_w), before + band_w)
    return float(low)


@njit(cache=True, inline="always")
def pv_limit(
    pv_w: float,
    net_w: float,
    cmd: float,
    x_bat: float,
    x_low: float,
    soc: float,
    p_charge_avail: float,
    sp: Any,
    st: Any,
) -> float:
    """The PV power limit [W] for this cycle, NaN for none; stored in the state (``pv_limit_w``).

    `net_w` = load - PV; `cmd` the battery's command (+ = discharge); `x_bat` what the limiter bounds with
    that command (``a - cmd``) and `x_low` the lowest it allows (NaN: the limiter is not in force).
    """
    if sp.curtail == 0:
        return np.nan
    held = st.pv_limit_w == st.pv_limit_w and pv_w >= st.pv_limit_w - sp.pv_held_tol_w
    ceiling = math.inf
    if x_low == x_low:
        ceiling = pv_w + (x_bat - x_low)
    cap = sp.export_cap_w
    if cap == cap:
        ceiling = min(ceiling, pv_w + (net_w - cmd) + max(cap - sp.cap_margin_w, 0.0))
    limit = np.nan
    if ceiling < math.inf:
        full = soc >= sp.soc_max or (p_charge_avail == p_charge_avail and p_charge_avail <= 0.0)
        if held or full or ceiling < pv_w - DEADBAND_W:
            limit = max(ceiling, 0.0)
            if limit >= sp.pv_rated_w:
                limit = np.nan
    st.pv_limit_w = limit
    return float(limit)


@njit(cache=True, inline="always")
def no_limit(st: Any) -> float:
    """Release the limit (a fallback, or a method curtailment does not serve); NaN."""
    st.pv_limit_w = np.nan
    return np.nan
