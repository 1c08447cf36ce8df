"""`vrfb-ems probe` as a real process against the software plant on loopback: every register of each
device's map, raw and decoded, the unconfirmed ones pointed out, and one failing register shown with its
error while the others still print."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from config import Config
from drivers.codec import decode
from drivers.registermap import RegisterMap, devices_dir, load_register_map
from simulator.plant import Plant
from tests.plant_helpers import flat_profiles
from tests.plant_site import run_command, site_doc, write_site

MAX_LINE = 300
PLANT_NAMES = {"pv-meter": "pv-meter", "grid-meter": "grid-meter", "battery-inverter": "inverter"}


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    async with Plant(Config(), "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                     control=False) as p:  # fmt: skip
        p.tick()
        yield p


def register_lines(out: str, rmap: RegisterMap) -> dict[str, str]:
    """The table line of each register (the first word of a line is the register's name)."""
    by_name = {line.split()[0]: line for line in out.splitlines() if line.split()}
    return {reg.name: by_name[reg.name] for reg in rmap.registers if reg.name in by_name}


def raw_text(words: list[int]) -> str:
    return " ".join(f"0x{w:04x}" for w in words)


@pytest.mark.parametrize("device", list(PLANT_NAMES))
async def test_probe_prints_every_register_of_each_device_raw_and_decoded(
    tmp_path: Path, plant: Plant, device: str
) -> None:
    cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
    code, out, err = await run_command("probe", device, "--config", str(cfg))
    assert code == 0, err
    regs = plant.registers(PLANT_NAMES[device])
    rmap = regs.map
    lines = register_lines(out, rmap)
    assert set(lines) == set(rmap.names), out  # every register of the map, each once
    for reg in rmap.registers:
        line = lines[reg.name]
        words = regs.words(reg.name)
        assert f"  {reg.table}  " in line and f"{reg.address} (0x{reg.address:04x})" in line
        assert raw_text(words) in line, line
        shown = f"{decode(words, reg):.10g}"
        assert f"  {shown} {reg.unit}".rstrip() in line, line
        assert ("SITE-SPECIFIC" in line) == reg.site_specific, line
        assert ("unconfirmed: " + reg.unconfirmed in line) if reg.unconfirmed else "unconfirmed" not in line
    assert out.strip().splitlines()[-1] == f"probe: all {len(rmap.registers)} registers read and decoded"
    if device == "battery-inverter":  # what is to confirm on the real Ingeteam is pointed out
        assert "SITE-SPECIFIC" in lines["active_power_setpoint"] and "rw" in lines["active_power_setpoint"]
    assert plant.state.setpoint_age_s is None  # a probe never writes


async def test_probe_reads_a_sunspec_inverter_through_its_discovered_map(tmp_path: Path) -> None:
    config = Config.model_validate({"plant": {"inverter_map": "sunspec"},
                                    "devices": {"battery_inverter": {"map": "sunspec", "port": 5021}}})  # fmt: skip
    async with Plant(config, "stepped", profiles=flat_profiles(), meters_port=0, inverter_port=0,
                     control=False) as plant:  # fmt: skip
        cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
        code, out, err = await run_command("probe", "battery-inverter", "--config", str(cfg))
    assert code == 0, err
    rmap = load_register_map("sunspec")  # the plant serves the map's own layout
    lines = register_lines(out, rmap)
    assert set(lines) == set(rmap.names)
    assert "0x5375 0x6e53" in lines["sunspec_marker"]  # "SunS"


async def test_a_register_the_device_refuses_is_shown_with_its_error_and_the_rest_still_print(
    tmp_path: Path, plant: Plant
) -> None:
    """A guessed address (here input 92, beside the served 90 and 91, so in their read block): the block is
    refused, read again register by register, and only the guess fails."""
    text = (devices_dir() / "ingeteam-sun-storage.yaml").read_text(encoding="utf-8")
    text += (
        "  - {name: guessed_register, table: input, address: 92, type: uint16, unit: W,\n"
        "     site_specific: true, description: 'an address to confirm'}\n"
    )
    guess = tmp_path / "ingeteam-guess.yaml"
    guess.write_text(text, encoding="utf-8")
    doc = site_doc(plant, tmp_path / "data", devices={"battery_inverter": {"map": str(guess)}})
    cfg = write_site(tmp_path / "site.yaml", doc)
    code, out, err = await run_command("probe", "battery-inverter", "--config", str(cfg))
    assert code == 1, out + err
    rmap = load_register_map(guess)
    lines = register_lines(out, rmap)
    assert set(lines) == set(rmap.names)
    assert "ERROR" in lines["guessed_register"] and "illegal data address" in lines["guessed_register"]
    assert "SITE-SPECIFIC" in lines["guessed_register"]
    ok = [name for name, line in lines.items() if "ERROR" not in line]
    assert len(ok) == len(rmap.registers) - 1
    regs = plant.registers("inverter")
    assert raw_text(regs.words("available_discharge_power")) in lines["available_discharge_power"]
    assert out.strip().splitlines()[-1] == f"probe: 1 of {len(rmap.registers)} registers failed (ERROR above)"


async def test_garbage_is_shown_with_the_pattern_the_device_sent(tmp_path: Path, plant: Plant) -> None:
    plant.inject("inverter", "garbage", pattern="sentinel")
    plant.tick()
    cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
    code, out, err = await run_command("probe", "battery-inverter", "--config", str(cfg))
    assert code == 1, err
    lines = register_lines(out, plant.registers("inverter").map)
    assert "0x8000" in lines["battery_power"] and "ERROR" in lines["battery_power"]
    assert "error pattern 0x8000" in lines["battery_power"]
    assert "ERROR" not in lines["minimum_soc"]  # a setting, not a measurement: served as it is


@pytest.mark.parametrize(
    ("args", "code", "expected"),
    [
        (
            ["probe", "pv-poly"],
            2,
            "no device 'pv-poly' in this configuration (it has pv-meter, grid-meter, battery-inverter)",
        ),
        (["probe", "inverter 2"], 2, "expected a role (pv-meter, grid-meter, battery-inverter) or a unit's"),
        (["probe", "battery-inverter"], 1, "cannot read battery-inverter"),
    ],
)
async def test_probe_refuses_in_one_line(tmp_path: Path, args: list[str], code: int, expected: str) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text("devices:\n  battery_inverter: {map: ingeteam-sun-storage, port: 1, timeout_s: 0.5}\n")
    got, out, err = await run_command(*args, "--config", str(cfg))
    assert got == code
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and len(lines[0]) < MAX_LINE and "Traceback" not in err, err
    assert expected in lines[0]
    assert out == ""


THREE = Path(__file__).resolve().parents[1] / "config" / "examples" / "three-inverters.yaml"


async def test_a_unit_of_several_is_probed_by_its_name(tmp_path: Path) -> None:
    from config import load_config

    async with Plant(load_config(THREE), "stepped", profiles=flat_profiles(), meters_port=0,
                     inverter_port=0, control=False) as plant:  # fmt: skip
        plant.tick()
        doc = plant.config.model_dump(mode="json")
        for plural in ("pv_meters", "grid_meters", "battery_inverters"):
            for unit in doc["devices"][plural]:
                unit.update(host="127.0.0.1", port=plant.ports.devices[unit["name"]])
        cfg = write_site(tmp_path / "site.yaml", doc)
        code, out, err = await run_command("probe", "inverter-3", "--config", str(cfg))
        code_pv, out_pv, err_pv = await run_command("probe", "pv-mono", "--config", str(cfg))
    assert code == 0, out + err
    assert out.splitlines()[0].startswith("probe: inverter-3  ")
    assert code_pv == 0, out_pv + err_pv
    assert out_pv.splitlines()[0].startswith("probe: pv-mono  ")
