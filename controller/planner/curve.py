"""The battery's efficiency as a piecewise-linear curve of AC power, the planner's view of the VRFB.

The curve is data: points (AC power [W], efficiency [-]) for each direction, relative to the battery's
nominal DC energy per unit of SOC, ``E_nom = battery.capacity_wh / battery.capacity_soc_span`` [Wh]:

- charge:    d SOC / d t = eta_c(P) P / E_nom      (P the AC charge power)
- discharge: d SOC / d t = P / (eta_d(P) E_nom)    (P the AC discharge power)

`segments` turns each into LP segments: the concave hull of the SOC gained per hour, ``eta_c(P) P``, and the
convex hull of the SOC spent per hour, ``P / eta_d(P)``, both through the origin. The segments' marginal
efficiencies then fall with power, so an LP that minimises cost fills the efficient segment first and needs
no binaries (see docs/planner.md for when it would not, and what the planner does then). Below the most
efficient power the hull is the straight line to it: the pumps make a VRFB inefficient at low power, and
the hull's value is what running at that power for part of the step gives.

The default points come from the VRFB model (`simulator.planner_curve`, checked by
tests/test_planner_curve.py); the curve does not depend on the SOC (the model's efficiency varies by about
+-3 % over the 0.25-0.65 window).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.planner.errors import PlanError

FloatArray = npt.NDArray[np.float64]


def nominal_wh_per_soc(capacity_wh: float, capacity_soc_span: float) -> float:
    """E_nom, the DC energy per unit of SOC the curve is relative to [Wh]."""
    return capacity_wh / capacity_soc_span


@dataclass(frozen=True)
class Segments:
    """One direction's LP segments, in order of use: widths [W] and marginal efficiencies [-]
    (charge: SOC energy in per AC energy; discharge: AC energy out per SOC energy), both falling."""

    width_w: FloatArray
    efficiency: FloatArray

    @property
    def power_max_w(self) -> float:
        return float(self.width_w.sum())


@dataclass(frozen=True)
class EfficiencyCurve:
    """Efficiency points per direction; see the module docstring for their meaning.

    charge_w, discharge_w : AC powers [W], increasing, > 0.
    charge_efficiency, discharge_efficiency : efficiency at each power [-], in (0, 1]; a value <= 0 (the
        pumps draw more than a low power gives) is allowed for charge and is left out by the hull.
    source : where the points come from.
    """

    charge_w: tuple[float, ...]
    charge_efficiency: tuple[float, ...]
    discharge_w: tuple[float, ...]
    discharge_efficiency: tuple[float, ...]
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("charge", "discharge"):
            w, eta = getattr(self, f"{name}_w"), getattr(self, f"{name}_efficiency")
            if len(w) == 0 or len(w) != len(eta):
                raise PlanError(
                    f"efficiency curve: {name}_w and {name}_efficiency need equal, non-zero lengths"
                )
            values = [*w, *eta]
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                raise PlanError(f"efficiency curve: the {name} points must be finite numbers")
            if not (w[0] > 0 and all(b > a for a, b in itertools.pairwise(w))):
                raise PlanError(f"efficiency curve: {name}_w must be > 0 and increasing")
            if any(e > 1.0 for e in eta) or (name == "discharge" and any(e <= 0.0 for e in eta)):
                raise PlanError(f"efficiency curve: {name} efficiencies must be <= 1 (discharge: > 0)")
            if max(eta) <= 0.0:
                raise PlanError(f"efficiency curve: no {name} power has a positive efficiency")

    def charge_segments(self, power_max_w: float) -> Segments:
        """The charge segments up to `power_max_w` [W] (the inverter's limit)."""
        p = np.array(self.charge_w)
        gain = p * np.array(self.charge_efficiency)  # SOC energy per hour [W], concave hull from above
        return _hull(p, gain, power_max_w, upper=True)

    def discharge_segments(self, power_max_w: float) -> Segments:
        """The discharge segments up to `power_max_w` [W]."""
        p = np.array(self.discharge_w)
        spent = p / np.array(self.discharge_efficiency)  # SOC energy per hour [W], convex hull from below
        return _hull(p, spent, power_max_w, upper=False)

    def best_round_trip(self) -> float:
        """The best AC -> AC round trip the curve allows [-]: both first segments' efficiencies."""
        big = max(self.charge_w[-1], self.discharge_w[-1])
        return float(self.charge_segments(big).efficiency[0] * self.discharge_segments(big).efficiency[0])

    def scaled(self, factor: float) -> EfficiencyCurve:
        """The same curve with every efficiency times `factor` (a what-if; tests)."""
        return EfficiencyCurve(
            self.charge_w,
            tuple(e * factor for e in self.charge_efficiency),
            self.discharge_w,
            tuple(e * factor for e in self.discharge_efficiency),
            f"{self.source} x {factor:g}",
        )


def _hull(p: FloatArray, y: FloatArray, power_max_w: float, *, upper: bool) -> Segments:
    """Segments of the upper concave (or lower convex) hull of (0, 0) and the points (p, y), cut at
    `power_max_w` (the last slope continues past the last point); slopes: charge efficiency or, for
    discharge, 1 / efficiency."""
    if not (math.isfinite(power_max_w) and power_max_w > 0):
        raise PlanError(f"efficiency curve: the power limit must be > 0 W, got {power_max_w!r}")
    xs, ys = [0.0], [0.0]
    for x, v in zip(p.tolist(), y.tolist(), strict=True):
        while len(xs) >= 2:
            cross = (xs[-1] - xs[-2]) * (v - ys[-2]) - (ys[-1] - ys[-2]) * (x - xs[-2])
            if (cross >= 0.0) if upper else (cross <= 0.0):
                xs.pop()  # the last vertex lies under (upper) or over (lower) the chord: not on the hull
                ys.pop()
            else:
                break
        xs.append(x)
        ys.append(v)
    vx, vy = np.array(xs), np.array(ys)
    slope = np.diff(vy) / np.diff(vx)
    width = np.diff(vx)
    if upper:  # charge: a segment that gains no SOC is never worth it
        keep = slope > 0.0
        slope, width = slope[keep], width[keep]
    cum = np.cumsum(width)
    if cum[-1] < power_max_w:  # the inverter allows more than the points cover: extend the last slope
        width[-1] += power_max_w - cum[-1]
    else:
        n = int(np.searchsorted(cum, power_max_w)) + 1
        width, slope = width[:n].copy(), slope[:n]
        width[-1] -= cum[n - 1] - power_max_w
        keep = width > 1e-9
        width, slope = width[keep], slope[keep]
    efficiency = slope if upper else 1.0 / slope
    return Segments(width_w=width, efficiency=np.asarray(efficiency, dtype=np.float64))


REFERENCE_SITE_CURVE = EfficiencyCurve(
    charge_w=(250.0, 500.0, 750.0, 1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0, 4500.0, 5000.0),
    charge_efficiency=(
        0.3557,
        0.5521,
        0.6151,
        0.6446,
        0.6706,
        0.6802,
        0.6833,
        0.6833,
        0.6817,
        0.6791,
        0.6759,
        0.6723,
    ),
    discharge_w=(250.0, 500.0, 750.0, 1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0, 4000.0, 4500.0, 5000.0),
    discharge_efficiency=(
        0.697,
        0.8073,
        0.8482,
        0.867,
        0.8791,
        0.8771,
        0.8688,
        0.8567,
        0.8421,
        0.8252,
        0.8064,
        0.7856,
    ),
    source="simulator.vrfb at SOC 0.45, the embedded defaults (python -m simulator.planner_curve)",
)
"""The reference site's curve (VrfbParams() defaults; best AC round trip 0.60, standby apart)."""
