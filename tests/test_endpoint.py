"""The HTTP endpoint at its edges, over real sockets on loopback: clients that trickle their request, that
never finish it, that lack the token, that go away mid-reply; and the same against a real daemon."""

from __future__ import annotations

import asyncio
import contextlib
import select
import socket
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from controller.daemon.metrics import Health, Metrics, MetricsServer
from controller.daemon.metrics.intake import MAX_CLIENTS, MAX_PENDING, UNAUTHENTICATED_BYTES
from tests.ipma_server import IpmaServer
from tests.ports import listening_socket
from tests.test_daemon import config_doc, daemon, sunny_plant, wait_for, write_yaml

TOKEN = "a-token-long-enough-0123"
WAIT_S = 30.0  # generous: a loaded 2-core machine; nothing here asserts on speed
TRICKLERS = 20  # the fault campaign's count: more than MAX_CLIENTS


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


class Trickle:
    """`n` clients each sending a request a little at a time (`chunks`, one every `every_s`), and connecting
    again when the server closes them: the fault campaign's starving clients. For each client, what every
    connection the server closed had received."""

    def __init__(self, address: tuple[str, int], chunks: list[bytes], every_s: float, n: int = TRICKLERS):
        self.address, self.chunks, self.every_s = address, chunks, every_s
        self.stop = threading.Event()
        self.started = threading.Semaphore(0)  # one per connection that has sent its first chunk
        self.closed: list[list[bytes]] = [[] for _ in range(n)]
        self.threads = [threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(n)]

    def __enter__(self) -> Trickle:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(WAIT_S)
        assert not any(t.is_alive() for t in self.threads)

    def wait_started(self, n: int) -> None:
        for _ in range(n):
            assert self.started.acquire(timeout=WAIT_S), "the trickling clients did not connect"

    def every_one_closed(self) -> bool:
        return all(self.closed)

    def running(self) -> bool:
        return not self.stop.is_set() and all(t.is_alive() for t in self.threads)

    def _run(self, i: int) -> None:
        while not self.stop.is_set():
            with socket.create_connection(self.address, timeout=WAIT_S) as s:
                got, closed = self._trickle(s)
            if closed:
                self.closed[i].append(got)
            self.stop.wait(0.05)

    def _trickle(self, s: socket.socket) -> tuple[bytes, bool]:
        got, sent, next_at = b"", 0, time.monotonic()
        while not self.stop.is_set():
            if time.monotonic() >= next_at:
                try:
                    s.sendall(self.chunks[min(sent, len(self.chunks) - 1)])
                except OSError:
                    return got, True
                if sent == 0:
                    self.started.release()
                sent, next_at = sent + 1, next_at + self.every_s
            s.settimeout(max(0.01, min(0.2, next_at - time.monotonic())))
            try:
                data = s.recv(4096)
            except TimeoutError:
                continue
            except OSError:  # reset
                return got, True
            if not data:
                return got, True
            got += data
        return got, False


def header_lines() -> list[bytes]:
    """The campaign's trickle: a request line, then one more header line at each step, never the end."""
    return [
        b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n",
        *(b"X-Trickle-%d: 1\r\n" % i for i in range(100)),
    ]


def bytes_of(request: bytes) -> list[bytes]:
    return [request[i : i + 1] for i in range(len(request))]


# --- a trickle cannot starve the endpoint -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("chunks", "every_s"),
    [(header_lines(), 5.0), (bytes_of(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n" * 10), 0.2)],
    ids=["a-header-line-every-5s", "a-byte-every-0.2s"],
)
def test_healthz_answers_while_20_clients_trickle_their_requests(chunks: list[bytes], every_s: float) -> None:
    with endpoint() as (server, _), Trickle(server.address, chunks, every_s) as trickle:
        trickle.wait_started(TRICKLERS)  # all 20 connected and sending: more than MAX_CLIENTS
        assert healthz(server.address) == 503, "a fresh request is answered (503: no cycle yet)"
        assert trickle.running(), "while the trickle runs"
        deadline = time.monotonic() + WAIT_S
        while not trickle.every_one_closed():
            assert time.monotonic() < deadline, "a trickling connection was never closed"
            time.sleep(0.05)
        assert healthz(server.address) == 503
    replies = {got for closed in trickle.closed for got in closed}
    assert all(r.startswith(b"HTTP/1.0 408 ") or r == b"" for r in replies), replies
    assert any(r.startswith(b"HTTP/1.0 408 ") for r in replies), "told why, when it still listens"


def test_connections_that_never_send_beyond_max_pending_drop_the_oldest() -> None:
    with endpoint() as (server, _):
        idle = [socket.create_connection(server.address, timeout=WAIT_S) for _ in range(MAX_PENDING + 4)]
        try:
            assert healthz(server.address) == 503, "a complete request is answered all the same"
            ends = []
            for s in idle:  # each is closed: dropped for a newer one, or at the deadline (408)
                with contextlib.suppress(ConnectionResetError):
                    ends.append(s.recv(4096))
        finally:
            for s in idle:
                s.close()
    dropped = [i for i, end in enumerate(ends) if end == b""]
    assert dropped and dropped == list(range(len(dropped))), "the oldest ones, in their order"
    assert all(end.startswith(b"HTTP/1.0 408 ") for end in ends[len(dropped) :])


def test_requests_beyond_max_clients_answered_at_once_are_closed_at_once_and_served_again_after() -> None:
    with endpoint() as (server, routes):
        held = [socket.create_connection(server.address, timeout=WAIT_S) for _ in range(MAX_CLIENTS)]
        try:
            for s in held:
                s.sendall(b"GET /held HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            routes.wait_arrived(MAX_CLIENTS)
            assert healthz(server.address) == 0, "no thread for a request beyond the limit: closed at once"
            routes.release.set()
            for s in held:
                reply = b""
                while data := s.recv(65536):
                    reply += data
                assert status_of(reply) == 200 and reply.endswith(b"held\n")
        finally:
            for s in held:
                s.close()
        assert healthz(server.address) == 503


# --- the token first --------------------------------------------------------------------------------------


def test_with_a_token_a_request_without_it_is_refused_before_its_headers_are_read() -> None:
    with endpoint(TOKEN) as (server, _):
        # a wrong token, then header lines that never end: 401 at the token's line, the rest unread
        with socket.create_connection(server.address, timeout=WAIT_S) as s:
            s.sendall(b"GET /metrics HTTP/1.1\r\nAuthorization: Bearer wrong-token-0123456\r\n")
            reply = read_while_sending(s, (b"X-More-%d: 1\r\n" % i for i in range(100_000)), 0.05)
        assert status_of(reply) == 401 and b"WWW-Authenticate: Bearer" in reply
        # no token, header lines flooding as fast as the socket takes them: 401 after a few KiB
        with socket.create_connection(server.address, timeout=WAIT_S) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\n")
            flood = (b"X-Flood-%06d: %s\r\n" % (i, b"a" * 80) for i in range(100_000))
            reply = read_while_sending(s, flood, 0.0)
        assert status_of(reply) == 401, "not read to 100 headers (431), nor to their end"
        # no token, header lines trickling: closed at the deadline
        with socket.create_connection(server.address, timeout=WAIT_S) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
            reply = read_while_sending(s, (b"X-Slow-%d: 1\r\n" % i for i in range(100_000)), 0.2)
        assert status_of(reply) == 408
        # the token in the request line, then the headers as usual
        assert (
            status_of(exchange(server.address, f"GET /healthz?token={TOKEN} HTTP/1.0\r\n\r\n".encode()))
            == 503
        )
        assert healthz(server.address, TOKEN) == 503
        ok = exchange(
            server.address,
            f"HEAD /metrics HTTP/1.0\r\nAccept: */*\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode(),
        )
        assert status_of(ok) == 200 and ok.endswith(b"\r\n\r\n"), "HEAD: no body"
        no_token_head = exchange(server.address, b"HEAD /metrics HTTP/1.0\r\n\r\n")
        assert status_of(no_token_head) == 401 and no_token_head.endswith(b"\r\n\r\n")
        # a method other than GET or HEAD is 405 from its line alone, token or not
        post = exchange(server.address, b"POST /api/config HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}")
        assert status_of(post) == 405 and b"Allow: GET, HEAD" in post
        # the unauthenticated budget holds without a flood too: a huge header with no token is a 401
        big = b"GET /healthz HTTP/1.0\r\nCookie: " + b"c" * (UNAUTHENTICATED_BYTES + 1) + b"\r\n\r\n"
        assert status_of(exchange(server.address, big)) == 401


def read_while_sending(s: socket.socket, lines: Iterator[bytes], every_s: float) -> bytes:
    """Send `lines` one by one (`every_s` apart) until the server answers or closes; what it sent."""
    got = b""
    deadline = time.monotonic() + WAIT_S
    for line in lines:
        assert time.monotonic() < deadline, "no answer while the headers kept coming"
        try:
            s.sendall(line)
        except OSError:  # it closed: read what it said
            break
        if select.select([s], [], [], every_s)[0]:
            break
    with contextlib.suppress(ConnectionResetError):
        s.settimeout(WAIT_S)
        while data := s.recv(65536):
            got += data
    return got


def test_bad_request_lines_and_oversized_heads_are_answered_not_raised() -> None:
    with endpoint() as (server, _):
        assert status_of(exchange(server.address, b"GET /" + b"a" * 9000 + b" HTTP/1.0\r\n\r\n")) == 414
        huge = b"GET /healthz HTTP/1.0\r\nHost: 127.0.0.1\r\n" + b"X-Pad: " + b"p" * 70_000 + b"\r\n\r\n"
        assert status_of(exchange(server.address, huge)) == 431
        bad = exchange(server.address, b"GET / HTTP/1.0 extra\r\n\r\n")
        assert b"Error code explanation: 400" in bad, "no version to answer in: an HTTP/0.9 reply"
        assert status_of(exchange(server.address, b"BREW /pot HTTP/1.0\r\n\r\n")) == 501
        assert (
            status_of(exchange(server.address, b"GET http://[::1/ HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n"))
            == 400
        )
        assert exchange(server.address, b"\r\n") == b"", "an empty request line: closed"
        assert healthz(server.address) == 503


# --- a client that goes away ------------------------------------------------------------------------------


def test_a_client_that_goes_away_mid_request_or_mid_reply_leaves_no_traceback(
    capfd: pytest.CaptureFixture[str],
) -> None:
    with capture_logs() as logs, endpoint() as (server, routes):  # every log line of the server captured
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
        capture_logs() as logs,
        MetricsServer(Metrics(), Health(), "127.0.0.1", 0, routes=Broken()) as server,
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


# --- against a real daemon --------------------------------------------------------------------------------


@pytest.mark.slow
async def test_a_running_daemon_answers_healthz_under_the_trickle_and_logs_no_traceback(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    async with sunny_plant() as plant, contextlib.AsyncExitStack() as stack:
        listen = stack.enter_context(listening_socket())
        address = ("127.0.0.1", listen.getsockname()[1])
        doc = config_doc(plant, tmp_path / "data", ipma_server.base_url)
        doc["observability"].update(metrics_port=address[1], token=TOKEN)
        cfg = write_yaml(tmp_path / "site.yaml", doc)
        async with daemon(cfg, tmp_path / "daemon.log", listen=listen) as d:
            await wait_for("the endpoint", lambda: healthz(address, TOKEN, 2.0) in (200, 503), d)

            def trickled() -> tuple[int, bool, list[list[bytes]]]:
                with Trickle(address, header_lines(), 5.0) as trickle:
                    trickle.wait_started(TRICKLERS)
                    answered = healthz(address, TOKEN)
                    running = trickle.running()
                    deadline = time.monotonic() + WAIT_S
                    while not trickle.every_one_closed() and time.monotonic() < deadline:
                        time.sleep(0.05)
                return answered, running, trickle.closed

            answered, running, closed = await asyncio.to_thread(trickled)
            assert answered in (200, 503) and running, "answered while 20 clients trickled"
            assert all(closed), "every trickling connection was closed at the deadline"
            wrong = f"GET /healthz HTTP/1.1\r\nAuthorization: Bearer wrong-{TOKEN}\r\n".encode()
            refused = await asyncio.to_thread(exchange, address, wrong)
            assert status_of(refused) == 401, "answered at the token's line, before the headers end"

            def vanish() -> None:
                for i in range(40):
                    s = socket.create_connection(address, timeout=WAIT_S)
                    path = b"/api/today" if i % 2 else b"/metrics"
                    s.sendall(b"GET " + path + f" HTTP/1.0\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode())
                    reset(s)

            await asyncio.to_thread(vanish)
            assert await asyncio.to_thread(healthz, address, TOKEN) in (200, 503)
            assert await d.stop() == 0, d.log_text()
    log = (tmp_path / "daemon.log").read_text(encoding="utf-8", errors="replace")
    assert "Traceback" not in log and "Exception occurred" not in log, log[-4000:]
