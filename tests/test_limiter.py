"""The ramp limiter of the decision core, cycle by cycle, and properties of the core for any input."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from config.schema import Battery, NightCharge, RampControl, Setpoints, Site, Strategy
from controller import core
from controller.decision import CoreState, Decision, Measurements, Mode, Reason, decide, setpoint_record

NOON = 17532 * 86400.0 + 12 * 3600.0  # 2018-01-01 12:00 local
DT = 2.0
# The limiter lets the grid exchange move by its fraction (0.5) x 10 %/min of 6740 W: 11.23 W between samples
# 2 s apart.
SLOPE_W = RampControl().limiter_rate_fraction * 0.10 * 6740.0 * DT / 60.0


def sp_for(
    strategy: Strategy = Strategy.SCM_RR,
    *,
    reserve: float = 0.05,
    battery: Battery | None = None,
    fallback_w: float = 0.0,
    **night: object,
) -> core.Record:
    setpoints = Setpoints(
        strategy=strategy,
        # the reference's own dynamics: the PV feed-forward apart (tests/test_feedforward.py)
        ramp_control=RampControl(method="limiter", soc_reserve=reserve, pv_feedforward=0.0),
        night_charge=NightCharge(**night),  # type: ignore[arg-type]
        fallback_power_w=fallback_w,
    )
    return setpoint_record(setpoints, battery or Battery(), Site())


def grid(m: Measurements, d: Decision) -> float:
    """The grid exchange the command makes, if the battery delivers it: load - pv - battery."""
    assert m.load_w is not None and m.pv_w is not None
    return m.load_w - m.pv_w - d.command_w


def drive(sp: core.Record, series: list[Measurements], t0: float = NOON) -> list[Decision]:
    state = CoreState.fresh(Setpoints().ring_samples)
    out = []
    for k, m in enumerate(series):
        d = decide(m, state, sp, t0 + DT * k, None)
        out.append(d)
        state = d.state
    return out


def test_a_pv_drop_is_held_at_the_limit_until_scm_is_met_again() -> None:
    """SOC in SCM's upper reserve (0.66 > 0.65): SCM exports the surplus, the grid sees PV. A drop from
    5000 to 2000 W is ramped by discharging, over as many cycles as it takes, then SCM takes over again."""
    before = [Measurements(5000.0, 1000.0, 0.66)] * 5
    after = [Measurements(2000.0, 1000.0, 0.66)] * 400
    ds = drive(sp_for(), before + after)
    assert all(d.mode is Mode.SCM and d.command_w == 0.0 and d.reason is Reason.SOC_HIGH for d in ds[:5])
    first = ds[5]
    assert first.mode is Mode.RAMP and first.ramp_violation and first.ramp_controlled
    assert math.isclose(first.command_w, 3000.0 - SLOPE_W)  # the grid moves one slope: -4000 -> -3979.8 W
    grids = [grid(m, d) for m, d in zip(before + after, ds, strict=True)]
    steps = np.diff(grids)
    assert np.all(np.abs(steps) <= SLOPE_W * (1 + 1e-9))
    held = [d for d in ds[5:] if d.mode is Mode.RAMP]
    assert len(held) == math.ceil(3000.0 / SLOPE_W) - 1  # every cycle of the event, not only the first
    assert all(d.command_w > 0 for d in held)  # discharging, SOC allowing (0.66 > soc_min 0.20)
    assert ds[-1].mode is Mode.SCM and ds[-1].command_w == 0.0 and grids[-1] == -1000.0


def test_a_pv_rise_is_held_by_charging_from_the_lower_reserve() -> None:
    """SOC 0.22, inside SCM's lower reserve (0.20..0.25): SCM gives nothing, the limiter may charge."""
    series = [Measurements(500.0, 3000.0, 0.22)] * 3 + [Measurements(3000.0, 3000.0, 0.22)] * 3
    ds = drive(sp_for(), series)
    assert ds[2].mode is Mode.SCM and ds[2].reason is Reason.SOC_LOW  # SCM keeps the reserve
    assert ds[3].mode is Mode.RAMP and math.isclose(ds[3].command_w, -(2500.0 - SLOPE_W))
    assert math.isclose(ds[5].command_w, -(2500.0 - 3 * SLOPE_W))


def test_the_hard_soc_window_stops_the_limiter_and_the_envelope_follows() -> None:
    """At soc_min the battery may not discharge: the drop reaches the grid (not controlled), and the
    reference restarts from where the grid really is, so it does not jump back later."""
    series = [Measurements(2000.0, 3000.0, 0.20)] * 3 + [Measurements(500.0, 3000.0, 0.20)] * 3
    ds = drive(sp_for(), series)
    drop = ds[3]
    assert drop.ramp_violation and not drop.ramp_controlled
    assert drop.command_w == 0.0 and drop.reason is Reason.SOC_LOW and drop.mode is Mode.RAMP
    assert drop.grid_reference_w == 2500.0
    assert ds[4].mode is Mode.SCM and ds[4].command_w == 0.0


def test_the_limiter_gives_what_the_available_power_allows() -> None:
    series = [Measurements(5000.0, 1000.0, 0.66)] * 3 + [Measurements(1000.0, 1000.0, 0.66, None, 1500.0)] * 2
    ds = drive(sp_for(), series)
    assert ds[3].command_w == 1500.0 and ds[3].reason is Reason.POWER_LIMIT and ds[3].clipped
    assert not ds[3].ramp_controlled
    assert ds[3].grid_reference_w == -1500.0  # the envelope follows what the battery could do
    assert math.isclose(ds[4].command_w, 1500.0 - SLOPE_W)  # and holds from there


def test_a_gap_restarts_the_limiter() -> None:
    sp = sp_for()
    d = decide(Measurements(5000.0, 1000.0, 0.66), CoreState.fresh(10), sp, NOON, None)
    late = decide(Measurements(2000.0, 1000.0, 0.66), d.state, sp, NOON + 4 * DT, None)
    assert late.mode is Mode.SCM and late.command_w == 0.0  # nothing to hold after 4 periods


def test_a_fallback_drops_the_reference() -> None:
    sp = sp_for()
    d = decide(Measurements(5000.0, 1000.0, 0.66), CoreState.fresh(10), sp, NOON, None)
    fb = decide(Measurements(None, 1000.0, 0.66), d.state, sp, NOON + DT, None)
    assert fb.mode is Mode.FALLBACK and fb.grid_reference_w is None
    back = decide(Measurements(2000.0, 1000.0, 0.66), fb.state, sp, NOON + 2 * DT, None)
    assert back.mode is Mode.SCM


def test_the_scm_strategy_has_no_reserve_and_no_limiter() -> None:
    series = [Measurements(0.0, 900.0, 0.21)] * 2 + [Measurements(3000.0, 900.0, 0.21)]
    ds = drive(sp_for(Strategy.SCM), series)
    assert [d.command_w for d in ds] == [900.0, 900.0, -2100.0]
    assert all(d.mode is Mode.SCM for d in ds)


def test_the_night_charge_ramps_in_and_out_at_the_limit() -> None:
    sp = sp_for(Strategy.SCM_RR_WF)
    start = 17532 * 86400.0 + 2 * 3600.0 - 10 * DT  # 20 s before the 02:00 start
    state = CoreState.fresh(10)
    commands = []
    for k in range(300):
        d = decide(Measurements(0.0, 500.0, 0.4), state, sp, start + DT * k, True)
        commands.append(d.command_w)
        state = d.state
    grids = 500.0 - np.array(commands)
    assert np.all(np.abs(np.diff(grids)) <= SLOPE_W * (1 + 1e-9))
    assert commands[9] == 500.0 and commands[-1] == -2700.0  # SCM before, the full charge at last
    ramp_steps = math.ceil(3200.0 / SLOPE_W)
    assert commands[10 + ramp_steps] == -2700.0 and commands[10 + ramp_steps - 2] > -2700.0


def test_auto_night_power_reaches_the_target_by_the_window_end() -> None:
    """power_w: auto: the AC energy to the target (with a 15 % margin) over the time left, capped."""
    battery = Battery()
    sp = sp_for(Strategy.SCM_RR_WF, power_w="auto", battery=battery)
    t = 17532 * 86400.0 + 2 * 3600.0  # 02:00, the window ends at 08:00
    d = decide(Measurements(0.0, 0.0, 0.40), CoreState.fresh(10), sp, t, True)
    want = 0.10 * battery.charge_ac_wh_per_soc * core.AUTO_NIGHT_MARGIN / 6.0
    assert d.mode is Mode.NIGHT_CHARGE and math.isclose(d.command_w, -want)
    later = decide(Measurements(0.0, 0.0, 0.45), d.state, sp, t + 3600.0, True)
    assert math.isclose(later.command_w, -want)  # ahead of the plan: the power stays
    behind = decide(Measurements(0.0, 0.0, 0.41), d.state, sp, t + 3 * 3600.0, True)
    again = 0.09 * battery.charge_ac_wh_per_soc * core.AUTO_NIGHT_MARGIN / 3.0
    assert math.isclose(behind.command_w, -again) and again > want * core.AUTO_NIGHT_STEP  # raised
    low = decide(Measurements(0.0, 0.0, 0.20), CoreState.fresh(10), sp, t, True)
    assert low.command_w == -battery.charge_power_max_w  # more than the inverter gives: the limit


def test_a_missing_soc_gives_the_fallback_within_the_power_limits() -> None:
    sp = sp_for(fallback_w=3000.0)
    d = decide(Measurements(1000.0, 500.0, None, None, 1000.0), CoreState.fresh(10), sp, NOON, None)
    assert d.mode is Mode.FALLBACK and d.reason is Reason.MISSING_SOC and d.command_w == 1000.0


# --- properties -------------------------------------------------------------------------------------------

power = st.floats(-1e5, 1e5, allow_nan=False)
maybe = st.one_of(st.none(), st.sampled_from([math.nan, math.inf, -math.inf]), st.floats(-1e6, 1e6))
soc_value = st.one_of(st.none(), st.floats(-0.5, 1.5))
avail = st.one_of(st.none(), st.floats(0.0, 8000.0))


@st.composite
def setups(draw: st.DrawFn) -> tuple[core.Record, Battery]:
    lo = draw(st.floats(0.0, 0.6))
    hi = draw(st.floats(lo + 0.05, 1.0))
    battery = Battery(
        soc_min=lo,
        soc_max=hi,
        charge_power_max_w=draw(st.floats(100.0, 8000.0)),
        discharge_power_max_w=draw(st.floats(100.0, 8000.0)),
    )
    reserve = draw(st.floats(0.0, (hi - lo) / 2 - 0.01))
    setpoints = Setpoints(
        strategy=draw(st.sampled_from(list(Strategy))),
        ramp_control=RampControl(method=draw(st.sampled_from(["limiter", "paper"])), soc_reserve=reserve),
        night_charge=NightCharge(power_w=draw(st.one_of(st.just("auto"), st.floats(1.0, 9000.0)))),
        fallback_power_w=draw(st.floats(-9000.0, 9000.0)),
    )
    return setpoint_record(setpoints, battery, Site()), battery


@settings(max_examples=300, deadline=None)
@given(
    setup=setups(),
    cycles=st.lists(
        st.tuples(
            maybe,
            maybe,
            soc_value,
            avail,
            avail,
            st.sampled_from([None, True, False]),
            st.sampled_from([DT, DT, DT, 0.5 * DT, 7 * DT, 3600.0]),
        ),
        min_size=1,
        max_size=40,
    ),
    t0=st.floats(17532 * 86400.0, 17532 * 86400.0 + 86400.0),
)
def test_the_command_never_leaves_the_soc_window_or_the_power_limits(
    setup: tuple[core.Record, Battery], cycles: list[tuple], t0: float
) -> None:
    sp, battery = setup
    state = CoreState.fresh(Setpoints().ring_samples)
    t = t0
    for pv, load, soc, ch, dis, cloudy, dt_s in cycles:
        t += dt_s
        d = decide(Measurements(pv, load, soc, ch, dis), state, sp, t, cloudy)
        state = d.state
        cmd = d.command_w
        assert math.isfinite(cmd)
        max_dis = min(battery.discharge_power_max_w, dis if dis is not None else math.inf)
        max_ch = min(battery.charge_power_max_w, ch if ch is not None else math.inf)
        assert -max_ch - 1e-9 <= cmd <= max_dis + 1e-9
        if soc is not None and soc <= battery.soc_min:
            assert cmd <= 0.0
        if soc is not None and soc >= battery.soc_max:
            assert cmd >= 0.0


@settings(max_examples=300, deadline=None)
@given(
    strategy=st.sampled_from([Strategy.SCM_RR, Strategy.SCM_RR_WF]),
    series=st.lists(
        st.tuples(st.floats(0.0, 1100.0), st.floats(0.0, 1100.0), st.floats(0.21, 0.69)),
        min_size=2,
        max_size=60,
    ),
    t0=st.floats(17532 * 86400.0, 17532 * 86400.0 + 86400.0),
    cloudy=st.sampled_from([None, True, False]),
)
def test_with_power_and_soc_headroom_the_grid_never_moves_faster_than_the_limiter(
    strategy: Strategy, series: list[tuple[float, float, float]], t0: float, cloudy: bool | None
) -> None:
    """PV and load up to 1100 W and the SOC inside the window: the battery always has the power (5 kW)
    and the headroom, so the grid exchange the command makes moves by at most the limiter's slope."""
    sp = sp_for(strategy)
    state = CoreState.fresh(10)
    previous = None
    for k, (pv, load, soc) in enumerate(series):
        m = Measurements(pv, load, soc)
        d = decide(m, state, sp, t0 + DT * k, cloudy)
        state = d.state
        g = grid(m, d)
        if previous is not None:
            assert abs(g - previous) <= SLOPE_W * (1 + 1e-9) + 1e-9
        previous = g


TRAJECTORY = """
import json, sys
import numpy as np
from config.schema import Battery, NightCharge, RampControl, Setpoints, Site, Strategy
from controller.decision import CoreState, Measurements, decide, for_core, setpoint_record
from controller.jit import COMPILED

rng = np.random.default_rng(7)
out = {"compiled": COMPILED, "runs": []}
for strategy in Strategy:
    for method in ("limiter", "paper"):
        setpoints = Setpoints(strategy=strategy, ramp_control=RampControl(method=method),
                              night_charge=NightCharge(power_w="auto"))
        sp = for_core(setpoint_record(setpoints, Battery(), Site()))
        state = CoreState.fresh(10)
        t = 17532 * 86400.0 + 1.5 * 3600.0
        rows = []
        for k in range(3000):
            pv = float(np.clip(3000 + 2500 * np.sin(k / 40.0) + rng.normal(0, 400), 0, 6740))
            m = Measurements(pv, float(rng.uniform(300, 3000)), float(rng.uniform(0.19, 0.71)),
                             None, float(rng.uniform(0, 5000)), float(rng.uniform(-3000, 3000)))
            t += 2.0 if k % 500 else 30.0
            d = decide(m, state, sp, t, bool(k % 3))
            state = d.state
            rows.append([d.command_w, int(d.mode), int(d.reason), d.ramp_violation, d.ramp_controlled])
        out["runs"].append(rows)
print(json.dumps(out))
"""


def test_the_plain_python_core_decides_exactly_as_the_compiled_one() -> None:
    """The daemon runs the core's source as plain Python, the simulator compiled: same decisions."""
    import json
    import os
    import subprocess
    import sys

    def run(env: dict[str, str]) -> dict[str, object]:
        done = subprocess.run([sys.executable, "-c", TRAJECTORY], capture_output=True, text=True, timeout=300,
                              env={**os.environ, **env}, check=True)  # fmt: skip
        result: dict[str, object] = json.loads(done.stdout)
        return result

    compiled, plain = run({"NUMBA_DISABLE_JIT": "0"}), run({"NUMBA_DISABLE_JIT": "1"})
    assert compiled["compiled"] is True and plain["compiled"] is False
    assert compiled["runs"] == plain["runs"]
