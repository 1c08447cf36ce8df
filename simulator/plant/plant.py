"""The software plant: Modbus servers for the PV meters, the grid meters and the battery inverters,
backed by the VRFB model and a replay of the PV and load profiles, with fault injection.

It serves the devices of `config.devices`, one or several per role: every meter behind the meters'
gateway (each its own device id), every inverter unit on the inverter port (each its own id, as behind a
gateway), except units whose endpoint is another link (host and port): those get a port of their own.
All units share the one VRFB battery (their total AC power moves its SOC), each with its own setpoint,
lag, revert timeout, limits and faults; the PV is shared between the PV meters by their nameplate, the
grid meters of the phases see their phase.

    async with Plant(config, clock="stepped", meters_port=0, inverter_port=0, control_port=0) as plant:
        plant.ports            # the bound ports (0 = a free port was picked)
        plant.tick()           # stepped clock: one control period
        plant.state            # plant time, SOC, powers, setpoint, faults
        plant.inject("inverter", "silent"); plant.clear("inverter")   # a unit by its name: "inverter-2"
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
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any

from config.schema import Config, DeviceEndpoint, MeterUnit
from controller.timeutil import iso_utc, parse_instant
from drivers.errors import DriverError, InvalidValue
from drivers.registermap import load_register_map
from simulator.plant.clock import ClockKind, ClockSpec, WallClock, plant_clock
from simulator.plant.control_http import ControlError, ControlServer
from simulator.plant.devices import (
    GRID_REACTIVE_PER_LOAD,
    DeviceRegisters,
    InverterContext,
    MeteredValues,
    circutor_values,
    grid_meter_reading,
    ingeteam_values,
    sunspec_values,
)
from simulator.plant.faults import (
    DeviceName,
    Fault,
    FaultError,
    FaultKind,
    ScheduledFault,
    parse_device,
    parse_fault,
)
from simulator.plant.image import RegisterTable
from simulator.plant.inverter_commands import (
    EXC_ILLEGAL_VALUE,
    IngeteamControls,
    InverterControls,
    SunSpecControls,
)
from simulator.plant.physics import GridShare, Physics, PhysicsError, ReplayedProfiles, Snapshot, UnitSpec
from simulator.plant.pv_inverter import ServedPvInverter, model_of
from simulator.plant.server import STOP_S, Framing, PlantModbusServer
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

    name: str  # pv-meter, grid-meter, inverter on a one-device site; a unit's name (inverter-2) otherwise
    host: str
    port: int
    device_id: int
    map: str
    framing: Framing = Framing.TCP

    def describe(self) -> str:
        where = f"{self.host}:{self.port}"
        kind = "modbus-tcp" if self.framing is Framing.TCP else "modbus-rtu-over-tcp"
        return f"{self.name:<10}  {kind} {where}  device id {self.device_id}  map {self.map}"

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "host": self.host, "port": self.port, "device_id": self.device_id,
                "map": self.map, "framing": self.framing.value}  # fmt: skip


@dataclass(frozen=True)
class PlantPorts:
    meters: int
    inverter: int
    control: int | None  # None: no control interface
    devices: dict[str, int] = field(default_factory=dict)  # every served device's port, by name


@dataclass(frozen=True)
class PlantState:
    """The plant at one instant, as `GET /state` reports it."""

    clock: str
    snapshot: Snapshot
    faults: dict[str, Fault]
    devices: tuple[str, ...] = tuple(DeviceName)  # the served devices' names, in order

    def __getattr__(self, name: str) -> Any:  # state.soc, state.grid_w, ... straight from the snapshot
        return getattr(self.snapshot, name)

    @property
    def t_iso(self) -> str:
        return iso_utc(self.snapshot.t_utc)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"clock": self.clock, "t_iso": self.t_iso}
        out.update({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in asdict(self.snapshot).items()})  # fmt: skip
        out["faults"] = {d: (f.to_json() if (f := self.faults.get(d)) else None) for d in self.devices}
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
        self,
        name: str,
        regs: DeviceRegisters,
        render: Callable[[Snapshot], dict[str, float]],
        *,
        inverter: bool = False,
        server: int = 0,
        pv_inverter: bool = False,
    ) -> None:
        self.name = name
        self.regs = regs
        self.render = render
        self.inverter = inverter
        self.pv_inverter = pv_inverter
        self.server = server  # index of the server that serves it (0: the meters' gateway)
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
    faults_at : faults switched on by themselves at a plant time (`ScheduledFault`; HIL runs), exactly
        on the control period that reaches it.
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
        faults_at: Sequence[ScheduledFault] = (),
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
            devs = self.config.devices
            self._inverter_units = devs.inverters()
            n = len(self._inverter_units)
            unit_specs = [UnitSpec(*u.limits_w(self.config.battery, n)) for u in self._inverter_units]
            self._grid_units = devs.meters("grid_meter")
            self._pv_model = pvi = model_of(devs.pv_inverter, self.config.site.pv.nameplate_w)
            self.physics = Physics(self.config, profiles, start_utc, initial_soc, units=unit_specs,
                                   grid_meters=self._grid_shares(), pv_inverter=pvi)  # fmt: skip
        except (PhysicsError, ValueError) as exc:  # ProfileError is a ValueError
            raise PlantError(str(exc)) from exc
        self._servers: list[PlantModbusServer] = []
        self._server_ports: list[int] = []  # the port each server is asked to bind (0: a free one)
        self._server_framing: list[Framing] = []  # and the framing it speaks
        self._unit_controls: list[tuple[InverterControls, DeviceRegisters]] = []
        self._devices = self._build_devices()
        self._control: ControlServer | None = None
        self._task: asyncio.Task[None] | None = None
        self._reverted_applied = [False] * n
        self._started = False
        for f in faults_at:
            parse_device(f.device, self._devices)
        self._schedule = sorted(faults_at, key=lambda f: f.at_s)
        self.truth_path = None if truth is None else Path(truth)
        self._truth: TruthLog | None = None
        self.truth_error: str | None = None  # why the truth log stopped, when it failed while running
        self._truth_periods = 0  # control periods of plant time logged so far
        self._publish_all()

    # -- construction ----------------------------------------------------------------------------------

    def _grid_shares(self) -> list[GridShare]:
        """What each grid meter sees: with a phase each, its phase (the load shared evenly between the
        phases, the PV meters and the units of a phase on it, the others shared evenly); else an even
        share of the whole site's exchange."""
        grid = self._grid_units
        units = self._inverter_units
        if len(grid) == 1:
            return [GridShare(units=None if len(units) == 1 else (1.0,) * len(units))]
        phases = [m.phase for m in grid]
        if any(p is None for p in phases):
            k = 1.0 / len(grid)
            return [GridShare(k, k, (k,) * len(units)) for _ in grid]
        pv = self._pv_shares()
        pv_units = self.config.devices.meters("pv_meter")

        def on(phase: str | None, item_phase: str | None) -> float:
            return (1.0 if item_phase == phase else 0.0) if item_phase in phases else 1.0 / len(phases)

        return [
            GridShare(
                1.0 / len(phases),
                math.fsum(w * on(p, m.phase) for w, m in zip(pv, pv_units, strict=True)),
                tuple(on(p, u.phase) for u in units),
            )
            for p in phases
        ]

    def _pv_shares(self) -> list[float]:
        """Each PV meter's share of the PV: by the nameplate behind it, else even."""
        meters = self.config.devices.meters("pv_meter")
        plates = [m.nameplate_w for m in meters]
        if all(p is not None for p in plates):
            total = math.fsum(p for p in plates if p is not None)
            return [float(p) / total for p in plates if p is not None]
        return [1.0 / len(meters)] * len(meters)

    def _build_devices(self) -> dict[str, _Device]:
        cfg = self.config
        devs = cfg.devices
        bat = cfg.battery
        try:
            meter_map = load_register_map(METER_MAP)
            inverter_map = load_register_map(cfg.plant.inverter_map)
        except DriverError as exc:
            raise PlantError(str(exc)) from exc
        out: dict[str, _Device] = {}
        # the meters' gateway: every meter, each its own id
        self._server_ports = [self._want_ports[0]]
        gateway_ids: dict[int, str] = {}
        meters = [(m, "pv_meter", i) for i, m in enumerate(devs.meters("pv_meter"))]
        meters += [(m, "grid_meter", i) for i, m in enumerate(devs.meters("grid_meter"))]
        framings = {str(m.name): _framing(m) for m, _, _ in meters}
        if len(set(framings.values())) > 1:
            listed = ", ".join(f"{n} {f.value}" for n, f in framings.items())
            raise PlantError(f"the plant serves every meter on one gateway, in one framing; got {listed}")
        self._server_framing = [next(iter(framings.values()))]
        pv_shares = self._pv_shares()
        for unit, role, index in meters:
            name = _served_name(str(unit.name))
            other = gateway_ids.setdefault(unit.device_id, name)
            if other != name:
                raise PlantError(
                    f"the {other} and the {name} share device id {unit.device_id} on the gateway"
                )
            out[name] = _Device(name, DeviceRegisters(meter_map, unit.device_id),
                                self._meter_render(role, index, unit, pv_shares))  # fmt: skip
        # the inverters: the port of the first unit's link, and a port for each further link
        links: dict[tuple[object, ...], int] = {}
        ids: dict[tuple[int, int], str] = {}
        n = len(self._inverter_units)
        for index, inv in enumerate(self._inverter_units):
            name = _served_name(str(inv.name))
            link = _link(inv)
            if link not in links:
                links[link] = len(self._server_ports)
                first = len(self._server_ports) == 1
                want = self._want_ports[1]
                self._server_ports.append(want if first or want == 0 else inv.port)
                self._server_framing.append(_framing(inv))
            server = links[link]
            other = ids.setdefault((server, inv.device_id), name)
            if other != name:
                raise PlantError(f"the {other} and the {name} share device id {inv.device_id} on one port")
            charge_w, discharge_w = inv.limits_w(bat, n)
            ctx = InverterContext(
                device_id=inv.device_id,
                ocv_v=self.physics.model.ocv_v,  # the battery model's Nernst voltage: one formula
                efficiency=bat.ac_dc_efficiency,
                standby_w=bat.standby_w / n,
                charge_power_max_w=charge_w,
                discharge_power_max_w=discharge_w,
                battery_sign=-1.0 if inv.invert_power else 1.0,
            )
            regs = DeviceRegisters(inverter_map, inv.device_id)
            controls: InverterControls
            if cfg.plant.inverter_map == "sunspec":
                controls = SunSpecControls(charge_w, cfg.plant.setpoint_timeout_s)
            else:
                controls = IngeteamControls(max_charge_current_a=round(charge_w / ctx.ocv_v(0.5)))
            controls.initialise(regs)
            regs.image.on_client_write(self._write_hook(index, name, controls, regs))
            out[name] = _Device(name, regs, self._inverter_render(index, ctx), inverter=True, server=server)
            self._unit_controls.append((controls, regs))
        self._pv = None
        if devs.pv_inverter is not None and self._pv_model is not None:
            self._pv = ServedPvInverter(devs.pv_inverter, self.physics, self._pv_model)
        if self._pv is not None:  # on the link of the meters, of an inverter, or one of its own
            pvi, link, new = self._pv.config, _link(self._pv.config), len(self._server_ports)
            server = 0 if link == _link(devs.meters("pv_meter")[0]) else links.get(link, new)
            if server == len(self._server_ports):
                self._server_ports.append(0 if 0 in self._want_ports else pvi.port)
                self._server_framing.append(_framing(pvi))
            out[pvi.name] = _Device(pvi.name, self._pv.regs, self._pv.render, server=server, pv_inverter=True)
        return out

    def _meter_render(
        self, role: str, index: int, unit: MeterUnit, pv_shares: list[float]
    ) -> Callable[[Snapshot], dict[str, float]]:
        """Serve what a device configured as in `devices` sends: a negated endpoint gets negated values."""
        sign = -1.0 if unit.invert_power else 1.0
        if role == "pv_meter":
            share = pv_shares[index]

            def render_pv(s: Snapshot) -> dict[str, float]:
                # the plant's PV profile has no separate night-consumption counter
                return circutor_values(MeteredValues(sign * share * s.pv_w, 0.0, 0.0, share * s.pv_wh))

            return render_pv
        load_share = 1.0 / len(self._grid_units)

        def render_grid(s: Snapshot) -> dict[str, float]:
            if len(s.grid_meters) <= 1:
                return circutor_values(grid_meter_reading(s, sign))
            m = s.grid_meters[index]
            load = load_share * max(s.load_w, 0.0)
            return circutor_values(MeteredValues(sign * m.power_w, GRID_REACTIVE_PER_LOAD * load, m.import_wh,
                                                 m.export_wh))  # fmt: skip

        return render_grid

    def _inverter_render(self, index: int, ctx: InverterContext) -> Callable[[Snapshot], dict[str, float]]:
        sunspec = self.config.plant.inverter_map == "sunspec"

        def render(s: Snapshot) -> dict[str, float]:
            if len(s.units) > 1:  # the unit's own power and limits; the battery's SOC
                u = s.units[index]
                s = replace(s, battery_w=u.battery_w, charge_max_w=u.charge_max_w,
                            discharge_max_w=u.discharge_max_w)  # fmt: skip
            return sunspec_values(s, ctx) if sunspec else ingeteam_values(s, ctx)

        return render

    def _write_hook(
        self, index: int, name: str, controls: InverterControls, regs: DeviceRegisters
    ) -> Callable[[RegisterTable, int, list[int]], int | None]:
        def on_write(table: RegisterTable, address: int, values: list[int]) -> int | None:
            try:
                cmd = controls.on_write(regs, table, address, len(values))
            except InvalidValue as exc:
                log.info("plant: %s refuses a write to %s %d: %s", name, table.value, address, exc)
                return EXC_ILLEGAL_VALUE
            if cmd.floor_soc is not None:
                self.physics.set_discharge_floor(cmd.floor_soc, unit=index)
            if cmd.setpoint_w is not None:
                self.physics.write_setpoint(cmd.setpoint_w, cmd.timeout_s, unit=index)
                self._reverted_applied[index] = False
            if cmd.floor_soc is not None:  # the available discharge power the inverter reports changes
                self._devices[name].publish(self.physics.snapshot)
            return None

        return on_write

    # -- life cycle ------------------------------------------------------------------------------------

    async def start(self) -> None:
        if self._started:
            return
        try:
            for k, port in enumerate(self._server_ports):
                devices = [d for d in self._devices.values() if d.server == k]
                server = PlantModbusServer(
                    {d.regs.device_id: d.regs.image for d in devices},
                    self.host,
                    port,
                    self._fault_lookup(devices),
                    self._server_framing[k],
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
                    units = (
                        [str(u.name) for u in self._inverter_units] if len(self._inverter_units) > 1 else []
                    )
                    self._truth = TruthLog(self.truth_path, units=units, pv_inverter=self._pv is not None)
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
            # a deadline, and no suppressed CancelledError: a stop that is itself cancelled ends
            await asyncio.wait({self._task}, timeout=STOP_S)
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
            {d.name: d.port for d in self.served()},
        )

    def served(self) -> list[ServedDevice]:
        ports = [s.port for s in self._servers] if self._servers else self._server_ports
        return [ServedDevice(d.name, self.host, ports[d.server], d.regs.device_id, d.regs.map.device,
                             self._server_framing[d.server])
                for d in self._devices.values()]  # fmt: skip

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

    def registers(self, device: str) -> DeviceRegisters:
        """The register store of a device (tests: write values in, read what clients wrote)."""
        return self._device(device).regs

    def connection_count(self, device: str) -> int:
        server = self._server_of(self._device(device))
        return server.connection_count if server is not None else 0

    @property
    def devices(self) -> tuple[str, ...]:
        """The names of the served devices: the meters, then the inverter units."""
        return tuple(self._devices)

    # -- state -----------------------------------------------------------------------------------------

    @property
    def state(self) -> PlantState:
        faults = {n: d.fault for n, d in self._devices.items() if d.fault is not None}
        return PlantState(str(self.clock), self.physics.snapshot, faults, self.devices)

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
                self._due_faults()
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

    def _due_faults(self) -> None:
        """Switch the scheduled faults whose time has come (on a control-period boundary)."""
        while self._schedule and self._schedule[0].at_s <= self.physics.t_s + 1e-6:
            f = self._schedule.pop(0)
            log.warning("plant: scheduled fault at %g h of plant time", f.at_s / 3600.0)
            self.inject(f.device, f.kind)

    def _after_advance(self) -> None:
        if self._pv is not None:
            self._pv.after_advance()
        s = self.physics.snapshot
        for index, (unit, (controls, regs)) in enumerate(zip(s.units, self._unit_controls, strict=True)):
            if unit.reverted and not self._reverted_applied[index]:
                controls.revert(regs)
                self._reverted_applied[index] = True
                name = str(self._inverter_units[index].name)
                log.info("plant: %s setpoint %.0f W not refreshed within the timeout: reverted to 0 W", name,
                         unit.setpoint_w)  # fmt: skip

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

    # -- faults ----------------------------------------------------------------------------------------

    def inject(
        self,
        device: str,
        kind: FaultKind | str,
        *,
        code: int | None = None,
        pattern: str | None = None,
    ) -> None:
        """Switch a device's fault (kind `clear` removes it); device "all" applies to every device."""
        if isinstance(device, str) and device.strip().lower() == "all":
            ignore = str(kind).strip().lower() == FaultKind.IGNORE_LIMIT  # a PV inverter's fault only
            for name, d in self._devices.items():
                if d.pv_inverter or not ignore:
                    self.inject(name, kind, code=code, pattern=pattern)
            return
        name = parse_device(device, self._devices)
        d = self._devices[name]
        fault = parse_fault(kind, code, pattern, inverter=d.inverter, pv_inverter=d.pv_inverter)
        if d.fault == fault:
            return
        d.fault = fault
        if d.pv_inverter and self._pv is not None:
            self._pv.model.ignoring = fault is not None and fault.kind is FaultKind.IGNORE_LIMIT
        log.warning("plant: %s fault: %s", name, "cleared" if fault is None else fault)
        server = self._server_of(d)
        if (
            fault is not None
            and fault.kind is FaultKind.DROP
            and server is not None
            and server.drops_every_connection()
        ):
            server.close_connections()
        if fault is None or fault.kind is not FaultKind.FREEZE:
            d.publish(self.physics.snapshot)

    def clear(self, device: str = "all") -> None:
        self.inject(device, FaultKind.CLEAR)

    @property
    def faults(self) -> dict[str, Fault]:
        return {n: d.fault for n, d in self._devices.items() if d.fault is not None}

    def _device(self, device: str) -> _Device:
        return self._devices[parse_device(device, self._devices)]

    def _fault_lookup(self, devices: list[_Device]) -> Callable[[int], Fault | None]:
        by_id = {d.regs.device_id: d for d in devices}

        def lookup(device_id: int) -> Fault | None:
            d = by_id.get(device_id)
            return None if d is None else d.fault

        return lookup

    def _server_of(self, device: _Device) -> PlantModbusServer | None:
        return self._servers[device.server] if self._servers else None

    # -- the control interface (JSON) ------------------------------------------------------------------

    def state_json(self) -> dict[str, Any]:
        out = self.state.to_json()
        out["devices"] = [d.to_json() for d in self.served()]
        units = out.pop("units", [])
        if len(units) > 1:  # each inverter unit by its name
            out["inverters"] = {str(u.name): v for u, v in zip(self._inverter_units, units, strict=True)}
        out.pop("grid_meters", None)
        return out

    def faults_json(self) -> dict[str, Any]:
        return {"faults": self.state.to_json()["faults"]}

    def inject_json(self, request: dict[str, Any]) -> dict[str, Any]:
        unknown = set(request) - {"device", "kind", "code", "pattern"}
        if unknown:
            raise ControlError(f"unknown keys {sorted(unknown)}; expected device, kind, code, pattern")
        device, kind = request.get("device"), request.get("kind")
        if not isinstance(device, str) or not isinstance(kind, str):
            names = "|".join((*self._devices, "all"))
            raise ControlError(f'expected {{"device": "{names}", "kind": "..."}}')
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


def _link(endpoint: DeviceEndpoint) -> tuple[object, ...]:
    """The link an endpoint is on: its serial line, or its transport, host and port."""
    if endpoint.transport == "rtu":
        return ("rtu", endpoint.serial_port)
    return (endpoint.transport, endpoint.host.lower(), endpoint.port)


def _framing(endpoint: DeviceEndpoint) -> Framing:
    """The framing the plant serves an endpoint in: RTU for `rtu-over-tcp`, Modbus TCP otherwise (a serial
    line, `rtu`, is served as Modbus TCP: the plant has no serial port)."""
    return Framing.RTU if endpoint.transport == "rtu-over-tcp" else Framing.TCP


def _served_name(name: str) -> str:
    """A device's name; a `DeviceName` for the three of a one-device site (as callers have known them)."""
    return DeviceName(name) if name in DeviceName._value2member_map_ else name
