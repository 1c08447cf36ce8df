"""Streaming: the profiles a chunk at a time equal the whole profiles, and the streamed simulation's KPIs
equal the whole-array code's (counts exactly, energies to rounding), on the demo week and on a real
multi-day file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from config import load_config
from controller import ramps
from simulator import report
from simulator.engine import Response
from simulator.engine import simulate as simulate_whole
from simulator.profiles import build_profiles
from simulator.profiles.source import open_profiles
from simulator.runs import cases, evaluate, load_forecast, parse_methods, parse_strategies
from simulator.stream import Outputs, oracle_forecast, pv_pass, simulate_streaming

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

ROOT = Path(__file__).resolve().parents[1]
PAYERNE = ROOT / "tests" / "data" / "bsrn_payerne_2016-06_1min.csv"
PAYERNE_CONFIG = ROOT / "config" / "examples" / "payerne-bsrn.yaml"
PAYERNE_ARGS: dict[str, Any] = {"pv_path": PAYERNE, "pv_column": "ghi", "pv_kind": "irradiance"}


def _close(a: Any, b: Any, path: str = "") -> None:
    """Equal documents: the same keys, strings and integers; floats within 1e-9 relative."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert isinstance(b, float | int), path
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


def _whole_document(
    cfg: Any, profiles: Any, forecast: Any, definition: str = ramps.DEFAULT_DEFINITION
) -> dict[str, Any]:
    """kpis.json as the whole-array code makes it (what `vrfb-ems simulate` did before streaming)."""
    runs = cases(parse_strategies("scm,scm-rr,scm-rr-wf"), parse_methods(None, cfg), cfg)
    results = {}
    for name, (s, run_cfg) in runs.items():
        r = simulate_whole(run_cfg, profiles, s, forecast, response=Response.for_site(cfg))
        evaluate(r, run_cfg, definition)
        r.meta["forecast_detail"] = {str(k): v for k, v in forecast.detail.items()}
        results[name] = r
    return report.kpis_document(results)


def test_open_profiles_chunks_equal_build_profiles() -> None:
    cfg = load_config(PAYERNE_CONFIG)
    whole = build_profiles(cfg.site, 2.0, **PAYERNE_ARGS)
    with open_profiles(cfg.site, 2.0, **PAYERNE_ARGS) as source:
        assert source.steps == len(whole.t_utc)
        parts = list(source.chunks(70_001))
        assert [first for first, _ in parts] == list(range(0, source.steps, 70_001))
        for name in ("t_utc", "pv_w", "load_w"):
            got = np.concatenate([getattr(p, name) for _, p in parts])
            np.testing.assert_array_equal(got, getattr(whole, name))
        assert parts[0][1].pv_source == whole.pv_source and parts[0][1].load_source == whole.load_source


@pytest.mark.parametrize("chunk_steps", [131_072, 7_001])
def test_streamed_kpis_equal_the_whole_array_kpis_on_the_demo_week(chunk_steps: int, tmp_path: Path) -> None:
    cfg = load_config()
    profiles = build_profiles(cfg.site, cfg.setpoints.control_period_s)
    forecast = load_forecast(None, cfg, profiles, demo=True)
    want = _whole_document(cfg, profiles, forecast)
    runs = cases(parse_strategies("scm,scm-rr,scm-rr-wf"), parse_methods(None, cfg), cfg)
    with open_profiles(cfg.site, cfg.setpoints.control_period_s) as source:
        streamed = simulate_streaming(source, runs, forecast, None, config=cfg, chunk_steps=chunk_steps)
    got = report.kpis_document(streamed.runs)
    for name in runs:  # counts exactly, not merely close
        assert got[name]["ramps"] == want[name]["ramps"]
        assert got[name]["meta"]["nights_charged"] == want[name]["meta"]["nights_charged"]
        assert got[name]["energy_wh"]["steps"] == want[name]["energy_wh"]["steps"]
    _close(got, want)
    assert got["scm-rr"]["ramps"]["original"] > 100


@pytest.mark.parametrize("threads", [None, 1])
def test_streamed_kpis_equal_the_whole_array_kpis_on_payerne_with_the_oracle(
    threads: int | None, tmp_path: Path
) -> None:
    """Nine days of Payerne's 1-min irradiance (pvlib, oracle forecast), three ramp definitions' worth of
    chunk edges: the paper's definition for the outcome (every definition in the series' counts), chunks
    of 50,001 steps; the oracle's clear sky on its
    thread while the PV is scanned (threads None) and after it (threads 1, as a sweep runs a case)."""
    cfg = load_config(PAYERNE_CONFIG)
    span = {"start": dt_utc("2016-06-03"), "end": dt_utc("2016-06-12")}
    profiles = build_profiles(cfg.site, 2.0, **PAYERNE_ARGS, **span)
    forecast = load_forecast("oracle", cfg, profiles, demo=False)
    want = _whole_document(cfg, profiles, forecast, "paper")
    runs = cases(parse_strategies("scm,scm-rr,scm-rr-wf"), parse_methods(None, cfg), cfg)
    with open_profiles(cfg.site, 2.0, **PAYERNE_ARGS, **span) as source:
        acc, _ = pv_pass(source, cfg, oracle=True, events=False, chunk_steps=50_001)
        assert acc is not None and oracle_forecast(acc).cloudy == forecast.cloudy
        streamed = simulate_streaming(
            source, runs, None, tmp_path, config=cfg, definition="paper", chunk_steps=50_001,
            outputs=Outputs(timeseries="parquet", columns=("soc", "mode"), plots=False), threads=threads,
        )  # fmt: skip
    got = report.kpis_document(streamed.runs)
    for name in runs:
        assert got[name]["ramps"] == want[name]["ramps"]
    _close(got, want)
    assert got["scm-rr"]["ramps"]["original"] > 100 and len(got["scm"]["meta"]["forecast_detail"]) == 9
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "timeseries-scm-rr.parquet")
    assert table.column_names == ["t_utc", "soc", "mode"] and table.num_rows == len(profiles.t_utc)
    assert str(table.schema.field("soc").type) == "float" and str(table.schema.field("mode").type) == "int8"


def dt_utc(day: str) -> Any:
    import datetime as dt

    return dt.datetime.fromisoformat(day).replace(tzinfo=dt.UTC)


def test_simulate_command_streams_and_writes_what_it_is_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two weeks at 2 s: beyond the step-by-step plots (daily aggregates, SVG too), a resampled view; 15
    local days (Zurich) in daily.csv."""
    from controller.cli import main

    out = tmp_path / "out"
    rc = main([
        "simulate", "--config", str(PAYERNE_CONFIG), "--pv", str(PAYERNE), "--pv-column", "ghi",
        "--pv-kind", "irradiance", "--weather", "oracle", "--start", "2016-06-01T00:00:00+00:00",
        "--end", "2016-06-15T00:00:00+00:00", "--strategy", "scm,scm-rr", "--timeseries-every", "60",
        "--timeseries-columns", "pv_w,grid_w,mode", "--plot-format", "png,svg", "--out", str(out),
    ])  # fmt: skip
    assert rc == 0
    assert capsys.readouterr().err == ""  # no progress display: stderr is not a terminal
    import pyarrow.parquet as pq

    table = pq.read_table(out / "timeseries-scm-rr.parquet")
    assert table.column_names == ["t_utc", "pv_w", "grid_w", "mode"] and table.num_rows == 14 * 1440
    for stem in ("soc", "energy", "ramps", "ramps_heatmap", "kpis"):
        assert (out / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / f"{stem}.svg").read_bytes()[:1000]
    rows = (out / "daily.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 15 and rows[0].startswith("run,date,pv_to_load_kwh")
    assert json.loads((out / "kpis.json").read_text())["scm-rr"]["ramps"]["original"] > 0


def test_progress_shows_one_named_display_a_phase_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from simulator import progress

    monkeypatch.setattr(progress, "_is_terminal", lambda: True)
    shown = io.StringIO()
    monkeypatch.setattr(progress.sys, "stderr", shown)
    display = progress.Progress()
    with display.phase("simulate", 1000) as bar:
        bar.update(400)
    assert "simulate" in shown.getvalue() and "/1.00k" in shown.getvalue()
    assert progress.Progress(quiet=True).quiet


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--timeseries-columns", "soc,nope"], "--timeseries-columns: unknown value 'nope'"),
        (["--timeseries-every", "3"], "not a whole number of control periods"),
        (["--plot-format", "gif"], "--plot-format: unknown value 'gif'"),
    ],
)
def test_simulate_refuses_bad_output_options_in_one_line(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli import main

    assert main(["simulate", "--out", str(tmp_path), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


class _FailingSource:
    """Ten years at 2 s whose reading fails at its second chunk (a profile error found mid-file)."""

    period_s, first_utc, steps = 2.0, 1_546_300_800.0, 10 * 15_768_000

    def chunks(self, steps: int, *, load: bool = True) -> Any:
        from simulator.profiles import ProfileError, Profiles

        t = self.first_utc + 2.0 * np.arange(steps, dtype=np.float64)
        yield 0, Profiles(t, 2.0, np.zeros(steps), np.zeros(steps), "test", "test")
        raise ProfileError("line 12345: a value that is not a number")


def test_an_error_in_the_pv_pass_stops_the_clear_sky_on_its_thread_and_caches_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    from simulator.profiles import ProfileError, oracle

    blocks: list[int] = []

    def clear_sky_pv(t_utc: Any, site: Any) -> Any:  # pvlib's cost stood in for by a wait
        blocks.append(len(t_utc))
        threading.Event().wait(0.02)
        return np.zeros(len(t_utc))

    monkeypatch.setattr(oracle, "clear_sky_pv", clear_sky_pv)
    monkeypatch.setattr(oracle, "_CLEAR_SKY_DAYS", {})
    source = _FailingSource()
    total = math.ceil(source.steps / 150 / oracle.CLEAR_SKY_BLOCK)  # a point every 150 steps of 2 s
    with pytest.raises(ProfileError, match="line 12345"):
        pv_pass(source, load_config(), oracle=True, events=False, chunk_steps=1000)  # type: ignore[arg-type]
    workers = [t for t in threading.enumerate() if t.name.startswith("clear-sky")]
    for t in workers:
        t.join(10.0)
    assert not any(t.is_alive() for t in workers)
    # before: the error came out once all the blocks were computed (1 s a year of the real clear sky)
    assert len(blocks) < total / 10, f"{len(blocks)} of {total} blocks computed after the error"
    assert oracle._CLEAR_SKY_DAYS == {}
