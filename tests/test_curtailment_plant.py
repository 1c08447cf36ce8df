"""Curtailment by the daemon, against the software plant over loopback Modbus TCP: the plant serves a
curtailable PV inverter (SunSpec models 1, 103, 121, 123) that delivers min(the sky's PV, its limit) with
its lag; the daemon's devices and control loop run in this process on the plant's stepped clock, and write
the limit the shared core decides. With the battery full a clear-sky up-ramp stays within the ramp limit
at the grid only with the device; a device that ignores the limit, answers exceptions or falls silent
stops curtailment with one event and the battery goes on alone; the shutdown releases the limit."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError
from structlog.testing import capture_logs

from config import Config
from controller.daemon.app import make_curtailment, make_devices
from controller.daemon.curtailment import FAULT, FAULT_IGNORED
from controller.daemon.loop import ControlLoop
from controller.daemon.record import CycleRecord
from drivers.modbus import ConnectionPool
from drivers.pv_inverter import make_pv_inverter
from simulator.plant import Plant
from simulator.plant.truth import read_truth
from simulator.profiles import Profiles
from tests.plant_helpers import T0_UTC
from tests.test_loop import Recorder, run_cycles
from tests.test_plant_units import PlantClock

DT = 2.0
NAMEPLATE_W = Config().site.pv.nameplate_w
LIMIT_60S_W = Config().setpoints.ramp_limit_pct_per_min / 100.0 * NAMEPLATE_W  # over any 60 s
RAMP_AT = 40  # cycle at which the clouds clear
CYCLES = 200


def clear_sky_up_ramp(n: int = 3600) -> Profiles:
    """PV 1 kW under clouds, then the sky clears: 1 kW -> 6 kW in two minutes (2,500 W/min, 37 % of the
    nameplate a minute), then clear; an 800 W load."""
    pv = np.full(n, 1000.0)
    pv[RAMP_AT : RAMP_AT + 60] = np.linspace(1000.0, 6000.0, 60)
    pv[RAMP_AT + 60 :] = 6000.0
    t = T0_UTC + DT * np.arange(n, dtype=np.float64)
    return Profiles(t, DT, pv, np.full(n, 800.0), "up-ramp", "flat")


def plant_config(*, pv_inverter: bool, gateway: bool = False, **pv_inverter_keys: Any) -> Config:
    """The plant's site, the battery full; `gateway`: the PV inverter behind the meters' gateway (their
    port, a device id of its own), else on a port of its own."""
    soc_max = Config().battery.soc_max
    doc: dict[str, Any] = {
        "battery": {"initial_soc": soc_max},  # full: the battery can take none of the ramp
        "setpoints": {"strategy": "scm-rr"},
    }
    if pv_inverter:
        meters = Config().devices.pv_meter
        assert meters is not None
        keys = {"port": meters.port, "device_id": 7} if gateway else {}
        doc["devices"] = {"pv_inverter": keys | pv_inverter_keys}
    return Config.model_validate(doc)


def site(plant: Plant) -> Config:
    """The daemon's view of `plant`: every device at its loopback port."""
    doc = plant.config.model_dump(mode="json")
    for name, port in (("pv_meter", plant.ports.meters), ("grid_meter", plant.ports.meters),
                       ("battery_inverter", plant.ports.inverter)):  # fmt: skip
        doc["devices"][name].update(host="127.0.0.1", port=port)
    pvi = doc["devices"].get("pv_inverter")
    if pvi is not None:
        pvi.update(host="127.0.0.1", port=plant.ports.devices[pvi["name"]])
    return Config.model_validate(doc)


async def started(config: Config, truth: Path | None = None, profiles: Profiles | None = None) -> Plant:
    profiles = clear_sky_up_ramp() if profiles is None else profiles
    plant = Plant(config, "stepped", profiles=profiles, meters_port=0, inverter_port=0, control_port=0,
                  truth=truth)  # fmt: skip
    await plant.start()
    return plant


class Daemon:
    """The daemon's devices, curtailment and control loop against `plant`, one plant period per cycle."""

    def __init__(self, plant: Plant) -> None:
        cfg = site(plant)
        clock = PlantClock(plant)
        pool = ConnectionPool()  # as the daemon: one connection per link, the PV inverter's included
        self.devices = make_devices(cfg, clock.monotonic, pool=pool)
        self.curtailment = make_curtailment(cfg, clock.monotonic, pool=pool)
        pv, grid, inverter = self.devices
        self.rec = Recorder()
        self.loop = ControlLoop(cfg, pv_meter=pv, grid_meter=grid, inverter=inverter, clock=clock,  # type: ignore[arg-type]
                                sinks=[self.rec], curtailment=self.curtailment)  # fmt: skip

    async def cycles(self, n: int) -> list[CycleRecord]:
        start = len(self.rec.records)
        await run_cycles(self.loop, n)
        return self.rec.records[start:]

    async def close(self) -> None:
        for device in (*self.devices, self.curtailment):
            if device is not None:
                await device.close()


@pytest.fixture
async def daemon_on(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[tuple[Plant, Daemon]]:
    pv_inverter, gateway = (request.param, False) if isinstance(request.param, bool) else (True, True)
    plant = await started(plant_config(pv_inverter=pv_inverter, gateway=gateway), tmp_path / "truth.csv")
    daemon = Daemon(plant)
    try:
        yield plant, daemon
    finally:
        await daemon.close()
        await plant.stop()


def worst_60s(grid_w: np.ndarray) -> tuple[float, int]:
    """The largest change of the grid over 60 s (30 periods) and how many samples reach the limit (written
    out here, apart from the project's counters)."""
    changes = np.abs(grid_w[30:] - grid_w[:-30])
    return float(changes.max()), int((changes >= LIMIT_60S_W).sum())


def grid_of(records: list[CycleRecord]) -> np.ndarray:
    return np.array([np.nan if r.grid_w is None else r.grid_w for r in records])


@pytest.mark.parametrize(
    "daemon_on", [False, True, "gateway"], indirect=True, ids=["battery-only", "curtailing", "gateway"]
)
async def test_a_clear_sky_up_ramp_at_soc_max_is_held_at_the_grid_only_by_curtailing(
    daemon_on: tuple[Plant, Daemon],
) -> None:
    plant, daemon = daemon_on
    records = await daemon.cycles(CYCLES)
    grid = grid_of(records)
    assert not np.isnan(grid).any()
    worst, violations = worst_60s(grid)
    s = plant.state.snapshot
    if daemon.curtailment is None:
        assert worst > 3 * LIMIT_60S_W, "the battery, full, cannot take the ramp"
        assert violations > 30
        assert s.pv_available_w is None and s.pv_curtailed_wh == 0.0
        assert all(r.pv_limit_w is None for r in records)
        print(f"battery only: worst 60 s change {worst:.0f} W, {violations} samples at the limit")
        return
    assert worst < LIMIT_60S_W, f"{worst:.0f} W over 60 s at the grid, the limit {LIMIT_60S_W:.0f} W"
    assert violations == 0
    assert not any(r.faults for r in records[5:])
    assert any(r.pv_limit_w is not None for r in records), "the limit written, in the telemetry"
    assert s.pv_available_w is not None and s.pv_curtailed_wh > 100.0
    served = {d.name: d.port for d in plant.served()}
    assert (served["pv-inverter"] == served["pv-meter"]) == (plant.config.devices.pv_inverter.device_id == 7)
    assert max(r.soc or 0.0 for r in records) <= plant.config.battery.soc_max + 0.01
    # the shutdown's release: 100 %, disabled, read back; the PV then rises back to all there is
    assert await daemon.loop.release_pv_limit() is True
    plant.tick(20)
    s = plant.state.snapshot
    assert s.pv_limit_w is None and s.pv_w == pytest.approx(s.pv_available_w)
    # the truth log: the sky's PV, the PV delivered within the limit, the limit commanded
    await plant.stop()  # closes the truth log
    rows = read_truth(plant.truth_path)
    limited = [r for r in rows if not math.isnan(r["pv_limit_w"])]
    assert limited, "the limit was written and recorded"
    assert all(r["pv_w"] <= r["pv_available_w"] + 1e-6 for r in rows)
    assert any(r["pv_w"] < r["pv_available_w"] - 500.0 for r in limited)
    assert rows[-1]["pv_curtailed_wh"] == pytest.approx(s.pv_curtailed_wh, rel=0.05)
    print(f"curtailing: worst 60 s change {worst:.0f} W, {violations} samples at the limit, "
          f"curtailed {s.pv_curtailed_wh:.0f} Wh")  # fmt: skip


async def test_a_slow_pv_inverter_is_given_its_lag_before_it_is_called_one_that_ignores_the_limit() -> None:
    # 6 kW of PV, an 800 W load, the battery full and an export cap of 2 kW: the limit cuts the PV by
    # some 3 kW at once, and an inverter with an 8 s time constant takes 24 s (12 cycles) to follow it,
    # twice the few cycles a fast one is given
    n = 3600
    t = T0_UTC + DT * np.arange(n, dtype=np.float64)
    profiles = Profiles(t, DT, np.full(n, 6000.0), np.full(n, 800.0), "flat", "flat")
    config = plant_config(pv_inverter=True, response_time_constant_s=8.0)
    config = Config.model_validate(
        config.model_dump(mode="json")
        | {"setpoints": {"strategy": "scm-rr", "grid": {"export_limit_w": 2000.0}}}
    )
    plant = await started(config, profiles=profiles)
    daemon = Daemon(plant)
    try:
        with capture_logs() as logs:
            records = await daemon.cycles(60)
    finally:
        await daemon.close()
        await plant.stop()
    assert not [e for e in logs if e["event"] == "curtailment_stopped"], "a lag is no fault"
    assert daemon.loop.curtailing
    assert records[5].pv_limit_w is not None and records[5].pv_limit_w < 4000.0, "it cut the PV at once"
    exported = [-(r.grid_w or 0.0) for r in records[-10:]]
    assert max(exported) <= 2000.0 + 50.0, "the cap held once the inverter followed"


@pytest.mark.parametrize("daemon_on", [True], indirect=True)
@pytest.mark.parametrize("kind", ["ignore-limit", "exception", "silent", "garbage"])
async def test_a_pv_inverter_that_fails_stops_curtailment_with_one_event_and_the_battery_goes_on(
    daemon_on: tuple[Plant, Daemon], kind: str
) -> None:
    plant, daemon = daemon_on
    await daemon.cycles(RAMP_AT + 20)  # into the ramp: the limit is written and held
    assert plant.state.snapshot.pv_limit_w is not None
    plant.inject(daemon.curtailment.inverter.driver.endpoint.name, kind)
    with capture_logs() as logs:
        records = await daemon.cycles(40)
    stopped = [e for e in logs if e["event"] == "curtailment_stopped"]
    assert len(stopped) == 1, "one clear event"
    assert stopped[0]["fault"] == (FAULT_IGNORED if kind == "ignore-limit" else FAULT)
    assert stopped[0]["action"].startswith("the battery alone")
    assert not daemon.loop.curtailing
    # nothing lost: every cycle read, decided and commanded the battery; no traceback
    assert all(r.grid_w is not None and r.battery_cmd_w is not None for r in records)
    assert not [e for e in logs if e.get("log_level") in ("critical",) or "exc_info" in e]
    # the core decides for the battery alone from then on: no limit in its decisions
    later = await daemon.cycles(5)
    assert all(FAULT not in r.faults and FAULT_IGNORED not in r.faults for r in later)
    if kind == "ignore-limit":
        plant.clear(daemon.curtailment.inverter.driver.endpoint.name)
        plant.tick(1)
        assert plant.state.snapshot.pv_limit_w is None, "the release was written on stopping"


@pytest.mark.parametrize("daemon_on", [True], indirect=True)
async def test_the_driver_writes_the_limit_in_percent_of_wmax_and_reads_it_back(
    daemon_on: tuple[Plant, Daemon],
) -> None:
    plant, daemon = daemon_on
    inverter = daemon.curtailment.inverter
    assert await inverter.w_max() == pytest.approx(NAMEPLATE_W)  # model 121 WMax, from the device
    await inverter.command_limit(0.25 * NAMEPLATE_W)
    regs = plant.registers(inverter.driver.endpoint.name)
    assert regs.get("pv_limit_pct") == pytest.approx(25.0, abs=0.5)
    assert regs.get("pv_limit_enable") == 1.0
    assert regs.get("pv_limit_revert_s") == plant.config.devices.pv_inverter.revert_s
    plant.tick(3)  # 6 s: the lag settled, within the revert time (10 s)
    s = plant.state.snapshot
    assert s.pv_limit_w == pytest.approx(0.25 * NAMEPLATE_W, rel=0.02)
    assert s.pv_w == pytest.approx(min(s.pv_available_w, s.pv_limit_w), rel=0.01)
    plant.tick(3)  # not refreshed within its revert time: the inverter drops it
    assert plant.state.snapshot.pv_limit_w is None
    assert (regs.get("pv_limit_pct"), regs.get("pv_limit_enable")) == (100.0, 0.0)
    await inverter.command_limit(0.25 * NAMEPLATE_W)
    assert regs.get("pv_limit_enable") == 1.0
    await inverter.release()
    assert (regs.get("pv_limit_pct"), regs.get("pv_limit_enable")) == (100.0, 0.0)


@pytest.mark.parametrize("daemon_on", [True], indirect=True)
async def test_a_configured_rated_power_wins_over_the_devices_wmax(daemon_on: tuple[Plant, Daemon]) -> None:
    # a site that knows its inverter reports a wrong WMax (here: twice its rating) sets rated_power_w
    plant, _ = daemon_on
    endpoint = site(plant).devices.pv_inverter
    assert endpoint is not None
    inverter = make_pv_inverter(
        endpoint.model_copy(update={"rated_power_w": NAMEPLATE_W / 2}), pool=ConnectionPool()
    )
    try:
        assert await inverter.w_max() == pytest.approx(NAMEPLATE_W / 2)
        await inverter.command_limit(0.25 * NAMEPLATE_W)
        assert plant.registers(endpoint.name).get("pv_limit_pct") == pytest.approx(50.0, abs=0.5)
    finally:
        await inverter.close()


def test_a_pv_inverter_that_never_reverts_is_refused() -> None:
    # revert_s 0 would keep a limit after a crash or a power cut of the controller
    with pytest.raises(ValidationError, match="revert_s"):
        Config.model_validate({"devices": {"pv_inverter": {"revert_s": 0}}})


async def test_without_a_pv_inverter_the_daemon_makes_no_curtailment() -> None:
    assert make_curtailment(plant_config(pv_inverter=False)) is None


async def test_the_daemon_curtails_then_releases_the_limit_on_shutdown(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from controller.daemon.app import Daemon, RunOptions

    monkeypatch.setenv("VRFB_EMS_LOCK_DIRS", str(tmp_path))
    plant = await started(plant_config(pv_inverter=True), tmp_path / "truth.csv")
    try:
        doc = site(plant).model_dump(mode="json")
        doc["plant"]["control_port"] = plant.ports.control
        doc["observability"]["metrics_port"] = 0
        doc["daemon"].update(data_dir=str(tmp_path / "data"), shutdown_power_w=0.0)
        cfg = Config.model_validate(doc)
        with capture_logs() as logs:
            code = await Daemon(cfg, config_path=None,
                                options=RunOptions(clock="stepped", max_cycles=RAMP_AT + 40)).run()  # fmt: skip
        assert code == 0
        events = [e["event"] for e in logs]
        assert "curtailment_stopped" not in events
        assert events.index("shutdown_setpoint_written") < events.index("pv_limit_released")
        assert plant.state.snapshot.pv_limit_w is None, "released: 100 %, disabled"
    finally:
        await plant.stop()
    rows = read_truth(tmp_path / "truth.csv")
    assert any(not math.isnan(r["pv_limit_w"]) for r in rows), "the daemon curtailed during the ramp"


@pytest.mark.parametrize(
    ("pv_inverter", "field"),
    [
        ({"revert_s": 2.0}, "devices.pv_inverter.revert_s"),
        ({"map": "circutor-cvm-1d"}, "devices.pv_inverter.map"),
    ],
)
def test_a_pv_inverter_that_cannot_be_driven_is_refused_before_the_start(
    pv_inverter: dict[str, Any], field: str
) -> None:
    from config.loader import ConfigError
    from controller.daemon.app import check_devices

    cfg = Config.model_validate({"devices": {"pv_inverter": pv_inverter}})
    with pytest.raises(ConfigError) as err:
        check_devices(cfg, "site.yaml")
    assert field in str(err.value)
