"""Benchmark and check: an install from a folder of wheels with the network off, its upgrade over an
install of the former layout, and the rollback.

1. the wheel folder: `deploy/build-wheels.sh DIR` (needs the package index), or `--wheels DIR`;
2. an install as the former install.sh made it (a venv at PREFIX/venv), offline, for the upgrade to keep;
3. `deploy/install.sh --program-only --prefix PREFIX --wheels DIR` in a network namespace of its own
   (`unshare --user --map-root-user --net`: only a loopback interface, so nothing can be fetched);
4. the new environment holds exactly the locked set (`pip freeze` against deploy/requirements.lock) and
   runs: its `vrfb-ems run` (the daemon only: the locked set has no simulation stack) for `--cycles`
   cycles against `vrfb-ems plant` of this repository's environment, over Modbus on loopback, with a
   loopback IPMA (benchmarks/control_loop.py's harness), in the namespace too;
5. `deploy/install.sh --rollback`: the former environment is current again and runs.

Prints one JSON line:

{"bench": "offline_install", "network": "off (unshare)", "packages": 39, "wheels_mb": ..., "build_wheels_s":
 ..., "install_s": ..., "env_mb": ..., "freeze_matches_lock": true, "loop_cycles": ..., "loop_ok": true,
 "rollback_ok": true}

Linux with unshare(1) and ip(8), user namespaces allowed. Several minutes (the wheels of the locked set).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "deploy" / "requirements.lock"


# The daemon of the new environment against the plant of this one (control_loop's harness), in 0.5 s cycles.
LOOP = """
import json, sys
from pathlib import Path
root, daemon_python, cycles, out = sys.argv[1:5]
sys.path.insert(0, root)
from benchmarks.control_loop import run_period
print(json.dumps(run_period(None, 0.5, int(cycles), Path(out), daemon_python=daemon_python)))
"""


def offline(*cmd: str | Path) -> list[str]:
    """`cmd` in a new user and network namespace: root inside, only a loopback interface (brought up)."""
    script = 'ip link set lo up && exec "$@"'
    return ["unshare", "--user", "--map-root-user", "--net", "sh", "-c", script, "sh", *map(str, cmd)]


def run(cmd: list[str], what: str, **kw: object) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, **kw)  # type: ignore[call-overload]
    if done.returncode != 0:
        tail = (done.stdout + done.stderr)[-3000:]
        sys.exit(f"offline_install: {what} failed ({done.returncode}):\n{tail}")
    return done  # type: ignore[no-any-return]


def mb(path: Path) -> float:
    total = sum(p.lstat().st_size for p in path.rglob("*") if not p.is_symlink())
    return round(total / 1e6, 1)


def pins() -> set[str]:
    lines = LOCK.read_text(encoding="utf-8").splitlines()
    return {line.strip().lower() for line in lines if line.strip() and not line.startswith("#")}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheels", type=Path, help="a folder made by deploy/build-wheels.sh (else built)")
    parser.add_argument("--cycles", type=int, default=50, help="cycles of the daemon's run (default 50)")
    parser.add_argument("--keep", type=Path, help="work in this folder and keep it")
    args = parser.parse_args(argv)
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            sys.exit(f"offline_install: needs {tool}")
    python = os.environ.get("PYTHON", shutil.which("python3") or sys.executable)
    work = args.keep or Path(tempfile.mkdtemp(prefix="vrfb-ems-offline-"))
    work.mkdir(parents=True, exist_ok=True)
    out: dict[str, object] = {"bench": "offline_install", "network": "off (unshare)", "packages": len(pins())}
    try:
        wheels = args.wheels
        if wheels is None:
            wheels = work / "wheels"
            t0 = time.monotonic()
            run([str(ROOT / "deploy" / "build-wheels.sh"), str(wheels)], "build-wheels.sh",
                env={**os.environ, "PYTHON": python})  # fmt: skip
            out["build_wheels_s"] = round(time.monotonic() - t0, 1)
        out["wheels_mb"] = mb(wheels)

        prefix = work / "opt"
        legacy = prefix / "venv"  # the former layout: one venv in place
        from_wheels = ["--no-index", "--find-links", str(wheels), "--no-deps", "--quiet"]
        run(offline(python, "-m", "venv", legacy), "the former layout's venv")
        pip = [str(legacy / "bin" / "python"), "-m", "pip", "install", *from_wheels]
        run(offline(*pip, "--requirement", LOCK), "the former layout's packages")
        run(offline(*pip, "--no-build-isolation", ROOT), "the former layout's package")

        t0 = time.monotonic()
        env = {**os.environ, "PYTHON": python}
        install = [ROOT / "deploy" / "install.sh", "--program-only", "--prefix", prefix, "--wheels", wheels]
        run(offline(*install), "install.sh --wheels", env=env)
        out["install_s"] = round(time.monotonic() - t0, 1)
        current = (prefix / "venv").resolve()
        out["env_mb"] = mb(current)
        assert (prefix / "previous").resolve() == prefix / "envs" / "legacy", "the former venv is kept"

        freeze = run([str(prefix / "venv" / "bin" / "python"), "-m", "pip", "freeze", "--all", "--exclude",
                      "vrfb-ems"], "pip freeze")  # fmt: skip
        frozen = {line.strip().lower() for line in freeze.stdout.splitlines() if line.strip()}
        out["freeze_matches_lock"] = frozen == pins()

        vrfb_ems = prefix / "venv" / "bin" / "vrfb-ems"
        loop_cmd = offline(sys.executable, "-c", LOOP, str(ROOT), str(prefix / "venv" / "bin" / "python"),
                           str(args.cycles), str(work / "loop"))  # fmt: skip
        loop = run(loop_cmd, "vrfb-ems run from the new environment", cwd=work)
        result = json.loads(loop.stdout.strip().splitlines()[-1])
        out["loop_cycles"] = result["cycles"]
        out["loop_overruns"] = result["overruns"]
        out["loop_ok"] = result["telemetry_rows"] == args.cycles and "Traceback" not in loop.stderr

        run([*map(str, install[:1]), "--rollback", "--program-only", "--prefix", str(prefix)], "--rollback")
        back = (prefix / "venv").resolve()
        site = ROOT / "config" / "site.yaml"
        check = run([str(vrfb_ems), "check-config", str(site)], "the former environment after --rollback")
        out["rollback_ok"] = back == prefix / "envs" / "legacy" and check.stdout.startswith("ok:")
        print(json.dumps(out), flush=True)
        ok = out["freeze_matches_lock"] and out["loop_ok"] and out["rollback_ok"]
        return 0 if ok else 1
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
