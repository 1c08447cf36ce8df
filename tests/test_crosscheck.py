"""Measurement cross-checks: a grid meter whose reading does not answer the battery's own power changes
is not trusted, so the command never drifts on a reading that stopped moving."""

from __future__ import annotations

import math

from config import Config, Strategy
from controller.daemon.loop import ControlLoop
from tests.fakes import FakeClock, FakeInverter, FakeMeter
from tests.test_loop import Recorder, run_cycles

LAG_S = 1.0  # the inverter follows its command with a first-order lag, as the plant's does
PERIOD_S = 2.0


class Site:
    """Load, PV and a lagging battery; the meters show the truth unless the grid meter is frozen."""

    def __init__(self, clock: FakeClock, load_w: float, pv_w: float) -> None:
        self.load_w, self.pv_w, self.battery_w = load_w, pv_w, 0.0
        self.pv = FakeMeter(clock, pv_w)
        self.grid = FakeMeter(clock, load_w - pv_w)
        self.inverter = FakeInverter(clock, soc=0.5, power_w=0.0, follow=False)
        self.grid_frozen = False

    @property
    def true_grid_w(self) -> float:
        return self.load_w - self.pv_w - self.battery_w

    def step(self) -> None:
        """One control period of physics after the cycle's write, then what the meters show."""
        command = self.inverter.commands[-1] if self.inverter.commands else 0.0
        self.battery_w += (command - self.battery_w) * (1.0 - math.exp(-PERIOD_S / LAG_S))
        self.battery_w = round(self.battery_w)
        self.inverter.power_w = self.battery_w
        self.pv.power_w = self.pv_w
        if not self.grid_frozen:
            self.grid.power_w = self.true_grid_w


def make_site(
    load_w: float = 3000.0, pv_w: float = 1000.0, strategy: Strategy = Strategy.SCM
) -> tuple[ControlLoop, Site, Recorder]:
    base = Config()
    # the fakes hold still while unchanged: only the cross-check, not the staleness rule, may fire here;
    # SCM follows a deficit at once, the fastest drift a frozen reading could drive
    config = base.model_copy(update={
        "daemon": base.daemon.model_copy(update={"stale_after_s": 1e9}),
        "setpoints": base.setpoints.model_copy(update={"strategy": strategy}),
    })  # fmt: skip
    clock = FakeClock()
    site = Site(clock, load_w, pv_w)
    rec = Recorder()
    loop = ControlLoop(
        config, pv_meter=site.pv, grid_meter=site.grid, inverter=site.inverter, clock=clock, sinks=[rec]
    )
    return loop, site, rec


async def cycle(loop: ControlLoop, site: Site, n: int = 1) -> None:
    for _ in range(n):
        await run_cycles(loop, 1)
        site.step()


async def test_a_grid_meter_frozen_after_a_transient_cannot_make_the_command_drift() -> None:
    loop, site, rec = make_site()
    await cycle(loop, site, 1)  # the transient: a 2000 W deficit, the battery starts to follow
    site.grid_frozen = True  # the gateway serves a stale value from now on
    frozen_at = rec.records[-1].battery_cmd_w
    await cycle(loop, site, 12)
    after = [r.battery_cmd_w for r in rec.records[1:]]
    assert max(after) < frozen_at + 500.0, f"the command drifted on a frozen reading: {after}"
    flagged = ["grid-meter:unresponsive" in r.faults for r in rec.records[1:]]
    assert any(flagged[:3]), "detected within the first cycles"
    assert all(flagged[flagged.index(True) :]), "and not trusted again while it does not move"
    assert all(r.mode == "fallback" for r, f in zip(rec.records[1:], flagged, strict=True) if f)

    site.grid_frozen = False  # the meter answers again: trusted at once, SCM resumes
    await cycle(loop, site, 6)
    assert not rec.records[-1].faults and rec.records[-1].mode == "scm"
    assert abs(site.true_grid_w) < 50.0


async def test_under_the_ramp_limiter_a_frozen_grid_meter_cannot_make_the_command_drift_either() -> None:
    loop, site, rec = make_site(strategy=Strategy.SCM_RR_WF)
    await cycle(loop, site, 1)
    site.grid_frozen = True
    frozen_at = rec.records[-1].battery_cmd_w
    await cycle(loop, site, 40)
    after = [r.battery_cmd_w for r in rec.records[1:]]
    assert max(after) < frozen_at + 500.0, f"the command drifted on a frozen reading: {after}"


async def test_a_healthy_grid_meter_is_never_suspect() -> None:
    loop, site, rec = make_site()
    for load in (3000.0, 3000.0, 1200.0, 1200.0, 4500.0, 4500.0, 4500.0, 800.0, 800.0, 800.0, 800.0):
        site.load_w = load
        await cycle(loop, site, 1)
    site.pv_w = 2500.0  # the sun comes out: a surplus, the battery charges
    await cycle(loop, site, 8)
    assert not any(r.faults for r in rec.records)
    assert abs(site.true_grid_w) < 50.0


async def test_a_steady_grid_reading_with_a_steady_battery_is_trusted() -> None:
    loop, site, rec = make_site()
    await cycle(loop, site, 8)  # the battery has settled on the deficit: nothing moves any more
    site.grid_frozen = True
    await cycle(loop, site, 10)  # nothing to answer: a reading that holds still is no evidence
    assert not any("grid-meter:unresponsive" in r.faults for r in rec.records)


async def test_a_battery_that_follows_the_pv_watt_for_watt_keeps_a_still_grid_reading_trusted() -> None:
    """The PV falls 100 W a period and the battery makes up each watt (as the limiter's feed-forward
    can): the grid reading does not change, and rightly so; the meter is not called unresponsive."""
    loop, site, rec = make_site(pv_w=3000.0)
    await cycle(loop, site, 8)  # settled: the battery covers the deficit
    grid_w = site.grid.power_w
    site.grid_frozen = True  # the grid reading holds still as the true exchange would ...
    for _ in range(6):
        site.pv_w -= 100.0
        site.battery_w += 100.0  # ... with the battery taking each PV watt over
        site.inverter.power_w = site.battery_w
        await run_cycles(loop, 1)
        site.pv.power_w = site.pv_w
    assert site.grid.power_w == grid_w
    assert not any("grid-meter:unresponsive" in r.faults for r in rec.records)
