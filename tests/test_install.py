"""The reproducible install: the locks against pyproject.toml, tasks.py's refusals of a lock it cannot use
and of an install without network, deploy/install.sh's dry run in
a temporary prefix (the locked set shown, nothing made), its checks of a wheel folder, and its rollback
between two environments, as a real script. The install itself from a wheel folder with the network off
is benchmarks/offline_install.py (it needs the wheels of the whole locked set: minutes, and the index to
fetch them)."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
INSTALL = REPO / "deploy" / "install.sh"
LOCK = REPO / "deploy" / "requirements.lock"
DEV_LOCK = REPO / "deploy" / "requirements-dev.lock"
MAX_LINE = 300


def lock_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("deploy_lock", REPO / "deploy" / "lock.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def install(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(["bash", str(INSTALL), *map(str, args)], capture_output=True, text=True,
                          timeout=120, check=False, cwd=cwd, env=env)  # fmt: skip


def locked(lock: Path = LOCK) -> dict[str, str]:
    out = {}
    for line in lock.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            out[canonicalize_name(name)] = version
    return out


# --- the locks --------------------------------------------------------------------------------------------


def test_the_locks_match_pyproject() -> None:
    """Fails after a change of pyproject.toml's dependencies until `python3 tasks.py lock` is run again."""
    done = subprocess.run([sys.executable, str(REPO / "deploy" / "lock.py"), "--check"], capture_output=True,
                          text=True, timeout=60, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "requirements.lock matches" in done.stdout and "requirements-dev.lock matches" in done.stdout


def requirements(*extras: str) -> list[Requirement]:
    """pyproject.toml's requirements of the base set and the given extras (self-references followed)."""
    import tomllib

    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    out = [
        Requirement(t) for t in [*data["project"]["dependencies"], *data["build-system"]["requires"], "pip"]
    ]
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for text in data["project"]["optional-dependencies"][extra]:
            req = Requirement(text)
            if canonicalize_name(req.name) == "vrfb-ems":
                todo.extend(req.extras)
            else:
                out.append(req)
    return out


@pytest.mark.parametrize(("lock", "extras"), [(LOCK, ()), (DEV_LOCK, ("dev",))], ids=["base", "dev"])
def test_each_lock_pins_its_dependencies_within_their_bounds(lock: Path, extras: tuple[str, ...]) -> None:
    pins = locked(lock)
    for req in requirements(*extras):
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not in {lock.name}"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} is not {req}"
    assert "vrfb-ems" not in pins
    if not extras:  # the daemon's lock holds nothing of the simulator
        assert not {"numba", "pandas", "pvlib", "pyarrow", "matplotlib", "pytest"} & set(pins)
    else:  # the dev lock holds the base lock's versions: one daemon, tested as deployed
        base = locked(LOCK)
        assert {n: pins[n] for n in base} == base


def test_no_install_file_names_a_package_index() -> None:
    files = [*(REPO / "deploy").rglob("*"), REPO / "pyproject.toml", REPO / "tasks.py", REPO / ".ci" / "run"]
    for path in files:
        if path.is_file() and path.suffix not in (".png", ".json"):
            text = path.read_text(encoding="utf-8")
            for marker in ("pypi.org", "/simple", "files.pythonhosted", "--index-url http", "index-url="):
                assert marker not in text, f"{path.relative_to(REPO)} names a package index ({marker})"


def test_the_digest_follows_the_dependencies_and_not_their_layout(tmp_path: Path) -> None:
    lock = lock_module()

    def digest(
        dependencies: str, build: str = '"setuptools>=77"', python: str = ">=3.11", sim: str = '"pandas"'
    ) -> str:
        path = tmp_path / "pyproject.toml"
        path.write_text(
            f'[project]\nname = "x"\nrequires-python = "{python}"\ndependencies = [{dependencies}]\n'
            f"[project.optional-dependencies]\nsim = [{sim}]\n[build-system]\nrequires = [{build}]\n",
            encoding="utf-8",
        )
        return str(lock.pyproject_digest(path))

    base = digest('"numpy>=2.0", "pydantic>=2.7"')
    assert digest('"pydantic >= 2.7",\n  "numpy>=2.0"') == base  # order and spaces do not count
    assert digest('"numpy>=2.0", "pydantic>=2.7", "requests>=2"') != base  # a dependency added
    assert digest('"numpy>=2.1", "pydantic>=2.7"') != base  # a bound moved
    assert digest('"numpy>=2.0", "pydantic>=2.7"', build='"setuptools>=80"') != base
    assert digest('"numpy>=2.0", "pydantic>=2.7"', python=">=3.12") != base
    assert (
        digest('"numpy>=2.0", "pydantic>=2.7"', sim='"pandas", "pvlib"') != base
    )  # the dev lock holds extras
    assert digest('"numpy>=2.0", "pydantic>=2.7"', sim='"pvlib",   "pandas"') == digest(
        '"numpy>=2.0", "pydantic>=2.7"', sim='"pandas", "pvlib"'
    )


def test_a_lock_that_cannot_be_used_is_refused_in_one_line(tmp_path: Path) -> None:
    lock = lock_module()
    good = LOCK.read_text(encoding="utf-8")
    digest = lock.pyproject_digest()
    cases = {
        "stale": (good.replace(digest, "0" * 64), "is stale"),
        "no digest": (good.replace(f"# pyproject digest: sha256:{digest}", "#"), "has no digest line"),
        "bad line": (good + "numpy>=2\n", f"line {len(good.splitlines()) + 1} is not name==version"),
        "no pip": (
            "\n".join(x for x in good.splitlines() if not x.startswith("pip==")) + "\n",
            "pins no pip",
        ),
        "missing": (None, "is missing"),
    }
    for name, (text, expected) in cases.items():
        path = tmp_path / f"{name.replace(' ', '-')}.lock"
        if text is not None:
            path.write_text(text, encoding="utf-8")
        with pytest.raises(lock.LockError, match=expected):
            lock.read_pins(lock.Lock(path, "", "test"))
    assert lock.read_pins(lock.BASE) == locked(LOCK)


def test_differences_name_each_package_that_drifted() -> None:
    lock = lock_module()
    pins = {"numpy": "2.4.6", "pymodbus": "3.16.3", "pip": "26.3.1"}
    assert lock.differences(pins, dict(pins)) == []
    assert lock.differences(pins, {"numpy": "2.4.6", "pymodbus": "3.16.1", "rich": "14"}) == [
        "pip missing (locked 26.3.1)",
        "pymodbus 3.16.1 (locked 3.16.3)",
        "rich 14 (not in the lock)",
    ]


# --- tasks.py: an install that cannot be exact stops in one line, before anything is made -------------------


def tree_copy(tmp_path: Path, *, pyproject: str | None = None, lock: str | None = "keep") -> Path:
    """What tasks.py reads before pip runs: itself, pyproject.toml, deploy/lock.py and the dev lock."""
    root = tmp_path / "src"
    (root / "deploy").mkdir(parents=True)
    for name in ("tasks.py", "deploy/lock.py"):
        shutil.copyfile(REPO / name, root / name)
    (root / "pyproject.toml").write_text(
        pyproject or (REPO / "pyproject.toml").read_text(encoding="utf-8"), encoding="utf-8"
    )
    if lock is not None:
        text = DEV_LOCK.read_text(encoding="utf-8") if lock == "keep" else lock
        (root / "deploy" / "requirements-dev.lock").write_text(text, encoding="utf-8")
    return root


def tasks(root: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    environ = {**os.environ, "VRFB_EMS_VENV": str(root / "venv"), **(env or {})}
    return subprocess.run([sys.executable, str(root / "tasks.py"), *args], capture_output=True, text=True,
                          timeout=300, check=False, env=environ)  # fmt: skip


@pytest.mark.parametrize("case", ["stale", "missing"])
def test_tasks_refuse_a_stale_or_missing_lock_before_making_anything(tmp_path: Path, case: str) -> None:
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    if case == "stale":
        root = tree_copy(tmp_path, pyproject=pyproject.replace('"numpy>=2.0"', '"numpy>=2.1"'))
    else:
        root = tree_copy(tmp_path, lock=None)
    done = tasks(root, "test", "--fast")
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert ("is stale" if case == "stale" else "is missing") in lines[0]
    assert "python3 tasks.py lock" in lines[0]
    assert not (root / "venv").exists()


@pytest.mark.slow
@pytest.mark.parametrize("how", ["no-index", "dead-proxy"])
def test_an_install_without_network_stops_in_one_line(tmp_path: Path, how: str) -> None:
    root = tree_copy(tmp_path)
    cut = {"PIP_NO_INDEX": "1", "PIP_FIND_LINKS": ""} if how == "no-index" else {
        "PIP_PROXY": "http://127.0.0.1:9", "HTTPS_PROXY": "http://127.0.0.1:9", "HTTP_PROXY": "http://127.0.0.1:9",
        "PIP_FIND_LINKS": "", "PIP_RETRIES": "0",
    }  # fmt: skip
    done = tasks(root, "demo", env={**cut, "PIP_CONFIG_FILE": os.devnull, "PIP_NO_CACHE_DIR": "1"})
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert "installing the locked pip failed" in lines[0] and "install.log" in lines[0]
    if how == "dead-proxy":
        assert "cannot be reached" in lines[0]
    assert not (root / "venv" / ".vrfb-ems-installed").exists()


# --- install.sh --dry-run in a temporary prefix --------------------------------------------------------------


def test_a_dry_run_shows_the_locked_install_and_makes_nothing(tmp_path: Path) -> None:
    prefix = tmp_path / "opt"
    done = install("--dry-run", "--prefix", prefix, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    pins = [line.strip() for line in out.splitlines() if line.startswith("    ")]
    assert {canonicalize_name(p.split("==")[0]): p.split("==")[1] for p in pins} == locked()
    assert f"= the locked set ({LOCK}, {len(locked())} packages):" in out
    pip = f"{prefix}/envs/"
    assert f"-m venv {pip}" in out
    assert f"--no-deps --requirement {LOCK}" in out  # exactly the lock, nothing resolved
    assert f"--no-deps --no-build-isolation {REPO}" in out  # the package, with the locked setuptools
    assert "-m pip --disable-pip-version-check --no-input check" in out
    assert f"install -m 0644 {LOCK} {prefix}/envs/" in out  # the lock kept in the environment (doctor)
    assert f"mv -Tf {prefix}/venv.new {prefix}/venv" in out
    assert f"with /opt/vrfb-ems replaced by {prefix}" in out  # the unit's ExecStart follows the prefix
    assert out.rstrip().endswith("dry run: nothing was changed")
    assert not prefix.exists()


def wheel_folder(tmp_path: Path, lock_text: str | None = None) -> Path:
    """A folder shaped as deploy/build-wheels.sh makes it (placeholder files: a dry run reads no wheel)."""
    folder = tmp_path / "wheels"
    folder.mkdir()
    (folder / "requirements.lock").write_text(lock_text or LOCK.read_text(encoding="utf-8"), encoding="utf-8")
    (folder / "pip-1-py3-none-any.whl").write_bytes(b"placeholder")
    sums = [f"{hashlib.sha256(p.read_bytes()).hexdigest()}  {p.name}" for p in sorted(folder.iterdir())]
    (folder / "SHA256SUMS").write_text("\n".join(sums) + "\n", encoding="utf-8")
    return folder


def test_a_dry_run_from_a_wheel_folder_installs_from_it_alone(tmp_path: Path) -> None:
    folder = wheel_folder(tmp_path)
    done = install("--dry-run", "--prefix", tmp_path / "opt", "--wheels", folder)
    assert done.returncode == 0, done.stderr
    assert f"offline: every package from {folder} (checksums verified), no package index" in done.stdout
    assert f"--no-index --find-links {folder} --no-deps --requirement {LOCK}" in done.stdout


@pytest.mark.parametrize(
    ("spoil", "expected"),
    [
        (lambda f: (f / "pip-1-py3-none-any.whl").write_bytes(b"changed"), "does not match its SHA256SUMS"),
        (lambda f: (f / "SHA256SUMS").unlink(), "has no SHA256SUMS or requirements.lock"),
        (lambda f: None, "was made for another lock"),
    ],
    ids=["damaged", "unsigned", "other-lock"],
)
def test_a_wheel_folder_that_does_not_match_is_refused_before_any_change(
    tmp_path: Path, spoil: object, expected: str
) -> None:
    other = None if "other" not in expected else LOCK.read_text(encoding="utf-8") + "extra==1.0\n"
    folder = wheel_folder(tmp_path, other)
    assert callable(spoil)
    spoil(folder)
    done = install("--dry-run", "--prefix", tmp_path / "opt", "--wheels", folder)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) < MAX_LINE and expected in lines[0], done.stderr
    assert not (tmp_path / "opt").exists()


@pytest.mark.parametrize(
    "args",
    [["--wheels"], ["--prefix"], ["--purge"], ["--rollback", "--wheels", "x"], ["--bogus"]],
    ids=lambda a: " ".join(a),
)
def test_bad_options_are_refused_in_one_line_with_exit_2(args: list[str]) -> None:
    done = install(*args)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and done.stdout == ""


# --- rollback between two environments ---------------------------------------------------------------------


def fake_env(prefix: Path, name: str) -> Path:
    """An environment as install.sh leaves it, reduced to the entry point (which says which one it is)."""
    env = prefix / "envs" / name
    (env / "bin").mkdir(parents=True)
    entry = env / "bin" / "vrfb-ems"
    entry.write_text(f"#!/bin/sh\necho {name}\n", encoding="utf-8")
    entry.chmod(0o755)
    return env


def which(prefix: Path) -> str:
    return subprocess.run([str(prefix / "venv" / "bin" / "vrfb-ems")], capture_output=True, text=True,
                          check=True, timeout=30).stdout.strip()  # fmt: skip


def test_rollback_switches_to_the_previous_environment_and_back(tmp_path: Path) -> None:
    prefix = tmp_path / "opt"
    fake_env(prefix, "20260101T000000Z")
    fake_env(prefix, "20260201T000000Z")
    (prefix / "venv").symlink_to("envs/20260201T000000Z")
    (prefix / "previous").symlink_to("envs/20260101T000000Z")
    assert which(prefix) == "20260201T000000Z"

    dry = install("--rollback", "--dry-run", "--program-only", "--prefix", prefix)
    assert dry.returncode == 0, dry.stderr
    assert which(prefix) == "20260201T000000Z" and "dry run: nothing was changed" in dry.stdout

    done = install("--rollback", "--program-only", "--prefix", prefix)
    assert done.returncode == 0, done.stderr
    assert which(prefix) == "20260101T000000Z"
    assert os.readlink(prefix / "previous") == "envs/20260201T000000Z"
    assert "venv -> envs/20260101T000000Z; previous -> envs/20260201T000000Z" in done.stdout

    again = install("--rollback", "--program-only", "--prefix", prefix)
    assert again.returncode == 0 and which(prefix) == "20260201T000000Z"


def test_rollback_without_a_previous_environment_is_refused(tmp_path: Path) -> None:
    prefix = tmp_path / "opt"
    fake_env(prefix, "20260101T000000Z")
    (prefix / "venv").symlink_to("envs/20260101T000000Z")
    done = install("--rollback", "--program-only", "--prefix", prefix)
    assert done.returncode == 1
    assert "no previous environment to roll back to" in done.stderr
    assert which(prefix) == "20260101T000000Z"
