"""Register images: the plant's own copy of each device's holding and input registers.

The plant writes whole ticks into an image synchronously, on the event loop that also serves Modbus, so
a request never sees half a tick. The Modbus server (pymodbus `SimDevice`) copies the requested range from
the image at each access, and reports client writes back to the plant.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Coroutine, Iterable
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice


class RegisterTable(enum.StrEnum):
    HOLDING = "holding"
    INPUT = "input"


READ_HOLDING = 3
READ_INPUT = 4
_HOLDING_CODES = frozenset({3, 6, 16, 22, 23})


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

    def sim_data(self) -> list[SimData]:
        """Runs of equal access, covering the whole table (gaps read as 0 and refuse writes)."""
        out: list[SimData] = []
        i = 0
        while i < len(self.regs):
            j = i
            while j < len(self.regs) and self.writable[j] == self.writable[i]:
                j += 1
            out.append(
                SimData(
                    address=self.start + i,
                    values=[0] * (j - i),
                    datatype=DataType.REGISTERS,
                    readonly=not self.writable[i],
                )
            )
            i = j
        return out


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

    def sim_device(self, device_id: int) -> SimDevice:
        """A pymodbus SimDevice whose every access is served from (and written into) this image."""
        holding = self._tables.get(RegisterTable.HOLDING)
        inputs = self._tables.get(RegisterTable.INPUT)
        # SimDevice wants every one of its four tables non-empty: a never-valid register stands in for a
        # table the device lacks, and 16 coils at the top of the address space for the bit tables.
        absent = [SimData(address=0xFFFF, datatype=DataType.INVALID)]
        bits = [SimData(address=0xFFF0, values=[False] * 16, datatype=DataType.BITS)]
        return SimDevice(
            id=device_id,
            simdata=(
                bits,
                [SimData(address=0xFFF0, values=[False] * 16, datatype=DataType.BITS)],
                holding.sim_data() if holding else absent,
                inputs.sim_data() if inputs else list(absent),
            ),
            action=self._action(),
        )

    def _action(
        self,
    ) -> Callable[
        [int, int, int, int, list[int], list[int] | list[bool] | None], Coroutine[None, None, ExcCodes | None]
    ]:
        async def action(
            function_code: int,
            start_address: int,
            address: int,
            count: int,
            current: list[int],
            set_values: list[int] | list[bool] | None,
        ) -> ExcCodes | None:
            table = RegisterTable.HOLDING if function_code in _HOLDING_CODES else RegisterTable.INPUT
            t = self._tables.get(table)
            if t is None or t.start != start_address:  # a stand-in table: the runtime refuses it anyway
                return ExcCodes.ILLEGAL_ADDRESS
            i = address - start_address
            if set_values is not None:
                values = [int(v) for v in set_values]
                old = t.regs[i : i + len(values)]
                t.regs[i : i + len(values)] = values
                for hook in self._write_hooks:
                    if (code := hook(table, address, values)) is not None:
                        t.regs[i : i + len(values)] = old
                        return ExcCodes(code)
            n = max(count, len(set_values) if set_values is not None else 0)
            current[i : i + n] = t.regs[i : i + n]
            return None

        return action
