"""What a power step tells about an inverter and the grid meter: pure functions, no I/O, no clock.

A step: the command moves from `from_w` to `to_w` at t = 0 (when the write was sent) and is held for
`hold_s` seconds, while the inverter's battery power and the grid meter's power are sampled. The power
before the step is the steady state of the hold before it; the power after, the steady state of this
hold (`SETTLED_FRACTION`, its last quarter). From them:

- the sign: a + command must discharge (the battery power rises), a - command charge; the grid import
  must move the other way by about the step (every watt the battery gives is a watt less drawn);
- the response time: t63 and t90, when the battery power first covers 63 % and 90 % of its final change,
  interpolated linearly between samples (t63 is the time constant of a first-order lag);
- the steady-state error: the final change less the commanded step (a constant offset such as the
  inverter's standby draw cancels out; the reading at 0 W is reported beside it).

Conventions as project-wide: battery power + = discharge, grid power + = import, in W.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "SETTLED_FRACTION",
    "Check",
    "Limits",
    "Sample",
    "StepResponse",
    "Verdict",
    "analyse_step",
    "crossing_time",
    "format_verdict",
    "judge",
    "settled",
    "step_checks",
]

SETTLED_FRACTION = 0.25  # the last quarter of a hold is its steady state
MIN_RESPONSE_SHARE = 0.5  # the battery must move by at least half the step, the right way


@dataclass(frozen=True, slots=True)
class Sample:
    """One reading during a hold."""

    t_s: float  # since the hold's command was sent [s]
    battery_w: float  # the inverter's battery power [W], + = discharge
    grid_w: float  # the grid meter's power [W], + = import


@dataclass(frozen=True, slots=True)
class Limits:
    """What passes: t90 at most `t90_max_s`, a steady-state error within `error_max_pct` of the step, a
    grid change between `grid_share_min` and `grid_share_max` of the battery's change (opposite sign)."""

    t90_max_s: float = 5.0
    error_max_pct: float = 10.0
    grid_share_min: float = 0.5
    grid_share_max: float = 1.5


@dataclass(frozen=True, slots=True)
class StepResponse:
    """One measured step [W, s]."""

    name: str
    from_w: float  # the command before the step
    to_w: float  # the command held
    hold_s: float
    before_battery_w: float  # steady state before the step
    before_grid_w: float
    after_battery_w: float  # steady state at the end of the hold
    after_grid_w: float
    t63_s: float | None  # None: not reached (or no response in the commanded direction)
    t90_s: float | None
    samples: int

    @property
    def step_w(self) -> float:
        return self.to_w - self.from_w

    @property
    def battery_change_w(self) -> float:
        return self.after_battery_w - self.before_battery_w

    @property
    def grid_change_w(self) -> float:
        return self.after_grid_w - self.before_grid_w

    @property
    def error_w(self) -> float:
        """Steady-state error: the battery's change less the commanded step [W]."""
        return self.battery_change_w - self.step_w

    @property
    def error_pct(self) -> float:
        return 100.0 * self.error_w / abs(self.step_w)


def settled(samples: Sequence[Sample], hold_s: float) -> list[Sample]:
    """The samples of the steady state: the last `SETTLED_FRACTION` of the hold (at least the last one)."""
    if not samples:
        raise ValueError("a hold without samples")
    start = (1.0 - SETTLED_FRACTION) * hold_s
    tail = [s for s in samples if s.t_s >= start]
    return tail or [samples[-1]]


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values)


def crossing_time(samples: Sequence[Sample], start_w: float, end_w: float, share: float) -> float | None:
    """When the battery power first covers `share` of the change from `start_w` to `end_w` [s].

    At t = 0 (the command sent) the power is taken to be `start_w`; the crossing is interpolated linearly
    between the two samples around it. None when the change is nil or the level is never reached.
    """
    change = end_w - start_w
    if change == 0.0:
        return None
    level = start_w + share * change
    direction = math.copysign(1.0, change)
    t_prev, p_prev = 0.0, start_w
    for s in samples:
        if (s.battery_w - level) * direction >= 0.0:
            if s.battery_w == p_prev or s.t_s <= t_prev:
                return max(s.t_s, 0.0)
            t = t_prev + (level - p_prev) * (s.t_s - t_prev) / (s.battery_w - p_prev)
            return min(max(t, t_prev), s.t_s)
        t_prev, p_prev = s.t_s, s.battery_w
    return None


def analyse_step(
    name: str,
    from_w: float,
    to_w: float,
    hold_s: float,
    before: Sequence[Sample],
    during: Sequence[Sample],
) -> StepResponse:
    """Measure one step from the samples of the hold before it (`before`, as long) and its own (`during`)."""
    if to_w == from_w:
        raise ValueError("a step needs two different commands")
    base = settled(before, hold_s)
    final = settled(during, hold_s)
    b0, g0 = _mean([s.battery_w for s in base]), _mean([s.grid_w for s in base])
    b1, g1 = _mean([s.battery_w for s in final]), _mean([s.grid_w for s in final])
    t63 = t90 = None
    step = to_w - from_w
    if (b1 - b0) * step > 0.0:  # it moved the commanded way: time the move
        t63 = crossing_time(during, b0, b1, 0.63)
        t90 = crossing_time(during, b0, b1, 0.90)
    return StepResponse(name, from_w, to_w, hold_s, b0, g0, b1, g1, t63, t90, len(during))


# -- checks and the verdict -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Check:
    name: str
    passed: bool
    detail: str


def _s(value: float | None) -> str:
    return "not reached" if value is None else f"{value:.2f} s"


def _w(value: float) -> str:
    """Signed whole watts, never "-0 W"."""
    return f"{round(value) + 0:+d} W"


def _pct(value: float) -> str:
    """A signed share to 0.1 %, never "-0.0 %"."""
    return f"{round(value, 1) + 0.0:+.1f} %"


def step_checks(r: StepResponse, limits: Limits) -> list[Check]:
    """The four checks of one step: the inverter's sign, the grid meter's sign, response, error.

    The inverter's reading is judged against the command, and so is the grid meter's (it must move the
    other way by about the step): each source is checked on its own, and together they say which sign is
    wrong when one is.
    """
    step, moved, grid = r.step_w, r.battery_change_w, r.grid_change_w
    enough = MIN_RESPONSE_SHARE * abs(step)
    right_way = moved * step > 0.0 and abs(moved) >= enough
    other_way = moved * step < 0.0 and abs(moved) >= enough
    share = -grid / step  # 1.0: the grid took exactly the step, the other way
    grid_ok = limits.grid_share_min <= share <= limits.grid_share_max
    grid_with_command = share <= -limits.grid_share_min  # the grid moved the way of the command

    went = "discharged" if moved > 0 else "charged"
    detail = f"{_w(step)} commanded, the battery moved {_w(moved)} ({went})"
    if other_way and grid_ok:
        detail += ": the grid saw the commanded move, so the battery power register reads with the other sign"
    elif other_way:
        detail += ": the other way round, and the grid agrees: the setpoint's sign is reversed"
    elif not right_way:
        detail += ": too little (is it the setpoint register? is the inverter in remote control?)"
    sign = ("+", "discharges") if step > 0 else ("-", "charges")
    checks = [Check(f"{r.name}: {sign[0]} command {sign[1]}", right_way, detail)]

    detail = (
        f"grid {_w(grid)} for a step of {_w(step)}: {100 * share:.0f} % of it the other way "
        f"(expected {100 * limits.grid_share_min:.0f}..{100 * limits.grid_share_max:.0f} %)"
    )
    if grid_with_command and right_way:
        detail += (
            ": it moved with the command; either the grid meter's sign is reversed "
            "(devices.grid_meter.invert_power) or the inverter's, setpoint and reading both"
        )
    elif not grid_ok and not grid_with_command:
        detail += ": the grid meter does not see the step (its place, the battery, or the load moved)"
    checks.append(Check(f"{r.name}: grid meter sees it", grid_ok, detail))

    ok = r.t90_s is not None and r.t90_s <= limits.t90_max_s
    detail = f"t63 {_s(r.t63_s)}, t90 {_s(r.t90_s)} (t90 at most {limits.t90_max_s:g} s)"
    if r.t90_s is None and right_way:
        detail += f": hold longer than {r.hold_s:g} s"
    checks.append(Check(f"{r.name}: response time", ok, detail))

    ok = right_way and abs(r.error_pct) <= limits.error_max_pct
    detail = (
        f"moved {_w(moved)} for {_w(step)}: error {_w(r.error_w)}, {_pct(r.error_pct)} of the step "
        f"(at most {limits.error_max_pct:g} %)"
    )
    checks.append(Check(f"{r.name}: steady-state error", ok, detail))
    return checks


@dataclass(frozen=True, slots=True)
class Verdict:
    steps: tuple[StepResponse, ...]
    checks: tuple[Check, ...]
    limits: Limits

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def lag_s(self) -> float | None:
        """The first-order time constant: the mean t63 of the steps that reached it [s]."""
        t63 = [s.t63_s for s in self.steps if s.t63_s is not None]
        return _mean(t63) if t63 else None


def judge(steps: Sequence[StepResponse], limits: Limits | None = None) -> Verdict:
    limits = limits or Limits()
    checks = [c for step in steps for c in step_checks(step, limits)]
    return Verdict(tuple(steps), tuple(checks), limits)


def format_verdict(v: Verdict, offset_w: float | None = None) -> list[str]:
    """The steps as a table, one line per check (pass/fail and its figures), the lag and the verdict."""
    rows = [("step", "commanded", "battery moved", "grid moved", "t63", "t90", "steady-state error")]
    for s in v.steps:
        rows.append((
            s.name, _w(s.step_w), _w(s.battery_change_w), _w(s.grid_change_w),
            _s(s.t63_s), _s(s.t90_s), f"{_w(s.error_w)} ({_pct(s.error_pct)})",
        ))  # fmt: skip
    lines = _table(rows)
    lines.append("")
    width = max(len(c.name) for c in v.checks)
    lines += [f"{c.name:<{width}}  {'pass' if c.passed else 'FAIL'}  {c.detail}" for c in v.checks]
    lines.append("")
    lag = v.lag_s
    tail = f"; at 0 W the inverter reads {_w(offset_w)}" if offset_w is not None else ""
    lines.append(f"lag (t63, the first-order time constant): {_s(lag)}{tail}")
    failed = sum(not c.passed for c in v.checks)
    if failed:
        lines.append(f"verdict: FAIL ({failed} of {len(v.checks)} checks failed)")
    else:
        lines.append(f"verdict: PASS (all {len(v.checks)} checks)")
    return lines


def _table(rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
