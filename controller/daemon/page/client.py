"""`vrfb-ems status`: ask a running daemon's endpoint for the state in force, under one deadline (I/O).

The daemon answers ``/api/status`` with 200 when healthy and 503 otherwise, with the same JSON either
way (`controller.daemon.page.routes`); anything else (no answer, not JSON, refused) is "unreachable".
"""

from __future__ import annotations

import datetime as dt
import http.client
import json
import math
import time
from dataclasses import dataclass
from typing import Any, Final
from urllib.parse import urlsplit

MAX_BYTES: Final = 1 << 20  # a status is a few kB


class Unreachable(Exception):
    """No usable answer from the daemon's endpoint (one line)."""


@dataclass(frozen=True)
class Status:
    http_status: int
    doc: dict[str, Any]

    @property
    def healthy(self) -> bool:
        return self.http_status == 200 and (self.doc.get("health") or {}).get("status") == "ok"


def fetch(url: str, path: str, *, token: str | None = None, timeout_s: float = 5.0) -> Status:
    """GET `path` of the endpoint at `url` (``http://host:port``); the whole exchange within `timeout_s`."""
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise Unreachable(f"expected an http://host:port URL, got {url!r}")
    deadline = time.monotonic() + timeout_s

    def left() -> float:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise Unreachable(f"{url} did not answer within {timeout_s:g} s")
        return remaining

    headers = {"Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    conn = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=left())
    try:
        conn.request("GET", path, headers=headers)
        if conn.sock is not None:
            conn.sock.settimeout(left())
        reply = conn.getresponse()
        body = b""
        while len(body) <= MAX_BYTES:
            if conn.sock is not None:
                conn.sock.settimeout(left())
            chunk = reply.read1(65536)
            if not chunk:
                break
            body += chunk
        left()
    except (OSError, http.client.HTTPException) as exc:
        reason = "no answer in time" if isinstance(exc, TimeoutError) else f"{type(exc).__name__}: {exc}"
        raise Unreachable(f"{url}: {reason}") from exc
    finally:
        conn.close()
    if reply.status not in (200, 503):
        text = body.decode("utf-8", "replace").strip().splitlines()
        raise Unreachable(f"{url}{path} answered {reply.status}" + (f": {text[0][:120]}" if text else ""))
    try:
        doc = json.loads(body)
    except ValueError as exc:
        raise Unreachable(f"{url}{path} did not answer JSON: is this the vrfb-ems endpoint?") from exc
    if not isinstance(doc, dict):
        raise Unreachable(f"{url}{path} did not answer a JSON object")
    return Status(reply.status, doc)


def _w(x: Any, signed: bool = False) -> str:
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "n/a"
    return f"{x:+.0f} W" if signed else f"{x:.0f} W"


def _local(t_utc: float | None, tz: str) -> str:
    if t_utc is None:
        return "-"
    from controller.timeutil import zone

    return dt.datetime.fromtimestamp(t_utc, dt.UTC).astimezone(zone(tz)).strftime("%Y-%m-%d %H:%M:%S")


def _duration(s: float) -> str:
    d, rest = divmod(int(s), 86400)
    h, rest = divmod(rest, 3600)
    return (f"{d} d " if d else "") + (f"{h} h " if d or h else "") + f"{rest // 60} min"


def format_status(url: str, s: Status) -> str:
    """The state in force in a few lines: health, the latest cycle, the night charge, the devices."""
    doc = s.doc
    tz = str(doc.get("timezone") or "UTC")
    health = doc.get("health") or {}
    age = health.get("last_cycle_age_s")
    config = doc.get("config_path") or "embedded defaults"
    who = f" (PID {doc['pid']}, config {config})" if "pid" in doc else ""
    lines = [
        f"vrfb-ems {doc.get('version', '?')} at {url}{who}: {health.get('status', 'unknown')}"
        + ("" if age is None else f" (last cycle {age:g} s ago)")
        + f", up {_duration(float(doc.get('uptime_s') or 0.0))}, {doc.get('cycles', 0)} cycles, "
        f"{doc.get('overruns', 0)} overruns",
        f"site {doc.get('site')}, strategy {doc.get('strategy')}, period {doc.get('period_s')} s",
    ]
    c = doc.get("cycle")
    if c:
        soc = c.get("soc")
        lines.append(
            f"now ({_local(c.get('t_utc'), tz)} {tz}): mode {c.get('mode')} (reason {c.get('reason')}), "
            f"SOC {'n/a' if soc is None else f'{100 * soc:.1f} %'}, PV {_w(c.get('pv_w'))}, "
            f"load {_w(c.get('load_w'))}, grid {_w(c.get('grid_w'), True)}, "
            f"battery {_w(c.get('battery_w'), True)} (command {_w(c.get('battery_cmd_w'), True)}), "
            f"cycle {c.get('cycle_ms')} ms"
        )
    else:
        lines.append("now: no cycle yet")
    f = doc.get("forecast")
    if f:
        window = f"{_local(f['window_utc'][0], tz)[11:16]}-{_local(f['window_utc'][1], tz)[11:16]}"
        if f.get("decided"):
            verdict = "charge" if f.get("charge") else "no charge"
            fallback = ", FALLBACK" if f.get("fallback_used") else ""
            lines.append(
                f"night charge in force: night of {f['night']} ({window}): {verdict}, basis {f.get('basis')}"
                f"{fallback}; {f.get('reason')}"
            )
        else:
            lines.append(f"night charge in force: night of {f['night']} ({window}): not decided yet")
    p = doc.get("plan")
    if p:
        lines.extend(_plan_lines(p, tz))
    devices = doc.get("devices") or {}
    shown = []
    for name, d in devices.items():
        state = "up" if d.get("up") else "DOWN"
        faults = d.get("faults") or []
        shown.append(
            f"{name} {state}"
            + (f" ({', '.join(faults)} since {_local(d.get('since_utc'), tz)})" if faults else "")
        )
    lines.append("devices: " + (", ".join(shown) or "none"))
    if health.get("faults"):
        lines.append("faults of the last cycle: " + ", ".join(health["faults"]))
    for part, why in (health.get("degraded") or {}).items():
        lines.append(f"degraded: {part}: {why}")
    return "\n".join(lines)


PLAN_STEPS: Final = 8  # the coming steps of the plan listed


def _plan_lines(p: dict[str, Any], tz: str) -> list[str]:
    """scm-rr-plan: the plan in force and its next steps, or why none (the paper's rule meanwhile)."""
    made = p.get("made_utc")
    if not p.get("in_force"):
        tried = "" if made is None else f", last attempt {_local(made, tz)}"
        return [f"plan: no plan: {p.get('reason')} (paper rule){tried}"]
    fallback = f" (fallback: {p['forecast_fallback']})" if p.get("forecast_fallback") else ""
    target = p.get("soc_target_now")
    lines = [
        f"plan in force: made {_local(made, tz)}, {p.get('status')}, solve {p.get('solve_ms')} ms, "
        f"until {_local(p.get('horizon_end_utc'), tz)}, PV forecast {p.get('forecast')}{fallback}, "
        f"grid charge {p.get('grid_charge_kwh')} kWh planned"
        + ("" if target is None else f", SOC target now {100 * target:.1f} %")
    ]
    steps = p.get("steps") or {}
    rows = zip(steps.get("t_utc", []), steps.get("soc", []), steps.get("floor_soc", []),
               steps.get("grid_charge_w", []), steps.get("import_price", []), strict=False)  # fmt: skip
    for t, soc, floor, grid, price in list(rows)[:PLAN_STEPS]:
        lines.append(
            f"  {_local(t, tz)[11:16]} SOC {100 * soc:.1f} % (floor {100 * floor:.1f} %), "
            f"grid charge {_w(grid)}, import {price:.4f} EUR/kWh"
        )
    for warning in p.get("warnings") or []:
        lines.append(f"  plan warning: {warning}")
    return lines
