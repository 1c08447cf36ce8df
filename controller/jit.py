"""numba's `njit` where numba is installed and its JIT is on; otherwise the plain Python function.

The decision core is written once, in the subset of Python that numba compiles. The offline simulator
runs it compiled, inside its own compiled loop; the daemon runs the same source as plain Python (one call
every period does not pay for numba's memory and compile time), and needs no numba installed to do so.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from types import ModuleType
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


def _numba() -> ModuleType | None:
    if os.environ.get("NUMBA_DISABLE_JIT", "0").strip() not in ("", "0"):
        return None  # numba would compile nothing: not importing it spares its memory (the daemon)
    try:
        return importlib.import_module("numba")
    except ImportError:  # a daemon-only install
        return None


_NUMBA = _numba()
COMPILED: bool = _NUMBA is not None and not _NUMBA.config.DISABLE_JIT
"""Whether `njit` compiles here (False: numba is absent, or NUMBA_DISABLE_JIT is set)."""


def njit(**options: Any) -> Callable[[F], F]:
    """`numba.njit(**options)`, or the identity where nothing is compiled."""
    if _NUMBA is None:
        return lambda function: function
    compiled: Callable[[F], F] = _NUMBA.njit(**options)
    return compiled
