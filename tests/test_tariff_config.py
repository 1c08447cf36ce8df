"""The ``tariff:`` section: the examples load, and every bad tariff file is refused in one line that names
its file, line and field (check-config, simulate, a live edit of the running daemon, which keeps its
configuration)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from config import ConfigError, default_config_path, load_config
from controller.cli import main
from controller.daemon.config_watch import ConfigWatcher

ROOT = Path(__file__).resolve().parents[1]
BI_DAILY = ROOT / "config" / "examples" / "tariff-pt-bi-daily.yaml"
TRI_WEEKLY = ROOT / "config" / "examples" / "tariff-pt-tri-weekly.yaml"


def test_the_two_examples_are_the_reference_site_with_erse_tariffs() -> None:
    default = load_config()
    assert default.tariff is None, "no tariff by default: no cost is computed"
    for path, kind, cycle, prices in (
        (BI_DAILY, "bi-horario", "daily", {"fora_vazio": 0.1815, "vazio": 0.0958}),
        (TRI_WEEKLY, "tri-horario", "weekly", {"ponta": 0.2336, "cheias": 0.1710, "vazio": 0.1073}),
    ):
        cfg = load_config(path)
        assert cfg.model_copy(update={"tariff": None}) == default, "the embedded defaults otherwise"
        assert cfg.tariff is not None
        (s,) = cfg.tariff.schedules
        assert (s.type, s.cycle, s.from_date) == (kind, cycle, None)
        assert {p: s.price("import", p) for p in s.periods()} == prices
        assert {s.price("export", p) for p in s.periods()} == {0.0}
        assert s.standing_eur_per_day == 0.0


def write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "tariff.yaml"
    path.write_text(textwrap.dedent(body).lstrip(), encoding="utf-8")
    return path


CUSTOM_HEAD = """
tariff:
  schedules:
    - type: custom
      import_eur_per_kwh: {day: 0.20, night: 0.10}
      days:
"""

# (what is wrong, the body, the line, the field, a piece of the reason)
BAD = [
    ("a price in cents", """
        tariff:
          schedules:
            - type: tri-horario
              cycle: weekly
              import_eur_per_kwh:
                ponta: 233.6
                cheias: 0.1710
                vazio: 0.1073
        """, 6, "tariff.schedules.0.import_eur_per_kwh.ponta", "233.6 EUR/kWh is implausible: looks like cents"),
    ("an unknown cycle", """
        tariff:
          schedules:
            - type: bi-horario
              cycle: semanal_opcional
              import_eur_per_kwh: {fora_vazio: 0.18, vazio: 0.09}
        """, 4, "tariff.schedules.0.cycle", "unknown cycle 'semanal_opcional'"),
    ("overlapping periods", CUSTOM_HEAD + """        - days: [all]
          periods:
            night: ["00:00-08:00"]
            day: ["07:30-24:00"]
    """, 9, "tariff.schedules.0.days.0.periods.day.0", "07:30-24:00 of day overlaps night 00:00-08:00"),
    ("a missing period", CUSTOM_HEAD + """        - days: [all]
          periods:
            night: ["22:00-07:00"]
            day: ["08:00-22:00"]
    """, 7, "tariff.schedules.0.days.0.periods", "07:00-08:00 is in no period"),
    ("a day no rule covers", CUSTOM_HEAD + """        - days: [weekdays]
          periods: {night: ["22:00-08:00"], day: ["08:00-22:00"]}
        - days: [sat]
          periods: {night: ["00:00-24:00"]}
    """, 5, "tariff.schedules.0.days", "no rule covers sun winter, sun summer"),
    ("a period without a price", """
        tariff:
          schedules:
            - type: tri-horario
              cycle: daily
              import_eur_per_kwh: {ponta: 0.23, cheias: 0.17}
        """, 5, "tariff.schedules.0.import_eur_per_kwh", "no price for period vazio"),
    ("schedules out of order", """
        tariff:
          schedules:
            - {from: 2027-07-01, type: flat, import_eur_per_kwh: 0.2}
            - {from: 2026-01-01, type: flat, import_eur_per_kwh: 0.1}
        """, 4, "tariff.schedules.1.from", "2026-01-01 is not after the previous schedule's 2027-07-01"),
    ("a standing charge in cents", """
        tariff:
          schedules:
            - type: flat
              import_eur_per_kwh: 0.2
              standing_eur_per_day: 150
        """, 5, "tariff.schedules.0.standing_eur_per_day", "150 EUR/day is implausible"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "body", "line", "field", "reason"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_tariff_is_refused_at_its_line(
    tmp_path: Path, what: str, body: str, line: int, field: str, reason: str
) -> None:
    path = write(tmp_path, body)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    err = caught.value
    assert (err.line, err.field) == (line, field), err.lines()
    assert reason in err.reason
    assert len(err.issues) == 1, err.lines()  # one fault, one line
    assert str(err).startswith(f"{path}:{line}: {field}: ")


def test_check_config_and_simulate_refuse_it_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, BAD[0][1])
    assert main(["check-config", str(path)]) == 1
    out = capsys.readouterr()
    (line,) = (out.out + out.err).strip().splitlines()
    assert f"{path}:6: tariff.schedules.0.import_eur_per_kwh.ponta: 233.6 EUR/kWh" in line
    assert main(["simulate", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}:6:" in err[0] and "looks like cents or EUR/MWh" in err[0]
    assert not (tmp_path / "out").exists(), "nothing ran, nothing written"


def _write(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8")


def test_a_running_daemon_refuses_a_bad_tariff_and_keeps_its_configuration(tmp_path: Path) -> None:
    path = tmp_path / "site.yaml"
    good = (
        default_config_path().read_text(encoding="utf-8")
        + TRI_WEEKLY.read_text(encoding="utf-8").split("version: 1", 1)[1]
    )
    _write(path, good)
    running = load_config(path)
    watcher = ConfigWatcher(path, running, settle_s=0.0)
    _write(path, good.replace("ponta: 0.2336", "ponta: 233.6"))
    assert watcher.poll() is None
    assert watcher.refused == 1
    assert watcher.current is running, "the tariff and everything else in force stay"
    outcome = watcher.reload()
    assert outcome.error is not None
    assert outcome.error.field == "tariff.schedules.0.import_eur_per_kwh.ponta"
    # a setpoint edit beside a valid tariff (with a from date) is applied; the tariff's edit needs a restart
    dated = good.replace("    - type: tri-horario", "    - from: 2026-01-01\n      type: tri-horario")
    _write(path, dated)
    outcome = watcher.reload()
    assert outcome.error is None and "tariff.schedules" in outcome.needs_restart
    _write(path, dated.replace("ramp_limit_pct_per_min: 10.0", "ramp_limit_pct_per_min: 5.0"))
    new = watcher.poll()
    assert new is not None and new.setpoints.ramp_limit_pct_per_min == 5.0
    assert new.tariff == running.tariff, "the tariff in force until a restart"
