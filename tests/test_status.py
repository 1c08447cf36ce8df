"""`vrfb-ems status`: the state in force from a running daemon over its HTTP endpoint, exit 0 healthy,
1 unhealthy, 3 unreachable, every wait under a deadline."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from config import Config
from controller.cli import main
from controller.daemon.metrics import Health, Metrics, MetricsServer
from controller.daemon.page import make_page
from controller.daemon.record import CycleRecord
from tests.ipma_server import IpmaServer
from tests.ports import listening_socket, refused_port
from tests.test_daemon import config_doc, daemon, sunny_plant, wait_for, write_yaml
from tests.test_page import DAY0, TOKEN, Decisions

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`


def run_status(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "controller.cli", "status", *args], capture_output=True,
                          text=True, timeout=120, check=False)  # fmt: skip


def healthz(port: int) -> int:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as reply:
            return int(reply.status)
    except OSError:
        return 0


async def test_status_prints_the_state_in_force_of_the_running_daemon(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    async with sunny_plant() as plant, contextlib.AsyncExitStack() as stack:
        listen = stack.enter_context(listening_socket())
        port = listen.getsockname()[1]
        doc = config_doc(plant, tmp_path / "data", ipma_server.base_url)
        doc["observability"]["metrics_port"] = port  # as the socket unit and the service agree on
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log", listen=listen) as d:
            await wait_for("a healthy endpoint", lambda: healthz(port) == 200 and plant.state.tick >= 10, d)
            res = await asyncio.to_thread(run_status, "--config", str(cfg))
            raw = await asyncio.to_thread(run_status, "--config", str(cfg), "--json", "--show-config")
            soc = plant.state.soc
            other = tmp_path / "other-site.yaml"  # another site's file, on the same endpoint
            other.write_text(cfg.read_text(encoding="utf-8"), encoding="utf-8")
            wrong = await asyncio.to_thread(run_status, "--config", str(other))
            pid = d.proc.pid
            assert await d.stop() == 0, d.log_text()
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].startswith(
        f"vrfb-ems 0.1.0 at http://127.0.0.1:{port} (PID {pid}, config {cfg.resolve()}): ok"
    )
    assert wrong.returncode == 1, "the daemon that answered runs another configuration"
    assert wrong.stderr.strip() == (
        f"vrfb-ems status: the daemon that answered (PID {pid}) runs {cfg.resolve()}, not {other.resolve()}: "
        "another instance holds this endpoint"
    )
    assert "mode scm" in res.stdout and "devices: pv-meter up, grid-meter up, inverter up" in res.stdout
    state = json.loads(raw.stdout.splitlines()[0])
    assert raw.returncode == 0 and state["health"]["status"] == "ok"
    assert abs(state["cycle"]["soc"] - soc) <= 0.01, "the register's whole percent"
    shown = json.loads("\n".join(raw.stdout.splitlines()[1:]))
    assert shown["config"]["observability"]["metrics_port"] == port


@pytest.fixture
def endpoint() -> Iterator[tuple[MetricsServer, Health, object]]:
    metrics, health = Metrics(), Health()
    page = make_page(Config(), "/nonexistent/telemetry.sqlite", Decisions(), metrics, health)
    with MetricsServer(metrics, health, "127.0.0.1", 0, routes=page.routes) as server:
        yield server, health, page


def test_a_daemon_that_is_not_healthy_exits_1(
    endpoint: tuple[MetricsServer, Health, object], capsys: pytest.CaptureFixture[str]
) -> None:
    server, _, _ = endpoint
    assert main(["status", "--url", server.url]) == 1  # no cycle yet: "starting"
    assert ": starting" in capsys.readouterr().out


def test_a_healthy_endpoint_exits_0_and_names_faults(
    endpoint: tuple[MetricsServer, Health, object], capsys: pytest.CaptureFixture[str]
) -> None:
    server, health, page = endpoint
    record = CycleRecord(
        t_utc=DAY0 + 3600.0, soc=0.42, mode="fallback", reason="missing-pv", faults=("pv-meter",)
    )
    page.view.cycle(record, None)  # type: ignore[attr-defined]
    health.cycle_done()
    assert main(["status", "--url", server.url + "/"]) == 0
    out = capsys.readouterr().out
    assert "mode fallback (reason missing-pv), SOC 42.0 %" in out and "pv-meter DOWN (error since" in out


def test_nothing_listening_exits_3_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with refused_port() as port:
        assert main(["status", "--url", f"http://127.0.0.1:{port}"]) == 3
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("vrfb-ems status: unreachable: http://127.0.0.1:")


def test_a_server_that_never_answers_is_unreachable_after_the_deadline(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)  # accepts connections in the kernel, never reads or answers
        port = listener.getsockname()[1]
        assert main(["status", "--url", f"http://127.0.0.1:{port}", "--timeout", "0.5"]) == 3
    err = capsys.readouterr().err
    assert "no answer in time" in err or "within 0.5 s" in err, err


def test_something_else_on_the_port_is_unreachable(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        port = listener.getsockname()[1]

        def answer() -> None:
            conn, _ = listener.accept()
            with conn:
                conn.recv(4096)
                conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: text/html\r\n\r\n<html>router</html>")

        thread = threading.Thread(target=answer, daemon=True)
        thread.start()
        assert main(["status", "--url", f"http://127.0.0.1:{port}"]) == 3
        thread.join(timeout=10)
    assert "did not answer JSON" in capsys.readouterr().err


def test_the_token_of_the_configuration_is_sent(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    metrics, health = Metrics(), Health()
    page = make_page(Config(), tmp_path / "t.sqlite", Decisions(), metrics, health)
    with MetricsServer(metrics, health, "127.0.0.1", 0, routes=page.routes, token=TOKEN) as server:
        cfg = tmp_path / "site.yaml"
        cfg.write_text(f"observability:\n  metrics_port: {server.port}\n  token: {TOKEN}\n", encoding="utf-8")
        assert main(["status", "--config", str(cfg)]) == 1  # answered (starting): the token was taken
        assert main(["status", "--url", server.url]) == 3  # without it: 401
    assert "answered 401" in capsys.readouterr().err


def test_an_endpoint_turned_off_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text("observability:\n  metrics_port: 0\n", encoding="utf-8")
    assert main(["status", "--config", str(cfg)]) == 2
    assert "metrics_port: 0" in capsys.readouterr().err
