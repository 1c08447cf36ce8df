"""The validation of a cycle's readings: plausible, not frozen, and a grid meter that answers the
battery. Pure computation with a little memory (what moved when); the control loop calls it once a cycle.

A value that fails becomes None, and the core gives its defined fallback for it; the reason goes into the
cycle's faults, which the loop logs once when a fault starts and once when it clears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from config.schema import Config
from drivers.protocols import BatteryReading, MeterReading

FROZEN_MIN_ABS_W = 50.0  # meter readings closer to zero than this are never called frozen
FROZEN_COMMAND_W = 50.0  # an inverter ignores its command when it moved this far and the power did not
FROZEN_RETRY_MAX_S = 600.0  # the longest hold before a frozen inverter near its fallback is judged afresh
COUNTER_STEP_WH = 2.0  # a meter's energy counter must have moved by this at the power it reports


class Validated(NamedTuple):
    """The values of one cycle the core may use; None where the device gave nothing trustworthy."""

    pv_w: float | None
    grid_w: float | None
    battery_w: float | None
    soc: float | None
    p_charge_avail_w: float | None
    p_discharge_avail_w: float | None


@dataclass
class _Freeze:
    key: tuple[float | None, ...] | None = None  # what must move: the power, and a meter's counters
    since: float = 0.0
    command_w: float = 0.0  # an inverter's command when the key last moved
    moved_at: float | None = None  # when a command that far from it was sent, the key unchanged since
    seen: float = 0.0  # the previous check
    command_in_force_w: float = 0.0
    frozen: bool = False
    held_until: float = 0.0  # an inverter frozen near its fallback: judged afresh from then on
    hold_s: float = 0.0
    retrying: bool = False  # judged afresh, the key unchanged since it was frozen


@dataclass
class _GridCheck:
    key: tuple[float | None, ...] | None = None  # the grid reading (power and counters) last seen to move
    output_w: float = 0.0  # battery + PV as measured when the reading last moved (the battery alone: no PV)
    suspect: bool = False


class ReadingValidator:
    """Validates each cycle's readings against the site's limits; remembers what moved when."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.last_command_w: float | None = 0.0
        self._freeze: dict[str, _Freeze] = {}
        self._grid_check = _GridCheck()

    def apply_config(self, config: Config) -> None:
        """New limits from the next cycle on; what was seen to move is kept."""
        self.config = config

    def validate(
        self,
        pv_r: MeterReading | None,
        grid_r: MeterReading | None,
        bat_r: BatteryReading | None,
        now: float,
        last_command_w: float | None,
        faults: dict[str, str],
    ) -> Validated:
        """The cycle's values, each None where its device failed, is implausible or frozen; `faults`
        receives why (``name`` and ``name:detail`` entries). `last_command_w`: the battery command in
        force while these were read (an inverter is frozen when its power ignores it); None when none
        was sent (`run --shadow`): then the inverter's power is not judged against one."""
        self.last_command_w = last_command_w
        lim = self.config.daemon.limits
        bat = self.config.battery
        nameplate = self.config.site.pv.nameplate_w
        bat_abs = lim.battery_w_abs_max_factor * max(bat.charge_power_max_w, bat.discharge_power_max_w)
        pv_w = self._check("pv-meter", pv_r, lim.pv_w_min, lim.pv_w_max_factor * nameplate, now, faults)
        grid_w = self._check("grid-meter", grid_r, -lim.grid_w_abs_max, lim.grid_w_abs_max, now, faults)
        battery_w = self._check("inverter", bat_r, -bat_abs, bat_abs, now, faults)
        if (
            grid_w is not None
            and battery_w is not None
            and not self._grid_answers(grid_r, grid_w, battery_w + (pv_w or 0.0), faults)
        ):
            grid_w = None
        soc = _get(bat_r, "soc")
        if soc is not None and not (0.0 <= soc <= 1.0):
            faults["inverter:soc"] = f"implausible SOC {soc!r}"
            soc = None
        if battery_w is None and "inverter" in faults:
            soc = None  # a frozen or implausible inverter is not trusted for its SOC either
        p_ch = _nonneg(_get(bat_r, "available_charge_w"))
        p_dis = _nonneg(_get(bat_r, "available_discharge_w"))
        return Validated(pv_w, grid_w, battery_w, soc, p_ch, p_dis)

    def check_power(
        self,
        name: str,
        reading: MeterReading | BatteryReading | None,
        lo: float,
        hi: float,
        now: float,
        faults: dict[str, str],
        command_w: float | None = None,
    ) -> float | None:
        """One device's power [W], None when missing, outside [lo, hi] or frozen (the reason in `faults`
        as ``name``, ``name:implausible`` or ``name:frozen``). `command_w`: an inverter's command in force
        while it was read (default: the battery's, as given to `validate`). For one unit of several
        (`controller.daemon.units`); `validate` checks the site's three roles with it."""
        if command_w is not None:
            self.last_command_w = command_w
        return self._check(name, reading, lo, hi, now, faults)

    def _check(
        self,
        name: str,
        reading: MeterReading | BatteryReading | None,
        lo: float,
        hi: float,
        now: float,
        faults: dict[str, str],
    ) -> float | None:
        value = _get(reading, "power_w")
        if value is None:
            return None
        if not math.isfinite(value) or not lo <= value <= hi:
            faults[f"{name}:implausible"] = f"{value!r} outside [{lo:g}, {hi:g}]"
            faults.setdefault(name, "implausible value")
            return None
        if self._is_frozen(name, reading, value, now, faults):
            faults.setdefault(name, "frozen value")
            return None
        return value

    def _is_frozen(
        self,
        name: str,
        reading: MeterReading | BatteryReading | None,
        value: float,
        now: float,
        faults: dict[str, str],
    ) -> bool:
        """A device that answers but whose values stopped moving (a gateway serving a stale cache).

        A steady reading is not enough. A meter is frozen when its power and its energy counters have not
        moved for longer than `stale_after_s` and than the time its counters take to advance 2 Wh at that
        power, and stays so until they move; meter readings near zero are never called frozen (a PV
        meter at night). An inverter has no counter: it is frozen when it ignores its command
        (`_inverter_frozen`), whatever its power, the standby draw near 0 W included.
        """
        fr = self._freeze.setdefault(name, _Freeze())
        if isinstance(reading, MeterReading):
            key: tuple[float | None, ...] = (value, reading.energy_import_wh, reading.energy_export_wh)
            if key != fr.key or abs(value) < FROZEN_MIN_ABS_W:
                fr.key, fr.since, fr.frozen = key, now, False
                return False
            has_counter = reading.energy_import_wh is not None or reading.energy_export_wh is not None
            stale = self.config.daemon.stale_after_s
            window = max(stale, COUNTER_STEP_WH * 3600.0 / abs(value)) if has_counter else stale
            frozen = fr.frozen = now - fr.since > window or fr.frozen  # until the values move again
            detail = ""
        else:
            frozen = self._inverter_frozen(fr, reading, value, now)
            detail = f" under a command of {fr.command_in_force_w:+.0f} W"
        if frozen:
            faults[f"{name}:frozen"] = f"{value!r} unchanged for {now - fr.since:.0f} s{detail}"
        return frozen

    def _inverter_frozen(self, fr: _Freeze, reading: BatteryReading | None, value: float, now: float) -> bool:
        """Whether an inverter's power ignores its command (docs/architecture.md, "What the loop trusts").

        Frozen: the power has not changed at all (the same value, to its last digit) since a command
        `FROZEN_COMMAND_W` away from the one it last moved under was sent, more than `stale_after_s`
        ago, and it is still that far from the command in force. A command counts as far as the
        inverter's reported available power lets it follow; with no command sent (`run --shadow`)
        nothing is judged. A reading held at the standby draw while the command rises from 0 W is so
        caught `stale_after_s` after the command passed 50 W (4 cycles at the defaults), whatever its
        level; a healthy inverter answers each such command within its lag, and one idle at its standby
        draw under a command within 50 W of it shows no ignored command.

        Frozen until the power moves again. A frozen reading the fallback command would put a live
        inverter at (the standby draw under 0 W) cannot move, so there the fault is lifted after a hold
        (`stale_after_s`, doubled at each relapse up to `FROZEN_RETRY_MAX_S`) and the inverter is judged
        afresh: a live one answers the next command, a frozen one is caught again at the first read
        under a command that far from it (one cycle of the command the stale reading drove).
        """
        command = _followable(self.last_command_w, reading)
        previous, fr.seen = fr.seen, now
        fr.command_in_force_w = command or 0.0
        stale = self.config.daemon.stale_after_s
        if command is None or (value,) != fr.key:
            fr.key, fr.since, fr.command_w, fr.moved_at = (value,), now, command or 0.0, None
            fr.frozen = fr.retrying = False
            return False
        ignored = abs(command - value) > FROZEN_COMMAND_W
        if fr.frozen:
            if ignored or now < fr.held_until:
                return True
            fr.frozen, fr.retrying, fr.command_w, fr.moved_at = False, True, command, None  # judged afresh
        if fr.moved_at is None and abs(command - fr.command_w) > FROZEN_COMMAND_W:
            fr.moved_at = previous  # that command was sent after the previous read
        window = 0.0 if fr.retrying else stale  # judged afresh: the reading had its chance already
        if fr.moved_at is None or now - fr.moved_at <= window or not ignored:
            return False
        fr.hold_s = min(2.0 * fr.hold_s, FROZEN_RETRY_MAX_S) if fr.retrying else stale
        fr.frozen, fr.held_until = True, now + fr.hold_s
        return True

    def _grid_answers(
        self, reading: MeterReading | None, grid_w: float, output_w: float, faults: dict[str, str]
    ) -> bool:
        """Whether the grid reading answers the battery's own power changes (docs/architecture.md).

        The load is derived from the grid reading (grid + PV + battery), so a grid meter that stopped
        moving would make the command follow the battery's own response, cycle after cycle. The grid meter
        is not trusted while its reading (power and counters) has not changed at all although the
        measured output, battery + PV (`output_w`; the battery's alone where the PV is not read), moved by
        more than `limits.grid_response_w` since the reading last changed: every watt the output moves goes
        through the grid meter unless the load moved by exactly as much. (A battery that follows a PV edge
        watt for watt, as the limiter's feed-forward does, moves no watt through it.) Trusted again as
        soon as the reading changes.
        """
        limit = self.config.daemon.limits.grid_response_w
        gc = self._grid_check
        key = (grid_w, _get(reading, "energy_import_wh"), _get(reading, "energy_export_wh"))
        if key != gc.key:
            gc.key, gc.output_w, gc.suspect = key, output_w, False
            return True
        moved = output_w - gc.output_w
        gc.suspect = gc.suspect or (limit > 0 and abs(moved) > limit)
        if gc.suspect:
            faults["grid-meter:unresponsive"] = (
                f"{grid_w:g} W unchanged while battery + PV moved {moved:+.0f} W"
            )
            faults.setdefault("grid-meter", "does not answer the battery's power changes")
        return not gc.suspect


def _get(reading: Any, attr: str) -> float | None:
    if reading is None:
        return None
    value = getattr(reading, attr, None)
    return None if value is None else float(value)


def _followable(command_w: float | None, reading: BatteryReading | None) -> float | None:
    """The command [W] as far as the inverter's reported available power lets it follow (None: none)."""
    if command_w is None:
        return None
    discharge = _nonneg(_get(reading, "available_discharge_w"))
    charge = _nonneg(_get(reading, "available_charge_w"))
    if discharge is not None:
        command_w = min(command_w, discharge)
    if charge is not None:
        command_w = max(command_w, -charge)
    return command_w


def _nonneg(value: float | None) -> float | None:
    if value is None or not math.isfinite(value) or value < 0:
        return None
    return value
