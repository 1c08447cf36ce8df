"""systemd readiness, status and watchdog notifications (sd_notify), without extra dependencies.

A notification is one datagram to the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a path, or an abstract
socket written with a leading ``@``). When the variable is unset (not run by systemd, or a unit without
``Type=notify``) every call is a cheap no-op that returns False. A send never blocks and never raises: the
control loop must not stall or die because systemd is slow or gone.

The loop feeds the watchdog through `WatchdogPacer`: ``WATCHDOG=1`` only after a healthy cycle, and at
most every half watchdog interval (``$WATCHDOG_USEC``), so a loop that hangs or only fails is restarted.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    from controller.daemon.record import CycleRecord
    from controller.decision import Decision

__all__ = [
    "Notifier",
    "SystemdSink",
    "WatchdogPacer",
    "notifier",
    "ready",
    "reloading",
    "status",
    "status_line",
    "stopping",
    "watchdog",
    "watchdog_interval_s",
]

log = structlog.get_logger("vrfb_ems.systemd")


def _address(value: str) -> str | None:
    if value.startswith("@"):
        return "\0" + value[1:]  # Linux abstract namespace
    if value.startswith("/"):
        return value
    return None  # vsock and other exotic forms are not used by a local service manager


class Notifier:
    """Sends sd_notify messages to one socket; `env` defaults to the process environment."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        value = (os.environ if env is None else env).get("NOTIFY_SOCKET", "")
        self.address = _address(value) if value else None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False
        if value and self.address is None:
            log.warning("NOTIFY_SOCKET is not a unix socket path; notifications are off", notify_socket=value)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines as one datagram; True when it was handed to the socket."""
        if self.address is None:
            return False
        data = "\n".join(assignments).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                    self._sock.setblocking(False)
                self._sock.sendto(data, self.address)
            except OSError as exc:
                if not self._warned:  # once: the manager may be gone while we shut down
                    self._warned = True
                    log.warning("sd_notify failed", error=str(exc), message=data.decode(errors="replace"))
                return False
            if self._warned:
                self._warned = False
                log.info("sd_notify works again")
            return True

    def ready(self, status_text: str | None = None) -> bool:
        """READY=1: start-up is complete (devices reached, first cycle done)."""
        return self.notify("READY=1", *(() if status_text is None else (_status(status_text),)))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """A one-line STATUS= shown by ``systemctl status``."""
        return self.notify(_status(text))

    def stopping(self, status_text: str | None = None) -> bool:
        return self.notify("STOPPING=1", *(() if status_text is None else (_status(status_text),)))

    def reloading(self) -> bool:
        """RELOADING=1 before applying an edited configuration (send `ready` when done)."""
        return self.notify(
            "RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}"
        )

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _status(text: str) -> str:
    return "STATUS=" + " ".join(text.split())  # one line: a newline would start another assignment


LISTEN_FDS_START = 3  # sd_listen_fds(3): the first passed descriptor


def listen_fds(env: Mapping[str, str] | None = None, pid: int | None = None) -> list[int]:
    """The descriptors systemd passed by socket activation (``sd_listen_fds(3)``), or [].

    From ``$LISTEN_FDS`` (how many, from fd 3 on) when ``$LISTEN_PID`` is this process; [] when the
    variables are absent, were inherited by another process, or do not parse.
    """
    e = os.environ if env is None else env
    try:
        if int(e.get("LISTEN_PID", "")) != (os.getpid() if pid is None else pid):
            return []
        n = int(e.get("LISTEN_FDS", ""))
    except ValueError:
        return []
    return list(range(LISTEN_FDS_START, LISTEN_FDS_START + n)) if 0 < n <= 64 else []


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog interval systemd expects pings within [s], or None when the watchdog is off.

    From ``$WATCHDOG_USEC``; None as well when ``$WATCHDOG_PID`` names another process (the variables
    were inherited, the watchdog is not ours) or the values do not parse.
    """
    e = os.environ if env is None else env
    usec = e.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    watchdog_pid = e.get("WATCHDOG_PID", "")
    if watchdog_pid:
        try:
            if int(watchdog_pid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class WatchdogPacer:
    """Feeds the watchdog after healthy cycles, at most once per half interval.

    Parameters
    ----------
    notifier : Notifier
        Where WATCHDOG=1 goes.
    interval_s : float or None
        The watchdog interval (`watchdog_interval_s`); None disables the pacer.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None) -> None:
        self._notifier = notifier
        self.interval_s = interval_s
        self._last: float | None = None

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self._notifier.enabled

    def cycle_done(self, t_monotonic: float, healthy: bool) -> bool:
        """Call at the end of every cycle; True when WATCHDOG=1 was sent."""
        if not healthy or self.interval_s is None:
            return False
        if self._last is not None and t_monotonic - self._last < self.interval_s / 2.0:
            return False
        if self._notifier.watchdog():
            self._last = t_monotonic
            return True
        return False


def _healthy_unless_overran(record: CycleRecord) -> bool:
    return not record.overrun


class SystemdSink:
    """The control loop's `Sink` (``cycle(record, decision)``): READY=1, watchdog and STATUS=.

    - READY=1 (with a STATUS= line) after the first completed cycle, when `ready_on_first_cycle` (off by
      default: the daemon sends READY=1 itself once it is set up).
    - WATCHDOG=1 through the pacer after healthy cycles. By default a cycle is healthy unless it started
      more than a period late (``record.overrun``); device faults do not count, since the loop handles
      them with its fallback and a restart would not bring a meter back. A hung loop stops calling its
      sinks, and systemd restarts it after ``WatchdogSec``.
    - STATUS= when the mode or the faults change, and at least every `status_interval_s`.
    """

    def __init__(
        self,
        notifier: Notifier,
        pacer: WatchdogPacer,
        *,
        clock: Callable[[], float] = time.monotonic,
        status_interval_s: float = 10.0,
        healthy: Callable[[CycleRecord], bool] | None = None,
        ready_on_first_cycle: bool = False,
    ) -> None:
        self._notifier, self._pacer, self._clock = notifier, pacer, clock
        self._status_interval_s = status_interval_s
        self._healthy = _healthy_unless_overran if healthy is None else healthy
        self._ready_pending = ready_on_first_cycle
        self._last_status_at: float | None = None
        self._last_key: tuple[Any, ...] | None = None

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **kwargs: Any) -> SystemdSink:
        """The sink of this process: ``$NOTIFY_SOCKET`` and ``$WATCHDOG_USEC`` (no-op when unset)."""
        notifier = Notifier(env)
        return cls(notifier, WatchdogPacer(notifier, watchdog_interval_s(env)), **kwargs)

    @property
    def notifier(self) -> Notifier:
        return self._notifier

    def cycle(self, record: CycleRecord, decision: Decision) -> None:
        now = self._clock()
        self._pacer.cycle_done(now, self._healthy(record))
        if not self._notifier.enabled:
            return
        line = None
        key = (record.mode, tuple(record.faults))
        if self._ready_pending:
            self._ready_pending = False
            line = status_line(record)
            self._notifier.ready(line)
        elif (
            self._last_status_at is None
            or now - self._last_status_at >= self._status_interval_s
            or key != self._last_key
        ):
            line = status_line(record)
            self._notifier.status(line)
        if line is not None:
            self._last_status_at, self._last_key = now, key

    def stopping(self, status_text: str | None = "stopping") -> bool:
        """STOPPING=1 at shutdown (before the final 0 W command and the telemetry flush)."""
        return self._notifier.stopping(status_text)


def status_line(record: Any) -> str:
    """``mode scm, SOC 45.2 %, PV 1234 W, load 800 W, battery +434 W`` (+ faults) from a cycle record."""

    def watts(name: str, signed: bool = False) -> str:
        value = getattr(record, name, None)
        if value is None or value != value:  # None or NaN
            return "n/a"
        return f"{value:+.0f} W" if signed else f"{value:.0f} W"

    soc = getattr(record, "soc", None)
    soc_text = "n/a" if soc is None or soc != soc else f"{100 * soc:.1f} %"
    mode = getattr(record, "mode", None)
    text = (
        f"mode {getattr(mode, 'label', mode) or 'n/a'}, SOC {soc_text}, "
        f"PV {watts('pv_w')}, load {watts('load_w')}, battery {watts('battery_cmd_w', signed=True)}"
    )
    faults = getattr(record, "faults", ())
    if faults:
        text += f"; faults: {faults if isinstance(faults, str) else ', '.join(faults)}"
    return text


_default: Notifier | None = None
_default_lock = threading.Lock()


def notifier() -> Notifier:
    """The process-wide notifier, created from the environment on first use."""
    global _default
    with _default_lock:
        if _default is None:
            _default = Notifier()
        return _default


def ready(status_text: str | None = None) -> bool:
    return notifier().ready(status_text)


def watchdog() -> bool:
    return notifier().watchdog()


def status(text: str) -> bool:
    return notifier().status(text)


def stopping(status_text: str | None = None) -> bool:
    return notifier().stopping(status_text)


def reloading() -> bool:
    return notifier().reloading()
