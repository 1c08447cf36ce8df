"""Building the simulation's profiles from files (or the demo week) and the site: what `vrfb-ems
simulate` and `ramps` call.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from controller import timeutil
from simulator.profiles.base import (
    ANNUAL_LOAD_KWH_MAX,
    GHI_W_M2_RANGE,
    LOAD_W_RANGE,
    MAX_GAP_S,
    MAX_NAN_RUN_S,
    PV_W_MAX_FACTOR,
    PV_W_MIN_FACTOR,
    TEMP_AIR_C_RANGE,
    ProfileError,
    Profiles,
    iso,
    span_text,
)
from simulator.profiles.csv_reader import ColumnSpec, CsvLayout, open_csv
from simulator.profiles.demo import DEMO_DAYS, DEMO_PERIOD_S, DEMO_START_UTC, demo_pv, demo_source
from simulator.profiles.load import DEFAULT_ANNUAL_LOAD_KWH, standard_load, standard_load_source
from simulator.profiles.pv import pv_from_irradiance
from simulator.profiles.resample import resample, resample_word

if TYPE_CHECKING:
    from config.schema import Site

FloatArray = NDArray[np.float64]
PathLike = str | Path

PvKind = Literal["power", "irradiance"]
"""What a PV file holds: power [W] or global horizontal irradiance [W/m2]."""


_PV_POWER_NAMES = ("pv_w", "pv", "pv_power_w", "power_w", "p_ac_w", "pac_w", "ac_power", "power", "p_w")
_GHI_NAMES = ("ghi", "ghi_w_m2", "global", "global_horizontal")
_TEMP_NAMES = ("temp_air", "air_temperature", "temperature", "t_air", "tamb", "temp_air_c")
_LOAD_NAMES = ("load_w", "load", "load_power_w", "consumption_w", "power_w", "p_w")


def _grid_bounds(
    table_t: FloatArray, step_s: float, period_s: float, start: float | None, end: float | None
) -> tuple[float, float]:
    lo = math.ceil(table_t[0] / period_s - 1e-9) * period_s if start is None else start
    hi = math.floor((table_t[-1] + step_s) / period_s + 1e-9) * period_s if end is None else end
    return lo, hi


def _covered(name: str, t: FloatArray, step_s: float, lo: float, hi: float, period_s: float) -> None:
    last_step = lo + (math.floor((hi - lo) / period_s + 1e-9) - 1) * period_s
    if hi <= lo:  # one bound given, the other the file's: a start after the file's end, or the reverse
        raise ProfileError(
            f"{name}: the simulated span {iso(lo)} .. {iso(hi)} ends before it starts (the file covers "
            f"{iso(t[0])} .. {iso(t[-1] + step_s)})"
        )
    if lo < t[0] - step_s - 1e-6 or last_step > t[-1] + step_s + 1e-6 or hi <= lo:
        raise ProfileError(
            f"{name}: the file covers {iso(t[0])} .. {iso(t[-1] + step_s)}, not the simulated "
            f"{iso(lo)} .. {iso(hi)}"
        )


@dataclass(frozen=True)
class PvPlan:
    """What a PV file gives: its columns to read (in the order they are checked) and how they make PV."""

    kind: PvKind
    column: str  # the PV power or GHI column
    specs: tuple[ColumnSpec, ...]
    array: Site  # the array simulated (its nameplate set by --pv-nameplate-w)
    scale: float  # power files: the factor to the simulated nameplate
    dni: str | None = None
    dhi: str | None = None
    temp: str | None = None
    note: str = ""  # ", scaled ... Wp"

    def irradiance(
        self, values: Mapping[str, FloatArray]
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None, FloatArray | None]:
        """(ghi, dni, dhi, temp_air) from the columns read (None where the file has none)."""
        both = self.dni is not None and self.dhi is not None
        return (
            values[self.column],
            values[self.dni] if both and self.dni else None,
            values[self.dhi] if both and self.dhi else None,
            values[self.temp] if self.temp else None,
        )  # fmt: skip

    def convert(
        self, t_utc: FloatArray, values: Mapping[str, FloatArray], solar_grid: bool | None = None
    ) -> FloatArray:
        """PV AC power [W] at the instants, from the columns read."""
        if self.kind == "power":
            pv = values[self.column]
            return pv * self.scale if self.scale != 1.0 else pv
        ghi, dni, dhi, temp = self.irradiance(values)
        return pv_from_irradiance(
            t_utc, ghi, self.array, dni=dni, dhi=dhi, temp_air=temp, solar_grid=solar_grid
        )

    def source(self, file_name: str, step_s: float) -> str:
        """The PV's description for reports (before the resampling's word)."""
        if self.kind == "power":
            return f"{file_name} column {self.column!r} (AC power [W], step {step_s:g} s){self.note}"
        used = [repr(self.column)]
        if self.dni is not None and self.dhi is not None:
            used += [repr(self.dni), repr(self.dhi)]
        if self.temp is not None:
            used.append(repr(self.temp))
        decomposition = "" if self.dni is not None and self.dhi is not None else ", Erbs"
        return (
            f"{file_name} irradiance {'+'.join(used)} (step {step_s:g} s) -> pvlib "
            f"(Hay-Davies{decomposition}, SAPM/Prilliman, PVWatts) for {self.array.pv.nameplate_w:.0f} Wp"
        )


def pv_plan(
    layout: CsvLayout, site: Site, pv_kind: PvKind, pv_column: str | None, pv_nameplate_w: float | None
) -> PvPlan:
    """The columns of a PV file to read, and how they make the simulated PV (see `build_profiles`)."""
    if pv_kind == "power":
        column = layout.pick(pv_column, _PV_POWER_NAMES, "PV power")
        p_n = site.pv.nameplate_w
        bound = f"{PV_W_MIN_FACTOR:g} .. {PV_W_MAX_FACTOR:g} x site.pv.nameplate_w"
        spec = ColumnSpec(
            column, MAX_NAN_RUN_S, True, (PV_W_MIN_FACTOR * p_n, PV_W_MAX_FACTOR * p_n, "PV power [W]", bound)
        )
        scale, note = 1.0, ""
        if pv_nameplate_w is not None and not math.isclose(pv_nameplate_w, site.pv.nameplate_w):
            scale = pv_nameplate_w / site.pv.nameplate_w
            note = f", scaled {site.pv.nameplate_w:.0f} -> {pv_nameplate_w:.0f} Wp"
        return PvPlan("power", column, (spec,), site, scale, note=note)
    column = layout.pick(pv_column, _GHI_NAMES, "GHI")
    on_earth = (*GHI_W_M2_RANGE, "irradiance [W/m2]", "on Earth")
    specs = [ColumnSpec(column, MAX_NAN_RUN_S, True, on_earth)]
    array = site
    if pv_nameplate_w is not None:
        array = site.model_copy(update={"pv": site.pv.model_copy(update={"nameplate_w": pv_nameplate_w})})
    b_col, d_col = layout.find("dni"), layout.find("dhi")
    if b_col is None or d_col is None:
        b_col = d_col = None
    else:
        specs += [
            ColumnSpec(b_col, MAX_NAN_RUN_S, False, on_earth),
            ColumnSpec(d_col, MAX_NAN_RUN_S, False, on_earth),
        ]
    temp_col = next((c for c in map(layout.find, _TEMP_NAMES) if c is not None), None)
    if temp_col is not None:
        air = (*TEMP_AIR_C_RANGE, "air temperature [C]", "on Earth")
        specs.append(ColumnSpec(temp_col, MAX_NAN_RUN_S, False, air))
    return PvPlan("irradiance", column, tuple(specs), array, 1.0, b_col, d_col, temp_col)


def load_spec(layout: CsvLayout, load_column: str | None) -> ColumnSpec:
    """The load column of a load file."""
    column = layout.pick(load_column, _LOAD_NAMES, "load power")
    return ColumnSpec(column, MAX_NAN_RUN_S, True, (*LOAD_W_RANGE, "load [W]", "a building's load"))


def load_source_of(file_name: str, column: str, step_s: float, period_s: float) -> str:
    return f"{file_name} column {column!r} (load [W], step {step_s:g} s), " + resample_word(step_s, period_s)


def check_arguments(
    site: Site,
    period_s: float,
    pv_kind: str,
    pv_nameplate_w: float | None,
    load_path: PathLike | None,
    annual_load_kwh: float | None,
    start: dt.datetime | None,
    end: dt.datetime | None,
) -> tuple[float | None, float | None]:
    """Refuse inconsistent arguments of `build_profiles`; the requested span as UTC seconds (or None)."""
    if not period_s > 0:
        raise ProfileError(f"the control period must be positive, got {period_s}")
    if pv_kind not in ("power", "irradiance"):
        raise ProfileError(f"pv_kind must be 'power' or 'irradiance', got {pv_kind!r}")
    if pv_nameplate_w is not None and not 0 < pv_nameplate_w < math.inf:
        raise ProfileError(f"the PV nameplate must be positive and finite, got {pv_nameplate_w} W")
    if load_path is not None and annual_load_kwh is not None:
        raise ProfileError("give either a load file or an annual consumption, not both")
    zone = site.tz
    lo_req = None if start is None else timeutil.aware(start, zone).timestamp()
    hi_req = None if end is None else timeutil.aware(end, zone).timestamp()
    if lo_req is not None and hi_req is not None and hi_req <= lo_req:
        raise ProfileError(f"the simulated span is empty: {span_text(start, end)}")
    return lo_req, hi_req


def annual_load(annual_load_kwh: float | None) -> float:
    """The standard load's annual consumption [kWh], checked."""
    annual = DEFAULT_ANNUAL_LOAD_KWH if annual_load_kwh is None else annual_load_kwh
    if not 0 < annual <= ANNUAL_LOAD_KWH_MAX:
        raise ProfileError(
            f"the annual load must be positive and at most {ANNUAL_LOAD_KWH_MAX:g} kWh "
            f"(a building's 10 MW all year), got {annual:g} kWh"
        )
    return annual


def build_profiles(
    site: Site,
    period_s: float,
    *,
    pv_path: PathLike | None = None,
    pv_column: str | None = None,
    pv_kind: PvKind = "power",
    pv_nameplate_w: float | None = None,
    load_path: PathLike | None = None,
    load_column: str | None = None,
    annual_load_kwh: float | None = None,
    start: dt.datetime | None = None,
    end: dt.datetime | None = None,
) -> Profiles:
    """The PV and load profiles of a simulation, on the grid of the control period.

    Parameters
    ----------
    site : config.schema.Site
        The site; its time zone reads naive `start`/`end` and shapes the standard load.
    period_s : float
        Control period [s].
    pv_path : str or pathlib.Path, optional
        PV CSV file; None takes the embedded demo week (`demo_week`). Timestamps without a UTC offset
        are read as UTC. Gaps longer than `MAX_GAP_S` and holes of missing values longer than
        `MAX_NAN_RUN_S` are errors (shorter holes are interpolated).
    pv_column : str, optional
        Column of PV power [W] (`pv_kind="power"`) or of GHI [W/m2] (`"irradiance"`). Default: the only
        value column, else a column with a usual name (pv_w, power, ... / ghi).
    pv_kind : {"power", "irradiance"}, default "power"
        What the PV file holds. Irradiance files may also hold dni and dhi (both, else Erbs decomposes
        GHI) and an air temperature column (temp_air, ...), used when present.
    pv_nameplate_w : float, optional
        Nameplate of the simulated array [W]. A power profile (measured on the site's
        `site.pv.nameplate_w`, and the demo week on 6740 W) is scaled to it; for irradiance it is the
        array size. The caller should use the same nameplate for the ramp limit.
    load_path : str or pathlib.Path, optional
        Load CSV file [W], resampled onto the same grid; it must cover the simulated span.
    load_column : str, optional
        Column of load power; default as for `pv_column` (load_w, load, ...).
    annual_load_kwh : float, optional
        Annual consumption of the standard load used without `load_path` [kWh/year]; default
        `DEFAULT_ANNUAL_LOAD_KWH`.
    start, end : datetime.datetime, optional
        Simulated span [start, end); naive values are local times of the site. Default: what the PV
        covers.

    Returns
    -------
    Profiles
        On the grid of `period_s`, with descriptions of both sources.

    Raises
    ------
    ProfileError
        For unusable files, a span the files do not cover, or inconsistent arguments.
    """
    lo_req, hi_req = check_arguments(
        site, period_s, pv_kind, pv_nameplate_w, load_path, annual_load_kwh, start, end
    )
    if pv_path is None:
        nameplate = pv_nameplate_w or site.pv.nameplate_w
        t_pv, pv = demo_pv(nameplate)
        step, pv_source = DEMO_PERIOD_S, demo_source(nameplate)
        week_end = DEMO_START_UTC + DEMO_DAYS * 86400.0
        lo = DEMO_START_UTC if lo_req is None else lo_req
        hi = week_end if hi_req is None else hi_req
        _covered("the demo week", t_pv, step, lo, hi, period_s)
    else:
        table = open_csv(pv_path, tz=None, max_gap_s=MAX_GAP_S)
        t_pv, step = table.t_utc, table.step_s
        plan = pv_plan(table.layout, site, pv_kind, pv_column, pv_nameplate_w)
        read: dict[str, FloatArray] = {}
        for spec in plan.specs:
            read[spec.column] = table.values(
                spec.column, max_nan_run_s=spec.max_nan_run_s, required=spec.required
            )
            if spec.bounds is not None:
                table.check_range(spec.column, read[spec.column], *spec.bounds)
        pv = plan.convert(t_pv, read)
        pv_source = plan.source(Path(pv_path).name, step)
        lo, hi = _grid_bounds(t_pv, step, period_s, lo_req, hi_req)
        _covered(str(pv_path), t_pv, step, lo, hi, period_s)

    # Only the needed part of the input is resampled (with a margin of one input step on each side).
    sel = (t_pv >= lo - 2 * step) & (t_pv < hi + 2 * step)
    grid, pv_grid = resample(t_pv[sel], pv[sel], period_s, lo, hi)
    pv_source += ", " + resample_word(step, period_s)

    if load_path is None:
        annual = annual_load(annual_load_kwh)
        load = standard_load(grid, annual, site.timezone)
        load_source = standard_load_source(annual, site.timezone)
    else:
        ltable = open_csv(load_path, tz=None, max_gap_s=MAX_GAP_S)
        spec = load_spec(ltable.layout, load_column)
        lvals = ltable.values(spec.column, max_nan_run_s=spec.max_nan_run_s)
        assert spec.bounds is not None
        ltable.check_range(spec.column, lvals, *spec.bounds)
        _covered(str(load_path), ltable.t_utc, ltable.step_s, lo, hi, period_s)
        _, load = resample(ltable.t_utc, lvals, period_s, lo, hi)
        load_source = load_source_of(Path(load_path).name, spec.column, ltable.step_s, period_s)
    return Profiles(
        t_utc=grid,
        period_s=float(period_s),
        pv_w=pv_grid,
        load_w=load,
        pv_source=pv_source,
        load_source=load_source,
        tz=site.timezone,
    )
