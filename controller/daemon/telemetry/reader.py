"""Reading telemetry back: the ``meta`` table and the cycles of a window as numpy arrays (I/O)."""

from __future__ import annotations

import datetime as dt
import sqlite3
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.daemon.telemetry.db import TelemetryError
from controller.daemon.telemetry.schema import COLUMNS, FLAG_COLUMNS, REAL_COLUMNS


def _connect_readonly(db: str | Path) -> sqlite3.Connection:
    path = Path(db)
    if not path.is_file():
        raise TelemetryError(f"no telemetry database at {path}")
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        conn.execute("SELECT 1 FROM cycles LIMIT 1").fetchall()
    except sqlite3.Error as exc:
        raise TelemetryError(f"{path} is not a readable telemetry database: {exc}") from exc
    return conn


def _as_text(v: object) -> str | None:
    return v if v is None or isinstance(v, str) else str(v)


def _utc_seconds(t: float | dt.datetime | None) -> float | None:
    if t is None or isinstance(t, float | int):
        return t
    if t.tzinfo is None:
        raise ValueError(f"an aware datetime is needed, got the naive {t.isoformat()}")
    return t.timestamp()


def read_meta(db: str | Path | sqlite3.Connection) -> dict[str, str]:
    """The ``meta`` table as a dict."""
    conn = db if isinstance(db, sqlite3.Connection) else _connect_readonly(db)
    try:
        return {str(k): str(v) for k, v in conn.execute("SELECT key, value FROM meta")}
    except sqlite3.Error as exc:
        raise TelemetryError(f"not a readable telemetry database: {exc}") from exc
    finally:
        if conn is not db:
            conn.close()


def read_cycles(
    db: str | Path | sqlite3.Connection,
    start: float | dt.datetime | None = None,
    end: float | dt.datetime | None = None,
    columns: Iterable[str] | None = None,
    chunk_rows: int = 100_000,
) -> dict[str, npt.NDArray[Any]]:
    """The cycles with ``start <= t_utc < end``, ordered by time, one numpy array per column.

    Parameters
    ----------
    db : str, Path or sqlite3.Connection
        The telemetry file (opened read-only; it must exist) or an open connection.
    start, end : float [s UTC], aware datetime, or None
        The half-open window; None leaves that side open.
    columns : iterable of str, optional
        Which columns (default: all of `COLUMNS`); ``t_utc`` is always included.

    Returns
    -------
    dict of str to numpy.ndarray
        Powers, SOC, ``t_utc`` and ``cycle_ms`` as float64 with NaN for NULL; the 0/1 flags as bool; the
        text columns as object arrays of str ('' for NULL).
    """
    wanted = ["t_utc"] + [c for c in (columns if columns is not None else COLUMNS) if c != "t_utc"]
    unknown = [c for c in wanted if c not in COLUMNS]
    if unknown:
        raise ValueError(f"unknown telemetry columns: {', '.join(unknown)}")
    lo, hi = _utc_seconds(start), _utc_seconds(end)
    where, args = [], []
    if lo is not None:
        where.append("t_utc >= ?")
        args.append(lo)
    if hi is not None:
        where.append("t_utc < ?")
        args.append(hi)
    clause = f" WHERE {' AND '.join(where)}" if where else ""
    conn = db if isinstance(db, sqlite3.Connection) else _connect_readonly(db)
    try:
        conn.execute("BEGIN")  # one snapshot for the count and the rows
        (n,) = conn.execute(f"SELECT COUNT(*) FROM cycles{clause}", args).fetchone()
        out: dict[str, npt.NDArray[Any]] = {}
        for c in wanted:
            if c in REAL_COLUMNS:
                out[c] = np.full(n, np.nan)
            elif c in FLAG_COLUMNS:
                out[c] = np.zeros(n, dtype=np.bool_)
            else:
                out[c] = np.full(n, "", dtype=object)
        interned: dict[str, str] = {}
        present = {str(r[1]) for r in conn.execute("PRAGMA table_info(cycles)")}
        selected = [c for c in wanted if c in present]  # a file older than a column reads it as NULL
        cur = conn.execute(f"SELECT {', '.join(selected)} FROM cycles{clause} ORDER BY t_utc, id", args)
        i = 0
        while i < n:
            rows = cur.fetchmany(chunk_rows)
            if not rows:
                break
            k = min(len(rows), n - i)
            for j, values in enumerate(zip(*rows[:k], strict=True)):
                c = selected[j]
                try:
                    if c in REAL_COLUMNS:
                        out[c][i : i + k] = np.array(values, dtype=np.float64)
                    elif c in FLAG_COLUMNS:
                        out[c][i : i + k] = np.array(values, dtype=np.int64) != 0
                    else:
                        out[c][i : i + k] = [
                            interned.setdefault(v, v) if v is not None else "" for v in map(_as_text, values)
                        ]
                except (TypeError, ValueError, OverflowError) as exc:  # a file written by something else
                    raise TelemetryError(
                        f"cannot read telemetry: column {c} holds a value of another type"
                    ) from exc
            i += k
        conn.execute("COMMIT")
    except sqlite3.Error as exc:
        raise TelemetryError(f"cannot read telemetry: {exc}") from exc
    finally:
        if conn is not db:
            conn.close()
    return out
