"""The controllable PV inverter (`devices.pv_inverter`): the device the controller curtails.

Optional and off by default: with no PV inverter configured nothing of curtailment runs, in the daemon,
the plant or the offline simulation. With one, the decision core may limit the PV's active power where
the battery cannot absorb an up-ramp (its SOC at the top of the window, its charge power at the limit) or
an export cap (docs/ramp-control.md, "Curtailment"). The PV meters still measure the PV: the inverter is
only written to (SunSpec model 123 `WMaxLimPct`, in % of its `WMax`).
"""

from __future__ import annotations

from pydantic import Field

from config.schema import MAX_POWER_W, UNIT_NAME_PATTERN, DeviceEndpoint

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
        description="WMax, the power WMaxLimPct is a percentage of [W]; null = the device's own (SunSpec "
        "model 121 WMax) for the limit written, and site.pv.nameplate_w for the offline model",
    )
    revert_s: float = Field(
        10.0,
        ge=0,
        le=3600,
        description="WMaxLimPct_RvrtTms written with each limit: the inverter drops the limit by itself "
        "when the controller stops refreshing it for this long [s]; 0 = never (not recommended); must "
        "exceed daemon.setpoint_keepalive_s",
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
