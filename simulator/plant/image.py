"""Register images: the plant's own copy of each device's holding and input registers.

The plant writes whole ticks into an image synchronously, on the event loop that also serves Modbus, so
a request never sees half a tick. The Modbus server (simulator/plant/server.py) reads the requested range
from the image at each access, and passes client writes through the plant's write hooks.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable
from dataclasses import dataclass


class RegisterTable(enum.StrEnum):
    HOLDING = "holding"
    INPUT = "input"


ILLEGAL_ADDRESS = 0x02  # the Modbus exception code for a register a device does not have


@dataclass(frozen=True)
class Span:
    """Registers of one value: `count` registers from `address`; `writable` by a Modbus client."""

    table: RegisterTable
    address: int
    count: int
    writable: bool


class _TableImage:
    def __init__(self, spans: list[Span]) -> None:
        spans = sorted(spans, key=lambda s: s.address)
        self.start = spans[0].address
        end = max(s.address + s.count for s in spans)
        self.regs = [0] * (end - self.start)
        self.writable = [False] * (end - self.start)
        self.defined = [False] * (end - self.start)
        for s in spans:
            for a in range(s.address, s.address + s.count):
                i = a - self.start
                if self.defined[i]:
                    raise ValueError(f"{s.table.value} register {a} is defined twice")
                self.defined[i] = True
                self.writable[i] = s.writable

    @property
    def end(self) -> int:
        return self.start + len(self.regs)


WriteHook = Callable[[RegisterTable, int, list[int]], int | None]
"""Called with a client write already in the image; returns None to accept it, or a Modbus exception
code to refuse it (the image is then restored)."""


class RegisterImage:
    """The holding and input registers of one device, 0-based wire addresses, uint16 each."""

    def __init__(self, spans: Iterable[Span]) -> None:
        by_table: dict[RegisterTable, list[Span]] = {}
        for s in spans:
            if s.count < 1 or s.address < 0 or s.address + s.count > 0x10000:
                raise ValueError(f"register span {s} is outside the 16-bit address space")
            by_table.setdefault(s.table, []).append(s)
        self._tables = {t: _TableImage(v) for t, v in by_table.items()}
        self._write_hooks: list[WriteHook] = []
        self.version = 0  # incremented by every plant-side update

    def tables(self) -> tuple[RegisterTable, ...]:
        return tuple(self._tables)

    def span_of(self, table: RegisterTable) -> tuple[int, int] | None:
        """First address and one past the last address of a table, None when the device has none."""
        t = self._tables.get(table)
        return None if t is None else (t.start, t.end)

    def _table(self, table: RegisterTable, address: int, count: int) -> _TableImage:
        t = self._tables.get(table)
        if t is None or address < t.start or address + count > t.end:
            raise KeyError(f"{table.value} registers {address}..{address + count - 1} are not in this device")
        return t

    def read(self, table: RegisterTable, address: int, count: int) -> list[int]:
        t = self._table(table, address, count)
        i = address - t.start
        return t.regs[i : i + count]

    def write(self, table: RegisterTable, address: int, values: list[int]) -> None:
        """Plant-side write: no access check; values are uint16."""
        t = self._table(table, address, len(values))
        for v in values:
            if not 0 <= v <= 0xFFFF:
                raise ValueError(f"register value {v} is not a uint16")
        i = address - t.start
        t.regs[i : i + len(values)] = values
        self.version += 1

    def on_client_write(self, hook: WriteHook) -> None:
        self._write_hooks.append(hook)

    # -- the Modbus side -------------------------------------------------------------------------------

    def client_read(self, table: RegisterTable, address: int, count: int) -> list[int] | None:
        """What a Modbus client reads: the registers, None when the range is outside the table (the
        server answers 0x02, illegal data address). Gaps between defined registers read as 0."""
        t = self._tables.get(table)
        if t is None or address < t.start or address + count > t.end:
            return None
        i = address - t.start
        return t.regs[i : i + count]

    def client_write(self, address: int, values: list[int]) -> int | None:
        """A Modbus client's write to holding registers: None when accepted, else the exception code
        (0x02 for a register that is not there or not writable; a hook's own code when the plant refuses
        the value, the image then unchanged)."""
        t = self._tables.get(RegisterTable.HOLDING)
        if t is None or address < t.start or address + len(values) > t.end:
            return ILLEGAL_ADDRESS
        i = address - t.start
        if not all(t.writable[i : i + len(values)]):
            return ILLEGAL_ADDRESS
        old = t.regs[i : i + len(values)]
        t.regs[i : i + len(values)] = values
        for hook in self._write_hooks:
            if (code := hook(RegisterTable.HOLDING, address, values)) is not None:
                t.regs[i : i + len(values)] = old
                return code
        return None
