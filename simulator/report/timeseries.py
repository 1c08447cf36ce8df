"""The per-step time series of a simulation, written as it is produced: Parquet row groups (or CSV rows)
a chunk of steps at a time, on a writer thread, in types sized to their values.

Parquet (the default): ``t_utc`` float64 seconds (exact), powers and the SOC float32 (a relative
precision of 6e-8: a milliwatt at 10 kW, far below any meter's), ``mode`` int8, the ramp flags bool;
floats byte-stream-split, everything zstd at level 1 (level 3: 4 % smaller, 30 % more CPU). A year at
2 s is 65-80 MB a strategy (float64 and snappy: 595 MB). CSV keeps float64 values, as text. A subset
of the columns can be kept, and a resampled view written instead of every step (`every_steps`: means
of the powers and the SOC, the mode held longest, a flag if any step had it).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import pyarrow as pa

TIMESERIES_COLUMNS = ("t_utc", "pv_w", "load_w", "grid_w", "battery_cmd_w", "battery_w", "soc", "mode",
                      "ramp_violation", "ramp_controlled")  # fmt: skip
FLOAT32 = frozenset({"pv_w", "load_w", "grid_w", "battery_cmd_w", "battery_w", "soc"})
FLAGS = frozenset({"ramp_violation", "ramp_controlled"})
FORMATS = ("parquet", "csv")
ZSTD_LEVEL = 1
WRITE_TIMEOUT_S = 600.0
"""The longest a chunk may wait for the writer thread (a disk that stopped answering)."""


def check_columns(columns: Sequence[str]) -> tuple[str, ...]:
    """The columns to write, in the file's order, t_utc always first; ValueError naming an unknown one."""
    unknown = [c for c in columns if c not in TIMESERIES_COLUMNS]
    if unknown:
        raise ValueError(
            f"unknown time-series column {unknown[0]!r} (known: {', '.join(TIMESERIES_COLUMNS)})"
        )
    wanted = set(columns) | {"t_utc"}
    return tuple(c for c in TIMESERIES_COLUMNS if c in wanted)


def _dtype(name: str, fmt: str) -> npt.DTypeLike:
    if name == "mode":
        return np.int8
    if name in FLAGS:
        return np.bool_
    return np.float32 if fmt == "parquet" and name in FLOAT32 else np.float64


def schema(columns: Sequence[str], fmt: str) -> pa.Schema:
    import pyarrow as pa

    return pa.schema([(c, pa.from_numpy_dtype(np.dtype(_dtype(c, fmt)))) for c in columns])


def resampled(columns: Mapping[str, npt.ArrayLike], every: int) -> dict[str, npt.NDArray[Any]]:
    """The resampled view of consecutive steps: one row per `every` steps (the last may be shorter)."""
    n = len(np.asarray(columns["t_utc"]))
    starts = np.arange(0, n, every)
    counts = np.diff(np.append(starts, n)).astype(np.float64)
    out: dict[str, npt.NDArray[Any]] = {}
    for name, values in columns.items():
        x = np.asarray(values)
        if name == "t_utc":
            out[name] = x[starts]
        elif name == "mode":
            modes = x.astype(np.int64)
            held = np.stack([np.add.reduceat((modes == m).astype(np.int64), starts) for m in range(4)])
            out[name] = np.argmax(held, axis=0).astype(np.int8)
        elif name in FLAGS:
            out[name] = np.logical_or.reduceat(x.astype(np.bool_), starts)
        else:
            out[name] = np.add.reduceat(x.astype(np.float64), starts) / counts
    return out


class TimeseriesFile:
    """One run's series in one file, appended a chunk at a time (call `append`, then `close`)."""

    def __init__(
        self, path: str | Path, fmt: str = "parquet", columns: Sequence[str] = TIMESERIES_COLUMNS
    ) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"unknown time-series format {fmt!r}; expected parquet or csv")
        self.path, self.fmt, self.columns = Path(path), fmt, check_columns(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.schema = schema(self.columns, fmt)
        self.rows = 0
        self._writer: Any = None

    def table(self, columns: Mapping[str, npt.ArrayLike]) -> pa.Table:
        """A chunk as an Arrow table of the file's types (a copy: the caller may reuse its arrays)."""
        import pyarrow as pa

        arrays = [pa.array(np.asarray(columns[c]).astype(_dtype(c, self.fmt))) for c in self.columns]
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def write(self, table: pa.Table) -> None:
        if self._writer is None:
            self._writer = self._open()
        self._writer.write_table(table)
        self.rows += table.num_rows

    def _open(self) -> Any:
        if self.fmt == "parquet":
            import pyarrow.parquet as pq

            floats = [c for c in self.columns if c not in FLAGS and c != "mode"]
            return pq.ParquetWriter(
                self.path, self.schema, compression="zstd", compression_level=ZSTD_LEVEL,
                use_dictionary=False,
                use_byte_stream_split=floats, write_statistics=["t_utc"],
            )  # fmt: skip
        import pyarrow.csv as pcsv

        return pcsv.CSVWriter(self.path, self.schema)

    def close(self) -> Path:
        if self._writer is None:  # nothing appended: an empty file of the schema
            self._writer = self._open()
        self._writer.close()
        return self.path


class WriterThread:
    """Writes tables to their files on a thread of its own, so that the simulation of the next chunk runs
    while this one is compressed (Arrow releases the interpreter while it encodes). The queue holds a few
    chunks: memory stays bounded if the disk is slower than the simulation. An error of the thread is
    raised in the caller at its next `put` or at `close`."""

    def __init__(self, depth: int = 4, on_written: Any = None) -> None:
        self._queue: queue.Queue[tuple[TimeseriesFile, pa.Table] | None] = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._on_written = on_written
        self._thread = threading.Thread(target=self._run, name="timeseries-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # drain: the caller is told at its next put
            file, table = item
            try:
                file.write(table)
                if self._on_written is not None:
                    self._on_written(table.num_rows)
            except BaseException as exc:  # reported to the caller
                self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def put(self, file: TimeseriesFile, table: pa.Table) -> None:
        self._raise()
        try:
            self._queue.put((file, table), timeout=WRITE_TIMEOUT_S)
        except queue.Full:
            raise OSError(f"writing {file.path} did not progress for {WRITE_TIMEOUT_S:g} s") from None

    def close(self) -> None:
        """Wait for the queued chunks (within the deadline), then stop the thread."""
        try:
            self._queue.put(None, timeout=WRITE_TIMEOUT_S)
        except queue.Full:
            raise OSError(f"the time-series writer did not progress for {WRITE_TIMEOUT_S:g} s") from None
        self._thread.join(timeout=WRITE_TIMEOUT_S)
        if self._thread.is_alive():
            raise OSError(f"the time-series writer did not finish within {WRITE_TIMEOUT_S:g} s")
        self._raise()
