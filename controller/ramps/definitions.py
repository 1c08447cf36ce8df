"""The three definitions of a ramp violation on one series: ramp rates, violation masks and counts, the
moving average and the interval averages (whole arrays, vectorised numpy; see the package docstring)."""

from __future__ import annotations

import math
from typing import Literal, cast, get_args

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Definition = Literal["paper", "sliding-window", "interval-average"]
DEFINITIONS: tuple[str, ...] = get_args(Definition)
PAPER: Definition = "paper"
"""The default of the functions of one definition here (`ramp_rates`, `violations`, ...): Eq. (1)."""
DEFAULT_DEFINITION: Definition = "sliding-window"
"""The default of the outcome's counts (`count_ramps`, `RampCounter`, `vrfb-ems simulate`, `kpi`)."""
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


def effective_window(window_s: float, dt_s: float) -> float:
    """The window the windowed definitions count with: `window_s` when it is a whole number of steps
    (`window_samples`), else the nearest whole number of steps (at least one) times the step: a 0.7 s
    control period counts a 60 s window as 86 steps, 60.2 s."""
    if not (dt_s > 0 and window_s > 0):
        raise ValueError(f"window_s ({window_s}) and dt_s ({dt_s}) must be > 0")
    n = round(window_s / dt_s)
    if n >= 1 and math.isclose(n * dt_s, window_s, rel_tol=1e-9, abs_tol=1e-9):
        return float(window_s)
    return max(1, n) * float(dt_s)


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
    definition: str = PAPER,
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
    definition: str = PAPER,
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
    definition: str = PAPER,
    window_s: float = DEFAULT_WINDOW_S,
) -> int:
    """Number of violations of the ramp limit (see `violations`); samples, or interval pairs."""
    return int(np.count_nonzero(violations(p_w, dt_s, nameplate_w, limit_pct_per_min, definition, window_s)))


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
