"""A real HTTP server on loopback that stands in for the IPMA open-data API: for HIL runs, the demo,
the benchmarks and the tests.

Each path is given its replies (a JSON body, a raw body, a status code, a delay before answering, a body
trickled out byte by byte, a body made at each request); a sequence of replies is taken in turn and the
last one repeats ("500, 500, then the forecast"). Point `forecast.base_url` at `server.base_url`::

    with IpmaServer() as server:
        server.daily(ipma_daily_document(weather, 1070500, 38.57, -7.91), location_id=1070500)

IPMA issues its daily forecast twice a day (`ISSUE_TIMES`, local) and each issue holds five days from its
own date on; the daemon refuses one issued too long before the night it decides (`forecast.max_age_h`).
`IpmaServer.daily_as_issued` answers every request with the issue IPMA would have published last at the
time a given clock tells (a HIL run's: the plant's), so a run of many days gets a fresh forecast each night.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import zoneinfo
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

PREFIX = "/open-data"
EVORA = 1070500  # IPMA's globalIdLocal of Évora
ISSUE_TIMES = (dt.time(10, 31, 2), dt.time(19, 31, 2))  # local: IPMA's 00 UTC and 12 UTC runs, published
HORIZON_DAYS = 5  # days in one issue, from the issue's own date on


def daily_path(location_id: int = EVORA) -> str:
    """The path of the daily city forecast of `location_id`, as the daemon requests it."""
    return f"{PREFIX}/forecast/meteorology/cities/daily/{location_id}.json"


def latest_issue(now_utc: float, tz: zoneinfo.ZoneInfo) -> dt.datetime:
    """The local wall time (naive) of the newest issue IPMA has published at `now_utc` (`ISSUE_TIMES`)."""
    now = dt.datetime.fromtimestamp(now_utc, dt.UTC).astimezone(tz).replace(tzinfo=None)
    for day in (now.date(), now.date() - dt.timedelta(days=1)):
        for at in reversed(ISSUE_TIMES):
            if dt.datetime.combine(day, at) <= now:
                return dt.datetime.combine(day, at)
    raise AssertionError("unreachable: yesterday's last issue is always past")


def ipma_daily_document(
    weather: dict[dt.date, int],
    location_id: int,
    lat: float,
    lon: float,
    issued: dt.datetime | None = None,
) -> dict[str, Any]:
    """An IPMA daily city forecast from `weather` (date -> idWeatherType).

    issued : the local wall time (naive) of the issue: the document holds the dates of `weather` from the
        issue's date on, `HORIZON_DAYS` at most, and ``dataUpdate`` says `issued`. None: every date of
        `weather`, issued at 00:31:02 of the first (fresh for the first night only).
    """
    if issued is not None:
        first_day, last_day = issued.date(), issued.date() + dt.timedelta(days=HORIZON_DAYS - 1)
        weather = {d: t for d, t in weather.items() if first_day <= d <= last_day}
    data = [
        {
            "precipitaProb": "0.0",
            "tMin": "5.0",
            "tMax": "14.0",
            "predWindDir": "N",
            "idWeatherType": int(t),
            "classWindSpeed": 1,
            "longitude": f"{lon:.4f}",
            "forecastDate": d.isoformat(),
            "latitude": f"{lat:.4f}",
        }
        for d, t in sorted(weather.items())
    ]
    first = min(weather) if weather else dt.date(2018, 1, 1)
    update = f"{first.isoformat()}T00:31:02" if issued is None else issued.isoformat(timespec="seconds")
    return {
        "owner": "IPMA",
        "country": "PT",
        "data": data,
        "globalIdLocal": location_id,
        "dataUpdate": update,
    }


@dataclass(frozen=True)
class Reply:
    status: int = 200
    body: bytes = b""
    content_type: str = "application/json;charset=UTF-8"
    delay_s: float = 0.0  # wait this long before answering (a timeout test)
    gate: threading.Event | None = None  # answer only once this is set (or the server closes)
    trickle_bytes_per_s: float = 0.0  # > 0: send the body at this rate (a server that never quite stalls)
    trickle_headers: bool = False  # ... the status line and the headers too
    make: Callable[[], Any] | None = None  # the JSON payload, made at each request (`Reply.computed`)

    @classmethod
    def json(
        cls, payload: Any, status: int = 200, delay_s: float = 0.0, gate: threading.Event | None = None
    ) -> Reply:
        return cls(status, json.dumps(payload).encode(), delay_s=delay_s, gate=gate)

    @classmethod
    def trickle(cls, payload: Any, bytes_per_s: float = 2.0, headers: bool = False) -> Reply:
        return cls(
            200, json.dumps(payload).encode(), trickle_bytes_per_s=bytes_per_s, trickle_headers=headers
        )

    @classmethod
    def computed(cls, make: Callable[[], Any]) -> Reply:
        """A JSON body made by `make()` at each request; HTTP 503 naming the error if `make` raises."""
        return cls(200, b"", make=make)

    def made(self) -> Reply:
        """This reply with its body made now (a `computed` one), or itself."""
        if self.make is None:
            return self
        try:
            return Reply.json(self.make())
        except Exception as exc:  # the stand-in's own trouble (its clock): an answer, never a hang
            return Reply.raw(f"stand-in: {type(exc).__name__}: {exc}", 503, "text/plain")

    @classmethod
    def raw(
        cls, body: bytes | str, status: int = 200, content_type: str = "text/html", delay_s: float = 0.0
    ) -> Reply:
        return cls(status, body.encode() if isinstance(body, str) else body, content_type, delay_s)


class IpmaServer:
    """A ThreadingHTTPServer on 127.0.0.1 and a free port, serving the replies set per path."""

    def __init__(self) -> None:
        self._replies: dict[str, list[Reply]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.requests: list[str] = []  # paths requested, in order
        self.requested = threading.Event()  # set at the first request
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def do_GET(self) -> None:
                reply = server._take(self.path.split("?", 1)[0]).made()
                if reply.delay_s and server._stop.wait(reply.delay_s):
                    return  # shutting down
                while reply.gate is not None and not reply.gate.wait(0.01):
                    if server._stop.is_set():
                        return
                if reply.trickle_bytes_per_s > 0:
                    self._trickle(reply)
                    return
                try:
                    self.send_response(reply.status)
                    self.send_header("Content-Type", reply.content_type)
                    self.send_header("Content-Length", str(len(reply.body)))
                    self.send_header("Connection", "close")
                    self.end_headers()
                    self.wfile.write(reply.body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (its timeout)
                self.close_connection = True

            def _trickle(self, reply: Reply) -> None:
                head = (
                    f"HTTP/1.1 {reply.status} OK\r\nContent-Type: {reply.content_type}\r\n"
                    f"Content-Length: {len(reply.body)}\r\nConnection: close\r\n\r\n"
                ).encode()
                slow = (head if reply.trickle_headers else b"") + reply.body
                try:
                    if not reply.trickle_headers:
                        self.wfile.write(head)
                    for i in range(len(slow)):
                        if server._stop.wait(1.0 / reply.trickle_bytes_per_s):
                            return  # shutting down
                        self.wfile.write(slow[i : i + 1])
                except OSError:
                    pass  # the client gave up (its deadline)
                self.close_connection = True

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._httpd.block_on_close = False
        self.port: int = self._httpd.server_address[1]
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, kwargs={"poll_interval": 0.02}, name="ipma-server", daemon=True
        )

    @property
    def base_url(self) -> str:
        """What `forecast.base_url` should be (the real one is https://api.ipma.pt/open-data)."""
        return f"http://127.0.0.1:{self.port}{PREFIX}"

    def start(self) -> IpmaServer:
        self._thread.start()
        return self

    def __enter__(self) -> IpmaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2)

    def reply(self, path: str, *replies: Reply) -> None:
        """Answer `path` with `replies` in turn; the last one repeats."""
        if not replies:
            raise ValueError("give at least one reply")
        with self._lock:
            self._replies[path] = list(replies)

    def reply_json(self, path: str, payload: Any, status: int = 200, delay_s: float = 0.0) -> None:
        self.reply(path, Reply.json(payload, status, delay_s))

    def reply_raw(
        self, path: str, body: bytes | str, status: int = 200, content_type: str = "text/html"
    ) -> None:
        self.reply(path, Reply.raw(body, status, content_type))

    def reply_status(self, path: str, status: int, body: bytes | str = b"") -> None:
        self.reply(path, Reply.raw(body, status))

    def daily(self, *replies: Reply | Any, location_id: int = EVORA) -> None:
        """The daily city forecast of `location_id`; plain objects are sent as JSON with status 200."""
        self.reply(daily_path(location_id), *(r if isinstance(r, Reply) else Reply.json(r) for r in replies))

    def daily_as_issued(
        self,
        weather: dict[dt.date, int],
        now_utc: Callable[[], float],
        tz: zoneinfo.ZoneInfo,
        *,
        location_id: int = EVORA,
        lat: float = 38.5701,
        lon: float = -7.9104,
    ) -> None:
        """Answer each request with the issue IPMA would have published last at `now_utc()` [s UTC]."""

        def issue() -> dict[str, Any]:
            return ipma_daily_document(weather, location_id, lat, lon, latest_issue(now_utc(), tz))

        self.daily(Reply.computed(issue), location_id=location_id)

    def hits(self, path: str | None = None) -> int:
        with self._lock:
            return len(self.requests) if path is None else self.requests.count(path)

    def _take(self, path: str) -> Reply:
        with self._lock:
            self.requests.append(path)
            self.requested.set()
            queue = self._replies.get(path)
            if not queue:
                return Reply.json({"error": f"no reply set for {path}"}, status=404)
            return queue.pop(0) if len(queue) > 1 else queue[0]
