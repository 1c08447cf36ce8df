"""Clocks for the control loop: the system clock, an accelerated clock, and the plant's stepped clock.

The loop schedules its cycles on `monotonic()` and stamps them with `time()` (UTC seconds); tests, the
demo and hardware-in-the-loop runs give it another clock instead of patching time.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any, Protocol


class Clock(Protocol):
    def monotonic(self) -> float:
        """Seconds on a clock that never jumps, for scheduling."""
        ...

    def time(self) -> float:
        """UTC seconds since the epoch, for timestamps and the local time of day."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Return once `monotonic()` has reached `deadline`."""
        ...


class SystemClock:
    # The kernel lets a long timed wait end late by about 0.1 % of its length (timer slack): 3 ms on a 2 s
    # sleep. Sleeping to just short of the deadline, then the rest, keeps cycle starts within ~1 ms.
    FINAL_APPROACH_S = 0.02

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        if delay > 2.0 * self.FINAL_APPROACH_S:
            await asyncio.sleep(delay - self.FINAL_APPROACH_S)
            delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class AcceleratedClock:
    """Time runs `factor` times faster than the wall clock, from `origin_utc` on."""

    def __init__(self, factor: float, origin_utc: float) -> None:
        if factor <= 0:
            raise ValueError("the acceleration factor must be positive")
        self.factor = factor
        self.origin_utc = origin_utc
        self._wall0 = time.monotonic()

    def monotonic(self) -> float:
        return (time.monotonic() - self._wall0) * self.factor

    def time(self) -> float:
        return self.origin_utc + self.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = (deadline - self.monotonic()) / self.factor
        if delay > 0:
            await asyncio.sleep(delay)


class PlantSteppedClock:
    """Time is the software plant's: sleeping asks the plant to advance (`POST /tick`) until the deadline.

    This makes a hardware-in-the-loop run deterministic: the plant moves exactly one control period per
    cycle of the daemon, however long the cycle took on the wall clock. The requests go over one kept-alive
    HTTP connection, opened again when the plant closed it.
    """

    def __init__(self, host: str, port: int, period_s: float, timeout_s: float = 10.0) -> None:
        self.host, self.port, self.period_s, self.timeout_s = host, port, period_s, timeout_s
        self._now: float | None = None
        self._conn: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def start(self) -> None:
        state = await self._request("GET", "/state")
        self._now = float(state["t_utc"])

    def monotonic(self) -> float:
        if self._now is None:
            raise RuntimeError("PlantSteppedClock.start() was not awaited")
        return self._now

    def time(self) -> float:
        return self.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        now = self.monotonic()
        ticks = max(0, round((deadline - now) / self.period_s))
        if ticks:
            state = await self._request("POST", f"/tick?n={ticks}")
            self._now = float(state["t_utc"])

    async def close(self) -> None:
        if self._conn is not None:
            self._conn[1].close()
            self._conn = None

    async def _request(self, method: str, path: str) -> dict[str, Any]:
        for attempt in (1, 2):  # a kept-alive connection the plant has closed is opened again, once
            try:
                async with asyncio.timeout(self.timeout_s):
                    return await self._exchange(method, path)
            except (ConnectionError, asyncio.IncompleteReadError) as exc:
                await self.close()
                if attempt == 2:
                    raise ConnectionError(f"plant control {method} {path}: {exc}") from exc
            except TimeoutError:
                await self.close()
                raise
        raise AssertionError("unreachable")

    async def _exchange(self, method: str, path: str) -> dict[str, Any]:
        if self._conn is None:
            self._conn = await asyncio.open_connection(self.host, self.port)
        reader, writer = self._conn
        writer.write(f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Length: 0\r\n\r\n".encode())
        await writer.drain()
        status_line = await reader.readline()
        if not status_line:
            raise ConnectionError("the plant closed the connection")
        length, keep = 0, True
        while True:
            header = await reader.readline()
            if header in (b"\r\n", b"\n", b""):
                break
            name, _, value = header.decode("latin-1").partition(":")
            if name.strip().lower() == "content-length":
                length = int(value.strip())
            elif name.strip().lower() == "connection" and value.strip().lower() == "close":
                keep = False
        body = await reader.readexactly(length)
        if not keep:
            await self.close()
        parts = status_line.split(b" ", 2)
        status = parts[1] if len(parts) > 1 else b"?"
        if status != b"200":
            raise ConnectionError(f"plant control {method} {path} answered {status.decode(errors='replace')}")
        data: dict[str, Any] = json.loads(body)
        return data
