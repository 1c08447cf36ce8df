"""The plant's physics: PV and load replayed from profiles, the battery inverters and the VRFB, one site bus.

Per step of plant time:
- PV and load come from the profiles, linearly interpolated, the week looped;
- each inverter unit's setpoint reverts to 0 W when it has not been refreshed within its timeout;
- each unit follows its setpoint, clipped to its own rating and to the SOC-dependent limits of the VRFB
  model (the units together never beyond the battery's), with a first-order lag of its own, integrated in
  sub-steps of at most 0.25 s; the VRFB model turns the units' total AC power into SOC and the AC power
  really metered (standby included), shared between the units in proportion to their power;
- grid power = load - PV - battery (positive = import; battery positive = discharge); a grid meter of a
  phase sees its share of the load and of the PV, and the units on its phase (`GridShare`).

With a curtailable PV inverter (`simulator.plant.pv_inverter.PvInverterModel`) the PV is what it delivers:
min(the profile's PV, its limit in force); the PV meters, the grid and the energies see that.

One unit and one grid meter by default (the single-device site). Pure and synchronous: no I/O, no clock;
the plant calls `advance(dt)`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from config.schema import Config
from controller.timeutil import iso_utc
from simulator.vrfb import VrfbModel, VrfbParams

SUBSTEP_MAX_S = 0.25  # the lag is integrated exactly per sub-step; this bounds the SOC and limit updates


class PvInverterModel(Protocol):
    """What the physics asks of a curtailable PV inverter (`simulator.plant.pv_inverter.PvInverterModel`)."""

    limit_w: float | None

    @property
    def in_force(self) -> float | None: ...

    def write(self, limit_w: float | None, revert_s: float, t_s: float) -> None: ...

    def revert_due(self, t_s: float) -> bool: ...

    def deliver(self, available_w: float) -> float: ...

    def advance(self, available_w: float, h: float) -> None: ...


class PhysicsError(ValueError):
    """An invalid plant set-up (a start time outside the profiles, an empty profile)."""


class ReplayedProfiles(Protocol):
    """What the plant replays (simulator.profiles.Profiles has these fields)."""

    @property
    def t_utc(self) -> npt.NDArray[np.float64]: ...
    @property
    def period_s(self) -> float: ...
    @property
    def pv_w(self) -> npt.NDArray[np.float64]: ...
    @property
    def load_w(self) -> npt.NDArray[np.float64]: ...


class Replay:
    """PV and load at any plant time: linear interpolation of the profiles, looped over their span."""

    def __init__(self, profiles: ReplayedProfiles, start_utc: float | None = None) -> None:
        t = np.asarray(profiles.t_utc, dtype=np.float64)
        if t.size < 2:
            raise PhysicsError("the profiles need at least two samples")
        self.t_utc = t
        self.pv_w = np.asarray(profiles.pv_w, dtype=np.float64)
        self.load_w = np.asarray(profiles.load_w, dtype=np.float64)
        self.period_s = float(profiles.period_s)
        self.first_utc = float(t[0])
        self.span_s = float(t[-1] - t[0]) + self.period_s  # the loop closes from the last sample to the first
        if start_utc is None:
            start_utc = self.first_utc
        if not self.first_utc <= start_utc < self.first_utc + self.span_s:
            raise PhysicsError(
                f"start {iso_utc(start_utc, 'auto')} is outside the profiles "
                f"({iso_utc(self.first_utc, 'auto')} .. {iso_utc(self.first_utc + self.span_s, 'auto')})"
            )
        self.start_utc = float(start_utc)
        # Samples with a NaN (a gap in measured data) read as the last good value.
        self.pv_w = _fill(self.pv_w)
        self.load_w = _fill(self.load_w)

    def at(self, t_s: float) -> tuple[float, float]:
        """(pv_w, load_w) at `t_s` plant seconds after the start."""
        x = (self.start_utc - self.first_utc + t_s) % self.span_s
        pos = x / self.period_s
        i = int(pos)
        n = self.t_utc.size
        i = min(i, n - 1)
        j = (i + 1) % n
        w = pos - i
        pv = self.pv_w[i] + (self.pv_w[j] - self.pv_w[i]) * w
        load = self.load_w[i] + (self.load_w[j] - self.load_w[i]) * w
        return float(pv), float(load)


def _fill(a: np.ndarray) -> np.ndarray:
    out = a.copy()
    bad = ~np.isfinite(out)
    if bad.all():
        return np.zeros_like(out)
    if bad.any():
        idx = np.where(~bad, np.arange(out.size), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(~bad))
        out = out[idx]
        out[:first] = a[first]
    return out


@dataclass(frozen=True)
class UnitSpec:
    """An inverter unit's ratings [W, >= 0]: what it can take and give at most, whatever the battery."""

    charge_max_w: float
    discharge_max_w: float


@dataclass(frozen=True)
class GridShare:
    """What one grid meter sees: its fractions of the load and of the PV [0..1], and of each unit's power
    [0..1] (None: all of every unit). The whole site's meter is (1, 1, None)."""

    load: float = 1.0
    pv: float = 1.0
    units: tuple[float, ...] | None = None


@dataclass(frozen=True)
class UnitSnapshot:
    """One inverter unit at one instant (powers [W], + = discharge)."""

    battery_w: float  # AC metered at the unit (its share of the standby included)
    inverter_w: float  # its internal power after the lag
    setpoint_w: float  # the last setpoint written to it
    setpoint_effective_w: float  # what it follows: 0 after a revert
    setpoint_age_s: float | None  # plant seconds since its last write (None: never written)
    reverted: bool
    charge_max_w: float  # what it can take now: its rating within the battery's available power
    discharge_max_w: float


@dataclass(frozen=True)
class MeterSnapshot:
    """One grid meter at one instant: its power [W, + = import] and energy counters [Wh]."""

    power_w: float
    import_wh: float
    export_wh: float


@dataclass(frozen=True)
class Snapshot:
    """Everything the plant knows at one instant; what the registers are rendered from."""

    tick: int  # plant steps taken (ticks of the stepped clock, loop iterations otherwise)
    t_s: float  # plant seconds since the start
    t_utc: float  # the instant replayed, UTC seconds (the profile time, not looped back)
    soc: float  # [0..1]
    pv_w: float  # AC, + = generation
    load_w: float  # AC, + = consumption
    battery_w: float  # AC metered at the inverter, + = discharge (includes the standby draw)
    grid_w: float  # + = import
    inverter_w: float  # the inverter's internal power command after the lag, + = discharge
    setpoint_w: float  # the last setpoint written, + = discharge
    setpoint_effective_w: float  # what the inverter follows: 0 after a revert
    setpoint_age_s: float | None  # plant seconds since the last write (None: never written)
    reverted: bool  # the setpoint timed out and the inverter went back to 0 W
    charge_max_w: float  # available charge power now (magnitude)
    discharge_max_w: float  # available discharge power now
    grid_import_wh: float
    grid_export_wh: float
    pv_wh: float
    battery_discharge_wh: float
    battery_charge_wh: float
    units: tuple[UnitSnapshot, ...] = ()  # each inverter unit
    grid_meters: tuple[MeterSnapshot, ...] = ()  # each grid meter
    # a curtailable PV inverter (None and 0 without one): pv_w is what it delivers of pv_available_w
    pv_available_w: float | None = None  # the profile's PV
    pv_limit_w: float | None = None  # the limit commanded and enabled (None: none, or reverted)
    pv_limit_in_force_w: float | None = None  # what the output follows after the lag (None: none)
    pv_curtailed_wh: float = 0.0  # the PV held back so far


class _Unit:
    """The state of one inverter unit."""

    __slots__ = ("battery_w", "floor_soc", "inverter_w", "reverted", "setpoint_t", "setpoint_w", "spec",
                 "timeout_s")  # fmt: skip

    def __init__(self, spec: UnitSpec, timeout_s: float, battery_w: float) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        self.setpoint_w = 0.0
        self.setpoint_t: float | None = None
        self.reverted = False
        self.inverter_w = 0.0
        self.battery_w = battery_w
        self.floor_soc = 0.0

    def target(self) -> float:
        return 0.0 if self.reverted or self.setpoint_t is None else self.setpoint_w

    def due_in(self, t: float) -> float | None:
        if self.setpoint_t is None or self.reverted:
            return None
        return max(0.0, self.setpoint_t + self.timeout_s - t)


class Physics:
    """The site bus: PV, load, grid and the battery inverter, advanced in plant time."""

    def __init__(
        self,
        config: Config,
        profiles: ReplayedProfiles,
        start_utc: float | None = None,
        initial_soc: float | None = None,
        model: VrfbModel | None = None,
        *,
        units: Sequence[UnitSpec] | None = None,
        grid_meters: Sequence[GridShare] | None = None,
        pv_inverter: PvInverterModel | None = None,
    ) -> None:
        self.config = config
        self.pv_inverter = pv_inverter
        self.replay = Replay(profiles, start_utc)
        self.model = model if model is not None else VrfbModel(VrfbParams.from_battery(config.battery))
        self.tau_s = float(config.plant.response_time_constant_s)
        soc = config.battery.initial_soc if initial_soc is None else initial_soc
        if not 0.0 <= soc <= 1.0:
            raise PhysicsError(f"initial SOC {soc} is outside 0..1")
        bat = config.battery
        specs = list(units) if units else [UnitSpec(bat.charge_power_max_w, bat.discharge_power_max_w)]
        self.standby_w = float(bat.standby_w)
        timeout = float(config.plant.setpoint_timeout_s)
        self._units = [_Unit(u, timeout, -self.standby_w / len(specs)) for u in specs]
        self._grid = list(grid_meters) if grid_meters else [GridShare()]
        for g in self._grid:
            if g.units is not None and len(g.units) != len(specs):
                raise PhysicsError(f"a grid meter's unit fractions {g.units} do not match {len(specs)} units")
        self._grid_e = [[0.0, 0.0] for _ in self._grid]  # each grid meter's import, export [Wh]
        self._soc = float(soc)
        self._battery_w = -self.standby_w
        self._t = 0.0
        self._tick = 0
        self._e = [0.0, 0.0, 0.0, 0.0, 0.0]  # grid import, grid export, pv, battery discharge, charge [Wh]
        self._curtailed_wh = 0.0
        self.snapshot = self._snap()

    @property
    def unit_count(self) -> int:
        return len(self._units)

    @property
    def timeout_s(self) -> float:
        """The revert timeout of the first unit [s] (of every unit, until a SunSpec write changes one)."""
        return self._units[0].timeout_s

    @property
    def discharge_floor_soc(self) -> float:
        return self._units[0].floor_soc

    # -- inputs ---------------------------------------------------------------------------------------

    def write_setpoint(self, power_w: float, timeout_s: float | None = None, unit: int = 0) -> None:
        """A setpoint written by a client to `unit` (a rewrite of the same value refreshes the timeout).

        `timeout_s` replaces the unit's revert timeout from this write on (SunSpec InOutWRte_RvrtTms).
        """
        u = self._units[unit]
        u.setpoint_w = float(power_w)
        u.setpoint_t = self._t
        u.reverted = False
        if timeout_s is not None and timeout_s > 0:
            u.timeout_s = float(timeout_s)
        self.snapshot = self._snap()

    def write_pv_limit(self, limit_w: float | None, revert_s: float) -> None:
        """A limit written to the PV inverter [W] (None: none); `revert_s` its revert time (0: never)."""
        assert self.pv_inverter is not None
        self.pv_inverter.write(limit_w, revert_s, self._t)
        self.snapshot = self._snap()

    def set_discharge_floor(self, soc: float, unit: int = 0) -> None:
        """`unit` gives no discharge power at or below this SOC (its own minimum-SOC setting)."""
        self._units[unit].floor_soc = min(max(float(soc), 0.0), 1.0)
        self.snapshot = self._snap()

    def unit_limits(self, soc: float, unit: int) -> tuple[float, float]:
        """(charge_max_w, discharge_max_w) of `unit` now: its rating within the VRFB model's available
        power, and its own SOC floor."""
        charge_max, discharge_max = self.model.available_power(soc)
        return self._unit_limits(self._units[unit], charge_max, discharge_max, soc)

    @staticmethod
    def _unit_limits(u: _Unit, charge_max: float, discharge_max: float, soc: float) -> tuple[float, float]:
        charge = min(charge_max, u.spec.charge_max_w)
        discharge = min(discharge_max, u.spec.discharge_max_w)
        if u.floor_soc > 0.0 and soc <= u.floor_soc:
            discharge = 0.0
        return charge, discharge

    def limits(self, soc: float) -> tuple[float, float]:
        """(charge_max_w, discharge_max_w) available now: the VRFB model's, within the units' together."""
        charge_max, discharge_max = self.model.available_power(soc)
        each = [self._unit_limits(u, charge_max, discharge_max, soc) for u in self._units]
        if len(each) == 1:
            return each[0]
        return min(charge_max, math.fsum(c for c, _ in each)), min(
            discharge_max, math.fsum(d for _, d in each)
        )

    def set_soc(self, soc: float) -> None:
        """Force the SOC (tests and scenario set-up)."""
        if not 0.0 <= soc <= 1.0:
            raise PhysicsError(f"SOC {soc} is outside 0..1")
        self._soc = float(soc)
        self.snapshot = self._snap()

    @property
    def t_s(self) -> float:
        return self._t

    def timeout_due_in(self) -> float | None:
        """Plant seconds until the next unit's setpoint reverts, None when nothing is pending."""
        due = [d for u in self._units if (d := u.due_in(self._t)) is not None]
        return min(due) if due else None

    # -- time -----------------------------------------------------------------------------------------

    def _revert_due(self) -> None:
        for u in self._units:
            d = u.due_in(self._t)
            if d is not None and d <= 1e-9:
                u.reverted = True

    def advance(self, dt_s: float) -> Snapshot:
        """Advance the plant by `dt_s` plant seconds; returns the new snapshot."""
        if dt_s < 0 or not math.isfinite(dt_s):
            raise PhysicsError(f"cannot advance by {dt_s!r} s")
        t_end = self._t + dt_s
        while t_end - self._t > 1e-9:
            self._revert_due()
            due = self.timeout_due_in()
            seg_end = t_end if due is None or self._t + due >= t_end else self._t + due  # land on a revert
            n = max(1, math.ceil((seg_end - self._t) / SUBSTEP_MAX_S - 1e-9))
            h = (seg_end - self._t) / n
            for _ in range(n):
                self._substep(h)
            self._t = seg_end
        self._t = t_end
        self._revert_due()
        self._tick += 1
        self.snapshot = self._snap()
        return self.snapshot

    def _targets(self, soc: float) -> list[float]:
        """Each unit's setpoint within its limits, the units together within the battery's."""
        charge_max, discharge_max = self.model.available_power(soc)
        targets = []
        for u in self._units:
            charge, discharge = self._unit_limits(u, charge_max, discharge_max, soc)
            targets.append(min(max(u.target(), -charge), discharge))
        if len(targets) > 1:
            pos = math.fsum(t for t in targets if t > 0.0)
            neg = math.fsum(t for t in targets if t < 0.0)
            if pos > 0.0 and pos + neg > discharge_max:
                f = max(discharge_max - neg, 0.0) / pos
                targets = [t * f if t > 0.0 else t for t in targets]
            elif neg < 0.0 and pos + neg < -charge_max:
                f = max(-charge_max - pos, 0.0) / -neg
                targets = [t * f if t < 0.0 else t for t in targets]
        return targets

    def _substep(self, h: float) -> None:
        pv0, load0 = self.replay.at(self._t)
        inv = self.pv_inverter
        if inv is not None:
            inv.revert_due(self._t)
            available0, pv0 = pv0, inv.deliver(pv0)
            inv.advance(available0, h)
        lag = -math.expm1(-h / self.tau_s) if self.tau_s > 0 else 1.0
        for u, target in zip(self._units, self._targets(self._soc), strict=True):
            if self.tau_s > 0:
                u.inverter_w += (target - u.inverter_w) * lag
            else:
                u.inverter_w = target
        single = len(self._units) == 1
        p_ac = self._units[0].inverter_w if single else math.fsum(u.inverter_w for u in self._units)
        soc, battery_w = self.model.advance(self._soc, p_ac, h)
        self._soc = float(soc)
        self._battery_w = float(battery_w)
        if single:
            self._units[0].battery_w = self._battery_w
        else:  # the power delivered, shared in proportion to the units' power; the standby evenly
            delivered = self._battery_w + self.standby_w
            ratio = min(max(delivered / p_ac, 0.0), 1.0) if abs(p_ac) > 1e-9 else 1.0
            share = self.standby_w / len(self._units)
            for u in self._units:
                u.battery_w = u.inverter_w * ratio - share
        self._t += h
        pv1, load1 = self.replay.at(self._t)
        if inv is not None:
            available1, pv1 = pv1, inv.deliver(pv1)
            self._curtailed_wh += 0.5 * (available0 - pv0 + available1 - pv1) * h / 3600.0
        pv, load = 0.5 * (pv0 + pv1), 0.5 * (load0 + load1)
        grid = load - pv - self._battery_w
        wh = h / 3600.0
        e = self._e
        e[0] += max(grid, 0.0) * wh
        e[1] += max(-grid, 0.0) * wh
        e[2] += max(pv, 0.0) * wh
        e[3] += max(self._battery_w, 0.0) * wh
        e[4] += max(-self._battery_w, 0.0) * wh
        if len(self._grid) > 1 or not single:
            for g, ge in zip(self._grid, self._grid_e, strict=True):
                p = self._meter_w(g, pv, load)
                ge[0] += max(p, 0.0) * wh
                ge[1] += max(-p, 0.0) * wh

    def _meter_w(self, g: GridShare, pv: float, load: float) -> float:
        if g.units is None:
            battery = self._battery_w
        else:
            battery = math.fsum(f * u.battery_w for f, u in zip(g.units, self._units, strict=True))
        return g.load * load - g.pv * pv - battery

    def _snap(self) -> Snapshot:
        pv, load = self.replay.at(self._t)
        available, inv = pv, self.pv_inverter
        if inv is not None:
            pv = inv.deliver(available)
        charge_max, discharge_max = self.model.available_power(self._soc)
        units = []
        for u in self._units:
            charge, discharge = self._unit_limits(u, charge_max, discharge_max, self._soc)
            units.append(UnitSnapshot(
                battery_w=u.battery_w,
                inverter_w=u.inverter_w,
                setpoint_w=u.setpoint_w,
                setpoint_effective_w=u.target(),
                setpoint_age_s=None if u.setpoint_t is None else self._t - u.setpoint_t,
                reverted=u.reverted,
                charge_max_w=charge,
                discharge_max_w=discharge,
            ))  # fmt: skip
        meters: tuple[MeterSnapshot, ...]
        if len(self._grid) == 1 and len(units) == 1:  # the whole site's meter: the totals' counters
            meters = (MeterSnapshot(load - pv - self._battery_w, self._e[0], self._e[1]),)
        else:
            meters = tuple(MeterSnapshot(self._meter_w(g, pv, load), ge[0], ge[1])
                           for g, ge in zip(self._grid, self._grid_e, strict=True))  # fmt: skip
        total_charge, total_discharge = self.limits(self._soc)
        ages = [u.setpoint_age_s for u in units if u.setpoint_age_s is not None]
        return Snapshot(
            tick=self._tick,
            t_s=self._t,
            t_utc=self.replay.start_utc + self._t,
            soc=self._soc,
            pv_w=pv,
            load_w=load,
            battery_w=self._battery_w,
            grid_w=load - pv - self._battery_w,
            inverter_w=_total([u.inverter_w for u in units]),
            setpoint_w=_total([u.setpoint_w for u in units]),
            setpoint_effective_w=_total([u.setpoint_effective_w for u in units]),
            setpoint_age_s=min(ages) if ages else None,
            reverted=any(u.reverted for u in units),
            charge_max_w=float(total_charge),
            discharge_max_w=float(total_discharge),
            grid_import_wh=self._e[0],
            grid_export_wh=self._e[1],
            pv_wh=self._e[2],
            battery_discharge_wh=self._e[3],
            battery_charge_wh=self._e[4],
            units=tuple(units),
            grid_meters=meters,
            pv_available_w=None if inv is None else available,
            pv_limit_w=None if inv is None else inv.limit_w,
            pv_limit_in_force_w=None if inv is None else inv.in_force,
            pv_curtailed_wh=self._curtailed_wh,
        )


def _total(values: list[float]) -> float:
    """A sum that is the value itself for one unit (bit for bit what a one-inverter plant reports)."""
    return values[0] if len(values) == 1 else math.fsum(values)
