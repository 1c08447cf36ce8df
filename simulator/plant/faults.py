"""The fault model of the software plant: which device misbehaves, and how.

One fault at a time per device; injecting a new one replaces the old, `clear` removes it. The plant keeps
running its physics whatever the faults: a fault changes only what a Modbus client sees.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass


class DeviceName(enum.StrEnum):
    """The devices of a one-device site, as named on the control interface (a site with several devices
    per role names each unit by its configured name, e.g. ``inverter-2``)."""

    PV_METER = "pv-meter"
    GRID_METER = "grid-meter"
    INVERTER = "inverter"


class FaultKind(enum.StrEnum):
    """What a faulty device does to its Modbus clients."""

    SILENT = "silent"  # accepts the connection, reads every request, never replies
    DROP = "drop"  # closes the connection (at once, and on every request to the device)
    EXCEPTION = "exception"  # answers a Modbus exception response
    FREEZE = "freeze"  # keeps answering, but its register values stop updating
    GARBAGE = "garbage"  # answers out-of-range values and the 0x8000 / 0xFFFF error patterns
    IGNORE_LIMIT = "ignore-limit"  # a PV inverter: takes every write of its limit, delivers all the PV
    CLEAR = "clear"  # the command that removes a fault; never an active fault


class GarbagePattern(enum.StrEnum):
    """What a `garbage` fault puts in the measurement registers."""

    SENTINEL = "sentinel"  # 0x8000 (signed) / 0xFFFF (unsigned) in every register of every value
    OUT_OF_RANGE = "out-of-range"  # the largest raw value of the type that is not a sentinel
    MIXED = "mixed"  # sentinel on even plant ticks, out-of-range on odd ones


# Modbus exception codes a faulty device may answer.
EXC_ILLEGAL_FUNCTION = 0x01
EXC_DEVICE_FAILURE = 0x04
EXC_DEVICE_BUSY = 0x06
EXC_GATEWAY_PATH_UNAVAILABLE = 0x0A
EXC_GATEWAY_TARGET_FAILED = 0x0B
EXCEPTION_CODES = frozenset(
    {EXC_ILLEGAL_FUNCTION, 0x02, 0x03, EXC_DEVICE_FAILURE, 0x05, EXC_DEVICE_BUSY, 0x08,
     EXC_GATEWAY_PATH_UNAVAILABLE, EXC_GATEWAY_TARGET_FAILED}
)  # fmt: skip


def default_exception_code(device: DeviceName | str, *, inverter: bool | None = None) -> int:
    """A meter sits behind the RS-485 gateway, which reports 0x0B; an inverter itself reports 0x04."""
    is_inverter = device == DeviceName.INVERTER if inverter is None else inverter
    return EXC_DEVICE_FAILURE if is_inverter else EXC_GATEWAY_TARGET_FAILED


@dataclass(frozen=True)
class Fault:
    """An active fault of one device."""

    kind: FaultKind
    code: int | None = None  # the exception code, for kind `exception`
    pattern: GarbagePattern | None = None  # for kind `garbage`

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {"kind": self.kind.value}
        if self.code is not None:
            out["code"] = self.code
        if self.pattern is not None:
            out["pattern"] = self.pattern.value
        return out

    def __str__(self) -> str:
        if self.kind is FaultKind.EXCEPTION and self.code is not None:
            return f"exception 0x{self.code:02X}"
        if self.kind is FaultKind.GARBAGE and self.pattern is not None:
            return f"garbage ({self.pattern.value})"
        return self.kind.value


class FaultError(ValueError):
    """An invalid fault request: unknown device, kind, code or pattern."""


@dataclass(frozen=True)
class ScheduledFault:
    """A fault that switches itself on at a plant time: `at_s` plant seconds after the start."""

    at_s: float
    device: str
    kind: FaultKind

    @classmethod
    def parse(cls, text: str) -> ScheduledFault:
        """``H:DEVICE:KIND``: at H hours (a decimal number, >= 0), the device's fault `kind` (``silent``,
        ``drop``, ``exception``, ``freeze``, ``garbage`` or ``clear``)."""
        parts = text.split(":")
        if len(parts) != 3 or not all(p.strip() for p in parts):
            raise FaultError(f"expected H:DEVICE:KIND (e.g. 0.5:inverter-2:silent), got {text!r}")
        hours, device, kind = (p.strip() for p in parts)
        try:
            at_h = float(hours)
        except ValueError:
            raise FaultError(f"{text!r}: the hours {hours!r} are not a number") from None
        if not 0.0 <= at_h < 1e6:
            raise FaultError(f"{text!r}: the hours must be 0 or more, got {hours}")
        return cls(at_h * 3600.0, device, _kind(kind))


def parse_device(text: str, names: Iterable[str] = tuple(DeviceName)) -> str:
    """The device named `text` (case and spaces ignored) among `names`; FaultError otherwise."""
    wanted = text.strip().lower()
    known = list(names)
    for name in known:
        if name == wanted:
            return name
    raise FaultError(f"unknown device {text!r}: expected one of {', '.join(known)}") from None


def _kind(kind: FaultKind | str) -> FaultKind:
    try:
        return kind if isinstance(kind, FaultKind) else FaultKind(str(kind).strip().lower())
    except ValueError:
        kinds = ", ".join(f.value for f in FaultKind)
        raise FaultError(f"unknown fault kind {kind!r}: expected one of {kinds}") from None


def parse_fault(
    kind: FaultKind | str,
    code: int | None = None,
    pattern: GarbagePattern | str | None = None,
    *,
    inverter: bool,
    pv_inverter: bool = False,
) -> Fault | None:
    """Validate a fault request for a meter, an inverter or a PV inverter; the fault, None for `clear`."""
    k = _kind(kind)
    if k is FaultKind.IGNORE_LIMIT and not pv_inverter:
        raise FaultError("kind 'ignore-limit' is a PV inverter's (devices.pv_inverter) only")
    if code is not None and k is not FaultKind.EXCEPTION:
        raise FaultError(f"a code goes with kind 'exception' only, not {k.value!r}")
    if pattern is not None and k is not FaultKind.GARBAGE:
        raise FaultError(f"a pattern goes with kind 'garbage' only, not {k.value!r}")
    if k is FaultKind.CLEAR:
        return None
    if k is FaultKind.EXCEPTION:
        c = default_exception_code("", inverter=inverter) if code is None else code
        if isinstance(c, bool) or not isinstance(c, int) or c not in EXCEPTION_CODES:
            allowed = ", ".join(f"0x{x:02X}" for x in sorted(EXCEPTION_CODES))
            raise FaultError(f"exception code {code!r} is not a Modbus exception code ({allowed})")
        return Fault(k, code=c)
    if k is FaultKind.GARBAGE:
        try:
            p = GarbagePattern.MIXED if pattern is None else GarbagePattern(str(pattern).strip().lower())
        except ValueError:
            pats = ", ".join(x.value for x in GarbagePattern)
            raise FaultError(f"unknown garbage pattern {pattern!r}: expected one of {pats}") from None
        return Fault(k, pattern=p)
    return Fault(k)


def make_fault(
    device: DeviceName | str,
    kind: FaultKind | str,
    code: int | None = None,
    pattern: GarbagePattern | str | None = None,
) -> tuple[DeviceName, Fault | None]:
    """Validate a fault request for a device of a one-device site; the device and the fault (None for
    `clear`)."""
    dev = DeviceName(parse_device(device))
    return dev, parse_fault(kind, code, pattern, inverter=dev is DeviceName.INVERTER)
