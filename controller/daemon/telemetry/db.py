"""Opening the telemetry database: WAL mode, the schema, the meta entries; retention deletes (I/O)."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from controller.daemon.telemetry.schema import COLUMNS, DDL, SCHEMA_VERSION, added_column_sql
from controller.errors import UserError
from controller.timeutil import iso_utc

if TYPE_CHECKING:
    from config.schema import Config


class TelemetryError(UserError, RuntimeError):
    """The telemetry database cannot be opened, read or is not ours."""

    def __init__(self, message: object) -> None:
        super().__init__(message, exit_code=2)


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
            # a column added to the record since the file was made (NULL in the rows before)
            present = {str(r[1]) for r in conn.execute("PRAGMA table_info(cycles)")}
            for name in COLUMNS:
                if name not in present:
                    conn.execute(f"ALTER TABLE cycles ADD COLUMN {added_column_sql(name)}")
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
        raise TelemetryError(f"cannot open the telemetry database {path}: {exc}") from exc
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
