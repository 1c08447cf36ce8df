"""Health of the control loop, for /healthz: recent cycles, devices not faulty for too long (in-memory)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from http import HTTPStatus
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    pass

log = structlog.get_logger("vrfb_ems.metrics")


def max_age_for_period(period_s: float) -> float:
    """A sensible /healthz limit for a control period: five missed cycles, at least 10 s."""
    return max(5.0 * period_s, 10.0)


class Health:
    """Health of the control loop, for /healthz.

    Healthy while the last completed cycle is recent (within `max_age_s`) and the devices have not been
    faulty for longer than `max_age_s` without a break: one failed read does not flip the health, a meter
    that stays away does. The loop (through `MetricsSink`) calls `cycle_done` at the end of every cycle.

    Parameters
    ----------
    max_age_s : float
        Longest accepted age of the last cycle, and longest accepted run of faulty cycles [s].
    clock : callable
        Monotonic seconds (injectable for tests).
    """

    def __init__(self, max_age_s: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, got {max_age_s}")
        self.max_age_s = max_age_s
        self._clock = clock
        self._last: float | None = None
        self._cycles = 0
        self._faults: tuple[str, ...] = ()
        self._faulty_since: float | None = None
        self._probes: dict[str, Callable[[], str | None]] = {}

    def watch(self, part: str, probe: Callable[[], str | None]) -> None:
        """A part the control does not depend on but the operator must hear of (telemetry): `probe`
        returns why it fails now, or None. A failing part makes the health ``degraded``."""
        self._probes[part] = probe

    def degraded_parts(self) -> dict[str, str]:
        out = {}
        for part, probe in self._probes.items():
            try:
                why = probe()
            except Exception as exc:  # a probe must never break /healthz
                why = f"{type(exc).__name__}: {exc}"
            if why:
                out[part] = why
        return out

    @classmethod
    def for_period(cls, period_s: float, clock: Callable[[], float] = time.monotonic) -> Health:
        """The health of a loop with this control period (`max_age_for_period`)."""
        return cls(max_age_for_period(period_s), clock)

    def cycle_done(self, t_monotonic: float | None = None, faults: Iterable[str] = ()) -> None:
        """One cycle completed, with these fault names (none: a clean cycle)."""
        now = self._clock() if t_monotonic is None else t_monotonic
        self._last = now
        self._cycles += 1
        self._faults = tuple(faults)
        if not self._faults:
            self._faulty_since = None
        elif self._faulty_since is None:
            self._faulty_since = now

    def last_cycle_age_s(self, now: float | None = None) -> float | None:
        last = self._last
        if last is None:
            return None
        return max((self._clock() if now is None else now) - last, 0.0)

    def healthy(self, now: float | None = None) -> bool:
        return self.report(now)[0] == HTTPStatus.OK

    def report(self, now: float | None = None) -> tuple[int, dict[str, Any]]:
        """HTTP status and JSON body of /healthz.

        ``status``: ``ok`` (200); ``starting`` (no cycle yet), ``stale`` (the loop stopped completing
        cycles) or ``degraded`` (faulty devices for longer than `max_age_s`, or a watched part failing:
        ``degraded`` names them, e.g. ``{"telemetry": "..."}``), all 503.
        """
        t = self._clock() if now is None else now
        age = self.last_cycle_age_s(t)
        faulty_s = None if self._faulty_since is None else max(t - self._faulty_since, 0.0)
        parts = self.degraded_parts()
        if age is None:
            status, code = "starting", HTTPStatus.SERVICE_UNAVAILABLE
        elif age > self.max_age_s:
            status, code = "stale", HTTPStatus.SERVICE_UNAVAILABLE
        elif (faulty_s is not None and faulty_s > self.max_age_s) or parts:
            status, code = "degraded", HTTPStatus.SERVICE_UNAVAILABLE
        else:
            status, code = "ok", HTTPStatus.OK
        body = {
            "status": status,
            "last_cycle_age_s": None if age is None else round(age, 3),
            "max_age_s": self.max_age_s,
            "cycles": self._cycles,
            "faults": list(self._faults),
            "faulty_for_s": None if faulty_s is None else round(faulty_s, 3),
            "degraded": parts,
        }
        return int(code), body
