"""Day-ahead weather files: per local date, an IPMA idWeatherType."""

from __future__ import annotations

import csv
import datetime as dt
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from simulator.profiles.base import ProfileError, quoted
from simulator.profiles.csv_reader import check_text

if TYPE_CHECKING:
    pass

FloatArray = NDArray[np.float64]
PathLike = str | Path

IPMA_WEATHER_TYPES = frozenset({-99, *range(31)})
"""The idWeatherType values of IPMA's weather-type-classe.json (-99 and 0 mean no information)."""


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
    check_text(p, name)
    try:
        with p.open(encoding="utf-8-sig", newline="") as fh:
            rows = list(csv.reader(fh))
    except (csv.Error, UnicodeDecodeError, OSError) as exc:  # a field over csv's 128 kB limit, bad bytes
        raise ProfileError(f"{name}: not a readable CSV file ({quoted(exc, 80)[1:-1]})") from exc
    header = [h.strip() for h in rows[0]]
    lower = [h.lower() for h in header]
    if "date" not in lower or "idweathertype" not in lower:
        raise ProfileError(
            f"{name}: need the columns date,idWeatherType; header is {quoted(','.join(header))}"
        )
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
                f"{name}: unparsable date {quoted(text_d)} at line {n} (expected YYYY-MM-DD)"
            ) from None
        try:
            kind = int(text_w)
        except ValueError:
            raise ProfileError(
                f"{name}: weather type {quoted(text_w)} at line {n} is not an integer"
            ) from None
        if kind not in IPMA_WEATHER_TYPES:
            raise ProfileError(f"{name}: unknown IPMA weather type {kind} at line {n} (known: -99, 0..30)")
        if day in out:
            raise ProfileError(f"{name}: date {day.isoformat()} repeated at line {n}")
        out[day] = kind
    if not out:
        raise ProfileError(f"{name}: no weather rows")
    return out
