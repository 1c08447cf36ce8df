"""`EventLog`: the log lines an operator reads, from the cycle records (a sink of the control loop).

- ``night_charge_started`` / ``night_charge_ended``: when the core's night charge starts and ends, with
  the SOC before and after, the energy charged (AC) and imported meanwhile, why it ended (``target-reached``,
  ``window-ended``, ``daemon-stopped``); ``resumed`` when the run began after the night's charge start
  time (a restart during the charge);
- ``mode_changed``: a mode that has held for `MODE_DEBOUNCE_S` (a ramp held for a few cycles is not news:
  it is counted in ``brief_changes`` of the next line and in the daily summary);
- ``grid_ramp_event``: when an event of sliding-window violations of the metered grid exchange ends (60 s
  without one, the day's end or the stop): when it started and last violated, its samples per cause and
  its cause (`controller.ramps.causes`: the cause of most of its samples);
- ``daily_summary``: at each local midnight, and at the stop for the day so far: energy per flow [kWh] and
  the paper's KPIs (`controller.kpi`, integrated as `vrfb-ems kpi` integrates telemetry:
  `controller.daemon.energy`), ramp violations (the grid's sliding-window ones per cause, in samples and
  events; an event is counted in the day it ends, and a day's end ends it), faults, modes, SOC range,
  overruns.

In-memory work only; the energy flows of a day are integrated in chunks of `CHUNK_STEPS` with
`controller.kpi.energy_flows`, so a day costs a few floats of memory whatever the period.
"""

from __future__ import annotations

import datetime as dt
import math
from array import array
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import structlog

from config.schema import Config
from controller import core
from controller.daemon.energy import FLOWS, EnergyIntegrator
from controller.daemon.forecast.nights import night_window
from controller.kpi import FLOW_NAMES, TOTAL_NAMES, EnergyFlows, energy_flows, kpis
from controller.ramps import CAUSES, DEFAULT_WINDOW_S, main_cause
from controller.ramps.watch import TIME_TOLERANCE
from controller.timeutil import iso_utc, night_date, seconds_of_day, utc_offset_s

if TYPE_CHECKING:
    from controller.daemon.record import CycleRecord
    from controller.decision import Decision

log = structlog.get_logger("vrfb_ems.events")

MODE_DEBOUNCE_S: Final = 60.0  # a new mode is logged once it has held this long [s of the loop's clock]
CHUNK_STEPS: Final = 1024
_ARMED_BY: Final = {core.ARMED_BY_FORECAST: "forecast", core.ARMED_BY_LOW_SOC: "low-soc"}
_KPIS: Final = ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU")


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


@dataclass
class _Day:
    """What one local day has seen so far."""

    date: dt.date
    first_utc: float
    last_utc: float = 0.0
    cycles: int = 0
    overruns: int = 0
    soc_first: float | None = None
    soc_last: float | None = None
    soc_min: float = math.inf
    soc_max: float = -math.inf
    modes: Counter[str] = field(default_factory=Counter)
    faults: Counter[str] = field(default_factory=Counter)
    fault_episodes: Counter[str] = field(default_factory=Counter)
    ramps: Counter[str] = field(default_factory=Counter)
    sliding: Counter[str] = field(default_factory=Counter)  # the grid's sliding-window violations per cause
    sliding_events: Counter[str] = field(default_factory=Counter)  # ... their events per cause
    chunk: tuple[array[float], ...] = field(default_factory=lambda: tuple(array("d") for _ in range(4)))
    totals: dict[str, float] = field(default_factory=lambda: dict.fromkeys(TOTAL_NAMES, 0.0))
    flows: dict[str, float] = field(default_factory=lambda: dict.fromkeys(FLOW_NAMES, 0.0))
    steps: int = 0
    steps_missing: int = 0
    night_charge_kwh: float = 0.0

    def add_step(self, pv: float | None, load: float | None, bat: float | None, seconds: float) -> None:
        if not (_finite(pv) and _finite(load) and _finite(bat)):
            self.steps_missing += 1
            return
        for column, value in zip(self.chunk, (pv, load, bat, seconds), strict=True):
            column.append(float(value))  # type: ignore[arg-type]  # finite, checked above
        if len(self.chunk[0]) >= CHUNK_STEPS:
            self.flush()

    def flush(self) -> None:
        pv, load, bat, seconds = (np.frombuffer(c, dtype=np.float64) for c in self.chunk)
        if pv.size:
            part = energy_flows(pv, load, bat, seconds)
            for name, value in part.as_dict().items():
                if name in self.totals:
                    self.totals[name] += float(value)
            for name, value in part.flows_wh.items():
                self.flows[name] += value
            self.steps += part.steps
        self.chunk = tuple(array("d") for _ in range(4))

    def energy(self) -> EnergyFlows:
        self.flush()
        t = self.totals
        residual = t["E_pv"] + t["E_from_grid"] + t["E_from_battery"] - t["E_load"] - t["E_to_grid"]
        residual -= t["E_to_battery"]
        return EnergyFlows(
            e_load_wh=t["E_load"],
            e_pv_wh=t["E_pv"],
            e_from_grid_wh=t["E_from_grid"],
            e_to_grid_wh=t["E_to_grid"],
            e_to_battery_wh=t["E_to_battery"],
            e_from_battery_wh=t["E_from_battery"],
            flows_wh=dict(self.flows),
            losses_wh=None,
            balance_error=residual / t["E_load"] if t["E_load"] else None,
            steps=self.steps,
            steps_missing=self.steps_missing,
        )


@dataclass
class _GridEvent:
    """An event of sliding-window violations of the grid exchange, still open."""

    started_utc: float
    last_utc: float
    samples: Counter[str] = field(default_factory=Counter)


@dataclass
class _NightCharge:
    """The night charge running: how it started, what it has charged so far."""

    started_utc: float
    soc_before: float | None
    charged_wh: float = 0.0
    imported_wh: float = 0.0
    last_soc: float | None = None


class EventLog:
    """The control loop's sink that logs night charges, mode changes and a daily summary.

    Parameters
    ----------
    config : Config
        The site's time zone, the control period, the night-charge target and times (`apply_config`
        takes a live edit).
    logger : structlog logger, optional
        Where the lines go (default ``vrfb_ems.events``).
    mode_debounce_s : float
        How long a new mode must hold before it is logged [s].
    """

    def __init__(
        self, config: Config, *, logger: Any = None, mode_debounce_s: float = MODE_DEBOUNCE_S
    ) -> None:
        self._log = log if logger is None else logger
        self._debounce_s = mode_debounce_s
        self._config = config
        self._steps = EnergyIntegrator(config.setpoints.control_period_s)
        self._held: CycleRecord | None = None  # the last record: its step ends at the next one
        self._first_utc: float | None = None  # this run's first cycle
        self._day: _Day | None = None
        self._night: _NightCharge | None = None
        self._mode: str | None = None  # the mode last logged (or seen first)
        self._candidate: tuple[str, float] | None = None  # a new mode and since when
        self._brief = 0
        self._faults: frozenset[str] = frozenset()
        self._grid_event: _GridEvent | None = None

    def apply_config(self, config: Config) -> None:
        self._config = config
        self._steps.period_s = config.setpoints.control_period_s

    # -- per cycle

    def cycle(self, record: CycleRecord, decision: Decision | None) -> None:
        held = self._held
        if held is not None:
            seconds = self._steps.step_s(held.t_utc, record.t_utc)
            self._end_step(held, seconds)
        if self._first_utc is None:
            self._first_utc = record.t_utc
        date = self._date(record.t_utc)
        if self._day is not None and date != self._day.date:
            self._summary(complete=True)
        if self._day is None:
            self._day = _Day(date, record.t_utc)
        self._grid_ramps(self._day, record)
        self._count(self._day, record)
        self._modes(record)
        if decision is not None:
            self._night_charge(record, int(decision.night_phase), decision)
        self._held = record

    def close(self) -> None:
        """The end of the run: the last step, a night charge still running, the day so far."""
        held, self._held = self._held, None
        if held is None:
            return
        self._end_step(held, self._steps.period_s)
        if self._night is not None:
            self._night_charge_ended(held, "daemon-stopped")
        self._summary(complete=False)

    # -- the grid's sliding-window violations

    def _grid_ramps(self, day: _Day, r: CycleRecord) -> None:
        event = self._grid_event
        if event is not None and (r.grid_sliding_event or self._event_over(event, r.t_utc)):
            self._end_grid_event(day)
        if r.grid_sliding_cause is None:
            return
        day.sliding[r.grid_sliding_cause] += 1
        if self._grid_event is None:
            self._grid_event = _GridEvent(r.t_utc, r.t_utc)
        self._grid_event.last_utc = r.t_utc
        self._grid_event.samples[r.grid_sliding_cause] += 1

    def _event_over(self, event: _GridEvent, t_utc: float) -> bool:
        """A window without a violation has passed (the watch's rule for a new event)."""
        tolerance = TIME_TOLERANCE * self._steps.period_s
        return t_utc - event.last_utc >= DEFAULT_WINDOW_S - tolerance

    def _end_grid_event(self, day: _Day) -> None:
        event, self._grid_event = self._grid_event, None
        if event is None:
            return
        cause = CAUSES[main_cause([event.samples[c] for c in CAUSES])]
        day.sliding_events[cause] += 1
        self._log.info(
            "grid_ramp_event",
            started_utc=iso_utc(event.started_utc, "seconds"),
            last_utc=iso_utc(event.last_utc, "seconds"),
            samples=sum(event.samples.values()),
            cause=cause,
            samples_by_cause={c: event.samples[c] for c in CAUSES if event.samples[c]},
        )

    # -- steps and days

    def _date(self, t_utc: float) -> dt.date:
        return dt.datetime.fromtimestamp(t_utc, dt.UTC).astimezone(self._config.site.tz).date()

    def _end_step(self, r: CycleRecord, seconds: float) -> None:
        """The step of record `r`, `seconds` long, into its day (and into the night charge running)."""
        if self._day is not None:
            self._day.add_step(r.pv_w, r.load_w, r.battery_w, seconds)
        night, bat, grid = self._night, r.battery_w, r.grid_w
        if night is not None and bat is not None and math.isfinite(bat):
            night.charged_wh += max(-bat, 0.0) * seconds / 3600.0
            if grid is not None and math.isfinite(grid):
                night.imported_wh += max(grid, 0.0) * seconds / 3600.0

    def _count(self, day: _Day, r: CycleRecord) -> None:
        day.cycles += 1
        day.last_utc = r.t_utc
        day.overruns += int(r.overrun)
        soc = r.soc
        if soc is not None and math.isfinite(soc):
            if day.soc_first is None:
                day.soc_first = soc
            day.soc_last = soc
            day.soc_min, day.soc_max = min(day.soc_min, soc), max(day.soc_max, soc)
        if r.mode:
            day.modes[r.mode] += 1
        faults = frozenset(r.faults)
        for name in faults:
            day.faults[name] += 1
        for name in faults - self._faults:
            day.fault_episodes[name] += 1
        self._faults = faults
        if r.ramp_violation:
            day.ramps["raw_pv"] += 1
            if not r.grid_ramp_violation and r.grid_w is not None:
                day.ramps["unseen_at_grid"] += 1
        if r.grid_ramp_violation:
            day.ramps["grid"] += 1
        if r.ramp_controlled:
            day.ramps["commanded"] += 1

    def _summary(self, *, complete: bool) -> None:
        day = self._day
        if day is None:
            return
        self._end_grid_event(day)  # an event is counted in its day: the day's end ends it
        self._day = None
        flows = day.energy()
        result = kpis(flows)
        period = self._steps.period_s
        energies = flows.as_dict()
        raw = day.ramps["raw_pv"]
        faults = {f: {"cycles": n, "episodes": day.fault_episodes[f]} for f, n in sorted(day.faults.items())}
        self._log.info(
            "daily_summary",
            day=day.date.isoformat(),
            complete=complete,
            from_utc=iso_utc(day.first_utc, "seconds"),
            to_utc=iso_utc(day.last_utc + period, "seconds"),
            cycles=day.cycles,
            steps_missing=day.steps_missing,
            energy_kwh={FLOWS[n]: round(energies[n] / 1000.0, 3) for n in TOTAL_NAMES},
            kpis={k: _round(result[k], 4) for k in _KPIS},
            balance_error=_round(flows.balance_error, 6),
            ramps={
                "raw_pv": raw,
                "grid": day.ramps["grid"],
                "commanded": day.ramps["commanded"],
                "unseen_at_grid": day.ramps["unseen_at_grid"],
                "crr": round(day.ramps["unseen_at_grid"] / raw, 4) if raw else None,
                "grid_sliding": {
                    "samples": sum(day.sliding.values()),
                    "events": sum(day.sliding_events.values()),
                    "samples_by_cause": {c: day.sliding[c] for c in CAUSES},
                    "events_by_cause": {c: day.sliding_events[c] for c in CAUSES},
                },
            },
            night_charge_kwh=round(day.night_charge_kwh, 3),
            soc={
                "start": _round(day.soc_first, 4),
                "end": _round(day.soc_last, 4),
                "min": _round(day.soc_min, 4) if day.soc_first is not None else None,
                "max": _round(day.soc_max, 4) if day.soc_first is not None else None,
            },
            modes_min={m: round(n * period / 60.0, 1) for m, n in sorted(day.modes.items())},
            faults=faults,
            overruns=day.overruns,
        )  # fmt: skip

    # -- modes

    def _modes(self, r: CycleRecord) -> None:
        mode = r.mode
        if not mode:
            return
        if self._mode is None:
            self._mode = mode
            return
        if mode == self._mode:
            if self._candidate is not None:
                self._brief += 1  # a change that did not last
            self._candidate = None
            return
        if self._candidate is None or self._candidate[0] != mode:
            if self._candidate is not None:
                self._brief += 1
            self._candidate = (mode, r.t_utc)
        since = self._candidate[1]
        if r.t_utc - since >= self._debounce_s:
            self._log.info(
                "mode_changed",
                was=self._mode,
                now=mode,
                since_utc=iso_utc(since, "seconds"),
                reason=r.reason,
                soc=_round(r.soc, 4),
                brief_changes=self._brief,
            )
            self._mode, self._candidate, self._brief = mode, None, 0

    # -- the night charge

    def _resumed(self, t_utc: float) -> bool:
        """Whether a charge seen starting at `t_utc` was under way before this run began: its first cycle
        came after the night's charge start time (a restart inside the charge window). Not the phase the
        core went through: a decision that arrives at or after the start time (the spring-forward night,
        where 01:30 does not exist and the job runs at 02:00, the start) goes from waiting to charging in
        one cycle, as a restart does."""
        if self._first_utc is None:
            return False
        nc, tz = self._config.setpoints.night_charge, self._config.site.tz
        night = night_date(t_utc + utc_offset_s(t_utc, tz), seconds_of_day(nc.decision_time))
        return self._first_utc > night_window(night, nc, tz).start.timestamp()

    def _night_charge(self, r: CycleRecord, phase: int, decision: Decision) -> None:
        if phase == core.NIGHT_CHARGING and self._night is None:
            self._night = _NightCharge(r.t_utc, r.soc, last_soc=r.soc)
            nc = self._config.setpoints.night_charge
            power = decision.state.field("night_power_w")
            self._log.info(
                "night_charge_started",
                at_utc=iso_utc(r.t_utc, "seconds"),
                soc=_round(r.soc, 4),
                target_soc=nc.target_soc,
                power_w=nc.power_w if nc.power_w != "auto" else _round(float(power), 0),
                armed_by=_ARMED_BY.get(int(decision.state.field("night_armed_by")), "unknown"),
                resumed=self._resumed(r.t_utc),
            )
        elif self._night is not None:
            if phase == core.NIGHT_CHARGING:
                if _finite(r.soc):
                    self._night.last_soc = r.soc
                return
            target = self._config.setpoints.night_charge.target_soc
            soc = r.soc if _finite(r.soc) else None
            why = "target-reached" if soc is not None and soc >= target else "window-ended"
            self._night.last_soc = soc if soc is not None else self._night.last_soc
            self._night_charge_ended(r, why)

    def _night_charge_ended(self, r: CycleRecord, why: str) -> None:
        night, self._night = self._night, None
        assert night is not None
        if self._day is not None:
            self._day.night_charge_kwh += night.charged_wh / 1000.0
        self._log.info(
            "night_charge_ended",
            at_utc=iso_utc(r.t_utc, "seconds"),
            why=why,
            soc_before=_round(night.soc_before, 4),
            soc_after=_round(night.last_soc, 4),
            charged_kwh=round(night.charged_wh / 1000.0, 3),
            grid_import_kwh=round(night.imported_wh / 1000.0, 3),
            minutes=round((r.t_utc - night.started_utc) / 60.0, 1),
        )
