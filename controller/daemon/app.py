"""`vrfb-ems run`: the daemon. Wires the configuration, the drivers, the control loop and its sinks, the
forecast job, live setpoint edits, signals and systemd together, and shuts down safely.

Start-up: load and validate the configuration, lock the data folder (a second daemon on it is refused
with the PID of the first; `controller.daemon.lock`), open the telemetry database, start the metrics endpoint,
connect the devices (a device that is down is not fatal: the loop's fallback covers it), restore the
persisted forecast decisions and run tonight's decision if it was missed, schedule the daily job (and the
wall-clock check that catches a clock step), send READY=1. Each cycle: take a valid live edit, run the
daily job if it is due when the clock is a simulated one, read-decide-write, record. SIGTERM or SIGINT:
finish the cycle, command the shutdown setpoint, flush the telemetry, close everything, send STOPPING=1,
exit 0. SIGHUP: re-read the configuration file now.

`--shadow` puts a `ShadowInverter` (controller/daemon/shadow.py) between the loop's last guard and the
inverter: the same run, but no write ever reaches the device; telemetry marks its rows `shadow`.

The clock is the system clock in production (`--clock realtime`, as for the plant); `--clock stepped`
lets the software plant set the pace (deterministic hardware-in-the-loop runs) and `--clock accelerated:N`
runs time N times faster.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import inspect
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from config import Config, ConfigError, load_config
from controller.daemon.clock import AcceleratedClock, Clock, PlantSteppedClock, SystemClock
from controller.daemon.config_watch import ConfigWatcher
from controller.daemon.forecast import ForecastService
from controller.daemon.live_config import LiveConfig
from controller.daemon.loop import SHUTDOWN_WRITE_TIMEOUT_S as SHUTDOWN_WRITE_S
from controller.daemon.loop import ControlLoop, Sink
from controller.daemon.plan import PlanCollector, PlanService, reschedule_plan_on_edit, start_plan_schedule
from controller.daemon.record import CycleRecord
from controller.daemon.shadow import ShadowInverter
from controller.decision import Decision
from controller.errors import UserError, as_user_error
from controller.timeutil import ClockKind, ClockSpec, ClockSpecError, parse_instant

if TYPE_CHECKING:
    from controller.daemon.forecast.clockcheck import ClockCheck
    from controller.daemon.forecast.schedule import JobScheduler

log = structlog.get_logger("vrfb_ems.daemon")

SUMMARY_FILE = "run-summary.json"
STOP_DEADLINE_S = 25.0  # the process ends this long after a stop request at the latest (TimeoutStopSec=30)
STOP_TASKS_TIMEOUT_S = 2.0
SHUTDOWN_RETRY_FIRST_S, SHUTDOWN_RETRY_MAX_S = 0.25, 2.0  # the backoff between attempts


DAEMON_CLOCKS = (ClockKind.REALTIME, ClockKind.ACCELERATED, ClockKind.STEPPED)


@dataclass(frozen=True)
class RunOptions:
    """How this run is driven: which clock, and when to stop on its own (tests, HIL, demo)."""

    clock: str = "realtime"  # realtime (the system clock) | stepped (the plant's ticks) | accelerated:N
    origin_utc: float | None = None  # accelerated: the instant the clock starts at (default: now)
    max_cycles: int | None = None
    until_utc: float | None = None  # stop at the first cycle at or after this instant
    shadow: bool = False  # never write to the inverter (controller.daemon.shadow)


def parse_clock(spec: str) -> ClockSpec:
    """The daemon's `--clock`: ``realtime`` (the system clock; ``system`` is accepted too), ``stepped``
    (the software plant's ticks; ``plant-stepped`` is accepted too) or ``accelerated:N``."""
    try:
        return ClockSpec.parse(spec, DAEMON_CLOCKS)
    except ClockSpecError as exc:
        raise ClockSpecError(f"--clock: {exc}") from None


def make_clock(config: Config, options: RunOptions) -> Clock:
    spec = parse_clock(options.clock)
    if spec.kind is ClockKind.STEPPED:
        plant = config.plant
        return PlantSteppedClock(plant.gateway_host, plant.control_port, config.setpoints.control_period_s)
    if spec.kind is ClockKind.ACCELERATED:
        origin = options.origin_utc if options.origin_utc is not None else dt.datetime.now(dt.UTC).timestamp()
        return AcceleratedClock(spec.factor, origin)
    return SystemClock()


DEVICE_ROLES = ("pv_meter", "grid_meter", "battery_inverter")


def _make_unit(config: Config, role: str, endpoint: Any, kw: dict[str, Any], *, revert: bool = True) -> Any:
    from drivers.devices import make_inverter, make_meter

    if role != "battery_inverter":
        return make_meter(endpoint, **kw)
    return make_inverter(
        endpoint,
        revert_s=config.plant.setpoint_timeout_s if revert else None,
        setpoint_keepalive_s=config.daemon.setpoint_keepalive_s,
        **kw,
    )


def _activated_socket() -> socket.socket | None:
    """The HTTP endpoint's socket when the service manager passed one (systemd socket activation: the
    first of $LISTEN_FDS); the variables are then removed, so that no child inherits them."""
    from controller.daemon.systemd import listen_fds

    fds = listen_fds()
    for name in ("LISTEN_PID", "LISTEN_FDS", "LISTEN_FDNAMES"):
        os.environ.pop(name, None)
    if not fds:
        return None
    return socket.socket(fileno=fds[0])


def make_unit(config: Config, role: str, endpoint: Any) -> Any:
    """One device of `role` at `endpoint` on a connection of its own (commissioning one unit of several)."""
    from drivers.modbus import ConnectionPool

    return _make_unit(config, role, endpoint, {"pool": ConnectionPool()})


def make_devices(
    config: Config, monotonic: Callable[[], float] | None = None, *, pool: Any = None
) -> list[Any]:
    """The PV meter, the grid meter and the battery inverter of `config` (no I/O yet).

    A role given as a list (`devices.pv_meters`, ...) is a group of its units (`controller.daemon.units`):
    the loop sees one device per role either way. Devices on one link (the meters behind one gateway,
    inverters behind one gateway) share one connection pool, so one connection and one lock per link.
    `pool`: the connection pool to share (with the PV inverter's driver, `make_curtailment`); a new one by
    default. Raises DeviceMisconfigured for a map that cannot be found or used; `check_devices` lists them
    all.
    """
    import time

    from controller.daemon.units import InverterGroup, MeterGroup
    from drivers.modbus import ConnectionPool

    kw: dict[str, Any] = {"pool": pool if pool is not None else ConnectionPool()}
    if monotonic is not None:
        kw["clock"] = monotonic
    clock = monotonic if monotonic is not None else time.monotonic
    devs = config.devices
    out: list[Any] = []
    for role in ("pv_meter", "grid_meter"):
        units = devs.meters(role)
        made = [(u, _make_unit(config, role, u, kw)) for u in units]
        if getattr(devs, role) is not None:  # the one-device form: the device itself, as ever
            out.append(made[0][1])
        else:
            out.append(MeterGroup(role, made, config, clock))
    inverters = [(u, _make_unit(config, "battery_inverter", u, kw)) for u in devs.inverters()]
    if devs.battery_inverter is not None:
        out.append(inverters[0][1])
    else:
        grid = out[1]
        phase_grid = grid.phase_powers if isinstance(grid, MeterGroup) else None
        revert = config.plant.setpoint_timeout_s
        out.append(InverterGroup(inverters, config, clock, revert_s=revert, phase_grid=phase_grid))
    return out


def make_curtailment(
    config: Config, monotonic: Callable[[], float] | None = None, *, pool: Any = None
) -> Any:
    """The writer of the PV inverter's limit (`controller.daemon.curtailment`), None without a
    devices.pv_inverter (no I/O yet); DeviceMisconfigured for a map that cannot be used. `pool`: the
    other devices' (`make_devices`), so that a PV inverter behind their gateway shares its connection."""
    endpoint = config.devices.pv_inverter
    if endpoint is None:
        return None
    from controller.daemon.curtailment import Curtailment
    from drivers.modbus import ConnectionPool
    from drivers.pv_inverter import make_pv_inverter

    kw: dict[str, Any] = {
        "pool": pool if pool is not None else ConnectionPool(),
        "setpoint_keepalive_s": config.daemon.setpoint_keepalive_s,
    }
    if monotonic is not None:
        kw["clock"] = monotonic
    nameplate = config.site.pv.nameplate_w
    inverter = make_pv_inverter(endpoint, **kw)
    return Curtailment(
        inverter,
        tolerance_w=endpoint.tolerance(nameplate),
        timeout_s=config.daemon.read_timeout_s,
        period_s=config.setpoints.control_period_s,
        time_constant_s=endpoint.response_time_constant_s,
    )


def check_devices(config: Config, file: str) -> None:
    """What `run` checks before it starts, for `check-config` too: the keep-alive below the inverter's
    revert timeout, every device's register map found and valid with the registers of its role.
    ConfigError lists every fault."""
    from config.loader import ConfigIssue
    from drivers.errors import DeviceMisconfigured
    from drivers.modbus import ConnectionPool

    issues = []
    keepalive, revert = config.daemon.setpoint_keepalive_s, config.plant.setpoint_timeout_s
    if keepalive >= revert:
        why = f"{keepalive:g} s must be below the inverter's revert timeout plant.setpoint_timeout_s"
        issues.append(ConfigIssue("daemon.setpoint_keepalive_s", f"{why} ({revert:g} s)"))
    devs = config.devices
    for role in DEVICE_ROLES:
        units = devs.inverters() if role == "battery_inverter" else devs.meters(role)
        for i, unit in enumerate(units):
            try:
                _make_unit(config, role, unit, {"pool": ConnectionPool()}, revert=False)
            except DeviceMisconfigured as exc:
                issues.append(ConfigIssue(f"devices.{devs.unit_field(role, i)}.map", exc.message))
    if devs.pv_inverter is not None:
        try:
            make_curtailment(config)
        except DeviceMisconfigured as exc:
            field = "revert_s" if "revert" in exc.message else "map"
            issues.append(ConfigIssue(f"devices.pv_inverter.{field}", exc.message))
    if issues:
        first = issues[0]
        raise ConfigError(file, first.field, first.reason, more=issues[1:])


class _StopAt:
    """A sink that ends the run at a given instant of the loop's clock."""

    def __init__(self, until_utc: float, stop: asyncio.Event) -> None:
        self.until_utc, self.stop = until_utc, stop

    def cycle(self, record: CycleRecord, decision: Decision) -> None:
        if record.t_utc + 1e-6 >= self.until_utc:
            self.stop.set()


class Daemon:
    """One run of the controller; `await Daemon(...).run()` returns the process exit code."""

    def __init__(self, config: Config, *, config_path: str | None, options: RunOptions | None = None) -> None:
        self.config = config
        self.config_path = config_path
        self.options = options or RunOptions()
        self.stop = asyncio.Event()
        self.clock: Clock = make_clock(config, self.options)
        self.data_dir = Path(config.daemon.data_dir)
        self._closers: list[Callable[[], object]] = []  # closed in reverse order; may return awaitables
        self._pool: Any = None  # the devices' connection pool (`_devices`)
        self.loop: ControlLoop | None = None
        self.scheduler: JobScheduler | None = None  # the 01:30 job's (a simulated clock's: `driven`)
        self._tasks: set[asyncio.Task[object]] = set()  # background jobs (forecast), cancelled at stop
        self._stop_timer: threading.Timer | None = None

    def utc_now(self) -> dt.datetime:
        return dt.datetime.fromtimestamp(self.clock.time(), tz=dt.UTC)

    async def run(self) -> int:
        """Run until stopped; returns the exit code. Whatever happens, what was opened is closed (the data
        folder's lock included) before this returns or raises."""
        try:
            return await self._run()
        finally:
            await self._close_all()
            if self._stop_timer is not None:  # the stop is done: its deadline no longer applies
                self._stop_timer.cancel()

    async def _close_all(self) -> None:
        while self._closers:
            close = self._closers.pop()
            with contextlib.suppress(Exception):
                result = close()
                if inspect.isawaitable(result):
                    await result

    async def _run(self) -> int:
        from controller.daemon.events import EventLog
        from controller.daemon.lock import DeviceLock, written_devices
        from controller.daemon.metrics import (
            Health,
            Metrics,
            MetricsSink,
            max_age_for_period,
            start_metrics_server,
        )
        from controller.daemon.page import make_page
        from controller.daemon.systemd import Notifier, SystemdSink, WatchdogPacer, watchdog_interval_s
        from controller.daemon.telemetry import TelemetrySink, TelemetryWriter

        cfg = self.config
        # Before anything that commands or records: one controller per device, and per data folder.
        if not self.options.shadow:  # a shadow run writes nothing: it may watch beside the controller
            devices = DeviceLock(written_devices(cfg), data_dir=self.data_dir)
            self._closers.append(devices.release)
        self._lock_data_dir()
        notifier = Notifier()
        self._closers.append(notifier.close)
        if isinstance(self.clock, PlantSteppedClock):
            await self.clock.start()
            self._closers.append(self.clock.close)

        writer = TelemetryWriter.from_config(cfg, must_open=False)  # control never waits for its telemetry
        writer.set_strategy(cfg.setpoints.strategy.value)
        self._closers.append(writer.close)
        metrics = Metrics(period_s=cfg.setpoints.control_period_s)
        metrics.set_strategy(cfg.setpoints.strategy.value)
        metrics.bind_telemetry(writer)
        health = Health(max_age_for_period(cfg.setpoints.control_period_s))
        health.watch("telemetry", lambda: writer.failure)
        metrics.bind_health(health)
        forecast = ForecastService(cfg, data_dir=self.data_dir, clock=self.utc_now)
        # scm-rr-plan's plans (made off the event loop); idle under the other strategies
        plan = PlanService(cfg, clock=self.clock.time, decisions=forecast)
        # the live page at / of the endpoint
        page = make_page(cfg, writer.path, forecast, metrics, health, config_path=self.config_path, plan=plan)
        self._closers.append(page.close)
        metrics.registry.register(PlanCollector(plan, page.view.latest_t_utc))
        server = start_metrics_server(cfg.observability, metrics, health, page.routes, _activated_socket())
        if server is not None:
            self._closers.append(server.close)
            log.info("metrics_serving", url=server.url)

        pv_meter, grid_meter, inverter = self._devices()
        # a shadow run writes nothing: the core then decides for the battery alone, as without the device
        curtailment = None
        if not self.options.shadow:
            curtailment = make_curtailment(self.config, self.clock.monotonic, pool=self._pool)
        events = EventLog(cfg)
        watcher = ConfigWatcher(self.config_path, cfg) if self.config_path else None
        sinks: list[Sink] = [
            TelemetrySink(writer, shadow=self.options.shadow),
            MetricsSink(metrics, health),
            SystemdSink(notifier, WatchdogPacer(notifier, watchdog_interval_s())),
            page.view,  # the state in force, and the decision in force on /metrics
            events,  # night charge, mode changes, the daily summary in the log
            plan,  # the measured load, PV and SOC the next plan starts from
        ]
        if self.options.until_utc is not None:
            sinks.append(_StopAt(self.options.until_utc, self.stop))

        # Who takes a live edit: each part subscribes where it is built (the scheduler further down).
        live = LiveConfig(cfg)
        live.subscribe("daemon", lambda old, new: setattr(self, "config", new))
        live.subscribe("forecast", lambda old, new: forecast.update_setpoints(new.setpoints))
        live.subscribe("telemetry", lambda old, new: writer.apply_config(new))
        live.subscribe("metrics", lambda old, new: metrics.apply_config(new))
        live.subscribe("page", lambda old, new: page.apply_config(new))
        live.subscribe("events", lambda old, new: events.apply_config(new))

        def before_cycle() -> None:
            if watcher is None:
                return
            new = watcher.poll()
            if new is not None:
                live.publish(new)
                metrics.config_reload(True)
            elif watcher.refused:
                metrics.config_reload(False)
                watcher.refused = 0

        scheduler, check, forecast_start = self._forecast_schedule(forecast)
        plan_scheduler, plan_start = self._plan_schedule(plan, scheduler, writer.path)

        async def cycle_start() -> None:
            if forecast_start is not None:
                await forecast_start()
            await plan_start()

        self.loop = loop = ControlLoop(
            cfg,
            pv_meter=pv_meter,
            grid_meter=grid_meter,
            inverter=inverter,
            clock=self.clock,
            forecast=forecast,
            sinks=sinks,
            before_cycle=before_cycle,
            on_cycle_start=cycle_start,
            curtailment=curtailment,
            plan=plan,
        )
        live.subscribe("loop", lambda old, new: loop.apply_config(new))
        self._install_signals(watcher)

        from controller.daemon.forecast.schedule import reschedule_on_edit, start_forecast_schedule

        if self._stepped:  # the plant's clock does not move while this runs: deterministic
            await self._until_stopped(forecast.run_missed(self.utc_now()))
        else:  # a missed decision retries IPMA until the charge start: in the background, never in the
            # way of the control loop (which passes "not decided yet" to the core meanwhile)
            self._background(forecast.run_missed(self.utc_now()), "forecast-missed-run")
        start_forecast_schedule(scheduler, forecast, cfg)
        live.subscribe("scheduler", reschedule_on_edit(scheduler, forecast))
        start_plan_schedule(plan_scheduler, plan, cfg)  # no job unless the strategy is scm-rr-plan
        live.subscribe("plan", reschedule_plan_on_edit(plan_scheduler, plan))
        # APScheduler sleeps its waits on the monotonic clock: the check (every 30 s) catches a step of the
        # wall clock; on the stepped clock the loop runs it at each cycle instead (`cycle_start`)
        if not self._stepped:
            self._background(check.run(), "forecast-clock-check")

        sp = cfg.setpoints
        log.info(
            "daemon_started",
            strategy=sp.strategy.value,
            period_s=sp.control_period_s,
            clock=self.options.clock,
            data_dir=str(self.data_dir),
            config=self.config_path or "embedded defaults",
            shadow=self.options.shadow,
        )
        if self.options.shadow:
            log.warning("shadow_mode", detail="nothing is written to the inverter; commands are recorded")
        shadow = "SHADOW, no writes: " if self.options.shadow else ""
        notifier.ready(f"{shadow}running {sp.strategy.value}, period {sp.control_period_s:g} s")
        try:
            await loop.run(self.stop, self.options.max_cycles)
        finally:
            self._arm_stop_deadline()
            notifier.stopping("stopping: commanding the shutdown setpoint")
            for timer in {id(scheduler): scheduler, id(plan_scheduler): plan_scheduler}.values():
                if timer.running:
                    timer.shutdown(wait=False)
            await self._cancel_background()
            confirmed = await self._shutdown(loop)
            with contextlib.suppress(Exception):  # the PV inverter's limit released (logged either way)
                await loop.release_pv_limit()
            if isinstance(inverter, ShadowInverter):
                log.info("shadow_summary", writes_withheld=inverter.withheld, keepalives=inverter.keepalives)
            with contextlib.suppress(Exception):  # the day so far, a night charge cut short
                events.close()
            with contextlib.suppress(Exception):  # the last step's energy
                metrics.finish_energy()
            self._write_summary(loop, metrics.energy_totals_j(), confirmed)
            for device in (pv_meter, grid_meter, inverter, curtailment):
                with contextlib.suppress(Exception):
                    if device is not None:
                        await device.close()
            await self._close_all()  # the data folder's lock last
            log.info("daemon_stopped", cycles=loop.stats.cycles, overruns=loop.stats.overruns,
                     shutdown_confirmed=confirmed)  # fmt: skip
        return 0 if confirmed else 1

    def _lock_data_dir(self) -> None:
        """The data folder's lock; a folder that cannot be made or written (a full or read-only disk) does
        not stop the control of the battery: the daemon runs on, its telemetry degraded (the device
        locks still keep it the only controller)."""
        from controller.daemon.lock import DataDirInUse, DataDirLock

        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            lock = DataDirLock(self.data_dir)
        except DataDirInUse:
            raise
        except OSError as exc:
            error = f"{type(exc).__name__}: {exc}"
            log.error("data_dir_unavailable", data_dir=str(self.data_dir), error=error,
                      detail="control goes on; telemetry and the forecast's file are degraded")  # fmt: skip
            return
        if not lock.pid_written:
            log.warning("data_dir_lock_without_pid", data_dir=str(self.data_dir), detail="the disk is full")
        self._closers.append(lock.release)

    def _devices(self) -> tuple[Any, Any, Any]:
        # Request timeouts are per endpoint (devices.*.timeout_s). The keep-alive and the reconnect backoff
        # run on the loop's clock: under a simulated clock the inverter's revert timeout is simulated too.
        from drivers.modbus import ConnectionPool

        self._pool = ConnectionPool()  # one connection and one lock per link, the PV inverter's included
        pv, grid, inverter = make_devices(self.config, self.clock.monotonic, pool=self._pool)
        if self.options.shadow:  # inside the loop's guard: every write path ends here, keep-alive included
            keepalive = self.config.daemon.setpoint_keepalive_s
            inverter = ShadowInverter(inverter, keepalive_s=keepalive, clock=self.clock.monotonic)
        return pv, grid, inverter

    def _forecast_schedule(
        self, forecast: ForecastService
    ) -> tuple[JobScheduler, ClockCheck, Callable[[], Awaitable[None]] | None]:
        """The daily job's scheduler, the wall-clock check, and what the loop runs at each cycle start.

        On the system clock: APScheduler's `AsyncIOScheduler` and its own timer, the check every 30 s in
        the background (`clockcheck`). On a simulated clock APScheduler would read the system clock and
        sleep on the event loop's: a `CycleScheduler` takes its place (`driven`), with the same trigger
        and job, on the daemon's clock, run at each cycle start. On the plant's stepped clock the cycle
        waits for the job (within a deadline) and runs the check, so a run is deterministic; on an
        accelerated one the job runs in the background and the check every 30 s, as in production.
        """
        from controller.daemon.forecast.clockcheck import ClockCheck

        if isinstance(self.clock, SystemClock):
            from controller.daemon.forecast.schedule import make_scheduler

            self.scheduler = scheduler = make_scheduler(self.config)
            return scheduler, ClockCheck(forecast, scheduler, monotonic=self.clock.monotonic), None
        from controller.daemon.forecast.driven import CycleScheduler

        self.scheduler = cycle = CycleScheduler(self.config.site.tz, self.utc_now)
        check = ClockCheck(forecast, cycle, monotonic=self.clock.monotonic)
        if not self._stepped:
            return cycle, check, cycle.run_pending
        fc = self.config.forecast
        wait_s = (fc.retries + 1) * fc.timeout_s + fc.retries * fc.backoff_max_s + 60.0  # the longest run

        async def cycle_start() -> None:
            await self._until_stopped(cycle.run_pending(wait_s=wait_s))
            await self._until_stopped(check.check())

        return cycle, check, cycle_start

    def _plan_schedule(
        self, plan: PlanService, scheduler: JobScheduler, telemetry_db: str | Path
    ) -> tuple[JobScheduler, Callable[[], Awaitable[None]]]:
        """The replan job's scheduler, and what the loop runs at each cycle start for the plan.

        On the system clock the job shares the forecast's `AsyncIOScheduler`. On a simulated clock it has
        a `CycleScheduler` of its own, run at each cycle start without waiting: a replan never holds the
        loop up, on any clock. The plan at start is made once a cycle has read the SOC, after the load and PV
        earlier runs measured have been read from the telemetry (the load forecast's history): in the
        background, but awaited on the plant's stepped clock (deterministic runs; the plant waits).
        """
        from controller.daemon.forecast.driven import CycleScheduler

        timer: JobScheduler = scheduler
        cycles: CycleScheduler | None = None
        if not isinstance(self.clock, SystemClock):
            timer = cycles = CycleScheduler(self.config.site.tz, self.utc_now)

        seeded = False

        async def start() -> None:
            nonlocal seeded
            if not seeded:  # once: the load earlier runs measured, up to this run's first cycle
                seeded = True
                await plan.seed(telemetry_db, before_utc=plan.first_utc)
            await plan.replan("start")

        async def plan_start() -> None:
            if plan.start_pending and plan.soc is not None:
                plan.start_pending = False
                if self._stepped:
                    await self._until_stopped(start())
                else:
                    self._background(start(), "plan-start")
            if cycles is not None:
                await cycles.run_pending()

        return timer, plan_start

    @property
    def _stepped(self) -> bool:
        return isinstance(self.clock, PlantSteppedClock)

    def _background(self, job: Coroutine[Any, Any, object], name: str) -> None:
        task = asyncio.create_task(job, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _until_stopped(self, job: Awaitable[object]) -> None:
        """Await `job`, but no longer than until a stop is requested (then it is cancelled)."""
        task = asyncio.ensure_future(job)
        stopper = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (task, stopper):
                t.cancel()
            await asyncio.gather(task, stopper, return_exceptions=True)

    async def _cancel_background(self) -> None:
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:  # each is an asyncio wait (IPMA under its deadline): cancelled at once
            await asyncio.wait(tasks, timeout=STOP_TASKS_TIMEOUT_S)

    def _arm_stop_deadline(self) -> None:
        """From the stop request on, the process ends within STOP_DEADLINE_S whatever its parts do: a last
        resort (below systemd's TimeoutStopSec) for a thread stuck in the kernel, e.g. on a dead disk."""
        if self._stop_timer is not None:
            return

        def force_exit() -> None:
            log.error("stop_deadline_exceeded", after_s=STOP_DEADLINE_S, detail="exit without a clean stop")
            with contextlib.suppress(Exception):
                sys.stdout.flush()
                sys.stderr.flush()
            os._exit(1)

        self._stop_timer = threading.Timer(STOP_DEADLINE_S, force_exit)
        self._stop_timer.daemon = True
        self._stop_timer.start()

    def _install_signals(self, watcher: ConfigWatcher | None) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._on_stop_signal, sig)
        if watcher is not None:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signal.SIGHUP, self._on_reload_signal, watcher)

    def _on_stop_signal(self, sig: signal.Signals) -> None:
        log.info("stop_requested", signal=sig.name)
        self.stop.set()
        self._arm_stop_deadline()

    def _on_reload_signal(self, watcher: ConfigWatcher) -> None:
        log.info("reload_requested", signal="SIGHUP")
        watcher.request_reload()

    async def _shutdown(self, loop: ControlLoop) -> bool:
        """Command the shutdown setpoint until the inverter confirms it (the write read back), retrying
        with backoff for `daemon.shutdown_timeout_s` of wall time; whether it was confirmed."""
        watts = self.config.daemon.shutdown_power_w
        event = "shutdown_setpoint_withheld" if self.options.shadow else "shutdown_setpoint_written"
        deadline = time.monotonic() + self.config.daemon.shutdown_timeout_s
        delay, attempts, error = SHUTDOWN_RETRY_FIRST_S, 0, ""
        while True:
            attempts += 1
            left = deadline - time.monotonic()
            try:
                clamp = await loop.command_shutdown(watts, timeout_s=max(min(SHUTDOWN_WRITE_S, left), 0.1))
            except Exception as exc:  # the device does not answer (yet): again, until the budget is spent
                error = f"{type(exc).__name__}: {exc}"
            else:
                fields: dict[str, Any] = {"power_w": clamp.written_w, "confirmed": True, "attempts": attempts}
                if clamp.bit:
                    log.warning(event, clamped=clamp.describe(), **fields)
                else:
                    log.info(event, **fields)
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                break
            await asyncio.sleep(min(delay, left))
            delay = min(2.0 * delay, SHUTDOWN_RETRY_MAX_S)
        log.error(
            "shutdown_setpoint_unconfirmed",
            power_w=watts,
            confirmed=False,
            attempts=attempts,
            error=error,
            detail="the inverter was not told; it falls back by its own revert timeout, if it has one",
        )
        return False

    def _write_summary(self, loop: ControlLoop, energy_j: dict[str, float], shutdown_confirmed: bool) -> None:
        summary = {
            "shutdown_confirmed": shutdown_confirmed,
            "cycles": loop.stats.cycles,
            "overruns": loop.stats.overruns,
            "faults": loop.stats.faults,
            "last_cycle_ms": round(loop.stats.last_cycle_ms, 3),
            "energy_j": energy_j,  # the vrfb_ems_energy_joules_total counters at the stop
        }
        with contextlib.suppress(OSError):
            (self.data_dir / SUMMARY_FILE).write_text(json.dumps(summary) + "\n", encoding="utf-8")


def run_daemon(
    config_path: str | None,
    clock: str = "realtime",
    *,
    start: str | None = None,
    max_cycles: int | None = None,
    until: str | None = None,
    log_level: str | None = None,
    shadow: bool = False,
) -> int:
    """Run the daemon until it stops; its exit code (0 after a clean stop).

    Raises UserError: exit code 2 for a configuration or usage error (the checks of `check-config`,
    register maps included), 1 when it cannot start (the data folder, the plant clock).
    """
    from controller.daemon.logging import configure_logging

    configure_logging(log_level or "info", json=True)
    with as_user_error(ConfigError, ClockSpecError, ValueError):
        config = load_config(config_path)
        check_devices(config, config_path or "embedded defaults")
        if log_level is None and config.observability.log_level != "info":
            configure_logging(config.observability.log_level, json=True)
        parse_clock(clock)
        options = RunOptions(
            clock=clock,
            origin_utc=_instant(start, "--start"),
            max_cycles=max_cycles,
            until_utc=_instant(until, "--until"),
            shadow=shadow,
        )
    from controller.daemon.telemetry import TelemetryError
    from drivers.errors import DeviceMisconfigured

    try:
        return asyncio.run(Daemon(config, config_path=config_path, options=options).run())
    except (OSError, TelemetryError, DeviceMisconfigured) as exc:  # the data folder, the plant clock, a map
        log.error("daemon_start_failed", error=f"{type(exc).__name__}: {exc}")
        raise UserError(f"cannot start: {exc}", exit_code=1) from exc


def _instant(value: str | None, name: str) -> float | None:
    return None if value is None else parse_instant(value, name).timestamp()
