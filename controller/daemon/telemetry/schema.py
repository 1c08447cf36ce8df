"""The telemetry's table, derived from the one cycle record (`controller.daemon.record.CycleRecord`).

One row per control cycle in the table ``cycles``; ``meta`` holds the schema version and what a reader
needs to interpret the rows (site, strategy, PV nameplate, ramp limit, battery limits). The view
``cycles_iso`` adds the instant as ISO 8601 UTC text (a view, not a column: 24 bytes a row saved on tens of
millions of rows).
"""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Any, Final

from controller.daemon.record import CycleRecord, Kind, fields

if TYPE_CHECKING:
    from config.schema import Config

SCHEMA_VERSION: Final = 1

STORED: Final = tuple(f for f in fields() if f.metadata["stored"])
COLUMNS: Final = tuple(f.name for f in STORED)
"""Column order of a queued row and of the INSERT."""
KINDS: Final = {f.name: Kind(f.metadata["kind"]) for f in STORED}
REAL_COLUMNS: Final = frozenset(n for n, k in KINDS.items() if k in (Kind.REAL, Kind.TRISTATE))
"""Read back as float64 with NaN for NULL (a tristate as 1.0, 0.0 or NaN)."""
FLAG_COLUMNS: Final = frozenset(n for n, k in KINDS.items() if k is Kind.FLAG)
ADDED_COLUMNS: Final = {f.name: f for f in STORED if f.metadata["added"]}
"""Columns a database made before them gets in place (`column_definition`); readers default them."""

_SQL: Final = {
    Kind.REAL: "REAL",
    Kind.FLAG: "INTEGER NOT NULL DEFAULT 0 CHECK ({name} IN (0, 1))",
    Kind.TEXT: "TEXT",
    Kind.FAULTS: "TEXT NOT NULL DEFAULT ''",
    Kind.TRISTATE: "INTEGER CHECK ({name} IN (0, 1))",
}


def column_definition(name: str) -> str:
    """The column's name and SQL type with its constraints (as ``ALTER TABLE cycles ADD COLUMN`` takes it)."""
    sql = "REAL NOT NULL" if name == "t_utc" else _SQL[KINDS[name]].format(name=name)
    return f"{name} {sql}"


def _table_sql() -> str:
    lines = ["id INTEGER PRIMARY KEY,"] + [
        f"{column_definition(f.name)}{',' if i < len(STORED) - 1 else ''} -- {f.metadata['doc']}"
        for i, f in enumerate(STORED)
    ]
    body = "\n        ".join(lines)
    return f"CREATE TABLE IF NOT EXISTS cycles (\n        {body}\n    )"


DDL: Final = (
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    _table_sql(),
    "CREATE INDEX IF NOT EXISTS cycles_t_utc ON cycles (t_utc)",
    """CREATE VIEW IF NOT EXISTS cycles_iso AS
        SELECT strftime('%Y-%m-%dT%H:%M:%fZ', t_utc, 'unixepoch') AS t_iso, * FROM cycles""",
)
INSERT: Final = f"INSERT INTO cycles ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})"

Row = tuple[Any, ...]


def _real(value: object) -> float | None:
    """A finite float, or None for a missing (None, NaN) or non-finite value."""
    if value is None:
        return None
    x = float(value)  # type: ignore[arg-type]
    return x if math.isfinite(x) else None


def _stored(kind: Kind, value: Any) -> Any:
    if kind is Kind.REAL:
        return _real(value)
    if kind is Kind.FLAG:
        return 1 if value else 0
    if kind is Kind.TEXT:
        return None if value is None else sys.intern(value if isinstance(value, str) else value.label)
    if kind is Kind.FAULTS:
        text = value if isinstance(value, str) else ",".join(value)
        return sys.intern(text) if text else ""
    return None if value is None else int(bool(value))  # TRISTATE


def row(record: CycleRecord, default_strategy: str | None = None) -> Row:
    """The record as a row in `COLUMNS` order, with plain Python types only; the strategy defaults to the
    writer's when the record has none. Raises ValueError for a time that is not a finite number."""
    if _real(record.t_utc) is None:
        raise ValueError(f"t_utc must be a finite number of seconds, got {record.t_utc!r}")
    values = [_stored(KINDS[name], getattr(record, name)) for name in COLUMNS]
    if values[COLUMNS.index("strategy")] is None:
        values[COLUMNS.index("strategy")] = default_strategy
    return tuple(values)


def config_meta(config: Config) -> dict[str, str]:
    """The ``meta`` entries that describe the rows written under `config`."""
    return {
        "site": config.site.name,
        "timezone": config.site.timezone,
        "strategy": config.setpoints.strategy.value,
        "nameplate_w": repr(config.site.pv.nameplate_w),
        "ramp_limit_pct_per_min": repr(config.setpoints.ramp_limit_pct_per_min),
        "control_period_s": repr(config.setpoints.control_period_s),
        "capacity_wh": repr(config.battery.capacity_wh),
        "charge_power_max_w": repr(config.battery.charge_power_max_w),
        "discharge_power_max_w": repr(config.battery.discharge_power_max_w),
        "standby_w": repr(config.battery.standby_w),
        "soc_min": repr(config.battery.soc_min),
        "soc_max": repr(config.battery.soc_max),
        "inverter_time_constant_s": repr(config.plant.response_time_constant_s),
        "ramp_method": config.setpoints.ramp_control.method,
        "retention_days": repr(config.telemetry.retention_days),
    }
