"""PV ramp-rate counting: three definitions of a violation, the counts on the grid exchange, a moving average.

A ramp rate is always Eq. (1) of Foles et al.: the change of power over a time difference, relative to the
nameplate, in %/min::

    RR = (P(t) - P(t - dt_R)) / P_N / dt_R[min] * 100

The three definitions differ only in which two values are compared (see ``docs/kpis.md``):

``"paper"`` (default)
    consecutive samples of the series, ``dt_R`` = one control step. This is what the decision core flags
    (``controller.core.FLAG_RAMP_VIOLATION``) and what reproduces the counts of the paper's Fig. 4(b) on
    averaged series: a 900 s moving average cannot move faster than ``P_N`` per 15 min (6.7 %/min), so it
    gives 0 violations at a 10 %/min limit.
``"sliding-window"``
    ``P(t)`` against ``P(t - window)``, every sample (grid-code style). With the default 60 s window the
    test is ``|P(t) - P(t - 60 s)| >= limit % of P_N``.
``"interval-average"``
    consecutive averages over back-to-back intervals of ``window`` seconds (EPRI / NREL style), the
    intervals counted from the first sample of the series.

A violation is ``|RR| >= limit`` (the core's test). Ramps are counted on the series the world sees
(`count_ramps`): the raw PV, the grid exchange (metered, or ``load - pv - battery``) and the PV + battery
output with the delivered battery power. A raw-PV violation is *controlled* when the grid exchange stayed
within the limit at the same comparison; the paper's own count, what the core commanded, is kept apart
as ``commanded``. Everything here is vectorised numpy and allocates
O(N): one year at 2 s (15.8 M samples) is counted in well under a second per definition.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, cast, get_args

import numpy as np
import numpy.typing as npt

from controller.jit import njit

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Definition = Literal["paper", "sliding-window", "interval-average"]
DEFINITIONS: tuple[str, ...] = get_args(Definition)
DEFAULT_DEFINITION: Definition = "paper"
DEFAULT_WINDOW_S = 60.0

_DESCRIPTIONS = {
    "paper": "slope between consecutive samples, in %/min of the nameplate (paper Eq. 1), |RR| >= limit",
    "sliding-window": "|P(t) - P(t - window)| >= limit x window/60 s % of the nameplate, every sample",
    "interval-average": "consecutive window averages differ by >= limit x window/60 s % of the nameplate",
}


def _floats(x: npt.ArrayLike) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"expected a 1-D series, got shape {a.shape}")
    return a


def _check_definition(definition: str) -> Definition:
    if definition not in DEFINITIONS:
        raise ValueError(f"unknown ramp definition {definition!r}; expected one of {', '.join(DEFINITIONS)}")
    return cast(Definition, definition)


def window_samples(window_s: float, dt_s: float) -> int:
    """Number of control steps in a window.

    Parameters
    ----------
    window_s : float
        Window length [s].
    dt_s : float
        Control step [s].

    Returns
    -------
    int
        ``window_s / dt_s``, which must be a whole number >= 1.

    Raises
    ------
    ValueError
        If the window is not a positive whole multiple of the step.
    """
    if not (dt_s > 0 and window_s > 0):
        raise ValueError(f"window_s ({window_s}) and dt_s ({dt_s}) must be > 0")
    n = round(window_s / dt_s)
    if n < 1 or not math.isclose(n * dt_s, window_s, rel_tol=1e-9, abs_tol=1e-9):
        raise ValueError(f"window {window_s} s is not a whole multiple of the step {dt_s} s")
    return int(n)


def _window_differences(csum: FloatArray, n: int) -> FloatArray:
    """Sum over the trailing window of ``n`` samples from a cumulative sum that starts with 0."""
    m = csum.size - 1
    total = np.empty(m)
    k = min(n - 1, m)
    total[:k] = csum[1 : k + 1]
    if n <= m:
        total[k:] = csum[n:] - csum[: m - n + 1]
    return total


def moving_average(x: npt.ArrayLike, n: int) -> FloatArray:
    """Trailing moving average over ``n`` samples, including the current one.

    The window is shorter at the start of the series (sample ``k < n`` averages samples ``0..k``), as the
    decision core's filter is after a restart. NaN samples are left out of the mean; a window holding no
    valid sample gives NaN.

    Parameters
    ----------
    x : array_like
        Series, e.g. PV power [W], one value per control step.
    n : int
        Window length [samples], >= 1.

    Returns
    -------
    numpy.ndarray
        Float64 series of the same length and unit as ``x``.

    Notes
    -----
    Computed from cumulative sums, O(N) for any ``n``. The rounding error of a window's sum is about
    ``n * eps * |cumulative sum|``: for a year of 2 s PV data and a 15 min window it stays below 1e-4 W.
    """
    a = _floats(x)
    n = int(n)
    if n < 1:
        raise ValueError(f"moving-average window must be >= 1 sample, got {n}")
    if n == 1 or a.size == 0:
        return a.copy()
    m = a.size
    valid = ~np.isnan(a)
    all_valid = bool(valid.all())
    csum = np.empty(m + 1)
    csum[0] = 0.0
    np.cumsum(a if all_valid else np.where(valid, a, 0.0), out=csum[1:])
    total = _window_differences(csum, n)
    if all_valid:
        count = np.minimum(np.arange(1, m + 1, dtype=np.float64), float(n))
        return total / count
    ccount = np.empty(m + 1)
    ccount[0] = 0.0
    np.cumsum(valid, dtype=np.float64, out=ccount[1:])
    count = _window_differences(ccount, n)
    out = np.full(m, np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return out


def interval_averages(x: npt.ArrayLike, dt_s: float, window_s: float = DEFAULT_WINDOW_S) -> FloatArray:
    """Averages over back-to-back intervals of ``window_s``, counted from the first sample.

    Parameters
    ----------
    x : array_like
        Series [W], one value per control step of ``dt_s``.
    dt_s : float
        Control step [s].
    window_s : float
        Interval length [s], a whole multiple of ``dt_s``.

    Returns
    -------
    numpy.ndarray
        One mean per complete interval [W] (an incomplete last interval is dropped); NaN samples are left
        out of the mean, an interval with no valid sample gives NaN.
    """
    a = _floats(x)
    n = window_samples(window_s, dt_s)
    m = a.size // n
    block = a[: m * n].reshape(m, n)
    valid = ~np.isnan(block)
    count = valid.sum(axis=1)
    total = np.where(valid, block, 0.0).sum(axis=1)
    out = np.full(m, np.nan)
    np.divide(total, count, out=out, where=count > 0)
    return out


def ramp_rates(
    p_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    definition: str = DEFAULT_DEFINITION,
    window_s: float = DEFAULT_WINDOW_S,
) -> FloatArray:
    """Ramp rates, paper Eq. (1), under one of the three definitions.

    Parameters
    ----------
    p_w : array_like
        Power series [W], one value per control step of ``dt_s``.
    dt_s : float
        Control step [s].
    nameplate_w : float
        PV nameplate power ``P_N`` [W].
    definition : {"paper", "sliding-window", "interval-average"}
        Which two values are compared (module docstring).
    window_s : float
        Window [s] of the "sliding-window" and "interval-average" definitions; ignored by "paper".

    Returns
    -------
    numpy.ndarray
        Signed ramp rates [%/min of ``P_N``]. "paper" and "sliding-window": one per sample (NaN where there
        is no earlier sample to compare with); "interval-average": one per complete interval (the first is
        NaN).
    """
    d = _check_definition(definition)
    a = _floats(p_w)
    if not nameplate_w > 0:
        raise ValueError(f"nameplate_w must be > 0, got {nameplate_w}")
    out = np.full(a.size, np.nan)
    if d == "paper":
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        # Same operations, in the same order, as controller.core.step, so the flags agree bit for bit.
        out[1:] = np.diff(a) / nameplate_w / (dt_s / 60.0) * 100.0
        return out
    if d == "sliding-window":
        lag = window_samples(window_s, dt_s)
        out[lag:] = (a[lag:] - a[:-lag]) / nameplate_w / (lag * dt_s / 60.0) * 100.0
        return out
    avg = interval_averages(a, dt_s, window_s)
    rr = np.full(avg.size, np.nan)
    rr[1:] = np.diff(avg) / nameplate_w / (window_s / 60.0) * 100.0
    return rr


def violations(
    p_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
    window_s: float = DEFAULT_WINDOW_S,
) -> BoolArray:
    """Where a series violates the ramp limit, one flag per sample.

    Parameters
    ----------
    p_w : array_like
        Power series [W], one value per control step of ``dt_s``.
    dt_s : float
        Control step [s].
    nameplate_w : float
        PV nameplate power ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit [%/min of ``P_N``]; a violation is ``|RR| >= limit``.
    definition : {"paper", "sliding-window", "interval-average"}
        See the module docstring.
    window_s : float
        Window [s] of the two non-paper definitions.

    Returns
    -------
    numpy.ndarray
        Boolean mask of the length of ``p_w``. "paper" and "sliding-window": True at each sample whose ramp
        violates. "interval-average": True at the first sample of each interval whose average differs from
        the previous interval's by the limit or more. NaN never violates.
    """
    a = _floats(p_w)
    rr = ramp_rates(a, dt_s, nameplate_w, definition, window_s)
    hit = np.abs(rr) >= limit_pct_per_min
    if definition != "interval-average":
        return hit
    mask = np.zeros(a.size, dtype=np.bool_)
    n = window_samples(window_s, dt_s)
    mask[np.flatnonzero(hit) * n] = True
    return mask


def count_violations(
    p_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
    window_s: float = DEFAULT_WINDOW_S,
) -> int:
    """Number of violations of the ramp limit (see `violations`); samples, or interval pairs."""
    return int(np.count_nonzero(violations(p_w, dt_s, nameplate_w, limit_pct_per_min, definition, window_s)))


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


def _compared(x: FloatArray, dt_s: float, definition: Definition, window_s: float) -> FloatArray:
    """Per comparison, the earlier value each later one is compared with (NaN where there is none):
    samples for "paper" and "sliding-window", interval averages for "interval-average"."""
    if definition == "interval-average":
        avg = interval_averages(x, dt_s, window_s)
        out = np.full(avg.size, np.nan)
        out[1:] = avg[:-1]
        return out
    lag = 1 if definition == "paper" else window_samples(window_s, dt_s)
    out = np.full(x.size, np.nan)
    out[lag:] = x[:-lag]
    return out


def _per_comparison(x: FloatArray, dt_s: float, definition: Definition, window_s: float) -> FloatArray:
    """The later value of each comparison: the sample itself, or the interval average."""
    return interval_averages(x, dt_s, window_s) if definition == "interval-average" else x


def _on_samples(hit: BoolArray, size: int, dt_s: float, definition: Definition, window_s: float) -> BoolArray:
    """A per-comparison mask as a per-sample mask (intervals: at their first sample)."""
    if definition != "interval-average":
        return hit
    mask = np.zeros(size, dtype=np.bool_)
    mask[np.flatnonzero(hit) * window_samples(window_s, dt_s)] = True
    return mask


def infeasible_violations(
    pv_w: npt.ArrayLike,
    load_w: npt.ArrayLike,
    grid_w: npt.ArrayLike,
    charge_avail_w: npt.ArrayLike,
    discharge_avail_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = DEFAULT_DEFINITION,
    window_s: float = DEFAULT_WINDOW_S,
    standby_w: float = 0.0,
) -> BoolArray:
    """Where no battery power within the available limits could have kept the grid exchange within the limit.

    Parameters
    ----------
    pv_w, load_w, grid_w : array_like
        PV, load and grid exchange [W] (grid + = import), one value per control step of ``dt_s``.
    charge_avail_w, discharge_avail_w : array_like
        Battery AC power available at each step [W], >= 0 (the SOC-dependent limits, capped by the
        inverter).
    dt_s, nameplate_w, limit_pct_per_min, definition, window_s
        As for `violations`.
    standby_w : float
        The battery's standby draw [W], metered with its power: the metered battery power spans
        ``[-charge - standby, discharge - standby]``.

    Returns
    -------
    numpy.ndarray
        Boolean mask like `violations`: True where the grid exchange, compared as the definition says with
        the value it really had, could not have stayed within the limit even with the battery at its full
        available charge or discharge power (``grid = load - pv - battery``). The controller's own
        history is taken as given; the SOC window is not a limit here, the battery's power is.
    """
    d = _check_definition(definition)
    pv, load, grid = _floats(pv_w), _floats(load_w), _floats(grid_w)
    ch, dis = _floats(charge_avail_w), _floats(discharge_avail_w)
    if not (pv.shape == load.shape == grid.shape == ch.shape == dis.shape):
        raise ValueError("pv_w, load_w, grid_w, charge_avail_w and discharge_avail_w must have one length")
    span_s = window_s if d != "paper" else dt_s
    limit_w = limit_pct_per_min / 100.0 * nameplate_w * span_s / 60.0
    net = _per_comparison(load - pv, dt_s, d, window_s)
    need = net - _compared(grid, dt_s, d, window_s)  # the battery power that holds the grid where it was
    lo = -_per_comparison(ch, dt_s, d, window_s) - standby_w - limit_w
    hi = _per_comparison(dis, dt_s, d, window_s) - standby_w + limit_w
    with np.errstate(invalid="ignore"):
        hit = (need <= lo) | (need >= hi)
    return _on_samples(hit, pv.size, dt_s, d, window_s)


@dataclass(frozen=True, slots=True)
class RampCounts:
    """Violations of the ramp limit, counted on what the grid sees.

    Attributes
    ----------
    definition : str
        The violation definition used ("paper", "sliding-window" or "interval-average").
    original : int
        Violations of the raw PV series (what the grid would see without a battery).
    controlled : int or None
        Raw-PV violations at which the grid exchange stayed within the limit (the outcome-based CRR
        numerator); None when no grid series was given.
    grid_violations : int or None
        Every violation of the grid exchange, whatever its cause (PV, load, the controller itself).
    output_violations : int or None
        Every violation of the PV + battery output (battery = delivered, not commanded, power).
    infeasible : int or None
        Raw-PV violations that no battery power within the available limits could have kept within the
        limit (`infeasible_violations`); None without the inputs.
    commanded : int or None
        "paper" only: raw-PV violation steps at which the core commanded the full smoothing
        (``FLAG_RAMP_CONTROLLED``): the paper's count, what it commanded, not what the grid saw.
    limit_pct_per_min, nameplate_w, dt_s : float
        The limit [%/min of the nameplate], ``P_N`` [W] and the control step [s].
    window_s : float or None
        Window [s] of the non-paper definitions; None for "paper".
    """

    definition: str
    original: int
    controlled: int | None
    grid_violations: int | None
    output_violations: int | None
    infeasible: int | None
    commanded: int | None
    limit_pct_per_min: float
    nameplate_w: float
    dt_s: float
    window_s: float | None

    @property
    def crr(self) -> float | None:
        """Controlled ramps ratio on the outcome, ``controlled / original`` [0..1]; None when it cannot
        be counted (no violation, or no grid series)."""
        return self.controlled / self.original if self.original and self.controlled is not None else None

    @property
    def crr_commanded(self) -> float | None:
        """The paper's CRR, ``commanded / original`` [0..1]: the share of violations it commanded away."""
        return self.commanded / self.original if self.original and self.commanded is not None else None

    def __add__(self, other: RampCounts) -> RampCounts:
        """The counts of two periods counted alike (e.g. telemetry segments of different steps)."""
        if (self.definition, self.limit_pct_per_min, self.nameplate_w) != (
            other.definition,
            other.limit_pct_per_min,
            other.nameplate_w,
        ):
            raise ValueError("only counts of one definition, limit and nameplate add up")

        def plus(a: int | None, b: int | None) -> int | None:
            return None if a is None or b is None else a + b

        return RampCounts(
            definition=self.definition,
            original=self.original + other.original,
            controlled=plus(self.controlled, other.controlled),
            grid_violations=plus(self.grid_violations, other.grid_violations),
            output_violations=plus(self.output_violations, other.output_violations),
            infeasible=plus(self.infeasible, other.infeasible),
            commanded=plus(self.commanded, other.commanded),
            limit_pct_per_min=self.limit_pct_per_min,
            nameplate_w=self.nameplate_w,
            dt_s=self.dt_s,
            window_s=self.window_s,
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready description (the ``"ramps"`` entry of kpis.json)."""
        unit = "interval pairs" if self.definition == "interval-average" else "samples"
        return {
            "definition": self.definition,
            "description": _DESCRIPTIONS[self.definition],
            "original": self.original,
            "controlled": self.controlled,
            "grid_violations": self.grid_violations,
            "output_violations": self.output_violations,
            "infeasible": self.infeasible,
            "commanded": self.commanded,
            "limit_pct_per_min": float(self.limit_pct_per_min),
            "nameplate_w": float(self.nameplate_w),
            "dt_s": float(self.dt_s),
            "window_s": None if self.window_s is None else float(self.window_s),
            "unit": unit,
        }


def count_ramps(
    pv_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    *,
    definition: str = DEFAULT_DEFINITION,
    window_s: float = DEFAULT_WINDOW_S,
    grid_w: npt.ArrayLike | None = None,
    battery_w: npt.ArrayLike | None = None,
    load_w: npt.ArrayLike | None = None,
    charge_avail_w: npt.ArrayLike | None = None,
    discharge_avail_w: npt.ArrayLike | None = None,
    standby_w: float = 0.0,
    ramp_controlled: npt.ArrayLike | None = None,
) -> RampCounts:
    """Count the violations of the raw PV, of the grid exchange and of the PV + battery output.

    Parameters
    ----------
    pv_w : array_like
        Raw PV AC power [W], one value per control step.
    dt_s : float
        Control step [s].
    nameplate_w : float
        PV nameplate ``P_N`` [W].
    limit_pct_per_min : float
        Ramp-rate limit [%/min of ``P_N``].
    definition : {"paper", "sliding-window", "interval-average"}
        Violation definition.
    window_s : float
        Window [s] of the non-paper definitions.
    grid_w : array_like, optional
        The grid exchange [W], + = import: metered (telemetry) or ``load - pv - battery`` (simulation).
        Gives ``controlled`` and ``grid_violations``.
    battery_w : array_like, optional
        Delivered battery AC power [W], + = discharge. Gives ``output_violations``.
    load_w, charge_avail_w, discharge_avail_w : array_like, optional
        Load [W] and available battery power [W]; with ``grid_w`` they give ``infeasible``.
    standby_w : float
        The battery's standby draw [W], included in `battery_w` (see `infeasible_violations`).
    ramp_controlled : array_like of bool, optional
        "paper" only: the core's ``FLAG_RAMP_CONTROLLED`` per step; gives ``commanded``.

    Returns
    -------
    RampCounts
    """
    d = _check_definition(definition)
    pv = _floats(pv_w)
    raw = violations(pv, dt_s, nameplate_w, limit_pct_per_min, d, window_s)

    def series(x: npt.ArrayLike | None, name: str) -> FloatArray | None:
        if x is None:
            return None
        a = _floats(x)
        if a.shape != pv.shape:
            raise ValueError(f"shape mismatch: pv {pv.shape}, {name} {a.shape}")
        return a

    grid = series(grid_w, "grid_w")
    battery = series(battery_w, "battery_w")
    load = series(load_w, "load_w")
    ch = series(charge_avail_w, "charge_avail_w")
    dis = series(discharge_avail_w, "discharge_avail_w")
    controlled = grid_violations = output_violations = infeasible = commanded = None
    if grid is not None:
        grid_hit = violations(grid, dt_s, nameplate_w, limit_pct_per_min, d, window_s)
        grid_violations = int(np.count_nonzero(grid_hit))
        controlled = int(np.count_nonzero(raw & ~grid_hit))
        if load is not None and ch is not None and dis is not None:
            hopeless = infeasible_violations(
                pv, load, grid, ch, dis, dt_s, nameplate_w, limit_pct_per_min, d, window_s, standby_w
            )
            infeasible = int(np.count_nonzero(raw & hopeless))
    if battery is not None:
        output_violations = count_violations(pv + battery, dt_s, nameplate_w, limit_pct_per_min, d, window_s)
    if ramp_controlled is not None and d == "paper":
        flags = np.asarray(ramp_controlled, dtype=np.bool_)
        if flags.shape != pv.shape:
            raise ValueError(f"shape mismatch: pv {pv.shape}, ramp_controlled {flags.shape}")
        commanded = int(np.count_nonzero(raw & flags))
    return RampCounts(
        definition=d,
        original=int(np.count_nonzero(raw)),
        controlled=controlled,
        grid_violations=grid_violations,
        output_violations=output_violations,
        infeasible=infeasible,
        commanded=commanded,
        limit_pct_per_min=float(limit_pct_per_min),
        nameplate_w=float(nameplate_w),
        dt_s=float(dt_s),
        window_s=None if d == "paper" else float(window_s),
    )


# --- counting over consecutive chunks ----------------------------------------------------------------------

# The columns of `RampCounter.bucket_counts`: the fields of `RampCounts`, per bucket.
ORIGINAL, CONTROLLED, GRID_VIOLATIONS, OUTPUT_VIOLATIONS, INFEASIBLE, COMMANDED = range(6)
COUNT_FIELDS = ("original", "controlled", "grid_violations", "output_violations", "infeasible", "commanded")

IntArray = npt.NDArray[np.intp]
Available = Callable[[IntArray], tuple[FloatArray, FloatArray]]
"""The battery's available (charge, discharge) AC power [W] at the given steps of the current chunk."""


@njit(cache=True, nogil=True)
def _count_samples(
    pv: FloatArray,
    grid: FloatArray,
    battery: FloatArray,
    controlled_flag: BoolArray,
    prev_pv: FloatArray,
    prev_grid: FloatArray,
    prev_out: FloatArray,
    bucket: npt.NDArray[np.int64],
    use_grid: bool,
    use_battery: bool,
    use_flags: bool,
    use_bucket: bool,
    nameplate_w: float,
    span_min: float,
    limit: float,
    counts: npt.NDArray[np.int64],
    raw_at: IntArray,
) -> int:
    """`violations` of the "paper" and "sliding-window" definitions, one pass over a chunk, counted per
    bucket: the same operations in the same order as `ramp_rates`, so every comparison agrees bit for bit.
    `prev_*` hold the `lag` samples before the chunk (NaN before the series). Returns how many raw-PV
    violations it wrote into `raw_at` (their indices)."""
    lag = len(prev_pv)
    n_raw = 0
    for k in range(len(pv)):
        before = pv[k - lag] if k >= lag else prev_pv[k]
        raw = abs((pv[k] - before) / nameplate_w / span_min * 100.0) >= limit
        b = bucket[k] if use_bucket else 0
        if raw:
            counts[b, 0] += 1
            raw_at[n_raw] = k
            n_raw += 1
        if use_grid:
            before = grid[k - lag] if k >= lag else prev_grid[k]
            if abs((grid[k] - before) / nameplate_w / span_min * 100.0) >= limit:
                counts[b, 2] += 1
            elif raw:
                counts[b, 1] += 1
        if use_battery:
            before = pv[k - lag] + battery[k - lag] if k >= lag else prev_out[k]
            if abs((pv[k] + battery[k] - before) / nameplate_w / span_min * 100.0) >= limit:
                counts[b, 3] += 1
        if use_flags and raw and controlled_flag[k]:
            counts[b, 5] += 1
    return n_raw


class RampCounter:
    """`count_ramps` over a series that arrives in consecutive chunks, with the same counts, exactly.

    Each chunk's comparisons reach back into the previous one (the last sample, the last `window`, the
    interval the chunk cut in two), so the counter carries that much of the series and nothing more: a
    year at 2 s is counted in a few megabytes. "paper" and "sliding-window" run one compiled pass per
    chunk; "interval-average" forms the interval means with `interval_averages` itself. The infeasible
    count needs the battery's available power only where the raw PV violates, so it is asked for at those
    steps (`available`), not computed for every step.

    Counts can also be kept per bucket (an integer per step, e.g. the hour of the period it falls in; a
    violation belongs to the bucket of its sample, an interval's to that of its first sample):
    `bucket_counts`.

    Parameters
    ----------
    dt_s, nameplate_w, limit_pct_per_min, definition, window_s, standby_w
        As for `count_ramps`.
    """

    def __init__(
        self,
        dt_s: float,
        nameplate_w: float,
        limit_pct_per_min: float,
        *,
        definition: str = DEFAULT_DEFINITION,
        window_s: float = DEFAULT_WINDOW_S,
        standby_w: float = 0.0,
    ) -> None:
        self.definition = _check_definition(definition)
        if not nameplate_w > 0:
            raise ValueError(f"nameplate_w must be > 0, got {nameplate_w}")
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.dt_s, self.nameplate_w = float(dt_s), float(nameplate_w)
        self.limit_pct_per_min, self.window_s, self.standby_w = (
            float(limit_pct_per_min),
            float(window_s),
            standby_w,
        )
        self._lag = 1 if self.definition == "paper" else window_samples(window_s, dt_s)
        span_s = dt_s if self.definition == "paper" else window_s
        self._limit_w = limit_pct_per_min / 100.0 * nameplate_w * span_s / 60.0  # as infeasible_violations
        self._counts = np.zeros((1, len(COUNT_FIELDS)), dtype=np.int64)
        self._given: tuple[bool, ...] | None = None
        self._tail: dict[str, FloatArray] = {}  # the samples the next chunk compares with
        self._tail_bucket = 0
        self._prev_avg: dict[str, float] = {}  # interval-average: the last complete interval's means
        self._tail_ch = self._tail_dis = np.zeros(0)  # ... and the open interval's available power

    # -- public ---------------------------------------------------------------------------------------
    def add(
        self,
        pv_w: npt.ArrayLike,
        *,
        grid_w: npt.ArrayLike | None = None,
        battery_w: npt.ArrayLike | None = None,
        load_w: npt.ArrayLike | None = None,
        available: Available | None = None,
        ramp_controlled: npt.ArrayLike | None = None,
        bucket: npt.ArrayLike | None = None,
    ) -> None:
        """Count the next chunk of the series.

        Parameters
        ----------
        pv_w, grid_w, battery_w, load_w, ramp_controlled
            As for `count_ramps`, this chunk's part; give the same ones with every chunk.
        available : callable, optional
            ``available(steps) -> (charge_avail_w, discharge_avail_w)`` at those steps of this chunk (with
            `grid_w` and `load_w`, gives ``infeasible``).
        bucket : array_like of int, optional
            The bucket of each step (>= 0, non-decreasing is not required).
        """
        pv = _floats(pv_w)
        n = pv.size
        grid = self._series(grid_w, n, "grid_w")
        battery = self._series(battery_w, n, "battery_w")
        load = self._series(load_w, n, "load_w")
        flags = None if ramp_controlled is None else np.asarray(ramp_controlled, dtype=np.bool_)
        if flags is not None and flags.shape != pv.shape:
            raise ValueError(f"shape mismatch: pv {pv.shape}, ramp_controlled {flags.shape}")
        given = (grid is not None, battery is not None, grid is not None and load is not None
                 and available is not None, flags is not None and self.definition == "paper")  # fmt: skip
        if self._given is None:
            self._given = given
        elif given != self._given:
            raise ValueError("give the same series with every chunk")
        buckets = None if bucket is None else np.ascontiguousarray(bucket, dtype=np.int64)
        if buckets is not None:
            if buckets.shape != pv.shape:
                raise ValueError(f"shape mismatch: pv {pv.shape}, bucket {buckets.shape}")
            if n and int(buckets.min()) < 0:
                raise ValueError("buckets must be >= 0")
            self._grow(int(buckets.max()) + 1 if n else 1)
        if n == 0:
            return
        if self.definition == "interval-average":
            self._add_intervals(pv, grid, battery, load, available, buckets)
        else:
            self._add_samples(pv, grid, battery, load, available, flags, buckets)

    def counts(self) -> RampCounts:
        """The counts so far, as `count_ramps` gives them for the whole series."""
        total = self._counts.sum(axis=0)
        grid, battery, infeasible, commanded = self._given or (False, False, False, False)

        def field(column: int, present: bool) -> int | None:
            return int(total[column]) if present else None

        return RampCounts(
            definition=self.definition,
            original=int(total[ORIGINAL]),
            controlled=field(CONTROLLED, grid),
            grid_violations=field(GRID_VIOLATIONS, grid),
            output_violations=field(OUTPUT_VIOLATIONS, battery),
            infeasible=field(INFEASIBLE, infeasible),
            commanded=field(COMMANDED, commanded),
            limit_pct_per_min=self.limit_pct_per_min,
            nameplate_w=self.nameplate_w,
            dt_s=self.dt_s,
            window_s=None if self.definition == "paper" else self.window_s,
        )

    def bucket_counts(self) -> npt.NDArray[np.int64]:
        """Counts per bucket, one row per bucket, columns `COUNT_FIELDS` (0 where a series is not given)."""
        return self._counts.copy()

    # -- inside ---------------------------------------------------------------------------------------
    @staticmethod
    def _series(x: npt.ArrayLike | None, n: int, name: str) -> FloatArray | None:
        if x is None:
            return None
        a = _floats(x)
        if a.size != n:
            raise ValueError(f"shape mismatch: pv ({n},), {name} {a.shape}")
        return a

    def _grow(self, size: int) -> None:
        if size > len(self._counts):
            grown = np.zeros((max(size, 2 * len(self._counts)), len(COUNT_FIELDS)), dtype=np.int64)
            grown[: len(self._counts)] = self._counts
            self._counts = grown

    def _before(self, name: str) -> FloatArray:
        return self._tail.get(name, np.full(self._lag, np.nan))

    def _add_samples(
        self,
        pv: FloatArray,
        grid: FloatArray | None,
        battery: FloatArray | None,
        load: FloatArray | None,
        available: Available | None,
        flags: BoolArray | None,
        buckets: npt.NDArray[np.int64] | None,
    ) -> None:
        lag, n = self._lag, pv.size
        none = np.zeros(0)
        prev_grid = self._before("grid")
        raw_at = np.empty(n, dtype=np.intp)
        span_min = self.dt_s / 60.0 if self.definition == "paper" else lag * self.dt_s / 60.0
        n_raw = _count_samples(
            pv, none if grid is None else grid, none if battery is None else battery,
            np.zeros(0, dtype=np.bool_) if flags is None else flags,
            self._before("pv"), prev_grid, self._before("out"),
            np.zeros(0, dtype=np.int64) if buckets is None else buckets,
            grid is not None, battery is not None, bool(self._given and self._given[3]), buckets is not None,
            self.nameplate_w, span_min, self.limit_pct_per_min, self._counts, raw_at,
        )  # fmt: skip
        if self._given and self._given[2] and n_raw and grid is not None and load is not None:
            at = raw_at[:n_raw]
            ch, dis = self._available(available, at)
            compared = np.where(at >= lag, grid[np.maximum(at - lag, 0)], prev_grid[np.minimum(at, lag - 1)])
            need = (load[at] - pv[at]) - compared
            lo = -ch - self.standby_w - self._limit_w
            hi = dis - self.standby_w + self._limit_w
            with np.errstate(invalid="ignore"):
                hopeless = (need <= lo) | (need >= hi)
            rows = np.zeros(len(at), dtype=np.int64) if buckets is None else buckets[at]
            np.add.at(self._counts[:, INFEASIBLE], rows[hopeless], 1)
        # what the next chunk compares with: the last `lag` samples (fewer when the chunk is short)
        self._tail["pv"] = self._last(self._before("pv"), pv)
        if grid is not None:
            self._tail["grid"] = self._last(prev_grid, grid)
        if battery is not None:
            self._tail["out"] = self._last(self._before("out"), pv + battery)

    def _last(self, before: FloatArray, x: FloatArray) -> FloatArray:
        if x.size >= self._lag:
            return x[-self._lag :].copy()
        return np.concatenate((before, x))[-self._lag :]

    @staticmethod
    def _available(available: Available | None, at: IntArray) -> tuple[FloatArray, FloatArray]:
        assert available is not None
        ch, dis = available(at)
        return _floats(ch), _floats(dis)

    def _add_intervals(
        self,
        pv: FloatArray,
        grid: FloatArray | None,
        battery: FloatArray | None,
        load: FloatArray | None,
        available: Available | None,
        buckets: npt.NDArray[np.int64] | None,
    ) -> None:
        n = self._lag  # samples per interval
        carried = len(self._tail.get("pv", ()))
        series = {"pv": pv}
        if grid is not None:
            series["grid"] = grid
        if battery is not None:
            series["out"] = pv + battery
        infeasible = bool(self._given and self._given[2]) and load is not None and grid is not None
        if infeasible:
            assert load is not None
            series["net"] = load - pv
        ext = {k: np.concatenate((self._tail[k], x)) if carried else x for k, x in series.items()}
        m = len(ext["pv"]) // n
        full = m * n
        first_bucket = np.zeros(m, dtype=np.int64)
        if buckets is not None and m:
            starts = np.arange(m) * n - carried  # the first sample of each interval, in chunk steps
            first_bucket = np.where(starts >= 0, buckets[np.maximum(starts, 0)], self._tail_bucket)
        averages = {k: interval_averages(x[:full], self.dt_s, self.window_s) for k, x in ext.items()}

        def hits(name: str) -> tuple[BoolArray, FloatArray]:
            avg = averages[name]
            before = np.concatenate(([self._prev_avg.get(name, np.nan)], avg[:-1])) if m else avg
            rr = (avg - before) / self.nameplate_w / (self.window_s / 60.0) * 100.0  # as ramp_rates
            return np.abs(rr) >= self.limit_pct_per_min, before

        raw, _ = hits("pv")
        self._bump(ORIGINAL, first_bucket[raw])
        if grid is not None:
            grid_hit, grid_before = hits("grid")
            self._bump(GRID_VIOLATIONS, first_bucket[grid_hit])
            self._bump(CONTROLLED, first_bucket[raw & ~grid_hit])
            if infeasible and raw.any():
                rows = np.flatnonzero(raw)
                ch, dis = self._interval_available(available, rows, carried)
                need = averages["net"][rows] - grid_before[rows]
                lo = -interval_averages(ch, self.dt_s, self.window_s) - self.standby_w - self._limit_w
                hi = interval_averages(dis, self.dt_s, self.window_s) - self.standby_w + self._limit_w
                with np.errstate(invalid="ignore"):
                    hopeless = (need <= lo) | (need >= hi)
                self._bump(INFEASIBLE, first_bucket[rows[hopeless]])
        if battery is not None:
            out_hit, _ = hits("out")
            self._bump(OUTPUT_VIOLATIONS, first_bucket[out_hit])
        if m:
            self._prev_avg = {k: float(avg[-1]) for k, avg in averages.items()}
        # the interval this chunk leaves open, with the available power of its steps (asked for now)
        self._tail = {k: x[full:].copy() for k, x in ext.items()}
        start = full - carried  # the open interval's first step in this chunk (< 0: it began before)
        if infeasible and len(self._tail["pv"]):
            own = np.arange(max(start, 0), len(pv))
            ch, dis = self._available(available, own) if own.size else (np.zeros(0), np.zeros(0))
            keep = self._tail_ch if start < 0 else np.zeros(0)
            self._tail_ch = np.concatenate((keep, ch))
            self._tail_dis = np.concatenate((self._tail_dis if start < 0 else np.zeros(0), dis))
        if start >= 0 and start < len(pv):
            self._tail_bucket = int(buckets[start]) if buckets is not None else 0

    def _interval_available(
        self, available: Available | None, rows: IntArray, carried: int
    ) -> tuple[FloatArray, FloatArray]:
        """The available power at every step of the intervals `rows` (the carried steps' from the tail)."""
        n = self._lag
        steps = (rows[:, None] * n + np.arange(n)[None, :]).ravel() - carried  # chunk steps; < 0: carried
        ch = np.empty(steps.size)
        dis = np.empty(steps.size)
        old = steps < 0
        if old.any():
            ch[old] = self._tail_ch[steps[old] + carried]
            dis[old] = self._tail_dis[steps[old] + carried]
        if (~old).any():
            c, d = self._available(available, steps[~old])
            ch[~old], dis[~old] = c, d
        return ch, dis

    def _bump(self, column: int, rows: npt.NDArray[np.int64]) -> None:
        if rows.size:
            np.add.at(self._counts[:, column], rows, 1)
