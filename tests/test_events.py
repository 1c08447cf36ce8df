"""The operator's log lines from the cycle records: night charge start and end, debounced mode changes and
the daily summary, whose energies and KPIs are those of `vrfb-ems kpi` over the same rows."""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from config import Config
from controller import core
from controller.daemon.events import EventLog
from controller.daemon.record import CycleRecord
from controller.ramps import Loop, SlidingWatch
from controller.telemetry_kpis import telemetry_kpis
from tests.test_page import DAY0, synthetic_day


@dataclass
class State:
    fields: dict[str, Any]

    def field(self, name: str) -> Any:
        return self.fields[name]


@dataclass
class PhaseOnly:
    """What the event log reads of a decision: the night-charge phase and two state fields."""

    night_phase: int
    state: State


def phase(p: int) -> Any:
    return PhaseOnly(p, State({"night_power_w": float("nan"), "night_armed_by": core.ARMED_BY_FORECAST}))


def events(logs: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [e for e in logs if e["event"] == name]


def test_a_night_charge_logs_one_start_and_one_end_with_energy_soc_and_why() -> None:
    log = EventLog(Config())
    t = DAY0 + 1.9 * 3600.0
    with capture_logs() as logs:
        for i in range(20):
            log.cycle(CycleRecord(t_utc=t + 2.0 * i, soc=0.48, battery_w=0.0, grid_w=500.0, mode="scm"),
                      phase(core.NIGHT_ARMED))  # fmt: skip
        t += 40.0
        for i in range(900):  # 30 min at -2700 W, with a fallback cycle: still the same charge
            log.cycle(CycleRecord(t_utc=t + 2.0 * i, soc=0.48 + 0.02 * i / 899, battery_w=-2700.0, grid_w=3200.0,
                                  mode="fallback" if i == 400 else "night-charge"), phase(core.NIGHT_CHARGING))  # fmt: skip
        t += 1800.0
        log.cycle(
            CycleRecord(t_utc=t, soc=0.5, battery_w=-2700.0, grid_w=3200.0, mode="scm"),
            phase(core.NIGHT_DONE),
        )
    [start] = events(logs, "night_charge_started")
    [end] = events(logs, "night_charge_ended")
    assert start["soc"] == 0.48 and start["armed_by"] == "forecast" and start["resumed"] is False
    assert start["power_w"] == 2700.0 and start["target_soc"] == 0.5
    assert end["why"] == "target-reached" and end["soc_before"] == 0.48 and end["soc_after"] == 0.5
    assert end["charged_kwh"] == pytest.approx(2.7 * 0.5, abs=1e-3)  # 900 steps of 2 s at 2700 W
    assert end["grid_import_kwh"] == pytest.approx(3.2 * 0.5, abs=1e-3)
    assert end["minutes"] == 30.0


def test_a_charge_cut_by_the_window_or_by_the_stop_says_so() -> None:
    log = EventLog(Config())
    with capture_logs() as logs:
        log.cycle(
            CycleRecord(t_utc=DAY0 + 7.9 * 3600, soc=0.4, battery_w=-2700.0), phase(core.NIGHT_CHARGING)
        )
        log.cycle(CycleRecord(t_utc=DAY0 + 8 * 3600, soc=0.41, battery_w=0.0), phase(core.NIGHT_DONE))
        log.cycle(
            CycleRecord(t_utc=DAY0 + 86400 + 3 * 3600, soc=0.3, battery_w=-2700.0), phase(core.NIGHT_CHARGING)
        )
        log.close()
    ended = events(logs, "night_charge_ended")
    assert [e["why"] for e in ended] == ["window-ended", "daemon-stopped"]
    assert events(logs, "night_charge_started")[0]["resumed"] is True, "the daemon started mid-charge"


def test_mode_changes_are_logged_once_they_held_and_brief_ones_are_counted() -> None:
    log = EventLog(Config(), mode_debounce_s=60.0)
    modes = ["scm"] * 50 + ["ramp"] * 5 + ["scm"] * 25 + ["ramp"] * 40 + ["scm"] * 40  # cycles of 2 s
    with capture_logs() as logs:
        for i, mode in enumerate(modes):
            log.cycle(CycleRecord(t_utc=DAY0 + 2.0 * i, mode=mode, reason="none", soc=0.4), None)
    changed = events(logs, "mode_changed")
    assert [(e["was"], e["now"], e["brief_changes"]) for e in changed] == [
        ("scm", "ramp", 1),
        ("ramp", "scm", 0),
    ]
    assert changed[0]["since_utc"] == "2018-01-02T00:02:40Z"  # cycle 80, logged 60 s later


def day_arrays(records: list[CycleRecord]) -> dict[str, np.ndarray]:
    def col(name: str) -> np.ndarray:
        return np.array(
            [np.nan if getattr(r, name) is None else getattr(r, name) for r in records], dtype=float
        )

    data = {n: col(n) for n in ("t_utc", "pv_w", "load_w", "grid_w", "battery_w", "soc", "battery_cmd_w")}
    data["mode"] = np.array([r.mode for r in records], dtype=object)
    data["strategy"] = np.array([r.strategy for r in records], dtype=object)
    data["ramp_controlled"] = np.array([r.ramp_controlled for r in records])
    return data


def test_the_daily_summary_holds_the_days_energy_and_kpis_as_vrfb_ems_kpi_computes_them() -> None:
    records = synthetic_day()
    next_day = CycleRecord(t_utc=records[-1].t_utc + 2.0, pv_w=0.0, load_w=800.0, grid_w=800.0, battery_w=0.0,
                           soc=0.3, mode="scm")  # fmt: skip
    log = EventLog(Config())
    with capture_logs() as logs:
        for r in records:
            log.cycle(r, None)
        log.cycle(next_day, None)  # local midnight: the summary of the day
        [summary] = events(logs, "daily_summary")
        log.close()
    assert events(logs, "daily_summary")[-1]["complete"] is False, "the stop summarises the day so far"
    expected = telemetry_kpis(day_arrays(records), {"nameplate_w": "6740.0"})
    e = expected["energy_wh"]
    assert (
        summary["day"] == "2018-01-02" and summary["complete"] is True and summary["cycles"] == len(records)
    )
    assert summary["energy_kwh"] == {
        "pv": round(e["E_pv"] / 1000, 3), "load": round(e["E_load"] / 1000, 3),
        "grid_import": round(e["E_from_grid"] / 1000, 3), "grid_export": round(e["E_to_grid"] / 1000, 3),
        "battery_charge": round(e["E_to_battery"] / 1000, 3),
        "battery_discharge": round(e["E_from_battery"] / 1000, 3),
    }  # fmt: skip
    for k in ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU"):
        assert summary["kpis"][k] == round(expected[k], 4), k
    assert summary["steps_missing"] == e["steps_missing"] > 0  # the fault at noon
    assert summary["ramps"]["raw_pv"] == sum(r.ramp_violation for r in records)
    assert summary["faults"] == {"pv-meter": {"cycles": 18, "episodes": 1}}
    assert summary["modes_min"] == {"night-charge": 180.0, "scm": 1260.0}
    assert summary["soc"]["start"] == pytest.approx(0.3, abs=1e-3)
    assert summary["from_utc"] == "2018-01-02T00:00:00Z" and summary["to_utc"] == "2018-01-03T00:00:00Z"


def watched(records: list[CycleRecord], config: Config) -> list[CycleRecord]:
    """The records with the sliding-window verdict the control loop gives each (`SlidingWatch`)."""
    watch, loop = SlidingWatch(), Loop.from_config(config)
    out = []
    for r in records:
        got = watch.update(r.t_utc, r.grid_w, r.battery_w, r.battery_cmd_w, r.soc, r.p_charge_avail_w,
                           r.p_discharge_avail_w, nameplate_w=config.site.pv.nameplate_w,
                           limit_pct_per_min=config.setpoints.ramp_limit_pct_per_min, loop=loop)  # fmt: skip
        out.append(dataclasses.replace(r, grid_sliding_cause=got.cause, grid_sliding_event=got.new_event))
    return out


def test_the_daily_summary_counts_the_grids_sliding_window_violations_as_vrfb_ems_kpi_does() -> None:
    """The night charge starts and ends at 2700 W in one step (no ramp control in this day's records):
    two events, the controller's; their samples per cause are those `vrfb-ems kpi` counts on the rows."""
    config = Config()
    records = watched(synthetic_day(), config)
    log = EventLog(config)
    with capture_logs() as logs:
        for r in records:
            log.cycle(r, None)
        log.close()
    [summary] = events(logs, "daily_summary")
    got = summary["ramps"]["grid_sliding"]
    expected = telemetry_kpis(day_arrays(records), {"nameplate_w": "6740.0"})["ramps"]
    assert got["samples_by_cause"] == expected["causes"]["samples"]
    assert got["events_by_cause"] == expected["causes"]["events"]
    assert (got["samples"], got["events"]) == (
        expected["series"]["grid"]["sliding_window"]["samples"],
        expected["series"]["grid"]["sliding_window"]["events"],
    )
    assert got["events"] == got["events_by_cause"]["controller"] == 2 and got["samples"] >= 60
    ramp_events = events(logs, "grid_ramp_event")
    assert [e["started_utc"][11:16] for e in ramp_events] == ["02:00", "05:00"]
    assert [e["cause"] for e in ramp_events] == ["controller", "controller"]
    assert sum(e["samples"] for e in ramp_events) == got["samples"]


def test_the_day_is_the_sites_local_day(tmp_path: Any) -> None:
    base = Config()
    config = base.model_copy(update={"site": base.site.model_copy(update={"timezone": "America/New_York"})})
    log = EventLog(config)
    t = dt.datetime(2018, 1, 2, 4, 59, 58, tzinfo=dt.UTC).timestamp()  # 23:59:58 in New York
    with capture_logs() as logs:
        log.cycle(CycleRecord(t_utc=t, pv_w=0.0, load_w=500.0, battery_w=0.0, soc=0.3), None)
        log.cycle(CycleRecord(t_utc=t + 2.0, pv_w=0.0, load_w=500.0, battery_w=0.0, soc=0.3), None)
    [summary] = events(logs, "daily_summary")
    assert summary["day"] == "2018-01-01" and summary["energy_kwh"]["load"] == round(500 * 2 / 3.6e6, 3)


SPRING = dt.datetime(2026, 3, 29, 1, 0, tzinfo=dt.UTC)  # Lisbon: 01:00 WET becomes 02:00 WEST, the start


def night_charge_starts(first: dt.datetime, decided: dt.datetime, cloudy_at_first: bool = False) -> list[Any]:
    """The daemon's cycles from `first` to 02:10 WEST of the spring-forward day through the real core,
    the forecast deciding "cloudy" at `decided` (or known from the start: a persisted decision)."""
    from controller import decision as api
    from controller.timeutil import utc_offset_s

    cfg = Config.model_validate({"setpoints": {"strategy": "scm-rr-wf"}})
    sp = api.core_setpoints(cfg)
    state = api.CoreState.fresh(cfg.setpoints.moving_average_samples)
    log = EventLog(cfg)
    t, end = first.timestamp(), (SPRING + dt.timedelta(minutes=10)).timestamp()
    with capture_logs() as logs:
        while t < end:
            cloudy = True if cloudy_at_first or t >= decided.timestamp() else None
            d = api.decide(api.Measurements(pv_w=0.0, load_w=400.0, soc=0.3), state, sp,
                           t + utc_offset_s(t, cfg.site.tz), cloudy)  # fmt: skip
            state = d.state
            log.cycle(CycleRecord(t_utc=t, soc=0.3, battery_w=d.command_w, mode=d.mode.name.lower()), d)
            t += 2.0
    return events(logs, "night_charge_started")


@pytest.mark.parametrize(
    ("first", "decided", "persisted", "resumed"),
    [
        # running all night: 01:30 does not exist, the job runs at 02:00 WEST, the charge start, and the
        # core goes from waiting to charging in one cycle (before: "resumed": true)
        (SPRING - dt.timedelta(minutes=30), SPRING + dt.timedelta(seconds=4), False, False),
        (SPRING - dt.timedelta(minutes=30), SPRING, False, False),  # decided by the first cycle after the gap
        # a restart mid-charge: the persisted decision is there at the first cycle
        (SPRING + dt.timedelta(minutes=5), SPRING, True, True),
    ],
    ids=["decided-after-the-gap", "decided-at-the-gap", "restart-mid-charge"],
)
def test_resumed_says_whether_the_run_began_after_the_charge_start_not_how_the_core_got_there(
    first: dt.datetime, decided: dt.datetime, persisted: bool, resumed: bool
) -> None:
    [start] = night_charge_starts(first, decided, persisted)
    assert start["resumed"] is resumed
    assert start["at_utc"] == (max(first, decided)).strftime("%Y-%m-%dT%H:%M:%SZ")
