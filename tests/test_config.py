"""Configuration: strict schema, precise refusals, live edits."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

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
        (
            "setpoints:\n  ramp_limit_pct_per_min: -1\n",
            "setpoints.ramp_limit_pct_per_min",
            2,
            "greater than 0",
        ),
        ("battery:\n  soc_min: 0.2\n  colour: red\n", "battery.colour", 3, "unknown key"),
        ("battery:\n  soc_min: 0.8\n  soc_max: 0.7\n", "battery", 1, "must be below"),
        (
            "setpoints:\n  night_charge:\n    start_time: '25:00'\n",
            "setpoints.night_charge.start_time",
            3,
            "HH:MM",
        ),
        ("setpoints:\n  strategy: smart\n", "setpoints.strategy", 2, "scm"),
        ("site:\n  timezone: Mars/Olympus\n", "site.timezone", 2, "unknown IANA"),
        ("site:\n  timezone: Europe\n", "site.timezone", 2, "unknown IANA"),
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
    watcher = ConfigWatcher(path, load_config(path), settle_s=0.0)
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
    watcher = ConfigWatcher(path, load_config(path), settle_s=0.0)
    _write(path, path.read_text().replace("target_soc: 0.50", "target_soc: 1.5"))
    assert watcher.poll() is None
    assert watcher.refused == 1
    assert watcher.current.setpoints.night_charge.target_soc == 0.5
    outcome = watcher.reload()
    assert outcome.error is not None and outcome.error.field == "setpoints.night_charge.target_soc"


def test_live_edit_of_devices_needs_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path), settle_s=0.0)
    _write(path, path.read_text() + "devices:\n  pv_meter:\n    map: circutor-cvm-1d\n    port: 6000\n")
    outcome = watcher.reload()
    assert outcome.applied == {}
    assert "devices.pv_meter.port" in outcome.needs_restart
    assert watcher.current.devices.pv_meter.port == 5020


def test_sighup_forces_a_reload(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(path, load_config(path), settle_s=0.0)
    watcher.current = watcher.current.model_copy(
        update={"setpoints": watcher.current.setpoints.model_copy(update={"fallback_power_w": 100.0})}
    )
    watcher.request_reload()
    new = watcher.poll()
    assert new is not None and new.setpoints.fallback_power_w == 0.0


# --- hostile files: every fault is a ConfigError with one bounded line ---------------------------------

MAX_LINE = 300


def _refused(data: bytes | str, tmp_path: Path) -> ConfigError:
    path = tmp_path / "site.yaml"
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    for line in err.value.lines():
        assert len(line) < MAX_LINE and "\n" not in line, line
    assert len(str(err.value)) < MAX_LINE
    return err.value


@pytest.mark.parametrize(
    ("data", "words", "line"),
    [
        ("site:\n  name: \xc9vora\n".encode("latin-1"), "not UTF-8 text", 2),
        (bytes(range(256)) * 4, "not UTF-8 text", 2),
        (b"", "empty", None),
        (b"# only a comment\n\n", "empty", None),
        ("a: " + "[" * 5000 + "]" * 5000 + "\n", "nested deeper than", 1),
        ("setpoints: " + "{a: " * 2000 + "1" + "}" * 2000 + "\n", "nested deeper than", 1),
        ("site:\n  name: '" + "x" * 2_000_000 + "'\n", "larger than", None),
        ("setpoints:\n  control_period_s: " + "9" * 10000 + "\n", "cannot read '9999", 2),
        ("battery:\n  soc_min: 0.2\nbattery:\n  soc_max: 0.6\n", "duplicate key 'battery'", 3),
        ("battery:\n  soc_min: 0.2\n  soc_min: 0.3\n", "duplicate key 'soc_min'", 3),
        ("setpoints:\n  night_charge:\n    power_w: 1\n    power_w: 2\n", "duplicate key 'power_w'", 4),
        ("setpoints:\n  " + "k" * 100_000 + ": 1\n", "", None),
        (
            "site:\n  name: '" + "y" * 100_000 + "'\n  latitude_deg: '" + "z" * 100_000 + "'\n",
            "site.latitude_deg",
            3,
        ),
    ],
    ids=[
        "latin-1",
        "binary",
        "empty",
        "comment-only",
        "nested-lists",
        "nested-maps",
        "oversized",
        "huge-integer",
        "duplicate-top",
        "duplicate-nested",
        "duplicate-deep",
        "huge-key",
        "huge-value",
    ],
)
def test_hostile_files_are_refused_with_one_bounded_line(
    data: bytes | str, words: str, line: int | None, tmp_path: Path
) -> None:
    err = _refused(data, tmp_path)
    assert words in str(err)
    if line is not None:
        assert err.line == line


def test_every_error_is_listed_not_only_the_first(tmp_path: Path) -> None:
    err = _refused("battery:\n  soc_min: -1\n  soc_max: 7\nsetpoints:\n  control_period_s: 0\n", tmp_path)
    fields = [issue.field for issue in err.issues]
    assert fields == ["battery.soc_min", "battery.soc_max", "setpoints.control_period_s"]
    assert [issue.line for issue in err.issues] == [2, 3, 5]
    assert len(err.lines()) == 3 and all(str(tmp_path / "site.yaml") in ln for ln in err.lines())
    assert "[and 2 more errors]" in str(err)


def test_an_alias_bomb_is_refused(tmp_path: Path) -> None:
    levels = ["a: &a [" + ",".join(["1"] * 10) + "]"]
    for i, name in enumerate("bcdefghi"):
        prev = "abcdefghi"[i]
        levels.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 10) + "]")
    err = _refused("\n".join(levels) + "\n", tmp_path)
    assert "aliases expand to more than" in str(err)


def test_merge_keys_are_not_duplicates() -> None:
    text = (
        "devices:\n"
        "  pv_meter: &meter {map: circutor-cvm-1d, port: 5020, device_id: 1}\n"
        "  grid_meter:\n    <<: *meter\n    device_id: 2\n"
    )
    cfg = parse_model(Config, text)
    assert (cfg.devices.grid_meter.port, cfg.devices.grid_meter.device_id) == (5020, 2)


_SITE_BYTES = default_config_path().read_bytes()


@st.composite
def _mangled_site_file(draw: st.DrawFn) -> bytes:
    """The real site file cut, spliced and sprinkled with random bytes: close enough to reach validation."""
    data = bytearray(_SITE_BYTES[: draw(st.integers(0, len(_SITE_BYTES)))])
    for _ in range(draw(st.integers(0, 4))):
        at = draw(st.integers(0, len(data)))
        data[at:at] = draw(
            st.binary(max_size=8) | st.sampled_from([b": ", b"\n  ", b"[", b"{", b"&a", b"*a", b"-"])
        )
    return bytes(data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=512) | st.text(max_size=256).map(str.encode) | _mangled_site_file())
def test_the_loader_raises_only_config_error_for_any_bytes(data: bytes) -> None:
    try:
        cfg = parse_model(Config, data, "fuzz.yaml")
    except ConfigError as exc:
        assert all(len(line) < MAX_LINE and "\n" not in line for line in exc.lines())
    else:
        assert isinstance(cfg, Config)


# --- bounds and cross-field rules -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "field", "words"),
    [
        ("battery:\n  charge_power_max_w: .inf\n", "battery.charge_power_max_w", "finite"),
        ("battery:\n  soc_min: .nan\n", "battery.soc_min", "finite"),
        ("setpoints:\n  fallback_power_w: .nan\n", "setpoints.fallback_power_w", "finite"),
        ("setpoints:\n  fallback_power_w: 1.0e+9\n", "setpoints.fallback_power_w", "discharge_power_max_w"),
        (
            "battery:\n  discharge_power_max_w: 1000\nsetpoints:\n  fallback_power_w: 5900\n",
            "setpoints.fallback_power_w",
            "1000",
        ),
        ("setpoints:\n  fallback_power_w: -5001\n", "setpoints.fallback_power_w", "charge_power_max_w"),
        ("daemon:\n  shutdown_power_w: 5900\n", "daemon.shutdown_power_w", "discharge_power_max_w"),
        ("daemon:\n  shutdown_power_w: -.inf\n", "daemon.shutdown_power_w", "finite"),
        (
            "setpoints:\n  night_charge:\n    power_w: 6000\n",
            "setpoints.night_charge.power_w",
            "charge_power_max_w",
        ),
        (
            "setpoints:\n  night_charge:\n    target_soc: 0.9\n",
            "setpoints.night_charge.target_soc",
            "SOC window",
        ),
        (
            "setpoints:\n  night_charge:\n    target_soc: 0.1\n",
            "setpoints.night_charge.target_soc",
            "SOC window",
        ),
        (
            "devices:\n  grid_meter: {map: circutor-cvm-1d, port: 5020, device_id: 1}\n",
            "devices.grid_meter.device_id",
            "device id 1",
        ),
        (
            "devices:\n  battery_inverter: {map: ingeteam-sun-storage, port: 5020, device_id: 2}\n",
            "devices.battery_inverter.device_id",
            "device id 2",
        ),
    ],
    ids=[
        "inf-limit",
        "nan-soc",
        "nan-fallback",
        "huge-fallback",
        "fallback-over-discharge",
        "fallback-over-charge",
        "shutdown-over-discharge",
        "shutdown-inf",
        "night-over-charge",
        "target-above-window",
        "target-below-window",
        "same-meter-ids",
        "inverter-on-a-meter-id",
    ],
)
def test_power_setpoints_and_cross_field_rules_are_enforced(text: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_model(Config, text, "site.yaml")
    assert err.value.field == field, err.value
    assert words in err.value.reason, err.value


def test_setpoints_at_the_limits_and_distinct_gateways_are_fine() -> None:
    cfg = parse_model(
        Config,
        "battery:\n  charge_power_max_w: 3000\n  discharge_power_max_w: 1000\n"
        "setpoints:\n  fallback_power_w: 1000\n  night_charge:\n    power_w: 3000\n    target_soc: 0.7\n"
        "daemon:\n  shutdown_power_w: -3000\n"
        "devices:\n  grid_meter: {map: circutor-cvm-1d, port: 5030, device_id: 1}\n",
    )
    assert (cfg.setpoints.fallback_power_w, cfg.daemon.shutdown_power_w) == (1000, -3000)


# --- live edits that cannot hurt ---------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _watched(tmp_path: Path, text: str | None = None) -> tuple[Path, ConfigWatcher, _Clock]:
    path = tmp_path / "site.yaml"
    path.write_text(default_config_path().read_text() if text is None else text, encoding="utf-8")
    clock = _Clock()
    return path, ConfigWatcher(path, load_config(path), settle_s=1.0, clock=clock), clock


def _edit(path: Path, data: bytes | str) -> None:
    _write_bytes(path, data.encode() if isinstance(data, str) else data)


def _write_bytes(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))


@pytest.mark.parametrize(
    "data",
    [
        b"battery:\n  charge_power_max_w: 800\nsite:\n  name: \xc9vora\n",
        b"",
        b"setpoints: [" * 40,
        b"\x00\xff" * 50,
    ],
    ids=["latin-1", "empty", "nested", "binary"],
)
def test_a_live_edit_that_cannot_be_read_is_refused_in_one_line_and_nothing_changes(
    tmp_path: Path, data: bytes
) -> None:
    path, watcher, clock = _watched(tmp_path)
    before = watcher.current
    with capture_logs() as logs:
        _edit(path, data)
        assert watcher.poll() is None  # seen, settling
        clock.t += 1.5
        assert watcher.poll() is None  # settled, read, refused
    assert watcher.current is before and watcher.refused == 1
    refused = [e for e in logs if e["event"] == "config_refused"]
    assert len(refused) == 1 and refused[0]["file"] == str(path)
    assert len(str(refused[0])) < 600 and refused[0]["reason"]


def test_a_live_edit_is_applied_only_once_the_file_has_settled(tmp_path: Path) -> None:
    path, watcher, clock = _watched(tmp_path)
    full = (
        default_config_path()
        .read_text()
        .replace("discharge_power_max_w: 5000", "discharge_power_max_w: 1000")
    )
    cut = full[: full.index("discharge_power_max_w: 1000") + len("discharge_power_max_w: 10")]
    _edit(path, cut)  # a writer half-way: valid YAML, the limit cut from 1000 to 10
    assert watcher.poll() is None
    clock.t += 0.5
    _edit(path, full)  # the rest of the write lands before the file settled
    assert watcher.poll() is None
    clock.t += 0.6
    assert watcher.poll() is None, "changed 0.6 s ago: not settled yet"
    clock.t += 0.5
    new = watcher.poll()
    assert new is not None and new.battery.discharge_power_max_w == 1000.0
    assert watcher.applied == 1, "the cut value 10 was never applied"


def test_sighup_rereads_a_settled_file_at_once(tmp_path: Path) -> None:
    path, watcher, clock = _watched(tmp_path)
    watcher.current = watcher.current.model_copy(
        update={"setpoints": watcher.current.setpoints.model_copy(update={"fallback_power_w": 100.0})}
    )
    watcher.request_reload()
    new = watcher.poll()
    assert new is not None and new.setpoints.fallback_power_w == 0.0


def test_keys_that_disappear_are_named_when_their_value_goes_back_to_the_default(tmp_path: Path) -> None:
    path, watcher, clock = _watched(
        tmp_path,
        "battery:\n  charge_power_max_w: 800\n  soc_max: 0.7\nsetpoints:\n  night_charge:\n    power_w: 800\n",
    )
    with capture_logs() as logs:
        _edit(
            path, "battery:\n  soc_max: 0.7\nsetpoints:\n  fallback_power_w: 0\n"
        )  # the limits' keys are gone
        watcher.poll()
        clock.t += 1.5
        new = watcher.poll()
    assert new is not None and new.battery.charge_power_max_w == 5000.0
    restored = [e for e in logs if e["event"] == "config_defaults_restored"]
    assert len(restored) == 1
    assert restored[0]["fields"] == {
        "battery.charge_power_max_w": "800.0 -> 5000.0",
        "setpoints.night_charge.power_w": "800.0 -> 2700.0",
    }, "soc_max (still there) and fallback_power_w (newly set, at its default) are not named"


def test_a_live_edit_that_breaks_a_rule_with_the_running_sections_is_refused(tmp_path: Path) -> None:
    path, watcher, clock = _watched(tmp_path, "daemon:\n  shutdown_power_w: 1000\n")
    _edit(path, "battery:\n  discharge_power_max_w: 500\n")  # valid alone; shutdown_power_w needs a restart
    watcher.poll()
    clock.t += 1.5
    assert watcher.poll() is None
    assert watcher.refused == 1 and watcher.current.battery.discharge_power_max_w == 5000.0


# --- the HTTP endpoint beyond loopback --------------------------------------------------------------------

TOKEN = "0123456789abcdef-secret"


@pytest.mark.parametrize(
    ("text", "fields"),
    [
        ("observability:\n  metrics_host: 0.0.0.0\n",
         {"observability.metrics_host", "observability.token"}),
        ("observability:\n  metrics_host: 192.168.1.5\n  allow_remote: true\n", {"observability.token"}),
        (f"observability:\n  metrics_host: '::'\n  token: {TOKEN}\n", {"observability.metrics_host"}),
        ("observability:\n  metrics_host: ems.local\n  allow_remote: true\n", {"observability.token"}),
    ],
    ids=["any-interface", "lan-no-token", "v6-any-not-allowed", "hostname-no-token"],
)  # fmt: skip
def test_serving_beyond_loopback_needs_allow_remote_and_a_token(text: str, fields: set[str]) -> None:
    with pytest.raises(ConfigError) as err:
        parse_model(Config, text, "site.yaml")
    assert {issue.field for issue in err.value.issues} == fields, err.value


def test_a_short_token_is_refused_without_showing_it() -> None:
    with pytest.raises(ConfigError) as err:
        parse_model(Config, "observability:\n  token: tooshort99\n", "site.yaml")
    assert err.value.field == "observability.token"
    assert "16 characters" in err.value.reason and "tooshort99" not in str(err.value)


@pytest.mark.parametrize(
    "text",
    [
        "observability:\n  metrics_host: 127.0.0.1\n",
        "observability:\n  metrics_host: localhost\n",
        "observability:\n  metrics_host: '::1'\n",
        "observability:\n  metrics_host: 0.0.0.0\n  metrics_port: 0\n",  # off: nothing is served
        f"observability:\n  metrics_host: 0.0.0.0\n  allow_remote: true\n  token: {TOKEN}\n",
    ],
)
def test_loopback_or_an_explicit_remote_binding_with_a_token_is_accepted(text: str) -> None:
    cfg = parse_model(Config, text, "site.yaml")
    dumped = json.dumps(cfg.model_dump(mode="json"))
    assert TOKEN not in dumped and TOKEN not in repr(cfg), "the token is never shown"
    if cfg.observability.token is not None:
        assert cfg.observability.token.get_secret_value() == TOKEN


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("battery: {ac_dc_efficiency: 1.0e-300}", "battery.ac_dc_efficiency"),
        ("battery: {dc_round_trip_efficiency: 1.0e-300}", "battery.dc_round_trip_efficiency"),
        ("site: {pv: {nameplate_w: 1.0e+308}}", "site.pv.nameplate_w"),
        ("site: {pv: {inverter_efficiency: 0.01}}", "site.pv.inverter_efficiency"),
        ("battery: {charge_power_max_w: 1.0e+308}", "battery.charge_power_max_w"),
        ("battery: {capacity_wh: 1.0e+300}", "battery.capacity_wh"),
        ("battery: {capacity_soc_span: 1.0e-9}", "battery.capacity_soc_span"),
    ],
)
def test_physically_absurd_battery_and_array_values_are_refused_where_simulate_crashed(
    text: str, field: str
) -> None:
    # before: check-config accepted them and simulate ended in ZeroDivisionError (efficiencies of 1e-300),
    # "OverflowError: intermediate overflow in fsum" (a 1e308 W array) or an overflow warning (1e308 W limits)
    with pytest.raises(ConfigError) as exc:
        parse_model(Config, text)
    assert exc.value.field == field


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("-5", "outside 0..1439"),  # before: 23:55
        ("99999999999999999999", "outside 0..1439"),  # before: 10:39
        (
            '"01:30+05:00"',
            "without an offset",
        ),  # before: 01:30 with a +05:00 offset, whatever the site's zone
        ("true", "got bool"),
        ("1.5", "got float"),
    ],
)
def test_a_local_time_is_hh_mm_of_one_day_and_nothing_else(value: str, words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_model(Config, f"setpoints:\n  night_charge:\n    decision_time: {value}\n")
    assert exc.value.field == "setpoints.night_charge.decision_time" and words in exc.value.reason
    sexagesimal = parse_model(Config, "setpoints:\n  night_charge:\n    decision_time: 01:10\n")
    assert sexagesimal.setpoints.night_charge.decision_time.isoformat() == "01:10:00"  # YAML 1.1's 70


@pytest.mark.parametrize(
    ("text", "field", "words"),
    [
        ("battery: {capacity_wh: true}", "battery.capacity_wh", "expected a number"),  # before: 1 Wh
        ("battery: {soc_min: false}", "battery.soc_min", "expected a number"),
        (
            "setpoints: {cloudy_weather_types: [99999999999999999999999]}",
            "setpoints.cloudy_weather_types",
            "-99 and 0..30",
        ),
    ],
)
def test_a_boolean_for_a_number_and_an_unknown_weather_type_are_refused(
    text: str, field: str, words: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_model(Config, text)
    assert exc.value.field == field and words in exc.value.reason


def test_a_named_pipe_or_a_folder_is_refused_as_a_configuration_without_waiting(tmp_path: Path) -> None:
    # before: `check-config`, `simulate --config` and `run` opened a named pipe and waited for a writer
    # forever; the daemon's watcher would have done so inside the control loop
    pipe = tmp_path / "site.yaml"
    os.mkfifo(pipe)
    with pytest.raises(ConfigError) as exc:
        load_config(pipe)
    assert "a named pipe, not a regular file" in exc.value.reason
    with pytest.raises(ConfigError) as exc:
        load_config(tmp_path)
    assert "a directory, not a regular file" in exc.value.reason
    watched = tmp_path / "watched.yaml"
    watched.write_text(default_config_path().read_text())
    watcher = ConfigWatcher(watched, load_config(watched), settle_s=0.0)
    watched.unlink()
    os.mkfifo(watched)  # an operator's mistake in the file's place
    outcome = watcher.reload()
    assert outcome.error is not None and "a named pipe" in outcome.error.reason and not outcome.applied
