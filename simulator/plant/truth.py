"""The truth log: the plant's true state at every step, for comparing a HIL run with what really happened.

One row per control period of plant time (per tick on the stepped clock), the initial state first:

    tick, t_utc, soc, pv_w, load_w, grid_w, battery_w, setpoint_w, setpoint_effective_w, inverter_w

and, for a plant of several inverter units, each unit's own after these (the columns above are the
battery's: the sums over the units): ``NAME:setpoint_w``, ``NAME:setpoint_effective_w``, ``NAME:battery_w``;
for a plant with a curtailable PV inverter, last: ``pv_available_w`` (the profile's PV; pv_w is what the
inverter delivered of it), ``pv_limit_w`` (the limit commanded, empty for none) and ``pv_curtailed_wh``
(the PV held back so far).

t_utc in UTC seconds; soc as a fraction 0..1; powers in W, battery + = discharge, grid + = import;
setpoint_w is the last setpoint a client wrote, setpoint_effective_w what the inverter followed (0 after a
revert). The file is a CSV or, for a name ending .sqlite / .sqlite3 / .db, an SQLite database with a
table `truth`. Rows are written in batches and flushed at least every second of wall time and on close.
"""

from __future__ import annotations

import contextlib
import csv
import math
import sqlite3
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from simulator.plant.physics import Snapshot

COLUMNS = (
    "tick",
    "t_utc",
    "soc",
    "pv_w",
    "load_w",
    "grid_w",
    "battery_w",
    "setpoint_w",
    "setpoint_effective_w",
    "inverter_w",
)
SQLITE_SUFFIXES = frozenset({".sqlite", ".sqlite3", ".db"})
FLUSH_EVERY_S = 1.0
FLUSH_EVERY_ROWS = 5000

Row = tuple[int | float | None, ...]


class TruthLogError(OSError):
    """The truth log cannot be opened or written."""


UNIT_COLUMNS = ("setpoint_w", "setpoint_effective_w", "battery_w")  # of each unit, NAME:column
PV_INVERTER_COLUMNS = ("pv_available_w", "pv_limit_w", "pv_curtailed_wh")


def unit_columns(units: Sequence[str]) -> tuple[str, ...]:
    """The per-unit columns of a plant with these units (none for one unit)."""
    return tuple(f"{name}:{c}" for name in units for c in UNIT_COLUMNS)


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _row(s: Snapshot, per_unit: bool, pv_inverter: bool = False) -> Row:
    values: list[int | float | None] = [s.tick]
    for name in COLUMNS[1:]:
        values.append(_finite(float(getattr(s, name))))
    if per_unit:
        for u in s.units:
            values.extend(_finite(float(getattr(u, c))) for c in UNIT_COLUMNS)
    if pv_inverter:
        values.extend(
            None if (v := getattr(s, c)) is None else _finite(float(v)) for c in PV_INVERTER_COLUMNS
        )
    return tuple(values)


class TruthLog:
    """Appends snapshots to a CSV or SQLite file; `close()` flushes (idempotent).

    An existing file is replaced: a truth log describes one run.
    """

    def __init__(self, path: str | Path, units: Sequence[str] = (), *, pv_inverter: bool = False) -> None:
        self.path = Path(path)
        self.columns = COLUMNS + unit_columns(units) + (PV_INVERTER_COLUMNS if pv_inverter else ())
        self._per_unit = bool(units)
        self._pv_inverter = pv_inverter
        self.rows = 0
        self._pending: list[Row] = []
        self._last_flush = time.monotonic()
        self._csv_file: TextIO | None = None
        self._db: sqlite3.Connection | None = None
        self._closed = False
        self.sqlite = self.path.suffix.lower() in SQLITE_SUFFIXES
        try:
            if self.path.exists():
                self.path.unlink()
            if self.sqlite:
                self._db = sqlite3.connect(self.path)
                cols = ", ".join(f'"{c}" {"INTEGER" if c == "tick" else "REAL"}' for c in self.columns)
                self._db.execute(f"CREATE TABLE truth ({cols})")
                self._db.commit()
            else:
                self._csv_file = self.path.open("w", newline="", encoding="utf-8")
                self._writer = csv.writer(self._csv_file)
                self._writer.writerow(self.columns)
        except (OSError, sqlite3.Error) as exc:
            self.close()
            raise TruthLogError(f"cannot write the truth log {self.path}: {exc}") from exc

    def append(self, snapshot: Snapshot) -> None:
        if self._closed:
            raise TruthLogError(f"the truth log {self.path} is closed")
        self._pending.append(_row(snapshot, self._per_unit, self._pv_inverter))
        self.rows += 1
        if len(self._pending) >= FLUSH_EVERY_ROWS or time.monotonic() - self._last_flush >= FLUSH_EVERY_S:
            self.flush()

    def flush(self) -> None:
        rows, self._pending = self._pending, []
        self._last_flush = time.monotonic()
        try:
            if self._db is not None:
                if rows:
                    marks = ", ".join("?" * len(self.columns))
                    self._db.executemany(f"INSERT INTO truth VALUES ({marks})", rows)
                    self._db.commit()
            elif self._csv_file is not None:
                self._writer.writerows(["" if v is None else repr(v) for v in r] for r in rows)
                self._csv_file.flush()
        except (OSError, sqlite3.Error) as exc:
            raise TruthLogError(f"cannot write the truth log {self.path}: {exc}") from exc

    def close(self) -> None:
        if self._closed:
            return
        try:
            if self._db is not None or self._csv_file is not None:
                self.flush()
        finally:
            self._closed = True
            if self._db is not None:
                self._db.close()
                self._db = None
            if self._csv_file is not None:
                self._csv_file.close()
                self._csv_file = None


def read_truth(path: str | Path) -> list[dict[str, float]]:
    """The rows of a truth log (either format), as dicts by column name, NaN for an empty value."""
    p = Path(path)
    if p.suffix.lower() in SQLITE_SUFFIXES:
        with contextlib.closing(sqlite3.connect(p)) as db:
            cur = db.execute("SELECT * FROM truth ORDER BY rowid")
            names = [d[0] for d in cur.description]
            return [
                {c: (math.nan if v is None else float(v)) for c, v in zip(names, r, strict=True)}
                for r in cur.fetchall()
            ]
    with p.open(newline="", encoding="utf-8") as f:
        return [{k: (float(v) if v != "" else math.nan) for k, v in r.items()} for r in csv.DictReader(f)]
