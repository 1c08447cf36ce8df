"""The IPMA stand-in for tests (`simulator.ipma_standin`) and the recorded answers of tests/fixtures/ipma.

Tests use it through the `ipma_server` fixture (`tests/conftest_ipma.py`, loaded by `tests/conftest.py`),
or as a context manager: ``with IpmaServer() as server: ...``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from simulator.ipma_standin import EVORA, PREFIX, IpmaServer, Reply, daily_path, ipma_daily_document

FIXTURES = Path(__file__).parent / "fixtures" / "ipma"

__all__ = ["EVORA", "PREFIX", "IpmaServer", "Reply", "daily_path", "fixture_bytes", "fixture_json",
           "ipma_daily_document"]  # fmt: skip


def fixture_json(name: str) -> Any:
    """A JSON fixture of tests/fixtures/ipma, parsed."""
    return json.loads((FIXTURES / name).read_text(encoding="utf-8"))


def fixture_bytes(name: str) -> bytes:
    return (FIXTURES / name).read_bytes()
