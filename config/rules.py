"""`RuleError`: the cross-field rules a model breaks, each at its own field (`config.schema`, the tariff).

Its own module so that the models of the tariff section raise it without importing `config.schema`, which
imports them.
"""

from __future__ import annotations


class RuleError(ValueError):
    """Cross-field rules a model breaks: (field path relative to that model, reason) pairs.

    The loader reports each pair as its own issue at that field, with its line.
    """

    def __init__(self, broken: list[tuple[str, str]]) -> None:
        self.broken = broken
        super().__init__("; ".join(f"{field}: {reason}" for field, reason in broken))
