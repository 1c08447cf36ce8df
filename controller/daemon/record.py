"""`CycleRecord`: one control cycle as the loop saw it, the one record every sink receives.

Telemetry, metrics, systemd and the tests all take this record; the telemetry schema (its columns, their
SQL types and the table's DDL) is derived from the fields below (`controller.daemon.telemetry.schema`),
so adding a column is adding one field here with its `column(...)`.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Any


class Kind(enum.StrEnum):
    """How a field is stored and read back."""

    REAL = "real"  # a float; None (or NaN) is NULL, read back as NaN
    FLAG = "flag"  # a bool stored 0/1, never NULL
    TEXT = "text"  # a label; None is NULL, read back as ''
    FAULTS = "faults"  # a tuple of names stored comma-separated, '' when none
    TRISTATE = "tristate"  # True / False / None stored 1 / 0 / NULL, read back as 1.0 / 0.0 / NaN


def column(
    kind: Kind, doc: str, default: Any = dataclasses.MISSING, *, stored: bool = True, added: bool = False
) -> Any:
    """A record field: how the telemetry stores it, and what it means (unit included).

    `added`: a column that came after the first release; a database made before gets it when a writer
    opens it (ALTER TABLE, with the column's default), and a reader of an untouched file reads the
    default. The schema version stays: an older program still reads and writes such a file.
    """
    metadata = {"kind": kind, "doc": doc, "stored": stored, "added": added}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@dataclass(frozen=True, slots=True, kw_only=True)
class CycleRecord:
    """One control cycle: what was measured, decided and commanded. None marks a missing value."""

    t_utc: float = column(Kind.REAL, "start of the cycle, seconds since 1970-01-01 UTC")
    pv_w: float | None = column(Kind.REAL, "PV AC power [W], + = generation", None)
    load_w: float | None = column(Kind.REAL, "building load [W]", None)
    grid_w: float | None = column(Kind.REAL, "grid power [W], + = import", None)
    battery_cmd_w: float | None = column(Kind.REAL, "battery AC power command [W], + = discharge", None)
    battery_w: float | None = column(Kind.REAL, "measured battery AC power [W], + = discharge", None)
    soc: float | None = column(Kind.REAL, "state of charge [0..1]", None)
    mode: str | None = column(Kind.TEXT, "scm | ramp | night-charge | fallback", None)
    reason: str | None = column(Kind.TEXT, "why the command is what it is (none, soc-low, ...)", None)
    ramp_violation: bool = column(Kind.FLAG, "the raw PV slope to the last cycle violated the limit", False)
    ramp_controlled: bool = column(Kind.FLAG, "... and the core commanded it away (the paper's count)", False)
    overrun: bool = column(Kind.FLAG, "the cycle started more than a period late", False)
    faults: tuple[str, ...] = column(Kind.FAULTS, "fault names, comma-separated; '' when none", ())
    cycle_ms: float | None = column(Kind.REAL, "duration of the cycle: read, decide, write [ms]", None)
    strategy: str | None = column(Kind.TEXT, "scm | scm-rr | scm-rr-wf in force for this cycle", None)
    p_charge_avail_w: float | None = column(
        Kind.REAL, "charge power the inverter said it could take [W]", None
    )
    p_discharge_avail_w: float | None = column(Kind.REAL, "discharge power it said it could give [W]", None)
    forecast_cloudy: bool | None = column(Kind.TRISTATE, "night-charge forecast; NULL = none", None)
    shadow: bool = column(
        Kind.FLAG, "run --shadow: battery_cmd_w is the command that would have been sent", False, added=True
    )
    unit_cmd_w: str | None = column(
        Kind.TEXT,
        "several battery inverters: each unit's command [W] as name=W, comma-separated ('out': out of "
        "service, 'failed': the write failed); NULL with one inverter",
        None,
        added=True,
    )
    pv_limit_w: float | None = column(
        Kind.REAL,
        "the PV power limit written to devices.pv_inverter this cycle [W]; NULL: none, or no such device",
        None,
        added=True,
    )
    grid_ramp_violation: bool = column(
        Kind.FLAG,
        "the metered grid exchange's slope to the last cycle violated the limit",
        False,
        stored=False,
    )
    grid_sliding_cause: str | None = column(
        Kind.TEXT,
        "the metered grid exchange differs from its reading 60 s earlier by the limit or more (any 60 s, "
        "as a utility's meter reads it): the cause (delay, soc-limit, power-limit, controller); None when "
        "it does not",
        None,
        stored=False,
    )
    grid_sliding_event: bool = column(
        Kind.FLAG, "... and that violation starts an event (none in the 60 s before it)", False, stored=False
    )


def fields() -> tuple[dataclasses.Field[Any], ...]:
    """The record's fields, in column order."""
    return dataclasses.fields(CycleRecord)
