"""The configuration schema: the site, the battery and the strategy setpoints.

Every model refuses unknown keys, every field carries its unit in its name or description, and every
field has the default of the reference site (the University of Évora microgrid of Foles et al.).
"""

from __future__ import annotations

import datetime as dt
import enum
import ipaddress
import math
import typing
import zoneinfo
from typing import Annotated, Literal
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationInfo, field_validator, model_validator

from config.rules import RuleError as RuleError  # raised by the models here; config_watch reads it
from config.tariff import Tariff


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_a_number(cls, value: object, info: ValidationInfo) -> object:
        """`capacity_wh: true` is a slip, not 1 Wh: a boolean is refused where a number is expected."""
        if isinstance(value, bool) and info.field_name is not None:
            annotation = cls.model_fields[info.field_name].annotation
            if annotation in (int, float) or set(typing.get_args(annotation)) & {int, float}:
                raise ValueError(f"expected a number, got {str(value).lower()}")
        return value


class Strategy(enum.StrEnum):
    """The energy-management strategies: the paper's three, and the planner's."""

    SCM = "scm"  # self-consumption maximisation
    SCM_RR = "scm-rr"  # + PV ramp-rate control with a moving-average filter
    SCM_RR_WF = "scm-rr-wf"  # + night charging armed by a day-ahead weather forecast
    SCM_RR_PLAN = "scm-rr-plan"  # SCM + ramp control following a cost-optimal plan (not the paper's)


PAPER_STRATEGIES = (Strategy.SCM, Strategy.SCM_RR, Strategy.SCM_RR_WF)
"""The paper's three strategies: what a simulation runs unless told otherwise."""


def _hhmm(value: object) -> object:
    if isinstance(value, str):
        try:
            parsed = dt.time.fromisoformat(value)
        except ValueError as exc:
            raise ValueError(f"expected a local time 'HH:MM', got {value!r}") from exc
        if parsed.tzinfo is not None:  # the site's zone says which offset is in force
            raise ValueError(f"expected a local time 'HH:MM' without an offset, got {value!r}")
        return parsed
    if isinstance(value, int) and not isinstance(value, bool):
        # YAML 1.1 reads an unquoted 01:30 as the sexagesimal number 90: 00:00 .. 23:59 are 0 .. 1439
        if not 0 <= value < 24 * 60:
            raise ValueError("expected a local time 'HH:MM', got a number outside 0..1439 (00:00..23:59)")
        return dt.time(value // 60, value % 60)
    if isinstance(value, dt.time):
        return value
    raise ValueError(f"expected a local time 'HH:MM', got {type(value).__name__} {value!r:.40}")


MAX_POWER_W = 1e9
"""The largest power a site's field may hold [W] (a gigawatt: far beyond any building, and far below
where a year's energy in Wh or a ramp in W/s stops being a finite float)."""
MAX_ENERGY_WH = 1e10
"""The largest battery capacity [Wh] (10 GWh)."""

LocalTime = Annotated[dt.time, Field(description="local wall-clock time HH:MM")]


class PvArray(_Strict):
    nameplate_w: float = Field(
        6740.0, gt=0, le=MAX_POWER_W, description="PV nameplate DC power [W]; the ramp limit refers to it"
    )
    tilt_deg: float = Field(35.0, ge=0, le=90, description="array tilt from horizontal [deg]")
    azimuth_deg: float = Field(180.0, ge=0, lt=360, description="array azimuth, 180 = south [deg]")
    inverter_efficiency: float = Field(0.96, ge=0.5, le=1, description="PV inverter nominal efficiency [-]")
    temperature_coefficient_per_c: float = Field(
        -0.004, ge=-0.01, le=0, description="PV power temperature coefficient [1/degC]"
    )


class Site(_Strict):
    name: str = "UÉvora microgrid, Évora, Portugal"
    latitude_deg: float = Field(38.5701, ge=-90, le=90)
    longitude_deg: float = Field(-7.9104, ge=-180, le=180)
    altitude_m: float = Field(290.0, ge=-500, le=9000)
    timezone: str = Field("Europe/Lisbon", description="IANA time zone of the site's local time")
    pv: PvArray = PvArray()

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        try:
            zoneinfo.ZoneInfo(value)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError, OSError) as exc:  # OSError: "Europe" is a folder
            raise ValueError(f"unknown IANA time zone {value!r}") from exc
        return value

    @property
    def tz(self) -> zoneinfo.ZoneInfo:
        return zoneinfo.ZoneInfo(self.timezone)


class Battery(_Strict):
    capacity_wh: float = Field(
        66_500.0, gt=0, le=MAX_ENERGY_WH, description="useful DC capacity [Wh] (paper: 66.5 +- 4 kWh)"
    )
    charge_power_max_w: float = Field(
        5000.0, gt=0, le=MAX_POWER_W, description="AC charge power limit of the inverter [W]"
    )
    discharge_power_max_w: float = Field(
        5000.0, gt=0, le=MAX_POWER_W, description="AC discharge limit of the inverter [W]"
    )
    soc_min: float = Field(0.20, ge=0, lt=1, description="lower end of the SOC control window [0..1]")
    soc_max: float = Field(0.70, gt=0, le=1, description="upper end of the SOC control window [0..1]")
    ac_dc_efficiency: float = Field(0.88, ge=0.5, le=1, description="inverter AC/DC efficiency, each way [-]")
    standby_w: float = Field(
        30.0, ge=0, le=MAX_POWER_W, description="standby consumption of the battery system, AC side [W]"
    )
    initial_soc: float = Field(0.30, ge=0, le=1, description="SOC at the start of a simulation [0..1]")
    capacity_soc_span: float = Field(
        0.85,
        ge=0.05,
        le=1,
        description="SOC span over which capacity_wh is delivered [0..1] (paper: 85 % DOD)",
    )
    dc_round_trip_efficiency: float = Field(
        0.771, ge=0.2, le=1, description="battery round trip on the DC side [-] (paper: 77.1 +- 3.4 %)"
    )

    @model_validator(mode="after")
    def _window(self) -> Battery:
        if self.soc_min >= self.soc_max:
            raise ValueError(f"soc_min ({self.soc_min}) must be below soc_max ({self.soc_max})")
        return self

    @property
    def charge_ac_wh_per_soc(self) -> float:
        """AC energy that raises the SOC from 0 to 1 on charge, estimated on the safe side [Wh]: the DC
        energy a discharge delivers per unit of SOC, over the whole DC round trip and the inverter."""
        dc_wh_per_soc = self.capacity_wh / self.capacity_soc_span
        return dc_wh_per_soc / (self.dc_round_trip_efficiency * self.ac_dc_efficiency)


class NightCharge(_Strict):
    """Night charging of strategy SCM+RR+WF (paper Fig. 5)."""

    power_w: Annotated[float, Field(gt=0)] | Literal["auto"] = Field(
        2700.0,
        description="constant AC charge power during the night charge [W] (the paper's 2700 W), or auto: "
        "the power that reaches target_soc by end_time from the SOC at the start, within the charge limit",
    )
    decision_time: LocalTime = Field(dt.time(1, 30), description="local time of the forecast decision")
    start_time: LocalTime = Field(dt.time(2, 0), description="local time the charge may start")
    end_time: LocalTime = Field(dt.time(8, 0), description="local time the charge window ends")
    target_soc: float = Field(0.50, gt=0, le=1, description="the charge stops at this SOC [0..1]")
    low_soc_trigger: float | None = Field(
        None,
        ge=0,
        le=1,
        description="also arm the charge when the SOC at decision time is below this [0..1]; null = off",
    )

    _coerce_times = field_validator("decision_time", "start_time", "end_time", mode="before")(_hhmm)

    @model_validator(mode="after")
    def _order(self) -> NightCharge:
        d, s, e = (_seconds(t) for t in (self.decision_time, self.start_time, self.end_time))
        if not (_after(s, d) <= _after(e, d)) or e == d:
            raise ValueError(
                "night charge times must follow each other within 24 h: "
                "decision_time <= start_time < end_time"
            )
        return self


def _seconds(t: dt.time) -> int:
    return t.hour * 3600 + t.minute * 60 + t.second


def _after(t: int, origin: int) -> int:
    return (t - origin) % 86400


class RampControl(_Strict):
    """How SCM+RR and SCM+RR+WF control the PV ramps (docs/ramp-control.md)."""

    method: Literal["limiter", "paper"] = Field(
        "limiter",
        description="limiter: bound the ramp of the grid exchange over as many cycles as an event lasts; "
        "paper: Foles et al.'s flowchart (PV + battery follows the PV moving average on violating samples)",
    )
    soc_reserve: float = Field(
        0.05,
        ge=0,
        lt=0.5,
        description="limiter: SOC kept from self-consumption at each end of the battery's SOC window, for "
        "ramp control only [0..1] (0.05 with a 0.20-0.70 window: SCM in 0.25-0.65)",
    )
    limiter_rate_fraction: float = Field(
        0.5,
        gt=0,
        le=1,
        description="limiter: the slope it allows the grid exchange, and its distance from the value "
        "metered one window before, as a fraction of the ramp limit [-] (below 1: the rest is headroom "
        "for what the loop's delay and the inverter's lag let through)",
    )
    window_s: float = Field(
        60.0,
        ge=2,
        le=900,
        description="limiter: the ramp limit holds over any window this long, as a utility's meter reads "
        "it [s]",
    )
    pv_feedforward: float = Field(
        0.75,
        ge=0,
        le=1,
        description="limiter: during a PV edge (two changes the same way), the share of the smaller of the "
        "last two changes it expects to go on over the next period and commands for, at most 30 % of the "
        "ramp limit over the window (feed-forward of the PV meter; 0 = off) [0..1]",
    )
    scope: Literal["grid", "pv_output"] = Field(
        "grid",
        description="limiter: what it bounds: grid, the grid exchange (the load's changes are smoothed "
        "too); pv_output, the PV + battery output alone (a PV plant's ramp rule)",
    )


class GridLimits(_Strict):
    """The grid connection's contract: import and export caps the battery holds where it has power and
    energy (peak shaving); the night charge throttles to stay under the import cap."""

    import_limit_w: float | None = Field(
        None, gt=0, description="the most the site may draw from the grid [W]; null = no cap"
    )
    export_limit_w: float | None = Field(
        None, ge=0, description="the most the site may feed into the grid [W]; null = no cap"
    )
    margin_w: float = Field(
        100.0, ge=0, description="the battery aims this far inside a cap, for the loop's delay [W]"
    )


class PlanSettings(_Strict):
    """The planner of strategy scm-rr-plan (docs/planner.md): a cost-optimal SOC plan over the coming
    hours from the tariff, a PV forecast and a load forecast, solved again every `replan_min`."""

    horizon_h: float = Field(48.0, ge=6, le=168, description="how far ahead the plan looks [h]")
    replan_min: float = Field(15.0, ge=5, le=60, description="a new plan every this many minutes [min]")
    deadline_s: float = Field(
        5.0, gt=0, le=60, description="a solve that takes longer is abandoned: the paper's rule instead [s]"
    )
    throughput_eur_per_kwh: float = Field(
        0.002, ge=0, le=1, description="cost per kWh of AC charge + discharge (wear) [EUR/kWh]"
    )
    forecast: Literal["open-meteo", "ipma-class", "persistence"] = Field(
        "open-meteo",
        description="the daemon's PV forecast: open-meteo (ipma-class behind it), ipma-class or persistence",
    )
    default_load_w: float = Field(
        800.0, ge=0, le=1e7, description="the load forecast before any load has been measured [W]"
    )
    grid_charge_min_w: float = Field(
        100.0, ge=0, le=1e6, description="a planned grid charge below this is not started [W]"
    )


class Setpoints(_Strict):
    """Operator setpoints of the strategy: what may be edited live."""

    strategy: Strategy = Strategy.SCM_RR_WF
    control_period_s: float = Field(2.0, ge=0.1, le=60, description="control cycle period [s]")
    ramp_limit_pct_per_min: float = Field(
        10.0, gt=0, le=100, description="ramp-rate limit [%/min of the PV nameplate]"
    )
    moving_average_window_s: float = Field(
        20.0, gt=0, le=3600, description="moving-average window of the paper's ramp control [s]"
    )
    ramp_control: RampControl = RampControl()
    cloudy_weather_types: frozenset[int] = Field(
        frozenset({4, 5, 14, 16, 17, 18}),
        description="IPMA idWeatherType values that count as cloudy (paper Table 3, bold set)",
    )

    @field_validator("cloudy_weather_types")
    @classmethod
    def _ipma_types(cls, value: frozenset[int]) -> frozenset[int]:
        unknown = sorted(t for t in value if not (t == -99 or 0 <= t <= 30))
        if unknown:
            raise ValueError(f"IPMA weather types are -99 and 0..30, got {str(unknown[0])[:20]}")
        return value

    night_charge: NightCharge = NightCharge()
    plan: PlanSettings = PlanSettings()
    grid: GridLimits = GridLimits()
    fallback_power_w: float = Field(
        0.0, description="battery command when measurements are missing or implausible [W], + = discharge"
    )

    @model_validator(mode="after")
    def _window_fits(self) -> Setpoints:
        if self.moving_average_window_s < self.control_period_s:
            raise ValueError(
                f"moving_average_window_s ({self.moving_average_window_s}) is shorter than "
                f"control_period_s ({self.control_period_s})"
            )
        return self

    @property
    def moving_average_samples(self) -> int:
        """Samples in the moving-average window (20 s at 2 s -> 10)."""
        return max(1, round(self.moving_average_window_s / self.control_period_s))

    @property
    def ring_samples(self) -> int:
        """Slots of the core's ring buffer: the paper method's moving average, or the limiter's history of
        the metered exchange over one window (a time and a value per cycle, and some to spare)."""
        if self.ramp_control.method == "paper":
            return self.moving_average_samples
        return 2 * (math.ceil(self.ramp_control.window_s / self.control_period_s) + 4)


class DeviceEndpoint(_Strict):
    """Where and how to reach one Modbus device, and which register map it speaks."""

    map: str = Field(description="register map: a name in config/devices (without .yaml) or a file path")
    transport: Literal["tcp", "rtu", "rtu-over-tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    serial_port: str | None = Field(None, description="serial device for transport rtu, e.g. /dev/ttyUSB0")
    baudrate: int = Field(19200, gt=0)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    device_id: int = Field(1, ge=0, le=247, description="Modbus device (unit) id")
    timeout_s: float = Field(0.5, gt=0, le=30, description="timeout of one request [s]")
    invert_power: bool = Field(False, description="negate the power this device reports (sign convention)")

    @model_validator(mode="after")
    def _serial(self) -> DeviceEndpoint:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("transport rtu needs serial_port")
        return self


Phase = Literal["L1", "L2", "L3"]
UNIT_NAME_PATTERN = r"^[a-z0-9](?:[a-z0-9_-]{0,30}[a-z0-9])?$"
_UNIT_NAME = Field(
    None,
    pattern=UNIT_NAME_PATTERN,
    description="the unit's name in logs, faults and telemetry (lower case, digits, - and _; up to 32 "
    "characters); default the role and the position, e.g. inverter-2",
)


class MeterUnit(DeviceEndpoint):
    """One meter of a role given as a list (`devices.pv_meters`, `devices.grid_meters`)."""

    name: str | None = _UNIT_NAME
    phase: Phase | None = Field(
        None, description="the phase it measures (a single-phase analyser on a three-phase site); null = all"
    )
    nameplate_w: float | None = Field(
        None, gt=0, le=MAX_POWER_W, description="PV meters: nameplate DC power of the array behind it [W] "
        "(the plant splits the PV between the meters in proportion); give it on every PV meter or on none"
    )  # fmt: skip


class InverterUnit(DeviceEndpoint):
    """One battery inverter of `devices.battery_inverters`: its endpoint, name, phase and limits."""

    name: str | None = _UNIT_NAME
    phase: Phase | None = Field(None, description="the phase it feeds (a single-phase unit); null = all")
    rated_power_w: float | None = Field(
        None,
        gt=0,
        le=MAX_POWER_W,
        description="rated AC power of the unit, both ways [W]; the default of the two limits",
    )
    charge_power_max_w: float | None = Field(
        None, gt=0, le=MAX_POWER_W, description="AC charge limit of the unit [W]; default rated_power_w, "
        "else battery.charge_power_max_w over the number of units"
    )  # fmt: skip
    discharge_power_max_w: float | None = Field(
        None, gt=0, le=MAX_POWER_W, description="AC discharge limit of the unit [W]; default rated_power_w, "
        "else battery.discharge_power_max_w over the number of units"
    )  # fmt: skip
    capacity_share: float | None = Field(
        None, gt=0, le=1, description="soc_source per-unit: its battery's share of battery.capacity_wh "
        "[0..1]; give it on every unit or on none (equal shares)"
    )  # fmt: skip

    def limits_w(self, battery: Battery, units: int) -> tuple[float, float]:
        """(charge, discharge) limits of the unit [W]: its own, else its rating, else an equal share of
        the battery's limits among `units` units."""
        rated = self.rated_power_w
        charge = self.charge_power_max_w or rated or battery.charge_power_max_w / units
        discharge = self.discharge_power_max_w or rated or battery.discharge_power_max_w / units
        return charge, discharge


DEFAULT_TOLERANCE_SHARE = 0.02
"""The default of `tolerance_w`: this share of the rated power (a SunSpec inverter's limit is accurate to
about 1 % of WMax)."""


class PvInverter(DeviceEndpoint):
    """A PV inverter whose active power the controller may limit (curtailment)."""

    map: str = Field(
        "sunspec-pv-inverter",
        description="register map: a name in config/devices (without .yaml) or a file path; any map with "
        "the registers pv_limit_pct and pv_limit_enable (the SunSpec map's names) works",
    )
    port: int = Field(5022, ge=1, le=65535)
    name: str = Field(
        "pv-inverter",
        pattern=UNIT_NAME_PATTERN,
        description="its name in logs, faults and telemetry (lower case, digits, - and _)",
    )
    rated_power_w: float | None = Field(
        None,
        gt=0,
        le=MAX_POWER_W,
        description="WMax, the inverter's AC rating that WMaxLimPct is a percentage of [W]; it wins over the "
        "device's own (SunSpec model 121 WMax); null = the device's (a device with none is refused), and "
        "site.pv.nameplate_w for the offline model",
    )
    revert_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="WMaxLimPct_RvrtTms written with each limit: the inverter drops the limit by itself "
        "when the controller stops refreshing it for this long [s]; more than 0 (an inverter that never "
        "reverts keeps a limit after a crash or a power cut of the controller); must exceed "
        "daemon.setpoint_keepalive_s",
    )
    response_time_constant_s: float = Field(
        1.0,
        ge=0,
        le=60,
        description="first-order lag of the inverter's output after a new limit, in the plant and the "
        "offline model [s]",
    )
    tolerance_w: float | None = Field(
        None,
        gt=0,
        le=MAX_POWER_W,
        description="the PV measured within this of the limit is held at it (the sky may give more); "
        "more than this above it for several cycles, the inverter ignores the limit [W]; null = 2 % of "
        "the rated power",
    )

    def rated_w(self, nameplate_w: float) -> float:
        """The rated power the controller plans with [W]: `rated_power_w`, else the PV nameplate."""
        return self.rated_power_w if self.rated_power_w is not None else nameplate_w

    def tolerance(self, nameplate_w: float) -> float:
        """`tolerance_w`, else its default share of the rated power [W]."""
        if self.tolerance_w is not None:
            return self.tolerance_w
        return DEFAULT_TOLERANCE_SHARE * self.rated_w(nameplate_w)


# role: (the singular field, the list field, the name of the one device, the prefix of a unit's name)
DEVICE_ROLES: dict[str, tuple[str, str, str]] = {
    "pv_meter": ("pv_meters", "pv-meter", "pv-meter"),
    "grid_meter": ("grid_meters", "grid-meter", "grid-meter"),
    "battery_inverter": ("battery_inverters", "inverter", "inverter"),
}


class Devices(_Strict):
    """The devices of the site; the defaults point at the software plant on loopback.

    Each role is given either as one device (`pv_meter`, `grid_meter`, `battery_inverter`: the
    configuration of a single-device site) or as a list of units (`pv_meters`, `grid_meters`,
    `battery_inverters`), never both. `meters(role)` and `inverters()` give the units either way, named.
    """

    pv_meter: DeviceEndpoint | None = DeviceEndpoint(map="circutor-cvm-1d", port=5020, device_id=1)
    grid_meter: DeviceEndpoint | None = DeviceEndpoint(map="circutor-cvm-1d", port=5020, device_id=2)
    battery_inverter: DeviceEndpoint | None = DeviceEndpoint(
        map="ingeteam-sun-storage", port=5021, device_id=1
    )
    pv_meters: tuple[MeterUnit, ...] | None = Field(
        None, min_length=1, description="several PV meters (or PV inverters' own measurements): summed"
    )
    grid_meters: tuple[MeterUnit, ...] | None = Field(
        None, min_length=1, description="several grid meters, e.g. one per phase: summed for the total"
    )
    battery_inverters: tuple[InverterUnit, ...] | None = Field(
        None, min_length=1, description="several battery inverters (on one battery or on several)"
    )
    soc_source: Literal["shared", "per-unit"] = Field(
        "shared",
        description="shared: one battery (one BMS) seen by every unit, SOC = median of the units' SOCs; "
        "per-unit: each unit on its own battery, SOC = mean weighted by capacity_share",
    )
    on_unit_fault: Literal["redistribute", "fallback"] = Field(
        "redistribute",
        description="a faulty inverter unit is taken out and the others carry what they can "
        "(redistribute), or the whole battery takes setpoints.fallback_power_w (fallback)",
    )
    pv_inverter: PvInverter | None = Field(
        None, description="a PV inverter the controller may curtail (config/curtailment.py); null = none"
    )
    split: Literal["available-power", "per-phase"] = Field(
        "available-power",
        description="how the battery command is split across the units: by each unit's available power, "
        "or per phase against the per-phase grid readings (needs a phase on every inverter and grid meter)",
    )

    @model_validator(mode="before")
    @classmethod
    def _one_form_per_role(cls, data: object) -> object:
        """A role as one device or as a list, not both; a list given replaces the one-device default."""
        if not isinstance(data, dict):
            return data
        out = dict(data)
        broken = []
        for single, (plural, _, _) in DEVICE_ROLES.items():
            if out.get(plural) is None:
                if single in out and out[single] is None:
                    broken.append((single, f"null needs the list form {plural}"))
                continue
            if out.get(single) is not None:
                broken.append((single, f"give either {single} or {plural}, not both"))
            else:
                out[single] = None
        if broken:
            raise RuleError(broken)
        return out

    def meters(self, role: str) -> tuple[MeterUnit, ...]:
        """The meters of a role, each named (the one device of the singular form is `pv-meter` or
        `grid-meter`, as in the faults of a single-device site)."""
        return self._units[role]  # type: ignore[return-value]

    def inverters(self) -> tuple[InverterUnit, ...]:
        """The battery inverters, each named (the one device of the singular form is `inverter`)."""
        return self._units["battery_inverter"]  # type: ignore[return-value]

    def unit_field(self, role: str, index: int) -> str:
        """The configuration path of a unit, relative to `devices` (`battery_inverters.1`)."""
        single, (plural, _, _) = role, DEVICE_ROLES[role]
        return plural + f".{index}" if getattr(self, plural) is not None else single

    @property
    def multi(self) -> bool:
        """Whether any role is given as a list."""
        return any(getattr(self, plural) is not None for plural, _, _ in DEVICE_ROLES.values())

    @property
    def _units(self) -> dict[str, tuple[MeterUnit | InverterUnit, ...]]:
        # computed on each use, never cached: model_copy(update=...) would carry a stale cache along
        out: dict[str, tuple[MeterUnit | InverterUnit, ...]] = {}
        for role, (plural, one_name, prefix) in DEVICE_ROLES.items():
            kind = InverterUnit if role == "battery_inverter" else MeterUnit
            listed = getattr(self, plural)
            if listed is None:
                single: DeviceEndpoint | None = getattr(self, role)
                assert single is not None  # the before-validator filled one form in
                out[role] = (kind.model_validate({**single.model_dump(), "name": one_name}),)
            else:
                out[role] = tuple(
                    u if u.name else u.model_copy(update={"name": f"{prefix}-{i + 1}"})
                    for i, u in enumerate(listed)
                )
        return out

    @model_validator(mode="after")
    def _units_rules(self) -> Devices:
        broken = self._unique_names() + self._one_id_per_device_on_a_link() + self._shares() + self._phases()
        if broken:
            raise RuleError(broken)
        return self

    def _all_units(self) -> list[tuple[str, str, MeterUnit | InverterUnit | PvInverter]]:
        """(role, field path, unit) of every unit, in the order of the file (the PV inverter last)."""
        units = self._units
        out: list[tuple[str, str, MeterUnit | InverterUnit | PvInverter]] = [
            (role, self.unit_field(role, i), u) for role in units for i, u in enumerate(units[role])
        ]
        return out + ([("pv_inverter", "pv_inverter", self.pv_inverter)] if self.pv_inverter else [])

    def _unique_names(self) -> list[tuple[str, str]]:
        seen: dict[str, str] = {}
        broken = []
        for _, field, unit in self._all_units():
            assert unit.name is not None
            if unit.name.endswith("-write"):
                broken.append((f"{field}.name", f"{unit.name!r}: a name may not end in -write (the name of "
                                                "a setpoint write's fault)"))  # fmt: skip
            other = seen.setdefault(unit.name, field)
            if other != field:
                broken.append((f"{field}.name", f"{other} is named {unit.name!r} too: each device needs its "
                                                "own name"))  # fmt: skip
        return broken

    def _one_id_per_device_on_a_link(self) -> list[tuple[str, str]]:
        """Devices behind one gateway (or on one serial line) are told apart by their id alone."""
        seen: dict[tuple[object, ...], str] = {}
        broken = []
        for _, field, ep in self._all_units():
            link: tuple[object, ...]
            if ep.transport == "rtu":
                link, where = ("rtu", ep.serial_port), f"serial line {ep.serial_port}"
            else:
                link, where = (ep.transport, ep.host.lower(), ep.port), f"{ep.transport} {ep.host}:{ep.port}"
            other = seen.setdefault((*link, ep.device_id), field)
            if other != field:
                broken.append((
                    f"{field}.device_id",
                    f"{other} and {field} both use device id {ep.device_id} on {where}: "
                    "each device on a link needs its own id",
                ))  # fmt: skip
        return broken

    def _shares(self) -> list[tuple[str, str]]:
        broken = []
        for plural, units, attr in (
            ("battery_inverters", self.battery_inverters, "capacity_share"),
            ("pv_meters", self.pv_meters, "nameplate_w"),
        ):
            given = [getattr(u, attr) is not None for u in units or ()]
            if any(given) and not all(given):
                i = given.index(False)
                broken.append((f"{plural}.{i}.{attr}", f"given on some units only: give {attr} on every "
                                                       "unit or on none"))  # fmt: skip
        shares = [u.capacity_share for u in self.battery_inverters or ()]
        if shares and all(s is not None for s in shares):
            total = sum(s for s in shares if s is not None)
            if abs(total - 1.0) > 1e-3:
                broken.append(("battery_inverters.0.capacity_share",
                               f"the capacity shares add up to {total:g}, not 1"))  # fmt: skip
        return broken

    def _phases(self) -> list[tuple[str, str]]:
        broken = []
        grid_phases: dict[str, str] = {}
        for i, m in enumerate(self.grid_meters or ()):
            if m.phase is not None:
                other = grid_phases.setdefault(m.phase, f"grid_meters.{i}")
                if other != f"grid_meters.{i}":
                    broken.append((f"grid_meters.{i}.phase", f"{other} measures {m.phase} too: one grid "
                                                             "meter per phase"))  # fmt: skip
        if self.split != "per-phase":
            return broken
        if self.grid_meters is None or any(m.phase is None for m in self.grid_meters):
            broken.append(("split", "per-phase needs grid_meters with a phase each (one per phase)"))
        for i, u in enumerate(self.inverters()):
            field = self.unit_field("battery_inverter", i)
            if u.phase is None:
                broken.append((f"{field}.phase", "split per-phase needs the phase of every inverter"))
            elif grid_phases and u.phase not in grid_phases:
                broken.append((f"{field}.phase", f"no grid meter measures {u.phase} (split per-phase)"))
        return broken


def _http_url(url: str) -> str:
    try:
        parts = urlsplit(url)
        _ = parts.port  # a port out of range raises here
        ok = parts.scheme in ("http", "https") and bool(parts.hostname)
        if ok and parts.hostname:
            parts.hostname.encode("idna")  # a label over 63 characters raises here
    except (ValueError, UnicodeError):  # an unclosed IPv6 bracket, a port out of range
        ok = False
    if not ok:
        shown = url if len(url) <= 60 else url[:55] + "[...]"
        raise ValueError(f"expected an http:// or https:// URL, got {shown!r}")
    return url


class OpenMeteo(_Strict):
    """Open-Meteo's hourly irradiance forecast, for the PV forecast (not the night charge)."""

    base_url: str = Field("https://api.open-meteo.com", description="Open-Meteo API base URL")
    timeout_s: float = Field(10.0, gt=0, le=120, description="deadline of one request, all of it [s]")
    retries: int = Field(2, ge=0, le=10, description="retries after a failed request (none after HTTP 429)")
    backoff_initial_s: float = Field(
        5.0, gt=0, le=600, description="first retry delay, doubled each retry [s]"
    )
    max_location_offset_deg: float = Field(
        0.1,
        gt=0,
        le=1,
        description="an answer for a point farther than this from the site (latitude or longitude) is "
        "refused; Open-Meteo answers for its grid cell's point [deg]",
    )

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, url: str) -> str:
        return _http_url(url)


class Forecast(_Strict):
    """The day-ahead forecast that arms night charging (IPMA daily city forecast), and Open-Meteo's for
    the PV forecast."""

    provider: Literal["ipma"] = "ipma"
    base_url: str = Field("https://api.ipma.pt/open-data", description="IPMA open-data base URL")
    location_id: int = Field(1070500, description="IPMA globalIdLocal (Évora = 1070500)")
    timeout_s: float = Field(10.0, gt=0, le=120, description="timeout of one HTTP request [s]")
    retries: int = Field(6, ge=0, le=100, description="retries after a failed query")
    backoff_initial_s: float = Field(10.0, gt=0, description="first retry delay, doubled each retry [s]")
    backoff_max_s: float = Field(300.0, gt=0, description="longest retry delay [s]")
    max_age_h: float = Field(24.0, gt=0, le=120, description="a forecast issued (dataUpdate) longer than "
                             "this before the night's decision is stale: treated as missing [h]")  # fmt: skip
    fallback: Literal["charge", "no-charge", "last-good"] = Field(
        "last-good",
        description="decision when no valid forecast is had by the charge start",
    )
    open_meteo: OpenMeteo = OpenMeteo()

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, url: str) -> str:
        return _http_url(url)


class Telemetry(_Strict):
    database: str = Field("telemetry.sqlite", description="SQLite file, relative to daemon.data_dir")
    retention_days: float = Field(400.0, gt=0, description="cycles older than this are deleted [days]")


TOKEN_MIN_CHARS = 16


def is_loopback(host: str) -> bool:
    """True for an address (or ``localhost``) that only this machine can reach."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:  # a host name, or "" (every interface)
        return False


class Observability(_Strict):
    """The daemon's HTTP endpoint (the live page at /, /metrics, /healthz, /api/*) and its logging."""

    metrics_host: str = Field(
        "127.0.0.1",
        description="bind address of the HTTP endpoint; an address beyond loopback also needs allow_remote "
        "and token",
    )
    metrics_port: int = Field(9108, ge=0, le=65535, description="0 disables the HTTP endpoint")
    allow_remote: bool = Field(
        False, description="allow metrics_host to be an address other hosts can reach (needs token)"
    )
    token: SecretStr | None = Field(
        None,
        description="when set, every request needs 'Authorization: Bearer <token>' (the page: ?token=); "
        "at least 16 characters",
    )
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    @field_validator("token")
    @classmethod
    def _long_enough(cls, token: SecretStr | None) -> SecretStr | None:
        if token is not None and len(token.get_secret_value().strip()) < TOKEN_MIN_CHARS:
            raise ValueError(f"a token needs at least {TOKEN_MIN_CHARS} characters (the value is not shown)")
        return token

    @model_validator(mode="after")
    def _remote_needs_a_token(self) -> Observability:
        if self.metrics_port == 0 or is_loopback(self.metrics_host):
            return self
        where = f"{self.metrics_host!r} is reachable beyond this machine"
        broken = []
        if not self.allow_remote:
            broken.append(("metrics_host", f"{where}: set observability.allow_remote: true to serve there"))
        if self.token is None:
            broken.append(("token", f"metrics_host {where}: a token is needed (16 characters or more)"))
        if broken:
            raise RuleError(broken)
        return self


class Limits(_Strict):
    """Plausibility bounds: a value outside them is treated as missing."""

    pv_w_min: float = Field(-500.0, description="lowest plausible PV power [W] (night consumption)")
    pv_w_max_factor: float = Field(1.3, gt=0, description="highest plausible PV power [x nameplate]")
    grid_w_abs_max: float = Field(60_000.0, gt=0, description="highest plausible |grid power| [W]")
    battery_w_abs_max_factor: float = Field(
        1.5,
        gt=0,
        description="highest plausible |battery power| [x limit]",
    )
    grid_response_w: float = Field(
        150.0,
        ge=0,
        description="a grid reading that stays exactly unchanged while the battery's own measured power "
        "moves by more than this is not trusted (the meter does not answer) [W]; 0 = off",
    )


class Daemon(_Strict):
    data_dir: str = Field("vrfb-ems-data", description="folder for telemetry and the forecast decision")
    stale_after_s: float = Field(6.0, gt=0, description="a measurement older than this is missing [s]")
    read_timeout_s: float = Field(1.0, gt=0, description="deadline for reading every device [s]")
    setpoint_keepalive_s: float = Field(
        4.0,
        gt=0,
        description="rewrite an unchanged setpoint this often, below the revert timeout [s]",
    )
    shutdown_power_w: float = Field(0.0, description="setpoint commanded on shutdown [W]")
    shutdown_timeout_s: float = Field(
        10.0,
        gt=0,
        le=20,
        description="how long a stop retries the shutdown setpoint until the inverter confirms it (within "
        "systemd's TimeoutStopSec=30 and the daemon's own 25 s stop deadline) [s]",
    )
    limits: Limits = Limits()


class Plant(_Strict):
    """The software plant that stands in for the real devices (tests and HIL)."""

    gateway_host: str = "127.0.0.1"
    meters_port: int = Field(5020, ge=1, le=65535, description="Modbus TCP port of the meters' gateway")
    inverter_port: int = Field(5021, ge=1, le=65535, description="Modbus TCP port of the battery inverter")
    inverter_map: Literal["ingeteam-sun-storage", "sunspec"] = "ingeteam-sun-storage"
    setpoint_timeout_s: float = Field(10.0, gt=0, description="revert to 0 W when not refreshed [s]")
    response_time_constant_s: float = Field(1.0, ge=0, description="first-order lag of the inverter [s]")
    control_port: int = Field(5029, ge=0, le=65535, description="fault-injection HTTP port; 0 = off")


class Config(_Strict):
    """The whole configuration file."""

    version: Literal[1] = 1
    site: Site = Site()
    battery: Battery = Battery()
    setpoints: Setpoints = Setpoints()
    devices: Devices = Devices()
    forecast: Forecast = Forecast()
    telemetry: Telemetry = Telemetry()
    observability: Observability = Observability()
    daemon: Daemon = Daemon()
    plant: Plant = Plant()
    tariff: Tariff | None = Field(None, description="grid supply periods and prices; null = no cost computed")

    @model_validator(mode="after")
    def _setpoints_within_the_battery(self) -> Config:
        """Every power setpoint within the battery's limits, the night target inside the SOC window."""
        bat = self.battery
        broken = []
        for field, watts in (
            ("setpoints.fallback_power_w", self.setpoints.fallback_power_w),
            ("daemon.shutdown_power_w", self.daemon.shutdown_power_w),
        ):
            if watts > bat.discharge_power_max_w:
                broken.append((field, f"{watts:g} W exceeds battery.discharge_power_max_w "
                                      f"({bat.discharge_power_max_w:g} W)"))  # fmt: skip
            elif -watts > bat.charge_power_max_w:
                broken.append((field, f"{watts:g} W charge exceeds battery.charge_power_max_w "
                                      f"({bat.charge_power_max_w:g} W)"))  # fmt: skip
        night = self.setpoints.night_charge
        if isinstance(night.power_w, int | float) and night.power_w > bat.charge_power_max_w:
            broken.append(("setpoints.night_charge.power_w", f"{night.power_w:g} W exceeds "
                           f"battery.charge_power_max_w ({bat.charge_power_max_w:g} W)"))  # fmt: skip
        if not bat.soc_min < night.target_soc <= bat.soc_max:
            window = f"({bat.soc_min:g}, {bat.soc_max:g}] of battery.soc_min/soc_max"
            broken.append(("setpoints.night_charge.target_soc",
                           f"{night.target_soc:g} is outside the SOC window {window}"))  # fmt: skip
        rc = self.setpoints.ramp_control
        if rc.method == "limiter" and bat.soc_min + rc.soc_reserve >= bat.soc_max - rc.soc_reserve:
            window = f"battery.soc_min..soc_max ({bat.soc_min:g}..{bat.soc_max:g})"
            broken.append(("setpoints.ramp_control.soc_reserve",
                           f"{rc.soc_reserve:g} at each end leaves no SOC window for self-consumption "
                           f"inside {window}"))  # fmt: skip
        if self.setpoints.strategy == Strategy.SCM_RR_PLAN and self.tariff is None:
            broken.append(("setpoints.strategy", "scm-rr-plan plans against prices: it needs a tariff"))
        if broken:
            raise RuleError(broken)
        return self
