"""Cycle telemetry in SQLite: one row per control cycle, written without ever blocking the control loop.

- `schema`: the table, derived from the one cycle record (`controller.daemon.record.CycleRecord`);
- `db`: opening the database (WAL, schema, meta), retention deletes;
- `writer`: `TelemetryWriter`, a bounded queue drained by a background thread, and the loop's
  `TelemetrySink`;
- `reader`: `read_meta`, `read_cycles` (numpy arrays of a window), `check_telemetry` (what `kpi` and
  `report` refuse before reading).

The KPIs of telemetry rows are `controller.telemetry_kpis`, beside `controller.kpi`.
"""

from controller.daemon.telemetry.db import TelemetryError, database_path, delete_older_than, open_db
from controller.daemon.telemetry.reader import check_telemetry, next_cycle_time, read_cycles, read_meta
from controller.daemon.telemetry.schema import COLUMNS, SCHEMA_VERSION, config_meta, row
from controller.daemon.telemetry.writer import DEFAULT_MAX_QUEUE_ROWS, TelemetrySink, TelemetryWriter

__all__ = [
    "COLUMNS",
    "DEFAULT_MAX_QUEUE_ROWS",
    "SCHEMA_VERSION",
    "TelemetryError",
    "TelemetrySink",
    "TelemetryWriter",
    "check_telemetry",
    "config_meta",
    "database_path",
    "delete_older_than",
    "next_cycle_time",
    "open_db",
    "read_cycles",
    "read_meta",
    "row",
]
