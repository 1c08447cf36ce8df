"""The daemon's Prometheus metrics in their own registry, updated from each cycle's record (in-memory only).

Every metric lives in a dedicated `CollectorRegistry` (no process-global state, so tests and the HIL run
can hold several daemons in one process). Names follow the Prometheus conventions: base units (seconds,
watts, joules, ratio), counters named ``<what counted>_total`` (``cycles``, ``cycle_overruns``,
``device_errors``, ``ramp_violations``, ``energy_joules``, ...), labels with a bounded set of values only
(no free text, no dates: a decision's reason is on the page and in the log, its date a timestamp gauge).
The ``_created`` series are off (`prometheus_client.disable_created_metrics`): a restart shows as a
counter reset, which `rate()` and `increase()` handle.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from importlib import metadata
from typing import TYPE_CHECKING, Final, Protocol

import structlog
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, disable_created_metrics
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import choose_encoder
from prometheus_client.registry import Collector

from controller.daemon.energy import FLOWS, EnergyIntegrator
from controller.decision import Mode, Reason
from controller.ramps import CAUSES

if TYPE_CHECKING:
    from config.schema import Config
    from controller.daemon.forecast import ForecastDecision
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
DEVICES: Final = ("pv-meter", "grid-meter", "inverter")  # the loop's device names (its fault names)
# What a night-charge decision rests on (`ForecastDecision.basis`): the label of vrfb_ems_forecast_basis.
FORECAST_BASES: Final = ("forecast", "last-good", "fallback-charge", "fallback-no-charge")

# Process-wide in prometheus_client; no registry of this process wants them.
disable_created_metrics()  # type: ignore[no-untyped-call]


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

    def clear(self) -> None:
        """None of the values is current."""
        if self._current is not None:
            self._gauge.labels(self._current).set(0)
        self._current = None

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

    def __init__(
        self,
        registry: CollectorRegistry | None = None,
        *,
        period_s: float = 2.0,
        devices: Iterable[str] = DEVICES,
    ) -> None:
        r = self.registry = registry if registry is not None else CollectorRegistry(auto_describe=True)
        ns = NAMESPACE
        self._energy = EnergyIntegrator(period_s)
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
        self.device_up = Gauge(
            "device_up",
            "1 while the device answered the last cycle's read (and took its write), 0 when it did not; "
            "answers not trusted (frozen, implausible) count in device_errors_total",
            ["device"],
            namespace=ns,
            registry=r,
        )
        self._devices = list(devices)
        for d in self._devices:
            self.device_up.labels(d).set(1)
        self.energy = Counter(
            "energy_joules",
            "energy per flow, integrated over the cycles as vrfb-ems kpi integrates telemetry: pv "
            "(generation), load, grid_import, grid_export, battery_charge, battery_discharge (AC side)",
            ["flow"],
            namespace=ns,
            registry=r,
        )
        for flow in FLOWS.values():
            self.energy.labels(flow)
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
            "ramp_violations",
            "cycles whose ramp violated the limit (paper Eq. 1 to the last cycle): series pv = the raw PV, "
            "grid = the metered grid exchange, whatever the cause",
            ["series"],
            namespace=ns,
            registry=r,
        )
        for series in ("pv", "grid"):
            self.ramp_violations.labels(series)
        self.ramp_violations_commanded = Counter(
            "ramp_violations_commanded",
            "raw-PV violations the core commanded away (the paper's CRR count: commands, not outcomes)",
            namespace=ns,
            registry=r,
        )
        self.grid_sliding = Counter(
            "grid_ramp_violations_sliding",
            "cycles whose metered grid exchange differs from its reading 60 s earlier by the ramp limit or "
            "more (any 60 s, as a utility's meter reads it), by cause: delay (the loop's measure-then-act "
            "and the inverter's lag), soc-limit, power-limit, controller",
            ["cause"],
            namespace=ns,
            registry=r,
        )
        for cause in CAUSES:
            self.grid_sliding.labels(cause)
        self.grid_sliding_events = Counter(
            "grid_ramp_events_sliding",
            "events of those violations (violations less than 60 s apart are one event)",
            namespace=ns,
            registry=r,
        )
        self.ramp_violations_unseen_at_grid = Counter(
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
            "night-charge decision in force (the night the core is given): 1 cloudy (charge), 0 clear, "
            "-1 none",
            namespace=ns,
            registry=r,
        )
        self.forecast_cloudy.set(-1)
        self.forecast_fallback_used = Gauge(
            "forecast_fallback_used",
            "1 when the decision in force is the configured fallback, 0 when it rests on a forecast, -1 none",
            namespace=ns,
            registry=r,
        )
        self.forecast_fallback_used.set(-1)
        self._forecast_basis = _OneHot(
            Gauge(
                "forecast_basis",
                "1 for what the decision in force rests on: forecast, last-good (an earlier forecast), "
                "fallback-charge or fallback-no-charge (the configured policy, or no earlier forecast)",
                ["basis"],
                namespace=ns,
                registry=r,
            ),
            FORECAST_BASES,
        )
        self.forecast_weather_type = Gauge(
            "forecast_weather_type",
            "IPMA idWeatherType the decision in force rests on; NaN when none",
            namespace=ns,
            registry=r,
        )
        self.forecast_weather_type.set(math.nan)
        self.forecast_night_time = Gauge(
            "forecast_night_timestamp_seconds",
            "the decision time (UTC) that opens the night the decision in force is for; NaN when none",
            namespace=ns,
            registry=r,
        )
        self.forecast_night_time.set(math.nan)
        self.forecast_decision_time = Gauge(
            "forecast_decision_timestamp_seconds",
            "when the decision in force was made (UTC); NaN when none",
            namespace=ns,
            registry=r,
        )
        self.forecast_decision_time.set(math.nan)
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
        """Everything one cycle row says: duration, overrun, powers, SOC, mode, reason, ramp flags, the
        devices that answered, the energy of the step this row ended. (The forecast gauges follow the
        decision in force, `set_forecast`, which `controller.daemon.page.LiveView` tracks.)"""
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
            self.ramp_violations.labels("pv").inc()
            if not row.grid_ramp_violation and row.grid_w is not None:
                self.ramp_violations_unseen_at_grid.inc()
        if row.grid_ramp_violation:
            self.ramp_violations.labels("grid").inc()
        if row.ramp_controlled:
            self.ramp_violations_commanded.inc()
        if row.grid_sliding_cause is not None:
            self.grid_sliding.labels(row.grid_sliding_cause).inc()
            if row.grid_sliding_event:
                self.grid_sliding_events.inc()
        self.set_devices_up(row.faults)
        for flow, joules in self._energy.add(row.t_utc, row.pv_w, row.load_w, row.battery_w).items():
            if joules > 0:
                self.energy.labels(flow).inc(joules)

    def set_devices_up(self, faults: Iterable[str]) -> None:
        """Each device down whose read or write failed this cycle (its bare name, or ``<name>-write``)."""
        down = {f.removesuffix("-write") for f in faults if f and ":" not in f}
        for device in down - set(self._devices):
            self._devices.append(device)
        for device in self._devices:
            self.device_up.labels(device).set(0 if device in down else 1)

    def apply_config(self, config: Config) -> None:
        """A live edit: the strategy in force, and the control period (the step counted across a gap)."""
        self.set_strategy(config.setpoints.strategy.value)
        self._energy.period_s = config.setpoints.control_period_s

    def finish_energy(self) -> None:
        """The run ends: count the last cycle's step, one nominal period (as the telemetry counts it)."""
        for flow, joules in self._energy.finish().items():
            if joules > 0:
                self.energy.labels(flow).inc(joules)

    def energy_totals_j(self) -> dict[str, float]:
        """The energy counters as a scrape shows them: flow -> joules."""
        return {
            flow: float(
                self.registry.get_sample_value(f"{NAMESPACE}_energy_joules_total", {"flow": flow}) or 0.0
            )
            for flow in FLOWS.values()
        }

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

    def set_forecast(self, decision: ForecastDecision | None, night_utc: float | None = None) -> None:
        """The night-charge decision in force (None: not decided yet), and the instant [s UTC] of the
        decision time that opens its night."""
        if decision is None:
            self.forecast_cloudy.set(-1)
            self.forecast_fallback_used.set(-1)
            self._forecast_basis.clear()
            for gauge in (self.forecast_weather_type, self.forecast_night_time, self.forecast_decision_time):
                gauge.set(math.nan)
            return
        self.forecast_cloudy.set(int(decision.cloudy))
        self.forecast_fallback_used.set(int(decision.fallback_used))
        self._forecast_basis.set(decision.basis)
        wt = decision.id_weather_type
        self.forecast_weather_type.set(math.nan if wt is None else float(wt))
        self.forecast_night_time.set(math.nan if night_utc is None else night_utc)
        decided = decision.decided_at
        self.forecast_decision_time.set(math.nan if decided is None else decided.timestamp())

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
