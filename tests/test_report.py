"""The simulation report and the ramp study: valid JSON, the PNGs, the table; on small fake results."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller import core, kpi, ramps
from simulator import ramp_study, report

PN = 6740.0
DT = 2.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T0 = 1514764800.0  # 2018-01-01 00:00 UTC


@dataclass
class FakeResult:
    t_utc: np.ndarray
    pv_w: np.ndarray
    load_w: np.ndarray
    grid_w: np.ndarray
    battery_cmd_w: np.ndarray
    battery_w: np.ndarray
    soc: np.ndarray
    mode: np.ndarray
    ramp_violation: np.ndarray
    ramp_controlled: np.ndarray
    kpis: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


def pv_profile(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = T0 + DT * np.arange(n)
    day = ((t % 86400.0) / 86400.0 - 0.3) / 0.4
    clear = np.where((day > 0) & (day < 1), PN * np.sin(np.pi * np.clip(day, 0, 1)), 0.0)
    clouds = np.where(np.cumsum(rng.random(n) < 0.005) % 2 == 1, 0.35, 1.0)
    return t, clear * clouds - 15.0 * (clear == 0)  # small negatives at night


def fake_results(n: int = 86400, seed: int = 0) -> dict[str, FakeResult]:
    t, pv = pv_profile(n, seed)
    load = np.full(n, 1500.0)
    viol = ramps.violations(pv, DT, PN, 10.0)
    out: dict[str, FakeResult] = {}
    for i, name in enumerate(("scm", "scm-rr", "scm-rr-wf")):
        ctrl = viol & (np.arange(n) % 3 < i + 1) if i else np.zeros(n, dtype=bool)
        mode = np.where(ctrl, core.MODE_RAMP, core.MODE_SCM).astype(np.int8)
        battery = np.clip(load - pv, -5000.0, 5000.0)
        battery[ctrl] = -300.0
        counts = ramps.count_ramps(pv, DT, PN, 10.0, grid_w=load - pv - battery, battery_w=battery,
                                   ramp_controlled=ctrl)  # fmt: skip
        k = kpi.compute_kpis(pv, load, battery, DT, ramps=counts, stored_energy_change_wh=0.0)
        soc = np.clip(0.45 - np.cumsum(battery) * DT / 3600.0 / 60_000.0, 0.2, 0.7)
        meta = {"period": ["2018-01-01", "2018-01-03"], "pv_source": "synthetic", "weather_source": "none",
                "ramp_definition": "paper", "path": Path("x"), "nan": float("nan"), "n": np.int64(3)}  # fmt: skip
        out[name] = FakeResult(
            t, pv, load, load - pv - battery, battery, battery, soc, mode, viol, ctrl, k, meta
        )
    return out


def test_kpis_json_is_valid_and_keyed_by_strategy(tmp_path: Path) -> None:
    results = fake_results()
    path = report.write_kpis_json(results, tmp_path / "sub" / "kpis.json")
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert list(doc) == ["scm", "scm-rr", "scm-rr-wf"]  # no top-level "meta"
    for name, entry in doc.items():
        for k in kpi.KPI_NAMES:
            assert k in entry
        assert entry["meta"]["pv_source"] == "synthetic"
        assert entry["meta"]["nan"] is None and entry["meta"]["n"] == 3 and entry["meta"]["path"] == "x"
        assert entry["ramps"]["definition"] == "sliding-window"  # the outcome's default
        assert set(entry["energy_wh"]["flows"]) == set(kpi.FLOW_NAMES)
        assert entry["SCR"] == pytest.approx(results[name].kpis["SCR"])
    assert doc["scm"]["CRR_commanded"] == 0.0
    assert doc["scm-rr-wf"]["CRR_commanded"] > doc["scm-rr"]["CRR_commanded"] > 0
    assert all(0.0 <= doc[name]["CRR"] <= 1.0 for name in doc)
    assert doc["scm"]["ramps"]["grid_violations"] >= 0
    json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject)  # strict: no NaN / Infinity


def _reject(name: str) -> None:
    raise AssertionError(f"non-standard JSON constant {name}")


def test_none_kpis_survive_json(tmp_path: Path) -> None:
    results = fake_results(n=1000)
    results["scm"].kpis = kpi.compute_kpis(np.zeros(3), np.zeros(3), np.zeros(3), DT)
    doc = json.loads(report.write_kpis_json(results, tmp_path / "kpis.json").read_text())
    assert doc["scm"]["SCR"] is None and doc["scm"]["ramps"] is None
    assert "n/a" in report.format_kpi_table(results)


def test_kpi_table_lists_every_kpi_and_the_definition() -> None:
    text = report.format_kpi_table(fake_results())
    lines = text.splitlines()
    assert "SCM+RR+WF" in lines[0] and "paper" in lines[0] and "ideal" in lines[0]
    for k in kpi.KPI_NAMES:
        assert any(line.startswith(k + " ") for line in lines), k
    assert any(line.startswith("E_load") for line in lines)
    assert "ramp definition: sliding-window" in text
    assert "CRR_commanded = those the controller commanded away, on the paper's definition" in text
    scr = next(line for line in lines if line.startswith("SCR "))
    assert "58.6" in scr and "59.2" in scr  # the paper's column


def test_write_report_writes_pngs(tmp_path: Path) -> None:
    files = report.write_report(fake_results(), tmp_path)
    assert set(files) == {"table", "kpis_json", "soc_png", "ramps_png", "kpis_png"}
    for key in ("soc_png", "ramps_png", "kpis_png"):
        assert files[key].read_bytes()[:8] == PNG_MAGIC, key
    assert files["table"].read_text().startswith("KPI [%]")
    no_plots = report.write_report(fake_results(n=500), tmp_path / "np", plots=False)
    assert set(no_plots) == {"table", "kpis_json"}


def test_ramp_plot_without_ramp_strategies(tmp_path: Path) -> None:
    only_scm = {"scm": fake_results(n=500)["scm"]}
    assert report.plot_ramps(only_scm, tmp_path / "r.png").read_bytes()[:8] == PNG_MAGIC
    assert report.plot_ramps(fake_results(n=5000), tmp_path / "z.png", span_utc=(T0, T0 + 3600)).exists()


def test_plotting_300k_points(tmp_path: Path) -> None:
    results = fake_results(n=300_000)
    for plot, name in ((report.plot_soc, "soc.png"), (report.plot_ramps, "ramps.png"),
                       (report.plot_kpis, "kpis.png")):  # fmt: skip
        assert plot(results, tmp_path / name).read_bytes()[:8] == PNG_MAGIC


def test_the_worst_ramp_events_are_the_largest_pv_changes_over_a_minute() -> None:
    t = T0 + DT * np.arange(20_000)
    pv = np.full(t.size, 3000.0)
    pv[5000:] -= 2500.0  # the largest: -2500 W at 5000
    pv[12_000:] += 1000.0  # +1000 W at 12000
    pv[12_010:] += 900.0  # 10 samples later: the same event, not a second one
    pv[17_000:] += 400.0
    events = report.worst_ramp_events(t, pv, count=3)
    assert events == [t[5000], t[12_010], t[17_000]]
    assert report.worst_ramp_events(t, np.full(t.size, 100.0)) == []


def test_downsample_minmax_keeps_extremes_in_order() -> None:
    x = np.arange(100_000, dtype=np.float64)
    y = np.sin(x / 1000.0)
    y[12345] = 5.0
    y[54321] = -5.0
    y[70000:70500] = np.nan
    xs, ys = report.downsample_minmax(x, y, 1000)
    assert xs.size <= 1000
    assert np.all(np.diff(xs) >= 0)
    assert np.nanmax(ys) == 5.0 and np.nanmin(ys) == -5.0
    _, short_y = report.downsample_minmax(x[:10], y[:10], 1000)
    np.testing.assert_array_equal(short_y, y[:10])


def test_paper_table4_satisfies_the_identities_docs_rely_on() -> None:
    for name, col in report.PAPER_TABLE4.items():
        assert col["GRF"] == pytest.approx(col["FGU"] + col["TGU"], abs=0.06), name
        assert col["EG"] == pytest.approx(100 * col["FGU"] / col["GRF"], abs=0.15), name
        assert col["BCR"] == pytest.approx(100 * col["FBU"] / (col["FBU"] + col["TBU"]), abs=0.06), name


# --- ramp study -------------------------------------------------------------------------------------------


def test_ramp_study_writes_json_and_pngs(tmp_path: Path) -> None:
    t, pv = pv_profile(2 * 43200, seed=4)
    study = ramp_study.run_ramp_study(t, pv, DT, PN, 10.0, tmp_path)
    doc = json.loads((tmp_path / "ramp_study.json").read_text(), parse_constant=_reject)
    assert doc["fig4b"]["definition"] == "paper"
    counts = {row["window_s"]: row["violations"] for row in doc["fig4b"]["counts"]}
    assert list(counts) == [2.0, 10.0, 20.0, 60.0, 300.0, 900.0]
    assert counts[2.0] == ramps.count_violations(pv, DT, PN, 10.0) > 0
    assert counts[900.0] == 0
    shares = doc["table1"]["shares"]
    assert set(shares) == set(ramp_study.PAPER_TABLE1)
    assert shares["< 5"] + shares[">= 5"] == pytest.approx(1.0)
    assert shares[">= 10"] >= shares["> 10"] >= shares[">= 50"]
    assert doc["table1"]["definition"] == "interval-average" and doc["table1"]["window_s"] == 60.0
    assert doc["table1"]["ramps"] == 2 * 1440 - 1  # two days of 1-min intervals
    assert doc["paper"]["fig4b_counts"]["900"] == 0
    for name in ("averaged_series.png", "averaging_counts.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    text = ramp_study.format_ramp_study(study)
    assert "Table 1" in text and "Fig. 4(b)" in text and "5716" in text


def test_ramp_distribution_by_hand() -> None:
    # 1-min averages 0, 0, 674 (10 %/min), 674, 3370 (40 %), 0 (-50 %): five ramps
    minutes = [0.0, 0.0, 674.0, 674.0, 3370.0, 0.0]
    pv = np.repeat(minutes, 30)
    d = ramp_study.ramp_rate_distribution(pv, DT, PN)
    assert d["ramps"] == 5
    s = d["shares"]
    assert s["< 5"] == pytest.approx(2 / 5)  # 0 -> 0 and 674 -> 674
    assert s[">= 10"] == pytest.approx(3 / 5)
    assert s["> 10"] == pytest.approx(2 / 5)
    assert s[">= 50"] == pytest.approx(1 / 5)
    assert d["ramps_daylight"] == 4  # the 0 -> 0 pair is night
    sliding = ramp_study.ramp_rate_distribution(pv, DT, PN, definition="sliding-window")
    assert sliding["definition"] == "sliding-window" and sliding["ramps"] == pv.size - 30


def test_averaging_counts_skips_windows_off_the_step() -> None:
    _, pv = pv_profile(3000)
    rows = ramp_study.averaging_counts(pv, 4.0, PN, 10.0, windows_s=(10.0, 20.0))
    assert rows[0]["window_s"] == 4.0 and rows[0]["samples"] == 1
    assert rows[1]["violations"] is None and "skipped" in rows[1]
    assert rows[2]["samples"] == 5


def test_meta_merges_kpi_meta_and_run_meta(tmp_path: Path) -> None:
    results = fake_results(n=1000)
    results["scm"].kpis["meta"] = {"soc_end": 0.31, "pv_source": "overridden"}
    doc = report.kpis_document(results)
    assert doc["scm"]["meta"]["soc_end"] == 0.31
    assert doc["scm"]["meta"]["pv_source"] == "synthetic"  # the run's metadata wins
    assert "meta" not in doc


def test_write_plots_and_table_alias(tmp_path: Path) -> None:
    results = fake_results(n=2000)
    files = report.write_plots(results, tmp_path, nameplate_w=PN)
    assert set(files) == {"soc_png", "ramps_png", "kpis_png"}
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in files.values())
    assert report.format_table(results) == report.format_kpi_table(results)


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_write_timeseries(tmp_path: Path, fmt: str) -> None:
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    r = fake_results(n=500)["scm-rr"]
    path = report.write_timeseries(r, tmp_path / f"ts.{fmt}", fmt)
    table = pq.read_table(path) if fmt == "parquet" else pcsv.read_csv(path)
    assert table.column_names == list(report.TIMESERIES_COLUMNS)
    assert table.num_rows == 500
    np.testing.assert_allclose(table.column("battery_w").to_numpy(), r.battery_w)
    assert table.column("ramp_controlled").to_numpy().sum() == r.ramp_controlled.sum()
    with pytest.raises(ValueError):
        report.write_timeseries(r, tmp_path / "ts.xlsx", "xlsx")


def test_timeseries_in_chunks_is_compact_and_equals_one_write(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    r = fake_results(n=5000)["scm-rr"]
    columns = {name: getattr(r, name) for name in report.TIMESERIES_COLUMNS}
    whole = report.write_timeseries(r, tmp_path / "whole.parquet")
    file = report.TimeseriesFile(tmp_path / "chunks.parquet")
    writer = report.WriterThread(depth=2)
    for a in range(0, 5000, 1234):
        writer.put(file, file.table({k: np.asarray(v)[a : a + 1234] for k, v in columns.items()}))
    writer.close()
    file.close()
    got, want = pq.read_table(file.path), pq.read_table(whole)
    assert got.equals(want)
    assert pq.ParquetFile(file.path).metadata.num_row_groups == 5
    types = {f.name: str(f.type) for f in got.schema}
    assert types["t_utc"] == "double" and types["pv_w"] == "float" and types["soc"] == "float"
    assert types["mode"] == "int8" and types["ramp_violation"] == "bool"
    assert pq.ParquetFile(file.path).metadata.row_group(0).column(1).compression == "ZSTD"
    np.testing.assert_array_equal(got.column("t_utc").to_numpy(), r.t_utc)  # the instants exact
    np.testing.assert_allclose(got.column("battery_w").to_numpy(), r.battery_w, rtol=1e-7, atol=1e-3)


def test_timeseries_column_subset_and_resampled_view() -> None:
    from simulator.report import timeseries

    assert timeseries.check_columns(["soc", "pv_w"]) == ("t_utc", "pv_w", "soc")
    with pytest.raises(ValueError, match="unknown time-series column 'x'"):
        timeseries.check_columns(["soc", "x"])
    t = T0 + DT * np.arange(7)
    view = timeseries.resampled(
        {"t_utc": t, "pv_w": np.arange(7.0), "mode": np.array([0, 1, 1, 2, 2, 2, 3], dtype=np.int8),
         "ramp_violation": np.array([0, 0, 1, 0, 0, 0, 0], dtype=bool)},
        3,
    )  # fmt: skip
    np.testing.assert_array_equal(view["t_utc"], t[[0, 3, 6]])
    np.testing.assert_array_equal(view["pv_w"], [1.0, 4.0, 6.0])
    np.testing.assert_array_equal(view["mode"], [1, 2, 3])
    np.testing.assert_array_equal(view["ramp_violation"], [True, False, False])


def test_writer_thread_reports_the_error_of_a_write(tmp_path: Path) -> None:
    file = report.TimeseriesFile(tmp_path / "a.parquet")
    bad = report.TimeseriesFile(tmp_path / "b.parquet", columns=["pv_w"])
    writer = report.WriterThread()
    r = fake_results(n=100)["scm"]
    writer.put(bad, file.table({name: getattr(r, name) for name in file.columns}))  # the wrong schema
    with pytest.raises(ValueError):
        writer.close()


def test_event_finder_over_chunks_picks_the_whole_series_events() -> None:
    from simulator.report.daily import EventFinder
    from simulator.report.plots import worst_ramp_events

    t, pv = pv_profile(200_000, seed=3)
    want = worst_ramp_events(t, pv, count=4)
    for size in (997, 43_200, 200_000):
        finder = EventFinder(DT, count=4)
        for a in range(0, len(t), size):
            finder.add(t[a : a + size], pv[a : a + size])
        assert finder.events() == want


def test_daily_aggregates_add_up_to_the_period() -> None:
    from simulator.report import daily

    r = fake_results(n=3 * 43_200 + 5000)["scm-rr"]
    hours = daily.local_hours(r.t_utc, "Europe/Lisbon")
    first = int(hours[0])
    acc = kpi.EnergyAccumulator(DT)
    soc = daily.SocRange()
    for a in range(0, len(r.t_utc), 10_000):
        s = slice(a, a + 10_000)
        acc.add(r.pv_w[s], r.load_w[s], r.battery_w[s], bucket=hours[s] // 24 - first // 24)
        soc.add(r.soc[s], hours[s] - first)
    counts = np.zeros((int(hours[-1]) - first + 1, len(ramps.COUNT_FIELDS)), dtype=np.int64)
    d = daily.daily(first, acc.bucket_energies_wh(), counts, soc, int(hours[-1]) - first + 1)
    assert len(d.days) == 4
    whole = kpi.energy_flows(r.pv_w, r.load_w, r.battery_w, DT)
    assert d.flow("pv_to_load").sum() == pytest.approx(whole.flows_wh["pv_to_load"], rel=1e-12)
    assert np.nanmin(d.soc_min) == r.soc.min() and np.nanmax(d.soc_max) == r.soc.max()


@pytest.mark.parametrize(
    ("first", "last"),
    [("2019-01-01", "2019-01-11"), ("2019-01-01", "2019-01-19"), ("2019-01-01", "2019-02-28"),
     ("2019-01-01", "2019-12-31"), ("2019-03-15", "2020-09-30"), ("2019-01-01", "2028-12-31"),
     ("1990-06-01", "2049-12-31")],
)  # fmt: skip
def test_the_day_ticks_of_a_long_plot_are_few_and_inside_the_period(first: str, last: str) -> None:
    from simulator.report.plots import day_ticks

    lo, hi = np.datetime64(first, "D"), np.datetime64(last, "D")
    ticks, labels = day_ticks(lo, hi)
    assert 1 <= len(ticks) <= 13 and len(labels) == len(ticks)
    assert (ticks >= lo).all() and (ticks <= hi + np.timedelta64(1, "D")).all()
    assert (np.diff(ticks) > np.timedelta64(0, "D")).all()
    span_days = int((hi - lo).astype(np.int64))
    if span_days > 62:  # months or years: each tick the first of its month, named by it
        assert all(
            str(t)[8:] == "01" and str(t).startswith(label) for t, label in zip(ticks, labels, strict=True)
        )
    if 400 < span_days <= 3 * 366:  # calendar quarters
        assert {str(t)[5:7] for t in ticks} <= {"01", "04", "07", "10"}
