"""The simulator's input series: `Profiles` on one uniform grid of the control period, the input limits
and defaults, and `ProfileError`.

Conventions (see docs/architecture.md): times are UTC seconds since 1970-01-01 (`t_utc`), each profile
value describes the step that starts at its timestamp, PV power is AC and positive for generation (small
negative values at night are inverter consumption and are kept).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from controller import timeutil

if TYPE_CHECKING:
    pass

FloatArray = NDArray[np.float64]
PathLike = str | Path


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


class ProfileError(ValueError):
    """A profile or weather input that cannot be used; the message is one line naming the file."""


def quoted(value: object, limit: int = 40) -> str:
    """`repr` of a value from the input, on one line and cut short: a message never echoes a huge input."""
    text = " ".join(str(value).split())
    return repr(text if len(text) <= limit else text[: limit - 5] + "[...]")


def listed(names: Sequence[object], limit: int = 8) -> str:
    shown = ", ".join(quoted(n, 24)[1:-1] for n in list(names)[:limit])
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
        zone = timeutil.zone(self.tz)
        lo = -math.inf if start is None else timeutil.aware(start, zone).timestamp()
        hi = math.inf if end is None else timeutil.aware(end, zone).timestamp()
        keep = (self.t_utc >= lo - 1e-6) & (self.t_utc < hi - 1e-6)
        if not keep.any():
            raise ProfileError(
                f"the window {span_text(start, end)} selects no step of the profiles, which cover "
                f"{iso(self.t_utc[0])} .. {iso(self.end_utc)}"
                if len(self.t_utc)
                else "the profiles are empty"
            )
        return dataclasses.replace(
            self, t_utc=self.t_utc[keep], pv_w=self.pv_w[keep], load_w=self.load_w[keep]
        )


def iso(t_utc: float) -> str:
    """An instant of a profile in messages: ISO 8601 UTC, to the second unless it has a fraction."""
    return timeutil.iso_utc(t_utc, "auto")


def span_text(start: dt.datetime | None, end: dt.datetime | None) -> str:
    return f"{start.isoformat() if start else '-inf'} .. {end.isoformat() if end else '+inf'}"
