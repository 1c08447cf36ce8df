"""The strict CSV reader of the profiles, streaming.

A header row, a timestamp column (auto-detected by name, else the first column; ISO 8601 with or without
a UTC offset, naive ones read as UTC or in `tz`, or Unix seconds), steps from 1 s to 15 min, possibly
irregular. Bad input raises `ProfileError` with a one-line reason that names the file and the offending
line.

The file is read in blocks (Arrow's CSV reader), twice: a first pass checks the timestamps and their
steps, a second parses, checks and cleans the value columns (holes interpolated) and hands them on a
block at a time, so a file of any length is read in a few blocks' memory (`scan_values`). The checks
carry across blocks what they need (the previous timestamp, the distinct steps and their counts for the
median, an open hole of missing values), so a file gives the same values and the same first error
whatever the block size. `open_csv` and `read_series_csv` are the whole-file forms. pyarrow (and, for
unusual timestamp forms, pandas) is imported only when a file is read.
"""

from __future__ import annotations

import codecs
import csv
import io
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
    import pyarrow as pa


FloatArray = NDArray[np.float64]
PathLike = str | Path

BLOCK_BYTES = 4 << 20
"""Bytes of the file parsed at a time (about 150,000 rows of a two-column file)."""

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
_MISSING = ("", "nan", "na", "n/a", "null", "none")
_OFFSET_RE = r"\d{2}:\d{2}(?::\d{2}(?:[.,]\d+)?)?\s*(?:[zZ]|[+-]\d{2}(?::?\d{2})?)$"
_NUMBER = r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$"
_NUMBER_RE = re.compile(_NUMBER)
_ISO_START = r"^\d{4}-\d{2}-\d{2}"


def check_text(path: Path, name: str) -> None:
    if not path.exists():
        raise ProfileError(f"{name}: no such file")
    if path.is_dir():
        raise ProfileError(f"{name}: a folder, not a CSV file")
    if not path.is_file():
        raise ProfileError(f"{name}: not a regular file (a pipe or a device?), not a CSV file")
    try:
        with path.open("rb") as fh:
            head = fh.read(65536)
    except OSError as exc:  # no permission, an I/O error
        raise ProfileError(f"{name}: cannot be read ({exc.strerror or type(exc).__name__})") from exc
    if not head.strip():
        raise ProfileError(f"{name}: empty file")
    if b"\x00" in head:
        raise ProfileError(f"{name}: binary content, not a CSV text file")
    try:
        codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{name}: not UTF-8 text (byte {exc.start}), not a CSV file") from exc


def _looks_like_data(field: str) -> bool:
    f = field.strip()
    if _NUMBER_RE.match(f):
        return True
    return bool(re.match(r"^\d{4}-\d{2}-\d{2}([ T]\d{2}:\d{2}.*)?$", f))


def _unreadable(name: str, reason: object) -> ProfileError:
    return ProfileError(f"{name}: not a readable CSV file ({quoted(reason, 120)[1:-1]})")


@dataclass
class CsvLayout:
    """A CSV file's header, checked: its columns (names stripped) and its timestamp column."""

    name: str
    path: Path
    header: list[str]
    raw_names: list[str]
    time_column: str

    @property
    def value_columns(self) -> list[str]:
        return [c for c in self.header if c != self.time_column]

    def find(self, wanted: str) -> str | None:
        """The column named `wanted`, exactly or else ignoring case."""
        if wanted in self.header:
            return wanted
        lower = [c for c in self.header if c.lower() == wanted.lower()]
        return lower[0] if len(lower) == 1 else None

    def require(self, wanted: str) -> str:
        found = self.find(wanted)
        if found is None or found == self.time_column:
            raise ProfileError(
                f"{self.name}: no column {quoted(wanted)}; columns found: {listed(self.header)}"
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
            f"(columns found: {listed(self.header)})"
        )

    @staticmethod
    def line(row: int) -> int:
        """The 1-based file line of data row `row` (the header is line 1)."""
        return row + 2


def read_layout(path: PathLike) -> CsvLayout:
    """Check a CSV file's text and header; find its timestamp column."""
    name = str(path)
    p = Path(path)
    check_text(p, name)
    try:
        with p.open(encoding="utf-8-sig", newline="") as fh:
            raw = next(csv.reader(io.TextIOWrapper(fh.buffer, encoding="utf-8-sig", newline="")), [])
    except (csv.Error, UnicodeDecodeError, OSError) as exc:
        raise _unreadable(name, exc) from exc
    header = [c.strip() for c in raw]
    if not header:
        raise ProfileError(f"{name}: empty file")
    if not any(header):
        raise ProfileError(f"{name}: the header row (line 1) has no column names")
    if len(header) < 2:
        raise ProfileError(
            f"{name}: only one column ({quoted(header[0])}); need a timestamp column and a value column, "
            "comma-separated"
        )
    if all(_looks_like_data(c) for c in header):
        raise ProfileError(f"{name}: no header row (line 1 looks like data: {quoted(','.join(header))})")
    if len(set(raw)) != len(raw):
        twice = next(c for c in header if header.count(c) > 1)
        raise ProfileError(f"{name}: the column name {quoted(twice)} appears twice in the header")
    time_column = next((c for want in _TIME_NAMES for c in header if c.lower() == want), None)
    if time_column is None:
        time_column = next((c for c in header if "time" in c.lower()), header[0])
    return CsvLayout(name=name, path=p, header=header, raw_names=list(raw), time_column=time_column)


def _blocks(
    layout: CsvLayout, columns: Sequence[str], *, hold_blank: bool = True
) -> Iterator[tuple[int, dict[str, pa.Array], bool]]:
    """(first row, the columns' trimmed strings, whether it is the last block), block by block.

    Blank rows at the end of the file are not data; blank rows followed by data are (and their empty
    timestamp is then refused), so a block's trailing blank rows are held back until data follows
    (`hold_blank`; the timestamp pass decides which rows are data, the values pass takes its count).
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pcsv

    raw = {c: layout.raw_names[layout.header.index(c)] for c in columns}
    width = len(layout.raw_names)

    refused: list[str] = []
    short: list[tuple[int, list[str]]] = []  # rows with fewer fields than the header: (line, fields padded)

    def invalid(row: Any) -> str:
        if row.actual_columns < width and row.number is not None and row.text is not None:
            fields = next(csv.reader([row.text]), []) if row.text.strip() else []
            short.append((int(row.number), fields + [""] * (width - len(fields))))
            return "skip"  # put back below, its missing fields empty (as a spreadsheet writes them)
        where = f"line {row.number}" if row.number is not None else "a row"
        refused.append(
            f"Error tokenizing data: {where} has {row.actual_columns} field(s), the header {width}"
        )
        return "error"  # Arrow raises; the reason above is the one reported

    def unreadable(exc: BaseException) -> ProfileError:
        if not refused and "straddl" in str(exc):  # Arrow: a row longer than a whole read block
            return ProfileError(
                f"{layout.name}: a line longer than {BLOCK_BYTES // 2**20} MiB, not a CSV file of values"
            )
        return _unreadable(layout.name, refused[0] if refused else exc)

    try:
        reader = pcsv.open_csv(
            layout.path,
            read_options=pcsv.ReadOptions(block_size=BLOCK_BYTES, use_threads=False),
            parse_options=pcsv.ParseOptions(ignore_empty_lines=False, invalid_row_handler=invalid),
            convert_options=pcsv.ConvertOptions(
                column_types={r: pa.string() for r in layout.raw_names},
                include_columns=list(raw.values()),
                strings_can_be_null=False,
                quoted_strings_can_be_null=False,
            ),
        )
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise unreadable(exc) from exc

    def batches() -> Iterator[pa.RecordBatch]:
        while True:
            try:
                batch = reader.read_next_batch()
            except StopIteration:
                if short:  # short rows after the last batch Arrow returned (or in place of any)
                    yield pa.RecordBatch.from_pylist([], schema=reader.schema)
                return
            except (pa.ArrowException, OSError, ValueError) as exc:
                raise unreadable(exc) from exc
            if batch.num_rows or short:  # a batch of short rows only comes back empty
                yield batch

    index = {c: layout.raw_names.index(raw[c]) for c in columns}
    line = 2  # the file line of the next row

    def spliced(batch: pa.RecordBatch) -> dict[str, pa.Array]:
        """The batch's columns with its short rows put back in their places."""
        nonlocal line
        cols = {c: batch.column(raw[c]) for c in columns}
        mine: list[tuple[int, list[str]]] = []
        while short and short[0][0] <= line + batch.num_rows + len(mine):
            mine.append(short.pop(0))
        if mine:
            for c in columns:
                pieces: list[pa.Array] = []
                at = 0
                for number, fields in mine:
                    k = number - line - len(pieces) // 2  # rows of the batch before this one
                    pieces += [cols[c].slice(at, k - at), pa.array([fields[index[c]]], type=pa.string())]
                    at = k
                cols[c] = pa.concat_arrays([*pieces, cols[c].slice(at)])
        line += batch.num_rows + len(mine)
        return cols

    row = 0
    held = 0  # blank rows not yet known to be data
    source = batches()
    batch = next(source, None)
    while batch is not None:
        following = next(source, None)
        trimmed = {c: pc.utf8_trim_whitespace(s) for c, s in spliced(batch).items()}
        n_rows = len(trimmed[columns[0]])
        if not n_rows:
            batch = following
            continue
        if not hold_blank:
            yield row, trimmed, following is None
            row += n_rows
            batch = following
            continue
        blank = np.ones(n_rows, dtype=np.bool_)
        for strings in trimmed.values():
            blank &= np.asarray(pc.equal(strings, "").to_numpy(zero_copy_only=False), dtype=np.bool_)
        if blank.all():
            held += n_rows
        else:
            last = n_rows - int(np.argmin(blank[::-1]))  # rows up to the last non-blank one
            if held:
                empty = {c: pa.array([""] * held, type=pa.string()) for c in columns}
                yield row, empty, False
                row += held
            yield row, {c: s.slice(0, last) for c, s in trimmed.items()}, following is None
            row += last
            held = n_rows - last
        batch = following


def _first(mask: NDArray[np.bool_]) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def _bools(array: pa.Array) -> NDArray[np.bool_]:
    return np.asarray(array.to_numpy(zero_copy_only=False), dtype=np.bool_)


class _Times:
    """Parses a timestamp column block by block: Unix seconds or ISO 8601, one form throughout."""

    def __init__(self, layout: CsvLayout, tz: str | None) -> None:
        self.layout, self.tz = layout, tz
        self.unix: bool | None = None
        self.aware: bool | None = None

    def parse(self, raw: pa.Array, first_row: int) -> FloatArray:
        import pyarrow as pa
        import pyarrow.compute as pc

        name, col, lay = self.layout.name, self.layout.time_column, self.layout

        def at(i: int) -> str:
            return quoted(raw[i].as_py())

        empty = _first(_bools(pc.equal(raw, "")))
        if empty is not None:
            raise ProfileError(
                f"{name}: empty timestamp in column {quoted(col)} at line {lay.line(first_row + empty)}"
            )
        if self.unix is None:
            self.unix = bool(_NUMBER_RE.match(str(raw[0].as_py())))
        if self.unix:
            bad = _first(~_bools(pc.match_substring_regex(raw, _NUMBER)))
            if bad is not None:
                raise ProfileError(
                    f"{name}: unparsable timestamp {at(bad)} at line {lay.line(first_row + bad)} "
                    "(the column holds Unix seconds)"
                )
            t = np.asarray(pc.cast(raw, pa.float64()).to_numpy(), dtype=np.float64)
            out = _first(~((t >= T_MIN_UTC) & (t < T_MAX_UTC)))
            if out is not None:
                raise ProfileError(
                    f"{name}: timestamp {at(out)} at line {lay.line(first_row + out)} is outside the years "
                    f"{YEAR_MIN}..{YEAR_MAX} (the column holds Unix seconds)"
                )
            return t
        bad = _first(~_bools(pc.match_substring_regex(raw, _ISO_START)))
        if bad is not None:
            raise ProfileError(
                f"{name}: unparsable timestamp {at(bad)} in column {quoted(col)} at line "
                f"{lay.line(first_row + bad)} (expected ISO 8601, e.g. 2018-01-01T00:00:00Z, or Unix seconds)"
            )
        years = np.asarray(pc.cast(pc.utf8_slice_codeunits(raw, 0, 4), pa.int64()).to_numpy(), dtype=np.int64)
        out = _first((years < YEAR_MIN) | (years > YEAR_MAX))
        if out is not None:
            raise ProfileError(
                f"{name}: timestamp {at(out)} at line {lay.line(first_row + out)} is outside the years "
                f"{YEAR_MIN}..{YEAR_MAX}"
            )
        aware = _bools(pc.match_substring_regex(raw, _OFFSET_RE))
        if self.aware is None:
            self.aware = bool(aware[0])
        mixed = _first(aware != self.aware)
        if mixed is not None:
            has = "has" if aware[mixed] else "has no"
            raise ProfileError(
                f"{name}: timestamp {at(mixed)} at line {lay.line(first_row + mixed)} {has} UTC offset, "
                "unlike line 2; use one form throughout"
            )
        try:  # Arrow's ISO 8601 parser takes the usual forms; pandas the rest (or finds the bad row)
            stamps = pc.cast(raw, pa.timestamp("ns", "UTC") if self.aware else pa.timestamp("ns"))
            ns = np.asarray(stamps.cast(pa.int64()).to_numpy(), dtype=np.int64)
        except pa.ArrowException:
            ns = self._pandas(raw, first_row)
        if not self.aware and self.tz is not None:
            ns = self._localize(ns, raw, first_row)
        return np.asarray(ns, dtype=np.float64) / 1e9

    def _pandas(self, raw: pa.Array, first_row: int) -> NDArray[np.int64]:
        import pandas as pd

        lay = self.layout
        strings = pd.Series(raw.to_numpy(zero_copy_only=False), dtype=object)
        parsed = pd.to_datetime(strings, format="ISO8601", utc=bool(self.aware), errors="coerce")
        bad = _first(parsed.isna().to_numpy())
        if bad is not None:
            raise ProfileError(
                f"{lay.name}: unparsable timestamp {quoted(strings.iloc[bad])} in column "
                f"{quoted(lay.time_column)} at line {lay.line(first_row + bad)} "
                "(expected ISO 8601, e.g. 2018-01-01T00:00:00Z, or Unix seconds)"
            )
        return np.asarray(pd.DatetimeIndex(parsed).as_unit("ns").asi8, dtype=np.int64)

    def _localize(self, ns: NDArray[np.int64], raw: pa.Array, first_row: int) -> NDArray[np.int64]:
        import pandas as pd

        zone = str(self.tz)
        index = pd.DatetimeIndex(ns.astype("datetime64[ns]"))
        try:
            local = index.tz_localize(zone, ambiguous="infer", nonexistent="raise")
        except Exception:  # pytz/pandas raise several types here; find the row ourselves
            probe = index.tz_localize(zone, ambiguous="NaT", nonexistent="NaT")
            holes = np.flatnonzero(probe.isna())
            i = int(holes[0]) if len(holes) else 0
            raise ProfileError(
                f"{self.layout.name}: local time {quoted(raw[i].as_py())} at line "
                f"{self.layout.line(first_row + i)} does not exist or is ambiguous in {zone} "
                "(daylight-saving change); give timestamps with a UTC offset"
            ) from None
        return np.asarray(local.as_unit("ns").asi8, dtype=np.int64)


class _Steps:
    """The steps between timestamps, checked block by block; the median from the distinct steps' counts."""

    def __init__(self, layout: CsvLayout, max_gap_s: float) -> None:
        self.layout, self.max_gap_s = layout, max_gap_s
        self.prev_t: float | None = None
        self.prev_raw: str = ""
        self.steps = np.zeros(0)
        self.counts = np.zeros(0, dtype=np.int64)
        self.short: tuple[int, float] | None = None
        self.gap: tuple[int, float, str, str] | None = None

    def check(self, t: FloatArray, raw: pa.Array, first_row: int) -> None:
        lay = self.layout
        joined = t if self.prev_t is None else np.concatenate(([self.prev_t], t))
        offset = first_row - (0 if self.prev_t is None else 1)  # the row of joined[0]

        def text(i: int) -> str:  # the raw timestamp of joined[i]
            k = i - (0 if self.prev_t is None else 1)
            return self.prev_raw if k < 0 else str(raw[k].as_py())

        d = np.diff(joined)
        bad = _first(d <= 0)
        if bad is not None:
            i = bad + 1
            row = offset + i
            if d[bad] == 0:
                raise ProfileError(
                    f"{lay.name}: duplicated timestamp {quoted(text(i))} at line {lay.line(row)} "
                    f"(same instant as line {lay.line(row - 1)})"
                )
            raise ProfileError(
                f"{lay.name}: timestamps not sorted: line {lay.line(row)} ({quoted(text(i))}) is earlier "
                f"than line {lay.line(row - 1)} ({quoted(text(i - 1))})"
            )
        if d.size:
            values, counts = np.unique(d, return_counts=True)
            merged, index = np.unique(np.concatenate((self.steps, values)), return_inverse=True)
            self.counts = np.bincount(index, np.concatenate((self.counts, counts)).astype(np.float64)).astype(
                np.int64
            )
            self.steps = merged
            if self.short is None:
                short = _first(d < MIN_STEP_S - STEP_JITTER_S)
                if short is not None:
                    self.short = (offset + short + 1, float(d[short]))
            if self.gap is None:
                gap = _first(d > self.max_gap_s + 1e-9)
                if gap is not None:
                    self.gap = (offset + gap + 1, float(d[gap]), text(gap), text(gap + 1))
        self.prev_t = float(t[-1])
        self.prev_raw = str(raw[len(raw) - 1].as_py())

    def median(self) -> float:
        """`np.median` of every step, from the counts."""
        total = int(self.counts.sum())
        ends = np.cumsum(self.counts)

        def rank(k: int) -> float:
            return float(self.steps[int(np.searchsorted(ends, k, side="right"))])

        if total % 2:
            return rank(total // 2)
        return (rank(total // 2 - 1) + rank(total // 2)) / 2.0

    def finish(self) -> float:
        lay = self.layout
        step = self.median()
        if not (MIN_STEP_S - 1e-6 <= step <= MAX_STEP_S + 1e-6):
            raise ProfileError(
                f"{lay.name}: the series' step is {step:g} s, outside {MIN_STEP_S:g} s .. {MAX_STEP_S:g} s"
            )
        if self.short is not None:
            row, d = self.short
            raise ProfileError(
                f"{lay.name}: step of {d:g} s between lines {lay.line(row - 1)} and {lay.line(row)} is below "
                f"the {MIN_STEP_S:g} s minimum"
            )
        if self.gap is not None:
            row, d, before, after = self.gap
            raise ProfileError(
                f"{lay.name}: gap of {d:g} s between line {lay.line(row - 1)} ({quoted(before)}) and line "
                f"{lay.line(row)} ({quoted(after)}), longer than max_gap_s={self.max_gap_s:g}"
            )
        return step


@dataclass(frozen=True)
class TimeScan:
    """What the first pass found: the number of data rows, the first and last instants, the median step."""

    rows: int
    first_utc: float
    last_utc: float
    step_s: float


def scan_times(
    layout: CsvLayout,
    *,
    tz: str | None,
    max_gap_s: float,
    sink: Callable[[FloatArray], None],
    progress: Callable[[int], None] | None = None,
) -> TimeScan:
    """Parse and check the timestamps, block by block; `sink` receives each block's instants [s UTC].

    `progress(rows)` is called after each block.
    """
    times = _Times(layout, tz)
    steps = _Steps(layout, max_gap_s)
    rows = 0
    first = last = float("nan")
    for first_row, columns, is_last in _blocks(layout, [layout.time_column]):
        raw = columns[layout.time_column]
        if first_row == 0 and is_last and len(raw) < 2:
            raise ProfileError(f"{layout.name}: fewer than 2 data rows")
        t = times.parse(raw, first_row)
        steps.check(t, raw, first_row)
        if first_row == 0:
            first = float(t[0])
        last = float(t[-1])
        rows = first_row + len(t)
        sink(t)
        if progress is not None:
            progress(len(t))
    if rows < 2:
        raise ProfileError(f"{layout.name}: fewer than 2 data rows")
    return TimeScan(rows=rows, first_utc=first, last_utc=last, step_s=steps.finish())


@dataclass(frozen=True)
class ColumnSpec:
    """A value column to read: its holes, whether it must be complete, the physically possible range."""

    column: str
    max_nan_run_s: float = MAX_NAN_RUN_S
    required: bool = True
    bounds: tuple[float, float, str, str] | None = None  # (lo, hi, what, why): e.g. "PV power [W]"


@dataclass
class _Hole:
    """A run of missing values still open at the end of a block."""

    start: int  # its first row
    t_start: float
    before: float  # the instant its length is measured from
    held: FloatArray  # the instants of its rows, held back (empty once it is known to be too long)
    t_last: float  # the instant of its last row so far
    long: bool = False  # already longer than allowed: its rows went on as NaN


class _Cleaner:
    """One value column, block by block: missing values become NaN, holes of at most `max_nan_run_s` are
    interpolated between the valid samples on either side (held at the file's ends), longer ones are an
    error (a required column) or stay NaN. An open hole's values are held back until it closes.

    A hole is measured as the time between the valid samples on either side of it (or the file's first
    or last timestamp), as `np.interp` between the same two samples fills it. Errors are kept, not
    raised, so the reader can report the first in the order of the whole-file checks (unparsable,
    non-finite, empty column, long hole, out of range).
    """

    def __init__(self, layout: CsvLayout, spec: ColumnSpec) -> None:
        self.layout, self.spec = layout, spec
        self.errors: list[tuple[int, int, str]] = []  # (stage, row, message)
        self.valid_t: float | None = None  # the last valid sample so far
        self.valid_v = float("nan")
        self.hole: _Hole | None = None

    def _error(self, stage: int, row: int, message: str) -> None:
        if not any(s == stage for s, _, _ in self.errors):
            self.errors.append((stage, row, message))

    def _parse(self, raw: pa.Array, first_row: int) -> FloatArray:
        import pyarrow as pa
        import pyarrow.compute as pc

        lay, col = self.layout, self.spec.column
        missing = _bools(pc.is_in(pc.utf8_lower(raw), value_set=pa.array(_MISSING)))
        number = _bools(pc.match_substring_regex(raw, _NUMBER))
        infinite = _bools(pc.match_substring_regex(raw, r"^[+-]?(?i:inf|infinity)$"))
        values = np.full(len(raw), np.nan)
        if number.any():
            values[number] = pc.cast(raw.filter(pa.array(number)), pa.float64()).to_numpy()
        overflow = number & ~np.isfinite(values)  # digits beyond the float range
        bad = _first(~(missing | number | infinite) | overflow)
        if bad is not None:
            self._error(
                0,
                first_row + bad,
                f"{lay.name}: unparsable value {quoted(raw[bad].as_py())} in column {quoted(col)} at line "
                f"{lay.line(first_row + bad)}",
            )
        inf = _first(infinite)
        if inf is not None:
            self._error(
                1,
                first_row + inf,
                f"{lay.name}: non-finite value {quoted(raw[inf].as_py())} in column {quoted(col)} at line "
                f"{lay.line(first_row + inf)}",
            )
        values[overflow] = np.nan
        return values

    def _long(self, hole: _Hole, last_row: int, t_last: float, after: float) -> bool:
        """Whether a hole ending at `last_row` (its last instant `t_last`, the next valid one `after`) is too
        long; an error for a required column."""
        span = after - hole.before
        if not hole.long and span <= self.spec.max_nan_run_s + 1e-9:
            return False
        if self.spec.required:
            lay, a = self.layout, hole.start
            self._error(
                3,
                a,
                f"{lay.name}: column {quoted(self.spec.column)} has {last_row - a + 1} missing value(s) at "
                f"lines {lay.line(a)}..{lay.line(last_row)} ({iso(hole.t_start)} .. {iso(t_last)}), a hole "
                f"of {span:g} s, longer than max_nan_run_s={self.spec.max_nan_run_s:g}",
            )
        return True

    def feed(self, raw: pa.Array, t: FloatArray, first_row: int) -> FloatArray:
        """This block's strings and instants; returns the values of the rows now settled, in order (the
        rows of a hole held from earlier blocks first)."""
        v = self._parse(raw, first_row)
        n = len(v)
        nan = np.isnan(v)
        hole, self.hole = self.hole, None
        held = hole.held if hole is not None else np.zeros(0)
        if self.errors:  # this column fails anyway: settle everything as it is
            return np.concatenate((np.full(len(held), np.nan), v))
        edges = np.diff(np.concatenate(([0], nan.astype(np.int8), [0])))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        fill = np.zeros(n, dtype=np.bool_)
        fill_held = False
        settle = n  # block rows settled (up to the start of a hole left open)
        if hole is not None and (not starts.size or starts[0] > 0):  # the hole closed at the block's start
            fill_held = not self._long(
                hole, first_row - 1, float(held[-1]) if held.size else hole.t_start, t[0]
            )
            hole = None
        for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
            if a == 0 and hole is not None:
                current = hole  # the open hole goes on
            else:
                if a > 0:
                    before = float(t[a - 1])
                elif self.valid_t is not None:
                    before = self.valid_t
                else:
                    before = float(t[0])  # a hole at the file's start: from its own first instant
                current = _Hole(first_row + a, float(t[a]), before, np.zeros(0), float(t[a]))
            if b < n:  # closes inside the block
                too_long = self._long(current, first_row + b - 1, float(t[b - 1]), float(t[b]))
                fill[a:b] = not too_long
                if current is hole:
                    fill_held = not too_long
                hole = None
                continue
            # open at the block's end
            held_rows = np.concatenate((current.held, t[a:]))
            if current.long or float(t[-1]) - current.before > self.spec.max_nan_run_s + 1e-9:
                # too long already: its rows go on as NaN (an error at its end for a required column)
                self.hole = _Hole(
                    current.start, current.t_start, current.before, np.zeros(0), float(t[-1]), True
                )
                if current is hole and held.size:
                    held = np.zeros(len(held))  # settle the held rows (as NaN) now
                    fill_held = False
                    hole = None
            else:
                self.hole = _Hole(current.start, current.t_start, current.before, held_rows, float(t[-1]))
                settle = a
                if current is hole:
                    hole = None
                    held = np.zeros(0)  # still held
        xp, fp = t[~nan], v[~nan]
        if self.valid_t is not None:
            xp, fp = np.concatenate(([self.valid_t], xp)), np.concatenate(([self.valid_v], fp))
        parts = []
        if len(held):
            parts.append(np.interp(held, xp, fp) if fill_held and xp.size else np.full(len(held), np.nan))
        out = v[:settle].copy()
        if fill[:settle].any():
            out[fill[:settle]] = np.interp(t[:settle][fill[:settle]], xp, fp)
        parts.append(out)
        last_valid = _first(~nan[::-1])
        if last_valid is not None:
            self.valid_t, self.valid_v = float(t[n - 1 - last_valid]), float(v[n - 1 - last_valid])
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def finish(self, t_last: float, rows: int) -> FloatArray:
        """The rows still held at the end of the file: a hole that reaches it is held at the last valid
        value, as far as it is short enough."""
        if self.valid_t is None and not self.errors:
            self._error(2, 0, f"{self.layout.name}: column {quoted(self.spec.column)} holds no value")
        hole, self.hole = self.hole, None
        if hole is None:
            return np.zeros(0)
        out = np.full(len(hole.held), np.nan)
        if not self.errors and not self._long(hole, rows - 1, t_last, t_last):
            out[:] = self.valid_v
        return out

    def check_range(self, values: FloatArray, first_row: int) -> None:
        if self.spec.bounds is None or self.errors:
            return
        lo, hi, what, bound = self.spec.bounds
        bad = _first(~np.isnan(values) & ~((values >= lo) & (values <= hi)))
        if bad is not None:
            self._error(
                4,
                first_row + bad,
                f"{self.layout.name}: {what} {values[bad]:.6g} at line {self.layout.line(first_row + bad)} "
                f"(column {quoted(self.spec.column)}) is outside the physically possible {lo:g} .. {hi:g} "
                f"({bound})",
            )


def scan_values(
    layout: CsvLayout,
    specs: Sequence[ColumnSpec],
    times: TimeScan,
    read_times: Callable[[int, int], FloatArray],
    sink: Callable[[int, FloatArray, dict[str, FloatArray]], None],
    progress: Callable[[int], None] | None = None,
) -> None:
    """Parse, check and clean value columns, block by block, after `scan_times`.

    `read_times(lo, hi)` gives the instants of rows lo..hi (what `scan_times` found); `sink(row, t,
    values)` receives consecutive rows with every column settled. Raises the first error in the order
    of the whole-file checks: the columns in the order given, each column's stages in order, then row.
    """
    cleaners = [_Cleaner(layout, s) for s in specs]
    names = [s.column for s in specs]
    pending: dict[str, list[FloatArray]] = {n: [] for n in names}
    ready = {n: 0 for n in names}
    emitted = 0

    def flush(upto: int) -> None:
        nonlocal emitted
        if upto <= emitted:
            return
        out: dict[str, FloatArray] = {}
        for n in names:
            joined = np.concatenate(pending[n]) if len(pending[n]) > 1 else pending[n][0]
            take = upto - emitted
            out[n], rest = joined[:take], joined[take:]
            pending[n] = [rest]
        for c in cleaners:
            c.check_range(out[c.spec.column], emitted)
        if not any(c.errors for c in cleaners):
            sink(emitted, read_times(emitted, upto), out)
        emitted = upto

    for first_row, columns, _ in _blocks(layout, names, hold_blank=False):
        n = min(len(columns[names[0]]), times.rows - first_row)
        if n <= 0:
            break
        t = read_times(first_row, first_row + n)
        for c in cleaners:
            settled = c.feed(columns[c.spec.column].slice(0, n), t, first_row)
            pending[c.spec.column].append(settled)
            ready[c.spec.column] += len(settled)
        flush(min(ready.values()))
        if progress is not None:
            progress(n)
    for c in cleaners:
        rest = c.finish(times.last_utc, times.rows)
        pending[c.spec.column].append(rest)
        ready[c.spec.column] += len(rest)
    flush(times.rows)
    errors = [(i, stage, row, message) for i, c in enumerate(cleaners) for stage, row, message in c.errors]
    if errors:
        raise ProfileError(min(errors)[3])


class _Csv:
    """A whole CSV file: its header is checked at once, its timestamps when first asked for, its value
    columns on demand (each read is a pass over the file)."""

    def __init__(self, layout: CsvLayout, tz: str | None, max_gap_s: float) -> None:
        self.layout, self.tz, self.max_gap_s = layout, tz, max_gap_s
        self._t: FloatArray | None = None
        self._scan: TimeScan | None = None

    def _times(self) -> tuple[FloatArray, TimeScan]:
        if self._t is None or self._scan is None:
            parts: list[FloatArray] = []
            self._scan = scan_times(self.layout, tz=self.tz, max_gap_s=self.max_gap_s, sink=parts.append)
            self._t = np.concatenate(parts)
        return self._t, self._scan

    @property
    def t_utc(self) -> FloatArray:
        return self._times()[0]

    @property
    def step_s(self) -> float:
        """The median step [s]."""
        return self._times()[1].step_s

    @property
    def name(self) -> str:
        return self.layout.name

    @property
    def time_column(self) -> str:
        return self.layout.time_column

    @property
    def value_columns(self) -> list[str]:
        return self.layout.value_columns

    def find(self, wanted: str) -> str | None:
        return self.layout.find(wanted)

    def require(self, wanted: str) -> str:
        return self.layout.require(wanted)

    def pick(self, wanted: str | None, candidates: Sequence[str], what: str) -> str:
        return self.layout.pick(wanted, candidates, what)

    def values(self, column: str, *, max_nan_run_s: float, required: bool = True) -> FloatArray:
        """Parse one value column: missing values become NaN, short NaN runs are interpolated (`_Cleaner`)."""
        t, scan = self._times()
        parts: list[FloatArray] = []
        scan_values(
            self.layout,
            [ColumnSpec(column, max_nan_run_s, required)],
            scan,
            lambda lo, hi: t[lo:hi],
            lambda row, t, values: parts.append(values[column]),
        )
        return np.concatenate(parts) if parts else np.zeros(0)

    def check_range(
        self, column: str, values: FloatArray, lo: float, hi: float, what: str, bound: str
    ) -> None:
        """Refuse a value outside [lo, hi] (physically impossible), naming its line; NaN passes."""
        bad = _first(~np.isnan(values) & ~((values >= lo) & (values <= hi)))
        if bad is not None:
            raise ProfileError(
                f"{self.name}: {what} {values[bad]:.6g} at line {self.layout.line(bad)} (column "
                f"{quoted(column)}) is outside the physically possible {lo:g} .. {hi:g} ({bound})"
            )


def open_csv(path: PathLike, *, tz: str | None, max_gap_s: float) -> _Csv:
    """A CSV file whose text and header passed the checks; its timestamps are read and checked when first
    asked for (`t_utc`, `step_s`, `values`), so a missing column is reported before the rows are read."""
    return _Csv(read_layout(path), tz, max_gap_s)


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
