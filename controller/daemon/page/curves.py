"""Today's curves for the live page, from the telemetry database, downsampled in SQLite (I/O, threads).

A day of 2 s rows is 43,200 rows; the page gets at most `MAX_POINTS` buckets of it (2 minutes each at
2 s): the mean, minimum and maximum of each series, the raw-PV and grid ramp violations (the grid's cycle
to cycle, and over any 60 s: against the row nearest 60 s earlier, as `controller.ramps.SlidingWatch`
compares) and whether the night charge ran. SQLite aggregates the rows (the GIL is released while it
steps), so a request costs the control loop almost nothing; completed buckets are cached and only the
newest ones are read again, so a page polling every few seconds reads a few rows per request. One
request at a time reads the database (the others wait for its result, `READ_TIMEOUT_S` at most) over a
read-only connection: telemetry in WAL mode never blocks the writer for a reader.
"""

from __future__ import annotations

import datetime as dt
import math
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from config.schema import Config
from controller.core import GAP_PERIODS
from controller.daemon.forecast.nights import night_window
from controller.ramps import DEFAULT_WINDOW_S
from controller.ramps.watch import TIME_TOLERANCE
from controller.timeutil import iso_utc, local_instant

MAX_POINTS: Final = 720  # buckets a day at most: 2 min at a 2 s period
READ_TIMEOUT_S: Final = 5.0  # a request waits this long for another one's read, then answers 503
REFRESH_ALL_S: Final = 300.0  # every bucket is read again this often (rows written late, a retention pass)
_COLUMNS: Final = (
    "rows", "soc", "soc_min", "soc_max", "pv", "pv_min", "pv_max", "delivered", "grid", "grid_min",
    "grid_max", "battery", "pv_ramps", "grid_ramps", "grid_sliding", "night_charge", "faulty",
)  # fmt: skip
_ROUND: Final = {"soc": 4, "soc_min": 4, "soc_max": 4}  # the powers to whole watts

# The rows from :lo on (a few earlier ones too, for the grid's slope to the previous row; and the row
# nearest 60 s earlier, within a quarter period, for the sliding window), per bucket.
_EARLIER: Final = """(SELECT v FROM (SELECT c.{column} AS v, MIN(ABS(c.t_utc - (o.t_utc - :window_s)))
     FROM cycles c WHERE c.t_utc BETWEEN o.t_utc - :window_s - :tol_s AND o.t_utc - :window_s + :tol_s))"""
_SQL: Final = f"""
WITH w AS (
    SELECT t_utc, soc, pv_w, grid_w, battery_w, mode, faults, ramp_violation,
           LAG(grid_w) OVER (ORDER BY t_utc) AS grid_prev, LAG(t_utc) OVER (ORDER BY t_utc) AS t_prev
    FROM cycles WHERE t_utc >= :lo - :lead_s AND t_utc < :hi
), s AS (
    SELECT o.*, {_EARLIER.format(column="grid_w")} AS grid_window,
           {_EARLIER.format(column="t_utc")} AS t_window
    FROM w AS o WHERE o.t_utc >= :lo
)
SELECT CAST((t_utc - :day0) / :bucket_s AS INTEGER) AS b,
       COUNT(*), AVG(soc), MIN(soc), MAX(soc), AVG(pv_w), MIN(pv_w), MAX(pv_w), AVG(pv_w + battery_w),
       AVG(grid_w), MIN(grid_w), MAX(grid_w), AVG(battery_w), SUM(ramp_violation),
       SUM(CASE WHEN grid_prev IS NOT NULL AND grid_w IS NOT NULL AND t_utc - t_prev > 0
                     AND t_utc - t_prev <= :max_step_s
                     AND ABS(grid_w - grid_prev) * 6000.0 / (:nameplate_w * (t_utc - t_prev)) >= :limit
                THEN 1 ELSE 0 END),
       SUM(CASE WHEN grid_window IS NOT NULL AND grid_w IS NOT NULL
                     AND ABS(grid_w - grid_window) * 6000.0 / (:nameplate_w * (t_utc - t_window)) >= :limit
                THEN 1 ELSE 0 END),
       MAX(mode = 'night-charge'), SUM(faults != '')
FROM s GROUP BY b ORDER BY b
"""


class CurvesBusy(RuntimeError):
    """Another request has been reading the database for longer than `READ_TIMEOUT_S`."""


@dataclass
class _Day:
    """The cached buckets of one local day."""

    date: dt.date
    day0: float  # local midnight [s UTC]
    day1: float  # the next local midnight [s UTC]
    bucket_s: float
    buckets: dict[int, tuple[Any, ...]]
    read_all_at: float  # monotonic time of the last full read


class DayCurves:
    """The day's downsampled curves from the telemetry file `db`, for `/api/today`.

    Parameters
    ----------
    db : str or Path
        The telemetry database (read-only here).
    config : Config
        The site's time zone, the SOC window, the ramp limit, the night-charge times (`apply_config`
        takes a live edit).
    monotonic : callable
        Monotonic seconds (injectable for tests).
    """

    def __init__(
        self, db: str | Path, config: Config, monotonic: Callable[[], float] = time.monotonic
    ) -> None:
        self.db = Path(db)
        self._config = config
        self._monotonic = monotonic
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._day: _Day | None = None
        self.reads = 0  # database reads done (a test checks that polling reads incrementally)

    def apply_config(self, config: Config) -> None:
        self._config = config

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def today(self, now_utc: float) -> dict[str, Any]:
        """The curves of the local day that contains `now_utc` (the loop's clock: a simulated day under
        the HIL clocks), up to `now_utc`; raises CurvesBusy when another read takes too long."""
        cfg = self._config
        tz = cfg.site.tz
        date = dt.datetime.fromtimestamp(now_utc, dt.UTC).astimezone(tz).date()
        if not self._lock.acquire(timeout=READ_TIMEOUT_S):
            raise CurvesBusy("the telemetry is busy: try again")
        day: _Day | None
        error: str | None = None
        try:
            day = self._refresh(date, now_utc)
        except (sqlite3.Error, OSError) as exc:
            self._drop_connection()
            day, error = self._day, f"cannot read the telemetry: {exc}"
        finally:
            self._lock.release()
        return self._document(date, day, error)

    # -- reading

    def _refresh(self, date: dt.date, now_utc: float) -> _Day:
        cfg = self._config
        tz = cfg.site.tz
        period = cfg.setpoints.control_period_s
        day = self._day
        now = self._monotonic()
        if day is None or day.date != date or now - day.read_all_at >= REFRESH_ALL_S:
            day0 = local_instant(date, dt.time(0), tz).timestamp()
            day1 = local_instant(date + dt.timedelta(days=1), dt.time(0), tz).timestamp()
            bucket_s = max(period, (day1 - day0) / MAX_POINTS)
            day = _Day(date, day0, day1, bucket_s, {}, now)
            lo = day0
        else:
            last = max(day.buckets, default=None)
            lo = day.day0 if last is None else day.day0 + (last - 1) * day.bucket_s  # the last two again
            lo = max(lo, day.day0)
        params = {
            "lo": lo,
            "hi": min(day.day1, now_utc + period),
            "lead_s": GAP_PERIODS * period,
            "day0": day.day0,
            "bucket_s": day.bucket_s,
            "max_step_s": GAP_PERIODS * period,
            "nameplate_w": cfg.site.pv.nameplate_w,
            "limit": cfg.setpoints.ramp_limit_pct_per_min,
            "window_s": DEFAULT_WINDOW_S,
            "tol_s": TIME_TOLERANCE * period,
        }
        rows = self._connection().execute(_SQL, params).fetchall()
        self.reads += 1
        first = math.floor(round((lo - day.day0) / day.bucket_s, 9))
        for b in [b for b in day.buckets if b >= first]:
            del day.buckets[b]
        for row in rows:  # rounded once, here: an answer is then a transposition of the cached buckets
            values = zip(_COLUMNS, row[1:], strict=True)
            day.buckets[int(row[0])] = tuple(_rounded(v, _ROUND.get(c, 0)) for c, v in values)
        self._day = day
        return day

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            if not self.db.is_file():
                raise OSError(f"no telemetry database at {self.db} yet")
            conn = sqlite3.connect(f"{self.db.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
            conn.execute("PRAGMA query_only = ON")
            self._conn = conn
        return self._conn

    def _drop_connection(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    # -- the answer

    def _document(self, date: dt.date, day: _Day | None, error: str | None) -> dict[str, Any]:
        cfg = self._config
        bat, sp = cfg.battery, cfg.setpoints
        rc, nc = sp.ramp_control, sp.night_charge
        tz = cfg.site.tz
        doc: dict[str, Any] = {
            "day": date.isoformat(),
            "timezone": cfg.site.timezone,
            "soc_window": [bat.soc_min, bat.soc_max],
            "soc_reserve": rc.soc_reserve if rc.method == "limiter" else None,
            "night_target_soc": nc.target_soc,
            "nameplate_w": cfg.site.pv.nameplate_w,
            "ramp_limit_pct_per_min": sp.ramp_limit_pct_per_min,
            "error": error,
        }
        if day is None or day.date != date:
            day0 = local_instant(date, dt.time(0), tz).timestamp()
            day1 = local_instant(date + dt.timedelta(days=1), dt.time(0), tz).timestamp()
            doc.update(from_utc=day0, to_utc=day1, bucket_s=None, t=[], **{c: [] for c in _COLUMNS})
            doc["night_windows"] = _night_windows(cfg, date, day0, day1)
            return doc
        order = sorted(day.buckets)
        doc.update(
            from_utc=day.day0,
            to_utc=day.day1,
            from_iso=iso_utc(day.day0, "seconds"),
            bucket_s=day.bucket_s,
            t=[round(day.day0 + b * day.bucket_s, 3) for b in order],
            night_windows=_night_windows(cfg, date, day.day0, day.day1),
        )
        columns = list(zip(*(day.buckets[b] for b in order), strict=True)) or [()] * len(_COLUMNS)
        for name, values in zip(_COLUMNS, columns, strict=True):
            doc[name] = list(values)
        return doc


def _rounded(value: Any, digits: int) -> float | int | None:
    if value is None:
        return None
    x = float(value)
    if not math.isfinite(x):
        return None
    return round(x, digits) if digits else round(x)


def _night_windows(cfg: Config, date: dt.date, day0: float, day1: float) -> list[list[float]]:
    """The night-charge windows [start, end] (s UTC) that overlap the day, clipped to it."""
    nc, tz = cfg.setpoints.night_charge, cfg.site.tz
    out = []
    for days in (-1, 0):
        w = night_window(date + dt.timedelta(days=days), nc, tz)
        start, end = max(w.start.timestamp(), day0), min(w.end.timestamp(), day1)
        if start < end:
            out.append([start, end])
    return out
