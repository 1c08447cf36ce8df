"""The planner of strategy scm-rr-plan: a pure LP from forecasts, prices and limits to a plan table.

`solve(PlanInputs, deadline_s) -> Plan`, or PlanError in one line; the model is in docs/planner.md.
"""

from controller.planner.curve import REFERENCE_SITE_CURVE, EfficiencyCurve, Segments
from controller.planner.errors import PlanError
from controller.planner.lp import solve
from controller.planner.plan import STEP_S, Plan, PlanInputs

__all__ = [
    "REFERENCE_SITE_CURVE",
    "STEP_S",
    "EfficiencyCurve",
    "Plan",
    "PlanError",
    "PlanInputs",
    "Segments",
    "solve",
]
