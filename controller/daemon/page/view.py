"""`LiveView`: what the live page and `vrfb-ems status` show, kept up to date by the control loop.

A sink of the control loop (in-memory work only): the latest cycle, each device's faults and since when,
the night-charge decision in force (the one the core is given for the night the cycle belongs to), the
plan in force (scm-rr-plan), the configuration in force, counts since the start. The HTTP threads read
it (`now`, `status`, `config`) under a lock held only to copy a few references.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from config.schema import Config
from controller.daemon.forecast.nights import night_window
from controller.daemon.metrics.registry import DEVICES, device_error_kinds
from controller.timeutil import iso_utc, night_date, seconds_of_day, utc_offset_s

if TYPE_CHECKING:
    from controller.daemon.cost import CostMeter
    from controller.daemon.forecast import ForecastDecision
    from controller.daemon.record import CycleRecord
    from controller.decision import Decision


class Decisions(Protocol):
    """Where the decision of a night is looked up (`ForecastService`)."""

    def decision_for(self, date: dt.date) -> ForecastDecision | None: ...


class PlanSummary(Protocol):
    """The plan in force (`controller.daemon.plan.PlanService`): None when the strategy does not plan."""

    def summary(self, t_utc: float | None) -> dict[str, Any] | None: ...


ForecastListener = Callable[["ForecastDecision | None", "float | None"], None]


def package_version() -> str:
    try:
        return metadata.version("vrfb-ems")
    except metadata.PackageNotFoundError:
        return "unknown"


@dataclass
class _DeviceState:
    kinds: tuple[str, ...] = ()  # the faults of the last cycle ("error": no answer)
    since_utc: float | None = None  # first cycle of the current fault episode
    faulty_cycles: int = 0


@dataclass
class _State:
    config: Config
    record: CycleRecord | None = None
    cycles: int = 0
    overruns: int = 0
    devices: dict[str, _DeviceState] = field(default_factory=dict)
    night: dt.date | None = None
    decision: ForecastDecision | None = None
    config_version: int = 0


class LiveView:
    """The state in force, for the page (`now`, `config`) and `vrfb-ems status` (`status`).

    Parameters
    ----------
    config : Config
        The configuration at start (`apply_config` takes live edits).
    decisions : Decisions, optional
        The forecast service; None: no decision is ever in force (strategies without night charging).
    on_forecast : callable, optional
        Called (in the loop's thread) with the decision in force and the instant [s UTC] of the decision
        time that opens its night, whenever the decision in force changes (the metrics' gauges).
    devices : iterable of str
        The device names the loop uses in its faults.
    wall_clock : callable
        UTC seconds (the uptime is on the wall clock, whatever clock the loop runs on).
    plan : PlanSummary, optional
        scm-rr-plan's plans (`controller.daemon.plan.PlanService`): ``plan`` in `now` (None without).
    """

    def __init__(
        self,
        config: Config,
        decisions: Decisions | None = None,
        *,
        on_forecast: ForecastListener | None = None,
        devices: Iterable[str] = DEVICES,
        wall_clock: Callable[[], float] = time.time,
        config_path: str | None = None,
        cost: CostMeter | None = None,
        plan: PlanSummary | None = None,
    ) -> None:
        # which daemon this is: `vrfb-ems status` names it, so it never reports another instance silently
        self.identity = {
            "pid": os.getpid(),
            "config_path": None if config_path is None else str(Path(config_path).resolve()),
            "data_dir": str(Path(config.daemon.data_dir).resolve()),
        }
        self._decisions = decisions
        self._cost = cost  # today's cost under the tariff; fed here, each cycle
        self._plan = plan
        self._on_forecast = on_forecast
        self._wall_clock = wall_clock
        self.started_utc = wall_clock()
        self.version = package_version()
        self._lock = threading.Lock()
        self._s = _State(config, devices={d: _DeviceState() for d in devices})
        self._decision_s = seconds_of_day(config.setpoints.night_charge.decision_time)

    # -- the loop's side

    def apply_config(self, config: Config) -> None:
        with self._lock:
            self._s.config = config
            self._s.config_version += 1
        self._decision_s = seconds_of_day(config.setpoints.night_charge.decision_time)
        if self._cost is not None:
            self._cost.apply_config(config)

    def cycle(self, record: CycleRecord, decision: Decision | None) -> None:
        if self._cost is not None:
            self._cost.cycle(record)
        s = self._s
        cfg = s.config
        t_local = record.t_utc + utc_offset_s(record.t_utc, cfg.site.tz)
        night = night_date(t_local, self._decision_s)
        in_force = None if self._decisions is None else self._decisions.decision_for(night)
        changed = night != s.night or in_force is not s.decision
        kinds: dict[str, list[str]] = {}
        for device, kind in device_error_kinds(record.faults):
            kinds.setdefault(device, []).append(kind)
        with self._lock:
            s.record = record
            s.cycles += 1
            s.overruns += int(record.overrun)
            for name in kinds.keys() - s.devices.keys():
                s.devices[name] = _DeviceState()
            for name, dev in s.devices.items():
                now = tuple(kinds.get(name, ()))
                if now and not dev.kinds:
                    dev.since_utc = record.t_utc
                elif not now:
                    dev.since_utc = None
                dev.kinds = now
                dev.faulty_cycles += bool(now)
            s.night, s.decision = night, in_force
        if changed and self._on_forecast is not None:
            night_utc = night_window(night, cfg.setpoints.night_charge, cfg.site.tz).decision.timestamp()
            self._on_forecast(in_force, night_utc if in_force is not None else None)

    # -- the HTTP threads' side

    def latest_t_utc(self) -> float | None:
        """The instant of the latest cycle on the loop's clock (None before the first)."""
        record = self._s.record
        return None if record is None else record.t_utc

    def now(self) -> dict[str, Any]:
        """The latest cycle, the devices, the decision in force (JSON-ready)."""
        with self._lock:
            s = self._s
            record, cycles, overruns = s.record, s.cycles, s.overruns
            devices = {n: (d.kinds, d.since_utc, d.faulty_cycles) for n, d in s.devices.items()}
            night, decision, cfg, version = s.night, s.decision, s.config, s.config_version
        doc: dict[str, Any] = {
            "version": self.version,
            **self.identity,
            "site": cfg.site.name,
            "timezone": cfg.site.timezone,
            "strategy": cfg.setpoints.strategy.value,
            "period_s": cfg.setpoints.control_period_s,
            "config_version": version,
            "started_utc": self.started_utc,
            "uptime_s": round(max(self._wall_clock() - self.started_utc, 0.0), 1),
            "cycles": cycles,
            "overruns": overruns,
            "cycle": None if record is None else _record_json(record),
            "devices": {
                name: {
                    "up": "error" not in kinds and "write" not in kinds,
                    "faults": list(kinds),
                    "since_utc": since,
                    "faulty_cycles": faulty,
                }
                for name, (kinds, since, faulty) in devices.items()
            },
            "forecast": _forecast_json(cfg, night, decision),
            "cost": None if self._cost is None else self._cost.today(),  # None: no tariff configured
            # scm-rr-plan: the plan in force, or why none (None under the other strategies)
            "plan": None if self._plan is None else self._plan.summary(_t_utc(record)),
        }
        return doc

    def config(self) -> dict[str, Any]:
        """The configuration in force (secrets masked), and its version (a counter of live edits)."""
        with self._lock:
            cfg, version = self._s.config, self._s.config_version
        return {"config_version": version, "config": cfg.model_dump(mode="json")}


def _t_utc(record: CycleRecord | None) -> float | None:
    return None if record is None else record.t_utc


def _num(x: float | None, digits: int = 1) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def _record_json(r: CycleRecord) -> dict[str, Any]:
    return {
        "t_utc": r.t_utc,
        "t_iso": iso_utc(r.t_utc, "seconds"),
        "soc": _num(r.soc, 4),
        "pv_w": _num(r.pv_w),
        "load_w": _num(r.load_w),
        "grid_w": _num(r.grid_w),
        "battery_cmd_w": _num(r.battery_cmd_w),
        "battery_w": _num(r.battery_w),
        "p_charge_avail_w": _num(r.p_charge_avail_w),
        "p_discharge_avail_w": _num(r.p_discharge_avail_w),
        "mode": r.mode,
        "reason": r.reason,
        "faults": list(r.faults),
        "cycle_ms": _num(r.cycle_ms, 3),
        "overrun": r.overrun,
        "ramp_violation": r.ramp_violation,
        "grid_ramp_violation": r.grid_ramp_violation,
        "grid_sliding_cause": r.grid_sliding_cause,
        "forecast_cloudy": r.forecast_cloudy,
    }


def _forecast_json(cfg: Config, night: dt.date | None, d: ForecastDecision | None) -> dict[str, Any] | None:
    if night is None:
        return None
    w = night_window(night, cfg.setpoints.night_charge, cfg.site.tz)
    doc: dict[str, Any] = {
        "night": night.isoformat(),
        "window_utc": [w.start.timestamp(), w.end.timestamp()],
        "decided": d is not None,
    }
    if d is not None:
        doc.update(
            charge=d.cloudy,
            fallback_used=d.fallback_used,
            basis=d.basis,
            reason=d.reason,
            id_weather_type=d.id_weather_type,
            forecast_date=d.forecast_date.isoformat(),
            data_update=d.data_update,
            decided_at=None if d.decided_at is None else d.decided_at.isoformat(),
        )
    return doc
