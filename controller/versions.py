"""What is installed, against the lock this environment was made from: `vrfb-ems --version` and
`vrfb-ems doctor`.

An environment made by `tasks.py` or `deploy/install.sh` keeps a copy of its lock as
``<environment>/vrfb-ems.lock``; an editable install without one is compared with the source tree's lock
(the dev lock when the simulator is installed, else the daemon's). Reads distribution metadata only:
nothing heavy is imported.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

KEY_PACKAGES = ("pymodbus", "numpy", "numba", "pydantic", "apscheduler", "pvlib", "httpx", "structlog")
LOCK_COPY = "vrfb-ems.lock"
SOURCE_LOCKS = ("requirements-dev.lock", "requirements.lock")  # deploy/, beside an editable install
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)$")


def normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@dataclass(frozen=True)
class Report:
    version: str
    packages: dict[str, str | None]  # the key packages: installed version, None when absent
    lock: Path | None
    drift: list[str]  # one phrase per package that differs from the lock

    def lines(self) -> list[str]:
        out = [f"vrfb-ems {self.version} (Python {sys.version.split()[0]}, {sys.prefix})"]
        out += [f"  {name:<12} {v or 'not installed'}" for name, v in self.packages.items()]
        if self.lock is None:
            out.append("  lock         none recorded for this environment (installed without one)")
        elif not self.drift:
            out.append(f"  lock         {self.lock}: every package at its locked version")
        return out

    def warning(self) -> str | None:
        if self.lock is None or not self.drift:
            return None
        shown = "; ".join(self.drift[:6]) + ("; ..." if len(self.drift) > 6 else "")
        return (
            f"warning: {len(self.drift)} installed package(s) differ from the lock this environment was made "
            f"from ({self.lock}): {shown}"
        )


def installed() -> dict[str, str]:
    out: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name:
            out[normalise(name)] = dist.version
    out.pop("vrfb-ems", None)
    return out


def environment_lock() -> Path | None:
    """The lock this environment was made from: its own copy, else the source tree's (editable)."""
    copy = Path(sys.prefix) / LOCK_COPY
    if copy.is_file():
        return copy
    deploy = Path(__file__).resolve().parents[1] / "deploy"
    have_sim = _version("numba") is not None
    for name in SOURCE_LOCKS if have_sim else SOURCE_LOCKS[1:]:
        if (deploy / name).is_file():
            return deploy / name
    return None


def read_lock(path: Path) -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        found = _PIN.match(line.strip())
        if found:
            pins[normalise(found.group(1))] = found.group(2)
    return pins


def drift(pins: dict[str, str], have: dict[str, str]) -> list[str]:
    out = []
    for name in sorted(set(pins) | set(have)):
        want, got = pins.get(name), have.get(name)
        if want == got:
            continue
        if got is None:
            out.append(f"{name} missing (locked {want})")
        elif want is None:
            out.append(f"{name} {got} (not in the lock)")
        else:
            out.append(f"{name} {got} (locked {want})")
    return out


def report() -> Report:
    lock = environment_lock()
    try:
        found = drift(read_lock(lock), installed()) if lock is not None else []
    except (OSError, UnicodeDecodeError) as exc:
        found = [f"the lock cannot be read ({exc})"]
    return Report(
        _version("vrfb-ems") or "unknown (not installed)",
        {name: _version(name) for name in KEY_PACKAGES},
        lock,
        found,
    )


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def print_versions() -> str | None:
    """Print the report; the drift warning (printed on stderr too), None when there is none."""
    found = report()
    print("\n".join(found.lines()), flush=True)
    warning = found.warning()
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    return warning
