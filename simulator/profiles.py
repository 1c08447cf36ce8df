"""PV, load and weather profiles for the offline simulator.

Everything the simulation engine consumes comes through here, as a `Profiles` on a uniform grid of the
control period:

- PV from a CSV file, as AC power [W] or as irradiance [W/m2] turned into AC power with pvlib for the
  configured array (`pv_from_irradiance`), or the embedded demo week (`demo_week`);
- load from a CSV file [W] or a standard profile scaled to an annual consumption (`standard_load`);
- the day-ahead weather of the simulation, from a weather-type file (`read_weather_file`) or from the
  "oracle" that looks at each day's own PV energy (`oracle_weather`).

Conventions (see docs/architecture.md): times are UTC seconds since 1970-01-01 (`t_utc`), each profile
value describes the step that starts at its timestamp, PV power is AC and positive for generation (small
negative values at night are inverter consumption and are kept).

CSV files are read by one strict reader: a header row, a timestamp column (auto-detected by name, else
the first column; ISO 8601 with or without a UTC offset, naive ones read as UTC or in `tz`, or Unix
seconds), steps from 1 s to 15 min, possibly irregular. Bad input raises `ProfileError` with a one-line
reason that names the file and the offending line.

Resampling rule (`resample`): an output step takes the mean of the input samples whose timestamps fall
inside it when there are any (downsampling), otherwise the linear interpolation of the input at the start
of the step (upsampling). On the input's own grid the series is returned unchanged.

pandas and pvlib are imported only by the functions that need them, so that loading the demo week stays
fast.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import functools
import math
import re
import zoneinfo
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import pandas as pd

    from config.schema import Site

FloatArray = NDArray[np.float64]
PathLike = str | Path

# --- limits and defaults --------------------------------------------------------------------------------

MIN_STEP_S = 1.0
"""Shortest accepted step of a CSV series [s]."""
MAX_STEP_S = 900.0
"""Longest accepted typical (median) step of a CSV series [s]."""
STEP_JITTER_S = 0.1
"""Tolerance on the shortest step, for loggers whose timestamps jitter [s]."""
MAX_GAP_S = 900.0
"""Longest accepted interval between consecutive timestamps of a simulation input [s]."""
MAX_NAN_RUN_S = 900.0
"""Longest hole of missing values that is interpolated in a simulation input [s]; longer is an error."""

DEFAULT_ANNUAL_LOAD_KWH = 17_500.0
"""Default annual consumption of the standard load [kWh/year].

With it the demo week's load (368 kWh) is 2.7 times the week's PV energy (136 kWh), the ratio implied
by the paper's SCR (58.6 %) and SSR (21.8 %) for the same week (SCR / SSR = E_load / E_PV).
"""
DEFAULT_CLOUDY_THRESHOLD = 0.75
"""The oracle calls a day cloudy when its clear-sky index is below this [-]."""
DEFAULT_TEMP_AIR_C = 15.0
"""Air temperature used when an irradiance profile has none [degC]."""
DEFAULT_WIND_SPEED_M_S = 1.0
"""Wind speed of the cell-temperature model [m/s]."""
DEFAULT_ALBEDO = 0.2
"""Ground albedo of the transposition [-]."""
DC_LOSS_PCT = 8.77
"""DC losses of the PVWatts model [%]: pvlib `pvwatts_losses` with soiling 2, mismatch 2, wiring 2,
connections 0.5, LID 1.5, nameplate 1, and no shading, snow, ageing or availability loss (those are
energy, not power, derates)."""
MODULE_TEMPERATURE_MODEL = "open_rack_glass_polymer"
"""SAPM cell-temperature parameters (rack-mounted roof array)."""
INVERTER_ETA_REF = 0.9637
"""Reference efficiency of the PVWatts inverter curve [-] (pvlib default)."""

LOAD_STEP_S = 900.0
"""Step of the standard load profile [s] (the DSO's standard profiles are 15-min averages)."""

# --- the embedded demo week -----------------------------------------------------------------------------

DEMO_DIR = Path(__file__).resolve().parent / "demo"
DEMO_PV_FILE = DEMO_DIR / "demo_week_pv.npz"
DEMO_WEATHER_FILE = DEMO_DIR / "weather.csv"
DEMO_TIMEZONE = "Europe/Lisbon"
DEMO_START_UTC = dt.datetime(2018, 1, 1, tzinfo=dt.UTC).timestamp()  # Lisbon local time = UTC in January
DEMO_DAYS = 7
DEMO_PERIOD_S = 2.0
DEMO_NAMEPLATE_W = 6740.0
DEMO_SAMPLES = round(DEMO_DAYS * 86400 / DEMO_PERIOD_S)

IPMA_WEATHER_TYPES = frozenset({-99, *range(31)})
"""The idWeatherType values of IPMA's weather-type-classe.json (-99 and 0 mean no information)."""


class ProfileError(ValueError):
    """A profile or weather input that cannot be used; the message is one line naming the file."""


def _q(value: object, limit: int = 40) -> str:
    """`repr` of a value from the input, on one line and cut short: a message never echoes a huge input."""
    text = " ".join(str(value).split())
    return repr(text if len(text) <= limit else text[: limit - 5] + "[...]")


def _names(names: Sequence[object], limit: int = 8) -> str:
    shown = ", ".join(_q(n, 24)[1:-1] for n in list(names)[:limit])
    return shown + (f" ... ({len(names)} in all)" if len(names) > limit else "")


YEAR_MIN, YEAR_MAX = 1900, 2199
"""Timestamps of profiles lie in these years (pandas' nanosecond times span 1677..2262)."""
T_MIN_UTC = dt.datetime(YEAR_MIN, 1, 1, tzinfo=dt.UTC).timestamp()
T_MAX_UTC = dt.datetime(YEAR_MAX + 1, 1, 1, tzinfo=dt.UTC).timestamp()

PV_W_MIN_FACTOR, PV_W_MAX_FACTOR = -0.2, 2.0
"""Physically possible AC PV power, as factors of `site.pv.nameplate_w` (night draw; cloud enhancement)."""
GHI_W_M2_RANGE = (-50.0, 2000.0)
"""Physically possible irradiance [W/m2] (the solar constant is 1361 W/m2; cloud enhancement ~1800)."""
TEMP_AIR_C_RANGE = (-90.0, 70.0)
LOAD_W_RANGE = (-1000.0, 1e7)
"""A building's load [W]: meter noise below 0, at most 10 MW."""
ANNUAL_LOAD_KWH_MAX = LOAD_W_RANGE[1] * 8.766  # 10 MW for a year [kWh]


# --- the profiles ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Profiles:
    """PV and load on one uniform grid of the control period.

    Attributes
    ----------
    t_utc : numpy.ndarray
        Start of each step, seconds since 1970-01-01 UTC [s], uniform step `period_s`.
    period_s : float
        Step of the grid [s].
    pv_w : numpy.ndarray
        AC PV power [W], positive = generation.
    load_w : numpy.ndarray
        Load power [W].
    pv_source, load_source : str
        Human descriptions for reports.
    tz : str
        IANA zone of the local time; naive datetimes given to `window` are read in it.
    """

    t_utc: FloatArray
    period_s: float
    pv_w: FloatArray
    load_w: FloatArray
    pv_source: str
    load_source: str
    tz: str = "UTC"

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("t_utc", "pv_w", "load_w"):
            a = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            if a.ndim != 1:
                raise ValueError(f"Profiles.{name} must be one-dimensional")
            arrays[name] = a
        n = len(arrays["t_utc"])
        if any(len(a) != n for a in arrays.values()):
            raise ValueError("Profiles arrays differ in length")
        if not self.period_s > 0:
            raise ValueError(f"Profiles.period_s must be positive, got {self.period_s}")
        if n > 1 and not np.allclose(np.diff(arrays["t_utc"]), self.period_s, rtol=0, atol=1e-6):
            raise ValueError(f"Profiles.t_utc is not a uniform grid of {self.period_s:g} s")
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        object.__setattr__(self, "period_s", float(self.period_s))

    def __len__(self) -> int:
        return len(self.t_utc)

    @property
    def end_utc(self) -> float:
        """End of the last step, seconds since 1970-01-01 UTC [s]."""
        return float(self.t_utc[-1] + self.period_s) if len(self.t_utc) else math.nan

    @property
    def pv_kwh(self) -> float:
        """PV energy over the profiles [kWh] (night consumption included)."""
        return float(self.pv_w.sum() * self.period_s / 3.6e6)

    @property
    def load_kwh(self) -> float:
        """Load energy over the profiles [kWh]."""
        return float(self.load_w.sum() * self.period_s / 3.6e6)

    def window(self, start: dt.datetime | None, end: dt.datetime | None) -> Profiles:
        """The steps that start in [start, end).

        Parameters
        ----------
        start, end : datetime.datetime or None
            Bounds; None leaves that side open. Naive datetimes are local times of `tz`.

        Returns
        -------
        Profiles
            A new `Profiles` over the selected steps.

        Raises
        ------
        ProfileError
            When no step falls inside the window.
        """
        zone = zoneinfo.ZoneInfo(self.tz)
        lo = -math.inf if start is None else _timestamp(start, zone)
        hi = math.inf if end is None else _timestamp(end, zone)
        keep = (self.t_utc >= lo - 1e-6) & (self.t_utc < hi - 1e-6)
        if not keep.any():
            raise ProfileError(
                f"the window {_span_text(start, end)} selects no step of the profiles, which cover "
                f"{_iso(self.t_utc[0])} .. {_iso(self.end_utc)}"
                if len(self.t_utc)
                else "the profiles are empty"
            )
        return dataclasses.replace(
            self, t_utc=self.t_utc[keep], pv_w=self.pv_w[keep], load_w=self.load_w[keep]
        )


def _timestamp(t: dt.datetime, zone: dt.tzinfo) -> float:
    return (t if t.tzinfo is not None else t.replace(tzinfo=zone)).timestamp()


def _iso(t_utc: float) -> str:
    return dt.datetime.fromtimestamp(t_utc, dt.UTC).isoformat().replace("+00:00", "Z")


def _span_text(start: dt.datetime | None, end: dt.datetime | None) -> str:
    return f"{start.isoformat() if start else '-inf'} .. {end.isoformat() if end else '+inf'}"


# --- the CSV reader -------------------------------------------------------------------------------------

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
                f"{self.name}: no column {_q(wanted)}; columns found: {_names(self.frame.columns)}"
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
            f"(columns found: {_names(self.frame.columns)})"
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
                f"{self.name}: unparsable value {_q(raw.iloc[i])} in column {_q(column)} at line {_line(i)}"
            )
        inf = np.flatnonzero(np.isinf(num))
        if len(inf):
            i = int(inf[0])
            raise ProfileError(
                f"{self.name}: non-finite value {_q(raw.iloc[i])} in column {_q(column)} at line {_line(i)}"
            )
        nan = np.isnan(num)
        if not nan.any():
            return num
        if nan.all():
            raise ProfileError(f"{self.name}: column {_q(column)} holds no value")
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
                    f"{self.name}: column {_q(column)} has {b - a + 1} missing value(s) at lines "
                    f"{_line(a)}..{_line(b)} ({_iso(t[a])} .. {_iso(t[b])}), a hole of {span[k]:g} s, "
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
                f"{self.name}: {what} {values[i]:.6g} at line {_line(i)} (column {_q(column)}) is outside "
                f"the physically possible {lo:g} .. {hi:g} ({bound})"
            )


def _looks_like_data(field: str) -> bool:
    f = field.strip()
    if _NUMBER_RE.match(f):
        return True
    return bool(re.match(r"^\d{4}-\d{2}-\d{2}([ T]\d{2}:\d{2}.*)?$", f))


def _check_text(path: Path, name: str) -> None:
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


def _open_csv(path: PathLike, *, tz: str | None, max_gap_s: float) -> _Csv:
    """Read a CSV file and check its structure and its timestamps."""
    import pandas as pd

    name = str(path)
    p = Path(path)
    _check_text(p, name)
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
            f"{name}: only one column ({_q(header[0])}); need a timestamp column and a value column, "
            "comma-separated"
        )
    if all(_looks_like_data(c) for c in header):
        raise ProfileError(f"{name}: no header row (line 1 looks like data: {_q(','.join(header))})")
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
        raise ProfileError(f"{name}: empty timestamp in column {_q(col)} at line {_line(int(empty[0]))}")
    numeric = pd.to_numeric(raw, errors="coerce")
    if not np.isnan(numeric.iloc[0]):  # Unix seconds
        bad = np.flatnonzero(numeric.isna().to_numpy())
        if len(bad):
            i = int(bad[0])
            raise ProfileError(
                f"{name}: unparsable timestamp {_q(raw.iloc[i])} at line {_line(i)} "
                "(the column holds Unix seconds)"
            )
        t = np.asarray(numeric.to_numpy(dtype=np.float64), dtype=np.float64)
        out = np.flatnonzero(~((t >= T_MIN_UTC) & (t < T_MAX_UTC)))
        if len(out):
            i = int(out[0])
            raise ProfileError(
                f"{name}: timestamp {_q(raw.iloc[i])} at line {_line(i)} is outside the years "
                f"{YEAR_MIN}..{YEAR_MAX} (the column holds Unix seconds)"
            )
        return t
    iso_like = raw.str.match(r"^\d{4}-\d{2}-\d{2}").to_numpy()
    if not iso_like.all():
        i = int(np.flatnonzero(~iso_like)[0])
        raise ProfileError(
            f"{name}: unparsable timestamp {_q(raw.iloc[i])} in column {_q(col)} at line {_line(i)} "
            "(expected ISO 8601, e.g. 2018-01-01T00:00:00Z, or Unix seconds)"
        )
    years = raw.str.slice(0, 4).astype(int).to_numpy()
    out = np.flatnonzero((years < YEAR_MIN) | (years > YEAR_MAX))
    if len(out):
        i = int(out[0])
        raise ProfileError(
            f"{name}: timestamp {_q(raw.iloc[i])} at line {_line(i)} is outside the years "
            f"{YEAR_MIN}..{YEAR_MAX}"
        )
    aware = raw.str.contains(_OFFSET_RE, regex=True).to_numpy()
    if aware.any() and not aware.all():
        i = int(np.flatnonzero(aware != aware[0])[0])
        has = "has" if aware[i] else "has no"
        raise ProfileError(
            f"{name}: timestamp {_q(raw.iloc[i])} at line {_line(i)} {has} UTC offset, unlike line 2; "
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
            f"{name}: unparsable timestamp {_q(raw.iloc[i])} in column {_q(col)} at line {_line(i)} "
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
                f"{name}: local time {_q(raw.iloc[i])} at line {_line(i)} does not exist or is ambiguous in "
                f"{zone} (daylight-saving change); give timestamps with a UTC offset"
            ) from None
    return np.asarray(index.as_unit("ns").asi8, dtype=np.float64) / 1e9


def _check_steps(t: FloatArray, raw: pd.Series, name: str, max_gap_s: float) -> float:
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        if d[i - 1] == 0:
            raise ProfileError(
                f"{name}: duplicated timestamp {_q(raw.iloc[i])} at line {_line(i)} "
                f"(same instant as line {_line(i - 1)})"
            )
        raise ProfileError(
            f"{name}: timestamps not sorted: line {_line(i)} ({_q(raw.iloc[i])}) is earlier than "
            f"line {_line(i - 1)} ({_q(raw.iloc[i - 1])})"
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
            f"{name}: gap of {d[i - 1]:g} s between line {_line(i - 1)} ({_q(raw.iloc[i - 1])}) and "
            f"line {_line(i)} ({_q(raw.iloc[i])}), longer than max_gap_s={max_gap_s:g}"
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
    table = _open_csv(path, tz=tz, max_gap_s=max_gap_s)
    name = table.pick(column, (), "values")
    return table.t_utc, table.values(name, max_nan_run_s=max_nan_run_s)


# --- resampling -----------------------------------------------------------------------------------------


def resample(
    t_utc: ArrayLike, values: ArrayLike, period_s: float, start_utc: float, end_utc: float
) -> tuple[FloatArray, FloatArray]:
    """Resample a series onto the uniform grid [start_utc, end_utc) of step `period_s`.

    An output step takes the mean of the input samples that fall inside it when there are any
    (downsampling), otherwise the linear interpolation of the input at the start of the step
    (upsampling). A series already on the output grid comes back unchanged. The input's first and last
    values are held for at most one input step beyond its ends.

    Parameters
    ----------
    t_utc : array_like
        Input timestamps, strictly increasing, seconds since 1970-01-01 UTC [s].
    values : array_like
        Input values, any unit.
    period_s : float
        Output step [s].
    start_utc, end_utc : float
        Output span [s]; the last step is the last one that ends by `end_utc`.

    Returns
    -------
    t_out : numpy.ndarray
        Start of each output step [s].
    v_out : numpy.ndarray
        Output values, in the input's unit.

    Raises
    ------
    ProfileError
        When the output span is not covered by the input.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.ndim != 1 or t.shape != v.shape or len(t) == 0:
        raise ProfileError("resample: t_utc and values must be equal-length, non-empty 1-D arrays")
    if not period_s > 0:
        raise ProfileError(f"resample: period_s must be positive, got {period_s}")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise ProfileError("resample: t_utc must be strictly increasing")
    n = math.floor((end_utc - start_utc) / period_s + 1e-9)
    if n < 1:
        raise ProfileError(f"resample: the span {_iso(start_utc)} .. {_iso(end_utc)} holds no step")
    grid = start_utc + np.arange(n, dtype=np.float64) * period_s
    reach = float(np.median(np.diff(t))) if len(t) > 1 else period_s
    if grid[0] < t[0] - reach - 1e-6 or grid[-1] > t[-1] + reach + 1e-6:
        raise ProfileError(
            f"resample: the series covers {_iso(t[0])} .. {_iso(t[-1])}, not the requested "
            f"{_iso(start_utc)} .. {_iso(end_utc)}"
        )
    out = np.interp(grid, t, v)
    k = np.floor((t - start_utc) / period_s + 1e-9).astype(np.int64)
    inside = (k >= 0) & (k < n)
    counts = np.bincount(k[inside], minlength=n)
    sums = np.bincount(k[inside], weights=v[inside], minlength=n)
    has = counts > 0
    out[has] = sums[has] / counts[has]
    return grid, out


def _resample_word(input_step_s: float, period_s: float) -> str:
    if math.isclose(input_step_s, period_s, rel_tol=1e-6):
        return f"at {period_s:g} s"
    how = "averaged" if period_s > input_step_s else "interpolated"
    return f"{how} {input_step_s:g} s -> {period_s:g} s"


# --- local time without pandas --------------------------------------------------------------------------


def _utc_offsets_s(t_utc: FloatArray, tz: str | dt.tzinfo) -> FloatArray:
    """UTC offset in force at each instant [s], exact for zones whose changes fall on quarter hours."""
    zone = zoneinfo.ZoneInfo(tz) if isinstance(tz, str) else tz
    quarter = np.floor(np.asarray(t_utc, dtype=np.float64) / 900.0)
    keys, inverse = np.unique(quarter, return_inverse=True)
    offsets = np.empty(len(keys))
    for j, q in enumerate(keys):
        off = dt.datetime.fromtimestamp(float(q) * 900.0, dt.UTC).astimezone(zone).utcoffset()
        offsets[j] = off.total_seconds() if off is not None else 0.0
    return offsets[inverse.reshape(-1)]


def _local_days(t_utc: FloatArray, tz: str | dt.tzinfo) -> NDArray[np.int64]:
    """Local calendar day of each instant, as days since 1970-01-01."""
    local = np.asarray(t_utc, dtype=np.float64) + _utc_offsets_s(t_utc, tz)
    return np.floor(local / 86400.0).astype(np.int64)


# --- the standard load ----------------------------------------------------------------------------------

# Relative load power at local hours 0, 1, ..., 24 of the three day types of a small services building on
# the low-voltage network (offices, teaching rooms, a canteen): the working day rises from 07:00, holds a
# plateau from 09:00 to 18:00 with a dip at lunch, and falls through the evening; Saturday is a reduced
# morning; Sundays and public holidays keep only the base load (servers, fridges, ventilation, lighting
# of common areas) with a small daytime hump. Every shape has the same value at midnight, so day types
# join without a step.
_SHAPE_WORKDAY = (
    0.42, 0.40, 0.38, 0.38, 0.38, 0.40, 0.48, 0.68, 0.98, 1.22, 1.32, 1.35, 1.30,
    1.22, 1.30, 1.34, 1.32, 1.25, 1.15, 1.02, 0.85, 0.68, 0.55, 0.46, 0.42,
)  # fmt: skip
_SHAPE_SATURDAY = (
    0.42, 0.40, 0.38, 0.38, 0.38, 0.39, 0.43, 0.52, 0.66, 0.80, 0.88, 0.92, 0.90,
    0.84, 0.76, 0.72, 0.70, 0.70, 0.72, 0.72, 0.66, 0.58, 0.50, 0.45, 0.42,
)  # fmt: skip
_SHAPE_SUNDAY = (
    0.42, 0.40, 0.38, 0.37, 0.37, 0.37, 0.39, 0.43, 0.49, 0.55, 0.60, 0.62, 0.62,
    0.58, 0.55, 0.54, 0.54, 0.56, 0.60, 0.62, 0.59, 0.54, 0.48, 0.44, 0.42,
)  # fmt: skip
# Seasonal factor 1 + A1 cos(2 pi (d - D1) / Y) + A2 cos(4 pi (d - D2) / Y), d = day of year: a winter
# maximum in mid-January (heating, lighting), a small summer hump in July (cooling), minima in spring and
# autumn: about 1.17 in January, 0.95 in April and October, 0.93 in July.
_SEASON_A1, _SEASON_D1 = 0.12, 15.0
_SEASON_A2, _SEASON_D2 = 0.05, 200.0


def _easter(year: int) -> dt.date:
    """Gregorian Easter Sunday (anonymous Gregorian algorithm)."""
    a, b, c = year % 19, year // 100, year % 100
    d, e = b // 4, b % 4
    g = (8 * b + 13) // 25
    h = (19 * a + b - d - g + 15) % 30
    i, k = c // 4, c % 4
    m = (32 + 2 * e + 2 * i - h - k) % 7
    n = (a + 11 * h + 22 * m) // 451
    month, day = divmod(h + m - 7 * n + 114, 31)
    return dt.date(year, month, day + 1)


def portuguese_holidays(year: int) -> set[dt.date]:
    """The national public holidays of Portugal in `year` (the 2016 calendar; Carnival excluded).

    Parameters
    ----------
    year : int
        Calendar year.

    Returns
    -------
    set of datetime.date
        New Year, Good Friday, Easter, Freedom Day, Labour Day, Corpus Christi, Portugal Day,
        Assumption, Republic Day, All Saints, Restoration of Independence, Immaculate Conception,
        Christmas.
    """
    easter = _easter(year)
    fixed = [(1, 1), (4, 25), (5, 1), (6, 10), (8, 15), (10, 5), (11, 1), (12, 1), (12, 8), (12, 25)]
    days = {dt.date(year, m, d) for m, d in fixed}
    days |= {easter - dt.timedelta(days=2), easter, easter + dt.timedelta(days=60)}
    return days


def standard_load_15min(year: int, annual_kwh: float, tz: str) -> tuple[FloatArray, FloatArray]:
    """The standard load of one local calendar year as 15-min means.

    Parameters
    ----------
    year : int
        Local calendar year.
    annual_kwh : float
        Energy of the year [kWh]; the profile sums to it exactly.
    tz : str
        IANA zone of the local time that the daily shape follows.

    Returns
    -------
    t_utc : numpy.ndarray
        Start of each 15-min interval, seconds since 1970-01-01 UTC [s] (35,040 intervals, 35,136 in a
        leap year; daylight-saving days keep 23 or 25 local hours).
    load_w : numpy.ndarray
        Mean load power of each interval [W].
    """
    if not annual_kwh > 0:
        raise ProfileError(f"annual load must be positive, got {annual_kwh} kWh")
    zone = zoneinfo.ZoneInfo(tz)
    t0 = dt.datetime(year, 1, 1, tzinfo=zone).timestamp()
    t1 = dt.datetime(year + 1, 1, 1, tzinfo=zone).timestamp()
    t = t0 + np.arange(round((t1 - t0) / LOAD_STEP_S), dtype=np.float64) * LOAD_STEP_S
    mid = t + LOAD_STEP_S / 2
    local = mid + _utc_offsets_s(mid, zone)
    day = np.floor(local / 86400.0).astype(np.int64)
    hour = (local - day * 86400.0) / 3600.0
    weekday = (day + 3) % 7  # 1970-01-01 was a Thursday; Monday = 0
    holidays = np.array([(d - dt.date(1970, 1, 1)).days for d in portuguese_holidays(year)])
    sunday = (weekday == 6) | np.isin(day, holidays)
    hours = np.arange(25.0)
    shape = np.where(
        sunday,
        np.interp(hour, hours, _SHAPE_SUNDAY),
        np.where(
            weekday == 5, np.interp(hour, hours, _SHAPE_SATURDAY), np.interp(hour, hours, _SHAPE_WORKDAY)
        ),
    )
    doy = (day - (dt.date(year, 1, 1) - dt.date(1970, 1, 1)).days).astype(np.float64) + hour / 24.0
    season = (
        1.0
        + _SEASON_A1 * np.cos(2 * np.pi * (doy - _SEASON_D1) / 365.25)
        + _SEASON_A2 * np.cos(4 * np.pi * (doy - _SEASON_D2) / 365.25)
    )
    rel = shape * season
    load = rel * (annual_kwh * 1000.0 / (rel.sum() * LOAD_STEP_S / 3600.0))
    return t, load


def standard_load(t_utc: ArrayLike, annual_kwh: float, tz: str) -> FloatArray:
    """The standard load at given instants, scaled to an annual consumption.

    A documented stand-in for the Portuguese DSO's BTN B standard profile used by the paper (which is not
    available here): a small services building on the low-voltage network, with working-day, Saturday
    and Sunday/holiday daily shapes (Portuguese public holidays count as Sundays) and a seasonal factor,
    as 15-min means over each local calendar year that sum to `annual_kwh`. Between the 15-min means,
    placed at the middle of their intervals, the load is interpolated linearly, which keeps the energy of
    the year.

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s], any step.
    annual_kwh : float
        Annual consumption [kWh/year].
    tz : str
        IANA zone of the local time that the daily shape follows.

    Returns
    -------
    numpy.ndarray
        Load power [W] at each instant.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0)
    zone = zoneinfo.ZoneInfo(tz)
    first = dt.datetime.fromtimestamp(float(t.min()) - 86400, zone).year
    last = dt.datetime.fromtimestamp(float(t.max()) + 86400, zone).year
    parts = [standard_load_15min(y, annual_kwh, tz) for y in range(first, last + 1)]
    mids = np.concatenate([p[0] for p in parts]) + LOAD_STEP_S / 2
    load = np.concatenate([p[1] for p in parts])
    return np.asarray(np.interp(t, mids, load), dtype=np.float64)


# --- PV from irradiance ---------------------------------------------------------------------------------


def _solar_position(t_utc: FloatArray, site: Site) -> tuple[FloatArray, FloatArray]:
    """Apparent zenith and azimuth [deg], computed on a grid of at most 60 s and interpolated."""
    import pandas as pd
    import pvlib

    lo, hi = float(t_utc.min()), float(t_utc.max())
    grid = np.arange(math.floor(lo / 60.0) * 60.0, math.ceil(hi / 60.0) * 60.0 + 60.0, 60.0)
    use_grid = len(grid) < len(t_utc)
    times = grid if use_grid else t_utc
    index = pd.DatetimeIndex(pd.to_datetime(np.round(times * 1e3).astype(np.int64), unit="ms", utc=True))
    pos = pvlib.solarposition.get_solarposition(
        index, site.latitude_deg, site.longitude_deg, altitude=site.altitude_m
    )
    zenith = pos["apparent_zenith"].to_numpy(dtype=np.float64)
    azimuth = pos["azimuth"].to_numpy(dtype=np.float64)
    if not use_grid:
        return zenith, azimuth
    unwrapped = np.rad2deg(np.unwrap(np.deg2rad(azimuth)))
    return np.interp(t_utc, grid, zenith), np.mod(np.interp(t_utc, grid, unwrapped), 360.0)


def _day_of_year(t_utc: FloatArray) -> FloatArray:
    days = np.floor(t_utc / 86400.0).astype("datetime64[D]")
    year_start = days.astype("datetime64[Y]").astype("datetime64[D]")
    return np.asarray((days - year_start).astype(np.float64), dtype=np.float64) + 1.0


def _cell_temperature(
    t_utc: FloatArray, poa_w_m2: FloatArray, temp_air_c: FloatArray, wind_speed_m_s: float
) -> FloatArray:
    """SAPM cell temperature with the thermal inertia of the module (Prilliman et al. 2020) [degC].

    The steady-state SAPM model would follow second-scale irradiance instantly; the module takes
    minutes. Irradiance and air temperature are averaged on a 1-min grid, the SAPM temperature of each
    minute is smoothed by pvlib's `prilliman` model, and the result is interpolated back.
    """
    import pandas as pd
    import pvlib

    params = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"][MODULE_TEMPERATURE_MODEL]
    lo = math.floor(float(t_utc.min()) / 60.0) * 60.0
    n = math.floor((float(t_utc.max()) - lo) / 60.0) + 1
    grid = lo + np.arange(n) * 60.0
    if n < 3:
        return np.asarray(
            pvlib.temperature.sapm_cell(poa_w_m2, temp_air_c, wind_speed_m_s, **params), dtype=np.float64
        )
    k = np.floor((t_utc - lo) / 60.0).astype(np.int64)
    counts = np.bincount(k, minlength=n)
    mean_poa = np.interp(grid + 30.0, t_utc, poa_w_m2)
    mean_air = np.interp(grid + 30.0, t_utc, temp_air_c)
    has = counts > 0
    mean_poa[has] = (np.bincount(k, weights=poa_w_m2, minlength=n) / np.maximum(counts, 1))[has]
    mean_air[has] = (np.bincount(k, weights=temp_air_c, minlength=n) / np.maximum(counts, 1))[has]
    steady = pvlib.temperature.sapm_cell(mean_poa, mean_air, wind_speed_m_s, **params)
    index = pd.DatetimeIndex(pd.to_datetime((grid + 30.0).astype(np.int64), unit="s", utc=True))
    wind = pd.Series(np.full(n, wind_speed_m_s), index=index)
    smooth = pvlib.temperature.prilliman(pd.Series(steady, index=index), wind).to_numpy(dtype=np.float64)
    smooth = np.where(np.isfinite(smooth), smooth, steady)
    return np.asarray(np.interp(t_utc, grid + 30.0, smooth), dtype=np.float64)


def pv_from_irradiance(
    t_utc: ArrayLike,
    ghi: ArrayLike,
    site: Site,
    *,
    dni: ArrayLike | None = None,
    dhi: ArrayLike | None = None,
    temp_air: ArrayLike | float | None = None,
    wind_speed_m_s: float = DEFAULT_WIND_SPEED_M_S,
    albedo: float = DEFAULT_ALBEDO,
    dc_loss_pct: float = DC_LOSS_PCT,
) -> FloatArray:
    """AC power of the site's PV array from horizontal irradiance, with pvlib.

    The chain: solar position (NREL SPA, on a grid of at most 60 s, interpolated); decomposition of GHI
    into DNI and DHI with Erbs where they are not given (or NaN); Hay-Davies transposition to the plane
    of the array (tilt, azimuth of `site.pv`); the physical incidence-angle modifier on the beam; SAPM
    cell temperature (open rack) smoothed by the module's thermal inertia (Prilliman); PVWatts DC
    (`site.pv.nameplate_w` at 1000 W/m2 and 25 degC, `site.pv.temperature_coefficient_per_c`) less
    `dc_loss_pct`; PVWatts inverter (`site.pv.inverter_efficiency`, DC rating = nameplate).

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s], increasing; any step.
    ghi : array_like
        Global horizontal irradiance [W/m2]; negative values (night offsets) count as 0.
    site : config.schema.Site
        Location and array.
    dni, dhi : array_like, optional
        Direct normal and diffuse horizontal irradiance [W/m2]; used only when both are given.
    temp_air : array_like or float, optional
        Air temperature [degC]; default `DEFAULT_TEMP_AIR_C`.
    wind_speed_m_s : float, default 1
        Wind speed of the cell-temperature model [m/s].
    albedo : float, default 0.2
        Ground reflectance [-].
    dc_loss_pct : float, default `DC_LOSS_PCT`
        DC system losses [%].

    Returns
    -------
    numpy.ndarray
        AC power [W], 0 at night; NaN where `ghi` is NaN.
    """
    import pvlib

    t = np.asarray(t_utc, dtype=np.float64)
    g = np.clip(np.asarray(ghi, dtype=np.float64), 0.0, None)
    if t.ndim != 1 or t.shape != g.shape:
        raise ValueError("pv_from_irradiance: t_utc and ghi must be 1-D arrays of equal length")
    if t.size == 0:
        return np.zeros(0)
    pv = site.pv
    zenith, azimuth = _solar_position(t, site)
    doy = _day_of_year(t)
    dni_extra = np.asarray(pvlib.irradiance.get_extra_radiation(doy), dtype=np.float64)
    erbs = pvlib.irradiance.erbs(g, zenith, doy)
    b = np.asarray(erbs["dni"], dtype=np.float64)
    d = np.asarray(erbs["dhi"], dtype=np.float64)
    if dni is not None and dhi is not None:
        given_b = np.clip(np.asarray(dni, dtype=np.float64), 0.0, None)
        given_d = np.clip(np.asarray(dhi, dtype=np.float64), 0.0, None)
        ok = np.isfinite(given_b) & np.isfinite(given_d)
        b = np.where(ok, given_b, b)
        d = np.where(ok, given_d, d)
    up = zenith < 90.0
    b = np.where(up, b, 0.0)
    d = np.where(up, d, 0.0)
    sky = pvlib.irradiance.haydavies(
        pv.tilt_deg, pv.azimuth_deg, d, b, dni_extra, solar_zenith=zenith, solar_azimuth=azimuth
    )
    ground = pvlib.irradiance.get_ground_diffuse(pv.tilt_deg, g, albedo=albedo)
    aoi = pvlib.irradiance.aoi(pv.tilt_deg, pv.azimuth_deg, zenith, azimuth)
    beam = np.clip(b * np.cos(np.deg2rad(aoi)), 0.0, None) * np.where(up, 1.0, 0.0)
    iam = np.nan_to_num(np.asarray(pvlib.iam.physical(aoi), dtype=np.float64), nan=0.0)
    poa = beam + np.asarray(sky, dtype=np.float64) + np.asarray(ground, dtype=np.float64)
    effective = beam * iam + (poa - beam)
    if temp_air is None:
        air = np.full_like(t, DEFAULT_TEMP_AIR_C)
    else:
        air = np.broadcast_to(np.asarray(temp_air, dtype=np.float64), t.shape).astype(np.float64)
        air = np.where(np.isfinite(air), air, DEFAULT_TEMP_AIR_C)
    cell = _cell_temperature(t, np.nan_to_num(poa), air, wind_speed_m_s)
    pdc = pvlib.pvsystem.pvwatts_dc(effective, cell, pv.nameplate_w, pv.temperature_coefficient_per_c)
    pdc = np.asarray(pdc, dtype=np.float64) * (1.0 - dc_loss_pct / 100.0)
    pac = pvlib.inverter.pvwatts(
        pdc, pv.nameplate_w, eta_inv_nom=pv.inverter_efficiency, eta_inv_ref=INVERTER_ETA_REF
    )
    out = np.asarray(pac, dtype=np.float64)
    out = np.where(np.isnan(g), np.nan, np.clip(np.nan_to_num(out), 0.0, None))
    return out


def clear_sky_pv(t_utc: ArrayLike, site: Site) -> FloatArray:
    """Clear-sky AC power of the site's array [W]: Ineichen with pvlib's Linke turbidity climatology.

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s].
    site : config.schema.Site
        Location and array.

    Returns
    -------
    numpy.ndarray
        Clear-sky AC power [W] at `DEFAULT_TEMP_AIR_C`.
    """
    t = np.asarray(t_utc, dtype=np.float64)
    ghi, dni, dhi = clear_sky_irradiance(t, site)
    return pv_from_irradiance(t, ghi, site, dni=dni, dhi=dhi)


def clear_sky_irradiance(t_utc: ArrayLike, site: Site) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Clear-sky GHI, DNI and DHI [W/m2] at the site (Ineichen, Linke turbidity climatology).

    Parameters
    ----------
    t_utc : array_like
        Instants, seconds since 1970-01-01 UTC [s].
    site : config.schema.Site
        Location.

    Returns
    -------
    ghi, dni, dhi : numpy.ndarray
        Clear-sky irradiance components [W/m2].
    """
    import pandas as pd
    import pvlib

    t = np.asarray(t_utc, dtype=np.float64)
    index = pd.DatetimeIndex(pd.to_datetime(np.round(t * 1e3).astype(np.int64), unit="ms", utc=True))
    loc = pvlib.location.Location(site.latitude_deg, site.longitude_deg, altitude=site.altitude_m)
    cs = loc.get_clearsky(index, model="ineichen")
    ghi, dni, dhi = (
        np.asarray(cs[c].to_numpy(dtype=np.float64), dtype=np.float64) for c in ("ghi", "dni", "dhi")
    )
    return ghi, dni, dhi


# --- the demo week --------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _demo_pv_stored() -> NDArray[np.int16]:
    try:
        with np.load(DEMO_PV_FILE) as data:
            pv = data["pv_w"]
            start, period = float(data["start_utc"]), float(data["period_s"])
    except (OSError, KeyError, ValueError) as exc:
        raise ProfileError(f"{DEMO_PV_FILE.name}: the embedded demo week cannot be read ({exc})") from exc
    if len(pv) != DEMO_SAMPLES or start != DEMO_START_UTC or period != DEMO_PERIOD_S:
        raise ProfileError(f"{DEMO_PV_FILE.name}: unexpected layout of the embedded demo week")
    pv.setflags(write=False)
    return pv  # type: ignore[no-any-return]


def _demo_pv(nameplate_w: float) -> tuple[FloatArray, FloatArray]:
    t = DEMO_START_UTC + np.arange(DEMO_SAMPLES, dtype=np.float64) * DEMO_PERIOD_S
    pv = _demo_pv_stored().astype(np.float64) * (nameplate_w / DEMO_NAMEPLATE_W)
    return t, pv


def _demo_source(nameplate_w: float) -> str:
    return (
        "demo week Évora 2018-01-01..07 (BSRN Payerne 1-min clear-sky index + HOPE Melpitz 1-s "
        f"fluctuations, pvlib), {nameplate_w:.0f} Wp"
    )


def _load_source(annual_kwh: float, tz: str) -> str:
    return f"standard services-building profile (BTN B stand-in), {annual_kwh:,.0f} kWh/year, {tz}"


def demo_week(period_s: float = DEMO_PERIOD_S, site: Site | None = None) -> Profiles:
    """The embedded demo week: 2018-01-01 00:00 to 2018-01-08 00:00 local Évora time.

    PV was built by `simulator/demo/build_demo_week.py` (see simulator/demo/README.md) at 2 s for the
    6.74 kWp array; the load is the standard profile at `DEFAULT_ANNUAL_LOAD_KWH`, generated on the fly.

    Parameters
    ----------
    period_s : float, default 2
        Step of the returned profiles [s]; other steps than 2 s are resampled (`resample`).
    site : config.schema.Site, optional
        When given, PV is scaled to `site.pv.nameplate_w` (the array's location, tilt and azimuth stay
        those of Évora).

    Returns
    -------
    Profiles
        302,400 steps at 2 s (604,800 s / `period_s` otherwise), local zone Europe/Lisbon.
    """
    nameplate = DEMO_NAMEPLATE_W if site is None else site.pv.nameplate_w
    t, pv = _demo_pv(nameplate)
    source = _demo_source(nameplate)
    if not math.isclose(period_s, DEMO_PERIOD_S, rel_tol=1e-9):
        t, pv = resample(t, pv, period_s, DEMO_START_UTC, DEMO_START_UTC + DEMO_DAYS * 86400.0)
    source += ", " + _resample_word(DEMO_PERIOD_S, period_s)
    load = standard_load(t, DEFAULT_ANNUAL_LOAD_KWH, DEMO_TIMEZONE)
    return Profiles(
        t_utc=t,
        period_s=float(period_s),
        pv_w=pv,
        load_w=load,
        pv_source=source,
        load_source=_load_source(DEFAULT_ANNUAL_LOAD_KWH, DEMO_TIMEZONE),
        tz=DEMO_TIMEZONE,
    )


def demo_weather_path() -> Path:
    """The weather-type file of the demo week (date,idWeatherType): cloudy types on days 2-5.

    The cloudy days are the days whose demo PV is cloudy (clear-sky index below the oracle's threshold),
    so the file and the oracle agree on the demo week.
    """
    return DEMO_WEATHER_FILE


# --- weather --------------------------------------------------------------------------------------------


def read_weather_file(path: PathLike) -> dict[dt.date, int]:
    """Read a day-ahead weather file: CSV with the columns date,idWeatherType.

    Parameters
    ----------
    path : str or pathlib.Path
        CSV file, one row per local date (ISO 8601, e.g. 2018-01-02) with the IPMA weather type of
        that day (an integer of the IPMA classes: -99, 0..30). Other columns are ignored.

    Returns
    -------
    dict of datetime.date to int
        The weather type of each date.

    Raises
    ------
    ProfileError
        For a missing, binary or malformed file, an unknown weather type or a repeated date.
    """
    name = str(path)
    p = Path(path)
    _check_text(p, name)
    try:
        with p.open(encoding="utf-8-sig", newline="") as fh:
            rows = list(csv.reader(fh))
    except (csv.Error, UnicodeDecodeError, OSError) as exc:  # a field over csv's 128 kB limit, bad bytes
        raise ProfileError(f"{name}: not a readable CSV file ({_q(exc, 80)[1:-1]})") from exc
    header = [h.strip() for h in rows[0]]
    lower = [h.lower() for h in header]
    if "date" not in lower or "idweathertype" not in lower:
        raise ProfileError(f"{name}: need the columns date,idWeatherType; header is {_q(','.join(header))}")
    di, wi = lower.index("date"), lower.index("idweathertype")
    out: dict[dt.date, int] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) <= max(di, wi):
            raise ProfileError(f"{name}: line {n} has {len(row)} field(s), expected {len(header)}")
        text_d, text_w = row[di].strip(), row[wi].strip()
        try:
            day = dt.date.fromisoformat(text_d)
        except ValueError:
            raise ProfileError(
                f"{name}: unparsable date {_q(text_d)} at line {n} (expected YYYY-MM-DD)"
            ) from None
        try:
            kind = int(text_w)
        except ValueError:
            raise ProfileError(f"{name}: weather type {_q(text_w)} at line {n} is not an integer") from None
        if kind not in IPMA_WEATHER_TYPES:
            raise ProfileError(f"{name}: unknown IPMA weather type {kind} at line {n} (known: -99, 0..30)")
        if day in out:
            raise ProfileError(f"{name}: date {day.isoformat()} repeated at line {n}")
        out[day] = kind
    if not out:
        raise ProfileError(f"{name}: no weather rows")
    return out


@dataclass(frozen=True)
class OracleDay:
    """The oracle's view of one local day.

    Attributes
    ----------
    date : datetime.date
        Local date.
    clear_sky_index : float
        PV energy of the day over the clear-sky PV energy of the same steps [-].
    cloudy : bool
        Whether the index is below the threshold.
    pv_kwh, clear_sky_kwh : float
        The two energies [kWh] (PV counted where positive).
    threshold : float
        The threshold used [-].
    """

    date: dt.date
    clear_sky_index: float
    cloudy: bool
    pv_kwh: float = math.nan
    clear_sky_kwh: float = math.nan
    threshold: float = DEFAULT_CLOUDY_THRESHOLD

    @property
    def source(self) -> str:
        """A one-line description for reports."""
        verdict = "cloudy" if self.cloudy else "not cloudy"
        sign = "<" if self.cloudy else ">="
        return (
            f"oracle: clear-sky index {self.clear_sky_index:.2f} {sign} {self.threshold:g} "
            f"({self.pv_kwh:.1f} of {self.clear_sky_kwh:.1f} kWh) -> {verdict}"
        )


MIN_CLEAR_SKY_KWH_PER_KWP = 0.2
"""Days whose covered clear-sky energy is below this are left out by the oracle [kWh/kWp]."""


def oracle_weather(
    profiles: Profiles, site: Site, threshold: float = DEFAULT_CLOUDY_THRESHOLD
) -> dict[dt.date, OracleDay]:
    """Per local day, whether the day's own PV says it was cloudy (a perfect day-ahead forecast).

    The clear-sky index of a day is its PV energy (positive part) over the clear-sky PV energy of the
    same steps (`clear_sky_pv`, computed on a grid of at most 60 s). Days partly covered by the
    profiles use the covered steps only; days with almost no daylight covered are left out.

    Parameters
    ----------
    profiles : Profiles
        The simulated PV.
    site : config.schema.Site
        Location, array and time zone (local days are days of `site.timezone`).
    threshold : float, default 0.75
        A day is cloudy when its clear-sky index is below this [-].

    Returns
    -------
    dict of datetime.date to OracleDay
        One entry per local day with enough daylight.
    """
    t, period = profiles.t_utc, profiles.period_s
    if len(t) == 0:
        return {}
    stride = max(1, math.floor(60.0 / period + 1e-9))
    coarse = t[::stride]
    clear = clear_sky_pv(coarse, site)
    days = _local_days(t, site.tz)
    coarse_days = days[::stride]
    first = int(days.min())
    pv_wh = np.bincount(days - first, weights=np.clip(profiles.pv_w, 0.0, None)) * period / 3600.0
    cs_wh = np.bincount(coarse_days - first, weights=clear, minlength=len(pv_wh)) * period * stride / 3600.0
    out: dict[dt.date, OracleDay] = {}
    floor_wh = MIN_CLEAR_SKY_KWH_PER_KWP * site.pv.nameplate_w
    for j, (e_pv, e_cs) in enumerate(zip(pv_wh, cs_wh, strict=True)):
        if e_cs < floor_wh:
            continue
        day = dt.date(1970, 1, 1) + dt.timedelta(days=first + j)
        index = float(e_pv / e_cs)
        out[day] = OracleDay(day, index, index < threshold, e_pv / 1000.0, e_cs / 1000.0, threshold)
    return out


# --- building the simulation's profiles -----------------------------------------------------------------

_PV_POWER_NAMES = ("pv_w", "pv", "pv_power_w", "power_w", "p_ac_w", "pac_w", "ac_power", "power", "p_w")
_GHI_NAMES = ("ghi", "ghi_w_m2", "global", "global_horizontal")
_TEMP_NAMES = ("temp_air", "air_temperature", "temperature", "t_air", "tamb", "temp_air_c")
_LOAD_NAMES = ("load_w", "load", "load_power_w", "consumption_w", "power_w", "p_w")


def _grid_bounds(
    table_t: FloatArray, step_s: float, period_s: float, start: float | None, end: float | None
) -> tuple[float, float]:
    lo = math.ceil(table_t[0] / period_s - 1e-9) * period_s if start is None else start
    hi = math.floor((table_t[-1] + step_s) / period_s + 1e-9) * period_s if end is None else end
    return lo, hi


def _covered(name: str, t: FloatArray, step_s: float, lo: float, hi: float, period_s: float) -> None:
    last_step = lo + (math.floor((hi - lo) / period_s + 1e-9) - 1) * period_s
    if lo < t[0] - step_s - 1e-6 or last_step > t[-1] + step_s + 1e-6 or hi <= lo:
        raise ProfileError(
            f"{name}: the file covers {_iso(t[0])} .. {_iso(t[-1] + step_s)}, not the simulated "
            f"{_iso(lo)} .. {_iso(hi)}"
        )


def build_profiles(
    site: Site,
    period_s: float,
    *,
    pv_path: PathLike | None = None,
    pv_column: str | None = None,
    pv_kind: Literal["power", "irradiance"] = "power",
    pv_nameplate_w: float | None = None,
    load_path: PathLike | None = None,
    load_column: str | None = None,
    annual_load_kwh: float | None = None,
    start: dt.datetime | None = None,
    end: dt.datetime | None = None,
) -> Profiles:
    """The PV and load profiles of a simulation, on the grid of the control period.

    Parameters
    ----------
    site : config.schema.Site
        The site; its time zone reads naive `start`/`end` and shapes the standard load.
    period_s : float
        Control period [s].
    pv_path : str or pathlib.Path, optional
        PV CSV file; None takes the embedded demo week (`demo_week`). Timestamps without a UTC offset
        are read as UTC. Gaps longer than `MAX_GAP_S` and holes of missing values longer than
        `MAX_NAN_RUN_S` are errors (shorter holes are interpolated).
    pv_column : str, optional
        Column of PV power [W] (`pv_kind="power"`) or of GHI [W/m2] (`"irradiance"`). Default: the only
        value column, else a column with a usual name (pv_w, power, ... / ghi).
    pv_kind : {"power", "irradiance"}, default "power"
        What the PV file holds. Irradiance files may also hold dni and dhi (both, else Erbs decomposes
        GHI) and an air temperature column (temp_air, ...), used when present.
    pv_nameplate_w : float, optional
        Nameplate of the simulated array [W]. A power profile (measured on the site's
        `site.pv.nameplate_w`, and the demo week on 6740 W) is scaled to it; for irradiance it is the
        array size. The caller should use the same nameplate for the ramp limit.
    load_path : str or pathlib.Path, optional
        Load CSV file [W], resampled onto the same grid; it must cover the simulated span.
    load_column : str, optional
        Column of load power; default as for `pv_column` (load_w, load, ...).
    annual_load_kwh : float, optional
        Annual consumption of the standard load used without `load_path` [kWh/year]; default
        `DEFAULT_ANNUAL_LOAD_KWH`.
    start, end : datetime.datetime, optional
        Simulated span [start, end); naive values are local times of the site. Default: what the PV
        covers.

    Returns
    -------
    Profiles
        On the grid of `period_s`, with descriptions of both sources.

    Raises
    ------
    ProfileError
        For unusable files, a span the files do not cover, or inconsistent arguments.
    """
    if not period_s > 0:
        raise ProfileError(f"the control period must be positive, got {period_s}")
    if pv_kind not in ("power", "irradiance"):
        raise ProfileError(f"pv_kind must be 'power' or 'irradiance', got {pv_kind!r}")
    if pv_nameplate_w is not None and not 0 < pv_nameplate_w < math.inf:
        raise ProfileError(f"the PV nameplate must be positive and finite, got {pv_nameplate_w} W")
    if load_path is not None and annual_load_kwh is not None:
        raise ProfileError("give either a load file or an annual consumption, not both")
    zone = site.tz
    lo_req = None if start is None else _timestamp(start, zone)
    hi_req = None if end is None else _timestamp(end, zone)
    if lo_req is not None and hi_req is not None and hi_req <= lo_req:
        raise ProfileError(f"the simulated span is empty: {_span_text(start, end)}")

    if pv_path is None:
        nameplate = pv_nameplate_w or site.pv.nameplate_w
        t_pv, pv = _demo_pv(nameplate)
        step, pv_source = DEMO_PERIOD_S, _demo_source(nameplate)
        week_end = DEMO_START_UTC + DEMO_DAYS * 86400.0
        lo = DEMO_START_UTC if lo_req is None else lo_req
        hi = week_end if hi_req is None else hi_req
        _covered("the demo week", t_pv, step, lo, hi, period_s)
    else:
        table = _open_csv(pv_path, tz=None, max_gap_s=MAX_GAP_S)
        t_pv, step = table.t_utc, table.step_s
        if pv_kind == "power":
            column = table.pick(pv_column, _PV_POWER_NAMES, "PV power")
            pv = table.values(column, max_nan_run_s=MAX_NAN_RUN_S)
            p_n = site.pv.nameplate_w
            bound = f"{PV_W_MIN_FACTOR:g} .. {PV_W_MAX_FACTOR:g} x site.pv.nameplate_w"
            table.check_range(column, pv, PV_W_MIN_FACTOR * p_n, PV_W_MAX_FACTOR * p_n, "PV power [W]", bound)
            pv_source = f"{Path(pv_path).name} column {column!r} (AC power [W], step {step:g} s)"
            if pv_nameplate_w is not None and not math.isclose(pv_nameplate_w, site.pv.nameplate_w):
                pv = pv * (pv_nameplate_w / site.pv.nameplate_w)
                pv_source += f", scaled {site.pv.nameplate_w:.0f} -> {pv_nameplate_w:.0f} Wp"
        else:
            column = table.pick(pv_column, _GHI_NAMES, "GHI")
            ghi = table.values(column, max_nan_run_s=MAX_NAN_RUN_S)
            table.check_range(column, ghi, *GHI_W_M2_RANGE, "irradiance [W/m2]", "on Earth")
            array = site
            if pv_nameplate_w is not None:
                array = site.model_copy(
                    update={"pv": site.pv.model_copy(update={"nameplate_w": pv_nameplate_w})}
                )
            extra = {}
            used = [repr(column)]
            b_col, d_col = table.find("dni"), table.find("dhi")
            if b_col is not None and d_col is not None:
                extra["dni"] = table.values(b_col, max_nan_run_s=MAX_NAN_RUN_S, required=False)
                extra["dhi"] = table.values(d_col, max_nan_run_s=MAX_NAN_RUN_S, required=False)
                table.check_range(b_col, extra["dni"], *GHI_W_M2_RANGE, "irradiance [W/m2]", "on Earth")
                table.check_range(d_col, extra["dhi"], *GHI_W_M2_RANGE, "irradiance [W/m2]", "on Earth")
                used += [repr(b_col), repr(d_col)]
            temp_col = next((c for c in map(table.find, _TEMP_NAMES) if c is not None), None)
            if temp_col is not None:
                extra["temp_air"] = table.values(temp_col, max_nan_run_s=MAX_NAN_RUN_S, required=False)
                table.check_range(
                    temp_col, extra["temp_air"], *TEMP_AIR_C_RANGE, "air temperature [C]", "on Earth"
                )
                used.append(repr(temp_col))
            pv = pv_from_irradiance(
                t_pv, ghi, array, dni=extra.get("dni"), dhi=extra.get("dhi"), temp_air=extra.get("temp_air")
            )
            decomposition = "" if "dni" in extra else ", Erbs"
            pv_source = (
                f"{Path(pv_path).name} irradiance {'+'.join(used)} (step {step:g} s) -> pvlib "
                f"(Hay-Davies{decomposition}, SAPM/Prilliman, PVWatts) for {array.pv.nameplate_w:.0f} Wp"
            )
        lo, hi = _grid_bounds(t_pv, step, period_s, lo_req, hi_req)
        _covered(str(pv_path), t_pv, step, lo, hi, period_s)

    # Only the needed part of the input is resampled (with a margin of one input step on each side).
    sel = (t_pv >= lo - 2 * step) & (t_pv < hi + 2 * step)
    grid, pv_grid = resample(t_pv[sel], pv[sel], period_s, lo, hi)
    pv_source += ", " + _resample_word(step, period_s)

    if load_path is None:
        annual = DEFAULT_ANNUAL_LOAD_KWH if annual_load_kwh is None else annual_load_kwh
        if not 0 < annual <= ANNUAL_LOAD_KWH_MAX:
            raise ProfileError(
                f"the annual load must be positive and at most {ANNUAL_LOAD_KWH_MAX:g} kWh "
                f"(a building's 10 MW all year), got {annual:g} kWh"
            )
        load = standard_load(grid, annual, site.timezone)
        load_source = _load_source(annual, site.timezone)
    else:
        ltable = _open_csv(load_path, tz=None, max_gap_s=MAX_GAP_S)
        lcol = ltable.pick(load_column, _LOAD_NAMES, "load power")
        lvals = ltable.values(lcol, max_nan_run_s=MAX_NAN_RUN_S)
        ltable.check_range(lcol, lvals, *LOAD_W_RANGE, "load [W]", "a building's load")
        _covered(str(load_path), ltable.t_utc, ltable.step_s, lo, hi, period_s)
        _, load = resample(ltable.t_utc, lvals, period_s, lo, hi)
        load_source = (
            f"{Path(load_path).name} column {lcol!r} (load [W], step {ltable.step_s:g} s), "
            + _resample_word(ltable.step_s, period_s)
        )
    return Profiles(
        t_utc=grid,
        period_s=float(period_s),
        pv_w=pv_grid,
        load_w=load,
        pv_source=pv_source,
        load_source=load_source,
        tz=site.timezone,
    )


__all__ = [
    "DEFAULT_ANNUAL_LOAD_KWH",
    "DEFAULT_CLOUDY_THRESHOLD",
    "MAX_GAP_S",
    "MAX_NAN_RUN_S",
    "OracleDay",
    "ProfileError",
    "Profiles",
    "build_profiles",
    "clear_sky_irradiance",
    "clear_sky_pv",
    "demo_weather_path",
    "demo_week",
    "oracle_weather",
    "portuguese_holidays",
    "pv_from_irradiance",
    "read_series_csv",
    "read_weather_file",
    "resample",
    "standard_load",
    "standard_load_15min",
]
