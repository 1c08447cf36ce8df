"""The software plant: Modbus TCP servers for the PV meter, the grid meter and the battery inverter, backed
by the VRFB model and a replay of the PV and load profiles, with fault injection.

    async with Plant(config, clock="stepped", meters_port=0, inverter_port=0, control_port=0) as plant:
        plant.ports            # the bound ports (0 = a free port was picked)
        plant.tick()           # stepped clock: one control period
        plant.state            # plant time, SOC, powers, setpoint, faults
        plant.inject("inverter", "silent"); plant.clear("inverter")
        plant.registers("pv-meter").set("active_power", -1234)

With `truth=FILE` the plant writes its true state once per control period of plant time (see
simulator/plant/truth.py), flushed on stop.

Everything runs on the event loop that enters the plant: a tick writes every register of a device in one
synchronous step, so a Modbus request never sees half an update.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from config.schema import Config
from controller.timeutil import iso_utc, parse_instant
from drivers.errors import DriverError, InvalidValue
from drivers.registermap import load_register_map
from simulator.plant.clock import ClockKind, ClockSpec, WallClock, plant_clock
from simulator.plant.control_http import ControlError, ControlServer
from simulator.plant.devices import (
    DeviceRegisters,
    InverterContext,
    circutor_values,
    grid_meter_reading,
    ingeteam_values,
    pv_meter_reading,
    sunspec_values,
)
from simulator.plant.faults import DeviceName, Fault, FaultError, FaultKind, make_fault
from simulator.plant.image import RegisterTable
from simulator.plant.inverter_commands import (
    EXC_ILLEGAL_VALUE,
    IngeteamControls,
    InverterControls,
    SunSpecControls,
)
from simulator.plant.physics import Physics, PhysicsError, ReplayedProfiles, Snapshot
from simulator.plant.server import PlantModbusServer
from simulator.plant.truth import TruthLog, TruthLogError

log = logging.getLogger(__name__)

METER_MAP = "circutor-cvm-1d"
WALL_TICK_S = 0.05  # realtime / accelerated: the plant advances (and republishes) this often, wall time
PUBLISH_PER_PERIOD = 4  # ... and at least this often per control period of plant time (accelerated)
WALL_TICK_MIN_S = 0.001


class PlantError(RuntimeError):
    """The plant cannot start: a port in use, a bad start time, an unknown map."""


@dataclass(frozen=True)
class ServedDevice:
    """One device the plant serves."""

    name: DeviceName
    host: str
    port: int
    device_id: int
    map: str

    def describe(self) -> str:
        where = f"{self.host}:{self.port}"
        return f"{self.name.value:<10}  modbus-tcp {where}  device id {self.device_id}  map {self.map}"

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name.value, "host": self.host, "port": self.port, "device_id": self.device_id,
                "map": self.map}  # fmt: skip


@dataclass(frozen=True)
class PlantPorts:
    meters: int
    inverter: int
    control: int | None  # None: no control interface


@dataclass(frozen=True)
class PlantState:
    """The plant at one instant, as `GET /state` reports it."""

    clock: str
    snapshot: Snapshot
    faults: dict[DeviceName, Fault]

    def __getattr__(self, name: str) -> Any:  # state.soc, state.grid_w, ... straight from the snapshot
        return getattr(self.snapshot, name)

    @property
    def t_iso(self) -> str:
        return iso_utc(self.snapshot.t_utc)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"clock": self.clock, "t_iso": self.t_iso}
        out.update({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in asdict(self.snapshot).items()})  # fmt: skip
        out["faults"] = {d.value: (f.to_json() if (f := self.faults.get(d)) else None) for d in DeviceName}
        return out


def parse_start(start: str | float | dt.datetime | None) -> float | None:
    """An instant of the profiles: ISO 8601 (without an offset: UTC, as for every vrfb-ems command), an
    aware datetime, or UTC seconds."""
    if start is None or isinstance(start, int | float):
        return None if start is None else float(start)
    if isinstance(start, str):
        try:
            return parse_instant(start.strip(), "start").timestamp()
        except ValueError as exc:
            raise PlantError(f"start {start!r} is not an ISO 8601 date-time") from exc
    return (start if start.tzinfo is not None else start.replace(tzinfo=dt.UTC)).timestamp()


class _Device:
    """A served device: its registers, its fault, and how it renders a snapshot."""

    def __init__(
        self, name: DeviceName, regs: DeviceRegisters, render: Callable[[Snapshot], dict[str, float]]
    ) -> None:
        self.name = name
        self.regs = regs
        self.render = render
        self.fault: Fault | None = None

    def publish(self, snapshot: Snapshot) -> None:
        fault = self.fault
        if fault is not None and fault.kind is FaultKind.FREEZE:
            return
        if fault is not None and fault.kind is FaultKind.GARBAGE and fault.pattern is not None:
            self.regs.commit(self.regs.render_garbage(fault.pattern, snapshot.tick))
            return
        values = self.render(snapshot)
        self.regs.commit(self.regs.render(values), values)


class Plant:
    """The software plant; an async context manager (or `await start()` / `await stop()`).

    Parameters
    ----------
    config : the site configuration (the defaults of the reference site when None).
    clock : "realtime", "accelerated:N" or "stepped" (or a ClockSpec).
    start : the profile instant plant time 0 replays (ISO 8601, UTC seconds or datetime); default the
        first sample of the profiles.
    profiles : PV and load to replay; default the embedded demo week at the control period.
    initial_soc : default config.battery.initial_soc.
    host, meters_port, inverter_port, control_port : default config.plant; a port of 0 picks a free port
        (see `ports`). The control interface is off when `control` is False, or when config.plant's
        control_port is 0 and no control_port is given.
    truth : a file for the truth log (CSV, or SQLite for .sqlite/.sqlite3/.db), opened at start, one row
        at start and one per control period of plant time, flushed and closed at stop.
    """

    def __init__(
        self,
        config: Config | None = None,
        clock: str | ClockSpec = "realtime",
        *,
        start: str | float | dt.datetime | None = None,
        profiles: ReplayedProfiles | None = None,
        initial_soc: float | None = None,
        host: str | None = None,
        meters_port: int | None = None,
        inverter_port: int | None = None,
        control_port: int | None = None,
        control: bool = True,
        truth: str | Path | None = None,
    ) -> None:
        self.config = config if config is not None else Config()
        self.clock = plant_clock(clock)
        plant_cfg = self.config.plant
        self.period_s = float(self.config.setpoints.control_period_s)
        self.host = host if host is not None else plant_cfg.gateway_host
        self._want_ports = (
            plant_cfg.meters_port if meters_port is None else meters_port,
            plant_cfg.inverter_port if inverter_port is None else inverter_port,
        )
        ctl = plant_cfg.control_port if control_port is None else control_port
        self._want_control: int | None = ctl if control and (control_port is not None or ctl != 0) else None
        try:
            if profiles is None:
                from simulator.profiles import demo_week

                profiles = demo_week(self.period_s, self.config.site)
            start_utc = parse_start(start)
            self.physics = Physics(self.config, profiles, start_utc, initial_soc)
        except (PhysicsError, ValueError) as exc:  # ProfileError is a ValueError
            raise PlantError(str(exc)) from exc
        self._devices = self._build_devices()
        self._servers: list[PlantModbusServer] = []
        self._control: ControlServer | None = None
        self._task: asyncio.Task[None] | None = None
        self._reverted_applied = False
        self._started = False
        self.truth_path = None if truth is None else Path(truth)
        self._truth: TruthLog | None = None
        self.truth_error: str | None = None  # why the truth log stopped, when it failed while running
        self._truth_periods = 0  # control periods of plant time logged so far
        self._publish_all()

    # -- construction ----------------------------------------------------------------------------------

    def _build_devices(self) -> dict[DeviceName, _Device]:
        cfg = self.config
        devs = cfg.devices
        bat = cfg.battery
        try:
            meter_map = load_register_map(METER_MAP)
            inverter_map = load_register_map(cfg.plant.inverter_map)
        except DriverError as exc:
            raise PlantError(str(exc)) from exc
        pv_ep, grid_ep, inv_ep = devs.meters("pv_meter")[0], devs.meters("grid_meter")[0], devs.inverters()[0]
        pv_id, grid_id, inv_id = pv_ep.device_id, grid_ep.device_id, inv_ep.device_id
        if pv_id == grid_id:
            raise PlantError(f"the PV meter and the grid meter share device id {pv_id} on the gateway")
        # Serve what a device configured as in `devices` sends: a negated endpoint gets negated values.
        pv_sign = -1.0 if pv_ep.invert_power else 1.0
        grid_sign = -1.0 if grid_ep.invert_power else 1.0
        ctx = InverterContext(
            device_id=inv_id,
            ocv_v=self.physics.model.ocv_v,  # the battery model's Nernst voltage: one formula
            efficiency=bat.ac_dc_efficiency,
            standby_w=bat.standby_w,
            charge_power_max_w=bat.charge_power_max_w,
            discharge_power_max_w=bat.discharge_power_max_w,
            battery_sign=-1.0 if inv_ep.invert_power else 1.0,
        )
        inv_regs = DeviceRegisters(inverter_map, inv_id)
        controls: InverterControls
        if cfg.plant.inverter_map == "sunspec":
            controls = SunSpecControls(bat.charge_power_max_w, cfg.plant.setpoint_timeout_s)

            def render_inverter(s: Snapshot) -> dict[str, float]:
                return sunspec_values(s, ctx)
        else:
            controls = IngeteamControls(max_charge_current_a=round(bat.charge_power_max_w / ctx.ocv_v(0.5)))

            def render_inverter(s: Snapshot) -> dict[str, float]:
                return ingeteam_values(s, ctx)

        controls.initialise(inv_regs)
        self._controls = controls
        self._inverter_regs = inv_regs
        inv_regs.image.on_client_write(self._on_inverter_write)
        return {
            DeviceName.PV_METER: _Device(
                DeviceName.PV_METER,
                DeviceRegisters(meter_map, pv_id),
                lambda s: circutor_values(pv_meter_reading(s, pv_sign)),
            ),
            DeviceName.GRID_METER: _Device(
                DeviceName.GRID_METER,
                DeviceRegisters(meter_map, grid_id),
                lambda s: circutor_values(grid_meter_reading(s, grid_sign)),
            ),
            DeviceName.INVERTER: _Device(DeviceName.INVERTER, inv_regs, render_inverter),
        }

    # -- life cycle ------------------------------------------------------------------------------------

    async def start(self) -> None:
        if self._started:
            return
        meters = [self._devices[DeviceName.PV_METER], self._devices[DeviceName.GRID_METER]]
        inverter = [self._devices[DeviceName.INVERTER]]
        try:
            for devices, port in zip((meters, inverter), self._want_ports, strict=True):
                server = PlantModbusServer(
                    [d.regs.image.sim_device(d.regs.device_id) for d in devices],
                    self.host,
                    port,
                    self._fault_lookup(devices),
                )
                try:
                    await server.start()
                except RuntimeError as exc:
                    raise PlantError(
                        f"cannot serve Modbus TCP on {self.host}:{port}: is the port in use?"
                    ) from exc
                self._servers.append(server)
            if self._want_control is not None:
                self._control = ControlServer(self, self.host, self._want_control)
                try:
                    await self._control.start()
                except OSError as exc:
                    self._control = None
                    where = f"{self.host}:{self._want_control}"
                    raise PlantError(
                        f"cannot serve the control interface on {where}: {exc.strerror}"
                    ) from exc
            if self.truth_path is not None:
                try:
                    self._truth = TruthLog(self.truth_path)
                except TruthLogError as exc:
                    raise PlantError(str(exc)) from exc
                self._truth.append(self.physics.snapshot)
        except BaseException:
            await self._close_servers()
            raise
        self._started = True
        if not self.clock.stepped:
            self._task = asyncio.get_running_loop().create_task(self._run_wall_clock(), name="plant clock")
        log.info("plant started: %s", "; ".join(d.describe() for d in self.served()))

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await self._close_servers()
        self._started = False

    async def _close_servers(self) -> None:
        if self._truth is not None:
            truth, self._truth = self._truth, None
            try:
                truth.close()
            except TruthLogError as exc:
                self._truth_failed(exc)
        if self._control is not None:
            await self._control.stop()
            self._control = None
        for server in self._servers:
            await server.stop()
        self._servers.clear()

    async def __aenter__(self) -> Plant:
        await self.start()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.stop()

    async def serve_forever(self) -> None:
        """Run until cancelled."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.stop()

    # -- what is served --------------------------------------------------------------------------------

    @property
    def ports(self) -> PlantPorts:
        if not self._servers:
            raise PlantError("the plant is not started")
        return PlantPorts(
            self._servers[0].port,
            self._servers[1].port,
            None if self._control is None else self._control.port,
        )

    def served(self) -> list[ServedDevice]:
        ports = (self._servers[0].port, self._servers[1].port) if self._servers else self._want_ports
        out = []
        for name, port in (
            (DeviceName.PV_METER, ports[0]),
            (DeviceName.GRID_METER, ports[0]),
            (DeviceName.INVERTER, ports[1]),
        ):
            d = self._devices[name]
            out.append(ServedDevice(name, self.host, port, d.regs.device_id, d.regs.map.device))
        return out

    def describe(self) -> list[str]:
        """One line per served device, then the control interface, the truth log and the clock."""
        lines = [d.describe() for d in self.served()]
        if self._control is not None:
            lines.append(f"{'control':<10}  http {self._control.url}  (GET /state, POST /fault, POST /tick)")
        if self.truth_path is not None:
            kind = "sqlite" if self._truth is not None and self._truth.sqlite else "csv"
            lines.append(f"{'truth':<10}  {kind} {self.truth_path}")
        replay = self.physics.replay
        lines.append(
            f"{'clock':<10}  {self.clock}, control period {self.period_s:g} s, "
            f"start {iso_utc(replay.start_utc)}, "
            f"profiles {iso_utc(replay.first_utc)} + {replay.span_s / 86400:g} d (looped)"
        )
        return lines

    def registers(self, device: DeviceName | str) -> DeviceRegisters:
        """The register store of a device (tests: write values in, read what clients wrote)."""
        return self._device(device).regs

    def connection_count(self, device: DeviceName | str) -> int:
        server = self._server_of(self._device(device).name)
        return server.connection_count if server is not None else 0

    # -- state -----------------------------------------------------------------------------------------

    @property
    def state(self) -> PlantState:
        faults = {n: d.fault for n, d in self._devices.items() if d.fault is not None}
        return PlantState(str(self.clock), self.physics.snapshot, faults)

    # -- time ------------------------------------------------------------------------------------------

    def tick(self, n: int = 1) -> PlantState:
        """Stepped clock: advance exactly `n` control periods; returns the new state."""
        if not self.clock.stepped:
            raise PlantError(f"tick() needs the stepped clock; this plant runs {self.clock}")
        if n < 1:
            raise PlantError(f"tick count must be >= 1, got {n}")
        for _ in range(n):
            self._advance(self.period_s)
        self._publish_all()
        return self.state

    def _advance(self, dt_s: float) -> None:
        """Advance plant time, landing on each control-period boundary to log the truth there."""
        t_end = self.physics.t_s + dt_s
        while True:
            boundary = (self._truth_periods + 1) * self.period_s
            remaining = t_end - self.physics.t_s
            if remaining <= 1e-9:
                break
            if boundary - self.physics.t_s <= remaining + 1e-9:  # the boundary falls within this step
                self.physics.advance(max(boundary - self.physics.t_s, 0.0))
                self._after_advance()
                self._truth_periods += 1
                self._log_truth()
            else:
                self.physics.advance(remaining)
                self._after_advance()
                break

    def _log_truth(self) -> None:
        if self._truth is None:
            return
        try:
            self._truth.append(self.physics.snapshot)
        except TruthLogError as exc:
            self._truth_failed(exc)

    def _truth_failed(self, exc: TruthLogError) -> None:
        log.error("plant: the truth log stopped: %s", exc)
        self.truth_error = str(exc)
        if self._truth is not None:
            truth, self._truth = self._truth, None
            with contextlib.suppress(TruthLogError):
                truth.close()

    def _after_advance(self) -> None:
        s = self.physics.snapshot
        if s.reverted and not self._reverted_applied:
            self._controls.revert(self._inverter_regs)
            self._reverted_applied = True
            log.info("plant: setpoint %.0f W not refreshed within the timeout: reverted to 0 W", s.setpoint_w)

    async def _run_wall_clock(self) -> None:
        wall = WallClock(self.clock.factor)
        behind_logged = False
        # A real meter refreshes its registers many times per control period; so must an accelerated
        # plant, or a reading would hold still across cycles and look frozen to the daemon.
        tick_s = max(
            WALL_TICK_MIN_S, min(WALL_TICK_S, self.period_s / (PUBLISH_PER_PERIOD * self.clock.factor))
        )
        while True:
            target = wall.plant_time()
            dt_s = target - self.physics.t_s
            if dt_s > 0:
                budget = max(self.clock.factor * WALL_TICK_S * 4, self.period_s)
                if dt_s > budget:  # more than the CPU gives: keep serving, let plant time lag
                    if not behind_logged:
                        log.warning(
                            "plant: %s is faster than this machine can integrate; lagging", self.clock
                        )
                        behind_logged = True
                    dt_s = budget
                self._advance(dt_s)
                self._publish_all()
            await asyncio.sleep(tick_s)

    def _publish_all(self) -> None:
        snapshot = self.physics.snapshot
        for d in self._devices.values():
            d.publish(snapshot)

    # -- writes from clients -------------------------------------------------------------------------

    def _on_inverter_write(self, table: RegisterTable, address: int, values: list[int]) -> int | None:
        try:
            cmd = self._controls.on_write(self._inverter_regs, table, address, len(values))
        except InvalidValue as exc:
            log.info("plant: inverter refuses a write to %s %d: %s", table.value, address, exc)
            return EXC_ILLEGAL_VALUE
        if cmd.floor_soc is not None:
            self.physics.set_discharge_floor(cmd.floor_soc)
        if cmd.setpoint_w is not None:
            self.physics.write_setpoint(cmd.setpoint_w, cmd.timeout_s)
            self._reverted_applied = False
        if cmd.floor_soc is not None:  # the available discharge power the inverter reports changes
            self._devices[DeviceName.INVERTER].publish(self.physics.snapshot)
        return None

    # -- faults ----------------------------------------------------------------------------------------

    def inject(
        self,
        device: DeviceName | str,
        kind: FaultKind | str,
        *,
        code: int | None = None,
        pattern: str | None = None,
    ) -> None:
        """Switch a device's fault (kind `clear` removes it); device "all" applies to every device."""
        if isinstance(device, str) and device.strip().lower() == "all":
            for name in DeviceName:
                self.inject(name, kind, code=code, pattern=pattern)
            return
        name, fault = make_fault(device, kind, code, pattern)
        d = self._devices[name]
        if d.fault == fault:
            return
        d.fault = fault
        log.warning("plant: %s fault: %s", name.value, "cleared" if fault is None else fault)
        server = self._server_of(name)
        if (
            fault is not None
            and fault.kind is FaultKind.DROP
            and server is not None
            and server.drops_every_connection()
        ):
            server.close_connections()
        if fault is None or fault.kind is not FaultKind.FREEZE:
            d.publish(self.physics.snapshot)

    def clear(self, device: DeviceName | str = "all") -> None:
        self.inject(device, FaultKind.CLEAR)

    @property
    def faults(self) -> dict[DeviceName, Fault]:
        return {n: d.fault for n, d in self._devices.items() if d.fault is not None}

    def _device(self, device: DeviceName | str) -> _Device:
        name = device if isinstance(device, DeviceName) else make_fault(device, FaultKind.CLEAR)[0]
        return self._devices[name]

    def _fault_lookup(self, devices: list[_Device]) -> Callable[[int], Fault | None]:
        by_id = {d.regs.device_id: d for d in devices}

        def lookup(device_id: int) -> Fault | None:
            d = by_id.get(device_id)
            return None if d is None else d.fault

        return lookup

    def _server_of(self, name: DeviceName) -> PlantModbusServer | None:
        if not self._servers:
            return None
        return self._servers[1] if name is DeviceName.INVERTER else self._servers[0]

    # -- the control interface (JSON) ------------------------------------------------------------------

    def state_json(self) -> dict[str, Any]:
        out = self.state.to_json()
        out["devices"] = [d.to_json() for d in self.served()]
        return out

    def faults_json(self) -> dict[str, Any]:
        return {"faults": self.state.to_json()["faults"]}

    def inject_json(self, request: dict[str, Any]) -> dict[str, Any]:
        unknown = set(request) - {"device", "kind", "code", "pattern"}
        if unknown:
            raise ControlError(f"unknown keys {sorted(unknown)}; expected device, kind, code, pattern")
        device, kind = request.get("device"), request.get("kind")
        if not isinstance(device, str) or not isinstance(kind, str):
            raise ControlError('expected {"device": "pv-meter|grid-meter|inverter|all", "kind": "..."}')
        code = request.get("code")
        if code is not None and (isinstance(code, bool) or not isinstance(code, int)):
            raise ControlError(f"code must be an integer, got {code!r}")
        pattern = request.get("pattern")
        if pattern is not None and not isinstance(pattern, str):
            raise ControlError(f"pattern must be a string, got {pattern!r}")
        try:
            self.inject(device, kind, code=code, pattern=pattern)
        except FaultError as exc:
            raise ControlError(str(exc)) from exc
        return self.faults_json()

    def tick_json(self, n: int) -> dict[str, Any]:
        if not self.clock.stepped:
            raise ControlError(f"POST /tick needs the stepped clock; this plant runs {self.clock}", 409)
        self.tick(n)
        return self.state_json()


__all__ = [
    "ClockKind",
    "Plant",
    "PlantError",
    "PlantPorts",
    "PlantState",
    "ServedDevice",
]
