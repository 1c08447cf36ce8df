"""The plant's control interface: a small HTTP JSON server on loopback, and its client.

    GET  /state                  plant time, SOC, powers, setpoint, faults, served devices
    GET  /faults                 the active faults
    POST /fault  {"device": "inverter", "kind": "exception", "code": 4}
                 {"device": "pv-meter", "kind": "garbage", "pattern": "sentinel"}
                 {"device": "all", "kind": "clear"}
    POST /tick?n=1               stepped clock only: advance n control periods, answer the new state

Every answer is a JSON object; errors are {"error": "..."} with status 400 (bad request), 404 (unknown
path), 405 (wrong method) or 409 (a tick on a clock that is not stepped).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger(__name__)

BODY_MAX = 64 * 1024
TICKS_MAX = 1_000_000
IDLE_TIMEOUT_S = 60.0  # a kept-alive connection idle this long is closed


class ControlError(Exception):
    """A request the plant refuses; `status` is the HTTP status to answer."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


class Controllable(Protocol):
    """What the control interface drives (the Plant)."""

    def state_json(self) -> dict[str, Any]: ...

    def faults_json(self) -> dict[str, Any]: ...

    def inject_json(self, request: dict[str, Any]) -> dict[str, Any]: ...

    def tick_json(self, n: int) -> dict[str, Any]: ...


_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed", 409: "Conflict",
            413: "Payload Too Large", 500: "Internal Server Error"}  # fmt: skip


class ControlServer:
    """HTTP/1.1 with keep-alive, JSON in and out."""

    def __init__(self, target: Controllable, host: str, port: int) -> None:
        self.target = target
        self.host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._connections: dict[asyncio.Task[None], asyncio.StreamWriter] = {}

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port, reuse_address=True)
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            # kept-alive connections end with their handlers (a handler cancelled at loop shutdown is noise)
            for writer in self._connections.values():
                writer.close()
            if self._connections:
                await asyncio.wait(list(self._connections), timeout=2.0)
            with contextlib.suppress(TimeoutError):  # a connection that does not end cannot hold the stop
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Serve requests on one connection until the client closes it, asks to, or errs (keep-alive:
        a HIL daemon ticks the plant thousands of times a second over one connection)."""
        task = asyncio.current_task()
        if task is not None:
            self._connections[task] = writer
        try:
            await self._serve_connection(reader, writer)
        finally:
            if task is not None:
                self._connections.pop(task, None)

    async def _serve_connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        keep_alive = True
        while keep_alive:
            try:
                request = await self._read(reader)
                if request is None:  # the client closed the connection, or stayed idle too long
                    break
                keep_alive = request[4]
                status, body = 200, self._route(*request[:4])
            except ControlError as exc:
                status, body, keep_alive = exc.status, {"error": str(exc)}, False
            except (
                asyncio.IncompleteReadError,
                ConnectionError,
                asyncio.LimitOverrunError,
                ValueError,
            ) as exc:
                status, body, keep_alive = 400, {"error": f"malformed request: {exc}"}, False
            except Exception as exc:  # the plant keeps running whatever a request does
                log.exception("plant control: request failed")
                status, body, keep_alive = 500, {"error": f"{type(exc).__name__}: {exc}"}, False
            data = json.dumps(body, allow_nan=False).encode()
            connection = "keep-alive" if keep_alive else "close"
            head = (
                f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(data)}\r\nConnection: {connection}\r\n\r\n"
            )
            try:
                writer.write(head.encode() + data)
                await writer.drain()
            except ConnectionError:
                break
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()

    async def _read(
        self, reader: asyncio.StreamReader
    ) -> tuple[str, str, dict[str, list[str]], bytes, bool] | None:
        """One request: (method, path, query, body, keep the connection), or None at the end of it."""
        try:
            line = await asyncio.wait_for(reader.readline(), IDLE_TIMEOUT_S)
        except TimeoutError:
            return None
        if not line:
            return None
        parts = line.decode("latin-1").split()
        if len(parts) != 3 or not parts[2].startswith("HTTP/"):
            raise ControlError("expected an HTTP request line")
        method, target = parts[0].upper(), parts[1]
        keep_alive = parts[2] == "HTTP/1.1"
        length = 0
        while True:
            header = await asyncio.wait_for(reader.readline(), 10.0)
            if header in (b"\r\n", b"\n", b""):
                break
            name, _, value = header.decode("latin-1").partition(":")
            key = name.strip().lower()
            if key == "content-length":
                length = int(value.strip())
            elif key == "connection":
                keep_alive = value.strip().lower() == "keep-alive" or (
                    keep_alive and value.strip().lower() != "close"
                )
        if length > BODY_MAX:
            raise ControlError("request body too large", 413)
        raw = await asyncio.wait_for(reader.readexactly(length), 10.0) if length else b""
        url = urlsplit(target)
        return method, url.path.rstrip("/") or "/", parse_qs(url.query), raw, keep_alive

    def _route(self, method: str, path: str, query: dict[str, list[str]], raw: bytes) -> dict[str, Any]:
        routes: dict[str, dict[str, Callable[[], dict[str, Any]]]] = {
            "/state": {"GET": self.target.state_json},
            "/faults": {"GET": self.target.faults_json},
            "/fault": {"POST": lambda: self.target.inject_json(_json_object(raw))},
            "/tick": {"POST": lambda: self.target.tick_json(_ticks(query))},
        }
        handlers = routes.get(path)
        if handlers is None:
            raise ControlError(f"no such path {path!r}; try GET /state", 404)
        handler = handlers.get(method)
        if handler is None:
            raise ControlError(f"{path} takes {', '.join(handlers)}, not {method}", 405)
        return handler()


def _json_object(raw: bytes) -> dict[str, Any]:
    try:
        data = json.loads(raw or b"{}")
    except json.JSONDecodeError as exc:
        raise ControlError(f"the body is not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ControlError("the body must be a JSON object")
    return data


def _ticks(query: dict[str, list[str]]) -> int:
    values = query.get("n", ["1"])
    try:
        n = int(values[-1])
    except ValueError:
        raise ControlError(f"n must be an integer, got {values[-1]!r}") from None
    if not 1 <= n <= TICKS_MAX:
        raise ControlError(f"n must be 1..{TICKS_MAX}, got {n}")
    return n


class ControlClient:
    """A blocking client of the control interface (the plant-fault CLI, HIL scripts)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 5029, timeout_s: float = 5.0) -> None:
        self.base = f"http://{host}:{port}"
        self.timeout_s = timeout_s

    def state(self) -> dict[str, Any]:
        return self._request("GET", "/state")

    def faults(self) -> dict[str, Any]:
        return self._request("GET", "/faults")

    def inject(
        self, device: str, kind: str, code: int | None = None, pattern: str | None = None
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"device": device, "kind": kind}
        if code is not None:
            body["code"] = code
        if pattern is not None:
            body["pattern"] = pattern
        return self._request("POST", "/fault", body)

    def tick(self, n: int = 1) -> dict[str, Any]:
        return self._request("POST", f"/tick?n={n}")

    def _request(self, method: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        data = json.dumps(body).encode() if body is not None else b""
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                out: dict[str, Any] = json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            try:
                message = json.loads(exc.read()).get("error", exc.reason)
            except (json.JSONDecodeError, AttributeError):
                message = exc.reason
            raise ControlError(str(message), exc.code) from exc
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ConnectionError(f"no plant control interface at {self.base}: {reason}") from exc
        return out
