"""The strict CSV reader of the profiles.

A header row, a timestamp column (auto-detected by name, else the first column; ISO 8601 with or without
a UTC offset, naive ones read as UTC or in `tz`, or Unix seconds), steps from 1 s to 15 min, possibly
irregular. Bad input raises `ProfileError` with a one-line reason that names the file and the offending
line. pandas is imported only when a file is read.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from simulator.profiles.base import (
    MAX_GAP_S,
    MAX_NAN_RUN_S,
    MAX_STEP_S,
    MIN_STEP_S,
    STEP_JITTER_S,
    T_MAX_UTC,
    T_MIN_UTC,
    YEAR_MAX,
    YEAR_MIN,
    ProfileError,
    iso,
    listed,
    quoted,
)

if TYPE_CHECKING:
    import pandas as pd


FloatArray = NDArray[np.float64]
PathLike = str | Path


_TIME_NAMES = (
    "timestamp",
    "timestamp_utc",
    "t_utc",
    "time",
    "time_utc",
    "datetime",
    "datetime_utc",
    "date_time",
    "utc",
    "date",
)
_MISSING = frozenset({"", "nan", "na", "n/a", "null", "none"})
_OFFSET_RE = r"\d{2}:\d{2}(?::\d{2}(?:[.,]\d+)?)?\s*(?:[zZ]|[+-]\d{2}(?::?\d{2})?)$"
_NUMBER_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _line(row: int) -> int:
    """The 1-based file line of data row `row` (the header is line 1)."""
    return row + 2


@dataclass
class _Csv:
    """A CSV file whose structure and timestamps passed the checks; columns are parsed on demand."""

    name: str
    frame: pd.DataFrame
    time_column: str
    t_utc: FloatArray
    step_s: float  # median step

    @property
    def value_columns(self) -> list[str]:
        return [c for c in self.frame.columns if c != self.time_column]

    def find(self, wanted: str) -> str | None:
        """The column named `wanted`, exactly or else ignoring case."""
        if wanted in self.frame.columns:
            return wanted
        lower = [c for c in self.frame.columns if c.lower() == wanted.lower()]
        return lower[0] if len(lower) == 1 else None

    def require(self, wanted: str) -> str:
        found = self.find(wanted)
        if found is None or found == self.time_column:
            raise ProfileError(
                f"{self.name}: no column {quoted(wanted)}; columns found: {listed(self.frame.columns)}"
            )
        return found

    def pick(self, wanted: str | None, candidates: Sequence[str], what: str) -> str:
        """`wanted`, else the only value column, else the first of `candidates` present."""
        if wanted is not None:
            return self.require(wanted)
        if len(self.value_columns) == 1:
            return self.value_columns[0]
        for name in candidates:
            found = self.find(name)
            if found is not None and found != self.time_column:
                return found
        raise ProfileError(
            f"{self.name}: cannot tell which column holds the {what}; name it "
            f"(columns found: {listed(self.frame.columns)})"
        )

    def values(self, column: str, *, max_nan_run_s: float, required: bool = True) -> FloatArray:
        """Parse one value column: missing values become NaN, short NaN runs are interpolated.

        A NaN run is measured as the time between the valid samples on either side of it (or the file's
        first or last timestamp). In a required column a run longer than `max_nan_run_s` is an error; in
        an optional one it is left NaN.
        """
        raw = self.frame[column].astype(str).str.strip()
        missing = raw.str.lower().isin(_MISSING).to_numpy()
        import pandas as pd

        num = np.asarray(
            pd.to_numeric(raw.where(~missing, "nan"), errors="coerce").to_numpy(dtype=np.float64),
            dtype=np.float64,
        )
        bad = np.flatnonzero(np.isnan(num) & ~missing)
        if len(bad):
            i = int(bad[0])
            raise ProfileError(
                f"{self.name}: unparsable value {quoted(raw.iloc[i])} in column {quoted(column)} "
                f"at line {_line(i)}"
            )
        inf = np.flatnonzero(np.isinf(num))
        if len(inf):
            i = int(inf[0])
            raise ProfileError(
                f"{self.name}: non-finite value {quoted(raw.iloc[i])} in column {quoted(column)} "
                f"at line {_line(i)}"
            )
        nan = np.isnan(num)
        if not nan.any():
            return num
        if nan.all():
            raise ProfileError(f"{self.name}: column {quoted(column)} holds no value")
        t = self.t_utc
        edges = np.diff(np.concatenate(([0], nan.astype(np.int8), [0])))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # stop is exclusive
        before = t[np.maximum(starts - 1, 0)]
        after = t[np.minimum(stops, len(t) - 1)]
        span = after - before
        fill = nan.copy()
        long_runs = np.flatnonzero(span > max_nan_run_s + 1e-9)
        if len(long_runs):
            if required:
                k = int(long_runs[0])
                a, b = int(starts[k]), int(stops[k]) - 1
                raise ProfileError(
                    f"{self.name}: column {quoted(column)} has {b - a + 1} missing value(s) at lines "
                    f"{_line(a)}..{_line(b)} ({iso(t[a])} .. {iso(t[b])}), a hole of {span[k]:g} s, "
                    f"longer than max_nan_run_s={max_nan_run_s:g}"
                )
            for j in long_runs:
                fill[starts[j] : stops[j]] = False
        valid = ~nan
        out = num.copy()
        out[fill] = np.interp(t[fill], t[valid], num[valid])
        return out

    def check_range(
        self, column: str, values: FloatArray, lo: float, hi: float, what: str, bound: str
    ) -> None:
        """Refuse a value outside [lo, hi] (physically impossible), naming its line; NaN passes."""
        bad = np.flatnonzero(~np.isnan(values) & ~((values >= lo) & (values <= hi)))
        if len(bad):
            i = int(bad[0])
            raise ProfileError(
                f"{self.name}: {what} {values[i]:.6g} at line {_line(i)} (column {quoted(column)}) is "
                f"outside the physically possible {lo:g} .. {hi:g} ({bound})"
            )


def _looks_like_data(field: str) -> bool:
    f = field.strip()
    if _NUMBER_RE.match(f):
        return True
    return bool(re.match(r"^\d{4}-\d{2}-\d{2}([ T]\d{2}:\d{2}.*)?$", f))


def check_text(path: Path, name: str) -> None:
    if not path.is_file():
        raise ProfileError(f"{name}: no such file")
    with path.open("rb") as fh:
        head = fh.read(65536)
    if not head.strip():
        raise ProfileError(f"{name}: empty file")
    if b"\x00" in head:
        raise ProfileError(f"{name}: binary content, not a CSV text file")
    try:
        import codecs

        codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{name}: not UTF-8 text (byte {exc.start}), not a CSV file") from exc


def open_csv(path: PathLike, *, tz: str | None, max_gap_s: float) -> _Csv:
    """Read a CSV file and check its structure and its timestamps."""
    import pandas as pd

    name = str(path)
    p = Path(path)
    check_text(p, name)
    try:
        frame = pd.read_csv(p, dtype=str, keep_default_na=False, skip_blank_lines=False, encoding="utf-8-sig")
    except pd.errors.EmptyDataError as exc:
        raise ProfileError(f"{name}: empty file") from exc
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as exc:
        reason = " ".join(str(exc).split())
        raise ProfileError(f"{name}: not a readable CSV file ({reason})") from exc
    frame.columns = [str(c).strip() for c in frame.columns]
    header = list(frame.columns)
    if len(header) < 2:
        raise ProfileError(
            f"{name}: only one column ({quoted(header[0])}); need a timestamp column and a value column, "
            "comma-separated"
        )
    if all(_looks_like_data(c) for c in header):
        raise ProfileError(f"{name}: no header row (line 1 looks like data: {quoted(','.join(header))})")
    blank = (frame.apply(lambda s: s.str.strip()) == "").all(axis=1).to_numpy()
    last = len(blank) - int(np.argmin(blank[::-1])) if not blank.all() else 0
    frame = frame.iloc[:last].reset_index(drop=True)  # trailing blank lines are not data
    if len(frame) < 2:
        raise ProfileError(f"{name}: fewer than 2 data rows")
    time_column = next((c for want in _TIME_NAMES for c in header if c.lower() == want), None)
    if time_column is None:
        time_column = next((c for c in header if "time" in c.lower()), header[0])
    t = _parse_times(frame[time_column], name, time_column, tz)
    step = _check_steps(t, frame[time_column], name, max_gap_s)
    return _Csv(name=name, frame=frame, time_column=time_column, t_utc=t, step_s=step)


def _parse_times(column: pd.Series, name: str, col: str, tz: str | None) -> FloatArray:
    import pandas as pd

    raw = column.astype(str).str.strip()
    empty = np.flatnonzero((raw == "").to_numpy())
    if len(empty):
        raise ProfileError(f"{name}: empty timestamp in column {quoted(col)} at line {_line(int(empty[0]))}")
    numeric = pd.to_numeric(raw, errors="coerce")
    if not np.isnan(numeric.iloc[0]):  # Unix seconds
        bad = np.flatnonzero(numeric.isna().to_numpy())
        if len(bad):
            i = int(bad[0])
            raise ProfileError(
                f"{name}: unparsable timestamp {quoted(raw.iloc[i])} at line {_line(i)} "
                "(the column holds Unix seconds)"
            )
        t = np.asarray(numeric.to_numpy(dtype=np.float64), dtype=np.float64)
        out = np.flatnonzero(~((t >= T_MIN_UTC) & (t < T_MAX_UTC)))
        if len(out):
            i = int(out[0])
            raise ProfileError(
                f"{name}: timestamp {quoted(raw.iloc[i])} at line {_line(i)} is outside the years "
                f"{YEAR_MIN}..{YEAR_MAX} (the column holds Unix seconds)"
            )
        return t
    iso_like = raw.str.match(r"^\d{4}-\d{2}-\d{2}").to_numpy()
    if not iso_like.all():
        i = int(np.flatnonzero(~iso_like)[0])
        raise ProfileError(
            f"{name}: unparsable timestamp {quoted(raw.iloc[i])} in column {quoted(col)} at line {_line(i)} "
            "(expected ISO 8601, e.g. 2018-01-01T00:00:00Z, or Unix seconds)"
        )
    years = raw.str.slice(0, 4).astype(int).to_numpy()
    out = np.flatnonzero((years < YEAR_MIN) | (years > YEAR_MAX))
    if len(out):
        i = int(out[0])
        raise ProfileError(
            f"{name}: timestamp {quoted(raw.iloc[i])} at line {_line(i)} is outside the years "
            f"{YEAR_MIN}..{YEAR_MAX}"
        )
    aware = raw.str.contains(_OFFSET_RE, regex=True).to_numpy()
    if aware.any() and not aware.all():
        i = int(np.flatnonzero(aware != aware[0])[0])
        has = "has" if aware[i] else "has no"
        raise ProfileError(
            f"{name}: timestamp {quoted(raw.iloc[i])} at line {_line(i)} {has} UTC offset, unlike line 2; "
            "use one form throughout"
        )
    if aware[0]:
        parsed = pd.to_datetime(raw, format="ISO8601", utc=True, errors="coerce")
    else:
        parsed = pd.to_datetime(raw, format="ISO8601", errors="coerce")
    bad = np.flatnonzero(parsed.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise ProfileError(
            f"{name}: unparsable timestamp {quoted(raw.iloc[i])} in column {quoted(col)} at line {_line(i)} "
            "(expected ISO 8601, e.g. 2018-01-01T00:00:00Z, or Unix seconds)"
        )
    index = pd.DatetimeIndex(parsed)
    if not aware[0]:
        zone = tz or "UTC"
        try:
            index = index.tz_localize(zone, ambiguous="infer", nonexistent="raise")
        except Exception:  # pytz/pandas raise several types here; find the row ourselves
            probe = index.tz_localize(zone, ambiguous="NaT", nonexistent="NaT")
            holes = np.flatnonzero(probe.isna())
            i = int(holes[0]) if len(holes) else 0
            raise ProfileError(
                f"{name}: local time {quoted(raw.iloc[i])} at line {_line(i)} does not exist or is ambiguous "
                f"in {zone} (daylight-saving change); give timestamps with a UTC offset"
            ) from None
    return np.asarray(index.as_unit("ns").asi8, dtype=np.float64) / 1e9


def _check_steps(t: FloatArray, raw: pd.Series, name: str, max_gap_s: float) -> float:
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        if d[i - 1] == 0:
            raise ProfileError(
                f"{name}: duplicated timestamp {quoted(raw.iloc[i])} at line {_line(i)} "
                f"(same instant as line {_line(i - 1)})"
            )
        raise ProfileError(
            f"{name}: timestamps not sorted: line {_line(i)} ({quoted(raw.iloc[i])}) is earlier than "
            f"line {_line(i - 1)} ({quoted(raw.iloc[i - 1])})"
        )
    step = float(np.median(d))
    if not (MIN_STEP_S - 1e-6 <= step <= MAX_STEP_S + 1e-6):
        raise ProfileError(
            f"{name}: the series' step is {step:g} s, outside {MIN_STEP_S:g} s .. {MAX_STEP_S:g} s"
        )
    short = np.flatnonzero(d < MIN_STEP_S - STEP_JITTER_S)
    if len(short):
        i = int(short[0]) + 1
        raise ProfileError(
            f"{name}: step of {d[i - 1]:g} s between lines {_line(i - 1)} and {_line(i)} is below the "
            f"{MIN_STEP_S:g} s minimum"
        )
    gaps = np.flatnonzero(d > max_gap_s + 1e-9)
    if len(gaps):
        i = int(gaps[0]) + 1
        raise ProfileError(
            f"{name}: gap of {d[i - 1]:g} s between line {_line(i - 1)} ({quoted(raw.iloc[i - 1])}) and "
            f"line {_line(i)} ({quoted(raw.iloc[i])}), longer than max_gap_s={max_gap_s:g}"
        )
    return step


def read_series_csv(
    path: PathLike,
    column: str | None,
    *,
    tz: str | None = None,
    max_gap_s: float = MAX_GAP_S,
    max_nan_run_s: float = MAX_NAN_RUN_S,
) -> tuple[FloatArray, FloatArray]:
    """Read one time series from a CSV file.

    Parameters
    ----------
    path : str or pathlib.Path
        The CSV file: a header row, a timestamp column and value columns, comma-separated, UTF-8.
    column : str or None
        Name of the value column (exact, else case-insensitive). None takes the only value column.
    tz : str, optional
        IANA zone of naive timestamps; None reads them as UTC. Timestamps with an offset keep it.
    max_gap_s : float, default 900
        Longest accepted step between consecutive timestamps [s].
    max_nan_run_s : float, default 900
        Longest hole of missing values that is interpolated [s]; longer ones are an error.

    Returns
    -------
    t_utc : numpy.ndarray
        Timestamps, seconds since 1970-01-01 UTC [s], strictly increasing.
    values : numpy.ndarray
        The column's values, NaN-free (in the file's unit).

    Raises
    ------
    ProfileError
        For a file that is not a usable CSV series; the message names the file and the line.
    """
    table = open_csv(path, tz=tz, max_gap_s=max_gap_s)
    name = table.pick(column, (), "values")
    return table.t_utc, table.values(name, max_nan_run_s=max_nan_run_s)
