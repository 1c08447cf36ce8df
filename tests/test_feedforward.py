"""The limiter's feed-forward of the PV meter (`ramp_control.pv_feedforward`): on a PV edge (two changes
the same way) it commands for a share of the smaller change going on for one more period, at most 30 % of
the ramp limit over the window; while SCM sets the command, within SCM's own SOC window. Judged on the lagged simulation's metered grid exchange, with the window
counted here, apart from the project's counters."""

from __future__ import annotations

import numpy as np
import pytest

from config import Config, Strategy
from controller import core
from controller.decision import CoreState, Measurements, Mode, decide, setpoint_record
from simulator.engine import CloudyDays, Response, RunResult, simulate
from simulator.profiles.base import Profiles

DT = 2.0
T0 = 1_514_808_000.0  # 2018-01-01 12:00 UTC
NAMEPLATE_W = Config().site.pv.nameplate_w
LIMIT_W = Config().setpoints.ramp_limit_pct_per_min / 100.0 * NAMEPLATE_W  # over any 60 s


def config(feedforward: float) -> Config:
    return Config.model_validate(
        {"battery": {"initial_soc": 0.45}, "setpoints": {"ramp_control": {"pv_feedforward": feedforward}}}
    )


def cloud_edges(n: int = 1800, *, linear: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Clouds passing: the PV falls from 5 kW to 1.5 kW in 12 s and climbs back in 12 s, six times, under
    a 3 kW load; each edge S-shaped (as a cloud's shadow crosses an array), or `linear` (a dead stop at
    each end)."""
    pv = np.full(n, 5000.0)
    x = np.linspace(0.0, 1.0, 7)
    shape = x if linear else (1.0 - np.cos(np.pi * x)) / 2.0
    for start in range(150, n - 200, 250):
        pv[start : start + 7] = 5000.0 - 3500.0 * shape
        pv[start + 7 : start + 100] = 1500.0
        pv[start + 100 : start + 107] = 1500.0 + 3500.0 * shape
    return pv, np.full(n, 3000.0)


def run(cfg: Config, pv: np.ndarray, load: np.ndarray) -> RunResult:
    t = T0 + DT * np.arange(pv.size)
    profiles = Profiles(t, DT, pv, load, "edges", "flat")
    return simulate(
        cfg, profiles, Strategy.SCM_RR, CloudyDays("none", {}), response=Response.for_site(cfg, "lagged")
    )


def violations(grid_w: np.ndarray, n: int = 30) -> int:
    """Samples whose change over 60 s reaches the limit."""
    return int((np.abs(grid_w[n:] - grid_w[:-n]) >= LIMIT_W).sum())


def test_on_cloud_edges_the_feedforward_leaves_fewer_violations_at_the_meter_and_no_larger_step() -> None:
    pv, load = cloud_edges()
    off, on = run(config(0.0), pv, load), run(config(0.75), pv, load)
    grid_off, grid_on = off.load_w - off.pv_w - off.battery_w, on.load_w - on.pv_w - on.battery_w
    assert violations(grid_on) < violations(grid_off), (violations(grid_on), violations(grid_off))
    own = float(np.abs(np.diff(load - pv)).max())  # the site's own largest step, with no battery
    assert float(np.abs(np.diff(grid_on)).max()) <= own
    print(f"cloud edges: {violations(grid_off)} -> {violations(grid_on)} samples at the limit over 60 s")


def test_a_wrong_guess_costs_the_grid_at_most_the_lead() -> None:
    """An edge that stops dead: the lead taken for the period after it is the grid's error then; its
    step exceeds the site's own by no more than the lead's bound."""
    pv, load = cloud_edges(linear=True)
    on = run(config(0.75), pv, load)
    own = float(np.abs(np.diff(load - pv)).max())
    step = float(np.abs(np.diff(on.load_w - on.pv_w - on.battery_w)).max())
    assert step <= own + core.FEEDFORWARD_MAX_SHARE * LIMIT_W
    print(f"a dead stop: largest step {step:.0f} W, the site's own {own:.0f} W")


def test_off_it_changes_nothing_and_a_single_step_gets_no_lead() -> None:
    """0 gives the limiter of before bit for bit; a step of the PV that does not go on (one change, then
    flat) is no edge: the command is the same with and without the feed-forward."""
    pv = np.full(200, 4000.0)
    pv[100:] = 2500.0  # one step down, then flat
    load = np.full(200, 3000.0)
    off, on = run(config(0.0), pv, load), run(config(0.75), pv, load)
    assert np.array_equal(off.battery_cmd_w, on.battery_cmd_w)


def test_the_lead_is_a_share_of_the_smaller_change_and_at_most_30_percent_of_the_limit() -> None:
    def commands(feedforward: float, series: list[float]) -> list[float]:
        cfg = config(feedforward)
        sp = setpoint_record(cfg.setpoints, cfg.battery, cfg.site)
        state, out = CoreState.fresh(cfg.setpoints.moving_average_samples), []
        for k, pv in enumerate(series):
            d = decide(Measurements(pv, 3000.0, 0.45), state, sp, T0 + DT * k, None)
            state = d.state
            out.append(d.command_w)
        return out

    small = [4000.0] * 5 + [3900.0, 3800.0]  # an edge of 100 W a period: a lead of 75 W
    assert commands(0.75, small)[-1] - commands(0.0, small)[-1] == pytest.approx(75.0)
    big = [5000.0] * 5 + [4000.0, 2500.0]  # 1,000 then 1,500 W: 1,000 W, held at 30 % of the limit
    lead = commands(1.0, big)[-1] - commands(0.0, big)[-1]
    assert lead == pytest.approx(core.FEEDFORWARD_MAX_SHARE * LIMIT_W)


def test_with_scm_at_the_end_of_its_window_the_lead_leaves_the_reserve_to_the_limiter() -> None:
    """SCM stopped at soc_min + the reserve (it discharges no more): a falling PV edge gets no lead that
    would discharge into the reserve."""
    cfg = config(1.0)
    sp = setpoint_record(cfg.setpoints, cfg.battery, cfg.site)
    floor = cfg.battery.soc_min + cfg.setpoints.ramp_control.soc_reserve
    state = CoreState.fresh(cfg.setpoints.moving_average_samples)
    # a 3 kW load: SCM would discharge; an edge slow enough for the exchange to follow it (the limiter
    # does not hold: it discharges into the reserve only to hold a ramp)
    for k, pv in enumerate([1500.0] * 40 + [1495.0, 1490.0, 1485.0]):
        d = decide(Measurements(pv, 3000.0, floor - 0.001), state, sp, T0 + DT * k, None)
        state = d.state
    assert d.mode is Mode.SCM and d.command_w == 0.0
