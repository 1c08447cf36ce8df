"""The live page's routes on the daemon's HTTP endpoint: the page itself and its JSON (read-only).

| path | what |
|---|---|
| ``/`` | the page: plain HTML, CSS and JavaScript from ``static/``, no build step, no third-party code |
| ``/page.css``, ``/page.js`` | its style and script |
| ``/api/now`` | the latest cycle, the devices, the decision and the plan in force (`LiveView.now`) |
| ``/api/today`` | today's curves, downsampled (`DayCurves.today`) |
| ``/api/config`` | the configuration in force, secrets masked |
| ``/api/status`` | ``/api/now`` with the health of ``/healthz``; 200 healthy, 503 not (`vrfb-ems status`) |
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from http import HTTPStatus
from importlib import resources
from typing import Any

from controller.daemon.metrics.health import Health
from controller.daemon.page.curves import CurvesBusy, DayCurves
from controller.daemon.page.view import LiveView

_STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/page.css": ("page.css", "text/css; charset=utf-8"),
    "/page.js": ("page.js", "text/javascript; charset=utf-8"),
}
JSON = "application/json"


@dataclass(frozen=True)
class Response:
    status: int
    body: bytes
    content_type: str


@cache
def static_file(name: str) -> bytes:
    """A file of the page (read once: the package does not change while it runs)."""
    return (resources.files("controller.daemon.page") / "static" / name).read_bytes()


def _json(status: int, doc: Any) -> Response:
    return Response(
        int(status), (json.dumps(doc, allow_nan=False, separators=(",", ":")) + "\n").encode(), JSON
    )


class PageRoutes:
    """Answers the page's paths; `handle` returns None for a path that is not the page's."""

    def __init__(self, view: LiveView, curves: DayCurves | None, health: Health) -> None:
        self.view, self.curves, self.health = view, curves, health

    def handle(self, path: str) -> Response | None:
        if path in _STATIC:
            name, content_type = _STATIC[path]
            return Response(HTTPStatus.OK, static_file(name), content_type)
        if path == "/api/now":
            return _json(HTTPStatus.OK, self.view.now())
        if path == "/api/status":
            code, health = self.health.report()
            return _json(code, {**self.view.now(), "health": health})
        if path == "/api/config":
            return _json(HTTPStatus.OK, self.view.config())
        if path == "/api/today":
            return self._today()
        return None

    def _today(self) -> Response:
        t_utc = self.view.latest_t_utc()
        if self.curves is None or t_utc is None:
            return _json(HTTPStatus.OK, {"day": None, "t": [], "error": "no cycle yet"})
        try:
            return _json(HTTPStatus.OK, self.curves.today(t_utc))
        except CurvesBusy as exc:
            return _json(HTTPStatus.SERVICE_UNAVAILABLE, {"error": str(exc)})
