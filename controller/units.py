"""Several battery inverters as one battery: the split of the core's one command across the units, and
the SOC and available power of the whole. Pure functions of the units' readings; no I/O, no clock.

The decision core decides one total command per cycle; `split_by_available` (the default) and
`split_per_phase` (`devices.split: per-phase`) turn it into one command per unit, each within what its
unit can take now; `combined_soc` and `combined_available` give the core the battery's SOC and available
power as the hardware defines them (docs/devices.md, "Several devices per role"). A unit that is out (a
fault) takes part with zero available power: the others carry its share, within their limits.

Signs as everywhere: + = discharge [W]; available powers are magnitudes (>= 0) [W].
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "BMS_LIMITED_MARGIN_W",
    "UnitCapacity",
    "combined_available",
    "combined_soc",
    "split_by_available",
    "split_per_phase",
    "unit_available",
]

BMS_LIMITED_MARGIN_W = 1.0  # a unit reporting this much below its own limit is limited by the battery
SocSource = Literal["shared", "per-unit"]


@dataclass(frozen=True, slots=True)
class UnitCapacity:
    """What one unit can take this cycle: available charge and discharge power [W, >= 0] (0 and 0 for a
    unit that is out), and the phase it feeds (None: all, or not known)."""

    charge_w: float
    discharge_w: float
    phase: str | None = None

    def side(self, total_w: float) -> float:
        """The available power on the side of a command [W]: discharge for + , charge for -."""
        return self.discharge_w if total_w > 0.0 else self.charge_w


def unit_available(reported_w: float | None, limit_w: float) -> float:
    """What a unit can take or give now [W]: what it reports, within its configured limit.

    Parameters
    ----------
    reported_w : the unit's available power register [W]; None when it reports none (then its limit).
    limit_w : the unit's configured limit on that side [W].
    """
    if reported_w is None or not math.isfinite(reported_w):
        return limit_w
    return min(max(reported_w, 0.0), limit_w)


def combined_available(available_w: Sequence[float], limits_w: Sequence[float], source: SocSource) -> float:
    """The battery's available power on one side [W]: the sum over the healthy units given.

    On a shared battery (one BMS seen by every unit) each unit reports the battery's limit within its own
    rating, so the plain sum counts the battery's limit once per unit when the battery is what limits:
    when every unit reports less than its own limit (by more than `BMS_LIMITED_MARGIN_W`), the total is
    at most the largest report. On separate batteries (`per-unit`) the sum is the total.

    Parameters
    ----------
    available_w : `unit_available` of each healthy unit [W].
    limits_w : the configured limit of each of them on the same side [W].
    source : ``shared`` or ``per-unit`` (`devices.soc_source`).
    """
    total = math.fsum(available_w)
    if source == "shared" and available_w:
        limited = all(a < lim - BMS_LIMITED_MARGIN_W for a, lim in zip(available_w, limits_w, strict=True))
        if limited:
            total = min(total, float(max(available_w)))
    return total


def combined_soc(socs: Sequence[float | None], shares: Sequence[float], source: SocSource) -> float | None:
    """The battery's SOC [0..1] from the units' SOCs; None when no unit gives one.

    shared: one BMS seen by every unit, so the units' SOCs are readings of one value: their median, which
    one unit with a wrong reading cannot move far. per-unit: each unit on its own battery, so the mean
    weighted by each battery's capacity share, over the units that give a SOC.

    Parameters
    ----------
    socs : each healthy unit's SOC [0..1], None where it gives none.
    shares : each unit's capacity share [0..1] (per-unit only).
    source : ``shared`` or ``per-unit``.
    """
    pairs = [(s, w) for s, w in zip(socs, shares, strict=True) if s is not None]
    if not pairs:
        return None
    if source == "shared":
        return float(statistics.median(s for s, _ in pairs))
    weight = math.fsum(w for _, w in pairs)
    return math.fsum(s * w for s, w in pairs) / weight if weight > 0 else None


def split_by_available(total_w: float, units: Sequence[UnitCapacity]) -> list[float]:
    """The command of each unit [W]: the total shared in proportion to each unit's available power on
    the side of the command, so each unit within what it can take; a total beyond the sum leaves every
    unit at its available power (the shortfall is the caller's to report).

    Parameters
    ----------
    total_w : the battery's command [W], + = discharge.
    units : each unit's capacity; a unit that is out has 0 and 0.
    """
    if total_w == 0.0 or not math.isfinite(total_w):
        return [0.0] * len(units)
    sign = 1.0 if total_w > 0.0 else -1.0
    sides = [max(u.side(total_w), 0.0) for u in units]
    room = math.fsum(sides)
    if room <= 0.0:
        return [0.0] * len(units)
    fraction = min(abs(total_w) / room, 1.0)
    return [sign * a * fraction + 0.0 for a in sides]


def split_per_phase(
    total_w: float, units: Sequence[UnitCapacity], phase_net_w: Mapping[str, float] | None
) -> list[float]:
    """The command of each unit [W] with the total shared between the phases so that their grid
    exchanges come out as equal as the units allow, then within each phase by available power.

    Phase p would import ``phase_net_w[p]`` without the battery (its grid reading plus the battery power
    on it); the phase commands are ``clamp(phase_net_w[p] - k, lo_p, hi_p)`` with the one ``k`` (the
    residual import of each phase) that makes them add up to the total; ``lo_p, hi_p`` is ``0`` and the
    phase's available power on the side of the total. No phase charges while another discharges: power
    moved between phases through the battery would lose a quarter of itself on the way. Without a
    reading for a phase that has units, or with a unit without a phase, the split is `split_by_available`.

    Parameters
    ----------
    total_w : the battery's command [W], + = discharge.
    units : each unit's capacity and phase.
    phase_net_w : per phase, grid import + battery discharge on it [W]; None when not known.
    """
    phases = sorted({u.phase for u in units if u.phase is not None})
    if (
        total_w == 0.0
        or not math.isfinite(total_w)
        or phase_net_w is None
        or any(u.phase is None for u in units)
        or any(p not in phase_net_w or not math.isfinite(phase_net_w[p]) for p in phases)
    ):
        return split_by_available(total_w, units)
    room = {p: math.fsum(max(u.side(total_w), 0.0) for u in units if u.phase == p) for p in phases}
    sign = 1.0 if total_w > 0.0 else -1.0
    bounds = {p: (min(0.0, sign * room[p]), max(0.0, sign * room[p])) for p in phases}
    net = {p: float(phase_net_w[p]) for p in phases}
    per_phase = _water_fill(total_w, net, bounds)
    out = [0.0] * len(units)
    for p in phases:
        members = [i for i, u in enumerate(units) if u.phase == p]
        shares = split_by_available(per_phase[p], [units[i] for i in members])
        for i, cmd in zip(members, shares, strict=True):
            out[i] = cmd
    return out


def _water_fill(
    total_w: float, preferred: Mapping[str, float], bounds: Mapping[str, tuple[float, float]]
) -> dict[str, float]:
    """``x_p = clamp(preferred_p - k, lo_p, hi_p)`` with the ``k`` that makes ``sum(x) == total_w``
    (the bounds' sum when the total is beyond it). Exact: the sum is piecewise linear in ``k``."""
    names = list(preferred)

    def at(k: float) -> dict[str, float]:
        return {p: min(max(preferred[p] - k, bounds[p][0]), bounds[p][1]) for p in names}

    lo_sum = math.fsum(bounds[p][0] for p in names)
    hi_sum = math.fsum(bounds[p][1] for p in names)
    if total_w >= hi_sum:
        return {p: bounds[p][1] for p in names}
    if total_w <= lo_sum:
        return {p: bounds[p][0] for p in names}
    knots = sorted({preferred[p] - b for p in names for b in bounds[p]})
    sums = [math.fsum(at(k).values()) for k in knots]  # non-increasing in k
    for j in range(len(knots) - 1):
        if sums[j] >= total_w >= sums[j + 1]:
            k0, k1, s0, s1 = knots[j], knots[j + 1], sums[j], sums[j + 1]
            k = k0 if s0 == s1 else k0 + (s0 - total_w) * (k1 - k0) / (s0 - s1)
            return at(k)
    return at(knots[0] if total_w >= sums[0] else knots[-1])  # not reached: lo_sum < total < hi_sum
