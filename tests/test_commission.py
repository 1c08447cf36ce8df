"""`vrfb-ems commission` as a real process against the software plant on loopback, on its real-time clock:
it measures the plant's configured lag, tells a wrong sign, and leaves the inverter at 0 W whatever ends
the run (the last hold, SIGINT, SIGTERM, a device fault); it refuses to run beside a daemon."""

from __future__ import annotations

import asyncio
import os
import re
import signal
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from config import Config
from controller.daemon.lock import DataDirLock
from simulator.plant import Plant
from tests.plant_helpers import flat_profiles
from tests.plant_site import WAIT_S, finish, killed_on_exit, run_command, site_doc, start_command, write_site

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

MAX_LINE = 300
STEP_W = 1000.0


def plant_config(**sections: dict[str, Any]) -> Config:
    return Config.model_validate(sections)


def realtime_plant(config: Config) -> Plant:
    """No PV, a steady 1 kW load: the grid meter moves with the battery only."""
    return Plant(config, "realtime", profiles=flat_profiles(pv_w=0.0, load_w=1000.0), meters_port=0,
                 inverter_port=0, control=False)  # fmt: skip


@pytest.fixture
async def plant() -> AsyncIterator[Plant]:
    async with realtime_plant(Config()) as p:
        yield p


class Setpoints:
    """The plant's setpoint sampled all along the test: which commands it saw."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.seen: set[float] = set()

    async def watch(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            self.seen.add(self.plant.state.setpoint_w)
            await asyncio.sleep(0.02)


async def commission(plant: Plant, tmp_path: Path, *args: str, doc: dict[str, Any] | None = None
                     ) -> tuple[int, str, str, set[float]]:  # fmt: skip
    cfg = write_site(tmp_path / "site.yaml", doc or site_doc(plant, tmp_path / "data"))
    watcher, stop = Setpoints(plant), asyncio.Event()
    task = asyncio.create_task(watcher.watch(stop))
    try:
        code, out, err = await run_command("commission", "battery-inverter", "--config", str(cfg), *args)
    finally:
        stop.set()
        await task
    return code, out, err, watcher.seen


def table_row(out: str, name: str) -> list[str]:
    line = next(line for line in out.splitlines() if line.startswith(f"{name} "))
    return re.split(r"\s{2,}", line.strip())


def seconds(cell: str) -> float:
    assert cell.endswith(" s"), cell
    return float(cell.removesuffix(" s"))


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert len(lines[0]) < MAX_LINE and "Traceback" not in text
    return lines[0]


@pytest.mark.parametrize(("tau_s", "hold_s"), [(1.0, 5.0), (0.4, 2.5)])
async def test_commission_reports_the_plants_lag_within_20_percent(
    tmp_path: Path, tau_s: float, hold_s: float
) -> None:
    config = plant_config(plant={"response_time_constant_s": tau_s})
    async with realtime_plant(config) as plant:
        code, out, err, seen = await commission(
            plant, tmp_path, "--step", f"{STEP_W:g}", "--hold", f"{hold_s:g}"
        )
        final = plant.state
    assert code == 0, out + err
    assert err == ""
    assert {-STEP_W, STEP_W} <= seen  # both steps reached the plant
    assert final.setpoint_w == 0.0 and final.setpoint_age_s is not None  # and 0 W was written at the end
    for name in ("charge", "discharge"):
        _, commanded, moved, grid, t63, t90, _ = table_row(out, name)
        assert commanded == f"{'-' if name == 'charge' else '+'}{STEP_W:.0f} W"
        assert abs(seconds(t63) - tau_s) <= 0.2 * tau_s, out
        assert abs(seconds(t90) - tau_s * 2.3026) <= 0.2 * tau_s * 2.3026, out
    lag = re.search(r"^lag \(t63, the first-order time constant\): ([0-9.]+) s", out, re.MULTILINE)
    assert lag is not None and abs(float(lag.group(1)) - tau_s) <= 0.2 * tau_s, out
    assert "verdict: PASS (all 8 checks)" in out
    assert "0 W commanded: the inverter is back at 0 W" in out


@pytest.mark.parametrize(
    ("reversed_device", "failing", "hint"),
    [
        ("battery_inverter", {"+ command discharges", "- command charges"}, "reads with the other sign"),
        ("grid_meter", {"grid meter sees it"}, "moved with the command"),
    ],
)
async def test_a_device_of_the_other_sign_fails_its_check(
    tmp_path: Path, reversed_device: str, failing: set[str], hint: str
) -> None:
    """The plant serves the device as if wired the other way round; the configuration does not say so."""
    config = plant_config(plant={"response_time_constant_s": 0.2},
                          devices={reversed_device: {**Config().devices.model_dump()[reversed_device],
                                                     "invert_power": True}})  # fmt: skip
    async with realtime_plant(config) as plant:
        doc = site_doc(plant, tmp_path / "data")
        doc["devices"][reversed_device]["invert_power"] = False  # the site's file has the sign wrong
        code, out, err, _ = await commission(plant, tmp_path, "--step", "800", "--hold", "1.5", doc=doc)
        assert plant.state.setpoint_w == 0.0
    assert code == 1, out + err
    failed = {line.split(": ", 1)[1].split("  ")[0] for line in out.splitlines() if "  FAIL  " in line}
    assert failing <= failed, out
    assert hint in out
    verdict = re.search(r"^verdict: FAIL \((\d) of 8 checks failed\)$", out, re.MULTILINE)
    assert verdict is not None
    assert one_line(err).startswith(f"vrfb-ems commission: {verdict.group(1)} of 8 checks failed: ")


async def wait_until(what: str, predicate: Callable[[], bool], proc: asyncio.subprocess.Process) -> None:
    async with asyncio.timeout(WAIT_S):
        while not predicate():
            if proc.returncode is not None:
                raise AssertionError(f"the command ended ({proc.returncode}) before {what}")
            await asyncio.sleep(0.02)


@pytest.mark.parametrize(
    ("sig", "step_w", "hold", "expected_code", "expected_line"),
    [
        # Ctrl-C: as every command, "interrupted" and 130 (before: 1 and "stopped by SIGINT ...")
        (signal.SIGINT, -1000.0, "charge", 130, "vrfb-ems commission: interrupted"),
        (signal.SIGINT, 1000.0, "discharge", 130, "vrfb-ems commission: interrupted"),
        (signal.SIGTERM, -1000.0, "charge", 1, "vrfb-ems commission: stopped by SIGTERM during the charge "
                                               "hold: no verdict"),
    ],
)  # fmt: skip
async def test_a_stop_signal_mid_step_reverts_to_zero(
    tmp_path: Path, plant: Plant, sig: signal.Signals, step_w: float, hold: str, expected_code: int,
    expected_line: str,
) -> None:  # fmt: skip
    cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
    proc = await start_command("commission", "battery-inverter", "--config", str(cfg), "--step", "1000",
                               "--hold", "2")  # fmt: skip
    async with killed_on_exit(proc):
        await wait_until(f"the {hold} step", lambda: plant.state.setpoint_w == step_w, proc)
        proc.send_signal(sig)
        code, out, err = await finish(proc)
    assert code == expected_code, out + err
    assert plant.state.setpoint_w == 0.0 and not plant.state.reverted  # commanded, not the plant's timeout
    assert f"{hold:<9} {step_w:+6.0f} W" in out and "verdict" not in out
    assert "0 W commanded: the inverter is back at 0 W" in out
    assert one_line(err) == expected_line


async def test_a_meter_that_goes_silent_mid_run_ends_it_at_zero_with_one_line(
    tmp_path: Path, plant: Plant
) -> None:
    cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
    proc = await start_command("commission", "battery-inverter", "--config", str(cfg), "--step", "1000",
                               "--hold", "2")  # fmt: skip
    async with killed_on_exit(proc):
        await wait_until("the charge step", lambda: plant.state.setpoint_w == -1000.0, proc)
        plant.inject("grid-meter", "silent")
        code, out, err = await finish(proc)
    assert code == 1
    assert plant.state.setpoint_w == 0.0
    assert "0 W commanded" in out
    line = one_line(err)
    assert line.startswith("vrfb-ems commission: circutor-cvm-1d@127.0.0.1:") and "no response within" in line


async def test_an_inverter_that_goes_silent_is_left_to_its_own_revert_timeout(tmp_path: Path) -> None:
    config = plant_config(plant={"setpoint_timeout_s": 3.0}, daemon={"setpoint_keepalive_s": 1.0})
    async with realtime_plant(config) as plant:
        cfg = write_site(tmp_path / "site.yaml", site_doc(plant, tmp_path / "data"))
        proc = await start_command("commission", "battery-inverter", "--config", str(cfg), "--step", "1000",
                                   "--hold", "2")  # fmt: skip
        async with killed_on_exit(proc):
            await wait_until("the charge step", lambda: plant.state.setpoint_w == -1000.0, proc)
            plant.inject("inverter", "silent")
            code, out, err = await finish(proc)
        assert plant.state.reverted  # the inverter fell back by itself
    assert code == 1
    assert (
        "could not command 0 W" in out and "falls back to 0 W by itself after its revert timeout (3 s)" in out
    )
    assert one_line(err).startswith("vrfb-ems commission: ")


async def test_commission_refuses_to_run_while_the_daemon_holds_the_data_folder(
    tmp_path: Path, plant: Plant
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    lock = DataDirLock(data)  # what a running `vrfb-ems run` holds
    try:
        code, out, err, _ = await commission(plant, tmp_path, "--step", "1000", "--hold", "2")
    finally:
        lock.release()
    assert code == 1 and out == ""
    line = one_line(err)
    assert f"PID {os.getpid()}" in line and "stop it first" in line
    assert plant.state.setpoint_age_s is None  # nothing was written


async def test_a_soc_at_the_end_of_the_window_is_refused_before_any_write(
    tmp_path: Path, plant: Plant
) -> None:
    plant.physics.set_soc(0.19)  # below battery.soc_min (0.2)
    await asyncio.sleep(0.2)  # published
    code, out, err, _ = await commission(plant, tmp_path, "--step", "1000", "--hold", "2")
    assert code == 1
    assert "SOC 19 % is at or below battery.soc_min (20 %)" in one_line(err)
    assert plant.state.setpoint_age_s is None


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--step", "6000"], "--step 6000 W exceeds battery.charge_power_max_w (5000 W)"),
        (["--step", "0"], "argument --step: expected a positive number"),
        (["--step", "100", "--hold", "0.5"], "argument --hold: expected 1 to 600 s"),
    ],
)
async def test_bad_input_is_refused_in_one_line_with_exit_2(
    tmp_path: Path, plant: Plant, args: list[str], expected: str
) -> None:
    code, out, err, _ = await commission(plant, tmp_path, *args)
    assert code == 2
    assert expected in one_line(err)
    assert plant.state.setpoint_age_s is None


async def test_only_an_inverter_can_be_commissioned(tmp_path: Path) -> None:
    code, out, err = await run_command("commission", "grid-meter", "--step", "100")
    assert code == 2
    assert "grid-meter is not an inverter" in one_line(err)


async def test_an_unreachable_inverter_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "site.yaml"
    cfg.write_text(f"devices:\n  battery_inverter: {{map: ingeteam-sun-storage, port: 1}}\n"
                   f"daemon:\n  data_dir: {tmp_path / 'data'}\n")  # fmt: skip
    code, out, err = await run_command(
        "commission", "battery-inverter", "--config", str(cfg), "--step", "100"
    )
    assert code == 1
    assert "cannot connect" in one_line(err)


# -- one unit of a several-inverter site ----------------------------------------------------------------

THREE = Path(__file__).resolve().parents[1] / "config" / "examples" / "three-inverters.yaml"


def three_inverter_site(plant: Plant, data_dir: Path) -> dict[str, Any]:
    """The three-inverter example pointed at `plant`, with its own data folder."""
    doc = plant.config.model_dump(mode="json")
    for plural in ("pv_meters", "grid_meters", "battery_inverters"):
        for unit in doc["devices"][plural]:
            unit.update(host="127.0.0.1", port=plant.ports.devices[unit["name"]])
    doc["observability"]["metrics_port"] = 0
    doc["daemon"]["data_dir"] = str(data_dir)
    Config.model_validate(doc)
    return doc


async def test_one_unit_of_three_is_commissioned_alone(tmp_path: Path) -> None:
    from config import load_config

    doc = load_config(THREE).model_dump(mode="json")
    doc["plant"]["response_time_constant_s"] = 0.3
    async with realtime_plant(Config.model_validate(doc)) as plant:
        cfg = write_site(tmp_path / "site.yaml", three_inverter_site(plant, tmp_path / "data"))
        seen: dict[str, set[float]] = {u: set() for u in ("inverter-1", "inverter-2", "inverter-3")}
        stop = asyncio.Event()

        async def watch() -> None:
            while not stop.is_set():
                for name, unit in plant.state_json()["inverters"].items():
                    seen[name].add(unit["setpoint_w"])
                await asyncio.sleep(0.02)

        task = asyncio.create_task(watch())
        try:
            code, out, err = await run_command(
                "commission", "inverter-2", "--config", str(cfg), "--step", "1000", "--hold", "2"
            )
        finally:
            stop.set()
            await task
        final = plant.state_json()["inverters"]
    assert code == 0, out + err
    assert "commission: inverter-2 " in out and "verdict: PASS" in out, out
    assert {-1000.0, 1000.0} <= seen["inverter-2"]  # both steps reached that unit ...
    assert seen["inverter-1"] == {0.0} and seen["inverter-3"] == {0.0}  # ... and no other
    assert final["inverter-2"]["setpoint_w"] == 0.0


@pytest.mark.parametrize(
    ("device", "step", "expected"),
    [
        ("battery-inverter", "1000", "devices.battery_inverters has 3 units: name one of inverter-1, "
                                     "inverter-2, inverter-3"),
        ("grid-l2", "1000", "grid-l2 is not an inverter"),
        ("inverter-9", "1000", "no device 'inverter-9' in this configuration (it has pv-poly, pv-mono"),
        ("inverter-2", "3500", "--step 3500 W exceeds the charge limit of inverter-2 (3000 W)"),
    ],
)  # fmt: skip
async def test_a_several_unit_site_names_the_unit(
    tmp_path: Path, device: str, step: str, expected: str
) -> None:
    cfg = tmp_path / "site.yaml"
    doc = yaml.safe_load(THREE.read_text(encoding="utf-8"))
    doc["daemon"] = {"data_dir": str(tmp_path / "data")}
    write_site(cfg, doc)
    code, out, err = await run_command("commission", device, "--config", str(cfg), "--step", step)
    assert code == 2, out + err
    assert expected in one_line(err)
