"""Prometheus metrics and the /metrics + /healthz HTTP endpoint of the daemon.

- `registry`: `Metrics`, the daemon's metrics in their own registry, updated from each cycle's record;
- `health`: `Health`, what /healthz answers (recent cycles, devices not faulty for too long);
- `sink`: `MetricsSink`, the control loop's sink over both;
- `server`: `MetricsServer`, the HTTP endpoint in daemon threads, which only reads.
"""

from controller.daemon.metrics.health import Health, max_age_for_period
from controller.daemon.metrics.registry import CYCLE_BUCKETS_S, Metrics, TelemetryStats, device_error_kinds
from controller.daemon.metrics.server import MetricsServer, start_metrics_server
from controller.daemon.metrics.sink import MetricsSink

__all__ = [
    "CYCLE_BUCKETS_S",
    "Health",
    "Metrics",
    "MetricsServer",
    "MetricsSink",
    "TelemetryStats",
    "device_error_kinds",
    "max_age_for_period",
    "start_metrics_server",
]
