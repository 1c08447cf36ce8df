"""Synthetic profiles for tests that drive the plant: constant, and a ramp where every sample differs."""

from __future__ import annotations

import numpy as np

from simulator.profiles import Profiles

T0_UTC = 1514764800.0  # 2018-01-01 00:00 UTC


def flat_profiles(
    pv_w: float = 3000.0,
    load_w: float = 1000.0,
    hours: float = 24.0,
    period_s: float = 2.0,
    t0_utc: float = T0_UTC,
) -> Profiles:
    """Constant PV and load."""
    n = max(2, round(hours * 3600.0 / period_s))
    t = t0_utc + period_s * np.arange(n, dtype=np.float64)
    return Profiles(t, period_s, np.full(n, float(pv_w)), np.full(n, float(load_w)), "flat", "flat")


def ramp_profiles(
    pv_w_per_s: float = 1.0,
    load_w: float = 1500.0,
    hours: float = 2.0,
    period_s: float = 2.0,
    t0_utc: float = T0_UTC,
) -> Profiles:
    """PV rising linearly from 0 (every sample differs: what a test of update atomicity needs)."""
    n = max(2, round(hours * 3600.0 / period_s))
    t = t0_utc + period_s * np.arange(n, dtype=np.float64)
    return Profiles(t, period_s, pv_w_per_s * (t - t0_utc), np.full(n, float(load_w)), "ramp", "flat")
