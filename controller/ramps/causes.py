"""Why the grid exchange still violated the limit: each sliding-window violation of the grid, one cause.

A violation at sample ``t`` is ``|grid(t) - grid(t - window)| >= L``, ``L`` the limit over the window
(674 W over 60 s at 10 %/min of 6,740 W). It is attributed from the series the world sees (the metered
grid exchange, the delivered battery power, the SOC as the inverter's register reads it, the battery's
available power), the limits and the controller's command, to the first of these that holds:

``delay``
    the loop's measurement-and-actuation delay: the controller measures, then acts, so a change of the
    PV or the load between two samples reaches the grid unanswered at the sample that first shows it,
    and the inverter's first-order lag spreads the answer over the next ones. The violation is ``delay``
    when the grid exchange the controller *commanded* (``net - command``, ``net = grid + battery = load
    - pv``: each command delivered the instant the meters read) stayed within the limit over the same
    window, of its own value one window before or of the exchange metered then (what the limiter holds
    it to: a lag one window before is a delay the controller had to start from), and the delivered
    battery power lagged its command at both compared samples by no more than
    an inverter of time constant ``tau`` would within one control period plus `DELAY_TIME_CONSTANTS`
    ``tau`` of the command's changes (``|command - battery - standby| <= sum_j w(j dt) |dcommand(t - j)|
    + DELAY_SLACK L``, ``w(age) = exp(-age / tau)``): an inverter that does not follow (a fault) is no
    delay;
``soc-limit``
    the SOC was at or beyond the end of the SOC window that forbids the direction the command had to
    move in (at ``soc_min`` no discharge, at ``soc_max`` no charge), and holding the commanded grid within
    the limit needed that direction: a command ``c(t) > need - L`` for a rise, ``c(t) < need + L`` for a
    fall, ``need = net(t) - net(t - window) + c(t - window)``;
``power-limit``
    holding it needed more power than the battery had available in that direction (its SOC-dependent
    limit, capped by the inverter's);
``controller``
    none of those: the controller's own doing (a strategy that does not control ramps, a limiter that
    moved too fast, a device that did not do what it was told).

Where the command is not known the battery is taken to have delivered it (``command = battery +
standby``): no violation is then ``delay``. An event (violations less than a window apart,
`controller.ramps.series`) takes the cause of most of its samples (a tie: the one first in `CAUSES`).

`CauseCounter` counts a regular series a chunk at a time (the simulator, `vrfb-ems kpi`), in O(window)
memory; the daemon attributes each cycle as it comes (`controller.ramps.watch.SlidingWatch`); both with
`classify`, `Loop.lag_share` and `EventTally`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from controller.ramps.definitions import DEFAULT_WINDOW_S, BoolArray, FloatArray, _floats, window_samples

if TYPE_CHECKING:
    from config.schema import Config

CAUSES: tuple[str, ...] = ("delay", "soc-limit", "power-limit", "controller")
DELAY, SOC_LIMIT, POWER_LIMIT, CONTROLLER = range(len(CAUSES))
DELAY_TIME_CONSTANTS = 3.0
"""The delay lasts one control period plus this many of the inverter's time constants (95 % answered)."""
DELAY_SLACK = 0.1
"""A battery lagging its command by up to this share of the limit more than the lag explains is lagging."""

IntArray = npt.NDArray[np.intp]
Available = Callable[[IntArray], tuple[FloatArray, FloatArray]]


@dataclass(frozen=True, slots=True)
class Loop:
    """What bounds the battery's answer to a change of the grid exchange.

    Attributes
    ----------
    soc_min, soc_max : float
        The SOC window [0..1]: the controller does not discharge at or below `soc_min`, nor charge at or
        above `soc_max`.
    standby_w : float
        The battery's standby draw [W], metered with its power (an idle battery meters ``-standby_w``).
    charge_max_w, discharge_max_w : float
        The inverter's limits [W]; the available power is capped by them.
    soc_resolution : float
        The SOC is compared as a register of this step reads it (rounded half up); 0: as given.
    period_s : float
        The control period [s].
    time_constant_s : float
        The inverter's first-order lag [s].
    """

    soc_min: float
    soc_max: float
    standby_w: float = 0.0
    charge_max_w: float = math.inf
    discharge_max_w: float = math.inf
    soc_resolution: float = 0.0
    period_s: float = 2.0
    time_constant_s: float = 1.0

    @classmethod
    def from_config(
        cls, config: Config, *, time_constant_s: float | None = None, soc_resolution: float = 0.0
    ) -> Loop:
        """The loop of a configuration: its SOC window, standby draw, limits and control period; the
        inverter's time constant `time_constant_s`, by default ``plant.response_time_constant_s``."""
        b = config.battery
        tau = config.plant.response_time_constant_s if time_constant_s is None else time_constant_s
        return cls(
            soc_min=b.soc_min, soc_max=b.soc_max, standby_w=b.standby_w, charge_max_w=b.charge_power_max_w,
            discharge_max_w=b.discharge_power_max_w, soc_resolution=soc_resolution,
            period_s=config.setpoints.control_period_s, time_constant_s=float(tau),
        )  # fmt: skip

    @property
    def horizon_s(self) -> float:
        """How long after a command changes the inverter may still lag it [s]."""
        return self.period_s + DELAY_TIME_CONSTANTS * self.time_constant_s

    def lag_share(self, age_s: float) -> float:
        """The share of a command's change, `age_s` seconds ago, an inverter may not have delivered yet
        (0..1; 1 at the sample it is given at, ``exp(-age / tau)`` after, 0 beyond `horizon_s`)."""
        if age_s > self.horizon_s + 1e-9:
            return 0.0
        tau = self.time_constant_s
        if tau > 0:
            return math.exp(-max(age_s, 0.0) / tau)
        return 1.0 if age_s <= 0.0 else 0.0


def register_soc(soc: npt.ArrayLike, resolution: float) -> FloatArray:
    """The SOC as a register of `resolution` reads it (rounded half up, as the simulator's controller
    reads it); `resolution` 0 gives it unchanged."""
    s = np.asarray(soc, dtype=np.float64)
    if resolution > 0:
        per_unit = 1.0 / resolution
        return np.asarray(np.floor(s * per_unit + 0.5) / per_unit, dtype=np.float64)
    return s


def lagging(deviation_w: npt.ArrayLike, expected_w: npt.ArrayLike, limit_w: npt.ArrayLike) -> BoolArray:
    """Whether a battery's deviation from its command (``command - battery - standby`` [W]) is its lag:
    within the deviation the command's recent changes explain (`expected_w`, ``sum_j w(j dt)
    |dcommand|``) plus `DELAY_SLACK` of the limit."""
    dev, expected = np.asarray(deviation_w, dtype=np.float64), np.asarray(expected_w, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.asarray(np.abs(dev) <= expected + DELAY_SLACK * np.asarray(limit_w), dtype=np.bool_)


def classify(
    delta_w: npt.ArrayLike,
    commanded_delta_w: npt.ArrayLike,
    anchored_delta_w: npt.ArrayLike,
    lagged: npt.ArrayLike,
    need_w: npt.ArrayLike,
    soc: npt.ArrayLike,
    charge_avail_w: npt.ArrayLike,
    discharge_avail_w: npt.ArrayLike,
    limit_w: npt.ArrayLike,
    loop: Loop,
) -> IntArray:
    """The cause (an index into `CAUSES`) of each violation (module docstring).

    Parameters
    ----------
    delta_w : array_like
        ``grid(t) - grid(t - window)`` [W] of each violation.
    commanded_delta_w : array_like
        The same for the grid exchange the controller commanded, ``net - command`` [W].
    anchored_delta_w : array_like
        The commanded exchange at ``t`` less the exchange metered at ``t - window`` less the standby draw
        (which the commanded exchange leaves out) [W].
    lagged : array_like of bool
        Whether the battery lagged its command at both samples only as its inverter's lag explains
        (`lagging`).
    need_w : array_like
        ``net(t) - net(t - window) + command(t - window)`` [W]: the command that holds the commanded grid
        where it was.
    soc : array_like
        The SOC at ``t`` [0..1] (as given; rounded to `Loop.soc_resolution` here).
    charge_avail_w, discharge_avail_w : array_like
        The battery's available power at ``t`` [W], >= 0 (NaN: the inverter's limit).
    limit_w : array_like
        The limit over the compared span [W].
    loop : Loop
        The limits.

    Returns
    -------
    numpy.ndarray
        One cause index per violation.
    """
    delta, commanded, anchored, need = (
        np.asarray(x, dtype=np.float64) for x in (delta_w, commanded_delta_w, anchored_delta_w, need_w)
    )
    limit = np.asarray(limit_w, dtype=np.float64)
    s = register_soc(soc, loop.soc_resolution)
    ch = np.fmin(np.nan_to_num(np.asarray(charge_avail_w, dtype=np.float64), nan=np.inf), loop.charge_max_w)
    dis = np.nan_to_num(np.asarray(discharge_avail_w, dtype=np.float64), nan=np.inf)
    dis = np.fmin(dis, loop.discharge_max_w)
    rising = delta > 0
    with np.errstate(invalid="ignore"):
        held = (np.abs(commanded) < limit) | (np.abs(anchored) < limit)
        late = held & np.asarray(lagged, dtype=np.bool_)
        lowest, highest = need - limit, need + limit  # the command must exceed / stay below these
        at_edge = np.where(rising, s <= loop.soc_min, s >= loop.soc_max)
        forbidden = at_edge & np.where(rising, lowest >= 0.0, highest <= 0.0)
        beyond = np.where(rising, np.maximum(dis, 0.0) <= lowest, -np.maximum(ch, 0.0) >= highest)
    return np.asarray(
        np.select([late, forbidden, beyond], [DELAY, SOC_LIMIT, POWER_LIMIT], CONTROLLER), dtype=np.intp
    )


@dataclass(frozen=True, slots=True)
class CauseCounts:
    """The grid's sliding-window violations per cause: samples, and events (each its samples' main
    cause). Keys: `CAUSES`."""

    samples: Mapping[str, int]
    events: Mapping[str, int]

    @classmethod
    def zero(cls) -> CauseCounts:
        return cls(dict.fromkeys(CAUSES, 0), dict.fromkeys(CAUSES, 0))

    def __add__(self, other: CauseCounts) -> CauseCounts:
        return CauseCounts(
            {c: self.samples[c] + other.samples[c] for c in CAUSES},
            {c: self.events[c] + other.events[c] for c in CAUSES},
        )

    def as_dict(self) -> dict[str, Any]:
        return {"samples": dict(self.samples), "events": dict(self.events)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CauseCounts:
        return cls({c: int(d["samples"][c]) for c in CAUSES}, {c: int(d["events"][c]) for c in CAUSES})


def main_cause(samples: npt.ArrayLike) -> int:
    """An event's cause: the one of most of its samples (`samples`: a count per cause, in `CAUSES`
    order); a tie goes to the first."""
    return int(np.argmax(np.asarray(samples)))


class EventTally:
    """Violations grouped into events as they come: a violation less than `gap` after the previous one
    (in samples, or seconds) is in its event; an event's cause is the cause of most of its samples.

    `add` returns the cause of the event a new violation closed (None when it closed none); `close` ends
    the open event. `events` holds the closed events per cause.
    """

    def __init__(self, gap: float) -> None:
        self.gap = float(gap)
        self.events = np.zeros(len(CAUSES), dtype=np.int64)
        self._last: float | None = None
        self._open = np.zeros(len(CAUSES), dtype=np.int64)

    def add(self, position: float, cause: int) -> int | None:
        closed = None
        if self._last is not None and position - self._last >= self.gap:
            closed = self.close()
        self._last = float(position)
        self._open[cause] += 1
        return closed

    def due(self, position: float) -> bool:
        """Whether the open event is over at `position` (a window has passed since its last violation)."""
        return self._last is not None and position - self._last >= self.gap

    def close(self) -> int | None:
        """End the open event; its cause (None when none was open)."""
        if not self._open.any():
            return None
        cause = main_cause(self._open)
        self.events[cause] += 1
        self._open[:] = 0
        self._last = None
        return cause

    def open_cause(self) -> int | None:
        """The cause of the open event so far (None when none is open)."""
        return main_cause(self._open) if self._open.any() else None


class CauseCounter:
    """The causes of the grid's sliding-window violations over a regular series that arrives in chunks.

    Parameters
    ----------
    dt_s, nameplate_w, limit_pct_per_min, window_s
        As for `controller.ramps.series.SeriesCounter` (whose sliding-window mask of the grid `add` takes).
    loop : Loop
        The limits.

    It carries the last window (and the command's last changes) of the series: the counts do not depend
    on how the series is cut into chunks.
    """

    def __init__(
        self,
        dt_s: float,
        nameplate_w: float,
        limit_pct_per_min: float,
        loop: Loop,
        window_s: float = DEFAULT_WINDOW_S,
    ) -> None:
        self.loop = loop
        self.lag = window_samples(window_s, dt_s)
        self.limit_w = limit_pct_per_min / 100.0 * nameplate_w * (self.lag * dt_s) / 60.0
        reach = math.floor(loop.horizon_s / dt_s + 1e-9)
        self._weights = np.array([loop.lag_share(j * dt_s) for j in range(reach + 1)])
        self._tail: dict[str, FloatArray] = {}  # the last samples: grid, net, deviation, expected, command
        self._samples = np.zeros(len(CAUSES), dtype=np.int64)
        self._tally = EventTally(self.lag)
        self._seen = 0

    def add(
        self,
        grid_w: npt.ArrayLike,
        battery_w: npt.ArrayLike,
        command_w: npt.ArrayLike | None,
        soc: npt.ArrayLike,
        sliding: BoolArray,
        available: Available,
    ) -> IntArray:
        """The next chunk: the grid exchange, the delivered battery power, the command (None or NaN where
        not known), the SOC, the grid's sliding-window violations (`SeriesCounter.add`) and
        ``available(steps) -> (charge, discharge)`` at given steps of the chunk. Returns the cause of
        each violation."""
        grid, battery, s = _floats(grid_w), _floats(battery_w), _floats(soc)
        delivered = battery + self.loop.standby_w  # the AC power the inverter gave, as a command
        cmd = delivered.copy() if command_w is None else _floats(command_w)
        cmd = np.where(np.isfinite(cmd), cmd, delivered)
        # the command's changes (the first sample's: from what the battery delivered), and what they explain
        prev = self._tail["command"][-1:] if self._seen else delivered[:1]
        change = np.abs(np.diff(np.concatenate((prev, cmd))))
        change = np.nan_to_num(change, nan=0.0)
        ext_change = np.concatenate((self._tail.get("change", np.zeros(0)), change))
        expected = np.zeros(cmd.size)
        offset = ext_change.size - cmd.size
        for back, w in enumerate(self._weights):
            k = np.arange(cmd.size) + offset - back
            ok = k >= 0
            expected[ok] += w * ext_change[k[ok]]
        now = {"grid": grid, "net": grid + battery, "command": cmd, "deviation": cmd - delivered,
               "expected": expected}  # fmt: skip
        ext = {k: np.concatenate((self._tail.get(k, np.zeros(0)), x)) for k, x in now.items()}
        o = ext["grid"].size - grid.size
        at = np.flatnonzero(sliding)
        codes = np.zeros(0, dtype=np.intp)
        if at.size:
            i, j = o + at, o + at - self.lag  # `ext` indices of t and t - window

            def commanded(k: IntArray) -> FloatArray:
                return ext["net"][k] - ext["command"][k]

            lagged = lagging(ext["deviation"][i], ext["expected"][i], self.limit_w) & lagging(
                ext["deviation"][j], ext["expected"][j], self.limit_w
            )
            need = ext["net"][i] - ext["net"][j] + ext["command"][j]
            ch, dis = available(at)
            delta = ext["grid"][i] - ext["grid"][j]
            metered = ext["grid"][j] - self.loop.standby_w  # as a commanded exchange: less the standby draw
            codes = classify(delta, commanded(i) - commanded(j), commanded(i) - metered, lagged, need, s[at],
                             ch, dis, self.limit_w, self.loop)  # fmt: skip
            self._samples += np.bincount(codes, minlength=len(CAUSES))
            for position, code in zip((self._seen + at).tolist(), codes.tolist(), strict=True):
                self._tally.add(position, code)
        self._seen += grid.size
        self._tail = {k: x[-self.lag :].copy() for k, x in ext.items()}
        self._tail["change"] = ext_change[-max(self._weights.size - 1, 1) :].copy()
        return codes

    def counts(self) -> CauseCounts:
        """The counts so far (the open event counted with its cause so far)."""
        events = self._tally.events.copy()
        open_cause = self._tally.open_cause()
        if open_cause is not None:
            events[open_cause] += 1
        return CauseCounts(
            {c: int(n) for c, n in zip(CAUSES, self._samples, strict=True)},
            {c: int(n) for c, n in zip(CAUSES, events, strict=True)},
        )
