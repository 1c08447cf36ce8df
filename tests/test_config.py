"""Configuration: strict schema, precise refusals, live edits."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from config import Config, ConfigError, default_config_path, load_config, parse_model
from controller.daemon.config_watch import ConfigWatcher
from controller.decision import setpoint_record


def test_embedded_defaults_are_the_papers_site() -> None:
    cfg = load_config()
    assert cfg.site.pv.nameplate_w == 6740
    assert (cfg.battery.soc_min, cfg.battery.soc_max) == (0.20, 0.70)
    assert cfg.setpoints.moving_average_samples == 10
    assert cfg.setpoints.cloudy_weather_types == {4, 5, 14, 16, 17, 18}
    assert cfg.setpoints.night_charge.power_w == 2700
    assert cfg == Config(), "site.yaml and the schema defaults must agree"


@pytest.mark.parametrize(
    ("text", "field", "line", "words"),
    [
        ("setpoints:\n  ramp_limit_pct_per_min: -1\n", "setpoints.ramp_limit_pct_per_min", 2, "greater than 0"),
        ("battery:\n  soc_min: 0.2\n  colour: red\n", "battery.colour", 3, "unknown key"),
        ("battery:\n  soc_min: 0.8\n  soc_max: 0.7\n", "battery", 1, "must be below"),
        ("setpoints:\n  night_charge:\n    start_time: '25:00'\n", "setpoints.night_charge.start_time", 3, "HH:MM"),
        ("setpoints:\n  strategy: smart\n", "setpoints.strategy", 2, "scm"),
        ("site:\n  timezone: Mars/Olympus\n", "site.timezone", 2, "unknown IANA"),
        ("site: [1, 2\n", "", 2, "not valid YAML"),
        ("- a\n- b\n", "", 1, "mapping"),
    ],
)
def test_invalid_files_are_refused_with_field_line_and_reason(
    text: str, field: str, line: int, words: str
) -> None:
    with pytest.raises(ConfigError) as err:
        parse_model(Config, text, "site.yaml")
    e = err.value
    assert (e.file, e.field, e.line) == ("site.yaml", field, line)
    assert words in e.reason
    assert str(e).startswith(f"site.yaml:{line}: ")


def test_unquoted_yaml_times_are_read_as_times() -> None:
    cfg = parse_model(Config, "setpoints:\n  night_charge:\n    decision_time: 01:30\n")
    assert cfg.setpoints.night_charge.decision_time.isoformat() == "01:30:00"


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")


def _write(path: Path, text: str) -> None:
    path.write_text(text)
    st = path.stat()  # make sure the change is visible even on coarse mtime file systems
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))


def test_live_edit_valid_is_applied_with_its_changes(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path))
    assert watcher.poll() is None
    _write(path, path.read_text().replace("ramp_limit_pct_per_min: 10.0", "ramp_limit_pct_per_min: 5.0"))
    new = watcher.poll()
    assert new is not None and new.setpoints.ramp_limit_pct_per_min == 5.0
    outcome = watcher.reload()  # unchanged since: nothing to apply
    assert outcome.applied == {}
    assert setpoint_record(new.setpoints, new.battery, new.site)[0].ramp_limit_pct_per_min == 5.0


def test_live_edit_invalid_is_refused_and_setpoints_stay(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path))
    _write(path, path.read_text().replace("target_soc: 0.50", "target_soc: 1.5"))
    assert watcher.poll() is None
    assert watcher.refused == 1
    assert watcher.current.setpoints.night_charge.target_soc == 0.5
    outcome = watcher.reload()
    assert outcome.error is not None and outcome.error.field == "setpoints.night_charge.target_soc"


def test_live_edit_of_devices_needs_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path))
    _write(path, path.read_text() + "devices:\n  pv_meter:\n    map: circutor-cvm-1d\n    port: 6000\n")
    outcome = watcher.reload()
    assert outcome.applied == {}
    assert "devices.pv_meter.port" in outcome.needs_restart
    assert watcher.current.devices.pv_meter.port == 5020


def test_sighup_forces_a_reload(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path))
    watcher.current = watcher.current.model_copy(
        update={"setpoints": watcher.current.setpoints.model_copy(update={"fallback_power_w": 100.0})}
    )
    watcher.request_reload()
    new = watcher.poll()
    assert new is not None and new.setpoints.fallback_power_w == 0.0
