"""The reproducible install: deploy/requirements.lock against pyproject.toml."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "deploy" / "requirements.lock"


def lock_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("deploy_lock", REPO / "deploy" / "lock.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def locked() -> dict[str, str]:
    out = {}
    for line in LOCK.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            out[canonicalize_name(name)] = version
    return out


# --- the lock ---------------------------------------------------------------------------------------------


def test_the_lock_matches_pyproject() -> None:
    """Fails after a change of pyproject.toml's dependencies until `python3 tasks.py lock` is run again."""
    done = subprocess.run([sys.executable, str(REPO / "deploy" / "lock.py"), "--check"], capture_output=True,
                          text=True, timeout=60, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr


def test_the_lock_pins_every_base_dependency_and_the_tools_that_build_the_package() -> None:
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    pins = locked()
    for text in [*project["project"]["dependencies"], *project["build-system"]["requires"], "pip"]:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not in {LOCK.name}"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} is not {req}"


def test_the_digest_follows_the_dependencies_and_not_their_layout(tmp_path: Path) -> None:
    lock = lock_module()
    text = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    same = tmp_path / "same.toml"
    same.write_text(text.replace('"pydantic>=2.7",', '"pydantic >= 2.7",'), encoding="utf-8")
    assert lock.pyproject_digest(same) == lock.pyproject_digest()
    more = tmp_path / "more.toml"
    more.write_text(text.replace('"pyyaml>=6.0",', '"pyyaml>=6.0",\n    "requests>=2",'), encoding="utf-8")
    assert lock.pyproject_digest(more) != lock.pyproject_digest()
    stale = tmp_path / "requirements.lock"
    stale.write_text(LOCK.read_text(encoding="utf-8").replace(lock.lock_digest(), "0" * 64), encoding="utf-8")
    assert lock.check(stale) == 1
