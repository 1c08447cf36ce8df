"""Probe a device: read every register of its map once, through the driver, and show each one raw and
decoded, so that a register map can be checked against the real device before the controller uses it.

`probe(driver)` reads the map in the driver's usual blocks (one request per run of registers); a block
the device refuses (a Modbus exception) is read again register by register, so that one unknown
address does not hide the others. Every register gets its raw words, its value decoded by the one codec
(`drivers.codec`), or the error that stopped it: a refused or unanswered read, an error pattern, a value
outside the map's plausible bounds. `format_probe` gives one line per register, in map order, with the
registers the maps mark `site_specific` (in no public document) or `unconfirmed` (scaling or unit taken
from related devices) pointed out. Only reads: nothing is ever written.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from drivers.codec import decode, decode_scale_factor
from drivers.errors import DeviceRejected, DeviceUnavailable, DriverError
from drivers.modbus import ModbusDriver
from drivers.registermap import Register

__all__ = ["ProbeError", "RegisterProbe", "format_probe", "probe"]


class ProbeError(DriverError):
    """The device answered no request at all (it is unreachable or silent)."""


@dataclass(frozen=True, slots=True)
class RegisterProbe:
    """One register as the device gave it: its raw words and decoded value, or why there is none."""

    register: Register
    words: tuple[int, ...] | None  # None: the read failed
    value: float | None  # None: the read or the decoding failed (see error)
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


async def probe(driver: ModbusDriver) -> list[RegisterProbe]:
    """Every register of the driver's map, in map order (SunSpec: the map found on the device).

    Raises ProbeError when no request was answered (the device is unreachable or silent), and what the
    driver raises when the map itself cannot be used (DeviceMisconfigured: no SunSpec marker).
    """
    rmap = await driver.ready_map()
    words: dict[str, tuple[int, ...]] = {}
    errors: dict[str, str] = {}
    answered = False
    unavailable: DeviceUnavailable | None = None
    for block in rmap.blocks():
        try:
            got = await driver.read_raw(block.table, block.address, block.count)
        except DeviceRejected:
            answered = True  # the device is there but refuses the block: read its registers one by one
            for reg in block.registers:
                unavailable = await _read_one(driver, reg, words, errors) or unavailable
            continue
        except DeviceUnavailable as exc:
            unavailable = exc
            errors.update(dict.fromkeys((reg.name for reg in block.registers), exc.message))
            continue
        answered = True
        for reg in block.registers:
            words[reg.name] = tuple(block.words_of(got, reg))
    if not answered and unavailable is not None:
        raise ProbeError(unavailable.message, device=driver.name) from unavailable
    return [_decoded(reg, words, errors, rmap.get) for reg in rmap.registers]


async def _read_one(
    driver: ModbusDriver, reg: Register, words: dict[str, tuple[int, ...]], errors: dict[str, str]
) -> DeviceUnavailable | None:
    """Read one register alone; the DeviceUnavailable it met, if any (any error is kept in `errors`)."""
    try:
        words[reg.name] = tuple(await driver.read_raw(reg.table, reg.address, reg.count))
    except DeviceUnavailable as exc:
        errors[reg.name] = exc.message
        return exc
    except DriverError as exc:
        errors[reg.name] = exc.message
    return None


def _decoded(
    reg: Register,
    words: dict[str, tuple[int, ...]],
    errors: dict[str, str],
    lookup: Callable[[str], Register],
) -> RegisterProbe:
    raw = words.get(reg.name)
    if raw is None:
        return RegisterProbe(reg, None, None, errors.get(reg.name, "not read"))
    try:
        sf = None
        if reg.scale_register is not None:
            sf_raw = words.get(reg.scale_register)
            if sf_raw is None:
                why = errors.get(reg.scale_register, "not read")
                return RegisterProbe(reg, raw, None, f"its scale factor {reg.scale_register} failed: {why}")
            sf = decode_scale_factor(list(sf_raw), lookup(reg.scale_register))
        return RegisterProbe(reg, raw, decode(list(raw), reg, sf))
    except DriverError as exc:  # an error pattern, a value out of bounds, a wrong constant
        return RegisterProbe(reg, raw, None, exc.message)


# -- the printed table ---------------------------------------------------------------------------------

_HEADER = ("register", "table", "address", "access", "raw", "value", "notes")


def format_value(value: float, reg: Register) -> str:
    """The decoded value (the codec divides exactly, so 230.1 V prints as 230.1) and its unit."""
    text = f"{value:.7g}" if reg.type == "float32" else f"{value:.10g}"
    return f"{text} {reg.unit}" if reg.unit else text


def _notes(reg: Register) -> str:
    notes = []
    if reg.site_specific:
        notes.append("SITE-SPECIFIC: in no public document, confirm on the device")
    if reg.unconfirmed:
        notes.append(f"unconfirmed: {reg.unconfirmed}")
    return "; ".join(notes)


def format_probe(results: Sequence[RegisterProbe]) -> list[str]:
    """A header, then one line per register: name, table, address, access, raw words, the value (or
    ERROR and why) and the notes (site-specific, unconfirmed)."""
    rows = [_HEADER]
    for r in results:
        reg = r.register
        raw = "-" if r.words is None else " ".join(f"0x{w:04x}" for w in r.words)
        shown = format_value(r.value, reg) if r.value is not None else f"ERROR {r.error}"
        address = f"{reg.address} (0x{reg.address:04x})"
        rows.append((reg.name, reg.table, address, reg.access, raw, shown, _notes(reg)))
    widths = [max(len(row[i]) for row in rows) for i in range(len(_HEADER) - 2)]
    # the value column as wide as the values, not the errors (an error line runs on into its notes)
    widths.append(max(len(row[5]) for i, row in enumerate(rows) if i == 0 or results[i - 1].ok))
    lines = []
    for row in rows:
        cells = [cell.ljust(w) for cell, w in zip(row[:-1], widths, strict=True)]
        lines.append("  ".join([*cells, row[-1]]).rstrip())
    return lines
