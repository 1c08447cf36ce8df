"""The daemon's Prometheus metrics in their own registry, updated from each cycle's record (in-memory only).

Every metric lives in a dedicated `CollectorRegistry` (no process-global state, so tests and the HIL run
can hold several daemons in one process). Names follow the Prometheus conventions: base units (seconds,
watts, ratio), ``_total`` on counters.
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections.abc import Iterable, Iterator
from importlib import metadata
from typing import TYPE_CHECKING, Final, Protocol

import structlog
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import choose_encoder
from prometheus_client.registry import Collector

from controller.decision import Mode, Reason

if TYPE_CHECKING:
    from controller.daemon.metrics.health import Health
    from controller.daemon.record import CycleRecord

log = structlog.get_logger("vrfb_ems.metrics")


NAMESPACE: Final = "vrfb_ems"
# Cycle durations: a healthy cycle takes about a millisecond; the period is 0.1 .. 60 s.
CYCLE_BUCKETS_S: Final = (
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.02,
    0.05,
    0.1,
    0.2,
    0.5,
    1.0,
    2.0,
    5.0,
    math.inf,
)
MODES: Final = tuple(m.label for m in Mode)
REASONS: Final = tuple(r.label for r in Reason)


class TelemetryStats(Protocol):
    """What the metrics read from the telemetry writer at scrape time."""

    @property
    def queue_length(self) -> int: ...
    @property
    def dropped_rows(self) -> int: ...
    @property
    def written_rows(self) -> int: ...
    @property
    def failing(self) -> bool: ...


def _nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _kind(kind: str | BaseException) -> str:
    """An error kind label: the given text, or the exception class (DeviceUnavailable -> unavailable)."""
    if isinstance(kind, str):
        return kind
    name = type(kind).__name__.removeprefix("Device")
    return "".join(f"-{c.lower()}" if c.isupper() else c for c in name).lstrip("-")


def _package_version() -> str:
    try:
        return metadata.version("vrfb-ems")
    except metadata.PackageNotFoundError:
        return "unknown"


class _OneHot:
    """A labelled gauge where exactly one label value is 1: modes, reasons, the strategy."""

    def __init__(self, gauge: Gauge, values: Iterable[str]) -> None:
        self._gauge = gauge
        self._values = list(values)
        self._current: str | None = None
        for v in self._values:
            gauge.labels(v).set(0)

    def set(self, value: str) -> None:
        if value == self._current:
            return
        if value not in self._values:
            self._values.append(value)
        if self._current is not None:
            self._gauge.labels(self._current).set(0)
        self._gauge.labels(value).set(1)
        self._current = value


class _TelemetryCollector(Collector):
    def __init__(self) -> None:
        self.source: TelemetryStats | None = None

    def collect(self) -> Iterator[Metric]:
        s = self.source
        if s is None:
            return
        yield GaugeMetricFamily(
            f"{NAMESPACE}_telemetry_queue_rows", "telemetry rows in memory, not yet written", s.queue_length
        )
        yield CounterMetricFamily(
            f"{NAMESPACE}_telemetry_dropped_rows",
            "telemetry rows dropped because the queue was full",
            s.dropped_rows,
        )
        yield CounterMetricFamily(
            f"{NAMESPACE}_telemetry_written_rows", "telemetry rows written", s.written_rows
        )
        yield GaugeMetricFamily(
            f"{NAMESPACE}_telemetry_write_failing",
            "1 while telemetry writes fail (rows kept)",
            int(s.failing),
        )


class HealthCollector(Collector):
    def __init__(self, health: Health) -> None:
        self._health = health

    def collect(self) -> Iterator[Metric]:
        age = self._health.last_cycle_age_s()
        yield GaugeMetricFamily(
            f"{NAMESPACE}_last_cycle_age_seconds", "time since the last completed cycle", _nan(age)
        )


class Metrics:
    """The daemon's metrics, in their own registry (`registry`)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry if registry is not None else CollectorRegistry(auto_describe=True)
        ns = NAMESPACE
        self.cycle_seconds = Histogram(
            "cycle_duration_seconds",
            "duration of one control cycle: read, decide, write",
            namespace=ns,
            registry=r,
            buckets=CYCLE_BUCKETS_S,
        )
        self.cycles = Counter("cycles", "control cycles completed", namespace=ns, registry=r)
        self.overruns = Counter(
            "cycle_overruns", "cycles that ended after the next one was due", namespace=ns, registry=r
        )
        self.device_errors = Counter(
            "device_errors", "device errors by device and kind", ["device", "kind"], namespace=ns, registry=r
        )
        self.soc = Gauge(
            "soc_ratio", "battery state of charge [0..1]; NaN when missing", namespace=ns, registry=r
        )
        self.pv_w = Gauge("pv_power_watts", "PV AC power, + = generation", namespace=ns, registry=r)
        self.load_w = Gauge("load_power_watts", "building load", namespace=ns, registry=r)
        self.grid_w = Gauge("grid_power_watts", "grid power, + = import", namespace=ns, registry=r)
        self.battery_w = Gauge(
            "battery_power_watts", "measured battery AC power, + = discharge", namespace=ns, registry=r
        )
        self.battery_cmd_w = Gauge(
            "battery_command_watts", "battery AC power command, + = discharge", namespace=ns, registry=r
        )
        self._mode = _OneHot(
            Gauge("mode", "1 for the current mode", ["mode"], namespace=ns, registry=r), MODES
        )
        self.mode_cycles = Counter(
            "mode_cycles", "cycles spent in each mode", ["mode"], namespace=ns, registry=r
        )
        for m in MODES:
            self.mode_cycles.labels(m)
        self._reason = _OneHot(
            Gauge("reason", "1 for the reason of the current command", ["reason"], namespace=ns, registry=r),
            REASONS,
        )
        self.ramp_violations = Counter(
            "ramp_violations", "cycles whose raw PV ramp violated the limit", namespace=ns, registry=r
        )
        self.ramps_controlled = Counter(
            "ramps_controlled",
            "raw-PV violations the core commanded away (the paper's count: commands, not outcomes)",
            namespace=ns,
            registry=r,
        )
        self.grid_ramp_violations = Counter(
            "grid_ramp_violations",
            "cycles whose metered grid exchange ramp violated the limit, whatever the cause",
            namespace=ns,
            registry=r,
        )
        self.ramps_unseen_at_grid = Counter(
            "ramp_violations_unseen_at_grid",
            "raw-PV violations at which the metered grid exchange stayed within the limit (outcome CRR)",
            namespace=ns,
            registry=r,
        )
        self._strategy = _OneHot(
            Gauge("strategy", "1 for the strategy in force", ["strategy"], namespace=ns, registry=r),
            ("scm", "scm-rr", "scm-rr-wf"),
        )
        self.forecast_cloudy = Gauge(
            "forecast_cloudy",
            "night-charge forecast decision in force: 1 cloudy (charge), 0 clear, -1 none",
            namespace=ns,
            registry=r,
        )
        self.forecast_cloudy.set(-1)
        self.forecast_fallback_used = Gauge(
            "forecast_fallback_used",
            "1 when the decision is the configured fallback",
            namespace=ns,
            registry=r,
        )
        self.forecast_decision_time = Gauge(
            "forecast_decision_timestamp_seconds",
            "when the forecast decision was made (UTC)",
            namespace=ns,
            registry=r,
        )
        self.forecast = Info("forecast", "the latest forecast decision", namespace=ns, registry=r)
        self.config_reloads = Counter(
            "config_reloads",
            "live configuration edits, applied or refused",
            ["result"],
            namespace=ns,
            registry=r,
        )
        for result in ("ok", "refused"):
            self.config_reloads.labels(result)
        self.build = Info("build", "the running program", namespace=ns, registry=r)
        self.build.info({"version": _package_version()})
        self._telemetry = _TelemetryCollector()
        r.register(self._telemetry)

    # -- per cycle

    def record_cycle(self, row: CycleRecord) -> None:
        """Everything one cycle row says: duration, overrun, powers, SOC, mode, reason, ramp flags."""
        if row.cycle_ms is not None and math.isfinite(row.cycle_ms):
            self.cycle_seconds.observe(row.cycle_ms / 1000.0)
        self.cycles.inc()
        if row.overrun:
            self.overruns.inc()
        self.set_measurements(
            pv_w=row.pv_w, load_w=row.load_w, grid_w=row.grid_w, battery_w=row.battery_w, soc=row.soc
        )
        self.battery_cmd_w.set(_nan(row.battery_cmd_w))
        if row.mode is not None:
            mode = row.mode if isinstance(row.mode, str) else row.mode.label
            self._mode.set(mode)
            self.mode_cycles.labels(mode).inc()
        if row.reason is not None:
            self._reason.set(row.reason if isinstance(row.reason, str) else row.reason.label)
        if row.ramp_violation:
            self.ramp_violations.inc()
        if row.ramp_controlled:
            self.ramps_controlled.inc()
        self.forecast_cloudy.set(-1 if row.forecast_cloudy is None else int(row.forecast_cloudy))

    def observe_cycle(self, duration_s: float, *, overrun: bool = False) -> None:
        """Only the timing of a cycle (when no row is recorded)."""
        self.cycle_seconds.observe(duration_s)
        self.cycles.inc()
        if overrun:
            self.overruns.inc()

    def set_measurements(
        self,
        *,
        pv_w: float | None,
        load_w: float | None,
        grid_w: float | None,
        battery_w: float | None,
        soc: float | None,
    ) -> None:
        """The latest measurements; None (missing) is exported as NaN."""
        self.pv_w.set(_nan(pv_w))
        self.load_w.set(_nan(load_w))
        self.grid_w.set(_nan(grid_w))
        self.battery_w.set(_nan(battery_w))
        self.soc.set(_nan(soc))

    def set_mode(self, mode: str | Mode) -> None:
        self._mode.set(mode if isinstance(mode, str) else mode.label)

    # -- events

    def device_error(self, device: str, kind: str | BaseException) -> None:
        """Count one error of `device`; `kind` is a label or the exception (its class names the kind)."""
        self.device_errors.labels(device, _kind(kind)).inc()

    def config_reload(self, ok: bool) -> None:
        self.config_reloads.labels("ok" if ok else "refused").inc()

    def set_strategy(self, strategy: str) -> None:
        self._strategy.set(str(strategy))

    def set_forecast(
        self,
        *,
        date: dt.date | str | None,
        cloudy: bool | None,
        fallback_used: bool,
        id_weather_type: int | None = None,
        reason: str = "",
        decided_at_utc: float | None = None,
    ) -> None:
        """The latest night-charge decision: the local date it is for and what was decided."""
        self.forecast_cloudy.set(-1 if cloudy is None else int(cloudy))
        self.forecast_fallback_used.set(int(fallback_used))
        self.forecast_decision_time.set(time.time() if decided_at_utc is None else decided_at_utc)
        self.forecast.info(
            {
                "date": "" if date is None else str(date),
                "id_weather_type": "" if id_weather_type is None else str(id_weather_type),
                "reason": reason,
            }
        )

    def bind_telemetry(self, stats: TelemetryStats) -> None:
        """Export the writer's queue length, dropped and written rows, read at scrape time."""
        self._telemetry.source = stats

    def bind_health(self, health: Health) -> None:
        """Export the age of the last cycle, read at scrape time."""
        self.registry.register(HealthCollector(health))

    def exposition(self, accept: str = "") -> tuple[bytes, str]:
        """The metrics in the text format the `accept` header asks for, and its content type."""
        encoder, content_type = choose_encoder(accept)
        return encoder(self.registry), content_type


def device_error_kinds(faults: Iterable[str]) -> list[tuple[str, str]]:
    """(device, kind) pairs of one cycle's fault names, one error per device and kind.

    The loop names faults ``device`` (unreachable or failed), ``device:kind`` (``implausible``,
    ``frozen``, ``soc``; ``inverter:clamped``: the last guard cut the command) and ``inverter-write``
    (the setpoint could not be written). A device with only
    its bare name counts as kind ``error``.
    """
    kinds: dict[str, list[str]] = {}
    for name in faults:
        if not name:
            continue
        device, _, kind = name.partition(":")
        if not kind and device.endswith("-write"):
            device, kind = device.removesuffix("-write"), "write"
        found = kinds.setdefault(device, [])
        if kind and kind not in found:
            found.append(kind)
    return [(device, kind) for device, found in kinds.items() for kind in (found or ["error"])]
