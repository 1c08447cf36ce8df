"""Cycle telemetry in SQLite: a writer that never blocks the control loop, retention, and a reader.

One row per control cycle in the table ``cycles`` (see `COLUMNS`); ``meta`` holds the schema version and
what a reader needs to interpret the rows (site, strategy, PV nameplate, ramp limit). The view
``cycles_iso`` adds the instant as ISO 8601 UTC text (a view, not a column: 24 bytes a row saved on
tens of millions of rows).

The control loop calls `TelemetryWriter.append`, which only puts a tuple on an in-memory queue. A
background thread inserts the queue in batches, one transaction per batch. When a write fails (disk full,
a locked or read-only file, the file removed) the rows stay queued and are retried with backoff; the
fault is logged once when it starts and once on recovery. The queue is bounded: rows that arrive while it
is full are counted as dropped (logged once per episode, exposed as a metric). Rows older than the
retention are deleted in small chunks, once at start and then hourly, between the inserts.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as dt
import json
import math
import sqlite3
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Protocol

import numpy as np
import numpy.typing as npt
import structlog

from controller.timeutil import parse_instant

if TYPE_CHECKING:
    from config.schema import Config
    from controller.daemon.loop import CycleRecord
    from controller.decision import Decision

__all__ = [
    "COLUMNS",
    "SCHEMA_VERSION",
    "CycleRow",
    "TelemetryError",
    "TelemetrySink",
    "TelemetryWriter",
    "database_path",
    "delete_older_than",
    "open_db",
    "ramp_segments",
    "read_cycles",
    "read_meta",
    "run_kpi_cli",
    "step_durations",
    "telemetry_kpis",
]

log = structlog.get_logger("vrfb_ems.telemetry")

SCHEMA_VERSION: Final = 1

# Column order of a queued record and of the INSERT.
COLUMNS: Final = (
    "t_utc",
    "pv_w",
    "load_w",
    "grid_w",
    "battery_cmd_w",
    "battery_w",
    "soc",
    "mode",
    "reason",
    "ramp_violation",
    "ramp_controlled",
    "overrun",
    "faults",
    "cycle_ms",
    "strategy",
    "p_charge_avail_w",
    "p_discharge_avail_w",
    "forecast_cloudy",
    "shadow",
)
# Read back as float64 with NaN for NULL; forecast_cloudy (NULL, 0 or 1) as 1.0, 0.0 or NaN.
_REAL_COLUMNS: Final = frozenset(
    {
        "t_utc",
        "pv_w",
        "load_w",
        "grid_w",
        "battery_cmd_w",
        "battery_w",
        "soc",
        "cycle_ms",
        "p_charge_avail_w",
        "p_discharge_avail_w",
        "forecast_cloudy",
    }
)
_FLAG_COLUMNS: Final = frozenset({"ramp_violation", "ramp_controlled", "overrun", "shadow"})
# Columns added after the first release, with their definition: a file made before gets them when a writer
# opens it (ALTER TABLE), and a reader of an untouched file reads their default. The schema version stays:
# an older program still writes (its rows take the default) and reads such a file.
_ADDED_COLUMNS: Final = {
    "shadow": "shadow INTEGER NOT NULL DEFAULT 0 CHECK (shadow IN (0, 1))",
}

_DDL: Final = (
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE IF NOT EXISTS cycles (
        id              INTEGER PRIMARY KEY,
        t_utc           REAL NOT NULL,     -- start of the cycle, seconds since 1970-01-01 UTC
        pv_w            REAL,              -- PV AC power [W], + = generation
        load_w          REAL,              -- building load [W]
        grid_w          REAL,              -- grid power [W], + = import
        battery_cmd_w   REAL,              -- battery AC power command [W], + = discharge
        battery_w       REAL,              -- measured battery AC power [W], + = discharge
        soc             REAL,              -- state of charge [0..1]
        mode            TEXT,              -- scm | ramp | night-charge | fallback
        reason          TEXT,              -- why the command is what it is (none, soc-low, ...)
        ramp_violation  INTEGER NOT NULL DEFAULT 0 CHECK (ramp_violation IN (0, 1)),
        ramp_controlled INTEGER NOT NULL DEFAULT 0 CHECK (ramp_controlled IN (0, 1)),
        overrun         INTEGER NOT NULL DEFAULT 0 CHECK (overrun IN (0, 1)),
        faults          TEXT NOT NULL DEFAULT '',  -- comma-separated fault names, '' when none
        cycle_ms        REAL,              -- duration of the cycle [ms]
        strategy        TEXT,              -- scm | scm-rr | scm-rr-wf in force for this cycle
        p_charge_avail_w    REAL,          -- charge power the inverter said it could take [W]
        p_discharge_avail_w REAL,          -- discharge power the inverter said it could give [W]
        forecast_cloudy INTEGER CHECK (forecast_cloudy IN (0, 1)),  -- night-charge forecast; NULL = none
        shadow          INTEGER NOT NULL DEFAULT 0 CHECK (shadow IN (0, 1))  -- 1: run --shadow, not sent
    )""",
    "CREATE INDEX IF NOT EXISTS cycles_t_utc ON cycles (t_utc)",
    """CREATE VIEW IF NOT EXISTS cycles_iso AS
        SELECT strftime('%Y-%m-%dT%H:%M:%fZ', t_utc, 'unixepoch') AS t_iso, * FROM cycles""",
)
_INSERT: Final = f"INSERT INTO cycles ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})"

DEFAULT_MAX_QUEUE_ROWS: Final = 200_000  # about 350 B a row in memory: 70 MB, 4.6 days of rows at 2 s
_MAX_BATCH_ROWS: Final = 10_000  # rows in one transaction
_MIN_RETRY_GAP_S: Final = 0.05  # between retries while a flush or close waits


class TelemetryError(RuntimeError):
    """The telemetry database cannot be opened, read or is not ours."""


class _Labelled(Protocol):
    @property
    def label(self) -> str: ...


Record = tuple[Any, ...]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _real(value: float | None) -> float | None:
    """A finite float, or None for a missing (None, NaN) or non-finite value."""
    if value is None:
        return None
    x = float(value)
    return x if math.isfinite(x) else None


def _text(value: str | _Labelled | None) -> str | None:
    if value is None:
        return None
    return sys.intern(value if isinstance(value, str) else value.label)


@dataclass(frozen=True, slots=True, kw_only=True)
class CycleRow:
    """One control cycle as the loop saw it; None (or NaN) marks a missing value.

    ``mode`` and ``reason`` take the text labels or the `controller.decision` enums (their ``label`` is
    stored). ``faults`` is a comma-separated string or a sequence of fault names. ``strategy`` defaults
    to the writer's current strategy (see `TelemetryWriter.set_strategy`).
    """

    t_utc: float
    pv_w: float | None = None
    load_w: float | None = None
    grid_w: float | None = None
    battery_cmd_w: float | None = None
    battery_w: float | None = None
    soc: float | None = None
    mode: str | _Labelled | None = None
    reason: str | _Labelled | None = None
    ramp_violation: bool = False
    ramp_controlled: bool = False
    overrun: bool = False
    faults: str | Sequence[str] = ""
    cycle_ms: float | None = None
    strategy: str | None = None
    p_charge_avail_w: float | None = None
    p_discharge_avail_w: float | None = None
    forecast_cloudy: bool | None = None
    shadow: bool = False  # run --shadow: battery_cmd_w is the command that would have been sent

    @classmethod
    def from_cycle(cls, cycle: Any, *, overrun: bool = False, shadow: bool = False) -> CycleRow:
        """The row of any object with the same attribute names (the control loop's cycle record)."""
        return cls(
            t_utc=cycle.t_utc,
            pv_w=cycle.pv_w,
            load_w=cycle.load_w,
            grid_w=cycle.grid_w,
            battery_cmd_w=cycle.battery_cmd_w,
            battery_w=cycle.battery_w,
            soc=cycle.soc,
            mode=cycle.mode,
            reason=cycle.reason,
            ramp_violation=bool(cycle.ramp_violation),
            ramp_controlled=bool(cycle.ramp_controlled),
            overrun=overrun or bool(getattr(cycle, "overrun", False)),
            faults=getattr(cycle, "faults", ""),
            cycle_ms=getattr(cycle, "cycle_ms", None),
            strategy=getattr(cycle, "strategy", None),
            p_charge_avail_w=getattr(cycle, "p_charge_avail_w", None),
            p_discharge_avail_w=getattr(cycle, "p_discharge_avail_w", None),
            forecast_cloudy=getattr(cycle, "forecast_cloudy", None),
            shadow=shadow or bool(getattr(cycle, "shadow", False)),
        )

    def record(self, default_strategy: str | None = None) -> Record:
        """The row as a tuple in `COLUMNS` order, with plain Python types only."""
        faults = self.faults if isinstance(self.faults, str) else ",".join(self.faults)
        t = _real(self.t_utc)
        if t is None:
            raise ValueError(f"t_utc must be a finite number of seconds, got {self.t_utc!r}")
        return (
            t,
            _real(self.pv_w),
            _real(self.load_w),
            _real(self.grid_w),
            _real(self.battery_cmd_w),
            _real(self.battery_w),
            _real(self.soc),
            _text(self.mode),
            _text(self.reason),
            1 if self.ramp_violation else 0,
            1 if self.ramp_controlled else 0,
            1 if self.overrun else 0,
            sys.intern(faults) if faults else "",
            _real(self.cycle_ms),
            _text(self.strategy) if self.strategy is not None else default_strategy,
            _real(self.p_charge_avail_w),
            _real(self.p_discharge_avail_w),
            None if self.forecast_cloudy is None else int(bool(self.forecast_cloudy)),
            1 if self.shadow else 0,
        )


# --------------------------------------------------------------------------------------------- database


def database_path(config: Config, data_dir: str | Path | None = None) -> Path:
    """Where the telemetry of `config` lives: ``telemetry.database`` relative to the data folder.

    The data folder is `data_dir`, default ``daemon.data_dir``; an absolute ``telemetry.database`` is
    taken as it is.
    """
    return Path(config.daemon.data_dir if data_dir is None else data_dir) / config.telemetry.database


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
        "ramp_method": config.setpoints.ramp_control.method,
        "retention_days": repr(config.telemetry.retention_days),
    }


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
            for statement in _DDL:
                conn.execute(statement)
            for column in _ADDED_COLUMNS.keys() - _table_columns(conn):
                conn.execute(f"ALTER TABLE cycles ADD COLUMN {_ADDED_COLUMNS[column]}")
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is not None and int(row[0]) > SCHEMA_VERSION:
                raise TelemetryError(
                    f"{path}: telemetry schema version {row[0]} is newer than this program's {SCHEMA_VERSION}"
                )
            entries = {"schema_version": str(SCHEMA_VERSION), **(meta or {})}
            if row is None:
                entries["created_utc"] = _iso(time.time())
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


def _table_columns(conn: sqlite3.Connection, table: str = "cycles") -> set[str]:
    return {str(row[1]) for row in conn.execute(f"PRAGMA table_info({table})")}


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


def _iso(t_utc: float) -> str:
    return dt.datetime.fromtimestamp(t_utc, dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# ----------------------------------------------------------------------------------------------- writer


class TelemetryWriter:
    """Queue cycle rows from the control loop and write them to SQLite from a background thread.

    Parameters
    ----------
    path : str or Path
        The SQLite file; its folder is created. Opened (and the schema created) in the constructor, so a
        path that cannot work fails at start, raising `TelemetryError`.
    meta : mapping of str to str, optional
        ``meta`` entries (site, strategy, nameplate_w, ...; see `config_meta`).
    retention_days : float or None
        Rows older than this [days] are deleted, within a minute of the first row and then every
        `retention_interval_s`; None keeps everything. "Now" is the newest row appended in this run, or
        the wall clock if that is earlier: a run on a simulated clock (the demo, HIL, replaying 2018)
        keeps its own rows, and a clock that jumped ahead deletes no more than the wall clock would.
    flush_interval_s : float
        Longest time a row waits in memory before its batch is written [s].
    batch_rows : int
        Write as soon as this many rows are queued.
    max_queue_rows : int
        Bound of the in-memory queue [rows] (about 350 B a row); rows appended while it is full are dropped
        and counted in `dropped_rows`.
    retention_interval_s, retention_chunk_rows
        Period of the retention pass [s] and rows deleted per transaction.
    busy_timeout_s : float
        How long one write waits for a lock held by another connection [s].
    retry_initial_s, retry_max_s : float
        Backoff between retries after a failed write, doubled each time up to the maximum [s].
    wall_clock : callable
        UTC seconds now, the upper bound of the retention's "now" (injectable for tests).
    logger : structlog logger, optional
        Where the writer logs (default: ``vrfb_ems.telemetry``).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        meta: Mapping[str, str] | None = None,
        retention_days: float | None = 400.0,
        flush_interval_s: float = 1.0,
        batch_rows: int = 512,
        max_queue_rows: int = DEFAULT_MAX_QUEUE_ROWS,
        retention_interval_s: float = 3600.0,
        retention_chunk_rows: int = 5000,
        busy_timeout_s: float = 2.0,
        retry_initial_s: float = 0.5,
        retry_max_s: float = 10.0,
        wall_clock: Callable[[], float] = time.time,
        logger: Any = None,
    ) -> None:
        if max_queue_rows < 1 or batch_rows < 1 or retention_chunk_rows < 1:
            raise ValueError("max_queue_rows, batch_rows and retention_chunk_rows must be >= 1")
        if retention_days is not None and not retention_days > 0:
            raise ValueError(f"retention_days must be > 0 or None, got {retention_days}")
        self.path = Path(path)
        self._meta = dict(meta or {})
        self._busy_timeout_s = busy_timeout_s
        self._conn: sqlite3.Connection | None = open_db(
            self.path, busy_timeout_s=busy_timeout_s, meta=self._meta
        )
        self._retention_s = None if retention_days is None else retention_days * 86400.0
        self._flush_interval_s = flush_interval_s
        self._batch_rows = batch_rows
        self._max_rows = max_queue_rows
        self._retention_interval_s = retention_interval_s
        self._chunk_rows = retention_chunk_rows
        self._retry_initial_s = retry_initial_s
        self._retry_max_s = retry_max_s
        self._wall_clock = wall_clock
        self._log = log if logger is None else logger
        strategy = self._meta.get("strategy")
        self._strategy: str | None = sys.intern(strategy) if strategy else None

        self._cond = threading.Condition()
        # Guarded by _cond.
        self._queue: collections.deque[Record] = collections.deque()
        self._inflight: list[Record] = []  # taken from the queue, not yet committed
        self._accepted = 0
        self._written = 0
        self._batches = 0
        self._dropped = 0
        self._dropping = False
        self._newest_t: float | None = None  # t_utc of the newest row appended
        self._pending_meta: dict[str, str] = {}
        self._flush_waiters = 0
        self._retention_requested = 0
        self._retention_passes = 0
        self._last_pass_deleted = 0
        self._stop = False
        self._abandon = False
        self._dead = False
        self._closed = False
        # Writer thread only.
        now = time.monotonic()
        self._failing_since: float | None = None
        self._retry_delay_s = retry_initial_s
        self._next_try = now
        self._last_write = now
        self._retention_due = now if self._retention_s is not None else math.inf
        self._pass_deleted = 0
        self._dropped_seen = 0
        self._in_overflow = False

        self._thread = threading.Thread(target=self._run, name="telemetry-writer", daemon=True)
        self._thread.start()

    @classmethod
    def from_config(
        cls, config: Config, data_dir: str | Path | None = None, **kwargs: Any
    ) -> TelemetryWriter:
        """The writer of `config`: its database (under `data_dir`, default ``daemon.data_dir``), meta
        entries and retention; `kwargs` go to the constructor."""
        kwargs.setdefault("retention_days", config.telemetry.retention_days)
        return cls(database_path(config, data_dir), meta=config_meta(config), **kwargs)

    # -- the control loop's side: never blocks on disk

    def append(self, row: CycleRow) -> bool:
        """Queue one cycle; False when the row was dropped (queue full, or the writer closed)."""
        record = row.record(self._strategy)
        with self._cond:
            if self._closed or len(self._queue) + len(self._inflight) >= self._max_rows:
                self._dropped += 1
                self._dropping = not self._closed
                return False
            self._queue.append(record)
            self._accepted += 1
            if self._newest_t is None or record[0] > self._newest_t:
                self._newest_t = record[0]
            self._dropping = False
            n = len(self._queue)
            if n == 1 or n >= self._batch_rows:  # the writer sets its deadline, or writes a full batch
                self._cond.notify_all()
        return True

    def set_strategy(self, strategy: str) -> None:
        """The strategy stored with the rows appended from now on, and in ``meta``."""
        self._strategy = sys.intern(strategy)
        self.set_meta({"strategy": strategy})

    def apply_config(self, config: Config) -> None:
        """After a live edit: the new strategy and meta entries (written with the next batch)."""
        self._strategy = sys.intern(config.setpoints.strategy.value)
        self.set_meta(config_meta(config))

    def set_meta(self, entries: Mapping[str, str]) -> None:
        """Update ``meta`` entries; written by the background thread with the next batch."""
        with self._cond:
            self._pending_meta.update(entries)
            self._cond.notify_all()

    @property
    def queue_length(self) -> int:
        """Rows in memory, not yet committed."""
        return len(self._queue) + len(self._inflight)

    @property
    def dropped_rows(self) -> int:
        """Rows dropped because the queue was full, since start."""
        return self._dropped

    @property
    def written_rows(self) -> int:
        """Rows committed since start."""
        return self._written

    @property
    def batches_written(self) -> int:
        """Transactions committed since start (a batch of rows and/or meta entries each)."""
        return self._batches

    @property
    def failing(self) -> bool:
        """True while writes fail (the rows are kept and retried)."""
        return self._failing_since is not None

    # -- blocking calls, for shutdown and tests

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until every row appended so far is committed; False on timeout (the rows stay queued)."""
        with self._cond:
            target = self._accepted
            self._flush_waiters += 1
            self._cond.notify_all()
            try:
                self._cond.wait_for(lambda: self._written >= target or self._dead, timeout_s)
            finally:
                self._flush_waiters -= 1
            return self._written >= target

    def enforce_retention(self, timeout_s: float | None = None) -> int | None:
        """Run a whole retention pass now; the rows it deleted, or None on timeout or when disabled."""
        if self._retention_s is None:
            return None
        with self._cond:
            passes = self._retention_passes
            self._retention_requested += 1
            self._cond.notify_all()
            done = self._cond.wait_for(lambda: self._retention_passes > passes or self._dead, timeout_s)
            return self._last_pass_deleted if done and not self._dead else None

    def close(self, timeout_s: float = 10.0) -> bool:
        """Write what is queued (waiting up to `timeout_s`), stop the thread, close the database.

        True when nothing was lost; otherwise the unwritten rows are logged as lost.
        """
        with self._cond:
            if self._closed:
                return self.queue_length == 0
            self._closed = True
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            with self._cond:
                self._abandon = True
                self._cond.notify_all()
            self._thread.join(self._busy_timeout_s + 1.0)
        lost = self.queue_length
        if lost:
            self._log.error("telemetry closed with rows unwritten", db=str(self.path), lost_rows=lost)
        return lost == 0

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the background thread

    def _run(self) -> None:
        try:
            while self._wait():
                self._work()
        except Exception:
            self._log.exception("telemetry writer stopped on an unexpected error", db=str(self.path))
        finally:
            with self._cond:
                self._dead = True
                self._cond.notify_all()
            if self._conn is not None:
                with contextlib.suppress(sqlite3.Error):
                    self._conn.execute("PRAGMA optimize")
                self._conn.close()
                self._conn = None

    def _wait(self) -> bool:
        """Sleep until there is work; False when the thread should end."""
        with self._cond:
            while True:
                if self._abandon:
                    return False
                pending = bool(self._queue or self._inflight or self._pending_meta)
                if self._stop and not pending:
                    return False
                now = time.monotonic()
                if self._retention_requested and self._retention_due > now and self._failing_since is None:
                    self._retention_due = now
                due = self._due(now, pending)
                if due <= now:
                    return True
                self._cond.wait(due - now)

    def _due(self, now: float, pending: bool) -> float:
        urgent = self._stop or self._flush_waiters > 0
        due = math.inf
        if pending:
            if self._failing_since is not None:
                due = min(self._next_try, now + _MIN_RETRY_GAP_S) if urgent else self._next_try
            elif urgent or len(self._queue) >= self._batch_rows:
                due = now
            else:
                due = self._last_write + self._flush_interval_s
        if self._failing_since is None and not self._stop:
            due = min(due, self._retention_due)
        return due

    def _work(self) -> None:
        with self._cond:
            if not self._inflight and self._queue:
                n = min(len(self._queue), _MAX_BATCH_ROWS)
                self._inflight = [self._queue.popleft() for _ in range(n)]
            batch = self._inflight
            meta = dict(self._pending_meta)
        self._log_overflow()
        now = time.monotonic()
        if batch or meta:
            try:
                self._insert(batch, meta)
            except (sqlite3.Error, OSError, TelemetryError) as exc:
                self._failed(exc, now)
                return
            with self._cond:
                self._inflight = []
                self._written += len(batch)
                self._batches += 1
                for key, value in meta.items():
                    if self._pending_meta.get(key) == value:
                        del self._pending_meta[key]
                self._cond.notify_all()
            self._last_write = now
            self._recovered(now)
        if self._retention_due <= now and not self._stop:
            try:
                self._retention_chunk(now)
            except (sqlite3.Error, OSError, TelemetryError) as exc:
                self._failed(exc, now)
                return
            self._recovered(now)

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            self._conn = open_db(self.path, busy_timeout_s=self._busy_timeout_s, meta=self._meta)
        return self._conn

    def _insert(self, batch: Sequence[Record], meta: Mapping[str, str]) -> None:
        conn = self._connection()
        conn.execute("BEGIN IMMEDIATE")
        try:
            if batch:
                conn.executemany(_INSERT, batch)
            if meta:
                conn.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", meta.items())
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        self._meta.update(meta)

    def _retention_chunk(self, now: float) -> None:
        assert self._retention_s is not None
        with self._cond:
            newest = self._newest_t
        deleted = 0
        cutoff = math.nan
        if newest is not None:  # no row yet: no "now" to measure the age from; nothing is deleted
            cutoff = min(newest, self._wall_clock()) - self._retention_s
            deleted = delete_older_than(self._connection(), cutoff, self._chunk_rows)
        self._pass_deleted += deleted
        if deleted >= self._chunk_rows:
            return  # more to delete: the next chunk after the next batch
        if self._pass_deleted:
            self._log.info("telemetry retention", deleted_rows=self._pass_deleted, before=_iso(cutoff))
        # Without a row yet, look again within a minute rather than in an hour.
        self._retention_due = now + (self._retention_interval_s if newest is not None else
                                     min(self._retention_interval_s, 60.0))  # fmt: skip
        with self._cond:
            self._last_pass_deleted = self._pass_deleted
            self._retention_passes += 1
            self._retention_requested = 0
            self._cond.notify_all()
        self._pass_deleted = 0

    def _failed(self, exc: BaseException, now: float) -> None:
        if self._conn is not None:  # reopen on the next try: the file may have been replaced or removed
            with contextlib.suppress(sqlite3.Error):
                self._conn.close()
            self._conn = None
        if self._failing_since is None:
            self._failing_since = now
            self._retry_delay_s = self._retry_initial_s
            self._log.error(
                "telemetry write failed; rows kept in memory and retried",
                db=str(self.path),
                error=f"{type(exc).__name__}: {exc}",
                queued_rows=self.queue_length,
            )
        else:
            self._retry_delay_s = min(self._retry_delay_s * 2.0, self._retry_max_s)
        self._next_try = now + self._retry_delay_s

    def _recovered(self, now: float) -> None:
        if self._failing_since is None:
            return
        self._log.info(
            "telemetry write recovered",
            db=str(self.path),
            outage_s=round(now - self._failing_since, 3),
            queued_rows=self.queue_length,
        )
        self._failing_since = None

    def _log_overflow(self) -> None:
        dropped = self._dropped
        if dropped > self._dropped_seen:
            self._dropped_seen = dropped
            if not self._in_overflow:
                self._in_overflow = True
                self._log.error(
                    "telemetry queue full; dropping rows", db=str(self.path), max_queue_rows=self._max_rows
                )
        elif self._in_overflow and not self._dropping:
            self._in_overflow = False
            self._log.warning(
                "telemetry queue accepts rows again", db=str(self.path), dropped_rows_total=dropped
            )


class TelemetrySink:
    """The control loop's `Sink` (``cycle(record, decision, overran)``) over a `TelemetryWriter`.

    Only queues the row: the disk is written by the writer's thread, and a failing disk never raises here.
    `shadow` marks every row as a shadow run's (the command was not sent).
    """

    def __init__(self, writer: TelemetryWriter, *, shadow: bool = False) -> None:
        self.writer = writer
        self.shadow = shadow

    def cycle(self, record: CycleRecord, decision: Decision, overran: bool) -> None:
        self.writer.append(CycleRow.from_cycle(record, overrun=overran, shadow=self.shadow))


# ----------------------------------------------------------------------------------------------- reader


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
        missing = (_ADDED_COLUMNS.keys() - _table_columns(conn)) & set(wanted)  # a file made before them
        out: dict[str, npt.NDArray[Any]] = {}
        for c in wanted:
            if c in _REAL_COLUMNS:
                out[c] = np.full(n, np.nan)
            elif c in _FLAG_COLUMNS:
                out[c] = np.zeros(n, dtype=np.bool_)
            else:
                out[c] = np.empty(n, dtype=object)
        interned: dict[str, str] = {}
        stored = [c for c in wanted if c not in missing]  # the missing ones keep their default (0, False)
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
                    if c in _REAL_COLUMNS:
                        out[c][i : i + k] = np.array(values, dtype=np.float64)
                    elif c in _FLAG_COLUMNS:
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


# ------------------------------------------------------------------------------------------ the KPI CLI

GAP_MIN_S: Final = 10.0  # a step longer than this (and than 3 nominal periods) is a gap in the record


def step_durations(
    t_utc: npt.ArrayLike, nominal_s: float | None = None
) -> tuple[FloatArray, BoolArray, float]:
    """Per-row durations for integrating telemetry, and where the record has gaps.

    Parameters
    ----------
    t_utc : array_like
        Cycle start times [s UTC], ascending.
    nominal_s : float, optional
        The control period [s]; default: the median time difference (rounded to 1 ms), or 2 s for one row.

    Returns
    -------
    (dt_s, gap, nominal_s)
        ``dt_s`` [s]: the time to the next row; at a gap (a difference above ``max(3 x nominal, 10 s)``:
        the daemon was stopped or stalled) and for the last row, one nominal period, because what
        happened in between is not known. ``gap`` (bool): True at the rows followed by a gap.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    diffs = np.diff(t)
    if nominal_s is None:
        nominal_s = round(float(np.median(diffs)), 3) if diffs.size else 2.0
        if not nominal_s > 0:
            nominal_s = 2.0
    gap_s = max(3.0 * nominal_s, GAP_MIN_S)
    dt_s = np.full(t.size, nominal_s)
    gap = np.zeros(t.size, dtype=np.bool_)
    if diffs.size:
        gap[:-1] = diffs > gap_s
        dt_s[:-1] = np.where(gap[:-1], nominal_s, diffs)
    return dt_s, gap, nominal_s


STEP_TOLERANCE: Final = 0.25  # a step this far (relative) from the period is not a regular step


def ramp_segments(t_utc: npt.ArrayLike, nominal_s: float) -> list[tuple[int, int, float]]:
    """Row ranges of regular steps, over which ramp rates can be computed, and their step [s].

    Parameters
    ----------
    t_utc : array_like
        Cycle start times [s UTC], ascending.
    nominal_s : float
        The control period [s] (`step_durations`).

    Returns
    -------
    list of (lo, hi, dt_s)
        Rows ``lo:hi`` whose consecutive steps are all within `STEP_TOLERANCE` of ``dt_s``. Steps near
        the nominal period form segments with ``dt_s = nominal_s``; a run of two or more other, mutually
        consistent steps (the period was edited live) forms a segment with its own median step. Gaps and
        isolated irregular steps (an overrun that skipped a slot) belong to no segment: a ramp rate is
        never computed across them. Adjacent segments share their boundary row, so each step is in at
        most one segment.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    diffs = np.diff(t)
    if diffs.size == 0:
        return []
    gap_s = max(3.0 * nominal_s, GAP_MIN_S)
    kind = np.where(np.abs(diffs - nominal_s) <= STEP_TOLERANCE * nominal_s, 0, 1)
    kind[diffs > gap_s] = 2
    starts = [0, *(np.flatnonzero(np.diff(kind)) + 1).tolist()]
    ends = [*starts[1:], diffs.size]
    out: list[tuple[int, int, float]] = []
    for lo, hi in zip(starts, ends, strict=True):  # steps lo .. hi-1 cover rows lo .. hi
        k = int(kind[lo])
        if k == 0:
            out.append((lo, hi + 1, nominal_s))
        elif k == 1 and hi - lo >= 2:
            run = diffs[lo:hi]
            median = float(np.median(run))
            if median > 0 and np.all(np.abs(run - median) <= STEP_TOLERANCE * median):
                out.append((lo, hi + 1, round(median, 3)))
    return out


def _parse_time(text: str | None, name: str) -> float | None:
    """An ISO 8601 date or date-time as UTC seconds; without an offset it is UTC."""
    return None if not text else parse_instant(text, name).timestamp()


def _meta_float(meta: Mapping[str, str], key: str) -> float | None:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        return None


def _available(data: Mapping[str, npt.NDArray[Any]], column: str, limit_w: float | None) -> npt.NDArray[Any]:
    """An available-power column [W]; a row without it counts the configured inverter limit (or no limit)."""
    if column not in data:
        return np.full(len(data["t_utc"]), np.inf if limit_w is None else limit_w)
    a = np.asarray(data[column], dtype=np.float64)
    return np.where(np.isfinite(a), a, np.inf if limit_w is None else limit_w)


def telemetry_kpis(
    data: Mapping[str, npt.NDArray[Any]],
    meta: Mapping[str, str],
    *,
    definition: str = "paper",
) -> dict[str, Any]:
    """The paper's KPIs over telemetry rows, with the KPI and ramp code of the offline simulator.

    Parameters
    ----------
    data : mapping
        `read_cycles` output (at least t_utc, pv_w, load_w, grid_w, battery_w, soc, mode, ramp_controlled;
        p_charge_avail_w and p_discharge_avail_w when present).
    meta : mapping
        The database's ``meta``: ``nameplate_w`` and ``ramp_limit_pct_per_min`` for the ramp counts
        (defaults of the reference site when absent), ``capacity_wh`` for the losses.
    definition : str
        Ramp-violation definition (`controller.ramps`).

    Returns
    -------
    dict
        `controller.kpi.compute_kpis` output plus ``"meta"``: the window, rows, nominal step, gaps,
        strategies seen, SOC at both ends. The energies integrate the measured battery power over each
        row's own duration (a gap counts one nominal period); ramps are counted within the segments of
        regular steps only (`ramp_segments`), each with its own step.
    """
    from config.schema import Config
    from controller import ramps
    from controller.kpi import compute_kpis

    t = np.asarray(data["t_utc"], dtype=np.float64)
    if t.size == 0:
        raise ValueError("no cycles")
    defaults = Config()
    nameplate = _meta_float(meta, "nameplate_w") or defaults.site.pv.nameplate_w
    limit = _meta_float(meta, "ramp_limit_pct_per_min") or defaults.setpoints.ramp_limit_pct_per_min
    dt_s, gap, nominal = step_durations(t, None if t.size > 1 else _meta_float(meta, "control_period_s"))

    pv, load, bat = data["pv_w"], data["load_w"], data["battery_w"]
    grid = np.asarray(data["grid_w"], dtype=np.float64)
    charge_avail = _available(data, "p_charge_avail_w", _meta_float(meta, "charge_power_max_w"))
    discharge_avail = _available(data, "p_discharge_avail_w", _meta_float(meta, "discharge_power_max_w"))
    controlled = np.asarray(data["ramp_controlled"], dtype=np.bool_)
    standby = _meta_float(meta, "standby_w") or 0.0

    def segment(lo: int, hi: int, step_s: float) -> ramps.RampCounts:
        part = slice(lo, hi)
        return ramps.count_ramps(
            pv[part],
            step_s,
            nameplate,
            limit,
            definition=definition,
            window_s=ramps.DEFAULT_WINDOW_S,
            grid_w=grid[part],
            battery_w=bat[part],
            load_w=load[part],
            charge_avail_w=charge_avail[part],
            discharge_avail_w=discharge_avail[part],
            standby_w=standby,
            ramp_controlled=controlled[part],
        )

    counts = segment(0, 0, nominal)  # no rows, nothing counted: the sum's start
    for lo, hi, seg_dt in ramp_segments(t, nominal):
        counts += segment(lo, hi, seg_dt)
    soc = np.asarray(data["soc"], dtype=np.float64)
    finite = np.flatnonzero(np.isfinite(soc))
    soc_start = float(soc[finite[0]]) if finite.size else None
    soc_end = float(soc[finite[-1]]) if finite.size else None
    capacity = _meta_float(meta, "capacity_wh")
    stored = None
    if soc_start is not None and soc_end is not None and capacity is not None:
        stored = (soc_end - soc_start) * capacity
    result = compute_kpis(pv, load, bat, dt_s, ramps=counts, stored_energy_change_wh=stored)
    strategies = sorted({str(s) for s in data.get("strategy", np.array([], dtype=object)) if s})
    gap_rows = np.flatnonzero(gap)
    result["meta"] = {
        "source": "telemetry",
        "from_utc": _iso(float(t[0])),
        "to_utc": _iso(float(t[-1] + dt_s[-1])),
        "rows": int(t.size),
        "dt_nominal_s": nominal,
        "gaps": int(gap_rows.size),
        "gap_s": float(np.sum(t[gap_rows + 1] - t[gap_rows])) if gap_rows.size else 0.0,
        "strategies": strategies,
        "site": meta.get("site"),
        "soc_start": soc_start,
        "soc_end": soc_end,
        "stored_energy_change_wh": stored,
    }
    return result


_KPI_LABELS: Final = {
    "SCR": "self-consumption ratio",
    "SSR": "self-sufficiency ratio",
    "GRF": "grid relative flow",
    "BCR": "battery charge ratio",
    "EG": "import share of grid exchange",
    "FGU": "from grid / load",
    "TGU": "to grid / load",
    "FBU": "from battery / load",
    "TBU": "to battery / load",
    "CRR": "controlled ramps ratio: raw-PV violations the grid exchange did not see",
    "CRR_commanded": "the paper's CRR: raw-PV violations the core commanded away",
}


def format_kpis(result: Mapping[str, Any], db: str) -> str:
    """The terminal table of `telemetry_kpis`."""
    from controller.kpi import KPI_NAMES

    m = result["meta"]
    e = result["energy_wh"]
    r = result.get("ramps") or {}
    lines = [
        f"telemetry {db}: {m['from_utc']} .. {m['to_utc']} (UTC)",
        f"rows {m['rows']} (with a missing value {e['steps_missing']}), step {m['dt_nominal_s']:g} s, "
        f"gaps {m['gaps']} ({m['gap_s']:.0f} s without records), "
        f"strategy {', '.join(m['strategies']) or 'n/a'}",
        "",
        f"{'KPI':<5}{'[%]':>9}  ",
    ]
    for name in (*KPI_NAMES, "CRR_commanded"):
        value = result.get(name)
        shown = "n/a" if value is None else f"{100.0 * float(value):.2f}"
        lines.append(f"{name:<5}{shown:>9}  {_KPI_LABELS.get(name, '')}")
    lines.append("")
    energies = ("E_load", "E_pv", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery")
    lines.append(
        "energy [kWh]  " + "  ".join(f"{k.removeprefix('E_')} {e[k] / 1000.0:.3f}" for k in energies)
    )
    losses = e.get("losses_wh")
    err = e.get("balance_error")
    lines.append(
        f"battery losses {'n/a' if losses is None else f'{losses / 1000.0:.3f} kWh'}, balance error "
        f"{'n/a' if err is None else f'{100.0 * err:.2g} %'}"
    )
    if r:
        lines.append(
            f"ramps ({r['definition']}: {r['description']}; limit {r['limit_pct_per_min']:g} %/min of "
            f"{r['nameplate_w']:g} W, in {r['unit']}): raw PV {r['original']}, metered grid exchange "
            f"{r['grid_violations']}, PV + battery {r['output_violations']}; of the raw PV violations "
            f"{r['controlled']} not seen at the grid, {r['infeasible']} beyond the battery's power, "
            f"{r['commanded']} commanded away"
        )
    if len(m["strategies"]) > 1:
        lines.append(f"note: the window spans several strategies ({', '.join(m['strategies'])})")
    return "\n".join(lines)


def run_kpi_cli(db_path: str, from_iso: str | None, to_iso: str | None, *, definition: str = "paper") -> int:
    """`vrfb-ems kpi --db FILE [--from ISO] [--to ISO]`: the paper's KPIs over a telemetry window.

    Prints the result as one JSON line on stdout (the kpis.json entry form of the simulator: the same
    `controller.kpi.compute_kpis` and `controller.ramps.count_ramps`), and a readable table on stderr.
    ``--from`` / ``--to`` are ISO 8601 dates or date-times, UTC unless they carry an offset; the window
    is ``from <= t_utc < to``. Returns 0, or 2 with one line on stderr: missing or unreadable database,
    bad time, empty window.
    """
    try:
        start = _parse_time(from_iso, "--from")
        end = _parse_time(to_iso, "--to")
    except ValueError as exc:
        return _kpi_error(str(exc))
    if start is not None and end is not None and not start < end:
        return _kpi_error(f"--from ({from_iso}) must be before --to ({to_iso})")
    needed = (
        "pv_w", "load_w", "grid_w", "battery_w", "soc", "mode", "ramp_controlled", "strategy",
        "p_charge_avail_w", "p_discharge_avail_w",
    )  # fmt: skip
    try:
        meta = read_meta(db_path)
        data = read_cycles(db_path, start, end, columns=needed)
    except TelemetryError as exc:
        return _kpi_error(str(exc))
    if data["t_utc"].size == 0:
        window = f" between {from_iso or 'the start'} and {to_iso or 'the end'}" if start or end else ""
        return _kpi_error(f"{db_path}: no cycles{window}")
    try:
        result = telemetry_kpis(data, meta, definition=definition)
    except ValueError as exc:
        return _kpi_error(str(exc))
    result["meta"]["db"] = str(db_path)
    print(format_kpis(result, str(db_path)), file=sys.stderr)
    print(json.dumps(result, allow_nan=False, ensure_ascii=False, separators=(",", ":")))
    return 0


def _kpi_error(message: str) -> int:
    print(f"vrfb-ems kpi: {message}", file=sys.stderr)
    return 2
