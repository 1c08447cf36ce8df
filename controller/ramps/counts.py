"""The violations counted on the series the world sees: `count_ramps` over whole arrays, `RampCounts`, and
the raw-PV violations no battery power could have held (`infeasible_violations`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.ramps.causes import CAUSES, CauseCounter, CauseCounts, Loop
from controller.ramps.definitions import (
    _DESCRIPTIONS,
    DEFAULT_DEFINITION,
    DEFAULT_WINDOW_S,
    PAPER,
    BoolArray,
    FloatArray,
    _check_definition,
    _compared,
    _floats,
    _on_samples,
    _per_comparison,
    count_violations,
    effective_window,
    violations,
)
from controller.ramps.series import SeriesCounter, SeriesRamps


def infeasible_violations(
    pv_w: npt.ArrayLike,
    load_w: npt.ArrayLike,
    grid_w: npt.ArrayLike,
    charge_avail_w: npt.ArrayLike,
    discharge_avail_w: npt.ArrayLike,
    dt_s: float,
    nameplate_w: float,
    limit_pct_per_min: float,
    definition: str = PAPER,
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
        The violation definition of the counts below ("paper", "sliding-window" or "interval-average").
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
        Raw-PV violation samples under the *paper's* definition, whatever `definition` is, at which the
        core commanded the full smoothing (``FLAG_RAMP_CONTROLLED``): the paper's count, what it
        commanded, not what the grid saw; None without the flags.
    limit_pct_per_min, nameplate_w, dt_s : float
        The limit [%/min of the nameplate], ``P_N`` [W] and the control step [s].
    window_s : float or None
        Window [s] of the non-paper definitions; None for "paper".
    series : mapping of str to SeriesRamps, optional
        Every definition's count of each series counted (`controller.ramps.series.SERIES`: "pv", "grid",
        "output").
    causes : CauseCounts, optional
        The grid's sliding-window violations per cause (`controller.ramps.causes`).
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
    series: Mapping[str, SeriesRamps] | None = None
    causes: CauseCounts | None = None

    @property
    def crr(self) -> float | None:
        """Controlled ramps ratio on the outcome, ``controlled / original`` [0..1]; None when it cannot
        be counted (no violation, or no grid series)."""
        return self.controlled / self.original if self.original and self.controlled is not None else None

    @property
    def original_paper(self) -> int | None:
        """Raw-PV violations under the paper's definition (the denominator of `crr_commanded`)."""
        if self.series is not None and "pv" in self.series:
            return self.series["pv"].per_sample
        return self.original if self.definition == "paper" else None

    @property
    def crr_commanded(self) -> float | None:
        """The paper's CRR, ``commanded / original`` under the paper's definition [0..1]: the share of
        violations it commanded away."""
        original = self.original_paper
        return self.commanded / original if original and self.commanded is not None else None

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

        series = None
        if self.series is not None and other.series is not None:
            series = {k: self.series[k] + other.series[k] for k in self.series if k in other.series}
        causes = None if self.causes is None or other.causes is None else self.causes + other.causes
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
            series=series,
            causes=causes,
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
            "series": None if self.series is None else {k: v.as_dict() for k, v in self.series.items()},
            "causes": None if self.causes is None else self.causes.as_dict(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RampCounts:
        """The inverse of `as_dict` (a day's counts read back to add them up)."""
        keys = ("definition", "original", "controlled", "grid_violations", "output_violations", "infeasible",
                "commanded", "limit_pct_per_min", "nameplate_w", "dt_s", "window_s")  # fmt: skip
        series = d.get("series")
        causes = d.get("causes")
        return cls(
            **{k: d[k] for k in keys},
            series=None if series is None else {k: SeriesRamps.from_dict(v) for k, v in series.items()},
            causes=None if causes is None else CauseCounts.from_dict(causes),
        )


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
    battery_cmd_w: npt.ArrayLike | None = None,
    soc: npt.ArrayLike | None = None,
    loop: Loop | None = None,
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
        Window [s] of the windowed definitions (rounded to a whole number of steps, `effective_window`).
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
        The core's ``FLAG_RAMP_CONTROLLED`` per step; gives ``commanded`` (on the paper's definition).
    battery_cmd_w, soc, loop : optional
        The battery command per step [W] (NaN where not known), the SOC per step [0..1] and the limits
        (`controller.ramps.causes.Loop`); with ``grid_w``, ``battery_w`` and the available power, the SOC
        and the limits give ``causes`` (`controller.ramps.causes`; without the command no violation is
        ``delay``).

    Returns
    -------
    RampCounts
    """
    d = _check_definition(definition)
    window_s = effective_window(window_s, dt_s)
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
    states = series(soc, "soc")
    command = series(battery_cmd_w, "battery_cmd_w")

    def every_definition(x: FloatArray) -> tuple[SeriesRamps, BoolArray, BoolArray]:
        counter = SeriesCounter(dt_s, nameplate_w, limit_pct_per_min, window_s)
        masks = counter.add(x)
        return counter.counts(), masks.per_sample, masks.sliding_window

    pv_all, pv_paper, _ = every_definition(pv)
    by_series = {"pv": pv_all}
    controlled = grid_violations = output_violations = infeasible = commanded = None
    causes = None
    if grid is not None:
        grid_hit = violations(grid, dt_s, nameplate_w, limit_pct_per_min, d, window_s)
        grid_violations = int(np.count_nonzero(grid_hit))
        controlled = int(np.count_nonzero(raw & ~grid_hit))
        if load is not None and ch is not None and dis is not None:
            hopeless = infeasible_violations(
                pv, load, grid, ch, dis, dt_s, nameplate_w, limit_pct_per_min, d, window_s, standby_w
            )
            infeasible = int(np.count_nonzero(raw & hopeless))
        by_series["grid"], _, grid_sliding = every_definition(grid)
        if battery is not None and states is not None and loop is not None and ch is not None:
            cc, dd = ch, (np.full(pv.size, np.nan) if dis is None else dis)  # bound for the closure
            causer = CauseCounter(dt_s, nameplate_w, limit_pct_per_min, loop, window_s)
            causer.add(grid, battery, command, states, grid_sliding, lambda at: (cc[at], dd[at]))
            causes = causer.counts()
    if battery is not None:
        by_series["output"] = every_definition(pv + battery)[0]
        output_violations = count_violations(pv + battery, dt_s, nameplate_w, limit_pct_per_min, d, window_s)
    if ramp_controlled is not None:
        flags = np.asarray(ramp_controlled, dtype=np.bool_)
        if flags.shape != pv.shape:
            raise ValueError(f"shape mismatch: pv {pv.shape}, ramp_controlled {flags.shape}")
        commanded = int(np.count_nonzero(pv_paper & flags))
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
        series=by_series,
        causes=causes,
    )


def grid_columns(ramps: Mapping[str, Any] | None) -> dict[str, Any]:
    """The grid's counts over any 60 s of a kpis.json ``"ramps"`` entry as flat columns (a sweep's rows):
    ``ramps_grid_sliding_samples``, ``..._events``, ``ramps_grid_interval_worst`` and per cause
    ``ramps_grid_delay``, ``..._soc_limit``, ``..._power_limit``, ``..._controller`` (None: not counted)."""
    grid = ((ramps or {}).get("series") or {}).get("grid") or {}
    sliding = grid.get("sliding_window") or {}
    causes = ((ramps or {}).get("causes") or {}).get("samples") or {}
    return {
        "ramps_grid_sliding_samples": sliding.get("samples"),
        "ramps_grid_sliding_events": sliding.get("events"),
        "ramps_grid_interval_worst": grid.get("interval_average_worst"),
        **{f"ramps_grid_{c.replace('-', '_')}": causes.get(c) for c in CAUSES},
    }
