"""A daemon-only install: `pip install .` without extras, from the lock, into a fresh virtual environment;
its size, what it imports, and the control loop run from it against the software plant.

1. a venv in a temporary folder, `pip install -c deploy/requirements.lock .` (the package index);
2. its size (every file, as `du` counts them) and whether numba, llvmlite, pandas, pvlib, pyarrow,
   matplotlib or scipy is installed;
3. `vrfb-ems run --clock realtime` from that venv against `vrfb-ems plant` (this environment) over Modbus
   TCP on loopback for `--cycles` cycles at `--period` s (benchmarks/control_loop.py's harness): its RSS
   at the end and its cycle figures.

Prints one JSON line:

{"bench": "daemon_only", "venv_mb": ..., "packages": ..., "simulation_stack_installed": [], "cycles": 100,
 "rss_mb": ..., "rss_peak_mb": ..., "cycle_p50_ms": ..., "cycle_p99_ms": ..., "overruns": 0, ...}

A minute or two (the install from the package index, then the run).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from control_loop import run_period

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "llvmlite", "pandas", "pvlib", "pyarrow", "matplotlib", "scipy")


def tree_mb(path: Path) -> float:
    total = sum(p.lstat().st_size for p in path.rglob("*") if not p.is_symlink())
    return round(total / 1e6, 1)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=100, help="cycles of the run (default 100)")
    parser.add_argument("--period", type=float, default=0.5, help="control period [s] (default 0.5)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-daemon-only-") as tmp:
        env = Path(tmp) / "venv"
        venv.create(env, with_pip=True)
        py = env / "bin" / "python"
        lock = ROOT / "deploy" / "requirements.lock"
        done = subprocess.run(
            [str(py), "-m", "pip", "install", "--quiet", "-c", str(lock), str(ROOT)],
            capture_output=True, text=True, timeout=900, check=False,
        )  # fmt: skip
        if done.returncode != 0:
            sys.exit(f"daemon_only: pip install failed:\n{(done.stdout + done.stderr)[-2000:]}")
        freeze = subprocess.run(
            [str(py), "-m", "pip", "freeze", "--all"], capture_output=True, text=True, timeout=120, check=True
        ).stdout.lower()
        names = {line.split("==")[0].strip() for line in freeze.splitlines() if "==" in line}
        result = run_period(None, args.period, args.cycles, Path(tmp) / "run", daemon_python=str(py))
        line = {
            "bench": "daemon_only",
            "venv_mb": tree_mb(env),
            "packages": len(names),
            "simulation_stack_installed": sorted(n for n in names if n in HEAVY),
            **{k: v for k, v in result.items() if k != "bench"},
        }
    print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
