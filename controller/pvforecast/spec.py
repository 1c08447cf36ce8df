"""The forecast spec of the command line and the configuration: ``ipma-class``, ``open-meteo``,
``persistence``, ``oracle``, ``noisy-oracle:20%`` (pure)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

Provider = Literal["ipma-class", "open-meteo", "persistence", "oracle", "noisy-oracle"]
PROVIDERS: tuple[Provider, ...] = ("ipma-class", "open-meteo", "persistence", "oracle", "noisy-oracle")
OFFLINE_ONLY: frozenset[Provider] = frozenset({"oracle", "noisy-oracle"})  # they read the true PV
MAX_SIGMA_PCT = 200.0
EXPECTED = "expected ipma-class, open-meteo, persistence, oracle or noisy-oracle:S% (S in 0..200)"


class ForecastSpecError(ValueError):
    """A forecast spec that is not one; the message is one line."""


@dataclass(frozen=True)
class ForecastSpec:
    """A parsed spec: the provider, and for ``noisy-oracle`` the relative error's standard deviation."""

    provider: Provider
    sigma: float | None = None  # [-]: 0.2 for noisy-oracle:20%

    def __str__(self) -> str:
        return self.provider if self.sigma is None else f"{self.provider}:{self.sigma * 100:g}%"


def parse_spec(text: str) -> ForecastSpec:
    """`text` as a `ForecastSpec`; ForecastSpecError naming what was given and what is expected."""
    shown = text if len(text) <= 40 else text[:35] + "[...]"
    name, sep, arg = text.strip().partition(":")
    if name not in PROVIDERS:
        raise ForecastSpecError(f"forecast {shown!r}: {EXPECTED}")
    provider: Provider = name
    if provider != "noisy-oracle":
        if sep:
            raise ForecastSpecError(f"forecast {shown!r}: {provider} takes no argument")
        return ForecastSpec(provider)
    match = re.fullmatch(r"(\d+(?:\.\d+)?)%", arg)
    if match is None or float(match[1]) > MAX_SIGMA_PCT:
        raise ForecastSpecError(f"forecast {shown!r}: {EXPECTED}")
    return ForecastSpec(provider, float(match[1]) / 100.0)
