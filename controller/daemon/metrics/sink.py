"""The control loop's metrics sink: each cycle's record into `Metrics` and `Health` (in-memory only)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import structlog

from controller.daemon.metrics.health import Health
from controller.daemon.metrics.registry import Metrics, device_error_kinds

if TYPE_CHECKING:
    from controller.daemon.record import CycleRecord
    from controller.decision import Decision

log = structlog.get_logger("vrfb_ems.metrics")


class MetricsSink:
    """The control loop's `Sink` (``cycle(record, decision)``) over `Metrics` and `Health`.

    Per cycle: `Metrics.record_cycle` (powers, modes, ramps, devices up, energy), the device errors
    (`device_error_kinds`), and `Health.cycle_done` on the health's own clock. Only in-memory updates.
    """

    def __init__(self, metrics: Metrics, health: Health) -> None:
        self.metrics, self.health = metrics, health

    def cycle(self, record: CycleRecord, decision: Decision) -> None:
        self.metrics.record_cycle(record)
        for device, kind in device_error_kinds(record.faults):
            self.metrics.device_error(device, kind)
        self.health.cycle_done(faults=record.faults)
