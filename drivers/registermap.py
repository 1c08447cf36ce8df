"""Register maps: a device's Modbus registers as YAML data, validated at load, and the read-block planner.

A map lives in `config/devices/<name>.yaml` (or any file) and follows the schema below; unknown keys are
refused, and so are overlapping registers, duplicate names, writable input registers and dangling
scale-factor references. Addresses are 0-based wire addresses (what goes into the Modbus frame).

    device: circutor-cvm-1d
    description: Circutor CVM-1D power analyser
    word_order: big          # big = high word first (32-bit types)
    byte_order: big          # big = high byte first inside each 16-bit register
    read_gap_max: 16         # a read block may span holes of up to this many unmapped registers
    registers:
      - name: active_power
        table: input         # input | holding
        address: 4           # 0-based wire address
        type: int32          # int16 | uint16 | int32 | uint32 | float32
        scale: 1.0           # engineering value = raw * scale (* 10**sf with scale_register)
        unit: W
        access: r            # r | rw (rw only on holding registers)
        min: -60000          # optional plausibility bounds of the engineering value
        max: 60000

SunSpec maps declare their default model chain under `sunspec:` and give registers as `model` + `offset`
(offset counted from the model's ID register, as in the SunSpec tables) instead of `address`; the loader
computes the addresses of that default layout and adds the "SunS" marker, the model headers and the end
marker as constant registers (names starting `sunspec_`). `RegisterMap.relocated()` moves the registers to
the chain found on a real device.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, field_validator, model_validator

from config.loader import ConfigError, load_model
from drivers.errors import DeviceMisconfigured

__all__ = [
    "READ_COUNT_MAX",
    "SUNSPEC_END_ID",
    "SUNSPEC_MARKER",
    "ReadBlock",
    "Register",
    "RegisterMap",
    "RegisterType",
    "SunSpecLayout",
    "SunSpecModel",
    "load_register_map",
    "map_names",
    "plan_blocks",
]

RegisterType = Literal["int16", "uint16", "int32", "uint32", "float32"]
Table = Literal["input", "holding"]
Order = Literal["big", "little"]

WORDS: dict[str, int] = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}
READ_COUNT_MAX = 40  # registers per request: the Circutor limit (20 values), safe for every device here
SUNSPEC_MARKER = 0x53756E53  # "SunS" as a big-endian uint32
SUNSPEC_END_ID = 0xFFFF
_GENERATED_PREFIX = "sunspec_"

Name = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]*$", max_length=64)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


class Register(_Strict):
    """One value of a device: where it is, how it is encoded, and how far it can be trusted."""

    name: Name
    table: Table
    address: int = Field(ge=0, le=65535, description="0-based wire address of the first register")
    type: RegisterType
    scale: float = Field(1.0, description="engineering value = raw * scale [unit per count]")
    scale_register: Name | None = Field(
        None, description="an int16 SunSpec scale-factor register: value = raw * scale * 10**sf"
    )
    unit: str = ""
    access: Literal["r", "rw"] = "r"
    min: float | None = Field(None, description="lowest plausible engineering value; below it is invalid")
    max: float | None = Field(None, description="highest plausible engineering value; above it is invalid")
    invalid_raw: tuple[int, ...] | None = Field(
        None, description="raw values the device sends on error; null = the defaults of the type"
    )
    constant: float | None = Field(
        None, description="the device always reports this value (markers, headers)"
    )
    description: str = ""
    site_specific: bool = Field(False, description="not in any public document: confirm on the real device")
    unconfirmed: str = Field(
        "", max_length=120, description="what public documents leave unconfirmed (e.g. the scaling)"
    )
    word_order: Order = "big"
    byte_order: Order = "big"
    model: int | None = Field(None, ge=1, le=65534, description="SunSpec model id the register belongs to")
    offset: int | None = Field(None, ge=0, le=65535, description="SunSpec offset from the model ID register")

    @field_validator("scale")
    @classmethod
    def _scale(cls, value: float) -> float:
        if value == 0 or not math.isfinite(value):
            raise ValueError("scale must be finite and non-zero")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> Register:
        if self.access == "rw" and self.table != "holding":
            raise ValueError(f"register {self.name!r}: only holding registers can be written (access rw)")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ValueError(f"register {self.name!r}: min ({self.min}) is above max ({self.max})")
        if self.address + self.count > 65536:
            raise ValueError(f"register {self.name!r} runs past the end of the address space")
        if (self.model is None) != (self.offset is None):
            raise ValueError(f"register {self.name!r}: give both model and offset, or neither")
        if self.constant is not None and self.access != "r":
            raise ValueError(f"register {self.name!r}: a constant register cannot be writable")
        return self

    @property
    def count(self) -> int:
        """Number of 16-bit registers the value occupies."""
        return WORDS[self.type]

    @property
    def end(self) -> int:
        """One past the last register address."""
        return self.address + self.count

    @property
    def writable(self) -> bool:
        return self.access == "rw"

    @property
    def generated(self) -> bool:
        """A SunSpec marker/header register added by the loader."""
        return self.name.startswith(_GENERATED_PREFIX)


class SunSpecModel(_Strict):
    id: int = Field(ge=1, le=65534, description="SunSpec model id")
    length: int = Field(ge=0, le=65535, description="model length L: registers after the ID and L header")
    start: int | None = Field(
        None, ge=0, le=65535, description="address of the ID register; null = right after the previous model"
    )


class SunSpecLayout(_Strict):
    """The model chain of a SunSpec device: the marker at `base`, then the models, then the end marker."""

    base: int = Field(40000, ge=0, le=65535, description="address of the 'SunS' marker (0, 40000 or 50000)")
    models: tuple[SunSpecModel, ...] = Field(min_length=1)

    def starts(self) -> dict[int, int]:
        """Model id -> address of its ID register."""
        out: dict[int, int] = {}
        nxt = self.base + 2
        for m in self.models:
            start = nxt if m.start is None else m.start
            if m.id in out:
                raise ValueError(f"SunSpec model {m.id} is listed twice")
            out[m.id] = start
            nxt = start + 2 + m.length
        return out

    def end(self) -> int:
        """Address of the end marker: right after the last model."""
        starts = self.starts()
        last = self.models[-1]
        return starts[last.id] + 2 + last.length

    def length_of(self, model_id: int) -> int:
        for m in self.models:
            if m.id == model_id:
                return m.length
        raise KeyError(model_id)


@dataclass(frozen=True, slots=True)
class ReadBlock:
    """One read request: `count` registers of `table` from `address`, covering `registers`."""

    table: Table
    address: int
    count: int
    registers: tuple[Register, ...]

    @property
    def end(self) -> int:
        return self.address + self.count

    @property
    def has_holes(self) -> bool:
        return sum(r.count for r in self.registers) != self.count

    def words_of(self, words: list[int], reg: Register) -> list[int]:
        """The slice of a block response that holds `reg`."""
        lo = reg.address - self.address
        return words[lo : lo + reg.count]


def plan_blocks(
    registers: Iterable[Register], *, count_max: int = READ_COUNT_MAX, gap_max: int = 0
) -> tuple[ReadBlock, ...]:
    """Group registers into as few read requests as possible.

    A block holds registers of one table, spans at most `count_max` registers and skips at most `gap_max`
    unmapped registers between two mapped ones. Registers are taken in address order and each block is
    extended as far as it may go; for this partition problem (a sorted sequence cut into runs, where any
    sub-run of a valid run is valid) the greedy cut is optimal: no plan has fewer requests.
    """
    by_table: dict[str, list[Register]] = {}
    for reg in registers:
        by_table.setdefault(reg.table, []).append(reg)
    blocks: list[ReadBlock] = []
    for table in ("input", "holding"):
        regs = sorted({r.name: r for r in by_table.get(table, [])}.values(), key=lambda r: r.address)
        run: list[Register] = []
        for reg in regs:
            if run and (reg.address - run[-1].end > gap_max or reg.end - run[0].address > count_max):
                blocks.append(_block(run))
                run = []
            run.append(reg)
        if run:
            blocks.append(_block(run))
    return tuple(blocks)


def _block(run: list[Register]) -> ReadBlock:
    start = run[0].address
    end = max(r.end for r in run)
    return ReadBlock(run[0].table, start, end - start, tuple(run))


class RegisterMap(_Strict):
    """A device's register map, validated."""

    device: str = Field(pattern=r"^[a-z0-9][a-z0-9_.-]*$", max_length=64)
    description: str = ""
    word_order: Order = Field("big", description="big = high word first (32-bit types)")
    byte_order: Order = Field("big", description="big = high byte first inside each register")
    read_count_max: int = Field(READ_COUNT_MAX, ge=1, le=125, description="registers per read request")
    read_gap_max: int = Field(
        0, ge=0, le=124, description="unmapped registers a read block may span (the device must answer them)"
    )
    sunspec: SunSpecLayout | None = None
    registers: tuple[Register, ...] = Field(min_length=1)

    _by_name: dict[str, Register] = PrivateAttr(default_factory=dict)
    # the map is frozen, so the read plan of a set of names is too: computed once, not every cycle
    _plans: dict[tuple[tuple[str, ...] | None, int | None], tuple[ReadBlock, ...]] = PrivateAttr(
        default_factory=dict
    )

    @model_validator(mode="before")
    @classmethod
    def _expand(cls, data: Any) -> Any:
        """Inherit word and byte order, lay out SunSpec registers and add the SunSpec markers."""
        if not isinstance(data, dict) or not isinstance(data.get("registers"), list | tuple):
            return data
        word_order = data.get("word_order", "big")
        byte_order = data.get("byte_order", "big")
        regs: list[Any] = []
        for reg in data["registers"]:
            if isinstance(reg, dict):
                reg = {"word_order": word_order, "byte_order": byte_order, **reg}
            regs.append(reg)
        layout_raw = data.get("sunspec")
        if layout_raw is not None:
            layout = SunSpecLayout.model_validate(layout_raw)
            starts = layout.starts()
            for reg in regs:
                if not isinstance(reg, dict):
                    continue
                name = reg.get("name", "?")
                if isinstance(name, str) and name.startswith(_GENERATED_PREFIX):
                    raise ValueError(f"register {name!r}: names starting {_GENERATED_PREFIX!r} are reserved")
                if "model" in reg:
                    if "address" in reg:
                        raise ValueError(f"register {name!r}: give address or model + offset, not both")
                    if reg["model"] not in starts:
                        raise ValueError(f"register {name!r}: model {reg['model']} is not in sunspec.models")
                    if isinstance(reg.get("offset"), int):
                        reg["address"] = starts[reg["model"]] + reg["offset"]
            regs.extend(_sunspec_headers(layout, word_order, byte_order))
        return {**data, "registers": regs}

    @model_validator(mode="after")
    def _check(self) -> RegisterMap:
        names: dict[str, Register] = {}
        for reg in self.registers:
            if reg.name in names:
                raise ValueError(f"register name {reg.name!r} is used twice")
            names[reg.name] = reg
        for reg in self.registers:
            if reg.scale_register is not None:
                sf = names.get(reg.scale_register)
                if sf is None:
                    raise ValueError(
                        f"register {reg.name!r}: scale_register {reg.scale_register!r} is not mapped"
                    )
                if sf.type != "int16" or sf.scale_register is not None or sf.scale != 1:
                    raise ValueError(
                        f"register {reg.name!r}: scale_register {sf.name!r} must be a plain int16 (sunssf)"
                    )
            if reg.model is not None:
                if self.sunspec is None:
                    raise ValueError(f"register {reg.name!r}: model/offset need a sunspec: layout")
                length = self.sunspec.length_of(reg.model)
                assert reg.offset is not None
                if reg.offset < 2 or reg.offset + reg.count > length + 2:
                    raise ValueError(
                        f"register {reg.name!r}: offset {reg.offset} lies outside model {reg.model} "
                        f"(data offsets 2..{length + 1})"
                    )
        for table in ("input", "holding"):
            regs = sorted((r for r in self.registers if r.table == table), key=lambda r: r.address)
            for a, b in itertools.pairwise(regs):
                if b.address < a.end:
                    raise ValueError(
                        f"registers {a.name!r} ({table} {a.address}..{a.end - 1}) and {b.name!r} "
                        f"({table} {b.address}..{b.end - 1}) overlap"
                    )
        return self

    def model_post_init(self, context: Any, /) -> None:
        self._by_name.update({r.name: r for r in self.registers})

    # -- lookups ---------------------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.registers)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def get(self, name: str) -> Register:
        """The register called `name`; DeviceMisconfigured when the map has none."""
        try:
            return self._by_name[name]
        except KeyError:
            raise DeviceMisconfigured(f"register map {self.device!r} has no register {name!r}") from None

    def with_dependencies(self, names: Iterable[str]) -> list[Register]:
        """The registers called `names` plus the scale-factor registers they need, without duplicates."""
        out: dict[str, Register] = {}
        for name in names:
            reg = self.get(name)
            out[reg.name] = reg
            if reg.scale_register is not None:
                out[reg.scale_register] = self.get(reg.scale_register)
        return list(out.values())

    def blocks(
        self, names: Iterable[str] | None = None, *, gap_max: int | None = None
    ) -> tuple[ReadBlock, ...]:
        """The read requests that fetch `names` (default: every register) and their scale factors."""
        key = (None if names is None else tuple(names), gap_max)
        plan = self._plans.get(key)
        if plan is None:
            regs = list(self.registers) if key[0] is None else self.with_dependencies(key[0])
            gap = self.read_gap_max if gap_max is None else gap_max
            plan = self._plans[key] = plan_blocks(regs, count_max=self.read_count_max, gap_max=gap)
        return plan

    # -- SunSpec ---------------------------------------------------------------------------------------

    def relocated(self, found: Mapping[int, tuple[int, int]], base: int) -> RegisterMap:
        """This map moved to the SunSpec chain found on a device.

        `found` maps model id -> (address of its ID register, its length L) as read from the device; `base`
        is where the "SunS" marker was found. Registers of models the device lacks, or beyond a shorter
        model's length, are dropped (reading them raises DeviceMisconfigured), as are registers whose
        scale factor was dropped.
        """
        if self.sunspec is None:
            raise DeviceMisconfigured(f"register map {self.device!r} is not a SunSpec map")
        models = [
            SunSpecModel(id=m.id, length=found[m.id][1], start=found[m.id][0])
            for m in self.sunspec.models
            if m.id in found
        ]
        if not models:
            raise DeviceMisconfigured(f"the device has none of the SunSpec models of map {self.device!r}")
        lengths = {m.id: m.length for m in models}
        kept: dict[str, dict[str, Any]] = {}
        for reg in self.registers:
            if reg.generated:
                continue
            if reg.model is not None:
                assert reg.offset is not None
                if reg.model not in lengths or reg.offset + reg.count > lengths[reg.model] + 2:
                    continue
            dumped = reg.model_dump(exclude_defaults=True)
            if reg.model is not None:
                dumped.pop("address", None)
            kept[reg.name] = dumped
        kept = {
            n: d for n, d in kept.items() if d.get("scale_register") is None or d["scale_register"] in kept
        }
        data = self.model_dump(exclude={"registers", "sunspec"})
        data["sunspec"] = {"base": base, "models": [m.model_dump() for m in models]}
        data["registers"] = list(kept.values())
        return RegisterMap.model_validate(data)


def _sunspec_headers(layout: SunSpecLayout, word_order: str, byte_order: str) -> list[dict[str, Any]]:
    common = {"table": "holding", "access": "r", "word_order": word_order, "byte_order": byte_order}
    out: list[dict[str, Any]] = [
        {
            **common,
            "name": "sunspec_marker",
            "address": layout.base,
            "type": "uint32",
            "constant": SUNSPEC_MARKER,
            "description": "the SunSpec marker 'SunS'",
        }
    ]
    starts = layout.starts()
    for m in layout.models:
        start = starts[m.id]
        out.append({**common, "name": f"sunspec_model_{m.id}_id", "address": start, "type": "uint16",
                    "constant": m.id, "description": f"SunSpec model {m.id}: model id"})  # fmt: skip
        out.append({**common, "name": f"sunspec_model_{m.id}_length", "address": start + 1, "type": "uint16",
                    "constant": m.length, "description": f"SunSpec model {m.id}: length L"})  # fmt: skip
    end = layout.end()
    out.append({**common, "name": "sunspec_end_id", "address": end, "type": "uint16",
                "constant": SUNSPEC_END_ID, "description": "SunSpec end marker"})  # fmt: skip
    out.append({**common, "name": "sunspec_end_length", "address": end + 1, "type": "uint16",
                "constant": 0, "description": "SunSpec end marker length"})  # fmt: skip
    return out


# -- loading -------------------------------------------------------------------------------------------


def devices_dir() -> Path:
    """The folder of the register maps shipped with the project."""
    return Path(str(resources.files("config") / "devices"))


def map_names() -> list[str]:
    """Names of the shipped register maps."""
    return sorted(p.stem for p in devices_dir().glob("*.yaml"))


def load_register_map(name_or_path: str | Path) -> RegisterMap:
    """Load a register map: a name in config/devices (without .yaml) or a path to a YAML file.

    Raises DeviceMisconfigured (from the loader's ConfigError, which carries file, field and line) when the
    file is missing or invalid.
    """
    text = str(name_or_path)
    if isinstance(name_or_path, Path) or "/" in text or "\\" in text or text.endswith((".yaml", ".yml")):
        path = Path(name_or_path)
    else:
        path = devices_dir() / f"{text}.yaml"
        if not path.is_file():
            known = ", ".join(map_names()) or "none"
            raise DeviceMisconfigured(f"no register map named {text!r} (known: {known})")
    try:
        return load_model(RegisterMap, path)
    except ConfigError as exc:
        raise DeviceMisconfigured(f"invalid register map: {exc}") from exc
