"""Parameter sweeps: `vrfb-ems sweep SWEEP.yaml --out DIR`.

A sweep file names what every case shares (``base``) and what varies: ``grid``, whose cartesian product
is taken, and/or ``cases``, an explicit list; each case is ``base`` with its own values over it.
Parameters are the inputs of `vrfb-ems simulate` (`INPUT_KEYS`: strategy, the site configuration file,
the profile files and their columns, the weather, the period, the battery response, the ramp definition)
and any field of the configuration by its dotted path (``battery.capacity_wh``,
``setpoints.ramp_control.soc_reserve``, ``setpoints.ramp_limit_pct_per_min``, ...). File names are
relative to the sweep file. Example: config/examples/sweep-payerne.yaml.

Each case is one streamed simulation of one strategy (`simulator.stream`, no time series, no plots),
run in a process of a local pool (`run_local`) or on a Dask distributed cluster (`run_dask`). Its KPIs,
or its error, are saved as ``DIR/cases/<id>.json`` the moment it completes (the id is a digest of its
parameters), so a rerun after an interruption runs only the cases without a file. At the end the rows
of all the cases, in the sweep's order, make ``results.parquet`` and ``results.csv``, and the KPIs are
plotted against each swept parameter (``sweep-<parameter>.png``).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from config.loader import NotRegularFile, file_kind, read_regular_file
from controller.errors import UserError, one_line

INPUT_KEYS = ("strategy", "config", "pv", "pv_column", "pv_kind", "pv_nameplate_w", "load", "load_column",
              "annual_load_kwh", "weather", "start", "end", "response", "ramp_definition")  # fmt: skip
FILE_KEYS = frozenset({"config", "pv", "load", "weather"})
CONFIG_SECTIONS = ("site", "battery", "setpoints", "plant")
KPI_COLUMNS = ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU", "CRR", "CRR_commanded")
RAMP_COLUMNS = ("original", "controlled", "grid_violations", "output_violations", "infeasible", "commanded")
MAX_CASES = 100_000
MAX_FILE_BYTES = 1 << 20


class SweepError(UserError):
    """A sweep file that cannot be run (one line, exit 2)."""


@dataclass(frozen=True)
class Case:
    """One case: its place in the sweep, its parameters (as written) and what it runs."""

    index: int
    params: dict[str, Any]  # the swept parameters' values, for the results row
    spec: dict[str, Any]  # base + params, file names resolved

    @property
    def id(self) -> str:
        text = json.dumps(self.spec, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Sweep:
    path: Path
    swept: tuple[str, ...]  # the parameters that vary, in the file's order
    cases: tuple[Case, ...]


# --- the sweep file ---------------------------------------------------------------------------------


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file; SweepError naming the first problem."""
    import yaml

    p = Path(path)
    try:
        data = read_regular_file(p, MAX_FILE_BYTES + 1)
    except NotRegularFile as exc:
        raise SweepError(f"{p}: the sweep file is {exc.kind}, not a regular file") from None
    except OSError as exc:
        raise SweepError(f"{p}: cannot read the sweep file: {exc.strerror or exc}") from exc
    if len(data) > MAX_FILE_BYTES:
        raise SweepError(f"{p}: the sweep file is larger than {MAX_FILE_BYTES} bytes")
    try:
        tree = yaml.safe_load(data)
    except yaml.YAMLError as exc:
        raise SweepError(f"{p}: not valid YAML: {one_line(exc)}") from exc
    except (ValueError, RecursionError) as exc:
        raise SweepError(f"{p}: not valid YAML: {type(exc).__name__}") from exc
    return parse_sweep(tree, p)


def parse_sweep(tree: Any, path: Path) -> Sweep:
    where = str(path)
    if not isinstance(tree, dict):
        raise SweepError(f"{where}: a sweep file is a mapping with base, grid and/or cases")
    unknown = set(tree) - {"base", "grid", "cases"}
    if unknown:
        raise SweepError(
            f"{where}: unknown section {sorted(map(str, unknown))[0]!r} (known: base, grid, cases)"
        )
    base = tree.get("base") or {}
    grid = tree.get("grid") or {}
    listed = tree.get("cases") or []
    if not isinstance(base, dict) or not isinstance(grid, dict) or not isinstance(listed, list):
        raise SweepError(f"{where}: base and grid are mappings, cases a list of mappings")
    base = {key: _check_key(key, value, f"{where}: base") for key, value in base.items()}
    swept: list[str] = []
    checked: dict[str, list[Any]] = {}
    for key, values in grid.items():
        _check_key(key, None, f"{where}: grid")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: grid: {key} needs a non-empty list of values")
        checked[key] = [_check_key(key, value, f"{where}: grid") for value in values]
        swept.append(str(key))
    grid = checked
    entries: list[dict[str, Any]] = []
    for i, entry in enumerate(listed):
        if not isinstance(entry, dict) or not entry:
            raise SweepError(f"{where}: cases[{i}] is not a non-empty mapping of parameters")
        entries.append({key: _check_key(key, value, f"{where}: cases[{i}]") for key, value in entry.items()})
        swept += [str(key) for key in entry if key not in swept]
    listed = entries
    combos: list[dict[str, Any]] = []
    if grid:
        keys = list(grid)
        n = math.prod(len(v) for v in grid.values())
        if n + len(listed) > MAX_CASES:
            raise SweepError(f"{where}: {n + len(listed)} cases, more than {MAX_CASES}")
        combos += [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())]
    combos += [dict(entry) for entry in listed]
    if not combos:
        combos = [{}]
    folder = path.parent
    cases = []
    seen: dict[str, int] = {}
    for i, params in enumerate(combos):
        spec = {**base, **params}
        for key in FILE_KEYS & set(spec):
            if spec[key] is not None and not (key == "weather" and spec[key] == "oracle"):
                spec[key] = str((folder / str(spec[key])).resolve())
        _check_period(spec, f"{where}: case {i}")
        case = Case(i, {k: params.get(k, base.get(k)) for k in swept}, spec)
        if case.id in seen:
            raise SweepError(f"{where}: case {i} repeats case {seen[case.id]} (the same parameters)")
        seen[case.id] = i
        cases.append(case)
    return Sweep(path, tuple(swept), tuple(cases))


def _check_key(key: Any, value: Any, where: str) -> Any:
    """`value` as the case runs it (a YAML date of start/end as ISO text); SweepError naming `where` and
    `key` for a name that is not a parameter or a value that cannot be one."""
    if not isinstance(key, str):
        raise SweepError(f"{where}: parameter names are strings, got {key!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise SweepError(f"{where}: {key}: {value!r} is not a finite number")
    if key in INPUT_KEYS:
        if key in ("start", "end") and isinstance(value, dt.date):  # an unquoted YAML date or datetime
            return value.isoformat()
        if (value is not None and not isinstance(value, str | int | float)) or isinstance(value, bool):
            kind = type(value).__name__
            raise SweepError(
                f"{where}: {key} takes a single text or number, got a {kind}: {one_line(value, 60)}"
            )
        if value is not None:
            _check_input(key, value, where)
        return value
    parts = key.split(".")
    if parts[0] not in CONFIG_SECTIONS or len(parts) < 2:
        raise SweepError(
            f"{where}: unknown parameter {key!r} (an input: {', '.join(INPUT_KEYS)}; or a configuration "
            f"field such as battery.capacity_wh, under {', '.join(CONFIG_SECTIONS)})"
        )
    from config.schema import Config

    model: Any = Config
    for part in parts:
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            raise SweepError(f"{where}: {key!r} is not a field of the configuration ({part!r} unknown)")
        model = fields[part].annotation
    if isinstance(value, dict | list):
        raise SweepError(f"{where}: {key} takes a single value, got {one_line(value, 60)}")
    return value


# --- one case ---------------------------------------------------------------------------------------


CHOICES = {"pv_kind": ("power", "irradiance"), "response": ("lagged", "ideal"),
           "ramp_definition": ("paper", "sliding-window", "interval-average")}  # fmt: skip
POSITIVE = ("pv_nameplate_w", "annual_load_kwh")


def _check_input(key: str, value: str | int | float, where: str) -> None:
    """What `simulate` checks of its options, checked of a sweep's value, named by the sweep key."""
    from config import Strategy
    from controller.timeutil import parse_instant

    if key == "strategy":
        known = [s.value for s in Strategy]
        if str(value) not in known:
            raise SweepError(
                f"{where}: strategy: unknown strategy {one_line(repr(value), 40)} (a case runs one of "
                f"{', '.join(known)})"
            )
    elif key in ("start", "end"):
        try:
            parse_instant(str(value), key)
        except ValueError as exc:
            raise SweepError(f"{where}: {exc}") from None
    elif key in CHOICES and value not in CHOICES[key]:
        raise SweepError(
            f"{where}: {key}: {one_line(repr(value), 40)} is not one of {', '.join(CHOICES[key])}"
        )
    elif key in POSITIVE and (isinstance(value, str) or not value > 0):
        raise SweepError(f"{where}: {key}: {one_line(repr(value), 40)} is not a positive number")


def _check_period(spec: Mapping[str, Any], where: str) -> None:
    from controller.timeutil import parse_instant

    if spec.get("start") is not None and spec.get("end") is not None:
        start, end = parse_instant(str(spec["start"]), "start"), parse_instant(str(spec["end"]), "end")
        if start >= end:
            raise SweepError(f"{where}: start {spec['start']} is not before end {spec['end']}")


def check_shared_inputs(sweep: Sweep) -> None:
    """The inputs every case shares (the same configuration file, PV, load or weather file in all of
    them), read far enough to know each can be used: SweepError naming the key, before anything runs.
    A file that only some cases name is left to those cases (each fails on its own)."""
    from config import ConfigError, load_config
    from simulator.profiles import ProfileError
    from simulator.profiles.csv_reader import read_layout
    from simulator.profiles.weather import read_weather_file

    where = str(sweep.path)
    for key in ("config", "pv", "load", "weather"):
        values = {c.spec.get(key) for c in sweep.cases}
        for name in sorted(str(v) for v in values - {None, "oracle"}):  # a named pipe would hang a reader
            try:
                kind = file_kind(os.stat(name).st_mode)
            except OSError:
                continue  # missing: the cases that name it fail with their error (or below, if all do)
            if kind != "a regular file":
                raise SweepError(f"{where}: {key}: {name} is {kind}, not a regular file")
        if len(values) != 1 or None in values or "oracle" in values:
            continue
        value = str(next(iter(values)))
        try:
            if key == "config":
                load_config(value)
            elif key == "weather":
                read_weather_file(value)
            else:
                read_layout(value)
        except (ConfigError, ProfileError, OSError, ValueError) as exc:
            raise SweepError(f"{where}: {key} (every case): {one_line(exc)}") from None


def case_config(spec: Mapping[str, Any]) -> Any:
    """The configuration of a case: its file (or the defaults) with the case's dotted fields set over it,
    validated again."""
    from config import Config, load_config

    cfg = load_config(spec.get("config"))
    overrides = {k: v for k, v in spec.items() if k not in INPUT_KEYS}
    if not overrides:
        return cfg
    tree = cfg.model_dump()
    for key, value in overrides.items():
        node = tree
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value
    from pydantic import ValidationError

    try:
        return Config.model_validate(tree)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(x) for x in first["loc"])
        raise ValueError(f"{field}: {first['msg']}") from None


def run_case(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Simulate one case; its results row (KPIs, energies, ramp counts) or its error. Never raises for a
    case's own fault: a sweep goes on past a failed case."""
    t0 = time.perf_counter()
    try:
        row: dict[str, Any] = {"status": "ok", "error": ""}
        row.update(_simulate_case(spec))
    except Exception as exc:  # recorded with the case: the others go on
        row = {"status": "failed", "error": f"{type(exc).__name__}: {one_line(exc)}"}
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def _simulate_case(spec: Mapping[str, Any]) -> dict[str, Any]:
    from controller.ramps import DEFAULT_DEFINITION, grid_columns
    from simulator.engine import Response
    from simulator.profiles import demo_weather_path
    from simulator.runs import cases, file_forecast, open_inputs, parse_strategies
    from simulator.stream import Outputs, simulate_streaming

    cfg = case_config(spec)
    strategies = parse_strategies(str(spec.get("strategy", "scm-rr-wf")))
    if len(strategies) != 1:
        raise ValueError("a case runs one strategy; sweep strategy instead")

    def text(key: str) -> str | None:
        return None if spec.get(key) is None else str(spec[key])

    def number(key: str) -> float | None:
        return None if spec.get(key) is None else float(spec[key])

    cfg, source = open_inputs(
        None, pv=text("pv"), pv_column=text("pv_column"), pv_kind=str(spec.get("pv_kind", "power")),  # type: ignore[arg-type]
        pv_nameplate_w=number("pv_nameplate_w"), load=text("load"), load_column=text("load_column"),
        annual_load_kwh=number("annual_load_kwh"), start=text("start"), end=text("end"), config=cfg,
    )  # fmt: skip
    with source:
        weather = text("weather")
        if weather is None and spec.get("pv") is None:
            weather = str(demo_weather_path())
        forecast = None if weather in (None, "oracle") else file_forecast(weather, cfg)
        response = Response.for_site(cfg, str(spec.get("response", "lagged")))
        runs = cases(strategies, [cfg.setpoints.ramp_control.method], cfg)
        streamed = simulate_streaming(
            source, runs, forecast, None, config=cfg, response=response,
            definition=str(spec.get("ramp_definition", DEFAULT_DEFINITION)),
            outputs=Outputs(timeseries="none", plots=False), threads=1,  # the sweep runs cases side by side
        )  # fmt: skip
    (entry,) = streamed.runs.values()
    k = entry.kpis
    row: dict[str, Any] = {name: k.get(name) for name in KPI_COLUMNS}
    energy = k.get("energy_wh") or {}
    for name in ("E_load", "E_pv", "E_from_grid", "E_to_grid", "E_to_battery", "E_from_battery"):
        wh = energy.get(name)
        row[f"{name}_kwh"] = None if wh is None else wh / 1000.0
    counts = k.get("ramps") or {}
    row.update({f"ramps_{n}": counts.get(n) for n in RAMP_COLUMNS})
    row.update(grid_columns(counts))
    row["soc_end"] = k["meta"]["soc_end"]
    row["steps"] = streamed.steps
    row["engine_s"] = round(entry.engine_s, 3)
    return row


# --- running the cases ------------------------------------------------------------------------------


class CaseStore:
    """The cases' results, one JSON file a case in ``DIR/cases``, written whole or not at all."""

    def __init__(self, out_dir: Path) -> None:
        self.folder = out_dir / "cases"
        self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, case: Case) -> Path:
        return self.folder / f"{case.id}.json"

    def done(self, case: Case) -> dict[str, Any] | None:
        try:
            got = json.loads(self.path(case).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return got if isinstance(got, dict) and "row" in got else None

    def save(self, case: Case, row: Mapping[str, Any]) -> None:
        doc = {"index": case.index, "params": case.params, "spec": case.spec, "row": dict(row)}
        tmp = self.path(case).with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(doc, default=str, allow_nan=False, indent=1) + "\n", encoding="utf-8")
        os.replace(tmp, self.path(case))


PRELOAD = ["numpy", "pandas", "pvlib", "pyarrow", "simulator.sweep", "simulator.stream", "simulator.runs"]
"""Imported once by the fork server the local workers fork from."""

Runner = Callable[[Sequence[Case]], Iterator[tuple[Case, dict[str, Any]]]]


def run_local(workers: int) -> Runner:
    """Cases on a pool of `workers` local processes. Where the platform has it, they are forked from a
    fork server that imported the simulation stack once (a worker then starts in milliseconds, not the
    seconds of its imports); elsewhere they are spawned. Nothing of the caller's state is inherited."""

    def run(cases: Sequence[Case]) -> Iterator[tuple[Case, dict[str, Any]]]:
        import concurrent.futures as cf
        import multiprocessing

        if "forkserver" in multiprocessing.get_all_start_methods():
            context: Any = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(PRELOAD)
        else:
            context = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(run_case, c.spec): c for c in cases}
            try:
                for fut in cf.as_completed(futures):
                    yield futures[fut], _result(fut)
            finally:
                for fut in futures:
                    fut.cancel()

    return run


SCHEDULER_TIMEOUT_S = 30.0
"""Default deadline for reaching the Dask scheduler and hearing it answer (``--scheduler-timeout``)."""


def run_dask(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> Runner:
    """Cases on the Dask distributed cluster whose scheduler is at `address` (its workers need this
    project installed, and the profile files at the same paths). Within `timeout_s` the scheduler must
    accept the connection and answer as a Dask scheduler, else UserError naming the address (exit 2)."""

    def run(cases: Sequence[Case]) -> Iterator[tuple[Case, dict[str, Any]]]:
        import importlib

        try:
            distributed: Any = importlib.import_module("distributed")  # untyped: used as Any
        except ImportError as exc:
            raise UserError("--scheduler needs Dask distributed: pip install 'vrfb-ems[sim]'") from exc
        deadline = time.monotonic() + timeout_s
        try:  # a Client of an address that does not answer would wait forever, and complain at exit
            _probe_scheduler(distributed, address, timeout_s)
            client = distributed.Client(
                address, timeout=max(1.0, deadline - time.monotonic()), set_as_default=False
            )
        except Exception as exc:  # whatever the far end did
            if isinstance(exc, TimeoutError) and not str(exc):
                why = f"no answer within {timeout_s:g} s"
            elif isinstance(exc, MemoryError):  # an HTTP answer read as Dask's frame header
                why = "what it answered is not Dask's protocol"
            else:
                why = f"{type(exc).__name__}: {one_line(exc, 120)}"
            raise UserError(
                f"--scheduler: cannot reach the Dask scheduler at {one_line(address, 80)}: {why}"
            ) from None
        try:
            with client.as_current():
                futures = {client.submit(run_case, c.spec, key=f"vrfb-case-{c.id}", pure=False): c
                           for c in cases}  # fmt: skip
                for fut in distributed.as_completed(list(futures)):
                    yield futures[fut], _result(fut)
        finally:
            client.close()

    return run


def _probe_scheduler(distributed: Any, address: str, timeout_s: float) -> None:
    """Connect to `address` and ask who it is, all within `timeout_s`, on a loop of our own; raises
    whatever went wrong (TimeoutError for silence), ValueError when the answer is not a scheduler's."""
    import asyncio

    async def probe() -> None:
        comm = await distributed.comm.connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity", "reply": True})
            reply = await comm.read()
        finally:
            comm.abort()
        if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
            kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
            raise ValueError(f"it answered, but not as a Dask scheduler ({one_line(kind, 40)})")

    async def bounded() -> None:
        await asyncio.wait_for(probe(), timeout_s)

    asyncio.run(bounded())


def _result(fut: Any) -> dict[str, Any]:
    """A finished case's row; a worker that died or a task that could not run is the case's error."""
    try:
        row = fut.result()
    except Exception as exc:
        return {"status": "failed", "error": f"{type(exc).__name__}: {one_line(exc)}", "wall_s": None}
    return dict(row)


@dataclass
class SweepOutcome:
    total: int
    skipped: int
    ran: int
    failed: int
    files: dict[str, Path]
    wall_s: float
    not_ok: int = 0  # the cases of the table without results (failed now or in an earlier run)


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    runner: Runner,
    *,
    retry_failed: bool = False,
    plots: bool = True,
    progress: Any = None,
) -> SweepOutcome:
    """Run the cases without a result in `out_dir` (all of them the first time), then write the table."""
    out = Path(out_dir)
    store = CaseStore(out)
    pending = []
    for case in sweep.cases:
        got = store.done(case)
        if got is None or (retry_failed and got["row"].get("status") != "ok"):
            pending.append(case)
    t0 = time.perf_counter()
    failed = 0
    from simulator.progress import Progress

    display = Progress() if progress is None else progress
    with display.phase("sweep", len(pending), "case") as bar:
        if pending:
            for case, row in runner(pending):
                store.save(case, row)
                failed += row.get("status") != "ok"
                bar.update(1)
    wall = time.perf_counter() - t0
    rows = table_rows(sweep, store)
    files = write_table(rows, out)
    if plots:
        files.update(plot_sweep(sweep, rows, out))
    not_ok = sum(r.get("status") != "ok" for r in rows)
    skipped = len(sweep.cases) - len(pending)
    return SweepOutcome(len(sweep.cases), skipped, len(pending), failed, files, wall, not_ok)


def table_rows(sweep: Sweep, store: CaseStore) -> list[dict[str, Any]]:
    """One row a case, in the sweep's order: case, id, the swept parameters, status, error, results."""
    rows = []
    for case in sweep.cases:
        got = store.done(case)
        result = got["row"] if got else {"status": "missing", "error": "not run"}
        rows.append({"case": case.index, "id": case.id, **{k: case.params.get(k) for k in sweep.swept},
                     **result})  # fmt: skip
    return rows


def write_table(rows: Sequence[Mapping[str, Any]], out: Path) -> dict[str, Path]:
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    names: list[str] = []
    for row in rows:
        names += [k for k in row if k not in names]
    columns = {}
    for name in names:
        values = [row.get(name) for row in rows]
        kinds = {type(v) for v in values if v is not None}
        if kinds and kinds <= {int, float} and float in kinds:
            values = [None if v is None else float(v) for v in values]
        elif len(kinds) > 1:  # a parameter given as a number in one case and a word in another
            values = [None if v is None else str(v) for v in values]
        columns[name] = pa.array(values)
    table = pa.table(columns)
    pq.write_table(table, out / "results.parquet", compression="zstd")
    pcsv.write_csv(table, out / "results.csv")
    return {"results_parquet": out / "results.parquet", "results_csv": out / "results.csv"}


PLOTTED = (("CRR", "outcome CRR [%]"), ("SCR", "SCR [%]"), ("SSR", "SSR [%]"))


def plot_sweep(sweep: Sweep, rows: Sequence[Mapping[str, Any]], out: Path) -> dict[str, Path]:
    """For each swept parameter with several values: CRR, SCR and SSR against it, a line for each value
    of the next swept parameter, the others at their first value."""
    from simulator.report.plots import new_figure, save_figure

    ok = [r for r in rows if r.get("status") == "ok"]
    files: dict[str, Path] = {}
    for i, x_name in enumerate(sweep.swept):
        xs = _distinct(r.get(x_name) for r in ok)
        if len(xs) < 2:
            continue
        others = [n for n in sweep.swept if n != x_name]
        series = next((n for n in others if len(_distinct(r.get(n) for r in ok)) > 1), None)
        fixed = {n: _most_common([r.get(n) for r in ok]) for n in others if n != series}
        chosen = [r for r in ok if all(r.get(n) == v for n, v in fixed.items())]
        numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs)
        fig = new_figure(4.2 * len(PLOTTED), 3.6)
        axes = fig.subplots(1, len(PLOTTED), squeeze=False)[0]
        groups = _distinct(r.get(series) for r in chosen) if series else [None]
        for ax, (kpi_name, label) in zip(axes, PLOTTED, strict=True):
            for g in groups:
                mine = [r for r in chosen if series is None or r.get(series) == g]
                pts = sorted(((r.get(x_name), r.get(kpi_name)) for r in mine), key=lambda p: xs.index(p[0]))
                xv = [p[0] if numeric else xs.index(p[0]) for p in pts]
                yv = [math.nan if p[1] is None else 100.0 * float(p[1]) for p in pts]
                ax.plot(xv, yv, marker="o", label=None if series is None else f"{series} = {g}")
            if not numeric:
                ax.set_xticks(range(len(xs)), [str(x) for x in xs], rotation=20, fontsize="small")
            elif len(xs) <= 12:
                ax.set_xticks(xs, [f"{x:g}" for x in xs], fontsize="small")
            ax.set_xlabel(x_name)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        if series is not None:
            axes[0].legend(fontsize="x-small")
        if fixed:
            fig.suptitle(", ".join(f"{n} = {v}" for n, v in fixed.items()), fontsize="small")
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in x_name)
        files[f"sweep_{i}"] = save_figure(fig, out / f"sweep-{safe}.png")
    return files


def _distinct(values: Iterable[Any]) -> list[Any]:
    """The values once each, sorted when they compare (None last), else in their order."""
    out: list[Any] = []
    for v in values:
        if v not in out:
            out.append(v)
    try:
        return sorted(out, key=lambda v: (v is None, 0 if v is None else v))
    except TypeError:
        return out


def _most_common(values: Sequence[Any]) -> Any:
    """The value most cases have (the first of those in sweep order on a tie)."""
    distinct = [v for i, v in enumerate(values) if v not in values[:i]]
    return max(distinct, key=values.count)
