#!/usr/bin/env python3
"""The locked set of the daemon's dependencies: deploy/requirements.lock, what deploy/install.sh installs.

    python3 deploy/lock.py            regenerate the lock (or: python3 tasks.py lock)
    python3 deploy/lock.py --check    exit 1 when pyproject.toml's dependencies changed since the lock

Regenerating makes a fresh venv in a temporary folder with this interpreter (or --python), installs the
package from this source tree into it from the package index (PyPI, or --index-url; the machine's pip
configuration is ignored), without extras: the base set, what the daemon needs. Then it writes every
installed distribution but the package itself as `name==version`, pip and the build backend (setuptools)
included: install.sh builds the package with exactly these. The header records the digest of what the
lock was made from (requires-python, dependencies and build-system.requires of pyproject.toml), so that
`--check` and install.sh can refuse a lock that no longer matches.

Standard library only: it runs before any venv exists.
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "deploy" / "requirements.lock"
PACKAGE = "vrfb-ems"
DIGEST_LINE = re.compile(r"^# pyproject digest: sha256:([0-9a-f]{64})$", re.MULTILINE)
PIN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*==[A-Za-z0-9.+!_-]+$")
REGENERATE = "python3 tasks.py lock"


def pyproject_digest(pyproject: Path = ROOT / "pyproject.toml") -> str:
    """sha256 of what the lock depends on: requires-python, the dependencies, the build requirements."""
    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    project = data.get("project", {})
    basis = {
        "requires-python": project.get("requires-python", ""),
        "dependencies": sorted("".join(d.split()) for d in project.get("dependencies", [])),
        "build-system": sorted("".join(d.split()) for d in data.get("build-system", {}).get("requires", [])),
    }
    return hashlib.sha256(json.dumps(basis, sort_keys=True).encode()).hexdigest()


def lock_digest(lock: Path = LOCK) -> str | None:
    try:
        found = DIGEST_LINE.search(lock.read_text(encoding="utf-8"))
    except OSError:
        return None
    return found.group(1) if found else None


def check(lock: Path = LOCK) -> int:
    """0 when the lock matches pyproject.toml; 1 with one line otherwise."""
    recorded = lock_digest(lock)
    if recorded is None:
        print(f"lock: {lock.name} is missing or has no digest line; run: {REGENERATE}", file=sys.stderr)
        return 1
    if recorded != pyproject_digest():
        print(
            f"lock: {lock.name} is stale: pyproject.toml's dependencies changed since it was made; "
            f"run: {REGENERATE}",
            file=sys.stderr,
        )
        return 1
    print(f"lock: {lock.name} matches pyproject.toml ({len(pins(lock))} packages)")
    return 0


def pins(lock: Path = LOCK) -> list[str]:
    """The `name==version` lines of a lock."""
    lines = lock.read_text(encoding="utf-8").splitlines()
    return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]


def _pip(python: Path, *args: str, index_url: str | None = None) -> str:
    cmd = [str(python), "-m", "pip", "--isolated", "--disable-pip-version-check", *args]
    if index_url is not None:
        cmd += ["--index-url", index_url]
    print("+", " ".join(cmd), flush=True)
    done = subprocess.run(cmd, check=False, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"lock: {' '.join(args[:2])} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def generate(python: str, index_url: str, lock: Path = LOCK) -> int:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    build_requires = list(data.get("build-system", {}).get("requires", []))
    with tempfile.TemporaryDirectory(prefix="vrfb-ems-lock-") as tmp:
        env = Path(tmp) / "venv"
        print(f"+ {python} -m venv {env}", flush=True)
        subprocess.run([python, "-m", "venv", str(env)], check=True)
        py = env / "bin" / "python"
        _pip(py, "install", "--upgrade", "pip", index_url=index_url)
        _pip(py, "install", "--upgrade", *build_requires, index_url=index_url)
        _pip(py, "install", str(ROOT), index_url=index_url)  # no extras: the daemon's base set
        frozen = _pip(py, "freeze", "--all", "--exclude", PACKAGE)
        version = subprocess.run([str(py), "-c", "import platform; print(platform.python_version())"],
                                 check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    lines = sorted((line.strip() for line in frozen.splitlines() if line.strip()), key=str.lower)
    bad = [line for line in lines if not PIN.match(line)]
    if bad:
        sys.exit(f"lock: unexpected lines from pip freeze (not name==version): {bad[:3]}")
    header = [
        "# The locked set of vrfb-ems's base dependencies (no extras): what deploy/install.sh installs,",
        "# pip and the build backend included. Generated, do not edit: after a change of pyproject.toml's",
        f"# dependencies or build requirements, run: {REGENERATE}",
        f"# pyproject digest: sha256:{pyproject_digest()}",
        f"# made with Python {version} on {platform.system().lower()} {platform.machine()}, from {index_url}",
    ]
    tmp_lock = lock.with_suffix(".tmp")
    tmp_lock.write_text("\n".join([*header, *lines]) + "\n", encoding="utf-8")
    os.replace(tmp_lock, lock)
    print(f"lock: wrote {lock.relative_to(ROOT)} ({len(lines)} packages)")
    return 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="deploy/lock.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check the lock against pyproject.toml")
    parser.add_argument("--python", default=sys.executable, help="interpreter of the fresh venv")
    parser.add_argument("--index-url", default="https://pypi.org/simple", help="the package index")
    args = parser.parse_args(argv)
    if args.check:
        return check()
    return generate(args.python, args.index_url)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
