"""sd_notify on real unix datagram sockets, the watchdog pacing, JSON logs for journald, and deploy/."""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from controller.daemon.logging import configure_logging, stream_is_journal
from controller.daemon.record import CycleRecord
from controller.daemon.systemd import Notifier, SystemdSink, WatchdogPacer, status_line, watchdog_interval_s

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


class Listener:
    """The service manager's end: a bound AF_UNIX datagram socket, read without blocking forever."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(5.0)

    def receive(self) -> list[str]:
        return self.sock.recv(4096).decode().split("\n")

    def pending(self) -> list[list[str]]:
        """Every datagram already queued (the sends are synchronous, so they are all here)."""
        self.sock.setblocking(False)
        out = []
        try:
            while True:
                out.append(self.sock.recv(4096).decode().split("\n"))
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(5.0)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[dict[str, str], Listener]]:
    address = str(tmp_path / "notify.sock")
    if len(address.encode()) >= 100:  # sun_path holds 108 bytes
        pytest.skip("temporary folder path too long for a unix socket")
    listener = Listener(address)
    try:
        yield {"NOTIFY_SOCKET": address}, listener
    finally:
        listener.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[dict[str, str], Listener]]:
    name = f"vrfb-ems-test-{uuid.uuid4().hex}"
    listener = Listener("\0" + name)
    try:
        yield {"NOTIFY_SOCKET": "@" + name}, listener
    finally:
        listener.close()


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def record(**kw: Any) -> CycleRecord:
    base: dict[str, Any] = dict(
        t_utc=1_514_808_000.0,
        pv_w=1234.4,
        load_w=800.0,
        grid_w=-434.0,
        battery_cmd_w=434.0,
        battery_w=430.0,
        soc=0.4521,
        mode="scm",
        reason="none",
        ramp_violation=False,
        ramp_controlled=False,
        faults=(),
        cycle_ms=1.0,
    )
    base.update(kw)
    return CycleRecord(**base)


# --- sd_notify -----------------------------------------------------------------------------------------


def test_ready_status_watchdog_and_stopping_reach_a_path_socket(
    path_socket: tuple[dict[str, str], Listener],
) -> None:
    env, listener = path_socket
    n = Notifier(env)
    assert n.enabled
    assert n.ready("started")
    assert listener.receive() == ["READY=1", "STATUS=started"]
    assert n.status("mode scm,\nSOC 45 %")  # a newline would start another assignment: flattened
    assert listener.receive() == ["STATUS=mode scm, SOC 45 %"]
    assert n.watchdog()
    assert listener.receive() == ["WATCHDOG=1"]
    assert n.stopping("commanding 0 W")
    assert listener.receive() == ["STOPPING=1", "STATUS=commanding 0 W"]
    n.close()


def test_an_abstract_socket_name_with_at_works(abstract_socket: tuple[dict[str, str], Listener]) -> None:
    env, listener = abstract_socket
    n = Notifier(env)
    assert n.ready()
    assert listener.receive() == ["READY=1"]
    n.close()


def test_no_notify_socket_is_a_no_op_and_a_gone_manager_does_not_raise(tmp_path: Path) -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.status("x") and not n.stopping()
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1234"}).enabled  # not a unix socket: off, with a warning
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert gone.enabled
    assert not gone.watchdog()  # the send fails: False, logged once, never raised into the loop
    assert not gone.watchdog()
    gone.close()


def test_watchdog_interval_from_the_environment() -> None:
    pid = os.getpid()
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000"}) == 30.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": str(pid)}) == 30.0
    assert (
        watchdog_interval_s({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": str(pid + 1)}) is None
    )  # inherited
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None


def test_the_watchdog_is_fed_on_healthy_cycles_at_half_the_interval(
    path_socket: tuple[dict[str, str], Listener],
) -> None:
    env, listener = path_socket
    n = Notifier(env)
    pacer = WatchdogPacer(n, 10.0)  # WATCHDOG_USEC=10 s: a ping at most every 5 s
    sent = []
    for k in range(13):  # cycles every 1 s
        sent.append(pacer.cycle_done(100.0 + k, healthy=True))
    assert [k for k, s in enumerate(sent) if s] == [0, 5, 10]
    assert listener.pending() == [["WATCHDOG=1"]] * 3
    assert not pacer.cycle_done(200.0, healthy=False)  # an unhealthy cycle never feeds it
    assert listener.pending() == []
    assert pacer.cycle_done(201.0, healthy=True)
    assert not WatchdogPacer(n, None).cycle_done(300.0, healthy=True)  # no WATCHDOG_USEC: off
    n.close()


def test_the_sink_sends_ready_then_status_on_changes_and_paces_the_watchdog(
    path_socket: tuple[dict[str, str], Listener],
) -> None:
    env, listener = path_socket
    clock = Clock()
    sink = SystemdSink.from_env(
        {**env, "WATCHDOG_USEC": "4000000"}, clock=clock, status_interval_s=10.0, ready_on_first_cycle=True
    )
    sink.cycle(record(), None)
    first = listener.pending()
    assert ["WATCHDOG=1"] in first
    assert ["READY=1", "STATUS=mode scm, SOC 45.2 %, PV 1234 W, load 800 W, battery +434 W"] in first
    clock.t += 1.0
    sink.cycle(record(), None)  # same mode, no faults, 1 s later: nothing
    assert listener.pending() == []
    clock.t += 1.0
    sink.cycle(record(mode="ramp"), None)  # 2 s = half the watchdog interval; the mode changed
    got = listener.pending()
    assert ["WATCHDOG=1"] in got
    assert ["STATUS=mode ramp, SOC 45.2 %, PV 1234 W, load 800 W, battery +434 W"] in got
    clock.t += 2.0
    sink.cycle(record(mode="ramp", pv_w=None, faults=("pv-meter",), overrun=True), None)  # late: not healthy
    assert listener.pending() == [
        ["STATUS=mode ramp, SOC 45.2 %, PV n/a, load 800 W, battery +434 W; faults: pv-meter"]
    ]
    clock.t += 10.0
    sink.cycle(record(mode="ramp", pv_w=None, faults=("pv-meter",)), None)  # healthy again; status due
    got = listener.pending()
    assert ["WATCHDOG=1"] in got and len(got) == 2
    assert sink.stopping("shutting down")
    assert listener.receive() == ["STOPPING=1", "STATUS=shutting down"]
    sink.notifier.close()


def test_by_default_the_sink_leaves_ready_to_the_daemon(path_socket: tuple[dict[str, str], Listener]) -> None:
    env, listener = path_socket
    sink = SystemdSink.from_env(env)  # no WATCHDOG_USEC: no watchdog pings either
    sink.cycle(record(), None)
    assert listener.pending() == [["STATUS=mode scm, SOC 45.2 %, PV 1234 W, load 800 W, battery +434 W"]]
    sink.notifier.close()


def test_the_sink_without_systemd_does_nothing() -> None:
    sink = SystemdSink.from_env({})
    sink.cycle(record(), None)
    assert not sink.stopping()


def test_status_line_handles_missing_values() -> None:
    line = status_line(record(soc=None, pv_w=float("nan"), load_w=None, mode="fallback", faults=("a", "b")))
    assert line == "mode fallback, SOC n/a, PV n/a, load n/a, battery +434 W; faults: a, b"


# --- logging -------------------------------------------------------------------------------------------


@pytest.fixture
def restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
        logging.captureWarnings(False)
        structlog.reset_defaults()


def test_json_logs_one_object_per_line_with_timestamp_level_and_fields(restore_logging: None) -> None:
    out = io.StringIO()
    configure_logging("info", json=True, stream=out, journald=False)
    log = structlog.get_logger("vrfb_ems.test")
    log.info("cycle_overrun", cycle_ms=2100.5, skipped=1)
    log.debug("not shown at info")
    logging.getLogger("apscheduler.scheduler").info("third-party chatter is kept at WARNING")
    logging.getLogger("apscheduler.scheduler").warning("job missed")
    logging.getLogger("pymodbus.client").warning("reconnecting")  # the drivers log device faults once
    logging.getLogger("pymodbus.client").error("connection lost")
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("sink_failed", sink="X")
    lines = out.getvalue().splitlines()
    events = [json.loads(line) for line in lines]
    assert [e["event"] for e in events] == ["cycle_overrun", "job missed", "connection lost", "sink_failed"]
    first = events[0]
    assert list(first)[:4] == ["timestamp", "level", "logger", "event"]
    assert first["level"] == "info" and first["logger"] == "vrfb_ems.test"
    assert first["cycle_ms"] == 2100.5 and first["skipped"] == 1
    assert first["timestamp"].endswith("Z")
    assert events[1]["level"] == "warning" and events[1]["logger"] == "apscheduler.scheduler"
    assert events[2]["level"] == "error" and events[2]["logger"] == "pymodbus.client"
    assert events[3]["level"] == "error" and "ValueError" in json.dumps(events[3]["exception"])


def test_journald_lines_carry_the_syslog_priority_prefix(restore_logging: None, tmp_path: Path) -> None:
    out = io.StringIO()
    configure_logging("debug", json=True, stream=out, journald=True)
    log = structlog.get_logger("vrfb_ems.test")
    log.warning("fault_started", fault="grid-meter")
    log.debug("detail")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("<4>{") and json.loads(lines[0][3:])["fault"] == "grid-meter"
    assert lines[1].startswith("<7>{")
    with open(tmp_path / "f", "w") as f:
        st = os.fstat(f.fileno())
        assert stream_is_journal(f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not stream_is_journal(f, {"JOURNAL_STREAM": "1:2"})
        assert not stream_is_journal(f, {})


def test_a_second_configuration_replaces_the_first(restore_logging: None) -> None:
    first, second = io.StringIO(), io.StringIO()
    configure_logging("info", json=True, stream=first, journald=False)
    log = structlog.get_logger("vrfb_ems.test")
    log.info("one")
    configure_logging("info", json=False, stream=second)
    log.info("two")
    assert "two" not in first.getvalue() and "one" in first.getvalue()
    assert "two" in second.getvalue() and not second.getvalue().lstrip().startswith("{")


# --- deploy/ -------------------------------------------------------------------------------------------


def unit_settings() -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in (DEPLOY / "vrfb-ems.service").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    return settings


def test_the_unit_runs_the_daemon_as_a_hardened_notify_service() -> None:
    s = unit_settings()
    assert s["Type"] == ["notify"]
    assert s["ExecStart"][0].endswith("/vrfb-ems run --config /etc/vrfb-ems/site.yaml")
    assert "kill -HUP $MAINPID" in s["ExecReload"][0]
    assert s["Restart"] == ["on-failure"]
    assert s["User"] == ["vrfb-ems"] and s["Group"] == ["vrfb-ems"]
    assert int(s["WatchdogSec"][0].rstrip("s")) >= 10
    assert s["NoNewPrivileges"] == ["yes"] and s["ProtectSystem"] == ["strict"]
    assert s["ProtectHome"] == ["yes"] and s["PrivateTmp"] == ["yes"]
    assert s["StateDirectory"] == ["vrfb-ems"] and "/var/lib/vrfb-ems" in s["ReadWritePaths"][0]
    assert s["NotifyAccess"] == ["main"]
    assert s["KillSignal"] == ["SIGTERM"]


def test_the_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    unit = tmp_path / "vrfb-ems.service"
    shutil.copy(DEPLOY / "vrfb-ems.service", unit)
    done = subprocess.run(
        [analyze, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    entry_point = unit_settings()["ExecStart"][0].split()[0]
    # Not installed here: the venv's entry point; in a container without systemd units, the targets.
    tolerated = (f"Command {entry_point} is not executable", "sysinit.target not found")
    problems = [
        line
        for line in (done.stdout + done.stderr).splitlines()
        if line.strip() and not any(t in line for t in tolerated)
    ]
    assert not problems, done.stdout + done.stderr


def test_systemd_analyze_verify_does_report_a_bad_unit(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key and a bad value are reported."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    unit = tmp_path / "vrfb-ems.service"
    text = (DEPLOY / "vrfb-ems.service").read_text()
    unit.write_text(text.replace("ProtectSystem=strict", "ProtectSystem=bogus\nNoNewPrivilege=yes"))
    done = subprocess.run(
        [analyze, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    out = done.stdout + done.stderr
    assert "NoNewPrivilege" in out and "bogus" in out


def test_the_install_script_is_valid_shell_and_changes_nothing_in_dry_run(tmp_path: Path) -> None:
    script = DEPLOY / "install.sh"
    assert os.access(script, os.X_OK)
    assert subprocess.run(["bash", "-n", str(script)], check=False).returncode == 0
    before = sorted(p.name for p in Path("/etc").iterdir())
    env = {**os.environ, "PYTHON": sys.executable}
    done = subprocess.run(
        ["bash", str(script), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=tmp_path,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert "+ useradd --system" in out or "user vrfb-ems exists" in out
    assert "-m venv /opt/vrfb-ems/envs/" in out  # a fresh environment, then the switch of the link
    for step in (
        f"--no-deps --no-build-isolation {REPO}",
        "ln -sfn envs/",
        "/etc/vrfb-ems/site.yaml",
        "check-config",
        "install -m 0644",
        "systemctl daemon-reload",
        "systemctl enable vrfb-ems.service",
    ):
        assert step in out, step
    steps = out.split("\n\ndry run")[0].splitlines()
    assert all(line[:2] in ("+ ", "= ") or line.startswith("    ") for line in steps)  # the pins indented
    uninstall = subprocess.run(
        ["bash", str(script), "--dry-run", "--uninstall"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert (
        uninstall.returncode == 0 and "rm -rf /opt/vrfb-ems/venv /opt/vrfb-ems/previous" in uninstall.stdout
    )
    assert "kept /etc/vrfb-ems" in uninstall.stdout
    assert sorted(p.name for p in Path("/etc").iterdir()) == before
    bad = subprocess.run(
        ["bash", str(script), "--nope"], capture_output=True, text=True, timeout=60, check=False
    )
    assert bad.returncode == 2 and "--nope" in bad.stderr
