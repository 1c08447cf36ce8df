"""`LiveConfig`: the configuration in force, and every part of the daemon that must hear of an edit.

The file watcher (`controller.daemon.config_watch`) says *whether* an edit is valid; this says *who*
takes it. Each part that holds configuration subscribes once, where it is built: the control loop, the
forecast service, the 01:30 job's scheduler, the telemetry writer, the metrics. `publish` runs at a cycle
boundary, on the event loop, so every subscriber sees the edit before the next cycle starts.

    live = LiveConfig(config)
    live.subscribe("loop", lambda old, new: loop.apply_config(new))
    live.subscribe("scheduler", reschedule_on_edit(scheduler, service))  # whenever it is created
    live.publish(new_config)

A subscriber that raises is logged (``config.subscriber_failed``, with its name) and the others still
run: a broken metrics gauge must not keep the loop on old setpoints.
"""

from __future__ import annotations

from collections.abc import Callable

import structlog

from config import Config

log = structlog.get_logger("vrfb_ems.config")

Subscriber = Callable[[Config, Config], None]
"""Called with (old, new) after an edit was validated."""


class LiveConfig:
    """The configuration in force and its subscribers, called in the order they subscribed."""

    def __init__(self, config: Config) -> None:
        self.current = config
        self._subscribers: list[tuple[str, Subscriber]] = []

    def subscribe(self, name: str, callback: Subscriber) -> None:
        """Add `callback`; `name` says who it is in the log when it fails."""
        self._subscribers.append((name, callback))

    @property
    def subscribers(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self._subscribers)

    def publish(self, new: Config) -> tuple[str, ...]:
        """Make `new` the configuration in force and tell every subscriber; returns those that failed."""
        old, self.current = self.current, new
        failed = []
        for name, callback in self._subscribers:
            try:
                callback(old, new)
            except Exception:
                log.exception("config.subscriber_failed", subscriber=name)
                failed.append(name)
        return tuple(failed)
