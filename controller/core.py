"""The decision core: one pure step function for the three strategies (SCM, SCM+RR, SCM+RR+WF).

`step` is written in the subset of Python numba compiles (`controller.jit`): the offline simulator calls it
compiled, inside its own compiled loop, a year at the 2 s period in seconds; the daemon calls the same
source once per cycle as plain Python, through `controller.decision.decide`. It does no I/O, reads no
clock and never awaits: time comes in as `t_local_s`.

Conventions, project-wide:
- battery power is AC power at the inverter terminals [W], positive = discharge, negative = charge;
- grid exchange is ``load - pv - battery`` [W], positive = import;
- a measurement that is missing or untrusted is NaN;
- `t_local_s` is the site's local wall-clock time as seconds since 1970-01-01 00:00 *local*
  (UTC seconds plus the UTC offset in force), so that `t_local_s % 86400` is the local time of day.

The setpoints and the state have named, typed fields (`SETPOINTS`, `STATE`): compiled, one-element
NumPy record arrays (cacheable by numba); in plain Python, a one-element list of an object with the same
fields as attributes (`controller.decision.plain`). The moving-average ring buffer of the paper's method
is an array of its own. `step` writes the successor state into `state` and `ring` in place, so the
simulator allocates nothing per step; `controller.decision.decide` wraps it as a pure function.

Ramp-rate control, two methods (``setpoints.ramp_control.method``):
- ``limiter`` (default): bounds the ramp of the grid exchange. The base command (SCM, or the night charge)
  defines the grid exchange it wants; each cycle the limiter moves its reference toward it by at most
  ``limiter_rate_fraction x limit`` and commands the battery so the grid follows the reference, over as
  many cycles as the event lasts, until they meet. SCM keeps ``soc_reserve`` at each end of the SOC window
  for the limiter (Marcos et al. 2014; Martins et al. 2019).
- ``paper``: the flowchart of Foles et al.: on a sample whose raw PV slope violates the limit the battery
  makes PV + battery follow the PV moving average (their Eq. 2, corrected), SCM otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from controller.curtail import FLAG_CURTAILED, lowest_exchange, no_limit, pv_limit
from controller.jit import njit
from controller.limiter_history import hist_at as _hist_at
from controller.limiter_history import hist_push as _hist_push

# --- strategies and ramp-control methods (controller.decision maps the config's names to these) ----------
STRATEGY_SCM = 0
STRATEGY_SCM_RR = 1
STRATEGY_SCM_RR_WF = 2
STRATEGY_SCM_RR_PLAN = 3  # SCM and ramp control following the planner's guidance (controller.planner)

METHOD_LIMITER = 0
METHOD_PAPER = 1

# --- modes (what the battery is doing this cycle) ----------------------------------------------------
MODE_SCM = 0  # self-consumption: cover the deficit, absorb the surplus
MODE_RAMP = 1  # ramp-rate control: the limiter holds the grid ramp, or PV + battery follows the PV average
MODE_NIGHT_CHARGE = 2  # night charge at constant power
MODE_FALLBACK = 3  # measurements missing or implausible: the configured safe command
MODE_PLAN_CHARGE = 4  # the plan's grid charge (scm-rr-plan)

# --- reasons (why the command is what it is) ---------------------------------------------------------
REASON_NONE = 0
REASON_SOC_LOW = 1  # discharge refused: SOC at or below the window's lower end
REASON_SOC_HIGH = 2  # charge refused: SOC at or above the window's upper end
REASON_POWER_LIMIT = 3  # command clipped to the available power
REASON_RAMP_INFEASIBLE = 4  # a ramp violation the SOC window does not let the battery smooth
REASON_MISSING_PV = 5
REASON_MISSING_LOAD = 6
REASON_MISSING_SOC = 7
REASON_IMPORT_CAP = 8  # the command holds (or throttles to) the grid's import cap
REASON_EXPORT_CAP = 9  # ... its export cap
REASON_SOC_TAPER = 10  # the limiter tapers the command at the ramp limit, the SOC nearing its window's edge
REASON_PLAN_HOLD = 11  # discharge refused: the plan keeps the SOC at or above its floor for dearer hours

# --- flags (bit field) ---------------------------------------------------------------------------------
FLAG_RAMP_VIOLATION = 1  # raw PV slope to the previous sample >= the limit (paper Eq. 1)
FLAG_RAMP_CONTROLLED = 2  # ... and the command, fully delivered, keeps the ramp rule (the paper's count)
FLAG_CLIPPED = 4  # the command was reduced by the SOC window or a power limit
FLAG_PV_CURTAILED = FLAG_CURTAILED  # the PV was limited to hold the exchange (controller.curtail)

# --- night-charge state machine -----------------------------------------------------------------------
NIGHT_WAITING = 0  # this night's decision is not made yet
NIGHT_ARMED = 1  # decided to charge; waiting for the start time
NIGHT_CHARGING = 2
NIGHT_DONE = 3  # charged to target, window ended, or decided not to charge

ARMED_BY_NONE = 0
ARMED_BY_FORECAST = 1
ARMED_BY_LOW_SOC = 2

NO_NIGHT = np.iinfo(np.int64).min  # `night_index` before the first cycle

GAP_PERIODS = 3.0  # a sample more than this many periods after the previous one starts afresh
AUTO_NIGHT_MARGIN = 1.15  # `power_w: auto` plans for 15 % more energy than the estimate needs
AUTO_NIGHT_STEP = 1.05  # ... and raises its power when the plan needs 5 % more

SETPOINTS = np.dtype(
    [
        ("strategy", np.int64),  # STRATEGY_*
        ("ramp_method", np.int64),  # METHOD_*
        ("nameplate_w", np.float64),  # PV nameplate [W]
        ("period_s", np.float64),  # control period [s]
        ("ramp_limit_pct_per_min", np.float64),  # [%/min of the nameplate]
        ("limiter_rate_fraction", np.float64),  # the limiter's slope as a fraction of the limit [-]
        ("ma_samples", np.int64),  # moving-average window of the paper's method [samples]
        ("soc_min", np.float64),  # the SOC window [0..1]
        ("soc_max", np.float64),
        ("soc_reserve", np.float64),  # kept from SCM at each end of the window for the limiter [0..1]
        ("charge_max_w", np.float64),  # inverter limits [W] (> 0)
        ("discharge_max_w", np.float64),
        ("night_power_w", np.float64),  # constant night-charge power [W]; NaN = auto
        ("night_ac_wh_per_soc", np.float64),  # AC energy that raises the SOC from 0 to 1 [Wh] (for auto)
        ("night_decision_s", np.float64),  # local time of day [s]
        ("night_start_s", np.float64),  # seconds after the decision time
        ("night_end_s", np.float64),  # seconds after the decision time
        ("night_target_soc", np.float64),
        ("low_soc_trigger", np.float64),  # NaN = off
        ("fallback_w", np.float64),
        ("window_s", np.float64),  # the limiter holds the ramp limit over any window this long [s]
        ("scope", np.int64),  # SCOPE_*: what the limiter bounds
        ("import_cap_w", np.float64),  # the grid's import cap [W]; NaN = none
        ("export_cap_w", np.float64),  # its export cap [W, >= 0]; NaN = none
        ("cap_margin_w", np.float64),  # aim this far inside a cap [W]
        ("taper_dis_wh_per_soc", np.float64),  # AC energy a discharge gets from one unit of SOC, low [Wh]
        ("taper_ch_wh_per_soc", np.float64),  # AC energy a charge puts in one unit of SOC, low [Wh]
        ("soc_step", np.float64),  # the SOC register's resolution [0..1] (0: exact): the taper plans
        # for a SOC up to a step below what it reads
        ("hist_commanded", np.int64),  # 1: the limiter's history is the exchange as commanded, a - cmd (a
        # simulation whose battery delivers each command within its step); 0: as metered (the real loop)
        ("curtail", np.int64),  # 1: a curtailable PV inverter is configured (controller.curtail)
        ("pv_rated_w", np.float64),  # its rated power [W]: a limit at or above it is none
        ("pv_held_tol_w", np.float64),  # the PV within this of the last limit is held at it [W]
        ("pv_feedforward", np.float64),  # limiter: the share of a PV edge's change taken to go on [0..1]
        # the plan in force (scm-rr-plan; controller.planner.follow sets these each cycle): NaN = no plan,
        # the paper's night rule instead
        ("plan_floor_soc", np.float64),  # SCM discharges no lower than this SOC [0..1]
        ("plan_charge_w", np.float64),  # the grid charge the plan asks for now [W, >= 0]
        ("plan_charge_soc", np.float64),  # ... until the SOC reaches this [0..1]
    ],
    align=True,
)

SCOPE_GRID = 0  # the limiter bounds the grid exchange (load changes smoothed too)
SCOPE_OUTPUT = 1  # ... the PV + battery output alone
TAPER_MARGIN = 1.5  # the taper plans for this much more energy than it needs
FEEDFORWARD_MAX_SHARE = 0.3
"""The limiter's lead on a PV edge is at most this share of the ramp limit over the window: a wrong guess
(the edge stops) then costs the grid less than the headroom the limiter's band leaves."""

STATE = np.dtype(
    [
        ("prev_t", np.float64),  # t_local_s of the previous valid PV sample (NaN = none)
        ("prev_pv", np.float64),
        ("ma_sum", np.float64),  # running sum of the ring buffer
        ("ma_count", np.int64),  # samples in the ring buffer
        ("ma_head", np.int64),  # index of the next slot to write
        ("ma_adds", np.int64),  # additions since the sum was last recomputed exactly
        ("night_phase", np.int64),  # NIGHT_*
        ("night_index", np.int64),  # which night (days since the epoch, counted from the decision time)
        ("night_armed_by", np.int64),  # ARMED_BY_*
        ("night_power_w", np.float64),  # this night's power under `power_w: auto` [W] (NaN = not chosen)
        ("grid_ref_w", np.float64),  # the limiter's reference [W] (NaN = none): the grid exchange, or
        # minus the PV + battery output (scope pv_output)
        ("grid_ref_t", np.float64),  # t_local_s it was set at
        ("hist_head", np.int64),  # the limiter's history in the ring: next (time, value) slot
        ("hist_count", np.int64),  # entries in it
        ("soc_est", np.float64),  # the SOC between two steps of its register, for the taper (NaN = none)
        ("soc_est_read", np.float64),  # the register's reading it started from
        ("soc_est_t", np.float64),  # t_local_s of the estimate
        ("soc_est_known", np.int64),  # 1 once a step of the register placed it (0: within half a step)
        ("pv_limit_w", np.float64),  # the PV power limit of the last cycle [W] (NaN = none)
        ("pv_trend_w", np.float64),  # the PV's change into the previous sample [W] (0: none known)
    ],
    align=True,
)

FloatArray = npt.NDArray[np.float64]
Record = np.recarray  # a one-element record array (SETPOINTS or STATE): attribute access, compiled or not


def new_setpoints() -> Record:
    """A zeroed setpoint record with no plan in force; `controller.decision.setpoint_record` fills it from
    the configuration."""
    sp = np.zeros(1, dtype=SETPOINTS).view(np.recarray)
    sp[0]["plan_floor_soc"] = np.nan
    sp[0]["plan_charge_soc"] = np.nan
    return sp


def new_state() -> Record:
    """A fresh state: no previous sample, no night decided, no limiter reference."""
    state = np.zeros(1, dtype=STATE).view(np.recarray)
    s = state[0]
    s["prev_t"] = np.nan
    s["prev_pv"] = np.nan
    s["night_phase"] = NIGHT_WAITING
    s["night_index"] = NO_NIGHT
    s["night_armed_by"] = ARMED_BY_NONE
    s["night_power_w"] = np.nan
    s["grid_ref_w"] = np.nan
    s["grid_ref_t"] = np.nan
    s["soc_est"] = np.nan
    s["soc_est_read"] = np.nan
    s["soc_est_t"] = np.nan
    s["pv_limit_w"] = np.nan
    return state


def new_ring(ma_samples: int) -> FloatArray:
    """The moving-average ring buffer of the paper's method, `ma_samples` slots."""
    return np.zeros(max(1, int(ma_samples)), dtype=np.float64)


@njit(cache=True, inline="always")
def _clip(
    cmd: float, soc: float, lo: float, hi: float, p_charge_avail: float, p_discharge_avail: float, sp: Record
) -> tuple[float, int]:
    """Bound a command by the SOC window [lo, hi] and the available power; return (command, reason).

    A NaN SOC bounds by power only (the caller decides what an unknown SOC allows).
    """
    max_dis = sp.discharge_max_w
    if p_discharge_avail == p_discharge_avail and p_discharge_avail < max_dis:  # not NaN
        max_dis = max(p_discharge_avail, 0.0)
    max_ch = sp.charge_max_w
    if p_charge_avail == p_charge_avail and p_charge_avail < max_ch:
        max_ch = max(p_charge_avail, 0.0)
    if cmd > 0.0:
        if soc <= lo:
            return 0.0, REASON_SOC_LOW
        if cmd > max_dis:
            return max_dis, REASON_POWER_LIMIT
    elif cmd < 0.0:
        if soc >= hi:
            return 0.0, REASON_SOC_HIGH
        if -cmd > max_ch:
            return -max_ch, REASON_POWER_LIMIT
    return cmd, REASON_NONE


@njit(cache=True, inline="always")
def _push_pv(pv: float, contiguous: bool, sp: Record, st: Record, ring: FloatArray) -> float:
    """Add a PV sample to the paper's moving average; return the average including this sample."""
    n = sp.ma_samples
    if not contiguous:  # first sample, or after a gap: the filter restarts from this sample
        st.ma_sum = 0.0
        st.ma_count = 0
        st.ma_head = 0
        st.ma_adds = 0
    head = st.ma_head
    count = st.ma_count
    if count == n:
        st.ma_sum -= ring[head]
    else:
        count += 1
    ring[head] = pv
    st.ma_sum += pv
    st.ma_head = head + 1 if head + 1 < n else 0
    st.ma_count = count
    adds = st.ma_adds + 1
    if adds >= n:  # refresh the running sum now and then so rounding cannot accumulate
        total = 0.0
        for i in range(count):
            total += ring[i]
        st.ma_sum = total
        adds = 0
    st.ma_adds = adds
    return float(st.ma_sum / count)


@njit(cache=True, inline="always")
def _auto_night_power(soc: float, offset_s: float, p_charge_avail: float, sp: Record) -> float:
    """`power_w: auto`: the constant power that reaches the target SOC by the window's end [W]."""
    need_wh = max(sp.night_target_soc - soc, 0.0) * sp.night_ac_wh_per_soc * AUTO_NIGHT_MARGIN
    left_s = max(sp.night_end_s - offset_s, sp.period_s)
    power = need_wh * 3600.0 / left_s
    cap = sp.charge_max_w
    if p_charge_avail == p_charge_avail and 0.0 < p_charge_avail < cap:
        cap = p_charge_avail
    return float(min(power, cap))


@njit(cache=True, inline="always")
def _night(soc: float, forecast_cloudy: int, p_charge_avail: float, t: float, sp: Record, st: Record) -> bool:
    """Advance the night-charge state machine; return True when this cycle must night-charge."""
    since = t - sp.night_decision_s
    night = int(math.floor(since / 86400.0))  # noqa: RUF046 - an int in numba too
    offset = since - night * 86400.0
    if st.night_index != night:  # a new night: decide afresh
        st.night_index = night
        st.night_phase = NIGHT_WAITING
        st.night_armed_by = ARMED_BY_NONE
        st.night_power_w = np.nan
    phase = st.night_phase
    if offset >= sp.night_end_s:
        if phase != NIGHT_WAITING:
            st.night_phase = NIGHT_DONE
        return False
    if phase == NIGHT_WAITING:
        trigger = sp.low_soc_trigger
        if trigger == trigger and soc == soc and soc < trigger:
            phase = NIGHT_ARMED
            st.night_armed_by = ARMED_BY_LOW_SOC
        elif forecast_cloudy == 1:
            phase = NIGHT_ARMED
            st.night_armed_by = ARMED_BY_FORECAST
        elif forecast_cloudy == 0:
            phase = NIGHT_DONE
    if phase == NIGHT_ARMED and offset >= sp.night_start_s:
        phase = NIGHT_CHARGING
    if phase == NIGHT_CHARGING and soc == soc and soc >= sp.night_target_soc:
        phase = NIGHT_DONE
    if phase == NIGHT_CHARGING and sp.night_power_w != sp.night_power_w:  # auto
        # Chosen at the start, then raised (never lowered) when the SOC falls behind the plan by more
        # than AUTO_NIGHT_STEP: a few steps a night at most, each ramped by the limiter.
        power = _auto_night_power(soc, offset, p_charge_avail, sp)
        if st.night_power_w != st.night_power_w or power > st.night_power_w * AUTO_NIGHT_STEP:
            st.night_power_w = power
    st.night_phase = phase
    return bool(phase == NIGHT_CHARGING)


@njit(cache=True)
def step(
    pv_w: float,
    load_w: float,
    soc: float,
    p_charge_avail_w: float,
    p_discharge_avail_w: float,
    battery_w: float,
    forecast_cloudy: int,
    t_local_s: float,
    setpoints: Record,
    state: Record,
    ring: FloatArray,
) -> tuple[float, int, int, int, float]:
    """One control decision.

    Parameters
    ----------
    pv_w : PV AC power [W], NaN (or any non-finite value) if unknown.
    load_w : building load [W] (grid import + PV + battery discharge), NaN if unknown.
    soc : battery state of charge [0..1], NaN if unknown.
    p_charge_avail_w, p_discharge_avail_w : the battery's SOC-dependent available AC power [W] (>= 0),
        NaN if the battery does not report it (the configured limits then apply alone).
    battery_w : the battery's AC power as metered now [W], + = discharge, NaN if unknown: where the
        limiter holds no reference (the first cycle, after a gap or a fallback) it starts from the grid
        exchange as it is, ``load - pv - battery_w``.
    forecast_cloudy : the forecast for the local date of the coming decision time: 1 cloudy, 0 not
        cloudy, -1 not known yet.
    t_local_s : local wall-clock time [s since 1970-01-01 local].
    setpoints : `SETPOINTS` record (one element), see `controller.decision.setpoint_record`.
    state : `STATE` record (one element) from `new_state`; updated in place to the successor state.
    ring : the paper method's moving-average buffer from `new_ring`; updated in place.

    Returns
    -------
    (battery command [W] + = discharge, MODE_*, REASON_*, FLAG_* bits, PV power limit [W], NaN = none:
    always NaN unless ``setpoints.curtail``; `controller.curtail`)
    """
    sp = setpoints[0]
    st = state[0]
    if not math.isfinite(pv_w):  # an infinity is as untrusted as a NaN
        pv_w = np.nan
    if not math.isfinite(load_w):
        load_w = np.nan
    if not math.isfinite(soc):
        soc = np.nan
    strategy = sp.strategy
    ramp_control = strategy != STRATEGY_SCM
    limiter = ramp_control and sp.ramp_method == METHOD_LIMITER
    flags = 0
    night = False
    planned = strategy == STRATEGY_SCM_RR_PLAN and sp.plan_floor_soc == sp.plan_floor_soc
    plan_charge = False
    if strategy == STRATEGY_SCM_RR_WF or strategy == STRATEGY_SCM_RR_PLAN:  # noqa: SIM109 - numba
        # the paper's rule, and scm-rr-plan's fallback: its state machine runs under a plan too, so that it
        # takes over at once when the plan lapses (a failed solve, no forecast)
        night = _night(soc, forecast_cloudy, p_charge_avail_w, t_local_s, sp, st)
    if planned:  # the plan decides the grid charge
        night = False
        plan_charge = sp.plan_charge_w > 0.0 and soc == soc and soc < sp.plan_charge_soc

    pv_ok = pv_w == pv_w
    ma = 0.0
    pv_trend_w = 0.0  # the PV's change since the previous sample [W] (0 after a gap)
    if pv_ok:
        prev_t = st.prev_t
        contiguous = prev_t == prev_t and 0.0 < t_local_s - prev_t <= GAP_PERIODS * sp.period_s
        if contiguous:
            dt_min = (t_local_s - prev_t) / 60.0
            rr = (pv_w - st.prev_pv) / sp.nameplate_w / dt_min * 100.0  # paper Eq. (1) [%/min]
            if abs(rr) >= sp.ramp_limit_pct_per_min:
                flags |= FLAG_RAMP_VIOLATION
            change = pv_w - st.prev_pv
            # an edge under way: two changes the same way; the smaller of the two is taken to go on
            if change * st.pv_trend_w > 0.0:
                pv_trend_w = change if abs(change) < abs(st.pv_trend_w) else st.pv_trend_w
            st.pv_trend_w = change
        else:
            st.pv_trend_w = 0.0
        if ramp_control and not limiter:
            ma = _push_pv(pv_w, contiguous, sp, st, ring)
        st.prev_t = t_local_s
        st.prev_pv = pv_w

    soc_min, soc_max = sp.soc_min, sp.soc_max
    lo, hi = soc_min, soc_max  # the strategy's own SOC window (SCM's, with the limiter: less the reserve)
    if soc != soc:  # nothing is known of the SOC window: the fallback, within the power limits
        st.grid_ref_w = np.nan
        cmd, _ = _clip(sp.fallback_w, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
        return cmd, MODE_FALLBACK, REASON_MISSING_SOC, flags, no_limit(st)

    if night or (plan_charge and pv_ok and load_w == load_w):
        if night:
            power = sp.night_power_w if sp.night_power_w == sp.night_power_w else st.night_power_w
            mode = MODE_NIGHT_CHARGE
        else:  # the plan's grid charge, on top of the PV surplus SCM would store anyway
            power = sp.plan_charge_w + max(pv_w - load_w, 0.0)
            mode = MODE_PLAN_CHARGE
        base, reason = _clip(-power, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
        if pv_ok and load_w == load_w:  # the night charge throttles to stay under the import cap
            base, reason = _caps(base, reason, load_w - pv_w, soc, p_charge_avail_w, p_discharge_avail_w, sp)
        if not limiter or load_w != load_w or not pv_ok:  # no grid reference to hold without meters
            st.grid_ref_w = np.nan
            if reason != REASON_NONE:
                flags |= FLAG_CLIPPED
            limit = no_limit(st)
            if pv_ok and load_w == load_w:
                limit = pv_limit(pv_w, load_w - pv_w, base, np.nan, np.nan, soc, p_charge_avail_w, sp, st)
            return base, mode, reason, flags, limit
    elif not pv_ok or load_w != load_w:
        st.grid_ref_w = np.nan
        cmd, reason = _clip(sp.fallback_w, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
        missing = REASON_MISSING_PV if not pv_ok else REASON_MISSING_LOAD
        return cmd, MODE_FALLBACK, missing, flags, no_limit(st)
    else:
        if ramp_control and not limiter:  # curtailment serves the limiter and the caps, not the paper
            cmd, mode, reason, flags = _paper(pv_w, load_w, soc, p_charge_avail_w, p_discharge_avail_w, ma,
                                              flags, sp)  # fmt: skip
            if planned and mode == MODE_SCM and cmd > 0.0 and soc <= sp.plan_floor_soc:
                cmd, reason = 0.0, REASON_PLAN_HOLD  # the plan keeps this energy for dearer hours
            return cmd, mode, reason, flags, no_limit(st)
        if limiter:  # SCM leaves the reserve at each end of the window to the limiter
            lo, hi = soc_min + sp.soc_reserve, soc_max - sp.soc_reserve
        base, reason = _clip(load_w - pv_w, soc, lo, hi, p_charge_avail_w, p_discharge_avail_w, sp)
        if planned and base > 0.0 and soc <= sp.plan_floor_soc:
            base, reason = 0.0, REASON_PLAN_HOLD  # the plan keeps this energy for dearer hours
        # the grid's caps, with the whole SOC window: the reserve is there for the grid's sake too
        base, reason = _caps(base, reason, load_w - pv_w, soc, p_charge_avail_w, p_discharge_avail_w, sp)
        mode = MODE_SCM
        if not limiter:
            if reason != REASON_NONE:
                flags |= FLAG_CLIPPED
            limit = pv_limit(pv_w, load_w - pv_w, base, np.nan, np.nan, soc, p_charge_avail_w, sp, st)
            return base, mode, reason, flags, limit

    # The limiter: what it bounds (the grid exchange, or minus the PV + battery output) is x = a - battery;
    # x follows the base command's at no more than the limiter's slope, and within the limiter's band of
    # the value metered one window before the next sample: the ramp limit over any window, as metered.
    a = load_w - pv_w if sp.scope == SCOPE_GRID else -pv_w
    # what the battery's command will meet: on a PV edge, a share of its change taken to go on for one
    # more period (feed-forward of the PV meter: a cloud's edge takes several periods to pass)
    lead_max_w = (
        FEEDFORWARD_MAX_SHARE * sp.ramp_limit_pct_per_min / 100.0 * sp.nameplate_w * sp.window_s / 60.0
    )
    lead_w = min(max(sp.pv_feedforward * pv_trend_w, -lead_max_w), lead_max_w)
    a_next = a - lead_w
    target = a - base
    x_now = a - battery_w if math.isfinite(battery_w) else np.nan
    ref = st.grid_ref_w
    elapsed = t_local_s - st.grid_ref_t
    if not (ref == ref and 0.0 < elapsed <= GAP_PERIODS * sp.period_s):
        # first cycle, or after a gap or a fallback: start from the exchange as it is now
        ref = x_now if x_now == x_now else target
        elapsed = sp.period_s
        st.hist_count = 0
        st.hist_head = 0
    if x_now == x_now and sp.hist_commanded == 0:
        _hist_push(t_local_s, x_now, st, ring)
    per_min_w = sp.limiter_rate_fraction * sp.ramp_limit_pct_per_min / 100.0 * sp.nameplate_w
    slope_w = per_min_w * elapsed / 60.0
    if target > ref + slope_w:
        ref += slope_w
    elif target < ref - slope_w:
        ref -= slope_w
    else:
        ref = target
    before = _hist_at(t_local_s + sp.period_s - sp.window_s, st, ring, sp.period_s)
    band_w = per_min_w * sp.window_s / 60.0
    if before == before:
        ref = min(max(ref, before - band_w), before + band_w)
    lowest = lowest_exchange(ref, slope_w, before, band_w)  # the least the PV may leave it (curtailment)
    cmd = base
    if ref != target:
        cmd, held = _clip(a_next - ref, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
        mode = MODE_RAMP
        reason = held
        cmd, tapered = _taper(cmd, _soc_estimate(soc, battery_w, t_local_s, sp, st), per_min_w / 60.0, sp, st)
        if tapered:
            reason = REASON_SOC_TAPER
        if held != REASON_NONE or tapered:  # the battery cannot hold the ramp fully: the reference follows it
            ref = a_next - cmd
    elif lead_w != 0.0 and mode == MODE_SCM and reason == REASON_NONE:
        # the exchange is where SCM wants it, and SCM has the power and the SOC: on a PV edge it leads too,
        # within its own window (the reserve stays the limiter's)
        cmd, _ = _clip(base - lead_w, soc, lo, hi, p_charge_avail_w, p_discharge_avail_w, sp)
    capped, cap_reason = _caps(cmd, reason, load_w - pv_w, soc, p_charge_avail_w, p_discharge_avail_w, sp)
    if capped != cmd:  # the caps come first: the contract's power over its ramp
        cmd, reason = capped, cap_reason
        ref = a - cmd
    x_cmd = a - cmd
    limit = pv_limit(pv_w, load_w - pv_w, cmd, x_cmd, lowest, soc, p_charge_avail_w, sp, st)
    if limit < pv_w:  # (never for NaN) the PV is cut: the reference is the exchange the cut leaves
        x_cmd += pv_w - limit
        ref = x_cmd
        flags |= FLAG_CURTAILED
    if sp.hist_commanded != 0:
        _hist_push(t_local_s, x_cmd, st, ring)
    if reason != REASON_NONE:
        flags |= FLAG_CLIPPED
    if flags & FLAG_RAMP_VIOLATION and (mode != MODE_RAMP or reason == REASON_NONE or flags & FLAG_CURTAILED):
        flags |= FLAG_RAMP_CONTROLLED  # the grid exchange commanded moves within the limit
    st.grid_ref_w = ref
    st.grid_ref_t = t_local_s
    return cmd, mode, reason, flags, limit


@njit(cache=True, inline="always")
def _caps(
    cmd: float,
    reason: int,
    net_w: float,
    soc: float,
    p_charge_avail: float,
    p_discharge_avail: float,
    sp: Record,
) -> tuple[float, int]:
    """Bound a command so that the grid exchange (``net_w - cmd``, ``net_w`` = load - PV) stays inside the
    import and export caps less their margin, as far as the SOC window and the power allow."""
    cap = sp.import_cap_w
    if cap == cap:
        least = net_w - max(cap - sp.cap_margin_w, 0.0)  # the least discharge (or most charge) allowed
        if cmd < least:
            held, _ = _clip(least, soc, sp.soc_min, sp.soc_max, p_charge_avail, p_discharge_avail, sp)
            if held > cmd:
                cmd, reason = held, REASON_IMPORT_CAP
    cap = sp.export_cap_w
    if cap == cap:
        most = net_w + max(cap - sp.cap_margin_w, 0.0)
        if cmd > most:
            held, _ = _clip(most, soc, sp.soc_min, sp.soc_max, p_charge_avail, p_discharge_avail, sp)
            if held < cmd:
                cmd, reason = held, REASON_EXPORT_CAP
    return cmd, reason


@njit(cache=True, inline="always")
def _soc_estimate(soc: float, battery_w: float, t: float, sp: Record, st: Record) -> float:
    """The SOC as the taper plans with it: the register's reading, placed within its step by the moment
    the register last stepped (it reads the next value at a rounding boundary, half a step away) and moved
    since by the metered power, with the energy per SOC on the side that brings the ends nearer."""
    half = 0.5 * sp.soc_step
    est, read = st.soc_est, st.soc_est_read
    elapsed = t - st.soc_est_t
    if half <= 0.0:  # an exact SOC
        est = soc
    elif not (est == est and read == read and 0.0 < elapsed <= GAP_PERIODS * sp.period_s):
        est = soc
        st.soc_est_known = 0
    elif soc < read:  # the register stepped down: the SOC has just crossed the boundary below the old value
        est = soc + half
        st.soc_est_known = 1
    elif soc > read:
        est = soc - half
        st.soc_est_known = 1
    elif battery_w == battery_w:
        per_soc = sp.taper_dis_wh_per_soc if battery_w > 0.0 else sp.taper_ch_wh_per_soc
        est -= battery_w * elapsed / 3600.0 / per_soc
        est = min(max(est, soc - half), soc + half)
    st.soc_est, st.soc_est_read, st.soc_est_t = est, soc, t
    return float(est)


@njit(cache=True, inline="always")
def _taper(cmd: float, soc: float, rate_w_per_s: float, sp: Record, st: Record) -> tuple[float, bool]:
    """Near an end of the SOC window the command is at most what can still be ramped down to 0 W at the
    limiter's rate with the energy left before that end: |P| <= sqrt(2 r E), so it tapers at the rate
    instead of stopping in one step when the SOC gets there. `soc` is `_soc_estimate`'s: the window's
    hard stop comes when the register reads its end, half a step before the end itself, and before a
    step of the register has placed the estimate it may be half a step nearer the end than it says."""
    half = 0.5 * sp.soc_step
    unsure = half if st.soc_est_known == 0 else 0.0
    if cmd > 0.0:
        left = soc - unsure - (sp.soc_min + half)
        energy_j = max(left, 0.0) * sp.taper_dis_wh_per_soc * 3600.0 / TAPER_MARGIN
        most = math.sqrt(2.0 * rate_w_per_s * energy_j)
        if cmd > most:
            return most, True
    elif cmd < 0.0:
        left = (sp.soc_max - half) - soc - unsure
        energy_j = max(left, 0.0) * sp.taper_ch_wh_per_soc * 3600.0 / TAPER_MARGIN
        most = math.sqrt(2.0 * rate_w_per_s * energy_j)
        if -cmd > most:
            return -most, True
    return cmd, False


@njit(cache=True, inline="always")
def _paper(
    pv_w: float,
    load_w: float,
    soc: float,
    p_charge_avail_w: float,
    p_discharge_avail_w: float,
    ma: float,
    flags: int,
    sp: Record,
) -> tuple[float, int, int, int]:
    """The paper's flowchart (Fig. 5): smoothing on the violating samples only, SCM otherwise."""
    soc_min, soc_max = sp.soc_min, sp.soc_max
    ramp_reason = REASON_NONE
    if flags & FLAG_RAMP_VIOLATION:
        rr_cmd = ma - pv_w  # corrected Eq. (2): PV + battery follows the moving average
        cmd, reason = _clip(rr_cmd, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
        if reason == REASON_NONE:
            return cmd, MODE_RAMP, REASON_NONE, flags | FLAG_RAMP_CONTROLLED
        if reason == REASON_POWER_LIMIT:  # smooth as much as the battery can
            return cmd, MODE_RAMP, reason, flags | FLAG_CLIPPED
        ramp_reason = REASON_RAMP_INFEASIBLE  # the SOC window forbids this direction: fall back to SCM
    cmd, reason = _clip(load_w - pv_w, soc, soc_min, soc_max, p_charge_avail_w, p_discharge_avail_w, sp)
    if reason != REASON_NONE:
        flags |= FLAG_CLIPPED
    if ramp_reason != REASON_NONE:
        reason = ramp_reason
    return cmd, MODE_SCM, reason, flags
