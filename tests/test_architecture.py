"""The rooms of the tree and what each may import (docs/architecture.md), read from the source; and the
daemon's commands in an environment without the simulation stack."""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.ipma_server import IpmaServer
from tests.test_daemon import config_doc, sunny_plant, write_yaml

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("config", "drivers", "controller", "simulator")

# room -> the rooms it may import (besides itself). A module's room is the longest prefix listed here.
ALLOWED: dict[str, set[str]] = {
    "config": set(),
    "drivers": {"config"},
    "controller": {"config"},  # the decision core, ramps, KPIs, time: pure, no I/O
    "controller.daemon": {"config", "controller", "drivers"},
    "controller.commissioning": {"config", "controller", "controller.daemon", "drivers"},  # probe, commission
    "controller.commands": {
        "config",
        "controller",
        "controller.daemon",
        "controller.cliargs",
        "controller.commissioning",
    },
    "controller.cli": {"controller", "controller.commands", "controller.cliargs"},
    "controller.cliargs": {"controller"},
    "simulator": {"config", "controller", "controller.cliargs", "controller.daemon", "drivers"},
}
# the simulator reads the daemon's telemetry (HIL compares it with the simulation); nothing else of it
SIMULATOR_MAY_USE_FROM_DAEMON = {"controller.daemon.telemetry", "controller.daemon.record"}


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `name` imports, anywhere in its body (a lazy import is a dependency too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            targets = [base, *(f"{base}.{alias.name}" for alias in node.names)]
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def room(name: str) -> str:
    return max((r for r in ALLOWED if name == r or name.startswith(r + ".")), key=len)


GRAPH = {name: imports(name, path, modules()) for name, path in modules().items()}


def test_every_room_imports_only_what_it_may() -> None:
    assert len(GRAPH) > 50 and "controller.daemon.loop" in GRAPH["controller.daemon.app"]  # the reader reads
    assert "controller.daemon.app" in GRAPH["controller.commands"]  # imports inside functions count
    wrong = sorted(
        f"{m} imports {d}"
        for m, deps in GRAPH.items()
        for d in deps
        if room(d) != room(m) and room(d) not in ALLOWED[room(m)]
    )
    assert wrong == []
    from_daemon = sorted(
        f"{m} imports {d}"
        for m, deps in GRAPH.items()
        for d in deps
        if room(m) == "simulator"
        and room(d) == "controller.daemon"
        and not any(d == k or d.startswith(k + ".") for k in SIMULATOR_MAY_USE_FROM_DAEMON)
    )
    assert from_daemon == []


def test_no_import_cycle() -> None:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert cycles == []


HEAVY = ("numba", "llvmlite", "pandas", "pvlib", "pyarrow", "matplotlib", "scipy", "tqdm")
WITHOUT_SIM_STACK = textwrap.dedent(
    f"""
    import importlib.abc, sys
    HEAVY = {HEAVY!r}

    class NotInstalled(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.split(".")[0] in HEAVY:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, NotInstalled())
    from controller.cli import main
    code = main(sys.argv[1:])
    print("loaded:", sorted(m for m in sys.modules if m.split(".")[0] in HEAVY))
    sys.exit(code)
    """
)


def without_sim_stack(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", WITHOUT_SIM_STACK, *args],
        capture_output=True, text=True, timeout=120, cwd=ROOT, check=False,
    )  # fmt: skip


async def test_the_daemon_runs_without_the_simulation_stack(tmp_path: Path, ipma_server: IpmaServer) -> None:
    import asyncio

    async with sunny_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, tmp_path / "data", ipma_server.base_url))
        for args in (("check-config", str(cfg)), ("run", "--config", str(cfg), "--clock", "stepped",
                                                  "--max-cycles", "5")):  # fmt: skip
            res = await asyncio.to_thread(without_sim_stack, *args)
            assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
            assert "loaded: []" in res.stdout
        assert plant.state.tick == 5


def test_a_simulator_command_without_the_simulation_stack_names_the_extra(tmp_path: Path) -> None:
    res = without_sim_stack("simulate", "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    [line] = res.stderr.strip().splitlines()
    assert line.startswith("vrfb-ems simulate: needs the simulation stack, not installed here (")
    assert line.endswith("): pip install 'vrfb-ems[sim]'")
    assert not (tmp_path / "out").exists()


UNDER_MDWE = textwrap.dedent(
    """
    import ctypes, sys
    PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1  # what systemd's MemoryDenyWriteExecute=yes enforces
    if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        print("no-mdwe"); sys.exit(0)
    from controller.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


async def test_the_daemon_runs_under_memory_deny_write_execute(
    tmp_path: Path, ipma_server: IpmaServer
) -> None:
    """deploy/vrfb-ems.service sets MemoryDenyWriteExecute=yes: no page of the daemon may be writable and
    executable (numba's JIT compiler could not run there; the daemon does not import it)."""
    import asyncio

    async with sunny_plant() as plant:
        cfg = write_yaml(tmp_path / "site.yaml", config_doc(plant, tmp_path / "data", ipma_server.base_url))
        cmd = [sys.executable, "-c", UNDER_MDWE, "run", "--config", str(cfg), "--clock", "stepped",
               "--max-cycles", "5"]  # fmt: skip
        res = await asyncio.to_thread(
            subprocess.run, cmd, capture_output=True, text=True, timeout=120, cwd=ROOT, check=False
        )
        if res.stdout.strip() == "no-mdwe":
            pytest.skip("this kernel has no PR_SET_MDWE (Linux 6.3 or newer)")
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        assert plant.state.tick == 5
    assert "MemoryDenyWriteExecute=yes" in (ROOT / "deploy" / "vrfb-ems.service").read_text(encoding="utf-8")
