"""A Modbus client that is not ours reads and commands the plant: Debian's `mbpoll`, over loopback TCP.

mbpoll numbers references from 1 unless given -0; the documented addresses are 0-based wire addresses, so
every call here passes -0, and one test shows the 1-based form reads the same register.
"""

from __future__ import annotations

import asyncio
import re
import shutil
from collections.abc import AsyncIterator

import pytest

from config.schema import Config
from simulator.plant import Plant
from tests.plant_helpers import flat_profiles

MBPOLL = shutil.which("mbpoll")
pytestmark = pytest.mark.skipif(
    MBPOLL is None, reason="mbpoll is not installed (Debian/Ubuntu: apt-get install mbpoll)"
)

VALUE = re.compile(r"^\[(\d+)\]:\s+(-?\d+)", re.MULTILINE)

CIRCUTOR_ACTIVE_POWER = 0x04  # input registers, int32, high word first
INGETEAM_BATTERY_POWER = 19  # input register, int16, + = discharge
INGETEAM_SOC = 20  # input register, %
INGETEAM_SETPOINT = 200  # holding register active_power_setpoint, int16 W, + = discharge


async def mbpoll(*args: str) -> str:
    assert MBPOLL is not None
    proc = await asyncio.create_subprocess_exec(
        MBPOLL, "-m", "tcp", "-o", "2", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 0, f"mbpoll {' '.join(args)}: {err.decode()}"
    return out.decode()


async def read(
    port: int, device_id: int, reference: int, kind: str, count: int = 1, *flags: str
) -> list[int]:
    """Read `count` values once; `kind` is mbpoll's -t (3 = input register, 3:int = 32-bit, 4 = holding)."""
    out = await mbpoll(
        "-p", str(port), "-a", str(device_id), "-r", str(reference), "-c", str(count), "-t", kind, "-1",
        *flags, "127.0.0.1",
    )  # fmt: skip
    values = {int(ref): int(v) for ref, v in VALUE.findall(out)}
    assert len(values) == count, out
    return [values[k] for k in sorted(values)]


def signed16(word: int) -> int:
    return word - 0x10000 if word >= 0x8000 else word


async def write_setpoint(port: int, power_w: int) -> None:
    # mbpoll writes a 16-bit register as an unsigned word: a charge (negative) setpoint in two's complement
    await mbpoll("-p", str(port), "-a", "1", "-r", str(INGETEAM_SETPOINT), "-0", "-t", "4", "127.0.0.1",
                 str(power_w & 0xFFFF))  # fmt: skip


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    config = Config.model_validate({"plant": {"setpoint_timeout_s": 6.0}})
    async with Plant(
        config, "stepped", profiles=flat_profiles(pv_w=3200.0, load_w=1100.0), meters_port=0,
        inverter_port=0, control=False,
    ) as p:  # fmt: skip
        p.tick()
        yield p


async def test_mbpoll_reads_the_circutor_active_power(plant: Plant) -> None:
    s = plant.state
    port = plant.ports.meters
    pv = await read(port, 1, CIRCUTOR_ACTIVE_POWER, "3:int", 1, "-0", "-B")
    grid = await read(port, 2, CIRCUTOR_ACTIVE_POWER, "3:int", 1, "-0", "-B")
    assert pv == [round(s.pv_w)] == [3200]
    assert grid == [round(s.grid_w)]
    assert grid[0] < 0  # 3.2 kW of PV, 1.1 kW of load, the battery idle: exporting
    # the same register with mbpoll's default 1-based references
    assert await read(port, 1, CIRCUTOR_ACTIVE_POWER + 1, "3:int", 1, "-B") == pv
    # without -B mbpoll takes the low word first: not what the analyser sends
    assert await read(port, 1, CIRCUTOR_ACTIVE_POWER, "3:int", 1, "-0") != pv


async def test_mbpoll_reads_the_ingeteam_soc_and_battery_power(plant: Plant) -> None:
    plant.physics.set_soc(0.64)
    plant.physics.write_setpoint(-1800.0)
    plant.tick(2)  # within the timeout
    s = plant.state
    words = await read(plant.ports.inverter, 1, INGETEAM_BATTERY_POWER, "3", 2, "-0")
    assert signed16(words[0]) == round(s.battery_w)
    assert -1850 < signed16(words[0]) < -1700  # charging, the lag nearly settled, the standby on top
    assert words[1] == round(100 * s.soc) == 64


async def test_setpoint_written_by_mbpoll_is_followed_then_reverts(plant: Plant) -> None:
    port = plant.ports.inverter
    await write_setpoint(port, 2000)
    assert plant.state.setpoint_w == 2000.0
    assert await read(port, 1, INGETEAM_SETPOINT, "4", 1, "-0") == [2000]
    plant.tick(2)  # 4 s of the 6 s timeout
    power = signed16((await read(port, 1, INGETEAM_BATTERY_POWER, "3", 1, "-0"))[0])
    assert power == round(plant.state.battery_w) and 1900 < power <= 2000
    await write_setpoint(port, -1500)  # a new command (and a refresh)
    plant.tick(2)
    assert plant.state.setpoint_effective_w == -1500.0
    assert signed16((await read(port, 1, INGETEAM_BATTERY_POWER, "3", 1, "-0"))[0]) < -1300
    plant.tick(1)  # 6 s after the last write: the inverter reverts to 0 W
    assert plant.state.reverted
    assert await read(port, 1, INGETEAM_SETPOINT, "4", 1, "-0") == [0]
    plant.tick(5)
    power = signed16((await read(port, 1, INGETEAM_BATTERY_POWER, "3", 1, "-0"))[0])
    assert abs(power + plant.config.battery.standby_w) < 5  # only the standby draw is left


async def test_setpoint_reverts_on_the_wall_clock_too() -> None:
    config = Config.model_validate({"plant": {"setpoint_timeout_s": 0.5}})
    async with Plant(
        config, "realtime", profiles=flat_profiles(), meters_port=0, inverter_port=0, control=False
    ) as p:
        await write_setpoint(p.ports.inverter, 1200)
        assert p.state.setpoint_w == 1200.0
        for _ in range(600):  # the revert is due 0.5 s after the write; allow a slow machine
            if p.state.reverted:
                break
            await asyncio.sleep(0.05)
        assert p.state.reverted and p.state.setpoint_effective_w == 0.0
        assert await read(p.ports.inverter, 1, INGETEAM_SETPOINT, "4", 1, "-0") == [0]
