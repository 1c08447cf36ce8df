"""Resampling a series onto the control period's grid.

An output step takes the mean of the input samples whose timestamps fall inside it when there are any
(downsampling), otherwise the linear interpolation of the input at the start of the step (upsampling). On
the input's own grid the series is returned unchanged.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from simulator.profiles.base import ProfileError, iso

if TYPE_CHECKING:
    pass

FloatArray = NDArray[np.float64]
PathLike = str | Path


def resample(
    t_utc: ArrayLike, values: ArrayLike, period_s: float, start_utc: float, end_utc: float
) -> tuple[FloatArray, FloatArray]:
    """Resample a series onto the uniform grid [start_utc, end_utc) of step `period_s`.

    An output step takes the mean of the input samples that fall inside it when there are any
    (downsampling), otherwise the linear interpolation of the input at the start of the step
    (upsampling). A series already on the output grid comes back unchanged. The input's first and last
    values are held for at most one input step beyond its ends.

    Parameters
    ----------
    t_utc : array_like
        Input timestamps, strictly increasing, seconds since 1970-01-01 UTC [s].
    values : array_like
        Input values, any unit.
    period_s : float
        Output step [s].
    start_utc, end_utc : float
        Output span [s]; the last step is the last one that ends by `end_utc`.

    Returns
    -------
    t_out : numpy.ndarray
        Start of each output step [s].
    v_out : numpy.ndarray
        Output values, in the input's unit.

    Raises
    ------
    ProfileError
        When the output span is not covered by the input.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.ndim != 1 or t.shape != v.shape or len(t) == 0:
        raise ProfileError("resample: t_utc and values must be equal-length, non-empty 1-D arrays")
    if not period_s > 0:
        raise ProfileError(f"resample: period_s must be positive, got {period_s}")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise ProfileError("resample: t_utc must be strictly increasing")
    n = math.floor((end_utc - start_utc) / period_s + 1e-9)
    if n < 1:
        raise ProfileError(f"resample: the span {iso(start_utc)} .. {iso(end_utc)} holds no step")
    grid = start_utc + np.arange(n, dtype=np.float64) * period_s
    reach = float(np.median(np.diff(t))) if len(t) > 1 else period_s
    if grid[0] < t[0] - reach - 1e-6 or grid[-1] > t[-1] + reach + 1e-6:
        raise ProfileError(
            f"resample: the series covers {iso(t[0])} .. {iso(t[-1])}, not the requested "
            f"{iso(start_utc)} .. {iso(end_utc)}"
        )
    return grid, resample_window(t, v, period_s, start_utc, 0, n)


def resample_window(
    t_utc: FloatArray, values: FloatArray, period_s: float, start_utc: float, first: int, stop: int
) -> FloatArray:
    """Steps `first` .. `stop` of the grid ``start_utc + k * period_s``, as `resample` computes them.

    The samples given must include every sample inside those steps and one on each side of them (or the
    series' first and last): then each step's value is the same as in the resampling of the whole
    series (the same linear interpolation between the same two samples, the same mean of the same
    samples added in the same order), so a long series can be resampled a window at a time.

    Parameters
    ----------
    t_utc, values : numpy.ndarray
        Samples, strictly increasing in time [s UTC].
    period_s, start_utc : float
        The grid: step [s] and first instant [s UTC].
    first, stop : int
        The grid steps wanted.

    Returns
    -------
    numpy.ndarray
        One value per step.
    """
    grid = start_utc + np.arange(first, stop, dtype=np.float64) * period_s
    out = np.interp(grid, t_utc, values)
    k = np.floor((t_utc - start_utc) / period_s + 1e-9).astype(np.int64)
    inside = (k >= first) & (k < stop)
    bins, v = k[inside], values[inside]
    if bins.size:  # k does not decrease: number the distinct steps, add their samples in order
        new = np.empty(bins.size, dtype=np.bool_)
        new[0] = True
        np.not_equal(bins[1:], bins[:-1], out=new[1:])
        rank = np.cumsum(new) - 1
        counts = np.bincount(rank)
        sums = np.bincount(rank, weights=v)
        out[bins[new] - first] = sums / counts
    return out


def resample_word(input_step_s: float, period_s: float) -> str:
    if math.isclose(input_step_s, period_s, rel_tol=1e-6):
        return f"at {period_s:g} s"
    how = "averaged" if period_s > input_step_s else "interpolated"
    return f"{how} {input_step_s:g} s -> {period_s:g} s"
