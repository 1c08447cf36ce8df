"""Configuration of several devices per role: the list forms, the unit settings and their refusals."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from config import Config, ConfigError, load_config, parse_model

ROOT = Path(__file__).resolve().parents[1]
THREE = ROOT / "config" / "examples" / "three-inverters.yaml"
INV = "{map: ingeteam-sun-storage, port: 5021"


def devices(body: str) -> str:
    return "devices:\n" + body


def test_the_one_device_form_is_unchanged_and_gives_one_unit_per_role() -> None:
    devs = Config().devices
    assert not devs.multi
    assert devs.pv_meter is not None and devs.pv_meter.device_id == 1
    [pv], [grid], [inverter] = devs.meters("pv_meter"), devs.meters("grid_meter"), devs.inverters()
    assert (pv.name, grid.name, inverter.name) == ("pv-meter", "grid-meter", "inverter")  # the faults' names
    assert inverter.limits_w(Config().battery, 1) == (5000.0, 5000.0)  # the battery's limits
    assert devs.unit_field("battery_inverter", 0) == "battery_inverter"


def test_the_list_forms_name_each_unit_and_take_its_limits() -> None:
    cfg = parse_model(Config, devices(
        "  battery_inverters:\n"
        f"    - {INV}, device_id: 1, rated_power_w: 3000}}\n"
        f"    - {INV}, device_id: 2, name: west, charge_power_max_w: 2000, phase: L2}}\n"
        f"    - {INV}, device_id: 3}}\n"
        "  pv_meters:\n"
        "    - {map: circutor-cvm-1d, port: 5020, device_id: 1}\n"
        "    - {map: circutor-cvm-1d, port: 5020, device_id: 5}\n"
    ))  # fmt: skip
    devs = cfg.devices
    assert devs.multi and devs.battery_inverter is None and devs.pv_meter is None
    assert devs.grid_meter is not None  # a role not given as a list keeps its one device
    units = devs.inverters()
    assert [u.name for u in units] == ["inverter-1", "west", "inverter-3"]
    assert [u.name for u in devs.meters("pv_meter")] == ["pv-meter-1", "pv-meter-2"]
    assert [u.limits_w(cfg.battery, 3) for u in units] == [
        (3000.0, 3000.0),  # its rating, both ways
        (2000.0, 5000.0 / 3),  # its own charge limit; no rating: a third of the battery's
        (5000.0 / 3, 5000.0 / 3),
    ]
    assert units[1].phase == "L2"
    assert devs.unit_field("battery_inverter", 2) == "battery_inverters.2"
    assert (devs.soc_source, devs.on_unit_fault, devs.split) == ("shared", "redistribute", "available-power")


def test_the_three_inverter_example_is_valid_and_n_plus_one() -> None:
    cfg = load_config(THREE)
    units = cfg.devices.inverters()
    assert [u.name for u in units] == ["inverter-1", "inverter-2", "inverter-3"]
    assert [u.phase for u in units] == ["L1", "L2", "L3"]
    assert [m.phase for m in cfg.devices.meters("grid_meter")] == ["L1", "L2", "L3"]
    limits = [u.limits_w(cfg.battery, 3) for u in units]
    for out in range(3):  # any two carry the battery's limits
        rest = [lim for i, lim in enumerate(limits) if i != out]
        assert sum(c for c, _ in rest) >= cfg.battery.charge_power_max_w
        assert sum(d for _, d in rest) >= cfg.battery.discharge_power_max_w
    assert cfg.devices.split == "per-phase"


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        (
            "  battery_inverter: {map: ingeteam-sun-storage}\n"
            f"  battery_inverters:\n    - {INV}, device_id: 1}}\n",
            "devices.battery_inverter",
            "give either battery_inverter or battery_inverters, not both",
        ),
        ("  pv_meters: []\n", "devices.pv_meters", "at least 1 item"),
        ("  grid_meter: null\n", "devices.grid_meter", "null needs the list form grid_meters"),
        (
            f"  battery_inverters:\n    - {INV}, device_id: 1, name: inverter-2}}\n    - {INV}, device_id: 2}}\n",
            "devices.battery_inverters.1.name",
            "battery_inverters.0 is named 'inverter-2' too",
        ),
        (
            f"  battery_inverters:\n    - {INV}, device_id: 1, name: grid-meter}}\n",
            "devices.battery_inverters.0.name",
            "grid_meter is named 'grid-meter' too",
        ),
        (
            f"  battery_inverters:\n    - {INV}, device_id: 1}}\n    - {INV}, device_id: 1}}\n",
            "devices.battery_inverters.1.device_id",
            "both use device id 1 on tcp 127.0.0.1:5021",
        ),
        (
            "  grid_meters:\n    - {map: circutor-cvm-1d, port: 5020, device_id: 1}\n",
            "devices.grid_meters.0.device_id",
            "pv_meter and grid_meters.0 both use device id 1",
        ),
        (
            f"  battery_inverters:\n    - {INV}, name: Inverter A}}\n",
            "devices.battery_inverters.0.name",
            "pattern",
        ),
        (
            f"  battery_inverters:\n    - {INV}, name: inv-write}}\n",
            "devices.battery_inverters.0.name",
            "may not end in -write",
        ),
        (
            f"  battery_inverters:\n    - {INV}, device_id: 1, capacity_share: 0.5}}\n    - {INV}, device_id: 2}}\n",
            "devices.battery_inverters.1.capacity_share",
            "on every unit or on none",
        ),
        (
            f"  battery_inverters:\n    - {INV}, device_id: 1, capacity_share: 0.5}}\n"
            f"    - {INV}, device_id: 2, capacity_share: 0.4}}\n",
            "devices.battery_inverters.0.capacity_share",
            "add up to 0.9, not 1",
        ),
        (
            "  pv_meters:\n    - {map: circutor-cvm-1d, port: 5020, device_id: 1, nameplate_w: 3500}\n"
            "    - {map: circutor-cvm-1d, port: 5020, device_id: 5}\n",
            "devices.pv_meters.1.nameplate_w",
            "on every unit or on none",
        ),
        ("  split: per-phase\n", "devices.split", "needs grid_meters with a phase each"),
        (
            "  split: per-phase\n  grid_meters:\n    - {map: circutor-cvm-1d, device_id: 2, phase: L1}\n"
            f"  battery_inverters:\n    - {INV}, device_id: 1, phase: L2}}\n",
            "devices.battery_inverters.0.phase",
            "no grid meter measures L2",
        ),
        (
            "  grid_meters:\n    - {map: circutor-cvm-1d, device_id: 2, phase: L1}\n"
            "    - {map: circutor-cvm-1d, device_id: 3, phase: L1}\n",
            "devices.grid_meters.1.phase",
            "grid_meters.0 measures L1 too",
        ),
        (f"  battery_inverters:\n    - {INV}, phase: L4}}\n", "devices.battery_inverters.0.phase", "L1"),
        (
            f"  battery_inverters:\n    - {INV}, rated_power_w: 0}}\n",
            "devices.battery_inverters.0.rated_power_w",
            "greater than 0",
        ),
        ("  soc_source: median\n", "devices.soc_source", "shared"),
        ("  on_unit_fault: ignore\n", "devices.on_unit_fault", "redistribute"),
    ],
)
def test_invalid_unit_settings_are_refused_at_their_field(body: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_model(Config, devices(body), "site.yaml")
    fields = [issue.field for issue in err.value.issues]
    assert field in fields, err.value.lines()
    issue = err.value.issues[fields.index(field)]
    assert words in issue.reason, issue.reason
    assert issue.line is not None and issue.line >= 2


def test_a_refusal_names_the_units_line() -> None:
    text = devices(f"  battery_inverters:\n    - {INV}, device_id: 1}}\n    - {INV}, device_id: 1}}\n")
    with pytest.raises(ConfigError) as err:
        parse_model(Config, text, "site.yaml")
    assert str(err.value).startswith("site.yaml:4: devices.battery_inverters.1.device_id: ")


def test_check_config_refuses_both_forms_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(devices(f"  battery_inverter: {INV}}}\n  battery_inverters:\n    - {INV}}}\n"), "utf-8")
    proc = subprocess.run([sys.executable, "-m", "controller.cli", "check-config", str(path)],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert proc.returncode == 1
    [line] = proc.stderr.strip().splitlines()
    assert line == (f"invalid: {path}:2: devices.battery_inverter: give either battery_inverter or "
                    "battery_inverters, not both")  # fmt: skip
    assert "Traceback" not in proc.stderr


def test_check_config_names_each_units_map(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(devices(
        f"  battery_inverters:\n    - {INV}, device_id: 1}}\n"
        "    - {map: no-such-map, port: 5021, device_id: 2}\n"
    ), "utf-8")  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "controller.cli", "check-config", str(path)],
                          capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert proc.returncode == 1
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith(f"invalid: {path}: devices.battery_inverters.1.map: ")
    assert "no-such-map" in line
