"""Fakes beside the interfaces: a clock that tests move by hand, and in-memory devices."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

from drivers.errors import DeviceUnavailable
from drivers.protocols import BatteryReading, MeterReading


class FakeClock:
    """Monotonic and UTC time move only when the loop sleeps (or a test calls `advance`)."""

    def __init__(self, t_utc: float = 1514808000.0) -> None:  # 2018-01-01 12:00 UTC
        self.t = 0.0
        self.origin = t_utc
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def time(self) -> float:
        return self.origin + self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds

    async def sleep_until(self, deadline: float) -> None:
        self.sleeps.append(deadline)
        self.t = max(self.t, deadline)


@dataclass
class FakeMeter:
    clock: FakeClock
    power_w: float | None = 0.0
    fail: bool = False
    delay_s: float = 0.0  # clock time a read takes

    async def read_power(self) -> MeterReading:
        self.clock.advance(self.delay_s)
        if self.fail:
            raise DeviceUnavailable("fake meter: connection refused")
        return MeterReading(self.power_w, None, None, self.clock.monotonic(), dt.datetime.now(dt.UTC))


@dataclass
class FakeInverter:
    clock: FakeClock
    soc: float | None = 0.5
    power_w: float | None = 0.0
    available_charge_w: float | None = None
    available_discharge_w: float | None = None
    fail: bool = False
    commands: list[float] = field(default_factory=list)
    follow: bool = True  # the battery power follows the last command at the next read

    async def read_state(self) -> BatteryReading:
        if self.fail:
            raise DeviceUnavailable("fake inverter: timeout")
        return BatteryReading(
            self.soc,
            self.power_w,
            0,
            self.available_charge_w,
            self.available_discharge_w,
            self.clock.monotonic(),
            dt.datetime.now(dt.UTC),
        )

    async def command_power(self, watts: float) -> None:
        if self.fail:
            raise DeviceUnavailable("fake inverter: timeout")
        self.commands.append(watts)
        if self.follow:
            self.power_w = watts
