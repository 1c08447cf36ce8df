"""`vrfb-ems sweep`: the sweep file, one row a case on a local pool or a Dask cluster with the same
results, a failed case recorded while the others go on, and an interrupted sweep resumed."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from controller.cli import main
from simulator import sweep

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

ROOT = Path(__file__).resolve().parents[1]
DAY = {"start": "2018-01-02T00:00:00+00:00", "end": "2018-01-03T00:00:00+00:00"}
PARAMS = ("battery.capacity_wh", "setpoints.ramp_control.soc_reserve", "strategy", "pv")


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _small_sweep(tmp_path: Path) -> Path:
    return _write(
        tmp_path / "sweep.yaml",
        f"""
base: {{start: "{DAY["start"]}", end: "{DAY["end"]}", strategy: scm-rr}}
grid:
  battery.capacity_wh: [20000, 66500]
  setpoints.ramp_control.soc_reserve: [0.05, 0.15]
cases:
  - {{strategy: scm}}
  - {{pv: missing.csv}}
""",
    )


def _rows(out: Path) -> list[dict[str, object]]:
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "results.parquet").to_pylist()
    for row in rows:  # the figures of the run, not of the case
        row.pop("wall_s")
        row.pop("engine_s")
    return rows


def test_the_sweep_file_gives_the_product_then_the_listed_cases(tmp_path: Path) -> None:
    plan = sweep.load_sweep(_small_sweep(tmp_path))
    assert plan.swept == ("battery.capacity_wh", "setpoints.ramp_control.soc_reserve", "strategy", "pv")
    assert len(plan.cases) == 6
    assert plan.cases[1].params == {"battery.capacity_wh": 20000, "setpoints.ramp_control.soc_reserve": 0.15,
                                    "strategy": "scm-rr", "pv": None}  # fmt: skip
    assert plan.cases[5].spec["pv"] == str(tmp_path / "missing.csv")
    assert len({c.id for c in plan.cases}) == 6


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("grid: {battery.capacity: [1, 2]}", "'battery.capacity' is not a field of the configuration"),
        ("grid: {colour: [1]}", "unknown parameter 'colour'"),
        ("grid: {battery.capacity_wh: []}", "needs a non-empty list"),
        ("cases: [{strategy: scm}, {strategy: scm}]", "case 1 repeats case 0"),
        ("base: [1]", "base and grid are mappings"),
        ("gird: {}", "unknown section 'gird'"),
        ("grid: {a: [1", "not valid YAML"),
        ("cases: [{annual_load_kwh: .nan}]", "cases[0]: annual_load_kwh: nan is not a finite number"),
        (
            "cases: [{strategy: scm}, {battery.capacity_wh: .nan}]",
            "cases[1]: battery.capacity_wh: nan is not",
        ),
        (
            "grid: {setpoints.ramp_limit_pct_per_min: [5, .inf]}",
            "ramp_limit_pct_per_min: inf is not a finite",
        ),
        ("base: {pv: 2018-01-03}", "pv takes a single text or number, got a date: 2018-01-03"),
    ],
)
def test_a_bad_sweep_file_is_one_line_and_exit_2(
    text: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path / "bad.yaml", text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_sweep_file_that_is_not_a_regular_file_is_refused_at_once(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "sweep.yaml"
    if kind == "fifo":
        os.mkfifo(path)  # no writer: reading it would wait forever
    else:
        path.mkdir()
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    name = "a named pipe" if kind == "fifo" else "a directory"
    assert f"{path}: the sweep file is {name}, not a regular file" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("key", ["config", "pv"])
def test_an_input_file_that_is_a_named_pipe_is_refused_before_any_case_opens_it(
    key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    os.mkfifo(tmp_path / "pipe")  # no writer: a case opening it would wait forever
    path = _write(tmp_path / "s.yaml", f"cases: [{{strategy: scm}}, {{{key}: pipe}}]")
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{key}: {tmp_path / 'pipe'} is a named pipe, not a regular file" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_an_unquoted_yaml_date_of_start_and_end_is_taken_as_iso_text(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "s.yaml", "base: {start: 2018-01-03}\ngrid: {end: [2018-01-04, 2018-01-04 12:00:00+01:00]}"
    )
    plan = sweep.load_sweep(path)
    assert [c.spec["start"] for c in plan.cases] == ["2018-01-03", "2018-01-03"]
    assert [c.spec["end"] for c in plan.cases] == ["2018-01-04", "2018-01-04T12:00:00+01:00"]


def test_local_pool_and_dask_cluster_give_the_same_rows_and_record_the_failed_case(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from distributed import LocalCluster

    path = _small_sweep(tmp_path)
    assert main(["sweep", str(path), "--out", str(tmp_path / "local"), "--workers", "2"]) == 1  # one failed
    got = capsys.readouterr()
    assert "6 cases: 0 already done, 6 run on 2 processes" in got.out and ", 1 failed;" in got.out
    assert "1 of 6 cases failed" in got.err
    local = _rows(tmp_path / "local")
    assert [r["status"] for r in local] == ["ok"] * 5 + ["failed"]
    assert "ProfileError" in str(local[5]["error"]) and "missing.csv" in str(local[5]["error"])
    assert local[0]["SCR"] is not None and local[0]["ramps_original"] > 0
    causes = ("ramps_grid_delay", "ramps_grid_soc_limit", "ramps_grid_power_limit", "ramps_grid_controller")
    assert sum(local[0][c] for c in causes) == local[0]["ramps_grid_sliding_samples"]
    assert local[0]["soc_end"] != local[2]["soc_end"]  # the battery size matters
    assert (tmp_path / "local" / "results.csv").read_text().count("\n") == 7
    assert (tmp_path / "local" / "sweep-battery_capacity_wh.png").read_bytes()[:4] == b"\x89PNG"
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        rc = main(
            ["sweep", str(path), "--out", str(tmp_path / "dask"), "--scheduler", cluster.scheduler_address]
        )
    assert rc == 1
    assert _rows(tmp_path / "dask") == local


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("base: {strategy: scm, start: yesterday}", "base: start: not an ISO 8601 time: 'yesterday'"),
        ("base: {strategy: bogus}", "base: strategy: unknown strategy 'bogus'"),
        ("grid: {strategy: [scm, 'scm,scm-rr']}", "grid: strategy: unknown strategy 'scm,scm-rr'"),
        ("base: {config: nosuch.yaml}", "config (every case): "),
        ("base: {pv: /etc/passwd}", "pv (every case): /etc/passwd: only one column"),
        ("base: {weather: /etc/passwd}", "weather (every case): /etc/passwd: need the columns"),
        (
            "base: {start: '2018-01-05', end: '2018-01-03'}",
            "case 0: start 2018-01-05 is not before end 2018-01-03",
        ),
        ("cases: [{pv_nameplate_w: 0}]", "cases[0]: pv_nameplate_w: 0 is not a positive number"),
        ("cases: [{response: fast}]", "cases[0]: response: 'fast' is not one of lagged, ideal"),
    ],
)
def test_a_base_that_no_case_can_run_is_refused_before_anything_runs(
    text: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path / "bad.yaml", text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "--" not in err.split(": ", 1)[1], err
    assert not (tmp_path / "out").exists()


def test_a_sweep_whose_every_case_fails_exits_1_with_each_error_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path / "s.yaml", "base: {strategy: scm}\ngrid: {battery.soc_min: [0.8, 0.9]}")
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "2", "--no-plots"]) == 1
    got = capsys.readouterr()
    assert "2 cases: 0 already done, 2 run on 2 processes" in got.out and ", 2 failed;" in got.out
    assert got.err.strip().endswith("--retry-failed reruns them)") and "2 of 2 cases failed" in got.err
    import pyarrow.parquet as pq

    rows = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert all("soc_min" in str(r["error"]) for r in rows)
    # resumed: nothing runs again, the failures are still counted
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1", "--no-plots"]) == 1
    got = capsys.readouterr()
    assert "2 cases: 2 already done, 0 run" in got.out and "2 of 2 cases failed" in got.err


def test_no_scheduler_there_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path / "one.yaml", "base: {strategy: scm}")
    rc = main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "cannot reach the Dask scheduler" in err and "\n" not in err


def _serve(answer: bytes | None) -> tuple[int, Callable[[], None]]:
    """A real listening socket on loopback that accepts connections and, if `answer`, sends it to each
    and hangs up; else never says a word. Its port and its stop."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    stop = threading.Event()
    kept: list[socket.socket] = []

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            kept.append(conn)
            if answer is not None:
                with contextlib.suppress(OSError):
                    conn.settimeout(5)
                    conn.recv(65536)
                    conn.sendall(answer)
                    conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join(10)
        for conn in kept:
            conn.close()
        server.close()

    return server.getsockname()[1], close


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        (None, "no answer within 2 s"),
        (
            b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
            "not Dask's protocol",
        ),
        (b"", "unknown address scheme 'http'"),
        (b"", "missing port number in address 'junk'"),
    ],
    ids=["silent", "http-400", "http-url", "junk"],
)
def test_a_scheduler_that_does_not_answer_as_one_is_one_line_before_the_deadline(
    answer: bytes | None, message: str, tmp_path: Path
) -> None:
    path = _write(tmp_path / "one.yaml", "base: {strategy: scm}")
    port, close = _serve(answer)
    address = f"tcp://127.0.0.1:{port}"
    if "http" in message:
        address = f"http://127.0.0.1:{port}"
    elif "junk" in message:
        address = "junk"
    cmd = [sys.executable, "-m", "controller.cli", "sweep", str(path), "--out", str(tmp_path / "o"),
           "--scheduler", address, "--scheduler-timeout", "2"]  # fmt: skip
    try:  # a subprocess: what the interpreter prints at exit (Client.__del__) is part of the answer
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        close()
    err = done.stderr.strip()
    assert done.returncode == 2, err
    assert f"cannot reach the Dask scheduler at {address}: " in err and message in err, err
    assert "\n" not in err and len(err) < 300 and "Traceback" not in err


def test_a_killed_sweep_resumes_with_only_the_missing_cases(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(
        tmp_path / "sweep.yaml",
        """
base: {strategy: scm-rr}
grid:
  battery.capacity_wh: [20000, 30000, 40000, 50000, 60000, 66500]
""",
    )
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "controller.cli", "sweep", str(path), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while len(list((out / "cases").glob("*.json"))) < 2:
            assert proc.poll() is None, "the sweep ended before it was killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the command and its pool's worker
        proc.wait()
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "cases").glob("*.json")}
    assert 2 <= len(before) < 6 and not (out / "results.parquet").exists()
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1"]) == 0
    assert f"6 cases: {len(before)} already done, {6 - len(before)} run" in capsys.readouterr().out
    after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "cases").glob("*.json")}
    assert len(after) == 6 and all(after[name] == seen for name, seen in before.items())
    rows = _rows(out)
    assert [r["battery.capacity_wh"] for r in rows] == [20000, 30000, 40000, 50000, 60000, 66500]
    assert all(r["status"] == "ok" for r in rows)
