"""The daemon's HTTP endpoint: /metrics, /healthz and the live page's paths, served by a threading HTTP
server that only reads (I/O, threads).

Read-only: GET and HEAD, anything else is 405. Bounded (`intake`): a request line and headers complete
within `HEAD_DEADLINE_S` of the connection, or it is closed; at most `MAX_PENDING` connections still
sending theirs (a new one drops the oldest) and, apart from them, at most `MAX_CLIENTS` requests answered at
once (more are closed at once), so clients that never finish a request cannot keep a complete one out.
Guarded: with a token configured every request needs it (``Authorization: Bearer <token>``, or ``?token=``
for a browser), checked before anything else of the request is looked at; without one (loopback only,
`config.schema.Observability`) the ``Host`` header must name this machine, so a web page elsewhere cannot
read the endpoint through a DNS name rebound to 127.0.0.1. Quiet: a client that goes away mid-request or
mid-reply is one debug line, never a traceback.
"""

from __future__ import annotations

import errno
import gzip
import http.client
import io
import json
import socket
import sys
import threading
from collections.abc import Iterable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any, Protocol
from urllib.parse import urlsplit

import structlog
from prometheus_client.exposition import gzip_accepted

from config.schema import is_loopback
from controller.daemon.metrics.health import Health
from controller.daemon.metrics.intake import (
    HEAD_DEADLINE_S,
    TOKEN_NEEDED,
    Head,
    Slots,
    Verdict,
    bearer_matches,
    query_has_token,
    read_head,
    send_quietly,
)
from controller.daemon.metrics.registry import Metrics

if TYPE_CHECKING:
    from config.schema import Observability

log = structlog.get_logger("vrfb_ems.metrics")

GZIP_MIN_BYTES = 1024
LOCAL_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})


class Answer(Protocol):
    """One answer of the page's routes (`controller.daemon.page.routes.Response`)."""

    @property
    def status(self) -> int: ...
    @property
    def body(self) -> bytes: ...
    @property
    def content_type(self) -> str: ...


class Routes(Protocol):
    """More paths on the endpoint (the live page): an answer, or None for a path that is not theirs."""

    def handle(self, path: str) -> Answer | None: ...


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64  # the kernel's accept queue: a burst of connections is accepted in its order

    def __init__(
        self,
        address: tuple[str, int],
        metrics: Metrics,
        health: Health,
        routes: Routes | None,
        token: str | None,
        hosts: Iterable[str],
        sock: socket.socket | None = None,
    ) -> None:
        self.metrics = metrics
        self.health = health
        self.routes = routes
        self.token = None if token is None else token.encode()
        self.hosts = frozenset(h.lower() for h in hosts)
        self.slots = Slots()
        if sock is not None:  # already bound and listening (socket activation)
            self.address_family = sock.family
            super().__init__(address, _Handler, bind_and_activate=False)
            self.socket.close()
            self.socket = sock
            self.server_address = sock.getsockname()
            return
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, _Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        self.slots.arrive(request)  # may drop the oldest connection still sending its request
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.leave(request)
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            self.finish_request(request, client_address)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self.slots.leave(request)  # before the socket is closed (`Slots`)
            self.shutdown_request(request)

    def shutdown_request(self, request: Any) -> None:
        _drain(request)  # what the client sent beyond what was read: closing on it would reset the reply
        super().shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """One line, never a traceback: a client gone is a debug line, anything else an error line."""
        exc = sys.exc_info()[1]
        client = _client(client_address)
        if isinstance(exc, ConnectionError | TimeoutError):
            log.debug("http_peer_gone", client=client, error=type(exc).__name__, during="connection")
        else:
            log.error("http_request_failed", client=client, error=f"{type(exc).__name__}: {exc}")

    def server_close(self) -> None:
        self.slots.drop_pending()  # their threads end now instead of at their deadline
        super().server_close()


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = 10.0  # each write of a reply to a client that stops reading
    server_version = "vrfb-ems"

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # the request is taken in by `read_head`, under its deadline, not through a file
        self.rfile = io.BytesIO()

    def handle(self) -> None:
        client, slots = _client(self.client_address), self.server.slots
        deadline = slots.deadline(self.request)
        if deadline is None:  # dropped for a newer connection before this thread ran
            head = Head(Verdict.GONE, error="dropped")
        else:
            head = read_head(self.connection, deadline, self.server.token)
        if head.verdict is Verdict.GONE:
            log.debug("http_peer_gone", client=client, error=head.error, during="request")
            return
        if head.verdict is Verdict.TIMEOUT:
            log.debug("http_request_incomplete", client=client, deadline_s=HEAD_DEADLINE_S)
            send_quietly(self.connection, _TIMEOUT_REPLY)
            return
        if not slots.serve(self.request):  # MAX_CLIENTS answered already: closed at once
            log.debug("http_busy", client=client, answering=slots.max_serving)
            return
        self.connection.settimeout(self.timeout)
        try:
            if head.verdict is Verdict.REFUSED:
                self._refuse_early(head)
            else:
                self.rfile = io.BytesIO(head.data)
                self.handle_one_request()  # parses the head read and calls do_GET, do_HEAD, ...
        except (ConnectionError, TimeoutError) as exc:  # the client went away, or stopped reading, mid-reply
            log.debug("http_peer_gone", client=client, error=type(exc).__name__, during="reply")

    def _refuse_early(self, head: Head) -> None:
        """The answer to a request refused before its head was read in full (no token, too large)."""
        self.command, self.path = head.method or "GET", head.target
        self.request_version, self.requestline = "HTTP/1.0", f"{head.method} {head.target}"
        self.headers = http.client.HTTPMessage()
        challenge = "Bearer" if head.status == HTTPStatus.UNAUTHORIZED else None
        self._send(head.status, head.text.encode(), _TEXT, head.method == "HEAD", www_authenticate=challenge)

    def do_GET(self) -> None:
        self._respond(head=False)

    def do_HEAD(self) -> None:
        self._respond(head=True)

    def _refuse_method(self) -> None:
        self._send(
            HTTPStatus.METHOD_NOT_ALLOWED, b"read-only: GET or HEAD\n", _TEXT, False, allow="GET, HEAD"
        )

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse_method

    def _respond(self, *, head: bool) -> None:
        try:
            url = urlsplit(self.path)
        except ValueError:  # an unclosed IPv6 bracket in an absolute URL
            self._send(HTTPStatus.BAD_REQUEST, b"bad request target\n", _TEXT, head)
            return
        path = url.path
        refusal = self._refusal(url.query)
        if refusal is not None:
            code, text = refusal
            challenge = "Bearer" if code == HTTPStatus.UNAUTHORIZED else None
            self._send(code, text.encode(), _TEXT, head, www_authenticate=challenge)
            return
        if path == "/metrics":
            body, content_type = self.server.metrics.exposition(self.headers.get("Accept", ""))
            self._send(HTTPStatus.OK, body, content_type, head, compress=True)
        elif path == "/healthz":
            code, report = self.server.health.report()
            body = (json.dumps(report) + "\n").encode()
            self._send(code, body, "application/json", head)
        elif (answer := self._route(path)) is not None:
            self._send(answer.status, answer.body, answer.content_type, head, compress=True)
        elif path == "/":
            self._send(HTTPStatus.OK, b"vrfb-ems: /metrics /healthz\n", _TEXT, head)
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", _TEXT, head)

    def _route(self, path: str) -> Answer | None:
        routes = self.server.routes
        if routes is None:
            return None
        try:
            return routes.handle(path)
        except Exception as exc:  # a bug in a page route is a 500, never a dead endpoint
            log.error("http_route_failed", path=path, error=f"{type(exc).__name__}: {exc}")
            body = b'{"error":"internal error"}\n'
            return _Answer(int(HTTPStatus.INTERNAL_SERVER_ERROR), body, "application/json")

    def _refusal(self, query: str) -> tuple[int, str] | None:
        """Why this request is refused (status, text), or None."""
        token = self.server.token
        if token is not None:  # `read_head` let this request through with its token; checked again here
            if bearer_matches(self.headers.get("Authorization", ""), token) or query_has_token(query, token):
                return None
            return HTTPStatus.UNAUTHORIZED, TOKEN_NEEDED
        host = _host_name(self.headers.get("Host", ""))
        if host not in self.server.hosts:
            return HTTPStatus.MISDIRECTED_REQUEST, "unknown Host: use the address the daemon is bound to\n"
        return None

    def _send(
        self,
        code: int,
        body: bytes,
        content_type: str,
        head: bool,
        encoding: str | None = None,
        *,
        compress: bool = False,
        allow: str | None = None,
        www_authenticate: str | None = None,
    ) -> None:
        if (
            compress
            and len(body) >= GZIP_MIN_BYTES
            and gzip_accepted(self.headers.get("Accept-Encoding", ""))
        ):
            body, encoding = gzip.compress(body, compresslevel=5), "gzip"
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if content_type.startswith("text/html"):
            self.send_header("Content-Security-Policy", "default-src 'self'; frame-ancestors 'none'")
        if encoding:
            self.send_header("Content-Encoding", encoding)
        if allow:
            self.send_header("Allow", allow)
        if www_authenticate:
            self.send_header("WWW-Authenticate", www_authenticate)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass  # a scrape every few seconds is not news; errors still reach log_error below

    def log_error(self, format: str, *args: Any) -> None:
        log.debug("metrics http error", client=self.client_address[0], message=format % args)


_TEXT = "text/plain; charset=utf-8"
_TIMEOUT_TEXT = f"the request line and headers were not complete within {HEAD_DEADLINE_S} s\n".encode()
_TIMEOUT_REPLY = (
    f"HTTP/1.0 408 Request Timeout\r\nContent-Type: {_TEXT}\r\nContent-Length: {len(_TIMEOUT_TEXT)}\r\n"
    "Connection: close\r\n\r\n"
).encode() + _TIMEOUT_TEXT


def _client(address: Any) -> str:
    return str(address[0]) if isinstance(address, tuple) and address else str(address)


def _drain(sock: socket.socket, limit: int = 64 * 1024) -> None:
    """Read and discard what has arrived already, without waiting."""
    try:
        sock.settimeout(0.0)
        while limit > 0 and (data := sock.recv(min(limit, 16 * 1024))):
            limit -= len(data)
    except OSError:  # nothing more now (BlockingIOError), or the client is gone
        pass


class _Answer:
    def __init__(self, status: int, body: bytes, content_type: str) -> None:
        self.status, self.body, self.content_type = status, body, content_type


def _host_name(header: str) -> str:
    """The host of a Host header, without its port: ``[::1]:9108`` -> ``::1``."""
    host = header.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class MetricsServer:
    """/metrics and /healthz over HTTP, served by daemon threads.

    Parameters
    ----------
    metrics, health
        What to serve.
    host : str
        Bind address (an IPv6 address such as ``::1`` works too).
    port : int
        TCP port; 0 here takes a free port (tests). The configuration's 0 = off is handled by
        `start_metrics_server`.
    routes : Routes, optional
        More paths: the live page (`controller.daemon.page.PageRoutes`).
    token : str, optional
        Needed by every request when given.
    sock : socket.socket, optional
        A socket already bound and listening to serve instead of binding `host` and `port` (systemd
        socket activation; tests hold the port this way, so that no other process can take it).
    """

    def __init__(
        self,
        metrics: Metrics,
        health: Health,
        host: str = "127.0.0.1",
        port: int = 9108,
        *,
        routes: Routes | None = None,
        token: str | None = None,
        sock: socket.socket | None = None,
    ) -> None:
        self._metrics, self._health = metrics, health
        self._sock = sock
        if sock is not None:
            bound = sock.getsockname()
            host, port = str(bound[0]), int(bound[1])
        self._host, self._port = host, port
        self._routes, self._token = routes, token
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> MetricsServer:
        """Bind and serve; raises OSError when the address is taken or not local."""
        if self._server is not None:
            return self
        try:
            hosts = {*LOCAL_HOSTS, self._host.strip("[]")}
            self._server = _Server(
                (self._host, self._port), self._metrics, self._health, self._routes, self._token, hosts,
                self._sock,
            )  # fmt: skip
        except OSError as exc:
            raise OSError(
                exc.errno, f"cannot serve /metrics on {self._host} port {self._port}: {exc.strerror or exc}"
            ) from exc
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.5}, name="metrics-http", daemon=True
        )
        self._thread.start()
        log.info("metrics endpoint listening", url=self.url)
        return self

    @property
    def address(self) -> tuple[str, int]:
        """The bound host and port."""
        if self._server is None:
            raise RuntimeError("the metrics server is not started")
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    @property
    def port(self) -> int:
        """The bound TCP port (the free port taken when 0 was asked)."""
        return self.address[1]

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def close(self) -> None:
        """Stop serving and release the port; waits for the serving thread."""
        server, thread = self._server, self._thread
        if server is None:
            return
        self._server = self._thread = None
        server.shutdown()
        server.server_close()
        if thread is not None:
            thread.join()

    def __enter__(self) -> MetricsServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_metrics_server(
    config: Observability,
    metrics: Metrics,
    health: Health,
    routes: Routes | None = None,
    sock: socket.socket | None = None,
) -> MetricsServer | None:
    """The endpoint of the configuration, started; None when ``metrics_port`` is 0 (off) and no socket
    was passed. `sock` (socket activation) is served instead of binding the configured address, under the
    same rule: beyond loopback only with ``allow_remote`` and a token (OSError otherwise)."""
    if config.metrics_port == 0 and sock is None:
        return None
    token = None if config.token is None else config.token.get_secret_value()
    if sock is not None:
        host = str(sock.getsockname()[0])
        if not is_loopback(host) and not (config.allow_remote and token):
            sock.close()
            raise OSError(
                errno.EACCES,
                f"the socket passed by the service manager is bound to {host}, beyond loopback: that needs "
                "observability.allow_remote and observability.token",
            )
    server = MetricsServer(
        metrics, health, config.metrics_host, config.metrics_port, routes=routes, token=token, sock=sock
    )
    return server.start()
