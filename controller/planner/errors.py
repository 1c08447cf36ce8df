"""The planner's one error type."""

from __future__ import annotations


class PlanError(ValueError):
    """No plan: the inputs are garbage, the solver failed or its deadline passed. One line, for an event;
    the caller falls back to the paper's night-charge rule."""
