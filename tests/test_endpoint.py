"""The HTTP endpoint at its edges, over real sockets on loopback: clients that go away mid-request or
mid-reply."""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from structlog.testing import capture_logs

from controller.daemon.metrics import Health, Metrics, MetricsServer

WAIT_S = 30.0  # generous: a loaded 2-core machine; nothing here asserts on speed


# --- helpers ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Held:
    status: int
    body: bytes
    content_type: str


class HeldRoutes:
    """A route that answers only when the test lets it, as a slow query would: ``/held`` waits for
    `release`; `arrived` counts the requests waiting in it."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.arrived = threading.Semaphore(0)

    def handle(self, path: str) -> Held | None:
        if path != "/held":
            return None
        self.arrived.release()
        self.release.wait(WAIT_S)
        return Held(200, b"held\n" * 20_000, "text/plain")

    def wait_arrived(self, n: int) -> None:
        for _ in range(n):
            assert self.arrived.acquire(timeout=WAIT_S), "the requests did not reach the route"


@contextlib.contextmanager
def endpoint(token: str | None = None) -> Iterator[tuple[MetricsServer, HeldRoutes]]:
    routes = HeldRoutes()
    with MetricsServer(Metrics(), Health(), "127.0.0.1", 0, routes=routes, token=token) as server:
        try:
            yield server, routes
        finally:
            routes.release.set()


def exchange(address: tuple[str, int], request: bytes, timeout_s: float = WAIT_S) -> bytes:
    """Send `request` on a new connection and read until the server closes it (b"" when it closes at
    once, whatever was received before a reset)."""
    got = b""
    with socket.create_connection(address, timeout=timeout_s) as s:
        s.sendall(request)
        with contextlib.suppress(ConnectionResetError):
            while data := s.recv(65536):
                got += data
    return got


def status_of(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/") else 0


def healthz(address: tuple[str, int], token: str | None = None, timeout_s: float = WAIT_S) -> int:
    """The status of a fresh GET /healthz; 0 when the server closed without an answer (or none in time)."""
    auth = f"Authorization: Bearer {token}\r\n".encode() if token else b""
    request = b"GET /healthz HTTP/1.0\r\nHost: 127.0.0.1\r\n" + auth + b"\r\n"
    try:
        return status_of(exchange(address, request, timeout_s))
    except OSError:
        return 0


def reset(s: socket.socket) -> None:
    """Close `s` with a reset, as a client that crashed or lost its network does."""
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


# --- a client that goes away ------------------------------------------------------------------------------


def test_a_client_that_goes_away_mid_request_or_mid_reply_leaves_no_traceback(
    capfd: pytest.CaptureFixture[str],
) -> None:
    with endpoint() as (server, routes), capture_logs() as logs:
        waiting = [socket.create_connection(server.address, timeout=WAIT_S) for _ in range(5)]
        for s in waiting:
            s.sendall(b"GET /held HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        routes.wait_arrived(len(waiting))
        for s in waiting:
            reset(s)  # gone before the reply: its writes fail
        for _ in range(5):
            half = socket.create_connection(server.address, timeout=WAIT_S)
            half.sendall(b"GET /healthz HTTP/1.0\r\nHo")
            reset(half)  # gone mid-request
        routes.release.set()
        deadline = time.monotonic() + WAIT_S
        while len([e for e in logs if e["event"] == "http_peer_gone"]) < 10:
            assert time.monotonic() < deadline, logs
            time.sleep(0.02)
        assert healthz(server.address) == 503
    gone = [e for e in logs if e["event"] == "http_peer_gone"]
    assert {e["during"] for e in gone} >= {"request", "reply"}
    assert {e["log_level"] for e in gone} == {"debug"} and not any("exc_info" in e for e in gone)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Exception occurred" not in err, err


def test_an_error_in_a_handler_is_one_log_line_not_a_traceback(capfd: pytest.CaptureFixture[str]) -> None:
    class Broken:
        def handle(self, path: str) -> Any:
            if path == "/broken":
                return object()  # not an answer: the handler fails on it
            return None

    with (
        MetricsServer(Metrics(), Health(), "127.0.0.1", 0, routes=Broken()) as server,
        capture_logs() as logs,
    ):
        exchange(server.address, b"GET /broken HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        deadline = time.monotonic() + WAIT_S
        while not [e for e in logs if e["event"] == "http_request_failed"]:
            assert time.monotonic() < deadline, logs
            time.sleep(0.02)
        assert healthz(server.address) == 503
    [failed] = [e for e in logs if e["event"] == "http_request_failed"]
    assert failed["log_level"] == "error" and "AttributeError" in failed["error"]
    assert "Traceback" not in capfd.readouterr().err
