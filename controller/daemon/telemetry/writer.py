"""The telemetry writer: a bounded queue the control loop appends to without ever blocking on the disk, and
a background thread that inserts it in batches (threading).

A write that fails (disk full, a locked or read-only file, the file removed) keeps the rows queued and is
retried with backoff; the fault is logged once when it starts and once on recovery. Rows that arrive while
the queue is full are counted as dropped (logged once per episode, exposed as a metric). Rows older than
the retention are deleted in small chunks, once at start and then hourly, between the inserts.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import sqlite3
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import structlog

from controller.daemon.record import CycleRecord
from controller.daemon.telemetry.db import (
    TelemetryCorrupt,
    TelemetryError,
    database_path,
    delete_older_than,
    move_aside,
    open_db,
)
from controller.daemon.telemetry.schema import INSERT, Row, config_meta, row
from controller.timeutil import iso_utc

if TYPE_CHECKING:
    from config.schema import Config
    from controller.decision import Decision

log = structlog.get_logger("vrfb_ems.telemetry")

DEFAULT_MAX_QUEUE_ROWS: Final = 200_000  # about 350 B a row in memory: 70 MB, 4.6 days of rows at 2 s
_MAX_BATCH_ROWS: Final = 10_000  # rows in one transaction
_MIN_RETRY_GAP_S: Final = 0.05  # between retries while a flush or close waits


class TelemetryWriter:
    """Queue cycle rows from the control loop and write them to SQLite from a background thread.

    Parameters
    ----------
    path : str or Path
        The SQLite file; its folder is created. Opened (and the schema created) in the constructor, so a
        path that cannot work fails at start, raising `TelemetryError` (unless `must_open` is False). A
        file that is not an SQLite database, or is malformed, is moved aside (`move_aside`, logged) and a
        new one started.
    must_open : bool
        False: a database that cannot be opened at start (a full or read-only disk) does not raise; the
        writer starts failing, keeps the rows in memory and retries as after a failed write (the
        daemon: control never waits for its telemetry).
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
        must_open: bool = True,
    ) -> None:
        if max_queue_rows < 1 or batch_rows < 1 or retention_chunk_rows < 1:
            raise ValueError("max_queue_rows, batch_rows and retention_chunk_rows must be >= 1")
        if retention_days is not None and not retention_days > 0:
            raise ValueError(f"retention_days must be > 0 or None, got {retention_days}")
        self.path = Path(path)
        self._meta = dict(meta or {})
        self._busy_timeout_s = busy_timeout_s
        self._log = log if logger is None else logger
        self._conn: sqlite3.Connection | None = None
        start_error: TelemetryError | None = None
        try:
            self._conn = self._open()
        except TelemetryError as exc:
            if must_open:
                raise
            start_error = exc
        self._retention_s = None if retention_days is None else retention_days * 86400.0
        self._flush_interval_s = flush_interval_s
        self._batch_rows = batch_rows
        self._max_rows = max_queue_rows
        self._retention_interval_s = retention_interval_s
        self._chunk_rows = retention_chunk_rows
        self._retry_initial_s = retry_initial_s
        self._retry_max_s = retry_max_s
        self._wall_clock = wall_clock
        strategy = self._meta.get("strategy")
        self._strategy: str | None = sys.intern(strategy) if strategy else None

        self._cond = threading.Condition()
        # Guarded by _cond.
        self._queue: collections.deque[Row] = collections.deque()
        self._inflight: list[Row] = []  # taken from the queue, not yet committed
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
        self.failure: str | None = None  # why writes fail, while they do
        if start_error is not None:
            self._failed(start_error, now)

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

    def append(self, cycle: CycleRecord) -> bool:
        """Queue one cycle; False when the row was dropped (queue full, or the writer closed)."""
        record = row(cycle, self._strategy)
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
                self._cond.wait(None if math.isinf(due) else due - now)  # inf: until notified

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
            self._conn = self._open()
        return self._conn

    def _open(self) -> sqlite3.Connection:
        try:
            return open_db(self.path, busy_timeout_s=self._busy_timeout_s, meta=self._meta)
        except TelemetryCorrupt as exc:
            aside = move_aside(self.path)
            self._log.error("telemetry database unusable; moved aside and started anew", db=str(self.path),
                            moved_to=str(aside), error=str(exc))  # fmt: skip
            return open_db(self.path, busy_timeout_s=self._busy_timeout_s, meta=self._meta)

    def _insert(self, batch: Sequence[Row], meta: Mapping[str, str]) -> None:
        conn = self._connection()
        conn.execute("BEGIN IMMEDIATE")
        try:
            if batch:
                conn.executemany(INSERT, batch)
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
            self._log.info("telemetry retention", deleted_rows=self._pass_deleted, before=iso_utc(cutoff))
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
        self.failure = f"{type(exc).__name__}: {exc}"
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
        self.failure = None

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
    """The control loop's `Sink` (``cycle(record, decision)``) over a `TelemetryWriter`.

    Only queues the row: the disk is written by the writer's thread, and a failing disk never raises here.
    `shadow` marks every row as a shadow run's (`vrfb-ems run --shadow`: the command was not sent).
    """

    def __init__(self, writer: TelemetryWriter, *, shadow: bool = False) -> None:
        self.writer = writer
        self.shadow = shadow

    def cycle(self, record: CycleRecord, decision: Decision) -> None:
        self.writer.append(dataclasses.replace(record, shadow=True) if self.shadow else record)
