"""Watching a HIL run while it goes: the daemon's telemetry read as it grows (read-only, a few rows at a
time), for the progress line and to stop a run that can no longer pass.

A run stops early, failed, when the daemon

- has spent more cycles in fallback (before the first scheduled fault) than a passing run may
  (`compare.fallback_allowed` of the whole run): the verdict could only be FAIL; or
- has not left fallback for `STUCK_S` seconds of wall time (and at least `compare.FALLBACK_MAX_CYCLES`
  cycles): no device answers, and on the stepped clock each such cycle waits out the devices' timeouts,
  so the run would otherwise take hours.
"""

from __future__ import annotations

import contextlib
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path

from simulator.hil.compare import FALLBACK_MAX_CYCLES, fallback_allowed, faults_text

STUCK_S = 30.0


@dataclass
class Progress:
    """What the telemetry says so far."""

    rows: int = 0
    fallback_judged: int = 0
    t_utc: float | None = None  # the latest cycle
    mode: str = ""
    faults: str = ""
    fallback_run: int = 0  # cycles in fallback in a row, up to the latest
    fallback_since_wall: float | None = None  # wall time (monotonic) the current run of fallback began
    faults_seen: dict[str, int] = field(default_factory=dict)


class RunWatch:
    """The telemetry of a running daemon, polled: `poll()` reads the rows added since the last call."""

    def __init__(self, db: Path, expected_cycles: int, judged_until_utc: float | None) -> None:
        self.db = db
        self.expected_cycles = expected_cycles
        self.judged_until_utc = judged_until_utc
        self.progress = Progress()
        self._last_id = 0
        self._conn: sqlite3.Connection | None = None

    def poll(self) -> Progress:
        p = self.progress
        conn = self._connect()
        if conn is None:
            return p
        try:
            rows = conn.execute(
                "SELECT id, t_utc, mode, faults FROM cycles WHERE id > ? ORDER BY id LIMIT 20000",
                (self._last_id,),
            ).fetchall()
        except sqlite3.Error:  # not made yet, or busy: the next poll reads it
            return p
        now = time.monotonic()
        for row_id, t_utc, mode, faults in rows:
            self._last_id = row_id
            p.rows += 1
            p.t_utc, p.mode, p.faults = float(t_utc), str(mode or ""), str(faults or "")
            if p.mode == "fallback":
                p.fallback_run += 1
                if p.fallback_since_wall is None:
                    p.fallback_since_wall = now
                if self.judged_until_utc is None or p.t_utc < self.judged_until_utc:
                    p.fallback_judged += 1
                for name in p.faults.split(","):
                    if name:
                        p.faults_seen[name] = p.faults_seen.get(name, 0) + 1
            else:
                p.fallback_run, p.fallback_since_wall = 0, None
        return p

    def hopeless(self) -> str | None:
        """Why the run can no longer pass; None while it can."""
        p = self.progress
        allowed = fallback_allowed(self.expected_cycles)
        if p.fallback_judged > allowed:
            return (
                f"the daemon was in fallback for {p.fallback_judged} cycles, more than the {allowed} a "
                f"passing run of {self.expected_cycles} cycles may have ({faults_text(p.faults_seen)})"
            )
        if p.fallback_since_wall is None or p.fallback_run < FALLBACK_MAX_CYCLES:
            return None
        stuck = time.monotonic() - p.fallback_since_wall
        if stuck >= STUCK_S and self._judged_now():
            seen = faults_text(p.faults_seen)
            return f"the daemon has not left fallback for {stuck:.0f} s ({p.fallback_run} cycles; {seen})"
        return None

    def _judged_now(self) -> bool:
        p = self.progress
        return self.judged_until_utc is None or (p.t_utc is not None and p.t_utc < self.judged_until_utc)

    def _connect(self) -> sqlite3.Connection | None:
        if self._conn is None and self.db.is_file():
            with contextlib.suppress(sqlite3.Error):
                self._conn = sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=0.5)
        return self._conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
