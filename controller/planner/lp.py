"""The planner's LP: from forecasts, prices and limits (`PlanInputs`) to a plan table (`Plan`), with HiGHS.

Pure apart from HiGHS and a monotonic clock for the deadline; the model, its equations and the choices
are in docs/planner.md. Units inside the LP: kW, kWh, EUR, SOC 0..1; outside it: W.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Final

import highspy
import numpy as np
import numpy.typing as npt

from controller.planner.curve import Segments, nominal_wh_per_soc
from controller.planner.errors import PlanError
from controller.planner.plan import Plan, PlanInputs

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

CAP_PENALTY_EUR_PER_KWH: Final = 1000.0
"""Cost of grid energy beyond an import or export cap [EUR/kWh]. The order of what the plan gives up
first: the economics, then the ramp reserve (`SOC_PENALTY_EUR`), then a cap: a cap is exceeded only when
nothing can hold it (a load above the import cap with the battery at soc_min)."""
SOC_PENALTY_EUR: Final = 50.0
"""Cost per unit of SOC outside the window less the reserve, per step [EUR]: 0.5 EUR per step 1 % outside,
more than the 0.78 kWh of 1 % earns below 0.64 EUR/kWh, so the reserve is not spent for money; a plan that
starts outside returns at once, unless only a cap's excess would bring it back."""
TIE_EUR_PER_KWH: Final = 1e-4
"""Tie-breaks, tiny costs per kWh: 1x on grid import and export, 2x on curtailment, 3x on battery charge
and discharge. Among equal plans: the one that exchanges less, then curtails, and never one that burns
surplus PV in the battery's losses (charging and discharging at once, or a segment out of order), which
would cost more than curtailing it (docs/planner.md)."""
HIGHS_OPTIONS: Final[dict[str, bool | int | float | str]] = {
    "output_flag": False,
    "threads": 1,  # the daemon's 2 s loop keeps the other core
    "primal_feasibility_tolerance": 1e-9,  # the balance holds to 1e-6 W
    "simplex_strategy": 4,  # primal simplex, and no presolve: measured fastest on these problems
    "presolve": "off",  # (benchmarks/planner_solve.py)
    "mip_rel_gap": 1e-4,  # only where binaries are added (docs/planner.md)
    "mip_abs_gap": 1e-3,  # [EUR]: a tenth of a cent over the horizon
}
RETRY_OPTIONS: Final[dict[str, bool | int | float | str]] = {"simplex_strategy": 1, "presolve": "on"}
"""A solve that ends neither optimal nor out of time is run again once with these (dual simplex, presolve:
HiGHS's defaults)."""
MILP_SHARE: Final = 0.8
"""The share of the time left that a solve with binaries gets; at its end the best plan found is used,
its gap stated (it always has one: it starts from the plan of the LP with export prices cut to import)."""
FLOW_TOLERANCE_W: Final = 1.0
"""Two flows of one step both above this [W] are simultaneous (charge and discharge, import and export)."""


@dataclass(frozen=True)
class _Layout:
    """Column offsets of the LP: blocks of T (or T x segments) columns."""

    t: int
    kc: int
    kd: int

    @property
    def charge(self) -> int:
        return 0

    @property
    def discharge(self) -> int:
        return self.t * self.kc

    def block(self, i: int) -> int:
        """Start of the i-th block of T columns after the segments: 0 import, 1 import over the cap,
        2 export, 3 export over the cap, 4 curtailment, 5 SOC, 6 SOC below the window, 7 above it."""
        return self.t * (self.kc + self.kd) + i * self.t

    @property
    def n(self) -> int:
        return self.block(8)


def solve(inputs: PlanInputs, deadline_s: float) -> Plan:
    """The cost-optimal plan for `inputs`, built and solved within `deadline_s` seconds.

    Raises PlanError (one line) for inputs that are not `PlanInputs`, a deadline that passes, or a solver
    that ends without an optimal plan.
    """
    started = time.perf_counter()
    if not isinstance(inputs, PlanInputs):
        raise PlanError(f"plan inputs: expected PlanInputs, got {type(inputs).__name__}")
    if isinstance(deadline_s, bool) or not isinstance(deadline_s, int | float) or not deadline_s > 0:
        raise PlanError(f"planner: the deadline must be a number of seconds > 0, got {deadline_s!r}")
    problem = _Problem(inputs)
    battery, grid = problem.needs_binaries()
    for _ in range(3):
        x = problem.run(battery, grid, started, deadline_s)
        both_battery, both_grid = problem.inexact_steps(x)
        if both_battery <= battery and both_grid <= grid:
            break
        battery, grid = battery | both_battery, grid | both_grid  # flows no inverter or meter can follow
    else:
        battery = grid = set(range(inputs.steps))
        x = problem.run(battery, grid, started, deadline_s)
    binary = battery | grid
    return problem.plan(x, time.perf_counter() - started, len(binary))


class _Problem:
    """The LP's matrices for one `PlanInputs`, and the plan from a solution."""

    def __init__(self, inputs: PlanInputs) -> None:
        self.inputs = q = inputs
        self.cs: Segments = q.curve.charge_segments(q.charge_power_max_w)
        self.ds: Segments = q.curve.discharge_segments(q.discharge_power_max_w)
        t, kc, kd = q.steps, self.cs.width_w.size, self.ds.width_w.size
        self.lay = lay = _Layout(t, kc, kd)
        dt_h = q.step_s / 3600.0
        e_nom_kwh = nominal_wh_per_soc(q.capacity_wh, q.capacity_soc_span) / 1000.0
        lo_soc, hi_soc = q.window
        steps = np.arange(t)
        inf = highspy.kHighsInf

        # columns: bounds and costs
        lower = np.zeros(lay.n)
        upper = np.full(lay.n, inf)
        cost = np.zeros(lay.n)
        upper[lay.charge : lay.discharge] = np.tile(self.cs.width_w / 1000.0, t)
        upper[lay.discharge : lay.block(0)] = np.tile(self.ds.width_w / 1000.0, t)
        # paid to import: the battery does not discharge (that would displace paid-for import), so it cannot
        # burn energy by charging and discharging at once either (docs/planner.md)
        paid = np.flatnonzero(q.import_price < 0)
        upper[(lay.discharge + paid[:, None] * kd + np.arange(kd)[None, :]).ravel()] = 0.0
        imp, exp_ = q.import_price * dt_h, q.export_price * dt_h
        tie = TIE_EUR_PER_KWH * dt_h
        cost[lay.charge : lay.block(0)] = q.throughput_eur_per_kwh * dt_h + 3 * tie
        cap_penalty = CAP_PENALTY_EUR_PER_KWH * dt_h
        b = lay.block
        if q.import_cap_w is not None:
            upper[b(0) : b(1)] = q.import_cap_w / 1000.0
        else:
            upper[b(1) : b(2)] = 0.0
        if q.export_cap_w is not None:
            upper[b(2) : b(3)] = q.export_cap_w / 1000.0
        else:
            upper[b(3) : b(4)] = 0.0
        # paid to import and not paid to export: the surplus (PV alone: the battery does not discharge) is
        # curtailed rather than exported, at no loss; no import-or-export binary is needed there
        self.no_export = (q.import_price < 0) & (q.export_price <= 0)
        for i in (2, 3):
            upper[b(i) + np.flatnonzero(self.no_export)] = 0.0
        cost[b(0) : b(1)] = imp + tie
        cost[b(1) : b(2)] = imp + tie + cap_penalty
        cost[b(2) : b(3)] = -exp_ + tie
        cost[b(3) : b(4)] = -exp_ + tie + cap_penalty
        upper[b(4) : b(5)] = q.pv_w / 1000.0
        cost[b(4) : b(5)] = 2 * tie
        # SOC: the battery's window is hard (widened to hold a SOC that starts outside it); the window less
        # the ramp reserve is soft (rows below), so the plan leaves the reserve alone unless it must
        lower[b(5) : b(6)] = min(q.soc_min, q.soc_now)
        upper[b(5) : b(6)] = max(q.soc_max, q.soc_now)
        cost[b(6) : b(8)] = SOC_PENALTY_EUR
        # the energy left at the end, valued at the mean import price over the horizon (docs/planner.md)
        self.terminal_eur_per_soc = (
            max(float(q.import_price.mean()), 0.0) * e_nom_kwh * float(self.ds.efficiency[0])
        )
        cost[b(5) + t - 1] -= self.terminal_eur_per_soc

        # rows: balance (T), SOC dynamics (T), window low (T), window high (T)
        rows, cols, vals = [], [], []

        def put(r: IntArray, c: IntArray, v: FloatArray | float) -> None:
            rows.append(r)
            cols.append(c)
            vals.append(np.broadcast_to(np.asarray(v, dtype=np.float64), r.shape))

        seg_c = lay.charge + (steps[:, None] * kc + np.arange(kc)[None, :])
        seg_d = lay.discharge + (steps[:, None] * kd + np.arange(kd)[None, :])
        step_c = np.repeat(steps, kc)
        step_d = np.repeat(steps, kd)
        # balance_t: g+ + g+over - g- - g-over + sum d - sum c - u = load + standby - pv   [kW]
        put(steps, b(0) + steps, 1.0)
        put(steps, b(1) + steps, 1.0)
        put(steps, b(2) + steps, -1.0)
        put(steps, b(3) + steps, -1.0)
        put(step_d, seg_d.ravel(), 1.0)
        put(step_c, seg_c.ravel(), -1.0)
        put(steps, b(4) + steps, -1.0)
        self.net_kw = (q.load_w + q.standby_w - q.pv_w) / 1000.0
        # soc_t: s_t - s_{t-1} - sum a_k c_tk + sum b_k d_tk = 0 (s_{-1} = soc_now, on the right)
        a = self.cs.efficiency * dt_h / e_nom_kwh
        bd = dt_h / (self.ds.efficiency * e_nom_kwh)
        put(t + steps, b(5) + steps, 1.0)
        put(t + steps[1:], b(5) + steps[:-1], -1.0)
        put(t + step_c, seg_c.ravel(), np.tile(-a, t))
        put(t + step_d, seg_d.ravel(), np.tile(bd, t))
        # window: s_t + below_t >= lo ; s_t - above_t <= hi
        put(2 * t + steps, b(5) + steps, 1.0)
        put(2 * t + steps, b(6) + steps, 1.0)
        put(3 * t + steps, b(5) + steps, 1.0)
        put(3 * t + steps, b(7) + steps, -1.0)
        row_lo = np.concatenate([self.net_kw, np.zeros(t), np.full(t, lo_soc), np.full(t, -inf)])
        row_hi = np.concatenate([self.net_kw, np.zeros(t), np.full(t, inf), np.full(t, hi_soc)])
        row_lo[t] = row_hi[t] = q.soc_now  # s_0 - sum a c + sum b d = soc_now
        self.rows, self.cols, self.vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        self.lower, self.upper, self.cost = lower, upper, cost
        self.row_lo, self.row_hi = row_lo, row_hi
        self.seg_c, self.seg_d = seg_c, seg_d
        self.mip_gap: float | None = None  # set by `run` when a solve with binaries ends at its time limit

    def needs_binaries(self) -> tuple[set[int], set[int]]:
        """(battery, grid): the steps where the LP could gain by flows no inverter or meter gives: exporting
        pays more than importing costs, and does pay (docs/planner.md); none for the battery (see the
        bounds)."""
        q = self.inputs
        return set(), set(np.flatnonzero((q.export_price > q.import_price) & ~self.no_export).tolist())

    def run(self, battery: set[int], grid: set[int], started: float, deadline_s: float) -> FloatArray:
        """Solve, with an exclusivity binary at each step of `battery` (charge or discharge) and of `grid`
        (import or export); the column values."""
        lay, inf, b = self.lay, highspy.kHighsInf, self.lay.block
        rows, cols, vals = [self.rows], [self.cols], [self.vals]
        row_lo, row_hi = [self.row_lo], [self.row_hi]
        n_rows, n_cols = self.row_lo.size, lay.n
        q = self.inputs
        charge_max = self.cs.power_max_w / 1000.0
        discharge_max = self.ds.power_max_w / 1000.0
        added: list[tuple[list[int], list[float], float, float]] = []
        for t in sorted(battery):  # z = 1: may charge; z = 0: may discharge
            z = n_cols
            n_cols += 1
            added.append(([*self.seg_c[t].tolist(), z], [1.0] * lay.kc + [-charge_max], -inf, 0.0))
            added.append(
                ([*self.seg_d[t].tolist(), z], [1.0] * lay.kd + [discharge_max], -inf, discharge_max)
            )
        for t in sorted(grid):  # z = 1: may import; z = 0: may export
            z = n_cols
            n_cols += 1
            big_import = (q.load_w[t] + q.standby_w) / 1000.0 + charge_max + 1.0  # PV curtailed at most
            big_export = q.pv_w[t] / 1000.0 + discharge_max + 1.0
            added.append(([b(0) + t, b(1) + t, z], [1.0, 1.0, -big_import], -inf, 0.0))
            added.append(([b(2) + t, b(3) + t, z], [1.0, 1.0, big_export], -inf, big_export))
        for c, v, lo, hi in added:
            rows.append(np.full(len(c), n_rows))
            cols.append(np.array(c))
            vals.append(np.array(v))
            row_lo.append(np.array([lo]))
            row_hi.append(np.array([hi]))
            n_rows += 1
        n_int = n_cols - lay.n
        lower = np.concatenate([self.lower, np.zeros(n_int)])
        upper = np.concatenate([self.upper, np.ones(n_int)])
        cost = np.concatenate([self.cost, np.zeros(n_int)])
        all_rows, all_cols = np.concatenate(rows), np.concatenate(cols)
        all_vals = np.concatenate(vals)
        order = np.lexsort((all_rows, all_cols))
        lp = highspy.HighsLp()
        lp.num_col_ = n_cols
        lp.num_row_ = n_rows
        lp.col_cost_ = cost
        lp.col_lower_ = lower
        lp.col_upper_ = upper
        lp.row_lower_ = np.concatenate(row_lo)
        lp.row_upper_ = np.concatenate(row_hi)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = np.concatenate(
            [[0], np.cumsum(np.bincount(all_cols, minlength=n_cols))]
        ).astype(np.int32)
        lp.a_matrix_.index_ = all_rows[order].astype(np.int32)
        lp.a_matrix_.value_ = all_vals[order]
        if n_cols > lay.n:
            kinds = [highspy.HighsVarType.kContinuous] * lay.n + [highspy.HighsVarType.kInteger] * (
                n_cols - lay.n
            )
            lp.integrality_ = kinds
        h = highspy.Highs()  # type: ignore[no-untyped-call]
        for option, value in HIGHS_OPTIONS.items():
            h.setOptionValue(option, value)
        if h.passModel(lp) != highspy.HighsStatus.kOk:
            raise PlanError("planner: HiGHS refused the model")
        if n_int:  # a feasible start: the MILP then always has a plan to give at its time limit
            left = deadline_s - (time.perf_counter() - started)
            start = self._start(battery, grid, max(left, 1e-3))
            if start is not None:
                sol = highspy.HighsSolution()
                sol.col_value = start
                sol.value_valid = True
                h.setSolution(sol)
        left = deadline_s - (time.perf_counter() - started)
        if left <= 0:
            raise PlanError(f"planner: the deadline of {deadline_s:g} s passed before the solve")
        h.setOptionValue("time_limit", float(left) * (MILP_SHARE if n_int else 1.0))
        h.run()
        status = h.getModelStatus()
        if status not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kTimeLimit):
            # the fast settings' primal simplex without presolve ends "unknown" on a few short, degenerate
            # horizons (the last hours of a backtest): once more with HiGHS's own defaults
            left = deadline_s - (time.perf_counter() - started)
            if left > 0:
                for option, value in RETRY_OPTIONS.items():
                    h.setOptionValue(option, value)
                h.setOptionValue("time_limit", float(left) * (MILP_SHARE if n_int else 1.0))
                h.clearSolver()
                h.run()
                status = h.getModelStatus()
        self.mip_gap = None
        info = h.getInfo()
        feasible = info.primal_solution_status == int(highspy.SolutionStatus.kSolutionStatusFeasible)
        if n_int and status == highspy.HighsModelStatus.kTimeLimit and feasible:
            if time.perf_counter() - started > deadline_s:
                raise PlanError(f"planner: the deadline of {deadline_s:g} s passed during the solve")
            # the best plan found in time, and how far from optimal it may be
            self.mip_gap = float(info.mip_gap)
            return np.asarray(h.getSolution().col_value, dtype=np.float64)[: lay.n]
        if status == highspy.HighsModelStatus.kTimeLimit:
            raise PlanError(f"planner: the deadline of {deadline_s:g} s passed during the solve")
        if status != highspy.HighsModelStatus.kOptimal:
            raise PlanError(f"planner: no optimal plan (HiGHS: {h.modelStatusToString(status)})")
        if time.perf_counter() - started > deadline_s:
            raise PlanError(f"planner: the deadline of {deadline_s:g} s passed during the solve")
        return np.asarray(h.getSolution().col_value, dtype=np.float64)[: lay.n]

    def _start(self, battery: set[int], grid: set[int], left: float) -> FloatArray | None:
        """A feasible start for the MILP: the LP with each export price cut to its step's import price
        (convex, so no binaries), and the directions it chose."""
        q, lay, b = self.inputs, self.lay, self.lay.block
        cost = self.cost.copy()
        dt_h = q.step_s / 3600.0
        tie = TIE_EUR_PER_KWH * dt_h
        cut = np.minimum(q.export_price, q.import_price) * dt_h
        cost[b(2) : b(3)] = -cut + tie
        cost[b(3) : b(4)] = -cut + tie + CAP_PENALTY_EUR_PER_KWH * dt_h
        order = np.lexsort((self.rows, self.cols))
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = lay.n, self.row_lo.size
        lp.col_cost_, lp.col_lower_, lp.col_upper_ = cost, self.lower, self.upper
        lp.row_lower_, lp.row_upper_ = self.row_lo, self.row_hi
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = np.concatenate(
            [[0], np.cumsum(np.bincount(self.cols, minlength=lay.n))]
        ).astype(np.int32)
        lp.a_matrix_.index_ = self.rows[order].astype(np.int32)
        lp.a_matrix_.value_ = self.vals[order]
        h = highspy.Highs()  # type: ignore[no-untyped-call]
        for option, value in HIGHS_OPTIONS.items():
            h.setOptionValue(option, value)
        h.setOptionValue("time_limit", float(left))
        h.passModel(lp)
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return None
        x = np.asarray(h.getSolution().col_value, dtype=np.float64)
        f = self._flows(x)
        imp, exp_ = f["import_in"] + f["import_over"], f["export_in"] + f["export_over"]
        z_battery = [float(f["charge"][t] >= f["discharge"][t]) for t in sorted(battery)]
        z_grid = [float(imp[t] >= exp_[t]) for t in sorted(grid)]
        return np.concatenate([x, z_battery, z_grid])

    def _flows(self, x: FloatArray) -> dict[str, FloatArray]:
        lay, t, b = self.lay, self.lay.t, self.lay.block
        charge_seg = x[lay.charge : lay.discharge].reshape(t, lay.kc) * 1000.0
        discharge_seg = x[lay.discharge : b(0)].reshape(t, lay.kd) * 1000.0
        return {
            "charge_seg": charge_seg,
            "discharge_seg": discharge_seg,
            "charge": charge_seg.sum(axis=1),
            "discharge": discharge_seg.sum(axis=1),
            "import_in": x[b(0) : b(1)] * 1000.0,
            "import_over": x[b(1) : b(2)] * 1000.0,
            "export_in": x[b(2) : b(3)] * 1000.0,
            "export_over": x[b(3) : b(4)] * 1000.0,
            "curtail": x[b(4) : b(5)] * 1000.0,
            "soc": x[b(5) : b(6)],
            "below": x[b(6) : b(7)],
            "above": x[b(7) : b(8)],
        }

    def inexact_steps(self, x: FloatArray) -> tuple[set[int], set[int]]:
        """(battery, grid): the steps whose flows no inverter (charge and discharge at once) or meter (import
        and export at once) can follow."""
        f, tol = self._flows(x), FLOW_TOLERANCE_W
        battery = (f["charge"] > tol) & (f["discharge"] > tol)
        grid = (f["import_in"] + f["import_over"] > tol) & (f["export_in"] + f["export_over"] > tol)
        return set(np.flatnonzero(battery).tolist()), set(np.flatnonzero(grid).tolist())

    def segments_in_order(self, x: FloatArray) -> bool:
        """Whether every step fills its segments in order (the SOC gain is the curve's)."""
        f, tol = self._flows(x), FLOW_TOLERANCE_W
        for seg, width in ((f["charge_seg"], self.cs.width_w), (f["discharge_seg"], self.ds.width_w)):
            if seg.shape[1] > 1 and ((seg[:, :-1] < width[None, :-1] - tol) & (seg[:, 1:] > tol)).any():
                return False
        return True

    def plan(self, x: FloatArray, solve_time_s: float, binary_steps: int) -> Plan:
        q, f = self.inputs, self._flows(x)
        dt_h = q.step_s / 3600.0
        imp = f["import_in"] + f["import_over"]
        exp_ = f["export_in"] + f["export_over"]
        cost = (q.import_price * imp - q.export_price * exp_) * dt_h / 1000.0
        outside = f["below"] + f["above"]
        warnings = []
        if f["import_over"].max() > FLOW_TOLERANCE_W:
            i = int(np.argmax(f["import_over"]))
            warnings.append(
                f"the import cap of {q.import_cap_w:g} W cannot be held: up to {f['import_over'][i]:.0f} W "
                f"over it in {int((f['import_over'] > FLOW_TOLERANCE_W).sum())} steps"
            )
        if f["export_over"].max() > FLOW_TOLERANCE_W:
            warnings.append(f"the export cap of {q.export_cap_w:g} W cannot be held")
        if outside.max() > 1e-6:
            lo, hi = q.window
            warnings.append(
                f"the SOC is outside its window {lo:g}..{hi:g} in {int((outside > 1e-6).sum())} steps "
                f"(by up to {outside.max():.3f})"
            )
        if not self.segments_in_order(x):  # only where wasting energy pays: a negative import price
            warnings.append(
                "the plan burns paid-for energy in the battery's losses beyond its curve: the battery will "
                "reach a higher SOC than planned"
            )
        status = "optimal" if binary_steps == 0 else f"optimal, {binary_steps} steps with binaries"
        if self.mip_gap is not None:
            gap = f"within {self.mip_gap:.2%}" if np.isfinite(self.mip_gap) else "its gap not bounded yet"
            status = f"feasible, {binary_steps} steps with binaries, {gap} (time limit)"
        objective = float(self.cost @ x)

        def ro(a: FloatArray) -> FloatArray:
            out = np.array(a, dtype=np.float64)
            out.setflags(write=False)
            return out

        return Plan(
            t_utc=q.t_utc,
            step_s=q.step_s,
            soc_start=q.soc_now,
            charge_w=ro(f["charge"]),
            discharge_w=ro(f["discharge"]),
            import_w=ro(imp),
            export_w=ro(exp_),
            curtail_w=ro(f["curtail"]),
            soc=ro(f["soc"]),
            cost_eur=ro(cost),
            import_over_cap_w=ro(f["import_over"]),
            export_over_cap_w=ro(f["export_over"]),
            soc_outside_window=ro(outside),
            objective_eur=objective,
            terminal_value_eur=float(f["soc"][-1] * self.terminal_eur_per_soc),
            solve_time_s=solve_time_s,
            status=status,
            binary_steps=binary_steps,
            warnings=tuple(warnings),
        )


__all__ = ["solve"]
