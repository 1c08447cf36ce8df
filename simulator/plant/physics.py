"""The plant's physics: PV and load replayed from profiles, the battery inverter and the VRFB, one site bus.

Per step of plant time:
- PV and load come from the profiles, linearly interpolated, the week looped;
- the inverter's setpoint reverts to 0 W when it has not been refreshed within the timeout;
- the inverter follows the setpoint, clipped to the SOC-dependent limits of the VRFB model, with a
  first-order lag, integrated in sub-steps of at most 0.25 s; the VRFB model turns that AC power into SOC
  and the AC power really metered at the inverter (standby included);
- grid power = load - PV - battery (positive = import; battery positive = discharge).

Pure and synchronous: no I/O, no clock; the plant calls `advance(dt)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from config.schema import Config
from controller.timeutil import iso_utc
from simulator.vrfb import VrfbModel, VrfbParams

SUBSTEP_MAX_S = 0.25  # the lag is integrated exactly per sub-step; this bounds the SOC and limit updates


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


class Physics:
    """The site bus: PV, load, grid and the battery inverter, advanced in plant time."""

    def __init__(
        self,
        config: Config,
        profiles: ReplayedProfiles,
        start_utc: float | None = None,
        initial_soc: float | None = None,
        model: VrfbModel | None = None,
    ) -> None:
        self.config = config
        self.replay = Replay(profiles, start_utc)
        self.model = model if model is not None else VrfbModel(VrfbParams.from_battery(config.battery))
        self.tau_s = float(config.plant.response_time_constant_s)
        self.timeout_s = float(config.plant.setpoint_timeout_s)
        soc = config.battery.initial_soc if initial_soc is None else initial_soc
        if not 0.0 <= soc <= 1.0:
            raise PhysicsError(f"initial SOC {soc} is outside 0..1")
        self._soc = float(soc)
        self._inverter_w = 0.0
        self._battery_w = -float(config.battery.standby_w)
        self._setpoint_w = 0.0
        self._setpoint_t: float | None = None
        self._reverted = False
        self._t = 0.0
        self._tick = 0
        self.discharge_floor_soc = 0.0
        self._e = [0.0, 0.0, 0.0, 0.0, 0.0]  # grid import, grid export, pv, battery discharge, charge [Wh]
        self.snapshot = self._snap()

    # -- inputs ---------------------------------------------------------------------------------------

    def write_setpoint(self, power_w: float, timeout_s: float | None = None) -> None:
        """A setpoint written by a client (a rewrite of the same value refreshes the timeout too).

        `timeout_s` replaces the configured revert timeout from this write on (SunSpec InOutWRte_RvrtTms).
        """
        self._setpoint_w = float(power_w)
        self._setpoint_t = self._t
        self._reverted = False
        if timeout_s is not None and timeout_s > 0:
            self.timeout_s = float(timeout_s)
        self.snapshot = self._snap()

    def set_discharge_floor(self, soc: float) -> None:
        """The inverter gives no discharge power at or below this SOC (its own minimum-SOC setting)."""
        self.discharge_floor_soc = min(max(float(soc), 0.0), 1.0)
        self.snapshot = self._snap()

    def limits(self, soc: float) -> tuple[float, float]:
        """(charge_max_w, discharge_max_w) available now: the VRFB model and the inverter's SOC floor."""
        charge_max, discharge_max = self.model.available_power(soc)
        if self.discharge_floor_soc > 0.0 and soc <= self.discharge_floor_soc:
            discharge_max = 0.0
        return charge_max, discharge_max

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
        """Plant seconds until the setpoint reverts, None when nothing is pending."""
        if self._setpoint_t is None or self._reverted:
            return None
        return max(0.0, self._setpoint_t + self.timeout_s - self._t)

    # -- time -----------------------------------------------------------------------------------------

    def advance(self, dt_s: float) -> Snapshot:
        """Advance the plant by `dt_s` plant seconds; returns the new snapshot."""
        if dt_s < 0 or not math.isfinite(dt_s):
            raise PhysicsError(f"cannot advance by {dt_s!r} s")
        t_end = self._t + dt_s
        while t_end - self._t > 1e-9:
            due = self.timeout_due_in()
            if due is not None and due <= 1e-9:
                self._reverted = True
                due = None
            seg_end = t_end if due is None or self._t + due >= t_end else self._t + due  # land on a revert
            n = max(1, math.ceil((seg_end - self._t) / SUBSTEP_MAX_S - 1e-9))
            h = (seg_end - self._t) / n
            for _ in range(n):
                self._substep(h)
            self._t = seg_end
        self._t = t_end
        if (due := self.timeout_due_in()) is not None and due <= 1e-9:
            self._reverted = True
        self._tick += 1
        self.snapshot = self._snap()
        return self.snapshot

    def _target(self) -> float:
        return 0.0 if self._reverted or self._setpoint_t is None else self._setpoint_w

    def _substep(self, h: float) -> None:
        pv0, load0 = self.replay.at(self._t)
        charge_max, discharge_max = self.limits(self._soc)
        target = min(max(self._target(), -charge_max), discharge_max)
        if self.tau_s > 0:
            self._inverter_w += (target - self._inverter_w) * -math.expm1(-h / self.tau_s)
        else:
            self._inverter_w = target
        soc, battery_w = self.model.advance(self._soc, self._inverter_w, h)
        self._soc = float(soc)
        self._battery_w = float(battery_w)
        self._t += h
        pv1, load1 = self.replay.at(self._t)
        pv, load = 0.5 * (pv0 + pv1), 0.5 * (load0 + load1)
        grid = load - pv - self._battery_w
        wh = h / 3600.0
        e = self._e
        e[0] += max(grid, 0.0) * wh
        e[1] += max(-grid, 0.0) * wh
        e[2] += max(pv, 0.0) * wh
        e[3] += max(self._battery_w, 0.0) * wh
        e[4] += max(-self._battery_w, 0.0) * wh

    def _snap(self) -> Snapshot:
        pv, load = self.replay.at(self._t)
        charge_max, discharge_max = self.limits(self._soc)
        return Snapshot(
            tick=self._tick,
            t_s=self._t,
            t_utc=self.replay.start_utc + self._t,
            soc=self._soc,
            pv_w=pv,
            load_w=load,
            battery_w=self._battery_w,
            grid_w=load - pv - self._battery_w,
            inverter_w=self._inverter_w,
            setpoint_w=self._setpoint_w,
            setpoint_effective_w=self._target(),
            setpoint_age_s=None if self._setpoint_t is None else self._t - self._setpoint_t,
            reverted=self._reverted,
            charge_max_w=float(charge_max),
            discharge_max_w=float(discharge_max),
            grid_import_wh=self._e[0],
            grid_export_wh=self._e[1],
            pv_wh=self._e[2],
            battery_discharge_wh=self._e[3],
            battery_charge_wh=self._e[4],
        )
