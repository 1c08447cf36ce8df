"""The `vrfb-ems` command: one entry point, its commands in groups.

The daemon's commands come from `controller.commands`; further groups register themselves under the
entry-point group ``vrfb_ems.commands`` (the simulator's, `simulator.commands`, in pyproject.toml). This
module never imports the simulator: a daemon-only install (no ``[sim]`` extra) runs `vrfb-ems run`, and a
command whose modules are not installed says which extra brings them.

Exit codes: 0 done; 2 bad input (a configuration, a file, a command-line value), with one line on stderr
(`check-config` exits 1 for an invalid file); 1 a run that could not start or failed at run time, or an
internal error (a bug), with one line too. No command ends with a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from importlib import metadata

from controller import commands
from controller.cliargs import Parser
from controller.errors import UserError, one_line

ENTRY_POINTS = "vrfb_ems.commands"
SIM_EXTRA = "pip install 'vrfb-ems[sim]'"
# the simulation stack: a command that needs one of these where it is missing names the extra
SIM_MODULES = frozenset({"numba", "llvmlite", "pandas", "pvlib", "pyarrow", "matplotlib", "scipy", "tqdm"})


def version() -> str:
    try:
        return metadata.version("vrfb-ems")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


class _Version(argparse.Action):
    """`--version`: the project's version, its key dependencies', and a warning line (on stderr) when an
    installed version differs from the lock the environment was made from. Exit 0."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kw: object) -> None:
        what = "the versions of vrfb-ems and its key dependencies, against the lock"
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=what)

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        from controller.versions import print_versions

        print_versions()
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="vrfb-ems",
        description="Energy management for PV + vanadium redox flow battery: SCM, ramp-rate control, "
        "forecast night charging.",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    commands.register(sub)
    for entry in sorted(metadata.entry_points(group=ENTRY_POINTS), key=lambda e: e.name):
        entry.load()(sub)
    for command in sub.choices.values():  # `vrfb-ems COMMAND --version` too
        command.add_argument("--version", action=_Version)
    return parser


def numba_cache_fallback() -> None:
    """Give numba a cache folder it can write when it would find none (set before numba is imported).

    numba caches compiled code beside the source, or else in the user's cache folder (~/.cache/numba);
    a user who can write neither (an install owned by root, run by a service account without a home)
    got `RuntimeError: cannot cache function ... no locator available` from the first compiled call.
    Then a folder of this user's in the temporary folder is used. NUMBA_CACHE_DIR, when set, wins
    (deploy/vrfb-ems.service sets it to the unit's cache directory)."""
    import os
    import tempfile
    from pathlib import Path

    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    source = Path(__file__).resolve().parent
    if os.access(source, os.W_OK):
        return
    try:
        user_cache = Path(os.path.expanduser("~/.cache/numba"))
        user_cache.mkdir(parents=True, exist_ok=True)
        if os.access(user_cache, os.W_OK):
            return
    except OSError:
        pass
    uid = os.getuid() if hasattr(os, "getuid") else 0
    os.environ["NUMBA_CACHE_DIR"] = str(Path(tempfile.gettempdir()) / f"vrfb-ems-numba-{uid}")


def main(argv: Sequence[str] | None = None) -> int:
    numba_cache_fallback()
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2, its line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    name = f"vrfb-ems {args.command}"
    try:
        code: int = args.handler(args)
    except UserError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in SIM_MODULES:
            print(
                f"{name}: needs the simulation stack, not installed here ({exc.name}): {SIM_EXTRA}",
                file=sys.stderr,
            )
            return 2
        print(f"{name}: internal error: {type(exc).__name__}: {one_line(exc, 160)}", file=sys.stderr)
        return 1
    except (Exception, RecursionError) as exc:  # the last net: a bug is one line too, never a traceback
        print(f"{name}: internal error: {type(exc).__name__}: {one_line(exc, 160)}", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
