"""The typed Python face of the decision core: modes, reasons, setpoints, state and a pure `decide`."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from config.curtailment import PvInverter
from config.schema import Battery, Config, Setpoints, Site, Strategy
from controller import core
from controller.jit import COMPILED
from controller.timeutil import seconds_of_day


class Mode(enum.IntEnum):
    SCM = core.MODE_SCM
    RAMP = core.MODE_RAMP
    NIGHT_CHARGE = core.MODE_NIGHT_CHARGE
    FALLBACK = core.MODE_FALLBACK
    PLAN_CHARGE = core.MODE_PLAN_CHARGE

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


class Reason(enum.IntEnum):
    NONE = core.REASON_NONE
    SOC_LOW = core.REASON_SOC_LOW
    SOC_HIGH = core.REASON_SOC_HIGH
    POWER_LIMIT = core.REASON_POWER_LIMIT
    RAMP_INFEASIBLE = core.REASON_RAMP_INFEASIBLE
    MISSING_PV = core.REASON_MISSING_PV
    MISSING_LOAD = core.REASON_MISSING_LOAD
    MISSING_SOC = core.REASON_MISSING_SOC
    IMPORT_CAP = core.REASON_IMPORT_CAP
    EXPORT_CAP = core.REASON_EXPORT_CAP
    SOC_TAPER = core.REASON_SOC_TAPER
    PLAN_HOLD = core.REASON_PLAN_HOLD

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


class NightPhase(enum.IntEnum):
    WAITING = core.NIGHT_WAITING
    ARMED = core.NIGHT_ARMED
    CHARGING = core.NIGHT_CHARGING
    DONE = core.NIGHT_DONE


@dataclass(frozen=True, slots=True)
class Measurements:
    """One cycle's inputs; None marks a value that is missing or untrusted."""

    pv_w: float | None
    load_w: float | None
    soc: float | None
    p_charge_avail_w: float | None = None
    p_discharge_avail_w: float | None = None
    battery_w: float | None = None  # metered AC power, + = discharge


STRATEGY_CODES: dict[Strategy, int] = {
    Strategy.SCM: core.STRATEGY_SCM,
    Strategy.SCM_RR: core.STRATEGY_SCM_RR,
    Strategy.SCM_RR_WF: core.STRATEGY_SCM_RR_WF,
    Strategy.SCM_RR_PLAN: core.STRATEGY_SCM_RR_PLAN,
}
METHOD_CODES: dict[str, int] = {"limiter": core.METHOD_LIMITER, "paper": core.METHOD_PAPER}


def _plain_type(dtype: np.dtype[Any], name: str) -> type:
    """A class with one slot per field of a record dtype: plain-Python attribute access, about a hundred
    times faster than a NumPy record's when the core runs uncompiled."""

    def copy(self: Any) -> Any:
        other = object.__new__(type(self))
        for field in names:
            setattr(other, field, getattr(self, field))
        return other

    names = tuple(dtype.names or ())
    return type(name, (), {"__slots__": names, "copy": copy, "__doc__": f"a plain {name} record"})


_PLAIN_TYPES = {id(core.SETPOINTS): _plain_type(core.SETPOINTS, "Setpoints"),
                id(core.STATE): _plain_type(core.STATE, "State")}  # fmt: skip


def plain(record: npt.NDArray[Any]) -> list[Any]:
    """A record array as the plain-Python core takes it: a one-element list of an object with the same
    fields, as Python ints and floats."""
    dtype = core.SETPOINTS if record.dtype == core.SETPOINTS else core.STATE
    obj: Any = object.__new__(_PLAIN_TYPES[id(dtype)])
    row = record[0]
    for name in record.dtype.names or ():
        setattr(obj, name, row[name].item())
    return [obj]


def for_core(record: core.Record) -> Any:
    """A setpoint or state record in the form `core.step` takes in this process: the record array when
    the core is compiled, `plain` otherwise."""
    return record if COMPILED else plain(record)


@dataclass(frozen=True, slots=True)
class CoreState:
    """The core's state between cycles: the scalar record and the ring buffer (the paper method's moving
    average, or the limiter's history of the metered exchange), in the form `core.step` takes in this
    process (`for_core`)."""

    record: Any  # core.Record when compiled, a one-element list of a plain record otherwise
    ring: Any  # core.FloatArray when compiled, a list of floats otherwise

    @classmethod
    def fresh(cls, ring_samples: int) -> CoreState:
        """A fresh state with a ring of `ring_samples` slots (`config.schema.Setpoints.ring_samples`)."""
        ring = core.new_ring(ring_samples)
        return cls(for_core(core.new_state()), ring if COMPILED else ring.tolist())

    def copy(self) -> CoreState:
        return CoreState([self.record[0].copy()] if isinstance(self.record, list) else self.record.copy(),
                         self.ring.copy())  # fmt: skip

    def with_ring(self, ring_samples: int) -> CoreState:
        """This state with a fresh ring of `ring_samples` (a changed window or method): the filter and the
        limiter's history restart, the night-charge state and the limiter's reference carry on."""
        state = self.copy()
        row = state.record[0]
        row.ma_sum, row.ma_count, row.ma_head, row.ma_adds, row.prev_t = 0.0, 0, 0, 0, math.nan
        row.hist_head, row.hist_count = 0, 0
        ring = core.new_ring(ring_samples)
        return CoreState(state.record, ring if isinstance(self.ring, np.ndarray) else ring.tolist())

    def field(self, name: str) -> Any:
        value = getattr(self.record[0], name)
        return value.item() if isinstance(value, np.generic) else value

    def snapshot(self) -> bytes:
        """The state's exact content, for comparisons."""
        names = core.STATE.names or ()
        return repr(([self.field(n) for n in names], [float(x) for x in self.ring])).encode()


@dataclass(frozen=True, slots=True)
class Decision:
    command_w: float  # battery AC power command, + = discharge
    mode: Mode
    reason: Reason
    ramp_violation: bool
    ramp_controlled: bool
    clipped: bool
    state: CoreState  # the successor state
    pv_limit_w: float | None = None  # the PV power limit [W] (controller.curtail); None = no limit
    curtailed: bool = False  # the limit holds the exchange this cycle (below the PV measured)

    @property
    def night_phase(self) -> NightPhase:
        return NightPhase(int(self.state.field("night_phase")))

    @property
    def moving_average_w(self) -> float | None:
        """The paper method's PV moving average [W]; None under the limiter or before a sample."""
        count = int(self.state.field("ma_count"))
        return float(self.state.field("ma_sum")) / count if count else None

    @property
    def grid_reference_w(self) -> float | None:
        """The limiter's grid-exchange reference [W], + = import; None when it holds none."""
        ref = float(self.state.field("grid_ref_w"))
        return ref if math.isfinite(ref) else None


def setpoint_record(
    setpoints: Setpoints, battery: Battery, site: Site, pv_inverter: PvInverter | None = None
) -> core.Record:
    """Flatten the validated configuration into the core's setpoint record; with `pv_inverter`
    (`devices.pv_inverter`) the core may curtail the PV."""
    sp = core.new_setpoints()
    r = sp[0]
    nc = setpoints.night_charge
    rc = setpoints.ramp_control
    decision_s = seconds_of_day(nc.decision_time)
    r["strategy"] = STRATEGY_CODES[setpoints.strategy]
    r["ramp_method"] = METHOD_CODES[rc.method]
    r["nameplate_w"] = site.pv.nameplate_w
    r["period_s"] = setpoints.control_period_s
    r["ramp_limit_pct_per_min"] = setpoints.ramp_limit_pct_per_min
    r["limiter_rate_fraction"] = rc.limiter_rate_fraction
    r["ma_samples"] = setpoints.moving_average_samples
    r["soc_min"] = battery.soc_min
    r["soc_max"] = battery.soc_max
    r["soc_reserve"] = rc.soc_reserve
    r["charge_max_w"] = battery.charge_power_max_w
    r["discharge_max_w"] = battery.discharge_power_max_w
    r["night_power_w"] = math.nan if nc.power_w == "auto" else nc.power_w
    r["night_ac_wh_per_soc"] = battery.charge_ac_wh_per_soc
    r["night_decision_s"] = decision_s
    r["night_start_s"] = (seconds_of_day(nc.start_time) - decision_s) % 86400
    r["night_end_s"] = (seconds_of_day(nc.end_time) - decision_s) % 86400
    r["night_target_soc"] = nc.target_soc
    r["low_soc_trigger"] = math.nan if nc.low_soc_trigger is None else nc.low_soc_trigger
    r["fallback_w"] = setpoints.fallback_power_w
    r["window_s"] = rc.window_s
    r["scope"] = core.SCOPE_GRID if rc.scope == "grid" else core.SCOPE_OUTPUT
    r["pv_feedforward"] = rc.pv_feedforward
    grid = setpoints.grid
    r["import_cap_w"] = math.nan if grid.import_limit_w is None else grid.import_limit_w
    r["export_cap_w"] = math.nan if grid.export_limit_w is None else grid.export_limit_w
    r["cap_margin_w"] = grid.margin_w
    # The taper's energy, on the low side both ways: a discharge gets the DC energy of the SOC span less
    # the round trip's and the inverter's losses; a charge fills it with no less than the DC energy.
    dc_wh_per_soc = battery.capacity_wh / battery.capacity_soc_span
    r["taper_dis_wh_per_soc"] = dc_wh_per_soc * battery.dc_round_trip_efficiency * battery.ac_dc_efficiency
    r["taper_ch_wh_per_soc"] = dc_wh_per_soc
    if pv_inverter is not None:
        r["curtail"] = 1
        r["pv_rated_w"] = pv_inverter.rated_w(site.pv.nameplate_w)
        r["pv_held_tol_w"] = pv_inverter.tolerance(site.pv.nameplate_w)
    return sp


def config_setpoint_record(config: Config) -> core.Record:
    return setpoint_record(config.setpoints, config.battery, config.site, config.devices.pv_inverter)


def core_setpoints(config: Config) -> Any:
    """The configuration's setpoints in the form `core.step` takes in this process (`for_core`)."""
    return for_core(config_setpoint_record(config))


def _nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def decide(
    measurements: Measurements,
    state: CoreState,
    sp: Any,
    t_local_s: float,
    forecast_cloudy: bool | None,
) -> Decision:
    """Pure: the decision for one cycle and the successor state; `state` is left untouched.

    `sp` is a setpoint record (`setpoint_record`), best already in this process's form (`for_core`).
    """
    if not COMPILED and isinstance(sp, np.ndarray):
        sp = plain(sp)
    successor = state.copy()
    m = measurements
    cmd, mode, reason, flags, limit = core.step(
        _nan(m.pv_w),
        _nan(m.load_w),
        _nan(m.soc),
        _nan(m.p_charge_avail_w),
        _nan(m.p_discharge_avail_w),
        _nan(m.battery_w),
        -1 if forecast_cloudy is None else int(forecast_cloudy),
        float(t_local_s),
        sp,
        successor.record,
        successor.ring,
    )
    return Decision(
        command_w=float(cmd),
        mode=Mode(mode),
        reason=Reason(reason),
        ramp_violation=bool(flags & core.FLAG_RAMP_VIOLATION),
        ramp_controlled=bool(flags & core.FLAG_RAMP_CONTROLLED),
        clipped=bool(flags & core.FLAG_CLIPPED),
        state=successor,
        pv_limit_w=float(limit) if math.isfinite(limit) else None,
        curtailed=bool(flags & core.FLAG_PV_CURTAILED),
    )
