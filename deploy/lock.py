#!/usr/bin/env python3
"""The locked sets of vrfb-ems's dependencies, what every install the README names is made of.

    python3 deploy/lock.py            regenerate both locks (or: python3 tasks.py lock)
    python3 deploy/lock.py --check    exit 1 when pyproject.toml's dependencies changed since the locks

- deploy/requirements.lock: the daemon alone (no extras), what deploy/install.sh installs on a site;
- deploy/requirements-dev.lock: the daemon, the simulator, the plant, HIL, the benchmarks and the tests
  (the `dev` extra, which includes `sim`), what `tasks.py demo`, `tasks.py test` and CI install.

Regenerating makes a fresh venv per lock in a temporary folder with this interpreter (or --python),
installs the package from this source tree into it from the package index (pip's default, or
--index-url; the machine's pip configuration is ignored), then writes every installed distribution but
the package itself as `name==version`, pip and the build backend (setuptools) included: the package is
then built with exactly these. Each header records the digest of what the locks were made from
(requires-python, the dependencies, the optional dependencies and build-system.requires of
pyproject.toml), so that an install can refuse a lock that no longer matches rather than resolve
something untested. No lock names a package index.

Standard library only: it runs before any venv exists (tasks.py imports it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "vrfb-ems"
DIGEST_LINE = re.compile(r"^# pyproject digest: sha256:([0-9a-f]{64})$", re.MULTILINE)
PYTHON_LINE = re.compile(r"^# made with Python (\d+\.\d+)\S* on (.+)$", re.MULTILINE)
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([A-Za-z0-9.+!_-]+)$")
REGENERATE = "python3 tasks.py lock"


@dataclass(frozen=True)
class Lock:
    path: Path
    extras: str  # the extras of the package this lock installs: "" or "[dev]"
    what: str  # the header's description

    @property
    def name(self) -> str:
        return f"deploy/{self.path.name}"


BASE = Lock(
    ROOT / "deploy" / "requirements.lock",
    "",
    "the daemon's dependencies (no extras): what deploy/install.sh installs on a site",
)
DEV = Lock(
    ROOT / "deploy" / "requirements-dev.lock",
    "[dev]",
    "the daemon, simulator, plant, HIL, benchmarks and tests (extras sim + dev):\n"
    "# what tasks.py demo, tasks.py test and CI install",
)
LOCKS = (BASE, DEV)


class LockError(Exception):
    """A lock that cannot be used: missing, unreadable, stale or malformed (one line)."""


def pyproject_digest(pyproject: Path = ROOT / "pyproject.toml") -> str:
    """sha256 of what the locks depend on: requires-python, the dependencies with their extras, the build
    requirements (not the version, the description or the tools' settings)."""
    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    project = data.get("project", {})

    def norm(reqs: list[str]) -> list[str]:
        return sorted("".join(r.split()) for r in reqs)

    basis = {
        "requires-python": project.get("requires-python", ""),
        "dependencies": norm(project.get("dependencies", [])),
        "optional-dependencies": {k: norm(v) for k, v in project.get("optional-dependencies", {}).items()},
        "build-system": norm(data.get("build-system", {}).get("requires", [])),
    }
    return hashlib.sha256(json.dumps(basis, sort_keys=True).encode()).hexdigest()


def read_pins(lock: Lock) -> dict[str, str]:
    """The lock's `name==version` lines, by normalised name; LockError when it cannot be used."""
    try:
        text = lock.path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LockError(f"{lock.name} is missing; make it with: {REGENERATE}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LockError(f"{lock.name} cannot be read ({exc}); make it again with: {REGENERATE}") from None
    found = DIGEST_LINE.search(text)
    if found is None:
        raise LockError(f"{lock.name} has no digest line; make it again with: {REGENERATE}")
    if found.group(1) != pyproject_digest():
        raise LockError(
            f"{lock.name} is stale: pyproject.toml's dependencies changed since it was made; "
            f"run: {REGENERATE}"
        )
    pins: dict[str, str] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        pin = PIN.match(line)
        if pin is None:
            raise LockError(f"{lock.name} line {n} is not name==version: {line[:60]!r}")
        pins[normalise(pin.group(1))] = pin.group(2)
    if "pip" not in pins:
        raise LockError(f"{lock.name} pins no pip; make it again with: {REGENERATE}")
    return pins


def locked_python(lock: Lock) -> str | None:
    """The Python (major.minor) the lock was made with, from its header."""
    try:
        found = PYTHON_LINE.search(lock.path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        return None
    return found.group(1) if found else None


def normalise(name: str) -> str:
    """A distribution's name as PEP 503 compares them."""
    return re.sub(r"[-_.]+", "-", name).lower()


def differences(pins: dict[str, str], installed: dict[str, str]) -> list[str]:
    """What differs between a lock and an environment's `name -> version`, one phrase per package."""
    out = []
    for name in sorted(set(pins) | set(installed)):
        want, have = pins.get(name), installed.get(name)
        if want == have:
            continue
        if have is None:
            out.append(f"{name} missing (locked {want})")
        elif want is None:
            out.append(f"{name} {have} (not in the lock)")
        else:
            out.append(f"{name} {have} (locked {want})")
    return out


def check() -> int:
    """0 when both locks match pyproject.toml; 1 with one line otherwise."""
    for lock in LOCKS:
        try:
            pins = read_pins(lock)
        except LockError as exc:
            print(f"lock: {exc}", file=sys.stderr)
            return 1
        print(f"lock: {lock.name} matches pyproject.toml ({len(pins)} packages)")
    return 0


def _pip(python: Path, *args: str, index_url: str | None = None) -> str:
    cmd = [str(python), "-m", "pip", "--isolated", "--disable-pip-version-check", *args]
    if index_url is not None:
        cmd += ["--index-url", index_url]
    print("+", " ".join(cmd), flush=True)
    done = subprocess.run(cmd, check=False, capture_output=True, text=True)
    if done.returncode != 0:
        errors = [line for line in done.stderr.splitlines() if line.startswith("ERROR")]
        raise LockError(f"pip {' '.join(args[:2])} failed: {(errors or ['see pip'])[-1][:300]}")
    return done.stdout


def freeze(python: str, lock: Lock, index_url: str | None) -> tuple[list[str], str]:
    """What a fresh venv holds once the lock's target is installed: its `name==version` lines and its
    Python version."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    build_requires = list(data.get("build-system", {}).get("requires", []))
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-lock-") as tmp:
        env = Path(tmp) / "venv"
        print(f"+ {python} -m venv {env}", flush=True)
        subprocess.run([python, "-m", "venv", str(env)], check=True)
        py = env / "bin" / "python"
        _pip(py, "install", "--upgrade", "pip", index_url=index_url)
        _pip(py, "install", "--upgrade", *build_requires, index_url=index_url)
        _pip(py, "install", f"{ROOT}{lock.extras}", index_url=index_url)
        frozen = _pip(py, "freeze", "--all", "--exclude", PACKAGE)
        version = subprocess.run([str(py), "-c", "import platform; print(platform.python_version())"],
                                 check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    lines = sorted((line.strip() for line in frozen.splitlines() if line.strip()), key=str.lower)
    bad = [line for line in lines if not PIN.match(line)]
    if bad:
        raise LockError(f"unexpected lines from pip freeze (not name==version): {bad[:3]}")
    return lines, version


def generate(python: str, index_url: str | None) -> int:
    made = []
    for lock in LOCKS:
        lines, version = freeze(python, lock, index_url)
        made.append((lock, lines, version))
    for lock, lines, version in made:  # written together: the two never disagree on the digest
        header = [
            f"# The locked set of {lock.what}.",
            "# pip and the build backend included. Generated, do not edit: after a change of",
            f"# pyproject.toml's dependencies or build requirements, run: {REGENERATE}",
            f"# pyproject digest: sha256:{pyproject_digest()}",
            f"# made with Python {version} on {platform.system().lower()} {platform.machine()}",
        ]
        tmp_lock = lock.path.with_suffix(".tmp")
        tmp_lock.write_text("\n".join([*header, *lines]) + "\n", encoding="utf-8")
        os.replace(tmp_lock, lock.path)
        print(f"lock: wrote {lock.name} ({len(lines)} packages)")
    return 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="deploy/lock.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check the locks against pyproject.toml")
    parser.add_argument("--python", default=sys.executable, help="interpreter of the fresh venvs")
    parser.add_argument("--index-url", default=None, help="the package index (default: pip's own)")
    args = parser.parse_args(argv)
    if args.check:
        return check()
    try:
        return generate(args.python, args.index_url)
    except (LockError, OSError, subprocess.CalledProcessError) as exc:
        print(f"lock: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
