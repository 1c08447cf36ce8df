#!/usr/bin/env python3
"""Set-up and everyday tasks, with nothing but Python 3.11+ installed.

    python3 tasks.py demo       # the main job on embedded defaults
    python3 tasks.py test       # every check CI runs: ruff check and format, mypy --strict, pytest
    python3 tasks.py test --fast   # the same, without the tests marked slow (real processes, HIL runs)
    python3 tasks.py simulate   # the offline simulation of the demo week
    python3 tasks.py bench      # the benchmarks
    python3 tasks.py lock       # regenerate deploy/requirements.lock (after a dependency change)

Each task but `lock` creates `.venv/` on first use and installs the project into it (editable, with its
dev extras); later runs reuse it and reinstall only when pyproject.toml changed. `lock` makes a fresh venv
of its own in a temporary folder, from PyPI (deploy/lock.py).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".vrfb-ems-installed"


def _run(*cmd: str | Path) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], cwd=ROOT)


def ensure_venv() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 - this file runs before the venv exists
        sys.exit(f"vrfb-ems needs Python 3.11 or newer (this is {sys.version.split()[0]})")
    want = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.exists() and STAMP.read_text() == want:
        return
    if not (BIN / "python").exists():
        print(f"creating the virtual environment in {VENV.name}/", flush=True)
        venv.create(VENV, with_pip=True)
    py = BIN / "python"
    if _run(py, "-m", "pip", "install", "--quiet", "--upgrade", "pip") != 0:
        sys.exit("pip upgrade failed")
    if _run(py, "-m", "pip", "install", "--quiet", "-e", ".[dev]") != 0:
        sys.exit("installing the project failed")
    STAMP.write_text(want)


def test(extra: list[str]) -> int:
    if "--fast" in extra:  # a quick loop while working; CI runs everything
        extra = [*(a for a in extra if a != "--fast"), "-m", "not slow"]
    steps: list[tuple[str | Path, ...]] = [
        (BIN / "ruff", "check", "."),
        (BIN / "ruff", "format", "--check", "."),
        (BIN / "mypy",),  # strict, on controller, drivers, config and simulator (pyproject.toml)
        (BIN / "python", "-m", "pytest", "-q", *extra),
    ]
    for step in steps:
        code = _run(*step)
        if code != 0:
            return code
    return 0


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    task, extra = argv[0], argv[1:]
    if task == "lock":  # no .venv: the lock is made in a fresh venv of its own
        return _run(sys.executable, ROOT / "deploy" / "lock.py", *extra)
    ensure_venv()
    cli = BIN / "vrfb-ems"
    if task == "test":
        return test(extra)
    if task == "demo":
        return _run(cli, "demo", *(extra or ["--out", "out/demo"]))
    if task == "simulate":
        return _run(cli, "simulate", "--out", "out/demo-week", *extra)
    if task == "bench":
        code = 0
        for bench in sorted((ROOT / "benchmarks").glob("*.py")):
            code |= _run(BIN / "python", bench, *extra)
        return code
    print(f"unknown task {task!r}\n{__doc__}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
