"""The limiter's history of the exchange it bounds, in the core's ring buffer: (time, value) pairs, the
oldest overwritten. `controller.core.step` pushes one entry a cycle (the exchange as metered, or as
commanded in a simulation whose battery delivers within its step) and reads the entry one window before the
next sample, to keep the reference within its band of it. Compiled with the core (inlined); plain Python in
the daemon.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.jit import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, inline="always")
def hist_push(t: float, x: float, st: Any, ring: FloatArray) -> None:
    """Append (t, x) to the limiter's history: the ring as (time, value) pairs, the oldest overwritten."""
    slots = len(ring) // 2
    head = st.hist_head
    ring[2 * head] = t
    ring[2 * head + 1] = x
    st.hist_head = head + 1 if head + 1 < slots else 0
    if st.hist_count < slots:
        st.hist_count += 1


@njit(cache=True, inline="always")
def hist_at(t_want: float, st: Any, ring: FloatArray, period_s: float) -> float:
    """The value of the history at `t_want` (the entry within half a period of it), NaN when none."""
    n = st.hist_count
    slots = len(ring) // 2
    if n == 0 or slots == 0:
        return np.nan
    newest = st.hist_head - 1 if st.hist_head > 0 else slots - 1
    back = int(math.floor((ring[2 * newest] - t_want) / period_s + 0.5))  # noqa: RUF046 - an int in numba too
    best = np.nan
    best_gap = 0.5 * period_s + 1e-6
    for k in (back - 1, back, back + 1):  # the estimate, and its neighbours after an irregular step
        if 0 <= k < n:
            j = newest - k
            if j < 0:
                j += slots
            gap = abs(ring[2 * j] - t_want)
            if gap <= best_gap:
                best, best_gap = ring[2 * j + 1], gap
    return float(best)
