"""End-to-end tests of `vrfb-ems run`: the daemon as a real process, the software plant on loopback Modbus
TCP (in this process, on its stepped clock: the daemon advances it one control period per cycle), a
loopback IPMA stand-in, real SQLite telemetry and a real sd_notify socket."""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import itertools
import json
import os
import signal
import socket
import sqlite3
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from config import Config
from simulator.hil import ipma_daily_document
from simulator.plant import ControlClient, Plant, PlantPorts
from simulator.profiles import demo_weather_path, read_weather_file
from tests.ipma_server import IpmaServer
from tests.plant_helpers import T0_UTC, ramp_profiles
from tests.ports import activated, refused_port

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

WAIT_S = 60.0  # generous: a loaded 2-core machine; nothing here asserts on speed
START_PV_S = 1000.0  # ramp profile at 2 W/s: 2000 W of PV at the start, load 1000 W, so the battery charges


# --- harness ----------------------------------------------------------------------------------------------


def ipma_document(issued: dt.datetime | None = None) -> dict[str, Any]:
    """The demo week as IPMA's daily forecast; `issued` (local wall time): the issue of that time."""
    site = Config().site
    return ipma_daily_document(read_weather_file(demo_weather_path()), 1070500, site.latitude_deg,
                               site.longitude_deg, issued)  # fmt: skip


@pytest.fixture
def ipma(ipma_server: IpmaServer) -> IpmaServer:
    ipma_server.daily(ipma_document())
    return ipma_server


def sunny_plant(**kw: Any) -> Plant:
    """PV rising 2 W/s from 2000 W over a 1000 W load: every measurement moves, the battery charges."""
    profiles = ramp_profiles(pv_w_per_s=2.0, load_w=1000.0, hours=2.0)
    return Plant(Config(), "stepped", profiles=profiles, start=T0_UTC + START_PV_S, meters_port=0,
                 inverter_port=0, control_port=0, **kw)  # fmt: skip


def config_doc(
    plant: Plant | PlantPorts, data_dir: Path, ipma_url: str, strategy: str = "scm"
) -> dict[str, Any]:
    doc = Config().model_dump(mode="json")
    ports = plant.ports if isinstance(plant, Plant) else plant
    doc["plant"].update(meters_port=ports.meters, inverter_port=ports.inverter, control_port=ports.control)
    for name, port in (("pv_meter", ports.meters), ("grid_meter", ports.meters),
                       ("battery_inverter", ports.inverter)):  # fmt: skip
        doc["devices"][name].update(host="127.0.0.1", port=port)
    doc["observability"]["metrics_port"] = 0
    doc["daemon"]["data_dir"] = str(data_dir)
    doc["daemon"]["shutdown_power_w"] = 0.0
    doc["forecast"].update(base_url=ipma_url, retries=0, timeout_s=2.0)
    doc["setpoints"]["strategy"] = strategy
    return doc


def write_yaml(path: Path, doc: dict[str, Any]) -> Path:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    os.replace(tmp, path)  # the daemon never sees half a file
    return path


class DaemonProcess:
    """`python -m controller.cli run` with its JSON log lines in a file."""

    def __init__(self, proc: asyncio.subprocess.Process, log_path: Path) -> None:
        self.proc, self.log_path = proc, log_path

    def events(self, name: str | None = None) -> list[dict[str, Any]]:
        out = []
        for line in self.log_path.read_text(encoding="utf-8", errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                event = json.loads(line)
                if isinstance(event, dict) and (name is None or event.get("event") == name):
                    out.append(event)
        return out

    def log_text(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")[-4000:]

    async def stop(self, sig: signal.Signals = signal.SIGTERM) -> int:
        if self.proc.returncode is None:
            self.proc.send_signal(sig)
        async with asyncio.timeout(WAIT_S):
            return await self.proc.wait()


@contextlib.asynccontextmanager
async def daemon(
    config_path: Path,
    log_path: Path,
    *args: str,
    env: dict[str, str] | None = None,
    clock: str = "stepped",
    listen: socket.socket | None = None,
) -> AsyncIterator[DaemonProcess]:
    """`vrfb-ems run` as a child; `listen`: its HTTP endpoint's socket, passed as systemd does."""
    environ = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    cmd = [
        sys.executable,
        "-m",
        "controller.cli",
        "run",
        "--config",
        str(config_path),
        "--clock",
        clock,
        *args,
    ]
    pass_fds: tuple[int, ...] = ()
    if listen is not None:
        cmd, pass_fds = activated(listen, cmd[1:])
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        proc = await asyncio.create_subprocess_exec(
            *cmd, stdout=log_fd, stderr=asyncio.subprocess.STDOUT, env=environ, pass_fds=pass_fds
        )
    finally:
        os.close(log_fd)
    d = DaemonProcess(proc, log_path)
    try:
        yield d
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def wait_for(what: str, predicate: Callable[[], bool], d: DaemonProcess | None = None) -> None:
    async with asyncio.timeout(WAIT_S):
        while not predicate():
            if d is not None and d.proc.returncode is not None:
                raise AssertionError(
                    f"the daemon exited ({d.proc.returncode}) before {what}:\n{d.log_text()}"
                )
            await asyncio.sleep(0.02)


def rows(db: Path) -> list[dict[str, Any]]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    conn.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in conn.execute("SELECT * FROM cycles ORDER BY id")]
    finally:
        conn.close()


def tail(path: Path) -> str:
    return path.read_text(encoding="utf-8", errors="replace")[-4000:]


def summary(data_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((data_dir / "run-summary.json").read_text(encoding="utf-8"))
    return data


DEVICES = {"pv-meter", "grid-meter", "inverter"}


def saw_the_outage(d: DaemonProcess, since: int) -> Callable[[], bool]:
    """Whether the daemon logged, after its first `since` log events, what a plant outage does to it: its
    stepped clock could not tick the plant, and a cycle found every device unreachable."""

    def seen() -> bool:
        events = d.events()[since:]
        faulted = {e.get("fault") for e in events if e.get("event") == "fault_started"}
        return any(e.get("event") == "clock_failed" for e in events) and faulted >= DEVICES

    return seen


def on_tick(plant: Plant, at: dict[int, Callable[[], object]]) -> None:
    """Run actions when the plant reaches given ticks: deterministic points of the run, whatever the speed
    of the machine (the daemon's stepped clock ticks the plant once per cycle)."""
    tick = plant.tick

    def ticking(n: int = 1) -> Any:
        state = tick(n)
        for when in sorted(k for k in at if k <= state.tick):
            at.pop(when)()
        return state

    plant.tick = ticking  # type: ignore[method-assign]


# --- SIGTERM ----------------------------------------------------------------------------------------------


async def test_sigterm_commands_the_shutdown_setpoint_and_flushes_every_row(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    async with sunny_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        async with daemon(cfg, tmp_path / "daemon.log") as d:
            await wait_for("20 cycles", lambda: plant.state.tick >= 20, d)
            charging = plant.state.setpoint_w
            code = await d.stop()
        assert code == 0, d.log_text()
        assert charging < -500.0, "the battery was charging from the PV surplus"
        assert plant.state.setpoint_w == 0.0, "the shutdown setpoint is the inverter's last command"

    done = summary(data)
    telemetry = rows(data / "telemetry.sqlite")
    assert done["cycles"] >= 20
    assert len(telemetry) == done["cycles"]
    assert [r["mode"] for r in telemetry[5:]] == ["scm"] * (len(telemetry) - 5)
    assert all(r["faults"] in ("", None) for r in telemetry)
    assert [e["event"] for e in d.events() if e["event"].startswith(("stop_", "shutdown_", "daemon_"))] == [
        "daemon_started", "stop_requested", "shutdown_setpoint_written", "daemon_stopped",
    ]  # fmt: skip
    assert d.events("stop_requested")[0]["signal"] == "SIGTERM"
    assert d.events("daemon_stopped")[0]["cycles"] == done["cycles"]


# --- sd_notify --------------------------------------------------------------------------------------------


async def test_sd_notify_ready_status_watchdog_and_stopping(tmp_path: Path, ipma: IpmaServer) -> None:
    data = tmp_path / "data"
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.setblocking(False)
    received: list[str] = []

    async def receive() -> None:
        loop = asyncio.get_running_loop()
        while True:
            received.append((await loop.sock_recv(sock, 4096)).decode())

    def got(prefix: str) -> bool:
        return any(line.startswith(prefix) for m in received for line in m.split("\n"))

    reader = asyncio.create_task(receive())
    try:
        async with sunny_plant() as plant:
            cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
            env = {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"}
            async with daemon(cfg, tmp_path / "daemon.log", env=env) as d:
                await wait_for("READY=1 and WATCHDOG=1", lambda: got("READY=1") and got("WATCHDOG=1"), d)
                await wait_for("a STATUS= line", lambda: got("STATUS="), d)
                code = await d.stop()
            await wait_for("STOPPING=1", lambda: got("STOPPING=1"))
    finally:
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await reader
        sock.close()

    assert code == 0, d.log_text()
    kinds = [line.split("=", 1)[0] for m in received for line in m.split("\n") if line]
    assert kinds.index("READY") < kinds.index("WATCHDOG") < kinds.index("STOPPING")
    assert "STATUS" in kinds
    assert kinds.count("READY") == 1 and kinds.count("STOPPING") == 1
    assert not any(k == "WATCHDOG" for k in kinds[kinds.index("STOPPING") :])


# --- communication loss and recovery ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("device", "kind"), [("pv-meter", "silent"), ("inverter", "garbage"), ("pv-meter", "freeze")]
)
async def test_a_device_fault_gives_the_fallback_logged_once_and_normal_modes_after(
    tmp_path: Path, ipma: IpmaServer, device: str, kind: str
) -> None:
    data = tmp_path / "data"
    async with sunny_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        during: list[float] = []

        def inject() -> None:
            plant.inject_json({"device": device, "kind": kind})  # what POST /fault calls

        def clear() -> None:
            during.append(plant.state.t_utc)
            plant.inject_json({"device": device, "kind": "clear"})

        on_tick(plant, {15: inject, 25: clear})
        async with daemon(cfg, tmp_path / "daemon.log", "--max-cycles", "45") as d:
            async with asyncio.timeout(WAIT_S):
                code = await d.proc.wait()
    assert code == 0, d.log_text()

    telemetry = rows(data / "telemetry.sqlite")
    assert len(telemetry) == summary(data)["cycles"] == 45, "the daemon kept cycling through the fault"
    faulty = [r for r in telemetry if device in (r["faults"] or "").split(",")]
    assert len(faulty) >= 3
    assert all(r["mode"] == "fallback" and r["battery_cmd_w"] == 0.0 for r in faulty)
    assert faulty[-1]["t_utc"] <= during[0] + 12.0, "back within the reconnect backoff (10 s at most)"
    after = [r for r in telemetry if r["t_utc"] > faulty[-1]["t_utc"]]
    assert len(after) >= 10 and all(r["mode"] == "scm" and not r["faults"] for r in after[3:])
    assert after[-1]["battery_cmd_w"] < -500.0, "charging from the PV surplus again"

    started = [e["fault"] for e in d.events("fault_started") if e["fault"] == device]
    cleared = [e["fault"] for e in d.events("fault_cleared") if e["fault"] == device]
    assert started == [device] and cleared == [device], "logged once at the start, once at the clear"


async def test_a_plant_restart_on_the_same_ports_is_survived(tmp_path: Path, ipma: IpmaServer) -> None:
    data = tmp_path / "data"
    plant = sunny_plant()
    await plant.start()
    ports = plant.ports
    try:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url))
        async with daemon(cfg, tmp_path / "daemon.log") as d:
            await wait_for("10 cycles", lambda: plant.state.tick >= 10, d)
            t_down = plant.state.t_utc
            since = len(d.events())
            await plant.stop()
            await wait_for("the daemon's ticks and reads to fail", saw_the_outage(d, since), d)
            plant = Plant(Config(), "stepped", profiles=ramp_profiles(pv_w_per_s=2.0, load_w=1000.0, hours=2.0),
                          start=t_down, meters_port=ports.meters, inverter_port=ports.inverter,
                          control_port=ports.control)  # fmt: skip
            await plant.start()
            await wait_for("20 cycles of the new plant", lambda: plant.state.tick >= 20, d)
            code = await d.stop()
        assert code == 0, d.log_text()
        assert plant.state.setpoint_w == 0.0
    finally:
        await plant.stop()

    telemetry = rows(data / "telemetry.sqlite")
    assert len(telemetry) == summary(data)["cycles"]
    assert any(r["faults"] for r in telemetry), "the outage was seen"
    late = [r for r in telemetry if r["t_utc"] > t_down + 10.0]
    assert len(late) >= 15
    assert all(r["mode"] == "scm" and not r["faults"] for r in late[-5:]), "reconnected"
    assert late[-1]["battery_cmd_w"] < -500.0


async def test_a_killed_plant_process_restarted_on_the_same_ports_is_survived(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    plant_cfg = write_yaml(tmp_path / "plant.yaml", Config().model_dump(mode="json"))
    children: list[asyncio.subprocess.Process] = []

    async def plant_process(start: str, ports: PlantPorts | None, name: str) -> asyncio.subprocess.Process:
        """`vrfb-ems plant` as a child, on `ports` or else on ports it binds itself (port 0: none is picked
        here and bound later by the child); returns once it serves, its ports in `{name}-ports.json`."""
        log, ports_file = tmp_path / f"{name}.log", tmp_path / f"{name}-ports.json"
        want = ports or PlantPorts(0, 0, 0)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "controller.cli", "plant", "--config", str(plant_cfg),
                "--clock", "stepped", "--start", start, "--meters-port", str(want.meters),
                "--inverter-port", str(want.inverter), "--control-port", str(want.control),
                "--ports-file", str(ports_file), stdout=fd, stderr=asyncio.subprocess.STDOUT,
            )  # fmt: skip
        finally:
            os.close(fd)
        children.append(proc)
        async with asyncio.timeout(WAIT_S):
            while not ports_file.is_file():  # written once every port is bound
                assert proc.returncode is None, tail(log)
                await asyncio.sleep(0.05)
        return proc

    def ports_of(name: str) -> PlantPorts:
        bound = json.loads((tmp_path / f"{name}-ports.json").read_text(encoding="utf-8"))
        return PlantPorts(bound["meters"], bound["inverter"], bound["control"])

    try:
        plant = await plant_process("2018-01-03T12:00:00Z", None, "plant-1")
        ports = ports_of("plant-1")
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(ports, data, ipma.base_url))
        control = ControlClient("127.0.0.1", ports.control or 0)

        async def plant_state() -> dict[str, Any]:
            state: dict[str, Any] = await asyncio.to_thread(control.state)
            return state

        async with daemon(cfg, tmp_path / "daemon.log") as d:
            async with asyncio.timeout(WAIT_S):
                while (await plant_state())["tick"] < 10:
                    assert d.proc.returncode is None, d.log_text()
                    await asyncio.sleep(0.05)
            t_down = (await plant_state())["t_utc"]
            since = len(d.events())
            plant.kill()  # no clean stop: connections die with the process
            await plant.wait()
            await wait_for("the daemon's ticks and reads to fail", saw_the_outage(d, since), d)
            restart = dt.datetime.fromtimestamp(t_down, dt.UTC).isoformat()
            plant = await plant_process(restart, ports, "plant-2")  # the same ports again
            assert ports_of("plant-2") == ports
            async with asyncio.timeout(WAIT_S):
                while (await plant_state())["tick"] < 20:
                    assert d.proc.returncode is None, d.log_text()
                    await asyncio.sleep(0.05)
            assert await d.stop() == 0, d.log_text()
        assert (await plant_state())["setpoint_w"] == 0.0
    finally:
        for child in children:
            if child.returncode is None:
                child.send_signal(signal.SIGTERM)
                async with asyncio.timeout(WAIT_S):
                    await child.wait()

    telemetry = rows(data / "telemetry.sqlite")
    assert len(telemetry) == summary(data)["cycles"]
    assert any(r["faults"] for r in telemetry), "the outage was seen"
    assert all(r["mode"] != "fallback" and not r["faults"] for r in telemetry[-5:]), "reconnected"
    assert len(d.events("clock_failed")) == len(d.events("clock_recovered")) == 1, "logged once each"
    started = {e["fault"] for e in d.events("fault_started")}
    assert started >= DEVICES


# --- restart during a night charge ------------------------------------------------------------------------


async def test_a_restart_during_the_night_charge_resumes_from_the_persisted_decision(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    night = dt.datetime(2018, 1, 3, 1, 40, tzinfo=dt.UTC)  # Lisbon is on UTC in January; 2018-01-03 cloudy
    ipma.daily(ipma_document(dt.datetime(2018, 1, 2, 19, 31, 2)))  # the issue of the evening before
    async with Plant(Config(), "stepped", start=night, initial_soc=0.3, meters_port=0, inverter_port=0,
                     control_port=0) as plant:  # fmt: skip
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma.base_url, "scm-rr-wf"))
        async with daemon(cfg, tmp_path / "first.log") as first:
            # the limiter ramps the grid from SCM's discharge to the charge at half the 10 %/min limit: about
            # 11 minutes, not one step
            charged = dt.datetime(2018, 1, 3, 2, 15, tzinfo=dt.UTC).timestamp()
            await wait_for("the night charge", lambda: plant.state.t_utc >= charged, first)
            assert plant.state.setpoint_w == -2700.0
            assert await first.stop() == 0, first.log_text()
    decided = first.events("forecast.decision")
    assert [(e["date"], e["cloudy"], e["fallback_used"]) for e in decided] == [("2018-01-03", True, False)]
    assert ipma.hits() >= 1
    first_rows = rows(data / "telemetry.sqlite")
    assert first_rows[-1]["mode"] == "night-charge" and first_rows[-1]["forecast_cloudy"] == 1
    assert (data / "run-summary.json").is_file()

    again = dt.datetime(2018, 1, 3, 3, 0, tzinfo=dt.UTC)
    with refused_port() as down:  # IPMA is down from now on
        async with Plant(Config(), "stepped", start=again, initial_soc=0.25, meters_port=0, inverter_port=0,
                         control_port=0) as plant:  # fmt: skip
            ipma_down = f"http://127.0.0.1:{down}/open-data"
            cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, data, ipma_down, "scm-rr-wf"))
            async with daemon(cfg, tmp_path / "second.log", "--max-cycles", "15") as second:
                async with asyncio.timeout(WAIT_S):
                    assert await second.proc.wait() == 0, second.log_text()
            assert plant.state.setpoint_w == 0.0  # the shutdown setpoint after the last cycle

    second_rows = [r for r in rows(data / "telemetry.sqlite") if r["t_utc"] >= again.timestamp()]
    assert len(second_rows) == 15
    # the charge resumes at once, ramped in by the limiter from the grid as the restart left it
    assert all(r["mode"] in ("ramp", "night-charge") and r["forecast_cloudy"] == 1 for r in second_rows[1:])
    commands = [r["battery_cmd_w"] for r in second_rows[1:]]
    assert all(b < a < 0 for a, b in itertools.pairwise(commands))
    assert not second.events("forecast.decision"), "the persisted decision was used, IPMA not asked again"


# --- live edits -------------------------------------------------------------------------------------------


async def test_live_edits_apply_invalid_ones_are_refused_and_sighup_reloads(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    async with sunny_plant() as plant:
        doc = config_doc(plant, data, ipma.base_url)
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log") as d:
            await wait_for("10 cycles", lambda: plant.state.tick >= 10, d)
            assert plant.state.setpoint_w < -1000.0  # charging the whole surplus (> 1000 W)

            doc["battery"]["charge_power_max_w"] = 800.0
            doc["setpoints"]["night_charge"]["power_w"] = 800.0  # a power setpoint stays within the limits
            write_yaml(cfg, doc)
            await wait_for("config_applied", lambda: bool(d.events("config_applied")), d)
            applied_at = plant.state.tick
            await wait_for("10 more cycles", lambda: plant.state.tick >= applied_at + 10, d)
            assert plant.state.setpoint_w == -800.0, "the new charge limit holds"

            bad = json.loads(json.dumps(doc))
            bad["battery"]["charge_power_max_w"] = -5.0
            write_yaml(cfg, bad)
            await wait_for("config_refused", lambda: bool(d.events("config_refused")), d)
            refused_at = plant.state.tick
            await wait_for("10 more cycles", lambda: plant.state.tick >= refused_at + 10, d)
            assert d.proc.returncode is None, "an invalid edit does not stop the daemon"
            assert plant.state.setpoint_w == -800.0, "the running setpoints stay"

            d.proc.send_signal(signal.SIGHUP)  # the file did not change: only SIGHUP makes it read again
            await wait_for("a reload on SIGHUP", lambda: len(d.events("config_refused")) == 2, d)
            assert await d.stop() == 0, d.log_text()

    applied = d.events("config_applied")
    assert len(applied) == 1
    assert applied[0]["changed"] == {
        "battery.charge_power_max_w": "5000.0 -> 800.0",
        "setpoints.night_charge.power_w": "2700.0 -> 800.0",
    }
    refused = d.events("config_refused")[0]
    assert refused["file"] == str(cfg)
    assert "charge_power_max_w" in refused["field"]
    assert refused["reason"]
    assert [e["signal"] for e in d.events("reload_requested")] == ["SIGHUP"]
    telemetry = rows(data / "telemetry.sqlite")
    assert min(r["battery_cmd_w"] for r in telemetry[:8]) < -1000.0
    assert all(r["battery_cmd_w"] >= -800.0 for r in telemetry[applied_at + 1 :])


async def test_a_live_edit_of_the_decision_time_moves_the_daily_job_on_the_system_clock(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    """The 01:30 job runs on APScheduler with the system clock; an edit of night_charge.decision_time must
    replace it (it kept firing at the old time: the scheduler was built after the edit fan-out)."""
    lisbon = Config().site.tz
    profiles = ramp_profiles(pv_w_per_s=0.0, load_w=1000.0, hours=2.0)
    async with Plant(Config(), "realtime", profiles=profiles, start=T0_UTC, meters_port=0, inverter_port=0,
                     control_port=0) as plant:  # fmt: skip
        doc = config_doc(plant, tmp_path / "data", ipma.base_url, strategy="scm-rr-wf")
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log", clock="realtime") as d:
            await wait_for("the daily job", lambda: bool(d.events("forecast.scheduled")), d)
            first = d.events("forecast.scheduled")[0]
            assert first["decision_time"] == "01:30"
            assert (first["trigger"], first["timer"]) == ("DailyLocalTimeTrigger", "AsyncIOScheduler")
            assert dt.datetime.fromisoformat(first["next_run"]).astimezone(lisbon).time() == dt.time(1, 30)

            doc["setpoints"]["night_charge"]["decision_time"] = "01:10"
            write_yaml(cfg, doc)
            await wait_for("the job moved", lambda: len(d.events("forecast.scheduled")) == 2, d)
            edited_at = dt.datetime.now(dt.UTC)
            assert await d.stop() == 0, d.log_text()

    moved = d.events("forecast.scheduled")[1]
    next_run = dt.datetime.fromisoformat(moved["next_run"])
    assert moved["decision_time"] == "01:10"
    assert next_run.astimezone(lisbon).time() == dt.time(1, 10)
    assert edited_at - dt.timedelta(minutes=1) < next_run <= edited_at + dt.timedelta(hours=25)
    assert [(e["was"], e["now"]) for e in d.events("forecast.rescheduled")] == [("01:30", "01:10")]
    assert d.events("config_applied")[0]["changed"] == {
        "setpoints.night_charge.decision_time": "'01:30:00' -> '01:10:00'"
    }


# --- bad input --------------------------------------------------------------------------------------------


async def test_a_bad_clock_or_config_is_refused_with_exit_code_2(tmp_path: Path) -> None:
    bad_clock = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "controller.cli", "run", "--clock", "accelerated:-3",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    _, err = await bad_clock.communicate()
    assert bad_clock.returncode == 2
    assert "accelerated:N needs a positive factor" in err.decode()

    cfg = tmp_path / "site.yaml"
    cfg.write_text("setpoints:\n  control_period_s: 0.01\n", encoding="utf-8")
    bad_config = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "controller.cli", "run", "--config", str(cfg),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    _, err = await bad_config.communicate()
    assert bad_config.returncode == 2
    text = err.decode()
    assert str(cfg) in text and "control_period_s" in text


async def test_no_plant_to_step_the_clock_is_a_one_line_start_error(tmp_path: Path) -> None:
    cfg = tmp_path / "site.yaml"
    with refused_port() as control_port:  # no plant control interface there
        cfg.write_text(
            f"daemon:\n  data_dir: {tmp_path / 'data'}\nobservability:\n  metrics_port: 0\n"
            f"plant:\n  control_port: {control_port}\n",
            encoding="utf-8",
        )
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "controller.cli", "run", "--config", str(cfg), "--clock", "stepped",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        _, err = await proc.communicate()
    assert proc.returncode == 1
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vrfb-ems run: cannot start:")


# --- one controller per battery ---------------------------------------------------------------------------


async def test_a_second_daemon_on_the_same_data_folder_is_refused_naming_the_holder(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    async with sunny_plant() as plant:
        doc = config_doc(plant, data, ipma.base_url)
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "first.log") as first:
            await wait_for("5 cycles", lambda: plant.state.tick >= 5, first)
            async with daemon(cfg, tmp_path / "second.log") as second:
                async with asyncio.timeout(WAIT_S):
                    code = await second.proc.wait()
            assert code == 1, second.log_text()
            lines = [ln for ln in second.log_text().splitlines() if ln.startswith("vrfb-ems run:")]
            assert len(lines) == 1 and len(lines[0]) < 300, second.log_text()
            assert f"PID {first.proc.pid}" in lines[0] and str(data) in lines[0]
            assert first.proc.returncode is None, "the first one runs on"
            first.proc.kill()  # no clean exit: the kernel releases the lock with the process
            await first.proc.wait()
        async with daemon(cfg, tmp_path / "third.log", "--max-cycles", "3") as third:
            async with asyncio.timeout(WAIT_S):
                assert await third.proc.wait() == 0, third.log_text()
    t = [r["t_utc"] for r in rows(data / "telemetry.sqlite")]
    assert len(t) == len(set(t)), "no slot recorded twice"


async def test_live_edits_that_cannot_be_read_are_refused_and_the_daemon_runs_on(
    tmp_path: Path, ipma: IpmaServer
) -> None:
    data = tmp_path / "data"
    async with sunny_plant() as plant:
        doc = config_doc(plant, data, ipma.base_url)
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        good = cfg.read_bytes()
        async with daemon(cfg, tmp_path / "daemon.log") as d:
            await wait_for("10 cycles", lambda: plant.state.tick >= 10, d)
            bad_edits = [
                good.replace(b"name: ", b"name: \xc9 ", 1),  # an editor saving Latin-1
                b"",  # truncated to nothing
                good[: good.index(b"charge_power_max_w: 5000") + len(b"charge_power_max_w: 50")][:-20],  # cut
            ]
            for n, bad in enumerate(bad_edits, start=1):
                tmp = cfg.with_suffix(".tmp")
                tmp.write_bytes(bad)
                os.replace(tmp, cfg)
                await wait_for(f"refusal {n}", lambda n=n: len(d.events("config_refused")) >= n, d)  # type: ignore[misc]
                assert d.proc.returncode is None
            at = plant.state.tick
            await wait_for("5 more cycles", lambda: plant.state.tick >= at + 5, d)
            assert await d.stop() == 0, d.log_text()
    refused = d.events("config_refused")
    assert [e["file"] for e in refused] == [str(cfg)] * 3
    assert "UTF-8" in refused[0]["reason"] and "empty" in refused[1]["reason"]
    assert not d.events("config_applied"), "the running configuration stayed"


# --- every wait has a deadline ----------------------------------------------------------------------------


async def test_sigterm_ends_the_daemon_in_time_while_its_forecast_worker_is_stuck(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    from tests.ipma_server import Reply

    ipma_server.daily(Reply.trickle(ipma_document(), 2.0))  # the whole deadline long, and more
    with refused_port() as port:  # the devices refuse (the fallback covers it)
        doc = config_doc(PlantPorts(port, port, port), tmp_path / "data", ipma_server.base_url, "scm-rr-wf")
        doc["devices"]["battery_inverter"]["device_id"] = 3  # one port for all: each its own id
        doc["forecast"]["timeout_s"] = 120.0  # the request alone would outlive the test
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        log_path = tmp_path / "daemon.log"
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "controller.cli", "run", "--config", str(cfg),
                "--clock", "accelerated:1", "--start", "2018-01-03T01:40:00+00:00",
                stdout=fd, stderr=asyncio.subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )  # fmt: skip
        finally:
            os.close(fd)
        d = DaemonProcess(proc, log_path)
        try:
            await wait_for("the forecast request", lambda: ipma_server.hits() >= 1, d)
            await wait_for("3 cycles", lambda: len(d.events("fault_started")) >= 1, d)
            proc.send_signal(signal.SIGTERM)
            async with asyncio.timeout(30.0):  # the unit's TimeoutStopSec
                code = await proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert code == 1, "no device answered: the shutdown setpoint was never confirmed\n" + d.log_text()
    (unconfirmed,) = d.events("shutdown_setpoint_unconfirmed")
    assert unconfirmed["confirmed"] is False and unconfirmed["attempts"] >= 3
    assert d.events("daemon_stopped")[0]["shutdown_confirmed"] is False, d.log_text()


async def test_a_start_that_fails_releases_the_data_folder_and_the_device(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from controller.daemon.app import Daemon, RunOptions
    from controller.daemon.lock import DataDirLock, DeviceLock, written_devices

    monkeypatch.setenv("VRFB_EMS_LOCK_DIRS", str(tmp_path / "locks"))
    (tmp_path / "locks").mkdir()
    base = Config()
    with refused_port() as port:  # the plant's clock does not answer: the start fails
        cfg = base.model_copy(update={
            "daemon": base.daemon.model_copy(update={"data_dir": str(tmp_path / "data")}),
            "plant": base.plant.model_copy(update={"control_port": port}),
            "observability": base.observability.model_copy(update={"metrics_port": 0}),
        })  # fmt: skip
        with pytest.raises(OSError):
            await Daemon(cfg, config_path=None, options=RunOptions(clock="stepped", max_cycles=1)).run()
    DataDirLock(tmp_path / "data").release()  # free again at once, in the same process
    DeviceLock(written_devices(cfg)).release()
