#!/usr/bin/env python3
"""Set-up and everyday tasks, with nothing but Python 3.11+ installed.

    python3 tasks.py demo            # the main job on embedded defaults (files in out/demo/)
    python3 tasks.py test            # every check CI runs: ruff check and format, mypy --strict, pytest
    python3 tasks.py test --fast     # the same, without the tests marked slow (real processes, HIL runs)
    python3 tasks.py test --latest   # mypy and the fast tests in a throw-away venv of the newest versions
                                     # pyproject.toml allows (no lock); --latest --full: every test
    python3 tasks.py simulate        # the offline simulation of the demo week
    python3 tasks.py bench           # the benchmarks
    python3 tasks.py lock            # regenerate deploy/requirements.lock and requirements-dev.lock

Each task but `lock` and `test --latest` runs in `.venv/` (or $VRFB_EMS_VENV), made on first use from
deploy/requirements-dev.lock: exactly the locked versions, nothing resolved, then the project itself
(editable). Later runs reuse it, and make it exact again when the lock changed. A lock older than
pyproject.toml's dependencies stops the install in one line (run `tasks.py lock`); so does a failed
download (the whole of pip's output is kept in the venv's install.log).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import venv
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("VRFB_EMS_VENV") or ROOT / ".venv").absolute()
LOCK_COPY = "vrfb-ems.lock"  # the lock an environment was made from, kept in it (`vrfb-ems doctor`)
PIP_ARGS = ("--disable-pip-version-check", "--no-input", "--retries", "2", "--timeout", "30")
KEY_PACKAGES = ("pymodbus", "numpy", "numba", "pydantic", "apscheduler", "pvlib", "pandas", "httpx",
                "structlog", "pytest", "mypy", "ruff")  # fmt: skip
NO_NETWORK = ("NewConnectionError", "Failed to establish a new connection", "Temporary failure in name",
              "Network is unreachable", "ProxyError", "Name or service not known", "timed out")  # fmt: skip


class TaskError(Exception):
    """A task that cannot go on: one line, exit 1."""


@functools.cache
def _lock_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("vrfb_ems_lock", ROOT / "deploy" / "lock.py")
    if spec is None or spec.loader is None:
        raise TaskError("deploy/lock.py is missing: this is not a whole source tree")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _bin(env: Path) -> Path:
    return env / ("Scripts" if os.name == "nt" else "bin")


def _run(*cmd: str | Path) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], cwd=ROOT)


def _pip(env: Path, what: str, *args: str | Path) -> str:
    """pip in `env`, its output appended to env/install.log; TaskError in one line when it fails."""
    cmd = [str(_bin(env) / "python"), "-m", "pip", *args[:1], *PIP_ARGS, *map(str, args[1:])]
    print("+", " ".join(cmd[2:]), flush=True)
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    log = env / "install.log"
    with log.open("a", encoding="utf-8") as f:
        f.write(f"$ {' '.join(cmd)}\n{done.stdout}{done.stderr}\n")
    if done.returncode == 0:
        return done.stdout
    output = done.stdout + done.stderr
    errors = [line.strip() for line in output.splitlines() if line.startswith("ERROR")]
    reason = errors[-1] if errors else f"pip exited {done.returncode}"
    if any(marker in output for marker in NO_NETWORK):
        reason = f"the package index cannot be reached (no network?): {reason}"
    raise TaskError(f"{what} failed: {reason[:300]}; pip's whole output: {log}")


def _freeze(env: Path) -> dict[str, str]:
    out = _pip(env, "listing the environment", "freeze", "--all", "--exclude", "vrfb-ems")
    pins: dict[str, str] = {}
    for line in out.splitlines():
        name, sep, version = line.strip().partition("==")
        if sep:
            pins[_lock_module().normalise(name)] = version
    return pins


def ensure_venv() -> Path:
    """The project's environment, exactly deploy/requirements-dev.lock plus the project (editable);
    made or made exact again when the lock or pyproject.toml changed. Its bin folder."""
    if sys.version_info < (3, 11):  # noqa: UP036 - this file runs before the venv exists
        raise TaskError(f"vrfb-ems needs Python 3.11 or newer (this is {sys.version.split()[0]})")
    lock = _lock_module()
    try:
        pins = lock.read_pins(lock.DEV)  # missing, malformed or stale: one line, before anything is made
    except lock.LockError as exc:
        raise TaskError(str(exc)) from None
    stamp = VENV / ".vrfb-ems-installed"
    want = hashlib.sha256(lock.DEV.path.read_bytes() + (ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == want and (_bin(VENV) / "vrfb-ems").exists():
        return _bin(VENV)
    made_with = lock.locked_python(lock.DEV)
    here = f"{sys.version_info.major}.{sys.version_info.minor}"
    if made_with is not None and made_with != here:
        print(f"note: {lock.DEV.name} was made with Python {made_with}; this is {here}: the same versions "
              "are installed, but were not tested with it", flush=True)  # fmt: skip
    if not (_bin(VENV) / "python").exists():
        print(f"creating the virtual environment in {VENV.name}/ from {lock.DEV.name}", flush=True)
        venv.create(VENV, with_pip=True)
    stamp.unlink(missing_ok=True)
    _pip(VENV, "installing the locked pip", "install", "--quiet", "--no-deps", f"pip=={pins['pip']}")
    _pip(VENV, f"installing {lock.DEV.name}", "install", "--quiet", "--no-deps", "-r", lock.DEV.path)
    extra = sorted(set(_freeze(VENV)) - set(pins))
    if extra:  # an environment made before, or by hand: exactly the lock again
        _pip(VENV, "removing packages that are not in the lock", "uninstall", "--yes", *extra)
    _pip(VENV, "installing vrfb-ems (editable)", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--editable", ROOT)  # fmt: skip
    _pip(VENV, "checking the environment", "check")
    drift = lock.differences(pins, _freeze(VENV))
    if drift:
        raise TaskError(f"the environment differs from {lock.DEV.name}: {'; '.join(drift[:5])}")
    shutil.copyfile(lock.DEV.path, VENV / LOCK_COPY)
    stamp.write_text(want)
    print(f"{VENV.name}/ holds exactly {lock.DEV.name} ({len(pins)} packages) and vrfb-ems", flush=True)
    return _bin(VENV)


def test(bin_: Path, extra: list[str]) -> int:
    if "--fast" in extra:  # a quick loop while working; CI runs everything
        extra = [*(a for a in extra if a != "--fast"), "-m", "not slow"]
    steps: list[tuple[str | Path, ...]] = [
        (bin_ / "ruff", "check", "."),
        (bin_ / "ruff", "format", "--check", "."),
        (bin_ / "mypy",),  # strict, on controller, drivers, config and simulator (pyproject.toml)
        (bin_ / "python", "-m", "pytest", "-q", *extra),
    ]
    for step in steps:
        code = _run(*step)
        if code != 0:
            return code
    return 0


def test_latest(extra: list[str]) -> int:
    """mypy and the tests in a throw-away venv of the newest versions pyproject.toml's bounds allow."""
    full = "--full" in extra
    extra = [a for a in extra if a not in ("--latest", "--full", "--fast")]
    lock = _lock_module()
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-latest-") as tmp:
        env = Path(tmp) / "venv"
        print(f"creating a throw-away environment of the newest allowed versions in {env}", flush=True)
        venv.create(env, with_pip=True)
        _pip(env, "upgrading pip and setuptools", "install", "--quiet", "--upgrade", "pip", "setuptools")
        _pip(env, "installing the newest allowed versions", "install", "--quiet", "--upgrade",
             "--editable", f"{ROOT}[dev]")  # fmt: skip
        installed = _freeze(env)
        try:
            pins = lock.read_pins(lock.DEV)
        except lock.LockError:
            pins = {}
        print("versions used (newest allowed):", flush=True)
        for name in KEY_PACKAGES:
            if name in installed:
                locked = pins.get(name)
                note = "" if locked in (None, installed[name]) else f"  (lock: {locked})"
                print(f"    {name:<12} {installed[name]}{note}", flush=True)
        newer = [d for d in lock.differences(pins, installed) if "(locked" in d] if pins else []
        print(f"{len(newer)} of {len(installed)} packages differ from {lock.DEV.name}"
              + (f": {'; '.join(newer)}" if newer else ""), flush=True)  # fmt: skip
        selection = [] if full else ["-m", "not slow"]
        code = _run(_bin(env) / "mypy")
        tests = _run(_bin(env) / "python", "-m", "pytest", "-q", "-p", "no:cacheprovider", *selection, *extra)
        print(f"--latest: mypy {'passed' if code == 0 else 'failed'}, pytest "
              f"{'passed' if tests == 0 else f'failed (exit {tests})'}", flush=True)  # fmt: skip
        return code or tests


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    task, extra = argv[0], argv[1:]
    if task == "lock":  # no .venv: the locks are made in fresh venvs of their own
        return _run(sys.executable, ROOT / "deploy" / "lock.py", *extra)
    if task == "test" and "--latest" in extra:
        return test_latest(extra)
    if task not in ("test", "demo", "simulate", "bench"):
        print(f"unknown task {task!r}\n{__doc__}", file=sys.stderr)
        return 2
    bin_ = ensure_venv()
    cli = bin_ / "vrfb-ems"
    if task == "test":
        return test(bin_, extra)
    if task == "demo":
        if not any(a == "--out" or a.startswith("--out=") for a in extra):
            extra = [*extra, "--out", "out/demo"]  # the README's folder, whatever else is asked
        return _run(cli, "demo", *extra)
    if task == "simulate":
        return _run(cli, "simulate", "--out", "out/demo-week", *extra)
    code = 0
    for bench in sorted((ROOT / "benchmarks").glob("*.py")):
        code |= _run(bin_ / "python", bench, *extra)
    return code


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except TaskError as exc:
        print(f"tasks.py: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("tasks.py: interrupted", file=sys.stderr)
        sys.exit(130)
