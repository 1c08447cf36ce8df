"""Opening the telemetry database: WAL mode, the schema, the meta entries; retention deletes (I/O)."""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from controller.daemon.telemetry.schema import ADDED_COLUMNS, DDL, SCHEMA_VERSION, column_definition
from controller.errors import UserError
from controller.timeutil import iso_utc

if TYPE_CHECKING:
    from config.schema import Config


class TelemetryError(UserError, RuntimeError):
    """The telemetry database cannot be opened, read or is not ours."""

    def __init__(self, message: object) -> None:
        super().__init__(message, exit_code=2)


class TelemetryCorrupt(TelemetryError):
    """The file is not an SQLite database, or its image is malformed: nothing can be written to it."""


_CORRUPT = ("file is not a database", "malformed", "not a database")


def move_aside(path: Path) -> Path:
    """Rename an unusable database (and its -wal and -shm files) to ``<name>.corrupt-<UTC time>``, so that
    a new one can start and nothing of the old is lost; the new name. TelemetryError when it cannot."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.corrupt-{stamp}")
    try:
        for suffix in ("", "-wal", "-shm"):
            part = Path(f"{path}{suffix}")
            if part.exists():
                os.replace(part, Path(f"{aside}{suffix}"))
    except OSError as exc:
        raise TelemetryError(f"cannot move the unusable telemetry database {path} aside: {exc}") from exc
    return aside


def database_path(config: Config, data_dir: str | Path | None = None) -> Path:
    """Where the telemetry of `config` lives: ``telemetry.database`` relative to the data folder.

    The data folder is `data_dir`, default ``daemon.data_dir``; an absolute ``telemetry.database`` is
    taken as it is.
    """
    return Path(config.daemon.data_dir if data_dir is None else data_dir) / config.telemetry.database


def open_db(
    path: str | Path, *, busy_timeout_s: float = 5.0, meta: Mapping[str, str] | None = None
) -> sqlite3.Connection:
    """Open (creating if needed) a telemetry database in WAL mode and return an autocommit connection.

    Raises `TelemetryError` when the file cannot be opened or was written by a newer schema; the
    connection may be used from another thread (one thread at a time).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(path, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False)
    except (OSError, sqlite3.Error) as exc:
        raise TelemetryError(f"cannot open the telemetry database {path}: {exc}") from exc
    try:
        (journal,) = conn.execute("PRAGMA journal_mode=WAL").fetchone()
        if str(journal).lower() != "wal":
            raise TelemetryError(f"{path}: cannot switch to WAL mode (journal_mode is {journal})")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in DDL:
                conn.execute(statement)
            for name in ADDED_COLUMNS.keys() - table_columns(conn):  # a file made before these columns
                conn.execute(f"ALTER TABLE cycles ADD COLUMN {column_definition(name)}")
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is not None and int(row[0]) > SCHEMA_VERSION:
                raise TelemetryError(
                    f"{path}: telemetry schema version {row[0]} is newer than this program's {SCHEMA_VERSION}"
                )
            entries = {"schema_version": str(SCHEMA_VERSION), **(meta or {})}
            if row is None:
                entries["created_utc"] = iso_utc(time.time())
            conn.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", entries.items())
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
    except sqlite3.Error as exc:
        conn.close()
        kind = TelemetryCorrupt if any(m in str(exc).lower() for m in _CORRUPT) else TelemetryError
        raise kind(f"cannot open the telemetry database {path}: {exc}") from exc
    except BaseException:
        conn.close()
        raise
    return conn


def delete_older_than(conn: sqlite3.Connection, cutoff_t_utc: float, chunk_rows: int = 5000) -> int:
    """Delete at most `chunk_rows` cycles older than `cutoff_t_utc` in one transaction; the count deleted."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        cur = conn.execute(
            "DELETE FROM cycles WHERE id IN (SELECT id FROM cycles WHERE t_utc < ? ORDER BY t_utc LIMIT ?)",
            (cutoff_t_utc, chunk_rows),
        )
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    return max(cur.rowcount, 0)


def table_columns(conn: sqlite3.Connection, table: str = "cycles") -> set[str]:
    """The columns the file's table has."""
    return {str(row[1]) for row in conn.execute(f"PRAGMA table_info({table})")}
