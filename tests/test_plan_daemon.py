"""Strategy scm-rr-plan in the daemon: the plan service makes plans off the event loop and the control loop
follows them; any failure falls back to the paper's rule with a ``plan.fallback`` event; the plan in force
is on ``/api/status``, `vrfb-ems status` and /metrics.

The real parts: the software plant on loopback Modbus TCP on its stepped clock, the daemon's devices and
control loop in this process (as tests/test_frozen_inverter.py), the planner's HiGHS solve on a worker
thread; the daemon as a process with the loopback stand-in server answering for Open-Meteo."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import threading
from collections.abc import AsyncIterator, MutableMapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from structlog.testing import capture_logs

from config import Config, Strategy, load_config
from controller.daemon.app import make_devices
from controller.daemon.forecast.openmeteo import FORECAST_PATH
from controller.daemon.loop import ControlLoop
from controller.daemon.page.client import Status, format_status
from controller.daemon.page.view import LiveView
from controller.daemon.plan import PlanService
from controller.daemon.record import CycleRecord
from controller.planner.cycle import plan_cycle
from controller.planner.follow import FollowedPlan
from simulator.plant import Plant
from tests.browser import Browser, BrowserError, browser_unusable, find_chromium
from tests.ipma_server import IpmaServer, Reply
from tests.plant_helpers import T0_UTC, flat_profiles
from tests.ports import listening_socket
from tests.test_daemon import DaemonProcess, config_doc, daemon, sunny_plant, wait_for, write_yaml
from tests.test_frozen_inverter import site
from tests.test_loop import Recorder, run_cycles
from tests.test_plant_units import PlantClock
from tests.test_status import healthz, run_status
from tests.test_tariff_config import BI_DAILY

pytestmark = pytest.mark.slow  # the plant, a daemon process, a browser: left out by `tasks.py test --fast`

WAIT_S = 60.0  # generous: nothing here asserts on speed
# from 04:00 the 4 h of vazio left are too few to fill the battery at the grid charge's power: the plan
# charges at every step (with the whole night ahead, which steps it takes is the LP's choice)
LATE_H = 4.0
CHARGE_RAMP_CYCLES = 320  # 3 kW at the ramp limit (10 %/min of the PV nameplate), then on
SETTLE = 3  # cycles for the command to leave the ramp control's path once the guidance changes
LOAD_W = 1000.0
# T0_UTC is 2018-01-01 00:00 in Lisbon (UTC in January): vazio until 08:00, then fora de vazio at 0.1815
# EUR/kWh; the plant's battery starts at the default initial SOC (30 %), no PV at night.


def plan_config(*, dear: float | None = None, **plan: Any) -> Config:
    """The bi-daily example's site and tariff under scm-rr-plan (PV from the IPMA classes: no network);
    `dear`: the fora-de-vazio import price instead of the example's."""
    doc = load_config(BI_DAILY).model_dump(mode="json")
    doc["setpoints"]["strategy"] = "scm-rr-plan"
    doc["setpoints"]["plan"].update({"forecast": "ipma-class", **plan})
    if dear is not None:
        doc["tariff"]["schedules"][0]["import_eur_per_kwh"]["fora_vazio"] = dear
    return Config.model_validate(doc)


@contextlib.asynccontextmanager
async def night_plant(config: Config, start_h: float = 0.0) -> AsyncIterator[Plant]:
    """The plant at `start_h` past midnight: no PV, a 1000 W load (the paper's rule discharges the battery
    to cover it)."""
    profiles = flat_profiles(pv_w=0.0, load_w=LOAD_W, hours=3.0, t0_utc=T0_UTC + 3600.0 * start_h)
    async with Plant(config, "stepped", profiles=profiles, meters_port=0, inverter_port=0,
                     control_port=0) as p:  # fmt: skip
        yield p


class Loop:
    """The daemon's devices, control loop and plan service against `plant`, one plant period per cycle."""

    def __init__(self, plant: Plant, **service: Any) -> None:
        self.config = cfg = site(plant)
        clock = PlantClock(plant)
        self.devices = make_devices(cfg, clock.monotonic)
        pv, grid, inverter = self.devices
        self.service = PlanService(cfg, clock=clock.time, **service)
        self.rec = Recorder()
        self.loop = ControlLoop(cfg, pv_meter=pv, grid_meter=grid, inverter=inverter, clock=clock,
                                sinks=[self.rec, self.service], plan=self.service)  # fmt: skip

    async def cycles(self, n: int) -> list[CycleRecord]:
        start = len(self.rec.records)
        async with asyncio.timeout(WAIT_S):
            await run_cycles(self.loop, n)
        return self.rec.records[start:]

    async def replan(self) -> bool:
        async with asyncio.timeout(WAIT_S):
            return await self.service.replan("test")

    async def close(self) -> None:
        for device in self.devices:
            await device.close()


@contextlib.asynccontextmanager
async def running(config: Config, start_h: float = 0.0, **service: Any) -> AsyncIterator[Loop]:
    async with night_plant(config, start_h) as plant:
        loop = Loop(plant, **service)
        try:
            yield loop
        finally:
            await loop.close()


def paper_rule(run: list[CycleRecord]) -> bool:
    """The paper's rule at night without a charge: SCM covers the load from the battery, the command
    rising into discharge at the ramp limit; nothing of a plan."""
    cmds = [r.battery_cmd_w for r in run]
    plan = any(r.reason == "plan-hold" or r.mode == "plan-charge" for r in run)
    rising = all(a is not None and b is not None and b > a for a, b in itertools.pairwise(cmds))
    last = cmds[-1]
    return not plan and rising and last is not None and last > 0.0


def holds(run: list[CycleRecord]) -> bool:
    """The plan's hold: the command back to 0 W at the ramp limit (the ramp control's path), then held
    there, the battery resting; no discharge meanwhile beyond where it was."""
    cmds = [r.battery_cmd_w for r in run]
    start = next((i for i, r in enumerate(run) if r.reason == "plan-hold"), None)
    if start is None or any(c is None for c in cmds):
        return False
    ramp = cmds[: start + 1]
    falling = all(b < a for a, b in itertools.pairwise(ramp))  # type: ignore[operator]
    return falling and all(r.reason == "plan-hold" and r.battery_cmd_w == 0.0 for r in run[start:])


def show(run: list[CycleRecord]) -> list[tuple[str | None, str | None, float | None]]:
    return [(r.mode, r.reason, r.battery_cmd_w) for r in run]


def events(logs: list[MutableMapping[str, Any]], name: str) -> list[MutableMapping[str, Any]]:
    return [e for e in logs if e["event"] == name]


# --- (a) the loop follows the plan ------------------------------------------------------------------------


async def test_a_plan_that_holds_the_soc_in_vazio_keeps_the_battery_from_discharging() -> None:
    async with running(plan_config()) as h:
        before = await h.cycles(5)  # no plan yet: the paper's rule
        with capture_logs() as logs:
            assert await h.replan()
        held = (await h.cycles(20))[SETTLE:]
    assert paper_rule(before), show(before)
    [updated] = events(logs, "plan.updated")
    assert updated["status"].startswith("optimal") and updated["horizon_h"] == 48.0
    assert updated["forecast"] == "ipma-class" and updated["solve_ms"] >= 0.0
    # the plan keeps the battery for fora de vazio (08:00): the loop holds, the grid covers the load
    assert all(r.reason == "plan-hold" and r.battery_cmd_w is not None and r.battery_cmd_w <= 0.0
               for r in held), [(r.mode, r.reason, r.battery_cmd_w) for r in held]  # fmt: skip
    assert held[-1].grid_w is not None and held[-1].grid_w > 0.9 * LOAD_W
    assert held[-1].soc is not None and held[0].soc is not None and held[-1].soc >= held[0].soc - 0.005
    assert not any(r.overrun for r in held)


async def test_a_planned_grid_charge_charges_the_battery_from_the_grid() -> None:
    async with running(plan_config(dear=0.5), LATE_H) as h:  # dear days: filling up at night pays
        await h.cycles(1)
        assert await h.replan()
        followed = h.service.followed
        assert followed is not None and followed.charge_w[0] > 0.0
        charged = await h.cycles(CHARGE_RAMP_CYCLES)
    # the grid's import rises at the ramp limit (ramp control), then the plan's charge holds
    cmds = [r.battery_cmd_w or 0.0 for r in charged]
    start = next(i for i, r in enumerate(charged) if r.mode == "plan-charge")
    assert all(b < a for a, b in itertools.pairwise(cmds[:start])), show(charged[:start])
    assert all(r.mode == "plan-charge" for r in charged[start:]) and len(charged) - start >= 10
    settled = charged[-1]
    assert settled.battery_cmd_w is not None and settled.battery_cmd_w < -0.5 * followed.charge_w[0]
    assert settled.grid_w is not None and settled.grid_w > LOAD_W + 0.5 * followed.charge_w[0]
    assert settled.battery_w is not None and settled.battery_w < -0.5 * followed.charge_w[0]  # as measured


async def test_a_live_edit_that_rebuilds_the_setpoints_keeps_the_plan() -> None:
    async with running(plan_config()) as h:
        await h.cycles(1)
        assert await h.replan()
        before = (await h.cycles(5))[SETTLE:]
        edited = h.config.model_copy(update={"setpoints": h.config.setpoints.model_copy(
            update={"ramp_limit_pct_per_min": 8.0})})  # fmt: skip
        h.loop.apply_config(edited)  # a new setpoint record, without the plan's fields
        after = await h.cycles(5)
    assert all(r.reason == "plan-hold" for r in before + after), show(before + after)


async def test_a_live_edit_of_the_tariff_takes_effect_at_the_next_replan() -> None:
    async with running(plan_config(), LATE_H) as h:
        await h.cycles(1)
        assert await h.replan()
        t = h.rec.records[-1].t_utc
        assert h.service.guidance(t).charge_w == 0.0  # the example's prices: no grid charge tonight
        dear = plan_config(dear=0.5).model_copy(update={"devices": h.config.devices})
        h.service.apply_config(dear)
        assert h.service.guidance(t).charge_w == 0.0, "the plan in force until the next replan"
        assert await h.replan()
        assert h.service.guidance(t).charge_w > 0.0  # filling up in vazio pays at 0.5 EUR/kWh


async def test_the_load_earlier_runs_measured_is_read_from_the_telemetry(tmp_path: Path) -> None:
    """A restart forecasts the load from the days before it (the telemetry), not from the default."""
    from controller.daemon.telemetry import TelemetryWriter, config_meta

    config = plan_config()
    db = tmp_path / "telemetry.sqlite"
    day = T0_UTC - 86400.0  # 31 December: 2500 W from 00:00 to 01:00, 400 W after
    with TelemetryWriter(db, meta=config_meta(config), retention_days=None) as writer:
        for k in range(0, 7200, 2):
            load = 2500.0 if k < 3600 else 400.0
            assert writer.append(CycleRecord(t_utc=day + k, pv_w=0.0, load_w=load, grid_w=load, soc=0.3,
                                             mode="scm", reason="none", strategy="scm-rr-plan"))  # fmt: skip
        assert writer.flush(timeout_s=60.0)
    service = PlanService(config, clock=lambda: T0_UTC)
    default = service.history.forecast(np.array([T0_UTC, T0_UTC + 3600.0]))
    with capture_logs() as logs:
        assert await service.seed(db, before_utc=T0_UTC) == 3600
        assert await service.seed(tmp_path / "none.sqlite") == 0
    assert default.tolist() == [config.setpoints.plan.default_load_w] * 2
    assert service.history.forecast(np.array([T0_UTC, T0_UTC + 3600.0])).tolist() == [2500.0, 400.0]
    assert [e["event"] for e in logs] == ["plan.history_loaded", "plan.history_unavailable"]


# --- (b) failures fall back to the paper's rule -----------------------------------------------------------


async def test_a_solve_past_its_deadline_falls_back_to_the_paper_rule_and_the_loop_runs_on() -> None:
    async with running(plan_config()) as h:
        await h.cycles(1)
        assert await h.replan()
        held = (await h.cycles(5))[SETTLE:]
        # a live edit of the plan's settings: the next replan takes it, and its solve cannot finish
        h.service.apply_config(plan_config(deadline_s=1e-6).model_copy(update={"devices": h.config.devices}))
        still = await h.cycles(2)  # the edit alone changes nothing: the plan in force holds
        with capture_logs() as logs:
            assert not await h.replan()
        after = await h.cycles(10)
    assert all(r.reason == "plan-hold" for r in held + still)
    [fallback] = events(logs, "plan.fallback")
    assert fallback["log_level"] == "warning" and "\n" not in fallback["reason"]
    assert "deadline" in fallback["reason"] or "time limit" in fallback["reason"], fallback["reason"]
    assert not events(logs, "plan.updated")
    assert h.service.followed is None
    assert len(after) == 10 and paper_rule(after[1:]), show(after)
    summary = h.service.summary(after[-1].t_utc)
    assert summary is not None and not summary["in_force"] and summary["reason"] == fallback["reason"]


async def test_a_pv_forecast_that_cannot_answer_falls_back() -> None:
    """``persistence`` needs a full day of measured PV: a daemon started today has none."""
    async with running(plan_config(forecast="persistence")) as h:
        await h.cycles(1)
        with capture_logs() as logs:
            assert not await h.replan()
        after = await h.cycles(5)
    [fallback] = events(logs, "plan.fallback")
    assert fallback["reason"].startswith("PV forecast: "), fallback["reason"]
    assert paper_rule(after), show(after)


async def test_a_bug_in_the_planner_falls_back_too() -> None:
    def broken(*args: Any, **kwargs: Any) -> FollowedPlan:
        raise KeyError("plan_floor_soc")

    async with running(plan_config(), solver=broken) as h:
        await h.cycles(1)
        with capture_logs() as logs:
            assert not await h.replan()
        after = await h.cycles(5)
    [fallback] = events(logs, "plan.fallback")
    assert fallback["reason"] == "KeyError: 'plan_floor_soc'"
    assert paper_rule(after), show(after)


async def test_a_plan_whose_horizon_has_passed_is_not_in_force() -> None:
    async with running(plan_config()) as h:
        await h.cycles(1)
        assert await h.replan()
        followed = h.service.followed
        assert followed is not None
        end = float(followed.plan.t_utc[-1] + followed.plan.step_s)
    assert h.service.guidance(end - 1.0).in_force
    assert not h.service.guidance(end).in_force
    summary = h.service.summary(end + 60.0)
    assert summary is not None and not summary["in_force"] and "ended at" in summary["reason"]


# --- (c) the solve runs off the loop ----------------------------------------------------------------------


async def test_a_slow_solve_does_not_hold_the_loop_up() -> None:
    """The solve waits for the test's word on its worker thread: were it on the event loop, no cycle could
    run meanwhile (and the test would end at its timeout)."""
    release, entered = threading.Event(), threading.Event()

    def slow(*args: Any, **kwargs: Any) -> FollowedPlan:
        entered.set()
        assert release.wait(WAIT_S), "never released"
        return plan_cycle(*args, **kwargs)

    async with running(plan_config(deadline_s=60.0), solver=slow) as h:
        await h.cycles(1)
        job = asyncio.create_task(h.service.replan("test"))
        assert await asyncio.to_thread(entered.wait, WAIT_S), "the solve never started"
        during = await h.cycles(12)  # the solve is under way all along
        assert not job.done()
        assert h.service.running
        release.set()
        async with asyncio.timeout(WAIT_S):
            assert await job
        after = await h.cycles(20)
    assert len(during) == 12 and not any(r.overrun for r in during) and h.loop.stats.overruns == 0
    assert paper_rule(during), show(during)  # the paper's rule meanwhile
    ticks = [round((b.t_utc - a.t_utc) / 2.0) for a, b in itertools.pairwise(during)]
    assert ticks == [1] * 11, "one cycle per period, none skipped"
    assert holds(after), show(after)


# --- (d) what is shown ------------------------------------------------------------------------------------


async def test_the_status_shows_the_plan_in_force_and_why_there_is_none() -> None:
    async with running(plan_config(dear=0.5), LATE_H) as h:
        first = await h.cycles(1)
        view = LiveView(h.config, plan=h.service)
        view.cycle(first[-1], None)
        waiting = format_status("http://x", Status(200, view.now()))
        assert await h.replan()
        after = await h.cycles(1)
        view.cycle(after[-1], None)
        doc = view.now()
    assert "plan: no plan: no plan yet (paper rule)" in waiting
    plan = doc["plan"]
    assert plan["in_force"] and plan["status"].startswith("optimal") and plan["grid_charge_kwh"] > 0
    assert len(plan["steps"]["t_utc"]) == 192 and plan["steps"]["import_price"][0] == 0.0958
    text = format_status("http://x", Status(200, doc))
    lines = text.splitlines()
    [head] = [line for line in lines if line.startswith("plan in force: made 2018-01-01 04:00")]
    assert "optimal" in head and "PV forecast ipma-class" in head and "kWh planned" in head
    steps = [line for line in lines if line.startswith("  ") and " SOC " in line]
    assert len(steps) == 8 and "import 0.0958 EUR/kWh" in steps[0] and "grid charge 3000 W" in steps[0]


def test_other_strategies_show_no_plan() -> None:
    service = PlanService(Config(), clock=lambda: T0_UTC)
    assert service.summary(T0_UTC) is None and not service.start_pending
    assert LiveView(Config(), plan=service).now()["plan"] is None


# --- the daemon, a process --------------------------------------------------------------------------------


@contextlib.asynccontextmanager
async def plan_daemon(
    tmp_path: Path, ipma_server: IpmaServer
) -> AsyncIterator[tuple[DaemonProcess, int, Path]]:
    """`vrfb-ems run` under scm-rr-plan (a process) against the plant, serving its endpoint on a socket
    this test holds; Open-Meteo (the loopback stand-in) answers 502. Yields once two plans were made."""
    ipma_server.reply(FORECAST_PATH, Reply.raw("<html>Bad Gateway</html>", 502))
    async with sunny_plant() as plant, contextlib.AsyncExitStack() as stack:
        listen = stack.enter_context(listening_socket())
        port = listen.getsockname()[1]
        doc = config_doc(plant, tmp_path / "data", ipma_server.base_url, strategy="scm-rr-plan")
        doc["observability"]["metrics_port"] = port
        doc["tariff"] = yaml.safe_load(BI_DAILY.read_text(encoding="utf-8"))["tariff"]
        doc["setpoints"]["plan"]["replan_min"] = 5.0  # the plant starts at 00:16:40: a replan at 00:20
        om = f"http://127.0.0.1:{ipma_server.port}"
        doc["forecast"]["open_meteo"].update(base_url=om, retries=0, timeout_s=2.0)
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log", listen=listen) as d:
            await wait_for("the replan", lambda: len(d.events("plan.updated")) >= 2, d)
            await wait_for("a healthy endpoint", lambda: healthz(port) == 200, d)
            yield d, port, cfg
            assert await d.stop() == 0, d.log_text()


async def test_the_daemon_plans_at_start_and_shows_it_on_status_and_metrics(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    """The plan is made on ``ipma-class`` (Open-Meteo fails), and says so."""
    async with plan_daemon(tmp_path, ipma_server) as (d, port, cfg):
        res = await asyncio.to_thread(run_status, "--config", str(cfg))
        metrics = await asyncio.to_thread(_get, f"http://127.0.0.1:{port}/metrics")
    updated, replanned = d.events("plan.updated")[:2]
    assert (updated["trigger"], replanned["trigger"]) == ("start", "schedule")
    assert updated["forecast"] == "ipma-class"
    assert "502" in updated["forecast_fallback"]
    assert d.events("pv_forecast.fallback") and not d.events("plan.fallback")
    assert d.events("plan.scheduled")
    names = [e["event"] for e in d.events()]  # the telemetry's history is read before the first plan
    [history] = [n for n in names if n.startswith("plan.history_")]
    assert names.index(history) < names.index("plan.updated")
    assert res.returncode == 0, res.stderr
    [head] = [line for line in res.stdout.splitlines() if line.startswith("plan in force: made ")]
    assert "PV forecast ipma-class (fallback: " in head
    assert "vrfb_ems_plan_in_force 1.0" in metrics
    assert "vrfb_ems_plan_solve_seconds " in metrics


PLAN_JS = """(() => {
  const p = document.getElementById('plan'), svg = document.getElementById('chart-plan');
  return {hidden: document.getElementById('plan-panel').hidden, inForce: p.dataset.inForce,
          text: p.textContent, points: svg.dataset.points, lines: svg.querySelectorAll('polyline').length};
})()"""


@pytest.fixture(scope="module")
def browser_binary() -> str:
    """Headless Chromium, once it has started and answered (else the test is skipped, saying why)."""
    binary = find_chromium()
    why = browser_unusable(binary)
    if why is not None or binary is None:
        pytest.skip(why or "no browser")
    return binary


async def test_the_live_page_shows_the_plan_panel_in_chromium(
    tmp_path: Path, ipma_server: IpmaServer, browser_binary: str
) -> None:
    async with plan_daemon(tmp_path, ipma_server) as (_, port, _cfg):
        shown = await asyncio.to_thread(_plan_panel, browser_binary, port, tmp_path / "page.png")
    assert shown["hidden"] is False and shown["inForce"] == "true"
    assert "PV forecast ipma-class (fallback: " in shown["text"]
    assert int(shown["points"]) >= 180, "the next 48 h of 15-min steps (from the step in force)"
    assert shown["lines"] == 3, "planned SOC, SOC floor, import price"


def _plan_panel(binary: str, port: int, screenshot: Path) -> dict[str, Any]:
    with Browser(binary, width=1280, height=1800) as browser:
        try:
            browser.open(f"http://127.0.0.1:{port}/")
            browser.wait_for("+document.getElementById('chart-plan').dataset.points > 0", timeout_s=WAIT_S)
            shown: dict[str, Any] = browser.evaluate(PLAN_JS)
            browser.screenshot(screenshot)
        except BrowserError as exc:
            raise AssertionError(f"{exc}\n{browser.stderr_tail()}") from exc
    return shown


def _get(url: str) -> str:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as reply:
        return str(reply.read().decode())


@pytest.mark.parametrize("strategy", ["scm-rr-wf"])
def test_no_replan_job_without_the_strategy(strategy: str) -> None:
    import datetime as dt

    from controller.daemon.forecast.driven import CycleScheduler
    from controller.daemon.plan import PLAN_JOB_ID, reschedule_plan_on_edit, start_plan_schedule

    config = plan_config()
    setpoints = config.setpoints.model_copy(update={"strategy": Strategy(strategy)})
    other = config.model_copy(update={"setpoints": setpoints})
    now = dt.datetime.fromtimestamp(T0_UTC + 100.0, dt.UTC)
    scheduler = CycleScheduler(config.site.tz, lambda: now)
    service = PlanService(other, clock=lambda: now.timestamp())
    assert start_plan_schedule(scheduler, service, other) is None and scheduler.get_job(PLAN_JOB_ID) is None
    on_edit = reschedule_plan_on_edit(scheduler, service)
    on_edit(other, config)  # a live edit to scm-rr-plan: the job, at the next quarter hour, and a plan soon
    job = scheduler.get_job(PLAN_JOB_ID)
    assert job is not None and job.next_run_time is not None
    assert job.next_run_time.timestamp() == T0_UTC + 900.0
    assert service.start_pending
    on_edit(config, other)  # and back: no job, no plan
    assert scheduler.get_job(PLAN_JOB_ID) is None
    assert service.summary(T0_UTC) is None
