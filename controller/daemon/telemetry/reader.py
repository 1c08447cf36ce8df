"""Reading telemetry back: the ``meta`` table and the cycles of a window as numpy arrays (I/O)."""

from __future__ import annotations

import datetime as dt
import math
import sqlite3
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from controller.daemon.telemetry.db import TelemetryError, table_columns
from controller.daemon.telemetry.schema import ADDED_COLUMNS, COLUMNS, FLAG_COLUMNS, REAL_COLUMNS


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


T_MIN_UTC: Final = 0.0  # 1970-01-01T00:00Z: a t_utc outside [T_MIN_UTC, T_MAX_UTC) is not a cycle's time
T_MAX_UTC: Final = 7_258_118_400.0  # 2200-01-01T00:00Z
POSITIVE_META: Final = ("nameplate_w", "ramp_limit_pct_per_min", "control_period_s", "capacity_wh",
                        "charge_power_max_w", "discharge_power_max_w")  # fmt: skip
NON_NEGATIVE_META: Final = ("standby_w", "soc_min", "soc_max", "inverter_time_constant_s")


class Checked(NamedTuple):
    """A telemetry file that `check_telemetry` accepted: its meta, and its first and last t_utc."""

    meta: dict[str, str]
    first: float | None
    last: float | None


def check_telemetry(db: str | Path) -> Checked:
    """Read and check what `vrfb-ems kpi` and `vrfb-ems report` use before either computes anything.

    The numeric ``meta`` entries the KPIs read must be finite numbers (> 0; ``standby_w`` >= 0), the
    ``timezone`` a known zone, and every row's ``t_utc`` a number of seconds between 1970 and 2200. A file
    that fails is refused whole with a `TelemetryError` of one line naming the entry or the count of bad
    rows and the first of them: the daemon's writer never stores such values, so the file was written or
    damaged by something else, and KPIs over the rest of it could not be trusted either.
    """
    path = Path(db)
    conn = _connect_readonly(path)
    try:
        meta = read_meta(conn)
        for key in (*POSITIVE_META, *NON_NEGATIVE_META):
            if key not in meta:
                continue
            try:
                value = float(meta[key])
            except ValueError:
                value = math.nan
            if not (math.isfinite(value) and (value >= 0 if key in NON_NEGATIVE_META else value > 0)):
                bound = ">= 0" if key in NON_NEGATIVE_META else "> 0"
                raise TelemetryError(
                    f"{path}: meta {key} must be a finite number {bound}, got {meta[key][:40]!r}"
                )
        if meta.get("timezone"):
            import zoneinfo

            try:
                zoneinfo.ZoneInfo(meta["timezone"])
            except (KeyError, ValueError, OSError):
                raise TelemetryError(
                    f"{path}: meta timezone {meta['timezone'][:40]!r} is not a known time zone"
                ) from None
        bad = "FROM cycles WHERE NOT (typeof(t_utc) IN ('integer', 'real') AND t_utc >= ? AND t_utc < ?)"
        bounds = (T_MIN_UTC, T_MAX_UTC)
        (n,) = conn.execute(f"SELECT COUNT(*) {bad}", bounds).fetchone()
        if n:
            first_bad = f"SELECT rowid, t_utc {bad} ORDER BY rowid LIMIT 1"
            rowid, value = conn.execute(first_bad, bounds).fetchone()
            raise TelemetryError(
                f"{path}: {n} row(s) have a t_utc that is not a time between 1970 and 2200 "
                f"(the first: id {rowid}, t_utc {'NULL' if value is None else repr(value)[:40]})"
            )
        first, last = conn.execute("SELECT MIN(t_utc), MAX(t_utc) FROM cycles").fetchone()
    except sqlite3.Error as exc:
        raise TelemetryError(f"cannot read telemetry: {exc}") from exc
    finally:
        conn.close()
    return Checked(meta, None if first is None else float(first), None if last is None else float(last))


def next_cycle_time(db: str | Path, after: float, before: float) -> float | None:
    """The first t_utc in [after, before), or None."""
    conn = _connect_readonly(db)
    try:
        (t,) = conn.execute(
            "SELECT MIN(t_utc) FROM cycles WHERE t_utc >= ? AND t_utc < ?", (after, before)
        ).fetchone()
    except sqlite3.Error as exc:
        raise TelemetryError(f"cannot read telemetry: {exc}") from exc
    finally:
        conn.close()
    return None if t is None else float(t)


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
        missing = (ADDED_COLUMNS.keys() - table_columns(conn)) & set(wanted)  # a file made before them
        out: dict[str, npt.NDArray[Any]] = {}
        for c in wanted:
            if c in REAL_COLUMNS:
                out[c] = np.full(n, np.nan)
            elif c in FLAG_COLUMNS:
                out[c] = np.zeros(n, dtype=np.bool_)
            else:
                out[c] = np.full(n, "", dtype=object) if c in missing else np.empty(n, dtype=object)
        interned: dict[str, str] = {}
        stored = [c for c in wanted if c not in missing]  # the missing ones keep their default
        cur = conn.execute(f"SELECT {', '.join(stored)} FROM cycles{clause} ORDER BY t_utc, id", args)
        i = 0
        while i < n:
            rows = cur.fetchmany(chunk_rows)
            if not rows:
                break
            k = min(len(rows), n - i)
            for j, values in enumerate(zip(*rows[:k], strict=True)):
                c = stored[j]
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
