"""The /metrics and /healthz HTTP endpoint: a threading HTTP server that only reads (I/O, threads)."""

from __future__ import annotations

import gzip
import json
import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any

import structlog
from prometheus_client.exposition import gzip_accepted

from controller.daemon.metrics.health import Health
from controller.daemon.metrics.registry import Metrics

if TYPE_CHECKING:
    from config.schema import Observability

log = structlog.get_logger("vrfb_ems.metrics")


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], metrics: Metrics, health: Health) -> None:
        self.metrics = metrics
        self.health = health
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, _Handler)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = 10.0  # a client that stalls cannot hold a thread
    server_version = "vrfb-ems"

    def do_GET(self) -> None:
        self._respond(head=False)

    def do_HEAD(self) -> None:
        self._respond(head=True)

    def _respond(self, *, head: bool) -> None:
        path = self.path.split("?", 1)[0]
        if path == "/metrics":
            body, content_type = self.server.metrics.exposition(self.headers.get("Accept", ""))
            encoding = None
            if gzip_accepted(self.headers.get("Accept-Encoding", "")):
                body, encoding = gzip.compress(body), "gzip"
            self._send(HTTPStatus.OK, body, content_type, head, encoding)
        elif path == "/healthz":
            code, report = self.server.health.report()
            body = (json.dumps(report) + "\n").encode()
            self._send(code, body, "application/json", head)
        elif path == "/":
            body = b"vrfb-ems: /metrics /healthz\n"
            self._send(HTTPStatus.OK, body, "text/plain; charset=utf-8", head)
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head)

    def _send(
        self, code: int, body: bytes, content_type: str, head: bool, encoding: str | None = None
    ) -> None:
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        if encoding:
            self.send_header("Content-Encoding", encoding)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass  # a scrape every few seconds is not news; errors still reach log_error below

    def log_error(self, format: str, *args: Any) -> None:
        log.debug("metrics http error", client=self.client_address[0], message=format % args)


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
    """

    def __init__(self, metrics: Metrics, health: Health, host: str = "127.0.0.1", port: int = 9108) -> None:
        self._metrics, self._health = metrics, health
        self._host, self._port = host, port
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> MetricsServer:
        """Bind and serve; raises OSError when the address is taken or not local."""
        if self._server is not None:
            return self
        try:
            self._server = _Server((self._host, self._port), self._metrics, self._health)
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


def start_metrics_server(config: Observability, metrics: Metrics, health: Health) -> MetricsServer | None:
    """The endpoint of the configuration, started; None when ``metrics_port`` is 0 (off)."""
    if config.metrics_port == 0:
        return None
    return MetricsServer(metrics, health, config.metrics_host, config.metrics_port).start()
