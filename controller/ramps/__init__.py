"""PV ramp-rate counting: three definitions of a violation, the counts on the grid exchange, a moving average.

A ramp rate is always Eq. (1) of Foles et al.: the change of power over a time difference, relative to the
nameplate, in %/min::

    RR = (P(t) - P(t - dt_R)) / P_N / dt_R[min] * 100

The three definitions differ only in which two values are compared (see ``docs/kpis.md``):

``"paper"``
    consecutive samples of the series, ``dt_R`` = one control step. This is what the decision core flags
    (``controller.core.FLAG_RAMP_VIOLATION``) and what reproduces the counts of the paper's Fig. 4(b) on
    averaged series: a 900 s moving average cannot move faster than ``P_N`` per 15 min (6.7 %/min), so it
    gives 0 violations at a 10 %/min limit.
``"sliding-window"`` (default)
    ``P(t)`` against ``P(t - window)``, every sample: how a utility's meter reads a limit on the change
    over *any* window. With the default 60 s window the test is ``|P(t) - P(t - 60 s)| >= limit % of
    P_N``; its violations also count as events (`controller.ramps.series`) and each of the grid's has a
    cause (`controller.ramps.causes`).
``"interval-average"``
    consecutive averages over back-to-back intervals of ``window`` seconds (EPRI / NREL style), the
    intervals counted from the first sample of the series.

A violation is ``|RR| >= limit`` (the core's test). Ramps are counted on the series the world sees
(`count_ramps`): the raw PV, the grid exchange (metered, or ``load - pv - battery``) and the PV + battery
output with the delivered battery power. A raw-PV violation is *controlled* when the grid exchange stayed
within the limit at the same comparison; the paper's own count, what the core commanded, is kept apart
as ``commanded`` (always on the paper's definition). `SeriesCounter` counts every definition of a series
at once. Everything here is vectorised numpy: whole arrays (`count_ramps`) or chunks in O(window) memory
(`RampCounter`), with one implementation of each definition for both; `RampWatch` and `SlidingWatch`
watch the daemon's readings live.

Modules: `definitions` (rates, masks, averages), `series` (every definition of one series), `causes`
(why the grid still violated), `counts` (`count_ramps`, `RampCounts`), `counter` (`RampCounter`),
`watch` (live).
"""

from controller.ramps.causes import CAUSES, CauseCounter, CauseCounts, EventTally, Loop, main_cause
from controller.ramps.counter import (
    COMMANDED,
    CONTROLLED,
    COUNT_FIELDS,
    GRID_VIOLATIONS,
    INFEASIBLE,
    ORIGINAL,
    OUTPUT_VIOLATIONS,
    Available,
    RampCounter,
)
from controller.ramps.counts import RampCounts, count_ramps, grid_columns, infeasible_violations
from controller.ramps.definitions import (
    DEFAULT_DEFINITION,
    DEFAULT_WINDOW_S,
    DEFINITIONS,
    PAPER,
    BoolArray,
    Definition,
    FloatArray,
    count_violations,
    effective_window,
    interval_averages,
    moving_average,
    ramp_rates,
    violations,
    window_samples,
)
from controller.ramps.series import SERIES, SeriesCounter, SeriesRamps, series_ramps
from controller.ramps.watch import RampWatch, Sliding, SlidingWatch

__all__ = [
    "CAUSES",
    "COMMANDED",
    "CONTROLLED",
    "COUNT_FIELDS",
    "DEFAULT_DEFINITION",
    "DEFAULT_WINDOW_S",
    "DEFINITIONS",
    "GRID_VIOLATIONS",
    "INFEASIBLE",
    "ORIGINAL",
    "OUTPUT_VIOLATIONS",
    "PAPER",
    "SERIES",
    "Available",
    "BoolArray",
    "CauseCounter",
    "CauseCounts",
    "Definition",
    "EventTally",
    "FloatArray",
    "Loop",
    "RampCounter",
    "RampCounts",
    "RampWatch",
    "SeriesCounter",
    "SeriesRamps",
    "Sliding",
    "SlidingWatch",
    "count_ramps",
    "count_violations",
    "effective_window",
    "grid_columns",
    "infeasible_violations",
    "interval_averages",
    "main_cause",
    "moving_average",
    "ramp_rates",
    "series_ramps",
    "violations",
    "window_samples",
]
