"""The comparison of a HIL run with the offline simulation of the same window: SOC errors (register
against register, plant truth against the simulated SOC), grid ramp violations of both, CRR, and the
run's counts. The inputs are read by `simulator.hil.run`; this computes and formats."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from config import Config, Strategy

# any 60 s (the outcome's, first), per 2 s sample, and on 60 s interval averages
HIL_RAMP_DEFINITIONS = ("sliding-window", "paper", "interval-average")
OUTCOME_DEFINITION = HIL_RAMP_DEFINITIONS[0]  # the CRR compared, and kpis.json's
AGREE_REL, AGREE_ABS = 0.15, 5  # two violation counts agree within 15 % or 5 counts, the larger

# The verdict of a run: what a run that did its job stays within.
FALLBACK_MAX_CYCLES = 5  # cycles in fallback (before any scheduled fault) a run may have ...
FALLBACK_MAX_SHARE = 0.01  # ... or this share of its cycles, the larger
SOC_MAE_MAX_PP = 0.3  # the daemon's SOC register against the simulated one (a run without faults)
ROWS_MIN_SHARE = 0.99  # telemetry rows against the cycles the run should have made


def fallback_allowed(cycles: int) -> int:
    """The fallback cycles a run of `cycles` may have and still pass."""
    return max(FALLBACK_MAX_CYCLES, int(FALLBACK_MAX_SHARE * cycles))


def verdict(r: dict[str, Any]) -> dict[str, Any]:
    """Whether a run did its job, and each reason it did not, from its comparison `r` (hil_vs_sim)."""
    problems: list[str] = []
    rows, expected = int(r.get("telemetry_rows") or 0), int(r.get("expected_cycles") or 0)
    faults_scheduled = bool(r.get("faults_at"))
    if rows == 0:
        problems.append("the daemon recorded no telemetry")
    elif rows < ROWS_MIN_SHARE * expected:
        problems.append(f"{rows} telemetry rows of the {expected} cycles the run should have made")
    judged, fallback = int(r.get("cycles_judged") or 0), int(r.get("fallback_cycles_judged") or 0)
    working = rows - int(r.get("fallback_cycles") or 0)
    if rows and working < FALLBACK_MAX_CYCLES:
        problems.append(
            f"the daemon was out of fallback for only {working} of {rows} cycles ({_faults_text(r)})"
        )
    elif fallback > fallback_allowed(judged):
        share = 100.0 * fallback / max(judged, 1)
        where = " before the first scheduled fault" if faults_scheduled else ""
        problems.append(
            f"the daemon was in fallback for {fallback} of {judged} cycles{where} ({share:.1f} %; at most "
            f"{fallback_allowed(judged)} pass): {_faults_text(r)}"
        )
    if r.get("shutdown_confirmed") is False:
        problems.append("the daemon's stop could not confirm 0 W at the inverter")
    mae, readings = r.get("soc_mae_pp"), int(r.get("soc_readings") or 0)
    if rows and (mae is None or readings < FALLBACK_MAX_CYCLES):
        problems.append(f"the daemon read the SOC in only {readings} of {rows} cycles: nothing to compare")
    elif mae is not None and not faults_scheduled and float(mae) > SOC_MAE_MAX_PP:
        problems.append(
            f"SOC mean abs error {float(mae):.3f} pp against the simulation, over {SOC_MAE_MAX_PP} pp"
        )
    return {"pass": not problems, "problems": problems}


def _faults_text(r: dict[str, Any]) -> str:
    return faults_text(r.get("fallback_faults") or {})


def faults_text(seen: dict[str, int]) -> str:
    """The faults recorded in the fallback cycles, the most frequent first."""
    if not seen:
        return "no device fault recorded"
    top = sorted(seen.items(), key=lambda kv: -kv[1])[:4]
    return "faults " + ", ".join(f"{name} x{n}" for name, n in top)


def format_verdict(v: dict[str, Any]) -> str:
    """One line: PASS, or FAIL and every reason."""
    return "verdict: PASS" if v["pass"] else "verdict: FAIL: " + "; ".join(v["problems"])


def fallback_counts(tel: dict[str, np.ndarray], judged_until_utc: float | None) -> dict[str, Any]:
    """Cycles in fallback, all and before `judged_until_utc` (the first scheduled fault; None: all of
    them), and the faults recorded in those cycles."""
    mode = tel.get("mode")
    t = tel["t_utc"]
    if mode is None:
        return {
            "fallback_cycles": 0,
            "cycles_judged": len(t),
            "fallback_cycles_judged": 0,
            "fallback_faults": {},
        }
    fallback = mode == "fallback"
    judged = np.ones(len(t), dtype=np.bool_) if judged_until_utc is None else t < judged_until_utc
    seen: dict[str, int] = {}
    for text in tel.get("faults", np.empty(0, dtype=object))[fallback]:
        for name in str(text).split(","):
            if name:
                seen[name] = seen.get(name, 0) + 1
    return {
        "fallback_cycles": int(np.count_nonzero(fallback)),
        "cycles_judged": int(np.count_nonzero(judged)),
        "fallback_cycles_judged": int(np.count_nonzero(fallback & judged)),
        "fallback_faults": seen,
    }


def counts_agree(a: int | None, b: int | None) -> bool | None:
    """Whether two violation counts agree within `AGREE_REL` or `AGREE_ABS`, whichever is larger."""
    if a is None or b is None:
        return None
    return abs(a - b) <= max(AGREE_REL * max(a, b), AGREE_ABS)


def _register(soc: Any, resolution: float) -> Any:
    """The SOC as the inverter's register reads it (rounded half up to its resolution; 0 = exact)."""
    return soc if not resolution else np.floor(np.asarray(soc) / resolution + 0.5) * resolution


def _mae_pp(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    err = np.abs(a - b) * 100.0
    if mask is not None:
        err = err[mask]
    return _round(float(err.mean())) if err.size else None


@dataclass(frozen=True)
class RunRecord:
    """What a HIL run left in its folder, as read back: the daemon's telemetry (``t_utc``, ``soc``, ...),
    its KPIs per ramp definition, the plant's truth log (``t_utc``, ``soc``; None without one) and the
    daemon's run summary (cycles, overruns, faults)."""

    telemetry: dict[str, np.ndarray]
    kpis: dict[str, dict[str, Any]]
    truth: dict[str, np.ndarray] | None
    summary: dict[str, Any]


@dataclass(frozen=True)
class Simulated:
    """The offline simulation of the same window: its SOC per step (from ``t0_utc``, one period apart),
    its end SOC, its KPIs per ramp definition and the SOC register's resolution of the simulated
    inverter (0: exact)."""

    soc: np.ndarray
    soc_end: float
    kpis: dict[str, dict[str, Any]]
    t0_utc: float
    period_s: float
    soc_resolution: float


def resting_levels(cfg: Config, strategy: Strategy) -> list[float]:
    """The SOC levels where a run rests (the limits, and with the limiter the reserve's edges): there both
    runs agree by construction, so the errors are also given off them."""
    b, rc = cfg.battery, cfg.setpoints.ramp_control
    levels = [b.soc_min, b.soc_max]
    if rc.method == "limiter" and strategy != Strategy.SCM:
        levels += [b.soc_min + rc.soc_reserve, b.soc_max - rc.soc_reserve]
    return levels


def hil_vs_sim(
    run: RunRecord,
    sim: Simulated,
    rests: list[float],
    expected_cycles: int,
    judged_until_utc: float | None = None,
) -> dict[str, Any]:
    """The comparison: the daemon's SOC (the register) against the simulated SOC as that register would
    read it; the plant's true SOC against the simulated SOC itself; grid violations and CRR of both; the
    cycles in fallback (those before `judged_until_utc`, the first scheduled fault, are judged)."""
    tel = run.telemetry
    sim_soc = np.asarray(sim.soc)
    register = _register(sim_soc, sim.soc_resolution)
    idx = np.rint((tel["t_utc"] - sim.t0_utc) / sim.period_s).astype(np.int64)
    ok = (idx >= 0) & (idx < len(sim_soc)) & np.isfinite(tel["soc"])
    tel_soc, at = tel["soc"][ok], idx[ok]
    parked = np.zeros(len(sim_soc), dtype=np.bool_)
    for level in rests:
        parked |= np.abs(sim_soc - level) <= 0.01
    truth = run.truth
    truth_mae = truth_moving = None
    if truth is not None:
        t_idx = np.rint((truth["t_utc"] - sim.t0_utc) / sim.period_s).astype(np.int64)
        t_ok = (t_idx >= 0) & (t_idx < len(sim_soc))
        truth_soc, t_at = truth["soc"][t_ok], t_idx[t_ok]
        truth_mae = _mae_pp(truth_soc, sim_soc[t_at])
        truth_moving = _mae_pp(truth_soc, sim_soc[t_at], ~parked[t_at])

    summary = run.summary
    hil_kpis, sim_kpis = run.kpis, sim.kpis
    grid_hil = {d: (hil_kpis[d].get("ramps") or {}).get("grid_violations") for d in HIL_RAMP_DEFINITIONS}
    grid_sim = {d: (sim_kpis[d].get("ramps") or {}).get("grid_violations") for d in HIL_RAMP_DEFINITIONS}
    crr_hil, crr_sim = hil_kpis[OUTCOME_DEFINITION].get("CRR"), sim_kpis[OUTCOME_DEFINITION].get("CRR")
    events_hil, events_sim = (
        _sliding_events(hil_kpis[OUTCOME_DEFINITION]),
        _sliding_events(sim_kpis[OUTCOME_DEFINITION]),
    )
    rows = len(tel["t_utc"])
    return {
        "cycles": int(summary.get("cycles", rows)),
        "telemetry_rows": rows,
        "telemetry_rows_equal_cycles": rows == int(summary.get("cycles", -1)),
        "expected_cycles": expected_cycles,
        "overruns": int(summary.get("overruns", int(np.count_nonzero(tel.get("overrun", np.zeros(0)))))),
        "soc_readings": int(at.size),
        "soc_mae_pp": _mae_pp(tel_soc, register[at]),
        "soc_mae_pp_off_limits": _mae_pp(tel_soc, register[at], ~parked[at]),
        "soc_max_abs_pp": _round(float(np.max(np.abs(tel_soc - register[at])) * 100.0)) if at.size else None,
        "soc_mae_pp_plant_truth": truth_mae,
        "soc_mae_pp_plant_truth_off_limits": truth_moving,
        "steps_off_limits": int(np.count_nonzero(~parked)),
        "soc_min_plant_truth": _round(float(truth["soc"].min())) if truth is not None else None,
        "soc_end_hil": _round(float(tel_soc[-1])) if tel_soc.size else None,
        "soc_end_plant_truth": _round(float(truth["soc"][-1])) if truth is not None else None,
        "soc_end_sim": _round(float(sim.soc_end)),
        "soc_end_sim_register": _round(float(_register(sim.soc_end, sim.soc_resolution))),
        "grid_violations_hil": grid_hil,
        "grid_violations_sim": grid_sim,
        "grid_violations_agree": {d: counts_agree(grid_hil[d], grid_sim[d]) for d in HIL_RAMP_DEFINITIONS},
        "grid_sliding_events_hil": events_hil,
        "grid_sliding_events_sim": events_sim,
        "grid_sliding_events_agree": counts_agree(events_hil, events_sim),
        "grid_causes_hil": (hil_kpis[OUTCOME_DEFINITION].get("ramps") or {}).get("causes"),
        "grid_causes_sim": (sim_kpis[OUTCOME_DEFINITION].get("ramps") or {}).get("causes"),
        "crr_hil": crr_hil,
        "crr_sim": crr_sim,
        "crr_diff_pp": None if crr_hil is None or crr_sim is None else _round(100.0 * abs(crr_hil - crr_sim)),
        "ramps_hil": {d: hil_kpis[d].get("ramps") for d in HIL_RAMP_DEFINITIONS},
        "ramps_sim": {d: sim_kpis[d].get("ramps") for d in HIL_RAMP_DEFINITIONS},
        "faults": summary.get("faults", {}),
        "shutdown_confirmed": summary.get("shutdown_confirmed"),
        **fallback_counts(tel, judged_until_utc),
        **energy_counters_vs_telemetry(
            summary.get("energy_j"), hil_kpis[OUTCOME_DEFINITION].get("energy_wh") or {}
        ),
    }


def _sliding_events(k: dict[str, Any]) -> int | None:
    """The grid's sliding-window violation events of a kpis.json entry."""
    grid = (((k.get("ramps") or {}).get("series")) or {}).get("grid")
    return None if not grid else int(grid["sliding_window"]["events"])


# The daemon's energy counters (vrfb_ems_energy_joules_total{flow}) and the telemetry's energy totals.
_COUNTER_FLOWS = {"pv": "E_pv", "load": "E_load", "grid_import": "E_from_grid", "grid_export": "E_to_grid",
                  "battery_charge": "E_to_battery", "battery_discharge": "E_from_battery"}  # fmt: skip


def energy_counters_vs_telemetry(
    energy_j: dict[str, float] | None, energy_wh: dict[str, Any]
) -> dict[str, Any]:
    """The daemon's energy counters at its stop (run-summary.json) against the telemetry's energy totals
    (`vrfb-ems kpi`) per flow [kWh], and the largest relative difference of a flow [-]. The counters count
    a cycle once the next one has started, so they lack the last cycle's step: one step of a run."""
    if not energy_j:
        return {
            "energy_counters_kwh": None,
            "energy_telemetry_kwh": None,
            "energy_counters_max_rel_diff": None,
        }
    counters = {flow: float(energy_j.get(flow, 0.0)) / 3.6e6 for flow in _COUNTER_FLOWS}
    telemetry = {flow: float(energy_wh.get(name) or 0.0) / 1000.0 for flow, name in _COUNTER_FLOWS.items()}
    diffs = [abs(counters[f] - telemetry[f]) / telemetry[f] for f in _COUNTER_FLOWS if telemetry[f] > 0.01]
    return {
        "energy_counters_kwh": {f: round(v, 4) for f, v in counters.items()},
        "energy_telemetry_kwh": {f: round(v, 4) for f, v in telemetry.items()},
        "energy_counters_max_rel_diff": round(max(diffs), 6) if diffs else None,
    }


def simulated_site(cfg: Config, units_out: set[str]) -> tuple[Config, dict[str, float]]:
    """The configuration the offline simulation of a several-inverter site runs: the battery's limits
    within the sum of the ratings of the units that stay in service (with `units_out` out); the limits
    used [W]. With N+1 ratings (any one unit out, the others still carry the battery's limits) it is the
    site's own configuration, and the comparison is fair before and after the fault alike."""
    bat = cfg.battery
    units = cfg.devices.inverters()
    kept = [u.limits_w(bat, len(units)) for u in units if str(u.name) not in units_out]
    charge = min(bat.charge_power_max_w, math.fsum(c for c, _ in kept))
    discharge = min(bat.discharge_power_max_w, math.fsum(d for _, d in kept))
    limits = {"charge_w": charge, "discharge_w": discharge}
    if (charge, discharge) == (bat.charge_power_max_w, bat.discharge_power_max_w):
        return cfg, limits
    if charge <= 0.0 or discharge <= 0.0:
        return cfg, limits  # no unit left on a side: nothing the simulation could follow
    battery = bat.model_copy(update={"charge_power_max_w": charge, "discharge_power_max_w": discharge})
    return cfg.model_copy(update={"battery": battery}), limits


UNIT_TOLERANCE_W = 1.0  # the setpoint register's resolution


def unit_limits_report(
    truth: dict[str, np.ndarray] | None, cfg: Config, units_out: set[str]
) -> dict[str, dict[str, Any]]:
    """Per inverter unit, from the plant's truth log: the range of its setpoints and of its AC power [W]
    against its limits, and whether it stayed within them (a unit's power includes its share of the
    standby draw). Empty for a one-inverter site or without a truth log."""
    units = cfg.devices.inverters()
    if truth is None or len(units) < 2:
        return {}
    standby = cfg.battery.standby_w / len(units)
    out: dict[str, dict[str, Any]] = {}
    for u in units:
        name = str(u.name)
        setpoint, power = truth.get(f"{name}:setpoint_w"), truth.get(f"{name}:battery_w")
        if setpoint is None or power is None or not setpoint.size:
            continue
        charge, discharge = u.limits_w(cfg.battery, len(units))
        lo, hi = -charge - UNIT_TOLERANCE_W, discharge + UNIT_TOLERANCE_W
        out[name] = {
            "charge_limit_w": charge,
            "discharge_limit_w": discharge,
            "setpoint_min_w": _round(float(np.nanmin(setpoint))),
            "setpoint_max_w": _round(float(np.nanmax(setpoint))),
            "power_min_w": _round(float(np.nanmin(power))),
            "power_max_w": _round(float(np.nanmax(power))),
            "within_limits": bool(
                np.nanmin(setpoint) >= lo and np.nanmax(setpoint) <= hi
                and np.nanmin(power) >= lo - standby and np.nanmax(power) <= hi
            ),
            "faulted": name in units_out,
        }  # fmt: skip
    return out


def fault_started_counts(log_lines: list[str]) -> dict[str, int]:
    """How often each fault was logged as started, from the daemon's JSON log lines."""
    counts: dict[str, int] = {}
    for line in log_lines:
        if '"fault_started"' not in line:
            continue
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict) and event.get("event") == "fault_started":
            name = str(event.get("fault"))
            counts[name] = counts.get(name, 0) + 1
    return counts


def _round(x: float) -> float:
    return round(x, 4) if math.isfinite(x) else x


def _num(x: Any, unit: str = "", digits: int = 4) -> str:
    """A figure for a human-readable line: "n/a" for a value there is none of (never "None")."""
    return "n/a" if x is None else f"{round(float(x), digits):g}{unit}"


def format_result(r: dict[str, Any]) -> str:
    def pct(x: Any) -> str:
        return "n/a" if x is None else f"{100.0 * float(x):.1f} %"

    hil, sim = r["grid_violations_hil"], r["grid_violations_sim"]
    return "\n".join(
        [
            f"HIL {r['strategy']} ({r['clock']} clock) from {r['start']} for {r['hours']:g} h: "
            f"{r['cycles']} cycles, {r['telemetry_rows']} telemetry rows, {r['overruns']} overruns, "
            f"{r['wall_s']:.1f} s wall",
            f"SOC vs simulation: mean abs error {_num(r['soc_mae_pp'], ' pp')} (register vs register) "
            f"(plant truth {_num(r['soc_mae_pp_plant_truth'], ' pp')}; off the limits "
            f"{_num(r['soc_mae_pp_off_limits'], ' pp')}), "
            f"max {_num(r['soc_max_abs_pp'], ' pp')}; end SOC: plant {pct(r['soc_end_plant_truth'])} "
            f"(register {pct(r['soc_end_hil'])}), simulation {pct(r['soc_end_sim'])} "
            f"(register {pct(r['soc_end_sim_register'])})",
            f"grid ramp violations, HIL vs simulation: any 60 s {_num(hil['sliding-window'])} vs "
            f"{_num(sim['sliding-window'])} samples ({_num(r.get('grid_sliding_events_hil'))} vs "
            f"{_num(r.get('grid_sliding_events_sim'))} events), per sample {_num(hil['paper'])} vs "
            f"{_num(sim['paper'])}, 60 s interval averages {_num(hil['interval-average'])} vs "
            f"{_num(sim['interval-average'])}",
            _causes_line(r),
            f"fallback: {r.get('fallback_cycles', 0)} of {r['cycles']} cycles",
            f"CRR (raw-PV violations the grid did not see): HIL {pct(r['crr_hil'])}, "
            f"simulation {pct(r['crr_sim'])}",
            *_unit_lines(r),
            _energy_line(r),
        ]
    )


def _causes_line(r: dict[str, Any]) -> str:
    hil, sim = r.get("grid_causes_hil"), r.get("grid_causes_sim")
    if not hil or not sim:
        return "grid violations by cause: n/a"
    parts = ", ".join(f"{c} {hil['samples'][c]} vs {sim['samples'][c]}" for c in hil["samples"])
    return f"grid violations (any 60 s) by cause, HIL vs simulation: {parts}"


def _unit_lines(r: dict[str, Any]) -> list[str]:
    """The inverter units' lines of a several-inverter run: setpoint ranges, limits, faults logged."""
    units = r.get("units")
    if not units and not r.get("faults_at"):
        return []
    parts = [
        f"{name} {u['setpoint_min_w']:g}..{u['setpoint_max_w']:g} W of -{u['charge_limit_w']:g}.."
        f"{u['discharge_limit_w']:g}{' (faulted)' if u['faulted'] else ''}"
        for name, u in (units or {}).items()
    ]
    within = all(u["within_limits"] for u in (units or {}).values())
    started = ", ".join(f"{k} x{v}" for k, v in (r.get("fault_started") or {}).items()) or "none"
    limits = r.get("sim_limits_w") or {}
    return [
        f"units (plant truth): {'; '.join(parts) or 'n/a'}; {'all within' if within else 'NOT all within'} "
        "their limits",
        f"faults scheduled {', '.join(r.get('faults_at') or []) or 'none'}; fault_started logged: {started}; "
        f"simulated with the limits -{limits.get('charge_w', 0):g}..{limits.get('discharge_w', 0):g} W",
    ]


def _energy_line(r: dict[str, Any]) -> str:
    counters, diff = r.get("energy_counters_kwh"), r.get("energy_counters_max_rel_diff")
    if not counters:
        return "energy counters: not in the daemon's run summary"
    flows = ", ".join(f"{flow} {kwh:.3f}" for flow, kwh in counters.items())
    shown = "n/a" if diff is None else f"{100.0 * diff:.3f} %"
    return f"energy counters [kWh]: {flows}; largest difference from the telemetry {shown}"
