"""Progress of a long run, one display per phase (read, convert, simulate, write, plot), on stderr.

Each phase is a tqdm bar named after it, with its rate and, when its size is known, an ETA. Nothing is
shown when stderr is not a terminal (a log, a pipe, a test), so progress never clutters a record.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import Any, Protocol


class Phase(Protocol):
    def update(self, n: float = 1) -> Any: ...


class _Silent:
    def update(self, n: float = 1) -> None:
        return None


class Progress:
    """Progress displays, one a phase; `quiet` (or stderr not being a terminal) shows none."""

    def __init__(self, *, quiet: bool = False) -> None:
        self.quiet = quiet or not _is_terminal()

    @contextlib.contextmanager
    def phase(
        self, name: str, total: float | None, unit: str = "step", *, position: int = 0
    ) -> Iterator[Phase]:
        """A display for one phase: `update(n)` as work is done, `total` in `unit`s (None: unknown)."""
        if self.quiet:
            yield _Silent()
            return
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            desc=f"{name:<8}",
            unit=unit,
            unit_scale=True,
            file=sys.stderr,
            leave=False,
            position=position,
            dynamic_ncols=True,
            mininterval=0.2,
        )
        try:
            yield bar
        finally:
            bar.close()


QUIET = Progress(quiet=True)


def _is_terminal() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stderr
        return False
